"""The instruments in the eye, shared by every tissue: one :class:`Instrument` a trocar, uploaded once a tick.

Everything is in the ``eye`` frame (origin at the eye's centre, mm): the tissues are attached to the eyeball, so the
instruments are brought into it (the loop's pose stage does that) and every tissue reads the same device arrays of
:class:`Instruments`: each shaft as a capsule, each tip (where forceps jaws close), each vitrector port and its
suction. What an instrument does to a tissue (which nodes the jaws hold, how hard suction pulls on it) is the
tissue's own business.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import warp as wp

from biomech.errors import StepError
from mechanical.rig import TROCARS

__all__ = ["INSTRUMENT_KINDS", "SLOTS", "Instrument", "Instruments"]

# An endolaser probe is a shaft alone to the tissues: it neither grasps nor sucks (its laser: ocusim.stages.endolaser)
INSTRUMENT_KINDS = ("light_pipe", "vitrector", "forceps", "endolaser")

# The order of the trocars in the device arrays. Contact pushes a node out of the shafts one after another in this
# order, so it is part of the result: the tool's shaft first (TROCARS lists the light's first), as the membrane has
# always done (bit for bit).
SLOTS = tuple(reversed(TROCARS))


def _floats(v) -> list[float]:
    """A 3-vector's coordinates as Python floats (an array's through ``tolist``, the fast way out of numpy)."""
    return np.asarray(v, dtype=np.float64).tolist()


@dataclass(frozen=True)
class Instrument:
    """One instrument in the eye, eye frame.

    Attributes:
        kind: ``light_pipe``, ``vitrector``, ``forceps`` or ``endolaser``.
        tip_mm: (3,) tip, mm. axis: (3,) unit vector from the trocar towards the tip.
        radius_mm: shaft radius, mm. length_mm: shaft length from the tip, mm.
        jaw_opening: forceps, 0 closed .. 1 open. jaw_length_mm: forceps jaw length, mm.
        port_offset_mm: vitrector port distance from the tip, mm. suction: vitrector suction, 0 .. 1.
    """

    kind: str
    tip_mm: np.ndarray
    axis: np.ndarray
    radius_mm: float
    length_mm: float
    jaw_opening: float = 1.0
    jaw_length_mm: float = 0.0
    port_offset_mm: float = 0.0
    suction: float = 0.0

    def check(self, what: str) -> None:
        """Raise :class:`~biomech.errors.StepError` (starting with ``what``) for a non-finite or impossible pose."""
        self._pose(what)

    def _pose(self, what: str) -> tuple[list[float], list[float]]:
        """:meth:`check`'s work; the tip and axis as Python floats (plain Python on the three coordinates: a tick
        checks every instrument, and numpy's calls on 3-vectors cost more than the arithmetic)."""
        if np.shape(self.tip_mm) != (3,) or np.shape(self.axis) != (3,):
            tip, axis = np.asarray(self.tip_mm, float), np.asarray(self.axis, float)
            raise StepError(f"{what}: tip and axis must be 3-vectors, got shapes {tip.shape}, {axis.shape}")
        tx, ty, tz = _floats(self.tip_mm)
        ax, ay, az = _floats(self.axis)
        isfinite = math.isfinite
        if not (isfinite(tx) and isfinite(ty) and isfinite(tz) and isfinite(ax) and isfinite(ay) and isfinite(az)
                and isfinite(self.radius_mm) and isfinite(self.length_mm) and isfinite(self.jaw_opening)
                and isfinite(self.suction)):
            raise StepError(f"{what}: pose is not finite (tip {[tx, ty, tz]}, axis {[ax, ay, az]}, "
                            f"jaw {self.jaw_opening}, suction {self.suction})")
        if abs(math.sqrt(ax * ax + ay * ay + az * az) - 1.0) > 1e-3:
            raise StepError(f"{what}: axis {[ax, ay, az]} is not a unit vector")
        if self.kind not in INSTRUMENT_KINDS:
            raise StepError(f"{what}: kind {self.kind!r} is not one of {', '.join(INSTRUMENT_KINDS)}")
        return [tx, ty, tz], [ax, ay, az]


class Instruments:
    """The instruments of one tick on one Warp device, in one buffer that :meth:`set` writes and uploads once.

    Slot ``c`` is trocar ``SLOTS[c]``. A trocar with no instrument has a shaft radius of 0 and no suction.

    Args:
        device: Warp device, ``cpu`` or ``cuda[:i]``.

    Attributes:
        slots: the trocar names, in slot order (:data:`SLOTS`).
        shaft_a, shaft_b: (T,) vec3 mm, each shaft's capsule axis (``a`` the end in the eye, ``b`` the hand end). A
            forceps' capsule starts ``max(jaw_length_mm, jaw_clearance_mm)`` behind its tip, so that the shaft does
            not push away what its jaws hold.
        shaft_radius: (T,) float mm; 0 for a trocar with no instrument.
        tip: (T,) vec3 mm, each instrument's tip (where forceps jaws close).
        port: (T,) vec3 mm, each vitrector's port (``port_offset_mm`` behind its tip; 0 for other kinds).
        suction: (T,) float64, each vitrector's suction 0..1 (0 for other kinds). Float64 so that a tissue's pull
            (its own force at full suction times this) rounds once, as a product of the host's doubles would.
        jaw_clearance_mm: how far behind a forceps' tip its capsule starts at least, mm (the world sets it to the
            largest grasp radius of its tissues).
        host: trocar -> the :class:`Instrument` of the last :meth:`set` (None: none in that trocar).
    """

    def __init__(self, device="cpu"):
        self.device = wp.get_device(device)
        self.slots = SLOTS
        t = len(SLOTS)
        self.jaw_clearance_mm = 0.0
        self.host: dict[str, Instrument | None] = dict.fromkeys(SLOTS)
        # one float32 buffer: shaft_a, shaft_b, tip, port (3T words each), shaft_radius (T), padding to 8 bytes,
        # suction (T float64): the host writes it in place and one copy uploads it (none on the CPU, where the
        # device's memory is the host's)
        words = 13 * t + (13 * t) % 2 + 2 * t
        d = self.device
        self._buf = wp.zeros(words, dtype=wp.float32, device=d)
        # pageable, not pinned, on purpose: a copy from pageable memory returns once the source has been read, so the
        # next tick may rewrite it while the GPU still runs this one (from pinned memory the copy is asynchronous)
        self._stage = self._buf if d.is_cpu else wp.zeros(words, dtype=wp.float32, device="cpu")
        self._host = self._stage.numpy()  # a view, no copy

        def view(word: int, dtype, n: int) -> wp.array:
            return wp.array(ptr=self._buf.ptr + 4 * word, dtype=dtype, shape=(n,), device=d, copy=False)

        self.shaft_a, self.shaft_b = view(0, wp.vec3, t), view(3 * t, wp.vec3, t)
        self.tip, self.port = view(6 * t, wp.vec3, t), view(9 * t, wp.vec3, t)
        self.shaft_radius = view(12 * t, wp.float32, t)
        s64 = 13 * t + (13 * t) % 2
        self.suction = view(s64, wp.float64, t)
        h = self._host
        self._h_suction = h[s64:s64 + 2 * t].view(np.float64)

    def slot(self, trocar: str) -> int:
        """The slot of ``trocar``.

        Raises:
            StepError: not one of :data:`SLOTS`.
        """
        try:
            return self.slots.index(trocar)
        except ValueError:
            raise StepError(f"trocar {trocar!r}: not one of {', '.join(self.slots)}") from None

    def set(self, instruments: Mapping[str, Instrument | None]) -> None:
        """Check the instruments of this tick (trocar -> instrument, eye frame; a trocar absent or None has none),
        write them into the buffer and upload it.

        Raises:
            StepError: an unknown trocar, or a non-finite or impossible pose (the message starts with the trocar).
        """
        poses = {}  # each instrument's tip and axis as floats, checked
        for name, ins in instruments.items():
            self.slot(name)
            if ins is not None:
                poses[name] = ins._pose(name)
        # every slot's words in plain Python (the same double arithmetic as numpy's on 3-vectors, so the same
        # float32 words), then written into the buffer at once
        t = len(self.slots)
        a, b, tip, port = [0.0] * (3 * t), [0.0] * (3 * t), [0.0] * (3 * t), [0.0] * (3 * t)
        radius, suction = [0.0] * t, [0.0] * t
        for c, name in enumerate(self.slots):
            ins = instruments.get(name)
            self.host[name] = ins
            if ins is None:
                continue
            p, u = poses[name]
            k = 3 * c
            tip[k:k + 3] = a[k:k + 3] = p
            length = float(ins.length_mm)
            b[k:k + 3] = [p[i] - length * u[i] for i in range(3)]
            radius[c] = ins.radius_mm
            if ins.kind == "forceps":
                back = float(max(ins.jaw_length_mm, self.jaw_clearance_mm))
                a[k:k + 3] = [p[i] - back * u[i] for i in range(3)]
            elif ins.kind == "vitrector":
                suction[c] = min(max(ins.suction, 0.0), 1.0)
                offset = float(ins.port_offset_mm)
                port[k:k + 3] = [p[i] - offset * u[i] for i in range(3)]
        self._host[:13 * t] = a + b + tip + port + radius
        self._h_suction[:] = suction
        if not self.device.is_cpu:
            wp.copy(self._buf, self._stage)
