"""The result record every benchmark returns (DESIGN.md, Benchmark output), the machine it ran on, and the verdict.

A result is a JSON-ready dict::

    {"case": str, "metric": str, "value": float, "unit": str, "target": float | None, "better": "lower" | "higher",
     "seed": str (optional: the seed paper's figure),
     "reference": {"name": str, "value": float} (optional), "ratio": float, "ratio_target": float | None}

A CPU budget is judged against a reference measured in the same run on the same input (:func:`with_reference`):
``ratio`` is how many times better ours is than the reference (reference / ours for a figure where lower is better,
ours / reference where higher is), so a ratio is always "higher is better", and ``ratio_target`` is what
:func:`meets` judges. ``target`` stays the absolute budget of DESIGN.md's table, what the ratio means on a quiet
machine of the faster kind. A reference that cannot run here (a package not installed) leaves ``ratio`` None and
says why in ``reference["unavailable"]``; such a result does not meet its target.
"""

from __future__ import annotations

import math
import os
import platform

__all__ = ["BETTER", "machine", "meets", "result", "with_reference", "reference_unavailable"]

BETTER = ("lower", "higher")


def machine() -> str:
    """``N cores, CPU model, Python X.Y.Z`` of this machine."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {model}, Python {platform.python_version()}"


def result(case: str, metric: str, value: float, unit: str, target: float | None, better: str,
           seed: str | None = None) -> dict:
    """One benchmark result.

    Args:
        case: what was measured (size, mode), e.g. ``"1500 nodes, implicit"``.
        metric: the quantity, unit in the name where it helps, e.g. ``"wall_ms_per_sim_ms"``.
        value: the measured figure, in ``unit``.
        unit: the figure's unit (``"ms"``, ``"1/s"``, ``"mm"``, ``"bool"`` ...).
        target: the budget, in ``unit``, or None where there is none.
        better: ``"lower"`` or ``"higher"``: which way the figure improves.
        seed: the seed paper's figure for the same thing, as text, if any.

    Raises:
        ValueError: ``better`` is neither ``"lower"`` nor ``"higher"``.
    """
    if better not in BETTER:
        raise ValueError(f"better: expected 'lower' or 'higher', got {better!r}")
    out = {"case": case, "metric": metric, "value": float(value), "unit": unit,
           "target": None if target is None else float(target), "better": better}
    if seed:
        out["seed"] = seed
    return out


def with_reference(res: dict, name: str, value: float, ratio_target: float | None) -> dict:
    """``res`` with the reference measured beside it (same run, same input, same unit) and the ratio.

    Args:
        res: a :func:`result`.
        name: what the reference is, e.g. ``"stock pyrender OffscreenRenderer"``.
        value: the reference's figure for the same metric, in ``res["unit"]``.
        ratio_target: the ratio that meets the budget (ours at least this many times better), or None.

    Returns:
        ``res`` with ``reference``, ``ratio`` (reference / ours where lower is better, ours / reference where higher
        is better) and ``ratio_target`` added.

    Raises:
        ValueError: a figure that is not finite and positive (no ratio can be formed).
    """
    ours, ref = res["value"], float(value)
    if not (math.isfinite(ours) and ours > 0 and math.isfinite(ref) and ref > 0):
        raise ValueError(f"{res['case']}: a ratio needs finite positive figures, got ours {ours}, reference {ref}")
    ratio = ref / ours if res["better"] == "lower" else ours / ref
    return {**res, "reference": {"name": name, "value": ref}, "ratio": ratio,
            "ratio_target": None if ratio_target is None else float(ratio_target)}


def reference_unavailable(res: dict, name: str, why: str, ratio_target: float | None) -> dict:
    """``res`` for a reference that cannot run here: ``ratio`` None and ``reference["unavailable"]`` saying why."""
    return {**res, "reference": {"name": name, "value": None, "unavailable": why}, "ratio": None,
            "ratio_target": None if ratio_target is None else float(ratio_target)}


def meets(res: dict) -> bool:
    """Whether a result meets its budget.

    A result with a ``ratio_target`` is judged on its ratio to the reference (a missing reference fails); otherwise
    on ``value`` against ``target`` in the direction of ``better``. A result with neither target meets it.
    """
    if res.get("ratio_target") is not None:
        return res.get("ratio") is not None and res["ratio"] >= res["ratio_target"]
    if res.get("target") is None:
        return True
    if res["better"] == "lower":
        return res["value"] <= res["target"]
    return res["value"] >= res["target"]
