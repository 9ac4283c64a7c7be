"""``ocusim calibrate``: board images of the rig's cameras in, camera models in the rig frame and a report out.

Arguments are parsed before anything heavy is imported.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from ocusim.commands.common import EXIT_USAGE, CliError, check_number, check_output, no_bar

DESCRIPTION = """\
Calibrate the rig's cameras jointly with mrcal from synchronised images of a chessboard or ChArUco board, and put
the result in the rig frame.

Input: one SOURCE per camera, in camera order: a folder of images or a quoted glob ('cam0/*.png'; unquoted, the
shell makes one SOURCE of each file, which is refused). Images of one capture share the digits of their file names
(cam0/frame012.png and cam1/frame012.png). Views where the board is not found, or only partly seen, and images that
cannot be read (a truncated JPEG, an empty file), are listed and skipped.

Output, in --out: cameras/<i>.cameramodel (mrcal models; extrinsics rt_cam_ref are rt_cam_rig in mm when --register
is given, else relative to camera 0), rig.toml (with --register or --demo), corners.vnl (the corners found, for
`mrcal-calibrate-cameras --corners-cache corners.vnl --corners-cache-has-weights`; not written by a --corners-cache
run), report.txt and report.json (status ok or failed and why; per-camera RMS, after mrcal's outlier rejection, and
worst residuals, rejected views and why, intrinsics and positions with their standard deviations, mrcal's projection
uncertainty across the image with the share of it where there is none and why), and PNG plots (residuals-<i>.png;
uncertainty-<i>.png, hatched where no board was seen or mrcal gives no uncertainty); --demo adds images/ and
sweep.mcap. With a rig (--rig, --register or --demo) also the rig's figures: the projection uncertainty over the
tracking volume and the triangulation uncertainty in mm at the eye centre (placed by the registration, else by the
rig file's pose of camera 0); without one the report says they were not computed.

--out always holds the result of one run: the run writes beside it (<out>.partial-*) and replaces it whole at the
end. It may be new, empty, or hold only a failed attempt of this command (replaced without --force); --force
replaces an earlier calibration; a folder holding anything this command does not write is never replaced. A run
that fails once its corners are known keeps its corners and a report marked failed: in --out where that held no
calibration, else in <out>.failed (the error line says where); an earlier calibration is never touched.

A --corners-cache of several cameras needs one SOURCE per camera (quoted globs or folders matched against the cache's
image names, as for mrcal-calibrate-cameras); without SOURCEs it is one camera's, and two images with one frame
number are refused. Where the cache's images are not at hand, --imagersize gives their size.

A splined lens model's fov_x_deg must cover the whole image (30 suits the rig's cameras; OpenCV's 640x480 sample
webcam needs about 80); a narrower one is refused, naming the value to use.

Rig registration (--register SWEEP.mcap): an LED stream recorded while the eye is swept through its rotations,
starting at rest; the gimbal centre is fitted to the equator LEDs (sphere fit) and the axes to the rest pose.

--demo renders a synthetic calibration set through the virtual rig's models (and records a registration sweep), then
calibrates it and compares with the truth.
"""

EPILOG = """\
examples:
  ocusim calibrate --demo --out out/calibration
  ocusim calibrate cam0/ cam1/ cam2/ --board 11x8 --square 2.5 --register sweep.mcap --out out/cal
  ocusim calibrate 'left*.jpg' 'right*.jpg' --board 9x6 --square 25 --lensmodel LENSMODEL_OPENCV5
exit codes: 0 ok, 1 an error (one line naming the file and what is wrong), 2 usage, 130 interrupted.
"""


def add_parser(subparsers) -> None:
    """Register the ``calibrate`` subcommand on an argparse ``add_subparsers()`` object."""
    p = subparsers.add_parser("calibrate", help="calibrate the rig's cameras with mrcal (board images -> models)",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", nargs="*", metavar="SOURCE", help="per camera, a folder of images or a quoted glob")
    board = p.add_argument_group("board")
    board.add_argument("--board", metavar="WxH", help="inner corners across x down, e.g. 11x8")
    board.add_argument("--square", type=float, metavar="MM", help="square side, mm (0.1 to 1000)")
    board.add_argument("--charuco", action="store_true", help="a ChArUco board (found even when partly in view)")
    board.add_argument("--marker", type=float, metavar="MM", help="ChArUco marker side, mm")
    board.add_argument("--dictionary", metavar="NAME",
                       help="with --charuco: its ArUco dictionary (default DICT_4X4_50)")
    board.add_argument("--board-file", type=Path, metavar="BOARD.toml",
                       help="the board as TOML: [board] kind, width_n, height_n, spacing_mm, marker_mm, dictionary")
    solve = p.add_argument_group("solve")
    solve.add_argument("--lensmodel", default="LENSMODEL_OPENCV8", metavar="MODEL",
                       help="mrcal lens model (default LENSMODEL_OPENCV8; or "
                            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=30, fov_x_deg covering "
                            "the image)")
    solve.add_argument("--focal", type=float, metavar="PX", help="focal length seed, px (default: estimated)")
    solve.add_argument("--corners-cache", type=Path, metavar="CORNERS.vnl",
                       help="read the corners from this mrcal corners.vnl instead of detecting them")
    solve.add_argument("--imagersize", type=int, nargs=2, metavar=("W", "H"),
                       help="with --corners-cache and no images at hand: the image size, px")
    solve.add_argument("--max-rms", type=float, default=2.0, metavar="PX",
                       help="a camera's final RMS residual (after mrcal's outlier rejection) above this is a failed "
                            "solve (default 2 px)")
    reg = p.add_argument_group("registration")
    reg.add_argument("--register", type=Path, metavar="SWEEP.mcap", help="LED stream of the eye swept from rest")
    reg.add_argument("--rest-frames", type=int, default=50, metavar="N",
                     help="exposures at rest at the start of the sweep (default 50)")
    reg.add_argument("--rig", type=Path, metavar="RIG.toml", help="the rig description (default: the built-in rig)")
    demo = p.add_argument_group("demo")
    demo.add_argument("--demo", action="store_true", help="calibrate a synthetic set rendered from the virtual rig")
    demo.add_argument("--views", type=int, default=40, metavar="N", help="--demo: board views (default 40)")
    demo.add_argument("--seed", type=int, default=0, metavar="N",
                      help="--demo: seed of the poses and noise (default 0)")
    p.add_argument("--out", type=Path, default=Path("out/calibration"), metavar="DIR",
                   help="output folder (default out/calibration), replaced whole at the end of the run: new, empty, "
                        "or holding only a failed attempt, unless --force")
    p.add_argument("--force", action="store_true",
                   help="replace an --out folder holding an earlier calibration (never one holding other files)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _check_options(args: argparse.Namespace) -> None:
    """Every number of the command line in its range, and the options that need another, before any work: a bad
    value is a usage error (exit 2), named with what is allowed (a negative ``--focal`` seed never converged; NaN
    or a negative ``--max-rms``, ``--imagersize`` and ``--views``, and a ``--square`` of 1e-20 or 1e40 mm, ended in
    mrcal's, OpenCV's or Python's traceback).

    Raises:
        CliError: the first option at fault (exit 2).
    """
    from calibration.boards import SPACING_RANGE_MM
    from calibration.solve import MIN_VIEWS_PER_CAMERA
    from mechanical.settings import Range

    board_mm = Range(lo=SPACING_RANGE_MM[0], hi=SPACING_RANGE_MM[1], unit="mm")
    # what a real camera's focal length and image side can be, px (beyond them the solve's numbers overflow)
    focal_px, side_px = Range(lo=1.0, hi=1e6, unit="px"), Range(lo=1, hi=100_000, unit="px")
    real_board = "a real board's"
    for option, value, rng, note in (
            ("--square", args.square, board_mm, f"{real_board} squares"),
            ("--marker", args.marker, board_mm, f"{real_board} markers"),
            ("--focal", args.focal, focal_px, "a real camera's focal length"),
            ("--max-rms", args.max_rms, Range(lo=0.0, lo_open=True, unit="px"),
             "the final RMS residual a solve may reach"),
            ("--rest-frames", args.rest_frames, Range(lo=1), ""),
            ("--views", args.views, Range(lo=MIN_VIEWS_PER_CAMERA),
             f"a calibration needs at least {MIN_VIEWS_PER_CAMERA} views a camera"),
            ("--seed", args.seed, Range(lo=0, hi=2**32 - 1), "")):
        if value is not None:
            check_number(option, value, rng, note)
    for value in args.imagersize or ():
        check_number("--imagersize", value, side_px)
    if args.imagersize is not None and args.corners_cache is None:
        raise CliError("--imagersize: only with --corners-cache (images at hand give their own size)", EXIT_USAGE)
    if args.marker is not None and not args.charuco:
        raise CliError("--marker: only with --charuco (a chessboard has no markers)", EXIT_USAGE)
    if args.dictionary is not None and not args.charuco:
        raise CliError("--dictionary: only with --charuco (a chessboard has no markers)", EXIT_USAGE)


def _board(args):
    """The board of the command line (``--board-file``, or ``--board`` with ``--square`` and the ChArUco options).

    Raises:
        CliError: no board given, or a board option that cannot make one (exit 2; a bad ``--board-file``: 1).
    """
    from calibration.boards import Board, BoardError, load_board

    if args.board_file is not None:
        return load_board(args.board_file)
    if args.board is None or args.square is None:
        raise CliError("the board is needed: --board WxH --square MM, or --board-file BOARD.toml", EXIT_USAGE)
    try:
        w, h = (int(x) for x in args.board.lower().split("x"))
    except ValueError as e:
        raise CliError(f"--board {args.board!r}: expected inner corners as WxH, e.g. 11x8", EXIT_USAGE) from e
    if w < 2 or h < 2:
        raise CliError(f"--board {args.board}: at least 2x2 inner corners", EXIT_USAGE)
    if args.charuco:
        if args.marker is None:
            raise CliError("--charuco needs --marker MM: the markers' side, smaller than the squares'", EXIT_USAGE)
        if args.marker >= args.square:
            raise CliError(f"--marker {args.marker:g}: must be smaller than --square {args.square:g} (mm)",
                           EXIT_USAGE)
    try:
        board = Board(width_n=w, height_n=h, spacing_mm=args.square,
                      kind="charuco" if args.charuco else "chessboard", marker_mm=args.marker,
                      dictionary=args.dictionary or "DICT_4X4_50")
    except BoardError as e:
        raise CliError(str(e), EXIT_USAGE) from e
    if args.charuco:
        try:
            board.charuco_board()  # the dictionary known to OpenCV, before any image is read
        except BoardError as e:
            raise CliError(f"--dictionary {args.dictionary}: not an ArUco dictionary OpenCV knows (e.g. "
                           "DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)", EXIT_USAGE) from e
    return board


def run(args: argparse.Namespace, argv: list[str] | None = None) -> int:
    """Run ``ocusim calibrate``; return the exit code (0 ok, 1 error, 130 interrupted)."""
    from rich.console import Console

    from mechanical.errors import OcusimError

    console = Console(stderr=True)
    command = shlex.join(["ocusim", *(sys.argv[1:] if argv is None else argv)])
    try:
        try:
            return _run(args, console, command)
        except OSError as e:
            raise _os_error(e, args.out) from None
    except KeyboardInterrupt:
        console.print("ocusim calibrate: interrupted")
        return 130
    except CliError as e:
        print(f"ocusim calibrate: error: {e}", file=sys.stderr)  # one line, never wrapped
        return e.code
    except OcusimError as e:
        print(f"ocusim calibrate: error: {e}", file=sys.stderr)
        return 1


def _os_error(e: OSError, out: Path) -> CliError:
    """One line for a file that could not be written (in ``--out``) or read."""
    name = e.filename if e.filename is not None else out
    why = e.strerror or str(e)
    try:
        inside = Path(name).resolve().is_relative_to(Path(out).resolve())
    except (OSError, ValueError):
        inside = False
    if inside:
        return CliError(f"--out {out}: cannot write {name}: {why}")
    return CliError(f"{name}: {why}")


def _progress(console, quiet: bool):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), console=console, disable=no_bar(console, quiet), transient=True)


def _say(console, text: str) -> None:
    console.print(text, markup=False, highlight=False, soft_wrap=True)


def _run(args: argparse.Namespace, console, command: str) -> int:
    from calibration.errors import CalibrationError
    from calibration.output import OutputFolder
    from calibration.solve import check_lensmodel

    # Every check of the arguments and of the inputs first, then of --out: nothing is written before they pass.
    _check_options(args)
    board = sources = None
    if args.demo:
        if args.sources or args.corners_cache:
            raise CliError("--demo makes its own images: give no SOURCE or --corners-cache")
        given = [o for o, v in (("--board", args.board), ("--square", args.square), ("--charuco", args.charuco),
                                ("--marker", args.marker), ("--dictionary", args.dictionary),
                                ("--board-file", args.board_file)) if v]
        if given:  # checked as without --demo, and rendered
            board = _board(args)
            if board.kind != "chessboard":
                raise CliError(f"{given[0]} with --demo: the demo renders chessboards only (a ChArUco board's markers "
                               "are not drawn); give --board and --square", EXIT_USAGE)
    else:
        board = _board(args)
        sources = args.sources
        if not sources and args.corners_cache is None:
            raise CliError("no images: give one SOURCE per camera (a folder or a quoted glob), or --demo")
        _check_sources(sources)
    try:
        lensmodel = check_lensmodel(args.lensmodel)
    except CalibrationError as e:
        raise CliError(str(e), EXIT_USAGE) from e
    rig = None
    if args.rig is not None or args.demo or args.register is not None:
        from mechanical.rig import default_rig, load_rig

        rig = load_rig(args.rig) if args.rig is not None else default_rig()
    cached = _read_cache(args, board, sources) if args.corners_cache is not None else None
    if cached is None and not args.demo:
        from calibration.boards import images_of

        seen: dict[Path, int] = {}
        for i, s in enumerate(sources):
            # a missing folder, or one without images, before --out is touched; and no image of two cameras: one
            # camera's images given for all would calibrate cameras that stand in one place
            for image in images_of(s):
                other = seen.setdefault(Path(image).resolve(), i)
                if other != i:
                    raise CliError(f"SOURCE {s} and SOURCE {sources[other]}: both hold {image}: each camera's images "
                                   "are its own (one SOURCE per camera, in camera order)", EXIT_USAGE)
    # the demo's views posed before --out is touched: a board that cannot be placed is said first
    truth = _demo_set(args, rig, board) if args.demo else None
    check_output(args.out, True, "--out", folder=True)
    inputs = [("SOURCE", s) for s in sources or ()] + [
        (option, p) for option, p in (("--corners-cache", args.corners_cache), ("--rig", args.rig),
                                      ("--register", args.register), ("--board-file", args.board_file))
        if p is not None]
    try:
        out = OutputFolder(args.out, args.force, inputs)
    except CalibrationError as e:
        raise CliError(str(e)) from e
    try:
        return _run_into(out, args, console, command, board, sources, cached, lensmodel, rig, truth)
    except _Failed as e:
        where = out.keep_failed()
        raise CliError(f"{e}; this failed run's report is in {where / 'report.txt'}") from None
    except OSError as e:
        if e.filename is not None and Path(e.filename).absolute().is_relative_to(out.stage):
            e.filename = str(out.path / Path(e.filename).absolute().relative_to(out.stage))  # named as it would be
        raise
    finally:
        out.discard()  # a run that failed with nothing to keep, or was interrupted


def _demo_set(args: argparse.Namespace, rig, board):
    """``--demo``'s board views (the board given, else the demo's own), posed about the eye.

    Raises:
        CliError: a board too large for every camera to see it whole about the eye.
    """
    from calibration.synthetic import DETECTED_VIEW_ANGLE_DEG, make_synthetic_set

    # only views the detector finds: --views is the number of usable views, every one needed at the fewest
    kw = {} if board is None else {"board": board}
    try:
        return make_synthetic_set(rig, args.views, seed=args.seed, max_view_angle_deg=DETECTED_VIEW_ANGLE_DEG, **kw)
    except RuntimeError as e:
        raise CliError(f"--demo with {board.describe() if board is not None else 'its board'}: {e} (a board that "
                       "every camera sees whole about the eye: fewer or smaller squares)") from None


class _Failed(Exception):
    """A run that failed after its corners were known; its staging folder holds the diagnosis (report marked
    failed, and the corners found)."""


def _check_sources(sources: list[str]) -> None:
    """Refuse SOURCEs that are single image files: a camera is a folder or a glob, and several single files are
    what the shell makes of an unquoted glob (``left/*.jpg`` -> left/left01.jpg left/left02.jpg ...).

    Raises:
        CliError: naming the files and the glob to quote (exit 2).
    """
    files = [s for s in sources if Path(s).is_file()]
    if not files:
        return
    import os
    import re

    stem = re.sub(r"\d+$", "", os.path.commonprefix([Path(f).stem for f in files]))
    hint = f"'{Path(files[0]).parent / (stem + '*' + Path(files[0]).suffix)}'"
    if len(files) > 1:
        raise CliError(f"{len(files)} SOURCEs are single image files ({files[0]}, {files[1]}, ...): the shell "
                       f"expands an unquoted glob into one SOURCE per file, but each SOURCE is one camera: quote the "
                       f"glob ({hint}) or pass the folder", EXIT_USAGE)
    raise CliError(f"SOURCE {files[0]}: a single image file, but each SOURCE is one camera's images: a folder or a "
                   f"quoted glob ({hint})", EXIT_USAGE)


def _read_cache(args: argparse.Namespace, board, sources: list[str]):
    """The detections of ``--corners-cache``, every usable view with its image size.

    Raises:
        CliError: a usable view whose image is not at hand to give its size, and no ``--imagersize``.
    """
    from calibration.boards import read_corners_vnl

    n = len(sources) or 1
    sizes = [tuple(args.imagersize)] * n if args.imagersize else None
    detections = read_corners_vnl(args.corners_cache, board, sources=sources or None, imagersizes=sizes)
    lost = next((d for d in detections.usable() if d.imagersize is None), None)
    if lost is not None:
        raise CliError(f"--corners-cache {args.corners_cache}: the image {lost.path} is not found (as named, nor "
                       "beside the cache), so its size is unknown: pass --imagersize W H")
    return detections


def _at(path: str, stage: Path, out: Path) -> str:
    """An image's name in ``stage`` as it will be named once ``stage`` is in ``out``'s place."""
    p = Path(path)
    return str(out / p.relative_to(stage)) if p.is_relative_to(stage) else path


def _run_into(out, args: argparse.Namespace, console, command: str, board, sources, detections, lensmodel: str,
              rig, truth=None) -> int:
    """Everything after the checks, written into ``out.stage``; commits ``out`` at the end (``truth``: ``--demo``'s
    board views, :func:`_demo_set`).

    Raises:
        _Failed: the solve (or what follows it) failed; the diagnosis is in ``out.stage``.
    """
    from calibration.boards import detect_views, images_of, write_corners_vnl
    from calibration.errors import CalibrationError
    from calibration.report import write_failure
    from calibration.solve import Rejected

    stage = out.stage
    timings: dict[str, float] = {}
    sweep, rest_frames = args.register, args.rest_frames
    sweep_name = sweep
    if args.demo:
        from calibration.synthetic import record_sweep

        board = truth.board
        t0 = time.perf_counter()
        with _progress(console, args.quiet) as prog:
            task = prog.add_task("rendering", total=truth.n_views * len(rig.cameras))
            folders = truth.write_images(stage / "images", seed=args.seed,
                                         progress=lambda done, total: prog.update(task, completed=done))
        timings["render_s"] = time.perf_counter() - t0
        sources = [str(f) for f in folders]
        if sweep is None:
            sweep, rest_frames = record_sweep(rig, stage / "sweep.mcap", seed=args.seed)
            sweep_name = out.path / "sweep.mcap"
    t0 = time.perf_counter()
    if detections is None:
        total = sum(len(images_of(s)) for s in sources)
        with _progress(console, args.quiet) as prog:
            task = prog.add_task("finding corners", total=total)
            detections = detect_views(sources, board, progress=lambda done, total: prog.update(task, completed=done))
        for d in detections.detections:
            d.path = _at(d.path, stage, out.path)
        write_corners_vnl(stage / "corners.vnl", detections, note=f"made by: {command}\n{board.describe()}")
    timings["corners_s"] = time.perf_counter() - t0
    for d in detections.skipped():
        _say(console, f"skipped {d.path} (camera {d.camera}): {d.reason}")
    try:
        return _solve_into(out, args, console, command, detections, lensmodel, rig, truth, sweep, sweep_name,
                           rest_frames, timings)
    except _Failed:
        raise
    except CalibrationError as e:
        rejected = [Rejected(d.path, d.camera, d.frame, "detection", d.reason) for d in detections.skipped()]
        payload = write_failure(stage, str(e), command, rejected)
        if args.json:
            import json

            print(json.dumps(payload, allow_nan=False))
        raise _Failed(str(e)) from None


def _solve_into(out, args: argparse.Namespace, console, command: str, detections, lensmodel: str, rig, truth, sweep,
                sweep_name, rest_frames: int, timings: dict) -> int:
    from calibration.solve import ResidualLimitError, calibrate

    stage = out.stage
    failed = None
    with console.status("solving", spinner="dots") if not args.quiet else _Null() as status:
        def stage_name(name: str) -> None:
            if status is not None:
                status.update(f"solving: {name}")

        try:
            cal = calibrate(detections, lensmodel=lensmodel, focal_px=args.focal, max_rms_px=args.max_rms,
                            progress=stage_name)
        except ResidualLimitError as e:
            # converged, but above the limit: its report (residuals, worst views, plots) says why
            cal = e.calibration
            failed = (f"camera {e.camera} RMS {e.rms_px:.2f} px exceeds --max-rms {e.limit_px:g} px (worst view "
                      f"{cal.worst_view[e.camera][0]} at {cal.worst_view[e.camera][1]:.2f} px)")
    timings["solve_s"] = cal.solve_s

    import mrcal

    from calibration.report import make_report, write_report

    registration, models, frame, centre_ref, centre_from = None, cal.models, "camera 0", None, None
    if sweep is not None and failed is None:
        from calibration.registration import RegistrationError, models_in_rig_frame, read_sweep, register

        t0 = time.perf_counter()
        with console.status("registering the rig frame", spinner="dots") if not args.quiet else _Null():
            try:
                reg = register(cal.models, read_sweep(sweep, cal.n_cameras), rig, rest_frames=rest_frames)
            except RegistrationError as e:  # what the sweep lacks, said of the file
                raise RegistrationError(f"--register {sweep}: {e}") from e
        timings["registration_s"] = time.perf_counter() - t0
        registration = reg.summary()
        models = models_in_rig_frame(cal.models, reg.rt_rig_ref)
        frame = "rig"
        centre_ref = mrcal.transform_point_rt(mrcal.invert_rt(reg.rt_rig_ref), rig.eye_center_mm)
        centre_from = f"the registration of {sweep_name}"
    elif rig is not None:
        # Not registered: the rig file's own pose of camera 0 places the eye centre in camera 0's frame.
        centre_ref = mrcal.transform_point_rt(rig.cameras[0].model.rt_cam_ref(), rig.eye_center_mm)
        centre_from = f"{args.rig or 'the built-in rig'}: camera 0's pose in the rig (not registered)"
    t0 = time.perf_counter()
    with console.status("uncertainty", spinner="dots") if not args.quiet else _Null():
        report = make_report(cal, eye_center_ref_mm=centre_ref, out_dir=stage, registration=registration,
                             output_models=models, frame=frame, command=command, eye_center_from=centre_from)
    timings["report_s"] = time.perf_counter() - t0
    final = out.path if failed is None else out.failure_place()
    report.plots = [_at(p, stage, final) for p in report.plots]
    extra: dict = {"timings": timings}
    if failed is None:
        (stage / "cameras").mkdir()
        for c, m in enumerate(models):
            m.write(str(stage / "cameras" / f"{c}.cameramodel"),
                    note=f"made by: {command}\nocusim camera {c}; extrinsics rt_cam_ref are "
                         f"rt_cam_{frame.replace(' ', '')}, mm; RMS {cal.rms_px[c]:.3f} px")
        if rig is not None and frame == "rig":
            from mechanical.rig import CameraSpec

            rig.with_cameras([CameraSpec(s.name, f"cameras/{c}.cameramodel", models[c])
                              for c, s in enumerate(rig.cameras[:len(models)])]).save(stage)
        if truth is not None:
            extra["truth"] = compare_with_truth(models if frame == "rig" else cal.models, truth.rig, frame)
    payload = write_report(report, stage, extra=extra, error=failed)
    _say(console, report.to_text())
    _say(console, ", ".join(f"{k[:-2]} {v:.2f} s" for k, v in timings.items()))
    if "truth" in extra:
        t = extra["truth"]
        _say(console, f"against the truth: focal {t['focal_error_pct_max']:.3f} % max, principal point "
                      f"{t['principal_point_error_px_max']:.2f} px max, camera position "
                      f"{t['position_error_mm_max']:.4f} mm max")
    if args.json:
        import json

        print(json.dumps(payload, allow_nan=False))
    if failed is not None:
        raise _Failed(failed)
    written = _listing(stage)
    out.commit()
    _say(console, f"wrote {out.path}/: {written}")
    return 0


def _listing(folder: Path) -> str:
    """What a run wrote, for its last line: the top of ``folder``, the models and the rendered images counted."""
    parts = []
    for p in sorted(folder.iterdir()):
        if p.name == "cameras":
            parts += [f"cameras/{m.name}" for m in sorted(p.iterdir())]
        elif p.name == "images":
            parts.append(f"images/ ({sum(1 for _ in p.rglob('*.png'))} images)")
        else:
            parts.append(p.name)
    return ", ".join(parts)


def compare_with_truth(models: list, truth_rig, frame: str) -> dict:
    """Errors of solved models against the truth rig's: focal (%), principal point (px), camera centre (mm)."""
    import mrcal
    import numpy as np

    t_models = [c.model for c in truth_rig.cameras]
    if frame != "rig":
        rt_0_rig = t_models[0].rt_cam_ref()
        truth_pos = [mrcal.invert_rt(mrcal.compose_rt(m.rt_cam_ref(), mrcal.invert_rt(rt_0_rig)))[3:]
                     for m in t_models]
    else:
        truth_pos = [mrcal.invert_rt(m.rt_cam_ref())[3:] for m in t_models]
    f_err, pp_err, pos_err = [], [], []
    for m, tm, tp in zip(models, t_models, truth_pos, strict=True):
        a, b = m.intrinsics()[1], tm.intrinsics()[1]
        f_err.append(float(np.max(np.abs(a[:2] / b[:2] - 1)) * 100))
        pp_err.append(float(np.linalg.norm(a[2:4] - b[2:4])))
        pos_err.append(float(np.linalg.norm(mrcal.invert_rt(m.rt_cam_ref())[3:] - tp)))
    return {"focal_error_pct": f_err, "principal_point_error_px": pp_err, "position_error_mm": pos_err,
            "focal_error_pct_max": max(f_err), "principal_point_error_px_max": max(pp_err),
            "position_error_mm_max": max(pos_err)}


class _Null:
    def __enter__(self):
        return None

    def __exit__(self, *exc) -> None:
        return None
