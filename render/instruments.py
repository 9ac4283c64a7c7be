"""Instrument meshes: light pipe, vitrector (with its cutting port), forceps (with jaws that open), endolaser probe
(a straight shaft ending in its polished fibre).

Each instrument is built in its own frame, mm: the tip at the origin, ``+z`` along the instrument axis (from the
trocar towards the tip), so the shaft runs along ``-z``; ``+x`` is the plane in which the forceps jaws open. Its
pose in the rig frame is :func:`tip_pose` of the tracked tip and axis. The shaft is ``length_mm`` long, then the hand
piece (outside the eye).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mechanical.rig import InstrumentSpec
from render.errors import SceneError

JAW_MAX_ANGLE_RAD = math.radians(18.0)  # each forceps jaw, fully open, from the axis
STEEL = (0.78, 0.78, 0.80, 1.0)
HANDPIECE = (0.16, 0.17, 0.19, 1.0)
PORT = (0.03, 0.03, 0.03, 1.0)
FIBRE = (0.86, 0.9, 0.94, 1.0)  # the endolaser's polished silica fibre, a pale glassy grey
FIBRE_LENGTH_MM = 0.3  # the bare fibre standing out of the probe's shaft at its tip
FIBRE_RADIUS = 0.7  # the fibre's radius over the shaft's (a 23/25 G probe's cladded fibre fills most of its bore)


def tip_pose(tip_mm: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """4x4 pose (rig <- instrument) putting the instrument's tip at ``tip_mm`` (3,) with its ``+z`` along ``axis``.

    The roll about the axis is not tracked; ``+x`` is chosen perpendicular to the axis and to the rig's ``+z``
    (or ``+y`` when the axis is vertical), so the jaws open in a plane containing the axis and the vertical.

    Raises:
        SceneError: a non-finite tip or axis, or a zero axis.
    """
    tip = np.asarray(tip_mm, dtype=float)
    a = np.asarray(axis, dtype=float)
    n = float(np.linalg.norm(a))
    if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(a))) or n < 1e-9:
        raise SceneError(f"instrument pose: tip {tip.tolist()} and axis {a.tolist()} must be finite, axis non-zero")
    z = a / n
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, ref)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = tip
    return T


@dataclass
class Part:
    """A piece of an instrument: plain arrays in the instrument frame (mm) and its material."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    rgba: tuple[float, float, float, float]
    metallic: float = 0.0
    roughness: float = 0.5
    emissive: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _from_trimesh(m, rgba, metallic=0.0, roughness=0.5, emissive=(0.0, 0.0, 0.0)) -> Part:
    return Part(np.asarray(m.vertices, float), np.asarray(m.vertex_normals, float), np.asarray(m.faces),
                rgba, metallic, roughness, emissive)


def _tube(z0: float, z1: float, radius: float, sections: int = 24, cap0: bool = True):
    """A closed cylinder along z from ``z0`` to ``z1`` (sharp edges: separate cap vertices)."""
    import trimesh

    m = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=sections)
    m.apply_translation([0.0, 0.0, (z0 + z1) / 2.0])
    # Unmerge so caps get their own flat normals and the side smooth ones.
    m = m.copy()
    m.merge_vertices()
    side = np.abs(m.face_normals[:, 2]) < 0.5
    sm = m.submesh([np.flatnonzero(side)], append=True)
    caps = m.submesh([np.flatnonzero(~side)], append=True)
    caps.unmerge_vertices()
    if not cap0:
        keep = caps.triangles_center[:, 2] > (z0 + z1) / 2.0
        caps = caps.submesh([np.flatnonzero(keep)], append=True)
    return trimesh.util.concatenate([sm, caps])


def _shaft(spec: InstrumentSpec, start_mm: float = 0.0) -> list[Part]:
    import trimesh

    shaft = _tube(-spec.length_mm, -start_mm, spec.radius_mm)
    hand = trimesh.creation.cylinder(radius=2.2 * spec.radius_mm * 3.0, height=14.0, sections=32)
    hand.apply_translation([0.0, 0.0, -spec.length_mm - 7.0])
    cone = trimesh.creation.cone(radius=2.2 * spec.radius_mm * 3.0, height=5.0, sections=32)
    cone.apply_translation([0.0, 0.0, -spec.length_mm])
    return [_from_trimesh(shaft, STEEL, 0.85, 0.32), _from_trimesh(trimesh.util.concatenate([hand, cone]), HANDPIECE,
                                                                   0.0, 0.6)]


def light_pipe_parts(spec: InstrumentSpec) -> list[Part]:
    """The light pipe: the shaft, its hand piece, and the glowing fibre end at the tip."""
    import trimesh

    parts = _shaft(spec, start_mm=0.0)
    glow = trimesh.creation.cylinder(radius=0.8 * spec.radius_mm, height=0.02, sections=24)
    glow.apply_translation([0.0, 0.0, 0.011])
    parts.append(_from_trimesh(glow, (1.0, 1.0, 1.0, 1.0), 0.0, 1.0, emissive=(1.0, 0.97, 0.9)))
    return parts


def endolaser_parts(spec: InstrumentSpec) -> list[Part]:
    """The endolaser probe: a straight shaft (no jaws, no port) ending ``FIBRE_LENGTH_MM`` short of the tip, its hand
    piece, and the polished fibre (glassy, smooth, ``FIBRE_RADIUS`` of the shaft's radius) from there to the tip,
    whose flat face is the tip (the beam leaves it along ``+z``)."""
    parts = _shaft(spec, start_mm=FIBRE_LENGTH_MM)
    fibre = _tube(-FIBRE_LENGTH_MM - 0.01, 0.0, FIBRE_RADIUS * spec.radius_mm, cap0=False)
    parts.append(_from_trimesh(fibre, FIBRE, 0.1, 0.08))
    return parts


def vitrector_parts(spec: InstrumentSpec) -> list[Part]:
    """The vitrector: a closed-end shaft with its cutting port (a dark window on the side, ``port_offset_mm`` from
    the tip to the port's near edge, facing ``+x``)."""
    import trimesh

    parts = _shaft(spec)
    r = spec.radius_mm
    length = port_length_mm(spec)
    port = trimesh.creation.box(extents=[0.05, 1.1 * r, length])
    port.apply_translation([r - 0.015, 0.0, -spec.port_offset_mm - length / 2.0])
    parts.append(_from_trimesh(port, PORT, 0.0, 0.9))
    return parts


def port_length_mm(spec: InstrumentSpec) -> float:
    """The cutting port's length along the shaft, mm."""
    return 0.35 * spec.radius_mm / 0.32


def vitrector_cutter(spec: InstrumentSpec) -> Part:
    """The vitrector's inner cutter as seen through the port: a steel sliver over the port's window (in the
    instrument frame with the port closed); :func:`cutter_pose` slides it back to open the port."""
    import trimesh

    r = spec.radius_mm
    length = port_length_mm(spec)
    blade = trimesh.creation.box(extents=[0.04, 1.15 * r, length])
    blade.apply_translation([r - 0.002, 0.0, -spec.port_offset_mm - length / 2.0])
    return _from_trimesh(blade, STEEL, 0.85, 0.3)


def cutter_pose(spec: InstrumentSpec, open_fraction: float) -> np.ndarray:
    """The cutter's pose (instrument <- closed cutter), a 4x4: slid back along ``-z`` by ``open_fraction`` (0
    closed .. 1 open) of the port's length and sunk into the shaft, so an open port shows its dark window.

    Raises:
        SceneError: ``open_fraction`` outside [0, 1] or not finite.
    """
    if not (math.isfinite(open_fraction) and 0.0 <= open_fraction <= 1.0):
        raise SceneError(f"port opening {open_fraction}: must be in [0, 1]")
    T = np.eye(4)
    T[2, 3] = -open_fraction * (port_length_mm(spec) + 0.02)
    T[0, 3] = -0.06 if open_fraction >= 1.0 else 0.0  # fully open: inside the shaft, out of sight
    return T


def forceps_parts(spec: InstrumentSpec) -> tuple[list[Part], list[Part]]:
    """The forceps: (the shaft ending at the jaws' hinge, ``jaw_length_mm`` behind the tip; the two jaws).

    Each jaw is built in its hinge frame: hinge at the origin, the jaw along ``+z`` to ``jaw_length_mm``, the
    upper one on ``+x``; :func:`jaw_poses` places them for an opening.
    """
    import trimesh

    r, L = spec.radius_mm, spec.jaw_length_mm
    parts = _shaft(spec, start_mm=L)
    jaws = []
    for side in (1.0, -1.0):
        jaw = trimesh.creation.box(extents=[0.9 * r, 1.6 * r, L])
        # Tapered: bring the far end in (the tips meet on the axis when closed).
        v = jaw.vertices.copy()
        far = v[:, 2] > 0
        v[far, 1] *= 0.45
        v[:, 0] += side * 0.45 * r
        v[far, 0] = side * np.clip(np.abs(v[far, 0]) * 0.55, 0.0, None)
        v[:, 2] += L / 2.0
        jaw = trimesh.Trimesh(v, jaw.faces, process=False)
        jaw.fix_normals()
        jaw.unmerge_vertices()
        jaws.append(_from_trimesh(jaw, STEEL, 0.85, 0.3))
    return parts, jaws


def jaw_poses(spec: InstrumentSpec, opening: float) -> list[np.ndarray]:
    """Poses (instrument <- hinge) of the two jaws for ``opening`` 0 (closed) .. 1 (open), each a 4x4.

    Raises:
        SceneError: ``opening`` outside [0, 1] or not finite.
    """
    if not (math.isfinite(opening) and 0.0 <= opening <= 1.0):
        raise SceneError(f"jaw opening {opening}: must be in [0, 1]")
    out = []
    for side in (1.0, -1.0):
        a = side * opening * JAW_MAX_ANGLE_RAD
        T = np.eye(4)
        T[:3, :3] = [[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]]
        T[2, 3] = -spec.jaw_length_mm
        out.append(T)
    return out
