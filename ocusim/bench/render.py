"""``ocusim bench render``: ms per stereo frame and stereo frames/s, with and without the lamp's shadows, at
640x480, 800x600 and 1280x1024 per eye, and where the time goes.

The scene is the peel maneuver at 2 s (forceps near the macula, light pipe, membrane). Each case renders a few
warm-up frames, then times frames and reports the median wall time (the CPU is shared; the median is robust to
the odd slow frame; the load average is reported beside). The breakdown at 800x600 with shadows times pyrender's
stock ``OffscreenRenderer`` on the same scene (two views a stereo frame, as a naive scene does) and then our
renderer with one optimisation taken back at a time, so each one's share is visible.

The main CPU case (640x480 with shadows) is judged against stock pyrender's ``OffscreenRenderer`` on the same scene
(membrane included), measured in the same run: ``ratio`` is its ms per stereo frame over ours (target 40x).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

from ocusim.bench.report import result as _r
from ocusim.bench.report import with_reference

SIZES = ((640, 480), (800, 600), (1280, 1024))
SEED_RENDER = "12 Hz stereo, 25 Hz mono with shadows (001_..., Pentium 400 with hardware OpenGL)"
RATIO_TARGET = 40.0  # stock pyrender's time per stereo frame over ours, 640x480 with shadows on the CPU (issue 10)
REFERENCE = "stock pyrender OffscreenRenderer, two views a stereo frame"

def _peel_scene(width: int, height: int):
    from mechanical.maneuvers import load_maneuver
    from mechanical.rig import default_rig
    from mechanical.twin import VirtualRig
    from render.microscope import Microscope, MicroscopeSettings
    from render.scene import EyeScene
    from render.tissue import membrane_disc

    rig = default_rig()
    vr = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=0))
    for _ in range(2000):
        st = vr.step(1e-3)
    sc = EyeScene(rig, Microscope(MicroscopeSettings(width, height), rig.eye_radius_mm, rig.eye_center_mm))
    sc.set_eye(st.T_rig_eye[:3, :3])
    for trocar in ("light", "tool"):
        ip = st.instruments[trocar]
        sc.set_instrument(ip.name, ip.tip_mm, ip.axis)
    sc.set_jaw(st.instruments["tool"].jaw_opening)
    return sc, membrane_disc(rig.eye_radius_mm)


def _time(fn: Callable[[], object], frames: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(frames):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(ts)


def bench(quick: bool, device: str, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """The render benchmark's results (DESIGN.md, Benchmark output)."""
    from render.renderer import ensure_offscreen_platform

    ensure_offscreen_platform()
    from render.stereo import RenderSettings, StereoRenderer

    gpu = device == "cuda"
    sizes = SIZES[:1] if quick and not gpu else SIZES
    load = os.getloadavg()[0]
    frames = 5 if quick else 20
    results = []
    for w, h in sizes:
        sc, membrane = _peel_scene(w, h)
        with StereoRenderer(sc, RenderSettings(shadows=True, msaa_samples=4 if gpu else 0)) as r:
            r.set_membrane(membrane)
            log(f"render {w}x{h} on {r.gl.gl_renderer_name()}")
            for shadows in (True, False):
                r.settings = RenderSettings(shadows=shadows, msaa_samples=r.settings.msaa_samples)
                ms = _time(r.render, frames)
                label = f"{w}x{h} per eye, {'shadows' if shadows else 'no shadows'}"
                target = None
                if shadows and (w, h) == (640, 480) and not gpu:
                    target = 15.0
                if shadows and (w, h) == (1280, 1024) and gpu:
                    target = 120.0
                pair = [_r(label, "ms_per_stereo_frame", ms, "ms", None if target is None else 1000.0 / target,
                           "lower"),
                        _r(label, "stereo_frames_per_s", 1000.0 / ms, "1/s", target, "higher",
                           SEED_RENDER if shadows else None)]
                log(f"  {label}: {ms:.1f} ms, {1000.0 / ms:.1f} stereo frames/s")
                if shadows and (w, h) == (640, 480):
                    judged = (len(results), ms)
                results += pair
        if (w, h) == (640, 480):
            # after our renderer's context is gone: pyrender's own context must not displace it mid-run
            i, ms = judged
            stock = stock_pyrender_ms(w, h, 2 if quick else 5)
            log(f"  {REFERENCE}, {w}x{h} with shadows: {stock:.1f} ms ({stock / ms:.1f}x ours)")
            ratio_target = None if gpu else RATIO_TARGET
            results[i] = with_reference(results[i], REFERENCE, stock, ratio_target)
            results[i + 1] = with_reference(results[i + 1], REFERENCE, 1000.0 / stock, ratio_target)
    results += _breakdown(800, 600, 3 if quick else 10, log)
    # Other jobs on the machine slow a CPU rasteriser in proportion: the load says how quiet it was.
    results.append(_r("machine load during the render benchmark", "load_average_1min",
                      max(load, os.getloadavg()[0]), "", None, "lower"))
    log(f"  load average (1 min): {results[-1]['value']:.2f}")
    return results


def stock_pyrender_ms(w: int, h: int, frames: int, membrane: bool = True) -> float:
    """Median ms per stereo frame of stock pyrender's ``OffscreenRenderer`` drawing the peel scene at ``w`` x ``h``
    per eye with the lamp's shadows, the two eyes one after the other as a naive scene does (after one warm-up frame).

    Args:
        w, h: per-eye size, px.
        frames: stereo frames timed.
        membrane: whether the scene holds the membrane (as ours does when it is judged against this).
    """
    import pyrender

    sc, disc = _peel_scene(w, h)
    if membrane:
        sc.set_membrane(disc)  # the first call only adds the node: no renderer is involved
    stock = pyrender.OffscreenRenderer(w, h)
    try:
        def naive():
            for eye in ("left", "right"):
                sc.use_camera(eye)
                stock.render(sc.scene, pyrender.RenderFlags.SHADOWS_SPOT)

        return _time(naive, frames, warmup=1)
    finally:
        stock.delete()


def _breakdown(w: int, h: int, frames: int, log: Callable[[str], None]) -> list[dict]:
    """Where the time goes at ``w`` x ``h`` with shadows: stock pyrender, ours, and ours less one change each."""
    from render.stereo import RenderSettings, StereoRenderer

    out = []
    ms = stock_pyrender_ms(w, h, max(2, frames // 3), membrane=False)
    out.append(_r(f"breakdown {w}x{h}: stock pyrender OffscreenRenderer", "ms_per_stereo_frame", ms, "ms", None,
                  "lower"))
    log(f"  stock pyrender: {ms:.1f} ms")

    sc, membrane = _peel_scene(w, h)
    with StereoRenderer(sc, RenderSettings(shadows=True)) as r:
        r.set_membrane(membrane)
        fr = r.gl.renderer

        def per_eye_shadow():
            r.render_eye("left", True)
            r.render_eye("right", True)

        def one_at_a_time():
            r.render_eye("left", True)
            r.render_eye("right", False)

        def knob(label: str, name: str, value) -> tuple:
            kept = getattr(fr, name)
            return label, lambda: setattr(fr, name, value), r.render, lambda: setattr(fr, name, kept)

        variants: list[tuple[str, Callable[[], None], Callable[[], object], Callable[[], None]]] = [
            ("ours", lambda: None, r.render, lambda: None),
            knob("ours, 4x MSAA", "msaa_samples", 4),
            ("ours, shadow pass per eye", lambda: None, per_eye_shadow, lambda: None),
            ("ours, one view at a time (no stacked framebuffer)", lambda: None, one_at_a_time, lambda: None),
            knob("ours, every mesh casts", "shadow_casters", None),
            knob("ours, pyrender's draw order", "draw_order", None),
            knob("ours, the whole retina drawn (no pupil culling)", "cullers", {}),
            knob("ours, every mesh lit per fragment", "vertex_lit", set()),
            knob("ours, every mesh shadowed", "unshadowed", set()),
            ("ours, no shadows", lambda: setattr(r, "settings", RenderSettings(shadows=False)), r.render,
             lambda: setattr(r, "settings", RenderSettings(shadows=True))),
        ]
        for name, setup, fn, teardown in variants:
            setup()
            fr._main_fb_dims = (None, None)  # rebuild the framebuffer for the sample count
            try:
                ms = _time(fn, frames)
            finally:
                teardown()
                fr._main_fb_dims = (None, None)
            out.append(_r(f"breakdown {w}x{h}: {name}", "ms_per_stereo_frame", ms, "ms", None, "lower"))
            log(f"  {name}: {ms:.1f} ms")
    return out

