"""``ocusim session info FILE`` and ``ocusim session replay FILE [--check]``: a live run's session file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mechanical.settings import plural
from ocusim.commands.common import EXIT_USAGE, CliError, check_input_file, cuda_device_count, exit_code_for

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """Register ``ocusim session``."""
    p = sub.add_parser("session", help="a session file: what it holds, and its replay",
                       description="Read a session file written by `ocusim run`: `info` says what it holds and "
                                   "whether its checksums hold; `replay` re-runs it deterministically, in the window "
                                   "like a tape (space pause, RIGHT/LEFT seek 5 s, UP/DOWN speed, PERIOD one frame, "
                                   "ESCAPE quit) or headless with --check, comparing what it recomputes (events, "
                                   "the tissue's checksums) with what was recorded: exit 0 when equal, 1 naming "
                                   "the first difference.")
    verbs = p.add_subparsers(dest="verb", metavar="info|replay", required=True)
    info = verbs.add_parser("info", help="what a session file holds, and whether it is intact",
                            description="Print what a session file holds (its mode, exposures or slit-lamp settings, "
                                        "duration, channels, events, attachments, input-to-frame latency) and how "
                                        "much of it its checksums prove; exit 1 naming what is wrong with a file "
                                        "cut off, damaged or tampered with (everything it could read is printed "
                                        "first).")
    info.add_argument("file", type=Path, metavar="FILE.mcap", help="the session file (`ocusim run --session`)")
    info.add_argument("--json", action="store_true", help="print it as JSON on stdout")
    rep = verbs.add_parser("replay", help="re-run a session (window, or headless with --check)",
                           description="Re-run a session from its file alone (its rig, camera models and "
                                       "configuration attached). In the window like a tape (space pause/play, "
                                       "RIGHT/LEFT seek 5 s, UP/DOWN speed, PERIOD one frame while paused, ESCAPE "
                                       "quit), or headless with --check: every event the replay recomputes and "
                                       "every tissue checksum compared with the recording, exit 0 when equal, 1 "
                                       "naming the first difference. --speed and --window are the window's, "
                                       "--config and --json only with --check; an option that does not apply is "
                                       "refused (exit 2).")
    rep.add_argument("file", type=Path, metavar="FILE.mcap", help="the session file (`ocusim run --session`)")
    rep.add_argument("--check", action="store_true", help="headless: compare the replay with the recording")
    rep.add_argument("--speed", type=float, metavar="X",
                     help="without --check: replay speed in the window, 1/16..16 (default 1)")
    rep.add_argument("--window", choices=["side_by_side", "two"],
                     help="without --check: the window's layout (default side_by_side)")
    rep.add_argument("--config", type=Path, metavar="C.toml",
                     help="with --check: a configuration overlaid on the attached one (the "
                          "same inputs through other settings: where does it depart?)")
    rep.add_argument("--json", action="store_true", help="with --check: print the result as JSON on stdout")
    rep.add_argument("--exit-at-end", action="store_true",
                     help="without --check: end at the end of the file instead of holding its last frame, paused, "
                          "until a seek back, ESCAPE or the window's close (for scripts)")
    rep.add_argument("--quiet", action="store_true", help="no status lines")


def _refuse_what_does_not_apply(args: argparse.Namespace) -> None:
    """Refuse an option of ``session replay`` that the chosen way of replaying would ignore without a word.

    Raises:
        CliError: ``--config`` or ``--json`` without ``--check``; ``--speed``, ``--window`` or ``--exit-at-end`` with
            it; exit 2.
    """
    if args.check:
        for option, value in (("--speed", args.speed), ("--window", args.window),
                              ("--exit-at-end", args.exit_at_end or None)):
            if value is not None:
                raise CliError(f"{option}: only without --check (in the window)", EXIT_USAGE)
        return
    for option, value in (("--config", args.config), ("--json", args.json or None)):
        if value is not None:
            raise CliError(f"{option}: only with --check", EXIT_USAGE)


def run(args: argparse.Namespace, argv: list[str]) -> int:
    """Run ``ocusim session``."""
    from rich.console import Console

    console = Console(stderr=True)
    if args.verb == "replay":
        _refuse_what_does_not_apply(args)
    check_input_file(None, args.file)  # named by itself, as the other commands name a file
    if args.verb == "info":
        return _info(args, Console())  # the report on stdout, as stream info's (to pipe into grep or less)
    speed = 1.0 if args.speed is None else args.speed
    if not 1 / 16 <= speed <= 16:
        raise CliError(f"--speed {speed:g}: out of range: must be in [1/16, 16]", EXIT_USAGE)
    cuda_device_count()  # Warp started quietly before the replayed tissues need it (see its docstring)
    if args.check:
        from ocusim.session_replay import check_session

        check_input_file("--config", args.config)
        exercise = _ExerciseReplay()
        from ocusim.commands.common import sim_progress

        # a long session's check takes a while: its progress, on a terminal only (sim_progress: elsewhere the bar's
        # end left a blank line above the one-line result that scripts read)
        with sim_progress(console, args.quiet) as bar:
            task = bar.add_task(f"check {args.file.name}", total=1.0)  # the length, from the first call
            res = check_session(args.file, config=args.config, extra_stages=exercise.stages,
                                progress=lambda done, total: bar.update(task, completed=done, total=total))
        if res.equal and res.stopped_by is None:  # a score is the whole run's: none to compare when cut short
            res.difference = exercise.compare_scores()
            res.equal = res.difference is None
        res.notes += exercise.notes
        # cut short by a signal: no verdict, unless a difference was found before it (a verdict all the same)
        verdict = res.equal if res.stopped_by is None or res.difference is not None else None
        out = {"file": str(args.file), "equal": verdict,
               "difference": res.difference,
               "events_compared": res.events_compared, "tissue_compared": res.tissue_compared,
               "simulated_s": round(res.simulated_s, 6), "recorded_to_s": round(res.recorded_to_s, 6),
               "wall_s": round(res.wall_s, 3), "notes": res.notes, "final_tissue": res.final_tissue,
               "stopped_by": res.stopped_by, "stop_sender": res.stop_sender,
               # a cut-off file (a killed run): proven and compared up to where, and what was left out after it
               "cut_off": None if res.uncompared is None else res.uncompared.to_json()}
        if args.json:
            print(json.dumps(out))
        if res.stopped_by is not None:
            return _stopped(console, args.file, res)
        if res.equal:
            left = res.uncompared
            if left is None:
                console.print(f"{args.file}: the replay equals the recording: {_compared(res)} over "
                              f"{res.simulated_s:.3f} s")
            else:  # cut off: only what the checksums prove is compared
                proven = ("" if left.proven_to_s is None else
                          f" (its checksums prove the file to t = {left.proven_to_s:.3f} s)")
                console.print(f"{args.file}: cut off: the replay equals the recording up to t = "
                              f"{left.compared_to_s:.3f} s, its last tissue checksum that its checksums prove"
                              f"{proven}: {_compared(res)}; "
                              f"{left.describe()}", markup=False, highlight=False, soft_wrap=True)
            for note in res.notes:
                console.print(f"note: {note}")
            return 0
        raise CliError(f"{args.file}: the replay differs from the recording: {res.difference}")
    from ocusim.session_replay import TAPE_KEYS, replay_session

    if not args.quiet:
        console.print(f"keys: {TAPE_KEYS}")
    reached = replay_session(args.file, args.window or "side_by_side", speed, hold_at_end=not args.exit_at_end,
                             say=None if args.quiet else (lambda line: console.print(line)))
    console.print(f"replayed to {reached:.3f} s")
    return 0


def _compared(res) -> str:
    """What a check compared: ``N events and M tissue checksums``, each in its number."""
    from mechanical.settings import plural

    return f"{plural(res.events_compared, 'event')} and {plural(res.tissue_compared, 'tissue checksum')}"


def _stopped(console, path: Path, res) -> int:
    """Say that a signal cut the check short, where, and what it compared up to there (no verdict on the rest); the
    exit code, 128 + the signal's number, or 1 where a difference was found before the stop (the check failed: a
    harness must not read it as a mere interruption)."""
    from ocusim.interrupts import stop_phrase
    from ocusim.session import signal_of

    signum = signal_of(res.stopped_by)
    at = (f"{stop_phrase(signum, res.stop_sender)} at t = {res.simulated_s:.3f} s of {res.recorded_to_s:.3f} s: "
          f"{path}")
    if res.difference is not None:  # found before the stop: a difference all the same
        console.print(f"{at}: before it, the replay differs from the recording: {res.difference}", markup=False,
                      highlight=False)
        return 1
    console.print(f"{at}: the replay equals the recording up to there ({_compared(res)}); not checked after it",
                  markup=False, highlight=False)
    return exit_code_for(res.stopped_by)


def _info(args: argparse.Namespace, console) -> int:
    from ocusim.live_slitlamp import SETTINGS_TOPIC
    from ocusim.recording import EVENTS_TOPIC
    from ocusim.sessionfile import LATENCY_TOPIC, SCORES_TOPIC, TISSUE_TOPIC, read_session

    sf = read_session(args.file)
    counts: dict[str, int] = {}
    events: dict[str, int] = {}
    for topic, _, msg in sf.messages:
        counts[topic] = counts.get(topic, 0) + 1
        if topic == EVENTS_TOPIC:
            events[msg["kind"]] = events.get(msg["kind"], 0) + 1
    spans = [t for topic, t, _ in sf.messages if topic.startswith("/cameras/")]
    mode = sf.stamp.get("mode", "vitrectomy")
    # the run's clock, from its start at t = 0 to its run_end (a file cut off: to its last record), whatever the mode
    # recorded: a photocoagulation session has no camera exposures to measure it by
    ends = [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "run_end"]
    duration = float(ends[-1]["data"]["simulated_s"]) if ends else max((t for _, t, _ in sf.messages), default=0.0)
    lat = [x for m in sf.topic(LATENCY_TOPIC) for x in m["input_to_frame_ms"]]
    import numpy as np

    out = {
        "file": str(sf.path), "format": sf.format, "mode": mode, "command": sf.stamp.get("command"),
        "finished": sf.finished, "checkpoints_verified": sf.checkpoints, "proven_bytes": sf.proven_bytes,
        "proven_to_s": sf.proven_t, "unproven_records": sf.unproven, "tampered": sf.tampered,
        "damage": [d.describe() for d in sf.damage], "bad_messages": len(sf.bad_messages),
        "duration_s": duration,
        "exposures": len({round(t, 9) for t in spans}), "channels": counts, "events": events,
        "attachments": sorted(sf.attachments), "scores": sf.topic(SCORES_TOPIC),
        "final_tissue": (sf.topic(TISSUE_TOPIC) or [None])[-1],
        "input_to_frame": None if not lat else {"inputs": len(lat), "median_ms": float(np.median(lat)),
                                                "p99_ms": float(np.percentile(lat, 99))},
        "problem": sf.problem,
    }
    if args.json:
        print(json.dumps(out))
    else:
        if mode == "photocoagulation":
            held = (f"{plural(counts.get(SETTINGS_TOPIC, 0), 'slit-lamp setting')}, "
                    f"{plural(events.get('laser_shot', 0), 'laser shot')}")
        else:
            held = plural(out["exposures"], "exposure")
        console.print(f"[bold]{sf.path}[/]: session format {sf.format}, {mode}, {held} over {duration:.3f} s; made by "
                      f"{out['command']}")
        console.print(f"checksums: {sf.checkpoints} verified, the first {sf.proven_bytes} bytes proven"
                      + ("" if sf.proven_t is None else f" (to t = {sf.proven_t:.3f} s)")
                      + (f"; {plural(sf.unproven, 'record')} after the last checksum" if sf.unproven else ""))
        console.print("channels: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        console.print("events: " + ", ".join(f"{k} {v}" for k, v in sorted(events.items())))
        console.print("attachments: " + ", ".join(out["attachments"]))
        for sc in out["scores"]:
            # a session of an older version may lack keys (its /scores had no t): each said where it is there
            penalties = ", ".join(f"{p.get('complication') or p.get('metric') or p.get('kind') or '?'}"
                                  + (f" {-abs(float(p['points'])):g}" if isinstance(p.get("points"), int | float)
                                     else "")
                                  for p in sc.get("penalties") or [] if isinstance(p, dict))
            passed = {True: ", passed", False: ", not passed"}.get(sc.get("passed"), "")
            at = f" at t = {sc['t']:.3f} s" if isinstance(sc.get("t"), int | float) else ""
            console.print(f"score: {sc['exercise']} {float(sc['score']):.1f}{at}{passed}"
                          + (f" (penalties: {penalties})" if penalties else ""))
        final = out["final_tissue"]
        if final is not None:
            console.print(f"tissue at t = {final['t']:.3f} s: "
                          + ", ".join(f"{name} {digest[:16]}" for name, digest in sorted(final["tissues"].items())))
        if out["input_to_frame"]:
            lt = out["input_to_frame"]
            console.print(f"input to frame: median {lt['median_ms']:.1f} ms, p99 {lt['p99_ms']:.1f} ms over "
                          f"{lt['inputs']} inputs")
    if sf.problem:
        raise CliError(sf.problem)
    return 0


class _ExerciseReplay:
    """A session of ``ocusim run --exercise`` (its ``exercise_start`` names the curriculum's exercise): the exercise's
    stage runs in the replay as in the run, so its events are recomputed, and its score is compared with the
    recorded ``/scores``."""

    def __init__(self):
        self.stage = None
        self.recorded: dict | None = None
        self.notes: list[str] = []

    def stages(self, sf, rig, camera_hz: float) -> list:
        from ocusim.sessionfile import SCORES_TOPIC

        events = sf.topic("/events")
        names = [e["data"].get("exercise") for e in events if e["kind"] == "exercise_start"]
        if not names:
            return []
        import training
        from training.curriculum import parse_exercise
        from training.session_data import DEFINITION_TOPIC

        # the exercise file the run used, as it recorded it (an expert's, from the records, replays as it ran); a
        # session from before the definition was recorded: the curriculum's file of that name
        definitions = sf.topic(DEFINITION_TOPIC)
        curriculum = None
        if definitions:
            d = definitions[0]
            curriculum = {names[0]: parse_exercise(d["text"], d["source"])}
        plan = training.start_exercise(names[0], curriculum=curriculum)
        self.stage = plan.stage(rig.eye_radius_mm, None, write_scores=False)
        if not any(e["kind"] == "run_end" for e in events):
            # a run cut off (killed) never closed its exercise: no exercise_end, no score; its replay, compared up to
            # the file's last tissue checksum (ocusim.session_replay), closes the stage without them either
            self.notes.append(f"the exercise {names[0]} was not scored: the run was cut off before its end")
            from ocusim.loop import Unclosed

            return [(Unclosed(self.stage), camera_hz)]
        scores = sf.topic(SCORES_TOPIC)
        self.recorded = scores[-1] if scores else None
        return [(self.stage, camera_hz)]

    def compare_scores(self) -> str | None:
        """None when the replayed score equals the recorded one (or there is neither), else what differs."""
        if self.stage is None or self.recorded is None:
            return None
        got = json.loads(json.dumps(self.stage.result.to_json())) if self.stage.result is not None else None
        want = {k: v for k, v in self.recorded.items() if k != "t"}
        if got == want:
            return None
        if got is None:
            return "/scores: recorded, not recomputed (the exercise did not close)"
        diff = next((k for k in want if got.get(k) != want[k]), "score")
        return (f"/scores: {diff} recorded {json.dumps(want.get(diff))[:120]}, "
                f"replayed {json.dumps(got.get(diff))[:120]}")
