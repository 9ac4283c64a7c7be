"""``ocusim bench NAME``: a benchmark, a readable table on stderr and one JSON object as stdout's last line."""

from __future__ import annotations

import argparse
import json
import textwrap
import time

__all__ = ["add_parser", "run"]

BENCHMARKS = ("tracking", "membrane", "render", "vitreous", "live", "laser")
# what each measures (its module's docstring has the details: ocusim/bench/NAME.py)
WHAT = {
    "tracking": "accuracy on the virtual rig against the truth and maximum likelihood; frames/s from centroid "
                "streams\n            (live and batched), from MCAP, from images; webcam rates (30, 60, 250 Hz) "
                "with fast moves",
    "membrane": "wall time per simulated ms at 1,500 / 10k / 100k nodes for each integrator; their stable "
                "stiffness range",
    "render": "stereo frames/s of the microscope view at 640x480, 800x600, 1280x1024 per eye, with every "
              "effect on;\n            where the time goes (each optimisation taken back in turn)",
    "vitreous": "a full tick of the ChainMail gel at 32³, 64³, 128³; the membrane and gel coupled;\n            "
                "parallel against serial kernels",
    "live": "ocusim run --emulate end to end: real-time ratio, input to frame (median, p99), first frame;\n"
            "            the link's parsing rate",
    "laser": "a shot's burn computed and written (ms); the thermal model against finite differences;\n"
             "            the slit-lamp view's frames/s",
}


def add_parser(sub) -> None:
    """Register ``ocusim bench``."""
    bench = sub.add_parser("bench", help="benchmarks, printing JSON",
                           description=textwrap.fill(
                               "Run a benchmark: a readable table on stderr (each result against its target, where it "
                               "has one), one JSON object as the last line of stdout (DESIGN.md, Benchmark output: "
                               "the benchmark, ocusim's version, when it started, the command, the machine, the "
                               "device and the results).", 100),
                           epilog="benchmarks:\n" + "\n".join(f"  {n:<9} {what}" for n, what in WHAT.items()),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_argument("name", choices=BENCHMARKS, metavar="NAME", help="what to measure: " + ", ".join(BENCHMARKS)
                       + " (below)")
    bench.add_argument("--quick", action="store_true",
                       help="the smallest sizes and fewest repeats, for a check rather than a figure to quote")
    bench.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="device for the batch paths")


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim bench``."""
    from rich.console import Console
    from rich.table import Table

    from ocusim import bench
    from ocusim.commands.common import VERSION, check_device

    if args.device != "cpu":
        check_device(args.device, f"--device {args.device}")
    console = Console(stderr=True, width=150)
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    report = bench.run(args.name, quick=args.quick, device=args.device,
                       log=lambda msg: console.print(f"[dim]{msg}[/]"))
    report = {"benchmark": report.pop("benchmark"), "ocusim": VERSION, "started_utc": started,
              "command": " ".join(["ocusim", *argv]), **report}
    table = Table(title=f"bench {report['benchmark']} ({report['machine']}, {report['device']})",
                  title_justify="left")
    for col in ("case", "metric", "value", "unit", "target", "ratio", "ok"):
        table.add_column(col, justify="left" if col in ("case", "metric") else "right")
    for r in report["results"]:
        ok = "" if r.get("target") is None else ("yes" if bench.meets(r) else "NO")
        ratio = "" if r.get("ratio") is None else f"{r['ratio']:.3g}"
        table.add_row(r["case"], r["metric"], f"{r['value']:.4g}", r["unit"],
                      "" if r.get("target") is None else f"{r['target']:g}", ratio, ok)
    console.print(table)
    print(json.dumps(report))
    return 0
