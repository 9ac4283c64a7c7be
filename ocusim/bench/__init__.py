"""Benchmarks (``ocusim bench NAME``): each returns the JSON object of DESIGN.md, Benchmark output.

One module per benchmark, each with ``bench(quick, device, log) -> list[dict]``: :mod:`ocusim.bench.tracking`,
:mod:`ocusim.bench.membrane`, :mod:`ocusim.bench.render`, :mod:`ocusim.bench.vitreous`. The result record, the
machine's description and the verdict are in :mod:`ocusim.bench.report`, which they all import; this module imports a
benchmark only when it runs, so ``import ocusim.bench`` stays light and nothing imports back into it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from ocusim.bench.report import machine, meets, reference_unavailable, result, with_reference

__all__ = ["BENCHMARKS", "run", "meets", "machine", "result", "with_reference", "reference_unavailable"]

BENCHMARKS = ("tracking", "membrane", "render", "vitreous", "live", "laser")


def run(name: str, quick: bool = False, device: str = "cpu", log: Callable[[str], None] = lambda m: None) -> dict:
    """Run benchmark ``name`` and return its report.

    Args:
        name: one of :data:`BENCHMARKS`.
        quick: the smallest sizes only (under a minute each).
        device: ``"cpu"`` or ``"cuda"``: where the device paths run (GPU cases only on ``"cuda"``).
        log: called with a line of progress now and then.

    Returns:
        ``{"benchmark": name, "machine": str, "device": device, "quick": bool, "results": [result, ...]}``; each
        result as in :mod:`ocusim.bench.report` (``ocusim bench`` adds the version, the start time and the
        command).

    Raises:
        ValueError: an unknown benchmark name.
    """
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r} (known: {', '.join(BENCHMARKS)})")
    module = importlib.import_module(f"ocusim.bench.{name}")
    return {"benchmark": name, "machine": machine(), "device": device, "quick": bool(quick),
            "results": module.bench(quick, device, log)}
