"""The scene: a tree of named pyrender nodes, built once, posed every frame with ``scene.set_pose``.

::

    world (rig frame, mm)
    ├── eye                     T_rig_eye (the gimbal's rotation about the eye centre)
    │   ├── eye/retina          textured inner shell
    │   ├── eye/body            sclera outside, iris front and back, trocar cannulas (vertex colours)
    │   ├── eye/lens_rim        translucent
    │   └── eye/aim             the endolaser's aiming spot (hidden until set_aim)
    ├── light_pipe              tip pose (tip at the origin, +z along the axis)
    │   ├── light_pipe/shaft, light_pipe/hand, light_pipe/glow
    │   └── light_pipe/lamp     the spot light at the tip, along the axis
    ├── vitrector               tip pose; shaft, hand, port
    ├── forceps                 tip pose; shaft, hand
    │   ├── forceps/jaw_upper   hinge pose (opening)
    │   └── forceps/jaw_lower
    ├── endolaser               tip pose; shaft, hand, fibre (a probe: no jaws)
    ├── camera/left, camera/right, and any added with add_camera (a contact lens's mirrors)
    └── (nothing else: the vitreous joins as a layer of render.tissue)

The membrane's node hangs under ``eye`` (it is attached to the eyeball; its vertices are eye-frame arrays), at
``-center_mm`` (the eye node's children are centred on the eye centre, the eye frame's origin is the rig's); added
on the first :meth:`EyeScene.set_membrane`, refilled afterwards, never re-added. The retina's texture is a writable
layer (``scene.retina``, :class:`render.retina.RetinaLayer`).

Only one of ``vitrector``, ``forceps`` and ``endolaser`` is shown: the instrument in the tool trocar. An instrument
never posed is hidden.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from mechanical.maneuvers import retina_point
from mechanical.rig import TROCARS, Rig
from render.culling import PortalCuller
from render.damage import paint_break, paint_contact
from render.errors import SceneError
from render.eye import EyeAnatomy, body_mesh, lens_rim_mesh, retina_mesh, retina_mesh_even, retina_texture
from render.hints import DrawHints
from render.instruments import (
    Part,
    cutter_pose,
    endolaser_parts,
    forceps_parts,
    jaw_poses,
    light_pipe_parts,
    tip_pose,
    vitrector_cutter,
    vitrector_parts,
)
from render.light import CHANDELIER, LIGHT_PIPES, Beam, LightSettings
from render.microscope import Microscope, StereoCamera
from render.platform import ensure_offscreen_platform
from render.retina import RetinaLayer
from render.tissue import MembraneLayer, MembraneSurface, MeshUpdate, surface_from_rig_tissue
from render.vitreous import GelView, VitreousLayer

AIM_COLOR = (1.0, 0.03, 0.015)  # a red diode aiming beam (635 nm: almost no green), linear RGB
AIM_ALPHA = 0.5  # the spot's opacity at its centre (0 at its rim): the fundus, and a burn under it, show through
# The retina's mesh (render.eye.retina_mesh_even): vertices about this far apart along and across the meridians.
# Seen from inside, the mesh shows through its shading and texture only (the iris hides its outline), so it need
# only stay close to its sphere: its triangles reach at most 0.0051 mm inside it (the ILM lies 0.02 mm above the
# retina, the membrane 0.04 mm; the depth buffer resolves some 1e-4 mm there), where the 72 x 128 grid of rings by
# sectors it replaced reached 0.0025 mm near the pole and 0.0054 mm at the equator. On a CPU rasteriser the retina's
# triangles cost about as much as its pixels (llvmpipe transforms and bins them on the main thread and shades every
# 4x4 block a triangle touches; at 640x480 the old grid's triangles covered some 12 pixels each, slivers near the
# pole): the live look's stereo frame drew 9848 of the old grid's faces through the pupil, 5144 of a 48 x 96 grid's
# and 3864 of these.
RETINA_SPACING_MM = 0.48
AIM_LIFT_MM = 0.05  # the spot's cap lies this far inside the retina's sphere: in front of its tessellated mesh
# (whose flat facets reach 0.0051 mm inside the sphere: RETINA_SPACING_MM), so the depth test never loses it
AIM_RINGS, AIM_SECTORS = 6, 32
AIM_EDGE = 0.65  # the spot's soft edge starts at this share of its radius
AMBIENT = 0.035  # weak: in the operating room only the light pipe lights the fundus
CHANDELIER_POLAR_DEG = 104.0  # where the chandelier enters, degrees from the posterior pole (the pars plana)
CHANDELIER_AZIMUTH_DEG = 90.0  # on the side of the patient's head
# Opaque meshes by rank, others rank 0 (see EyeScene.draw_hints); the sheets, which share a pose, the ILM under the
# membrane that grows on it.
DRAW_ORDER = {"eye/body": -1, "eye/retina": 2, "ilm": 0, "membrane": 1}
# The order before issue 16 (the benchmark's variant): the instruments first, then the iris and sclera.
INSTRUMENTS_FIRST_ORDER = {"eye/body": 1, "eye/retina": 2, "ilm": 0, "membrane": 1}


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


def look_along(position: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """4x4 pose of a pyrender light or camera node at ``position`` (3,) looking along ``direction`` (3,): its
    ``-z`` is the direction."""
    z = -np.asarray(direction, float) / np.linalg.norm(direction)
    ref = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = position
    return T


def _aim_mesh(rho_mm: float) -> Any:
    """The aiming spot's mesh: a disc of radius 1 (in its frame's x, y) bent as the paraboloid
    ``z = -(x^2 + y^2) / (2 rho)`` (the sphere of radius ``rho`` about the spot's axis, to 0.3 um at 1.5 mm out on
    a 12 mm eye); :meth:`EyeScene.set_aim` scales it by ``diag(k, k, k^2)`` to a disc of radius ``k``, which is the
    same paraboloid's. Emissive, translucent (its alpha falls smoothly to 0 from ``AIM_EDGE`` of its radius to the
    rim)."""
    s = np.repeat(np.arange(1, AIM_RINGS + 1) / AIM_RINGS, AIM_SECTORS)
    psi = np.tile(np.arange(AIM_SECTORS) * 2.0 * np.pi / AIM_SECTORS, AIM_RINGS)
    v = np.concatenate([[[0.0, 0.0, 0.0]], np.stack([s * np.cos(psi), s * np.sin(psi), -s**2 / (2.0 * rho_mm)], 1)])
    faces = [[0, 1 + (j + 1) % AIM_SECTORS, 1 + j] for j in range(AIM_SECTORS)]
    for i in range(AIM_RINGS - 1):
        a, b = 1 + i * AIM_SECTORS, 1 + (i + 1) * AIM_SECTORS
        for j in range(AIM_SECTORS):
            j1 = (j + 1) % AIM_SECTORS
            faces += [[a + j, a + j1, b + j1], [a + j, b + j1, b + j]]
    r = np.concatenate([[0.0], s])
    colors = np.ones((len(v), 4), np.float32)
    edge = np.clip((1.0 - r) / (1.0 - AIM_EDGE), 0.0, 1.0)
    colors[:, 3] = edge * edge * (3.0 - 2.0 * edge)  # a disc: full out to AIM_EDGE of its radius, 0 at the rim
    normals = np.tile([0.0, 0.0, -1.0], (len(v), 1))  # towards the eye centre (unlit: the base colour is black)
    return _mesh("aim", v, normals, np.asarray(faces), rgba=(0.0, 0.0, 0.0, AIM_ALPHA), colors=colors,
                 emissive=AIM_COLOR, roughness=1.0, blend=True, double_sided=True)  # matte: no highlight


def _part_mesh(name: str, part: Part) -> Any:
    return _mesh(name, part.vertices, part.normals, part.faces, rgba=part.rgba, metallic=part.metallic,
                 roughness=part.roughness, emissive=part.emissive)


class EyeScene:
    """The eye, the instruments, the light pipe's lamp, the membrane and the microscope's cameras.

    Args:
        rig: the rig (eye radius and centre, trocars, the instruments' dimensions).
        microscope: the stereo pair.
        texture_px: side of the retina texture, pixels.
        light_pipe: the light pipe's beam: a name of :data:`render.light.LIGHT_PIPES` (``standard``, ``wide``) or
            a :class:`render.light.LightSettings`.
        retina_grid: None: the retina's mesh of even triangles (:data:`RETINA_SPACING_MM`); or the (rings,
            sectors) of a grid (:func:`render.eye.retina_mesh`'s ``n_polar``, ``n_phi``), at least (8, 16), the
            sectors even (the mesh before issue 15's live-view work was (72, 128)).
        chandelier: add the chandelier, a fixed wide light through the pars plana (its beam
            :data:`render.light.CHANDELIER`, or the settings given).

    Attributes:
        scene: the pyrender scene.
        nodes: name -> pyrender node (see the module docstring).
        draw_hints: what the renderer may skip (:class:`render.hints.DrawHints`), fixed once built.
        retina: the retina's writable texture (:class:`render.retina.RetinaLayer`).
        membrane: the membrane's layer (:class:`render.tissue.MembraneLayer`); ``membrane_node`` its node once
            drawn.
        views: the cameras' names, in the order they were added (``left``, ``right`` first).
    """

    def __init__(self, rig: Rig, microscope: Microscope, texture_px: int = 2048,
                 light_pipe: str | LightSettings = "standard", chandelier: bool | LightSettings = False,
                 retina_grid: tuple[int, int] | None = None):
        ensure_offscreen_platform()  # pyrender imports OpenGL
        import pyrender

        if isinstance(light_pipe, str):
            if light_pipe not in LIGHT_PIPES:
                raise SceneError(f"light_pipe {light_pipe!r}: one of {', '.join(LIGHT_PIPES)}")
            light_pipe = LIGHT_PIPES[light_pipe]
        self.light_settings = light_pipe
        self.light_control = 1.0
        self.beams: dict = {}  # spot light -> its Beam

        self.rig = rig
        self.microscope = microscope
        self.anatomy = EyeAnatomy.for_radius(rig.eye_radius_mm)
        s = pyrender.Scene(ambient_light=np.full(3, AMBIENT), bg_color=np.zeros(4))
        self.scene = s
        self.nodes: dict[str, Any] = {}
        casters: set = set()  # meshes that cast the lamp's shadow
        # Meshes lit per vertex: the iris, sclera and lens rim, large on screen, never lit to a sharp spot from the
        # microscope's side. The retina is lit per fragment: a lamp near it makes a spot smaller than its mesh.
        vertex_lit: set = set()
        # Meshes that receive no shadow: the iris's front and the sclera's outside face away from a lamp inside
        # the eye, and the lens rim is a faint translucent ring.
        unshadowed: set = set()
        lamps: list = []

        T_eye = np.eye(4)
        T_eye[:3, 3] = rig.eye_center_mm
        eye = self._add(pyrender.Node(name="eye", matrix=T_eye))
        if retina_grid is None:
            r = retina_mesh_even(self.anatomy, RETINA_SPACING_MM)
        else:
            try:
                rings, sectors = (int(k) for k in retina_grid)
            except (TypeError, ValueError) as e:
                raise SceneError(f"retina_grid {retina_grid!r}: expected (rings, sectors) or None") from e
            if rings < 8 or sectors < 16 or sectors % 2:
                raise SceneError(f"retina_grid {(rings, sectors)}: at least 8 rings and 16 sectors, the sectors even")
            # Patches of 2 rings by 2 sectors (the pupil's and the shadow's culling work patch by patch).
            r = retina_mesh(self.anatomy, rings, sectors, patch_rings=2, patch_sectors=sectors // 2)
        n = self._add_mesh("eye/retina", _mesh("retina", r.vertices, r.normals, r.faces, uv=r.uv,
                                                texture=retina_texture(texture_px), roughness=0.5), eye)
        # The retina is seen only through the pupil: per view, only the patches the pupil shows are drawn.
        cullers = {n.mesh: PortalCuller(r.vertices, r.faces, r.chunks, self.anatomy.iris_z_mm,
                                        self.anatomy.pupil_radius_mm)}
        self.retina = RetinaLayer(n.mesh.primitives[0].material.baseColorTexture, rig.eye_center_mm)
        b = body_mesh(self.anatomy, [rig.trocars[t] for t in TROCARS])
        n = self._add_mesh("eye/body", _mesh("body", b.vertices, b.normals, b.faces, colors=b.colors,
                                              roughness=0.55), eye)
        vertex_lit.add(n.mesh)
        unshadowed.add(n.mesh)
        lr = lens_rim_mesh(self.anatomy)
        n = self._add_mesh("eye/lens_rim", _mesh("lens_rim", lr.vertices, lr.normals, lr.faces,
                                                  rgba=(0.85, 0.85, 0.8, 0.3), roughness=0.2, blend=True), eye)
        vertex_lit.add(n.mesh)
        unshadowed.add(n.mesh)
        self._aim_rho = float(rig.eye_radius_mm) - AIM_LIFT_MM
        self.aim_node = self._add_mesh("eye/aim", _aim_mesh(self._aim_rho), eye)
        self.aim_node.mesh.is_visible = False
        unshadowed.add(self.aim_node.mesh)

        # Instruments: every kind the rig knows, the mounted ones shown.
        self.kind_of: dict[str, str] = {}
        self._jaw_nodes: dict[str, list] = {}
        self._cutter_nodes: dict[str, Any] = {}
        for name, spec in rig.instruments.items():
            node = self._add(pyrender.Node(name=name, matrix=np.eye(4)))
            self.kind_of[name] = spec.kind
            if spec.kind == "light_pipe":
                parts = light_pipe_parts(spec)
                labels = ("shaft", "hand", "glow")
            elif spec.kind == "vitrector":
                parts = vitrector_parts(spec)
                labels = ("shaft", "hand", "port")
                # Open until the render stage drives it (the port's dark window shows).
                self._cutter_nodes[name] = self._add_mesh(f"{name}/cutter", _part_mesh("cutter",
                                                                                      vitrector_cutter(spec)), node,
                                                          cutter_pose(spec, 1.0))
            elif spec.kind == "endolaser":
                parts = endolaser_parts(spec)
                labels = ("shaft", "hand", "fibre")
            else:
                parts, jaws = forceps_parts(spec)
                labels = ("shaft", "hand")
                self._jaw_nodes[name] = []
                for label, jaw, T in zip(("jaw_upper", "jaw_lower"), jaws, jaw_poses(spec, 0.0), strict=True):
                    jn = self._add_mesh(f"{name}/{label}", _part_mesh(label, jaw), node, T)
                    casters.add(jn.mesh)
                    self._jaw_nodes[name].append(jn)
            for label, part in zip(labels, parts, strict=True):
                n = self._add_mesh(f"{name}/{label}", _part_mesh(label, part), node)
                if label != "glow":
                    casters.add(n.mesh)
            if spec.kind == "light_pipe":
                lamp = self._spot(light_pipe)
                # The spot light shines along its node's -z; the instrument's axis is +z.
                self._add(pyrender.Node(name=f"{name}/lamp", light=lamp, matrix=np.diag([1.0, 1.0, -1.0, 1.0])
                                        @ np.diag([-1.0, 1.0, 1.0, 1.0])), node)
                self.lamp = lamp
                lamps.append(lamp)
            self._set_visible(name, False)
        self.light_name = rig.mount["light"]
        self.tool_name = rig.mount["tool"]
        self.posed: set[str] = set()
        self.chandelier = None
        if chandelier is not False:
            ch = CHANDELIER if chandelier is True else chandelier
            lamp = self._spot(ch)
            R = rig.eye_radius_mm
            p = retina_point(R, CHANDELIER_POLAR_DEG, CHANDELIER_AZIMUTH_DEG, 0.3)
            T = look_along(p, np.array([0.0, 0.0, -R]) - p)
            self.chandelier = self._add(pyrender.Node(name="eye/chandelier", light=lamp, matrix=T), eye)
            lamps.append(lamp)

        self.membrane = MembraneLayer("erm")
        self.membrane_node = None
        self.ilm = MembraneLayer("ilm")
        self.ilm_node = None
        T_sheet = np.eye(4)
        T_sheet[:3, 3] = -rig.eye_center_mm
        sheet_casters = set()
        for name, layer in (("membrane", self.membrane), ("ilm", self.ilm)):
            self._add(pyrender.Node(name=f"{name}/shadow", mesh=layer.shadow_mesh, matrix=T_sheet), eye)
            sheet_casters.add(layer.shadow_mesh)
        casters |= sheet_casters
        self.vitreous = VitreousLayer()
        self._add(pyrender.Node(name="vitreous", mesh=self.vitreous.mesh, matrix=T_sheet), eye)
        # Specks a pixel or two across, drawn by the renderer as light added to what lies behind them (their
        # material is additive: render/shaders/speck.vert lights them once a point, unshadowed; they cast nothing):
        # neither vertex_lit nor unshadowed applies to them.
        self._rig_tissue: tuple[Any, int] | None = None  # the dict path: last triangles seen, their topology

        self.views: list[str] = []
        for cam in microscope.cameras:
            self.add_camera(cam)

        self.draw_hints = DrawHints(
            shadow_casters=frozenset(casters), vertex_lit=frozenset(vertex_lit), unshadowed=frozenset(unshadowed),
            cullers=cullers,
            # Opaque meshes are drawn in this order: the iris and sclera first, then the instruments, then the
            # retina, so the depth test rejects hidden fragments before they are shaded: the retina's behind the
            # iris, and the instruments' inside the eye outside the pupil (two thirds of their fragments, lit and
            # shadowed per fragment, where the iris's are lit per vertex; on llvmpipe 7 ms of CPU a stereo frame
            # at 640x480 with every effect).
            draw_order=DRAW_ORDER,
            # The lamp's shadow map spans the eye from the light pipe's tip: fixed clip planes.
            light_clip_mm={lamp: (0.2, 4.0 * rig.eye_radius_mm) for lamp in lamps},
            shadow_only=frozenset(sheet_casters), screen_door=frozenset(sheet_casters),
            beams=self.beams,
            # The retina's vertices lie some 0.3 mm apart, a fiftieth of the chandelier's distance; the ILM's rings
            # about as far (the membrane's flap folds: lit per fragment).
            dense=frozenset(["eye/retina", "ilm"]),
            # The ILM's patches: where the light pipe's shadow cannot reach it, drawn without the comparisons.
            patched={"ilm": self.ilm})

    def _spot(self, settings: LightSettings):
        """A spot light of ``settings`` (its beam registered in :attr:`beams`), off until shown."""
        import pyrender

        extent = settings.extent_rad
        lamp = pyrender.SpotLight(color=np.array([1.0, 0.97, 0.9]), intensity=settings.power,
                                  innerConeAngle=0.5 * extent, outerConeAngle=extent)
        self.beams[lamp] = Beam(settings)
        return lamp

    def set_light(self, control: float) -> None:
        """The light pipe's intensity: ``control`` 0 (off) .. 1 (full power), the ``light`` control.

        Raises:
            SceneError: ``control`` outside [0, 1] or not finite.
        """
        c = float(control)
        if not (math.isfinite(c) and 0.0 <= c <= 1.0):
            raise SceneError(f"light control {control}: must be in [0, 1]")
        self.light_control = c
        node = self.nodes.get(f"{self.light_name}/lamp")
        if node is not None and self.light_name in self.posed:
            node.light.intensity = self.light_settings.power * c

    def _update_blockers(self) -> None:
        """Each lamp's distance to the shaft of the instrument in the tool trocar (its shadow's blocker: the
        nearest point of the shaft inside the eye), for the penumbra."""
        tool = self.tool_name
        lamp_nodes = [n for n in (self.nodes.get(f"{self.light_name}/lamp"), self.chandelier) if n is not None]
        if tool not in self.posed:
            for n in lamp_nodes:
                self.beams[n.light].blocker_mm = None
            return
        T = self.scene.get_pose(self.nodes[tool])
        tip, axis = T[:3, 3], T[:3, 2]
        inside = float(self.rig.eye_radius_mm)
        for n in lamp_nodes:
            p = self.scene.get_pose(n)[:3, 3]
            s = float(np.clip(np.dot(tip - p, axis), 0.0, inside))  # along the shaft, back from the tip
            self.beams[n.light].blocker_mm = float(np.linalg.norm(tip - s * axis - p))

    def add_camera(self, camera: StereoCamera, znear_mm: float | None = None, zfar_mm: float | None = None) -> None:
        """Add a view: a pinhole ``camera`` (intrinsics in pixels, mrcal's convention; ``T_rig_cam`` a rigid pose,
        rig frame, mm) as node ``camera/<camera.name>``, rendered by :meth:`render.stereo.StereoRenderer.render_views`
        stacked with the others. Clip planes default to the microscope's (mm).

        Raises:
            SceneError: a name already taken, or an image size other than the microscope's (the views share one
                framebuffer).
        """
        import pyrender

        ms = self.microscope.settings
        if f"camera/{camera.name}" in self.nodes:
            raise SceneError(f"camera {camera.name!r}: a view of that name exists")
        if (camera.width, camera.height) != (ms.width, ms.height):
            raise SceneError(f"camera {camera.name!r}: {camera.width}x{camera.height} px, the views are "
                             f"{ms.width}x{ms.height}")
        fx, fy, cx, cy = camera.gl_intrinsics()
        c = pyrender.IntrinsicsCamera(fx, fy, cx, cy, znear=self.microscope.znear_mm if znear_mm is None else znear_mm,
                                      zfar=ms.zfar_mm if zfar_mm is None else zfar_mm)
        self._add(pyrender.Node(name=f"camera/{camera.name}", camera=c, matrix=camera.gl_pose()))
        self.views.append(camera.name)

    def set_microscope(self, microscope: Microscope) -> None:
        """Look through ``microscope`` from the next frame: another viewing system, zoom or focus (the pair's
        nodes re-posed, their intrinsics replaced; views added with :meth:`add_camera` stay).

        Raises:
            SceneError: an image size other than this scene's (the framebuffer is sized for it).
        """
        old = self.microscope.settings
        if (microscope.settings.width, microscope.settings.height) != (old.width, old.height):
            raise SceneError(f"set_microscope: {microscope.settings.width}x{microscope.settings.height} px, the "
                             f"scene's views are {old.width}x{old.height}")
        self.microscope = microscope
        for cam in microscope.cameras:
            node = self.nodes[f"camera/{cam.name}"]
            fx, fy, cx, cy = cam.gl_intrinsics()
            c = node.camera
            c.fx, c.fy, c.cx, c.cy = fx, fy, cx, cy
            c.znear, c.zfar = microscope.znear_mm, microscope.settings.zfar_mm
            self.scene.set_pose(node, cam.gl_pose())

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
                node.light.intensity = self.light_settings.power * self.light_control if visible else 0.0

    # -- per frame ---------------------------------------------------------------------------------------------------
    def set_eye(self, R_rig_eye: np.ndarray) -> None:
        """Turn the eye: ``R_rig_eye`` (3, 3) about the eye centre.

        Raises:
            SceneError: not a finite rotation matrix.
        """
        R = np.asarray(R_rig_eye, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.abs(R @ R.T - np.eye(3)).max() > 1e-5:
            raise SceneError(f"R_rig_eye: not a finite rotation matrix: {R.tolist()}")
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = self.rig.eye_center_mm
        self.scene.set_pose(self.nodes["eye"], T)
        if self.chandelier is not None:
            self._update_blockers()

    def set_instrument(self, instrument: str, tip_mm: np.ndarray, axis: np.ndarray) -> None:
        """Put ``instrument``'s tip at ``tip_mm`` (3,) rig frame mm, its axis (unit, trocar -> tip) along ``axis``;
        shows it if it was hidden because never posed."""
        self.scene.set_pose(self.nodes[instrument], tip_pose(tip_mm, axis))
        if instrument not in self.posed:
            self.posed.add(instrument)
            if instrument == self.light_name or instrument == self.tool_name:
                self._set_visible(instrument, True)
        self._update_blockers()

    def set_tool(self, instrument: str) -> None:
        """Mount ``instrument`` (a name in ``rig.instruments``) in the tool trocar (shown once posed)."""
        if instrument not in self.kind_of:
            raise SceneError(f"tool {instrument!r}: not an instrument of the rig ({', '.join(self.kind_of)})")
        if instrument == self.tool_name:
            return
        self._set_visible(self.tool_name, False)
        self.tool_name = instrument
        if instrument in self.posed:
            self._set_visible(instrument, True)
        self._update_blockers()

    def set_jaw(self, opening: float) -> None:
        """Open the forceps in the tool trocar: 0 closed .. 1 open (no effect for other kinds)."""
        nodes = self._jaw_nodes.get(self.tool_name)
        if not nodes:
            return
        for node, T in zip(nodes, jaw_poses(self.rig.instruments[self.tool_name], float(opening)), strict=True):
            self.scene.set_pose(node, T)

    def set_port(self, open_fraction: float) -> None:
        """Open the vitrector's port in the tool trocar: 0 closed (the cutter over it) .. 1 open (no effect for
        other kinds); the render stage drives it at the cut rate."""
        node = self._cutter_nodes.get(self.tool_name)
        if node is not None:
            self.scene.set_pose(node, cutter_pose(self.rig.instruments[self.tool_name], float(open_fraction)))

    def set_aim(self, point_eye_mm: np.ndarray | None, diameter_mm: float = 0.2) -> None:
        """Show the endolaser's aiming beam as a spot of ``diameter_mm`` on the retina about ``point_eye_mm`` (3,),
        eye frame, mm (its direction from the eye centre counts: the spot lies on the retina's sphere), glowing red
        (:data:`AIM_COLOR`) and translucent; None hides it.

        Raises:
            SceneError: a point that is not finite or is the eye centre, a diameter not finite and > 0 or larger than
                the eye's radius.
        """
        node = self.aim_node
        if point_eye_mm is None:
            node.mesh.is_visible = False
            return
        p = np.asarray(point_eye_mm, float).reshape(3) - np.asarray(self.rig.eye_center_mm, float)
        n = float(np.linalg.norm(p))
        d = float(diameter_mm)
        if not (np.all(np.isfinite(p)) and n > 1e-9):
            raise SceneError(f"aiming spot at {np.asarray(point_eye_mm).tolist()}: must be finite, off the eye centre")
        if not (math.isfinite(d) and 0.0 < d <= self.rig.eye_radius_mm):
            raise SceneError(f"aiming spot diameter_mm = {diameter_mm!r}: must be > 0 and at most the eye's radius "
                             f"({self.rig.eye_radius_mm:g} mm)")
        out = p / n
        T = look_along(self._aim_rho * out, -out)  # its -z along -out: +z outward, the cap bending back to -z
        k = 0.5 * d
        T[:3, :3] = T[:3, :3] @ np.diag([k, k, k * k])
        self.scene.set_pose(node, T)  # the eye node's children are centred on the eye centre, as p is
        node.mesh.is_visible = True

    def hide(self, instrument: str) -> None:
        """Hide ``instrument`` until it is posed again."""
        self.posed.discard(instrument)
        self._set_visible(instrument, False)
        self._update_blockers()

    def T_rig_eye(self) -> np.ndarray:
        """The eye's pose now: (4, 4) eye frame -> rig frame, mm (a rotation about the eye centre)."""
        T = self.scene.get_pose(self.nodes["eye"]).copy()
        T[:3, 3] -= T[:3, :3] @ self.rig.eye_center_mm
        return T

    def set_membrane(self, surface: MembraneSurface | Mapping[str, Any] | None, _gl: object = None
                     ) -> MeshUpdate | None:
        """Draw ``surface`` (a :class:`render.tissue.MembraneSurface`, eye frame) in the eye's node; None hides it.

        The node is added on the first call; later calls return the arrays for the renderer to refill it with
        (:meth:`render.stereo.StereoRenderer.set_membrane` does that): the scene holds no GL.

        A mapping is the transition path: a ``SimState.tissue`` dict whose ``vertices`` are in the rig frame, taken
        back to the eye frame with the eye's pose now (:func:`render.tissue.surface_from_rig_tissue`; its topology
        changes when its ``triangles`` do). ``_gl`` is ignored: the old signature's GL context (callers that still
        pass one work unchanged).

        Raises:
            SceneError: see :func:`render.tissue.check_membrane`.
        """
        if isinstance(surface, Mapping):
            surface = self._from_rig_tissue(surface)
        return self._set_sheet("membrane", surface)

    def stain_vitreous(self, stained: bool) -> None:
        """Stain the gel with triamcinolone (its elements' specks drawn from the next :meth:`set_vitreous`) or
        not."""
        self.vitreous.stained = bool(stained)
        if not stained:
            self.vitreous.mesh.is_visible = False

    def set_vitreous(self, gel: GelView | None) -> MeshUpdate | None:
        """The gel now (:class:`render.vitreous.GelView`, eye frame; None: no gel): the specks' arrays for the
        renderer (:meth:`render.stereo.StereoRenderer.set_vitreous`), or None when nothing is drawn."""
        return self.vitreous.update(gel)

    def mark_contact(self, point_eye_mm: np.ndarray, force_n: float) -> None:
        """Paint a contact's damage (whitening, small haemorrhages: :func:`render.damage.paint_contact`) into the
        retina at ``point_eye_mm`` (3,) eye frame mm, for the rest of the session; uploaded before the next frame."""
        paint_contact(self.retina, point_eye_mm, force_n, self.rig.eye_radius_mm)

    def mark_break(self, point_eye_mm: np.ndarray, size_mm: float) -> None:
        """Paint a retinal break of diameter ``size_mm`` at ``point_eye_mm`` (3,) eye frame mm
        (:func:`render.damage.paint_break`)."""
        paint_break(self.retina, point_eye_mm, size_mm, self.rig.eye_radius_mm)

    def set_ilm(self, surface: MembraneSurface | None) -> MeshUpdate | None:
        """Draw the internal limiting membrane ``surface`` (eye frame; None hides it): clear until stained
        (:meth:`stain_ilm`). As :meth:`set_membrane` otherwise."""
        return self._set_sheet("ilm", surface)

    def stain_ilm(self, dye: str | None) -> None:
        """Stain the ILM: ``bbg`` (Brilliant Blue G: blue), ``icg`` (indocyanine green: green) or None (clear),
        from its next update.

        Raises:
            SceneError: an unknown dye.
        """
        self.ilm.set_stain(dye)

    def _set_sheet(self, name: str, surface: MembraneSurface | None) -> MeshUpdate | None:
        import pyrender

        layer = self.membrane if name == "membrane" else self.ilm
        node = self.membrane_node if name == "membrane" else self.ilm_node
        if surface is None:
            if node is not None:
                node.mesh.is_visible = False
            layer.shadow_mesh.is_visible = False
            return None
        if node is None:
            mesh = layer.build(surface)
            T = np.eye(4)
            T[:3, 3] = -self.rig.eye_center_mm
            node = self._add(pyrender.Node(name=name, mesh=mesh, matrix=T), self.nodes["eye"])
            if name == "membrane":
                self.membrane_node = node
            else:
                self.ilm_node = node
            return None
        return layer.update(surface)

    def _from_rig_tissue(self, tissue: Mapping[str, Any]) -> MembraneSurface:
        triangles = tissue.get("triangles")
        last = self._rig_tissue
        if last is None:
            topology = 0
        elif triangles is last[0] or np.array_equal(triangles, last[0]):
            topology = last[1]
        else:
            topology = last[1] + 1
        self._rig_tissue = (triangles, topology)
        return surface_from_rig_tissue(tissue, self.T_rig_eye(), topology)

    def use_camera(self, name: str) -> None:
        """Make ``camera/<name>`` (``left``, ``right`` or an added view) the one that renders.

        Raises:
            SceneError: no such view.
        """
        node = self.nodes.get(f"camera/{name}")
        if node is None or node.camera is None:
            raise SceneError(f"view {name!r}: none of that name ({', '.join(self.views)})")
        self.scene.main_camera_node = node
