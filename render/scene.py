"""The scene: a tree of named pyrender nodes, built once, posed every frame with ``scene.set_pose``.

::

    world (rig frame, mm)
    ├── eye                     T_rig_eye (the gimbal's rotation about the eye centre)
    │   ├── eye/retina          textured inner shell
    │   ├── eye/body            sclera outside, iris front and back, trocar cannulas (vertex colours)
    │   └── eye/lens_rim        translucent
    ├── light_pipe              tip pose (tip at the origin, +z along the axis)
    │   ├── light_pipe/shaft, light_pipe/hand, light_pipe/glow
    │   └── light_pipe/lamp     the spot light at the tip, along the axis
    ├── vitrector               tip pose; shaft, hand, port
    ├── forceps                 tip pose; shaft, hand
    │   ├── forceps/jaw_upper   hinge pose (opening)
    │   └── forceps/jaw_lower
    ├── membrane                rig frame (its vertices are rig-frame arrays); refilled, never re-added
    ├── camera/left, camera/right
    └── (nothing else: the vitreous and retinal marks join as layers of render.tissue)

Only one of ``vitrector`` and ``forceps`` is shown: the instrument in the tool trocar. An instrument never posed is
hidden.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mechanical.rig import Rig
from render.culling import PortalCuller
from render.eye import EyeAnatomy, body_mesh, lens_rim_mesh, retina_mesh, retina_texture
from render.instruments import Part, forceps_parts, jaw_poses, light_pipe_parts, tip_pose, vitrector_parts
from render.microscope import Microscope
from render.tissue import MembraneLayer

AMBIENT = 0.035  # weak: in the operating room only the light pipe lights the fundus
LAMP_INTENSITY = 160.0  # radiance scale: a surface 12 mm away along the axis gets about 1.1
LAMP_OUTER_RAD = 0.72  # the light pipe's cone, half-angle, rad (about 41 degrees)
LAMP_INNER_RAD = 0.40


def _mesh(name: str, vertices, normals, faces, *, rgba=(1.0, 1.0, 1.0, 1.0), colors=None, uv=None, texture=None,
          metallic: float = 0.0, roughness: float = 0.6, emissive=(0.0, 0.0, 0.0), blend: bool = False,
          double_sided: bool = False) -> Any:
    import pyrender

    tex = None
    if texture is not None:
        # RGBA, mipmapped, one mip level a fetch: a CPU rasteriser samples four-byte texels on its fast path and a
        # bilinear fetch costs half a trilinear one.
        from pyrender.constants import GLTF

        texels = np.concatenate([texture, np.full(texture.shape[:2] + (1,), 255, np.uint8)], axis=2)
        sampler = pyrender.Sampler(magFilter=GLTF.LINEAR, minFilter=GLTF.LINEAR_MIPMAP_NEAREST)
        tex = pyrender.Texture(source=texels, source_channels="RGBA", sampler=sampler)
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=rgba, metallicFactor=metallic,
                                             roughnessFactor=roughness, emissiveFactor=emissive,
                                             baseColorTexture=tex, alphaMode="BLEND" if blend else "OPAQUE",
                                             doubleSided=double_sided)
    prim = pyrender.Primitive(positions=np.asarray(vertices, np.float32), normals=np.asarray(normals, np.float32),
                              indices=np.asarray(faces, np.int32), texcoord_0=uv, color_0=colors, material=mat,
                              mode=4)
    return pyrender.Mesh([prim], name=name)


def _part_mesh(name: str, part: Part) -> Any:
    return _mesh(name, part.vertices, part.normals, part.faces, rgba=part.rgba, metallic=part.metallic,
                 roughness=part.roughness, emissive=part.emissive)


class EyeScene:
    """The eye, the instruments, the light pipe's lamp, the membrane and the two microscope cameras.

    Args:
        rig: the rig (eye radius and centre, trocars, the instruments' dimensions).
        microscope: the stereo pair.
        texture_px: side of the retina texture, pixels.
    """

    def __init__(self, rig: Rig, microscope: Microscope, texture_px: int = 2048):
        import pyrender

        self.rig = rig
        self.microscope = microscope
        self.anatomy = EyeAnatomy.for_radius(rig.eye_radius_mm)
        s = pyrender.Scene(ambient_light=np.full(3, AMBIENT), bg_color=np.zeros(4))
        self.scene = s
        self.nodes: dict[str, Any] = {}
        self.casters: set = set()  # meshes that cast the lamp's shadow
        # Meshes lit per vertex: the iris, sclera and lens rim, large on screen, never lit to a sharp spot from the
        # microscope's side. The retina is lit per fragment: a lamp near it makes a spot smaller than its mesh.
        self.vertex_lit: set = set()
        # Meshes that receive no shadow: the iris's front and the sclera's outside face away from a lamp inside
        # the eye, and the lens rim is a faint translucent ring.
        self.unshadowed: set = set()
        # Opaque meshes are drawn in this order (others first): the instruments, then the iris in front of the
        # retina, so the depth test rejects the retina's hidden fragments before they are shaded.
        self.draw_order = {"eye/body": 1, "eye/retina": 2}

        T_eye = np.eye(4)
        T_eye[:3, 3] = rig.eye_center_mm
        eye = self._add(pyrender.Node(name="eye", matrix=T_eye))
        r = retina_mesh(self.anatomy)
        n = self._add_mesh("eye/retina", _mesh("retina", r.vertices, r.normals, r.faces, uv=r.uv,
                                                texture=retina_texture(texture_px), roughness=0.75), eye)
        # The retina is seen only through the pupil: per view, only the patches the pupil shows are drawn.
        self.cullers = {n.mesh: PortalCuller(r.vertices, r.faces, r.chunks, self.anatomy.iris_z_mm,
                                             self.anatomy.pupil_radius_mm)}
        b = body_mesh(self.anatomy, [rig.trocars[t] for t in ("light", "tool")])
        n = self._add_mesh("eye/body", _mesh("body", b.vertices, b.normals, b.faces, colors=b.colors,
                                              roughness=0.55), eye)
        self.vertex_lit.add(n.mesh)
        self.unshadowed.add(n.mesh)
        lr = lens_rim_mesh(self.anatomy)
        n = self._add_mesh("eye/lens_rim", _mesh("lens_rim", lr.vertices, lr.normals, lr.faces,
                                                  rgba=(0.85, 0.85, 0.8, 0.3), roughness=0.2, blend=True), eye)
        self.vertex_lit.add(n.mesh)
        self.unshadowed.add(n.mesh)

        # Instruments: every kind the rig knows, the mounted ones shown.
        self.kind_of: dict[str, str] = {}
        self._jaw_nodes: dict[str, list] = {}
        for name, spec in rig.instruments.items():
            node = self._add(pyrender.Node(name=name, matrix=np.eye(4)))
            self.kind_of[name] = spec.kind
            if spec.kind == "light_pipe":
                parts = light_pipe_parts(spec)
                labels = ("shaft", "hand", "glow")
            elif spec.kind == "vitrector":
                parts = vitrector_parts(spec)
                labels = ("shaft", "hand", "port")
            else:
                parts, jaws = forceps_parts(spec)
                labels = ("shaft", "hand")
                self._jaw_nodes[name] = []
                for label, jaw, T in zip(("jaw_upper", "jaw_lower"), jaws, jaw_poses(spec, 0.0), strict=True):
                    jn = self._add_mesh(f"{name}/{label}", _part_mesh(label, jaw), node, T)
                    self.casters.add(jn.mesh)
                    self._jaw_nodes[name].append(jn)
            for label, part in zip(labels, parts, strict=True):
                n = self._add_mesh(f"{name}/{label}", _part_mesh(label, part), node)
                if label != "glow":
                    self.casters.add(n.mesh)
            if spec.kind == "light_pipe":
                lamp = pyrender.SpotLight(color=np.array([1.0, 0.97, 0.9]), intensity=LAMP_INTENSITY,
                                          innerConeAngle=LAMP_INNER_RAD, outerConeAngle=LAMP_OUTER_RAD)
                # The spot light shines along its node's -z; the instrument's axis is +z.
                self._add(pyrender.Node(name=f"{name}/lamp", light=lamp, matrix=np.diag([1.0, 1.0, -1.0, 1.0])
                                        @ np.diag([-1.0, 1.0, 1.0, 1.0])), node)
                self.lamp = lamp
            self._set_visible(name, False)
        self.light_name = rig.mount["light"]
        self.tool_name = rig.mount["tool"]
        self.posed: set[str] = set()

        self.membrane = MembraneLayer()
        self.membrane_node = None

        for cam in microscope.cameras:
            fx, fy, cx, cy = cam.gl_intrinsics()
            c = pyrender.IntrinsicsCamera(fx, fy, cx, cy, znear=microscope.settings.znear_mm,
                                          zfar=microscope.settings.zfar_mm)
            self._add(pyrender.Node(name=f"camera/{cam.name}", camera=c, matrix=cam.gl_pose()))

    # -- tree --------------------------------------------------------------------------------------------------------
    def _add(self, node, parent=None):
        self.scene.add_node(node, parent_node=parent)
        self.nodes[node.name] = node
        return node

    def _add_mesh(self, name: str, mesh, parent=None, matrix=None):
        import pyrender

        return self._add(pyrender.Node(name=name, mesh=mesh, matrix=np.eye(4) if matrix is None else matrix), parent)

    def _set_visible(self, instrument: str, visible: bool) -> None:
        for name, node in self.nodes.items():
            if name.startswith(instrument + "/") and node.mesh is not None:
                node.mesh.is_visible = visible
            if name == f"{instrument}/lamp":
                node.light.intensity = LAMP_INTENSITY if visible else 0.0

    # -- per frame ---------------------------------------------------------------------------------------------------
    def set_eye(self, R_rig_eye: np.ndarray) -> None:
        """Turn the eye: ``R_rig_eye`` (3, 3) about the eye centre.

        Raises:
            ValueError: not a finite rotation matrix.
        """
        R = np.asarray(R_rig_eye, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R @ R.T - np.eye(3)).max() > 1e-5:
            raise ValueError(f"R_rig_eye: not a finite rotation matrix: {R.tolist()}")
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = self.rig.eye_center_mm
        self.scene.set_pose(self.nodes["eye"], T)

    def set_instrument(self, instrument: str, tip_mm: np.ndarray, axis: np.ndarray) -> None:
        """Put ``instrument``'s tip at ``tip_mm`` (3,) rig frame mm, its axis (unit, trocar -> tip) along ``axis``;
        shows it if it was hidden because never posed."""
        self.scene.set_pose(self.nodes[instrument], tip_pose(tip_mm, axis))
        if instrument not in self.posed:
            self.posed.add(instrument)
            if instrument == self.light_name or instrument == self.tool_name:
                self._set_visible(instrument, True)

    def set_tool(self, instrument: str) -> None:
        """Mount ``instrument`` (a name in ``rig.instruments``) in the tool trocar (shown once posed)."""
        if instrument not in self.kind_of:
            raise ValueError(f"tool {instrument!r}: not an instrument of the rig ({', '.join(self.kind_of)})")
        if instrument == self.tool_name:
            return
        self._set_visible(self.tool_name, False)
        self.tool_name = instrument
        if instrument in self.posed:
            self._set_visible(instrument, True)

    def set_jaw(self, opening: float) -> None:
        """Open the forceps in the tool trocar: 0 closed .. 1 open (no effect for other kinds)."""
        nodes = self._jaw_nodes.get(self.tool_name)
        if not nodes:
            return
        for node, T in zip(nodes, jaw_poses(self.rig.instruments[self.tool_name], float(opening)), strict=True):
            self.scene.set_pose(node, T)

    def hide(self, instrument: str) -> None:
        """Hide ``instrument`` until it is posed again."""
        self.posed.discard(instrument)
        self._set_visible(instrument, False)

    def set_membrane(self, tissue: dict[str, np.ndarray] | None, gl: Any) -> None:
        """Draw the membrane of ``tissue`` (``SimState.tissue`` arrays; None hides it). The node is added on the
        first call and refilled afterwards."""
        import pyrender

        if tissue is None:
            if self.membrane_node is not None:
                self.membrane_node.mesh.is_visible = False
            return
        if self.membrane_node is None:
            mesh = self.membrane.build(tissue)
            self.membrane_node = self._add(pyrender.Node(name="membrane", mesh=mesh, matrix=np.eye(4)))
        else:
            self.membrane.update(tissue, gl)

    def use_camera(self, name: str) -> None:
        """Make ``camera/<name>`` (``left`` or ``right``) the one that renders."""
        self.scene.main_camera_node = self.nodes[f"camera/{name}"]
