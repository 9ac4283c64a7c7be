"""``ocusim bench render``: ms per stereo frame and stereo frames/s, with and without the lamp's shadows, at
640x480, 800x600 and 1280x1024 per eye; with every effect on; and where the time goes.

The scene: the peel maneuver at 2 s (forceps near the macula, light pipe, the membrane with a lifted flap), with the
chandelier, the stained ILM, the stained vitreous (a 32³ lattice's specks), contact damage and a retinal break in the
retina's texture. "Every effect" draws all of it with soft shadows (the flap's through its screen-door caster), the
wet retina's and the membrane's specular lobes and the depth of field; the plain cases ("shadows", "no shadows")
take the chandelier, the stains and the depth of field off. The scene is still, but every frame is timed as one whose
instruments moved (the lamps' shadow maps drawn each time: ``FastRenderer.keep_still_shadows`` off), as in a live
run; "every effect, nothing moved" times the frame that keeps them.

How it is timed, so that a breakdown can be trusted on a GPU as on a CPU: every variant (a size, a setting, one
optimisation taken back) is timed in several repetitions interleaved with the others (repetition ``k`` starts its
round at the ``k``-th variant, so no variant always runs first or last), each repetition after its own warm-up
frames (a setting that rebuilds a framebuffer or compiles a program does so in the warm-up), and the figure is the
median over every timed frame; the spread is the range of the repetitions' medians. An optimisation *pays* on this
device when taking it back is slower than ours by more than both spreads, *costs* when faster by as much, and is
*even* otherwise: the breakdown says so for each, with the GL renderer's name; and judged alike by the process's
CPU time a frame (every thread's), which on a CPU rasteriser sharing its cores with other jobs is the figure to
trust (the wall time follows their load: on this project's 2-core machine under a load of 6-8 the wall verdicts
said "costs" of optimisations that saved 5-10 ms of CPU a frame).

On the CPU the main table also times the every-effect frame with issue 16's speed-ups taken back
(:func:`issue16_taken_back`), interleaved with ours: the before and after of that work in one run.

The main CPU cases are judged against stock pyrender's ``OffscreenRenderer`` on the plain peel scene (membrane
included), measured in the same run: ``ratio`` is its ms per stereo frame over ours (40x at 640x480 with shadows,
issue 10's 15 Hz; 53x with every effect, issue 16's 20 Hz on the same machine).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ocusim.bench.report import result as _r
from ocusim.bench.report import with_reference

SIZES = ((640, 480), (800, 600), (1280, 1024))
SEED_RENDER = "12 Hz stereo, 25 Hz mono with shadows (001_..., Pentium 400 with hardware OpenGL)"
RATIO_TARGET = 40.0  # stock pyrender's time per stereo frame over ours, 640x480 with shadows on the CPU (issue 10)
RATIO_TARGET_FULL = RATIO_TARGET * 20.0 / 15.0  # every effect at 20 Hz against 15 Hz with shadows (issue 16)
REFERENCE = "stock pyrender OffscreenRenderer, two views a stereo frame"


@dataclass(frozen=True)
class _Gel:
    """A plain gel view (render.vitreous.GelView): a lattice filling the vitreous cavity."""

    positions_mm: np.ndarray
    rest_mm: np.ndarray
    spacing_mm: float


def _gel(radius_mm: float, n: int = 32) -> _Gel:
    """The elements of an ``n``-cubed lattice over the eye that lie in the cavity (inside the sphere, behind the
    lens), gently displaced."""
    s = 2.0 * radius_mm / n
    g = (np.arange(n) + 0.5) * s - radius_mm
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    p = p[(np.linalg.norm(p, axis=1) < radius_mm - 0.3) & (p[:, 2] < 0.55 * radius_mm)]
    rng = np.random.default_rng(7)
    return _Gel((p + rng.normal(0.0, 0.05 * s, p.shape)).astype(np.float32), p.astype(np.float32), s)


def peel_posed(width: int, height: int, **scene_kw):
    """The peel maneuver's scene at 2 s, the eye and the instruments posed: an ``EyeScene`` of ``width`` x
    ``height`` per eye (``scene_kw`` for its options)."""
    from mechanical.maneuvers import load_maneuver
    from mechanical.rig import default_rig
    from mechanical.twin import VirtualRig
    from render.microscope import Microscope, MicroscopeSettings
    from render.scene import EyeScene

    rig = default_rig()
    vr = VirtualRig(rig, load_maneuver("peel", rig.eye_radius_mm, seed=0))
    for _ in range(2000):
        st = vr.step(1e-3)
    sc = EyeScene(rig, Microscope(MicroscopeSettings(width, height), rig.eye_radius_mm, rig.eye_center_mm),
                  **scene_kw)
    sc.set_eye(st.T_rig_eye[:3, :3])
    for trocar in ("light", "tool"):
        ip = st.instruments[trocar]
        sc.set_instrument(ip.name, ip.tip_mm, ip.axis)
    sc.set_jaw(st.instruments["tool"].jaw_opening)
    return sc


def _peel_scene(width: int, height: int, every_effect: bool = False):
    """The peel maneuver at 2 s: (scene, what to hand the renderer: a function of the renderer)."""
    from mechanical.maneuvers import retina_point
    from mechanical.rig import default_rig
    from render.tissue import MembraneArrays, flap_disc, membrane_disc

    R = default_rig().eye_radius_mm
    sc = peel_posed(width, height, chandelier=every_effect)
    if not every_effect:
        disc = membrane_disc(R)
        return sc, lambda r: r.set_membrane(disc)
    flap = flap_disc(R)
    ilm_disc = membrane_disc(R, center_polar_deg=2.0, extent_mm=4.0, rings=16, height_mm=0.02,
                             hole=(float(retina_point(R, 2.0, 0.0, 0.0)[0]) - 1.8, 0.0, 0.9))
    ilm = MembraneArrays(ilm_disc["vertices"], ilm_disc["triangles"], ilm_disc["detached"], 0)
    sc.stain_ilm("bbg")
    sc.stain_vitreous(True)
    gel = _gel(R)
    sc.mark_contact(retina_point(R, 6.0, 60.0, 0.0), 0.03)
    sc.mark_break(retina_point(R, 9.0, 250.0, 0.0), 0.8)

    def hand(r):
        for _ in range(2):  # the first call adds the nodes, the second refills them
            r.set_membrane(flap)
            r.set_ilm(ilm)
        r.set_vitreous(gel)

    return sc, hand


def _keep_still_shadows(r, keep: bool) -> None:
    r.gl.renderer.keep_still_shadows = keep


def _every_effect(gpu: bool, msaa: int) -> object:  # noqa: ARG001 - the same on either device but for MSAA
    from render.stereo import RenderSettings

    return RenderSettings(shadows=True, msaa_samples=msaa, depth_of_field=True)


# mesh.frag's per-fragment features, each taken out of a copy of the shaders (:func:`shader_variant`), to measure
# what it costs on a CPU rasteriser (``tests/device/render_profile.py --features``): name -> (what the variant draws,
# its edits as (file, text, replacement), each text found once in the file). Measured, not drawn: a variant's image
# is wrong by design.
_LIT_FRACTION = "float lit_fraction(sampler2DShadow shadow_map, vec4 p, vec2 penumbra)\n{\n"
_LAMP = "vec3 lamp(int i, vec3 n, vec3 v, vec3 diffuse, vec3 f0, inout vec3 spec)\n{\n"
SHADER_FEATURES: dict[str, tuple[str, tuple[tuple[str, str, str], ...]]] = {
    "soft shadow taps": ("each lamp's shadow from one bilinear comparison (a 2x2 PCF) instead of SHADOW_TAPS", (
        ("mesh.frag", _LIT_FRACTION,
         _LIT_FRACTION + "    if (!(p.w > 0.0 && p.z < p.w)) {\n        return 1.0;\n    }\n"
                         "    return textureProj(shadow_map, p);\n"),)),
    "shadow lookups": ("no shadow looked up: every fragment lit by every lamp (their comparisons and penumbra gone)", (
        ("mesh.frag", _LIT_FRACTION, _LIT_FRACTION + "    return 1.0;\n"),)),
    "beam fall-off": ("the light pipe's cone uniform (1 in front of the tip) per fragment", (
        ("mesh.frag", "float beam = cos_t > 0.0 ? exp2(spot_cone[i].x * (cos_t - 1.0)) : 0.0;",
         "float beam = cos_t > 0.0 ? 1.0 : 0.0;"),)),
    "specular": ("no Blinn-Phong lobe per fragment (the glossy materials' highlights)", (
        ("mesh.frag", "#ifdef SPECULAR\n    vec3 h = normalize(l + v);\n    spec +=",
         "#if 0\n    vec3 h = normalize(l + v);\n    spec +="),)),
    "lamp terms": ("no lamp lit per fragment: its diffuse colour unlit (distance, n.l, beam and lobe gone)", (
        ("mesh.frag", _LAMP, _LAMP + "    return diffuse;\n"),)),
    "base texture": ("no base-colour texture fetched (the retina's, the membrane's)", (
        ("mesh.frag", "vec4 texel = texture(base_color_texture, uv_0);", "vec4 texel = vec4(0.8, 0.4, 0.2, 1.0);"),)),
    "display gamma": ("no square root for the display's gamma", (
        ("mesh.frag", "frag_color = vec4(sqrt(clamp(color + spec, 0.0, 1.0)), clamp(base.a, 0.0, 1.0));",
         "frag_color = vec4(clamp(color + spec, 0.0, 1.0), clamp(base.a, 0.0, 1.0));"),
        ("mesh.frag", "frag_color = vec4(sqrt(clamp(lit_color.rgb, 0.0, 1.0)), clamp(lit_color.a, 0.0, 1.0));",
         "frag_color = vec4(clamp(lit_color.rgb, 0.0, 1.0), clamp(lit_color.a, 0.0, 1.0));"))),
    "every fragment": ("one constant colour for every fragment of the lit passes: the bound on what shading costs", (
        ("mesh.frag", "void main()\n{\n",
         "void main()\n{\n    frag_color = vec4(0.5, 0.3, 0.2, 1.0);\n    return;\n"),)),
}


def shader_variant(names: list[str] | tuple[str, ...], out_dir: str | os.PathLike) -> Path:
    """A copy of ``render/shaders`` in ``out_dir`` (made, or emptied of shaders) with the features ``names``
    (:data:`SHADER_FEATURES`) taken out; ``render.programs.SHADER_DIR`` pointed at it draws them so.

    Returns:
        The directory.

    Raises:
        ValueError: an unknown feature, or one whose text is not found exactly once in the shaders (they changed:
            the variant would measure nothing).
    """
    from render.programs import SHADER_DIR

    unknown = [n for n in names if n not in SHADER_FEATURES]
    if unknown:
        raise ValueError(f"shader feature {unknown[0]!r}: one of {', '.join(map(repr, SHADER_FEATURES))}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = {f.name: f.read_text() for f in SHADER_DIR.iterdir() if f.suffix in (".vert", ".frag")}
    for name in names:
        for file, old, new in SHADER_FEATURES[name][1]:
            n = text[file].count(old)
            if n != 1:
                raise ValueError(f"shader feature {name!r}: {old.splitlines()[0]!r} found {n} times in {file}, "
                                 f"not once (render/shaders changed: update SHADER_FEATURES)")
            text[file] = text[file].replace(old, new)
    for file, body in text.items():
        (out / file).write_text(body)
    for stale in out.iterdir():
        if stale.suffix in (".vert", ".frag") and stale.name not in text:
            stale.unlink()
    return out


def issue16_taken_back(r, settings) -> tuple[Callable[[], None], Callable[[], None]]:
    """(setup, teardown) that take issue 16's speed-ups back on the renderer ``r`` (drawn with ``settings``): no
    shadow culling, the depth of field by full-resolution box levels, each lamp's terms interpolated, the
    instruments drawn before the iris, the chandelier lit per fragment on the retina. The finer retina patches stay
    (they are the mesh's)."""
    from render.scene import INSTRUMENTS_FIRST_ORDER

    fr = r.gl.renderer
    kept = fr.draw_order

    def setup():
        r.settings = replace(settings, shadow_culling=False, dof_method="box", chandelier_per_vertex=False)
        fr.lit_vertex_color = False
        fr.draw_order = INSTRUMENTS_FIRST_ORDER

    def teardown():
        r.settings = settings
        fr.lit_vertex_color = True
        fr.draw_order = kept

    return setup, teardown


def _frames(fn: Callable[[], object], n: int, cpu: list[float] | None = None) -> list[float]:
    """Wall seconds of ``n`` calls of ``fn``; the process's CPU seconds of each (every thread: a CPU rasteriser's
    too) appended to ``cpu``."""
    ts = []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        if cpu is not None:
            cpu.append(time.process_time() - c0)
    return ts


@dataclass
class Variant:
    """A timed variant: ``setup`` before its warm-up, ``frame`` timed, ``teardown`` after (each repetition)."""

    name: str
    frame: Callable[[], object]
    setup: Callable[[], None] = lambda: None
    teardown: Callable[[], None] = lambda: None


def interleaved(variants: list[Variant], reps: int, frames: int,
                warmup: int = 2) -> dict[str, tuple[float, float, float, float]]:
    """Time ``variants`` in ``reps`` interleaved repetitions (see the module docstring): name -> (median ms over
    every timed frame, the range of the repetitions' medians in ms, the median CPU ms of the process per frame and
    the range of the repetitions' CPU medians: on a machine shared with other jobs the wall time follows their
    load, the CPU time much less)."""
    times: dict[str, list[float]] = {v.name: [] for v in variants}
    cpu: dict[str, list[float]] = {v.name: [] for v in variants}
    per_rep: dict[str, list[float]] = {v.name: [] for v in variants}
    per_rep_cpu: dict[str, list[float]] = {v.name: [] for v in variants}
    n = len(variants)
    for k in range(reps):
        for i in range(n):
            v = variants[(k + i) % n]
            v.setup()
            try:
                _frames(v.frame, warmup)
                n_cpu = len(cpu[v.name])
                ts = _frames(v.frame, frames, cpu[v.name])
            finally:
                v.teardown()
            times[v.name] += ts
            per_rep[v.name].append(statistics.median(ts))
            per_rep_cpu[v.name].append(statistics.median(cpu[v.name][n_cpu:]))

    def spread(xs: list[float]) -> float:
        return 1000.0 * (max(xs) - min(xs))

    return {name: (1000.0 * statistics.median(ts), spread(per_rep[name]), 1000.0 * statistics.median(cpu[name]),
                   spread(per_rep_cpu[name])) for name, ts in times.items()}


def verdict(ours: tuple[float, float], without: tuple[float, float]) -> str:
    """``pays``, ``costs`` or ``even``: whether taking an optimisation back (``without``) is slower than ``ours`` by
    more than both spreads (each (median ms, spread ms))."""
    margin = max(ours[1], without[1])
    d = without[0] - ours[0]
    return "pays" if d > margin else "costs" if d < -margin else "even"


def bench(quick: bool, device: str, log: Callable[[str], None] = lambda m: None) -> list[dict]:
    """The render benchmark's results (DESIGN.md, Benchmark output)."""
    from render.renderer import ensure_offscreen_platform

    ensure_offscreen_platform()
    from render.stereo import RenderSettings, StereoRenderer

    gpu = device == "cuda"
    msaa = 4 if gpu else 0
    sizes = SIZES[:1] if quick and not gpu else SIZES
    load = os.getloadavg()[0]
    frames = 4 if quick else 12
    reps = 2 if quick else 4
    results = []
    judged = {}
    for w, h in sizes:
        # One renderer a size (two EGL contexts in one process: deleting one ends the display of both): the plain
        # cases are the same scene with the extra effects off.
        sc, hand = _peel_scene(w, h, every_effect=True)
        with StereoRenderer(sc, _every_effect(gpu, msaa)) as r:
            hand(r)
            # Every frame timed is one whose lamps' casters moved (a live frame): the shadow maps drawn each time,
            # though this scene is still; "nothing moved" is timed apart.
            r.gl.renderer.keep_still_shadows = False
            log(f"render {w}x{h} on {r.gl.gl_renderer_name()}")
            plain = RenderSettings(shadows=True, msaa_samples=msaa)

            def effects(on: bool, settings, r=r, sc=sc) -> Callable[[], None]:
                def apply():
                    r.settings = settings
                    lamp = sc.chandelier.light
                    lamp.intensity = sc.beams[lamp].settings.power if on else 0.0
                    sc.vitreous.mesh.is_visible = on
                    sc.ilm.mesh.is_visible = on
                return apply

            full = effects(True, _every_effect(gpu, msaa))
            variants = [
                Variant("shadows", r.render, effects(False, plain), full),
                Variant("no shadows", r.render, effects(False, replace(plain, shadows=False)), full),
                Variant("every effect", r.render, full),
                Variant("every effect, nothing moved (the shadow maps kept)", r.render,
                        lambda r=r, full=full: (full(), _keep_still_shadows(r, True)),
                        lambda r=r: _keep_still_shadows(r, False)),
            ]
            if not gpu:
                back, restore = issue16_taken_back(r, _every_effect(gpu, msaa))
                variants.append(Variant("every effect, issue 16's speed-ups taken back", r.render, back, restore))
            if gpu:
                variants.append(Variant("every effect, no MSAA", r.render, effects(True, _every_effect(gpu, 0)), full))
            timed = interleaved(variants, reps, frames)
        for name, (ms, spread, cpu_ms, _) in timed.items():
            label = f"{w}x{h} per eye, {name}"
            target = None
            if name == "shadows" and (w, h) == (640, 480) and not gpu:
                target = 15.0
            if name == "shadows" and (w, h) == (1280, 1024) and gpu:
                target = 120.0
            if name == "every effect" and (w, h) == (640, 480) and not gpu:
                target = 20.0
            if name.startswith("every effect") and (w, h) == (1280, 1024) and gpu:
                target = 200.0
            ms_res = _r(label, "ms_per_stereo_frame", ms, "ms", None if target is None else 1000.0 / target,
                        "lower", SEED_RENDER if name == "shadows" else None)
            ms_res.update(spread_ms=spread, cpu_ms=cpu_ms)
            results += [ms_res, _r(label, "stereo_frames_per_s", 1000.0 / ms, "1/s", target, "higher")]
            if (w, h) == (640, 480) and name in ("shadows", "every effect"):
                judged[name] = len(results) - 2
            log(f"  {label}: {ms:.1f} ms (spread {spread:.1f}; CPU {cpu_ms:.1f} ms), {1000.0 / ms:.1f} stereo "
                "frames/s")
        if (w, h) == (640, 480):
            # after our renderers' contexts are gone: pyrender's own context must not displace them mid-run
            stock = stock_pyrender_ms(w, h, 2 if quick else 5)
            for name, ratio_target in (("shadows", RATIO_TARGET), ("every effect", RATIO_TARGET_FULL)):
                i = judged[name]
                ours = results[i]["value"]
                log(f"  {REFERENCE}, {w}x{h} with shadows: {stock:.1f} ms ({stock / ours:.1f}x ours, {name})")
                rt = None if gpu else ratio_target
                results[i] = with_reference(results[i], REFERENCE, stock, rt)
                results[i + 1] = with_reference(results[i + 1], REFERENCE, 1000.0 / stock, rt)
    # (--quick: at 400x300, a check that each variant runs, not a figure)
    results += _breakdown(*((400, 300) if quick else (800, 600)), gpu, 3 if quick else 8, 2 if quick else 4, log)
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

    from render.tissue import membrane_disc

    sc, _ = _peel_scene(w, h)
    if membrane:
        sc.set_membrane(membrane_disc(sc.rig.eye_radius_mm))  # the first call only adds the node: no renderer
    stock = pyrender.OffscreenRenderer(w, h)
    try:
        def naive():
            for eye in ("left", "right"):
                sc.use_camera(eye)
                stock.render(sc.scene, pyrender.RenderFlags.SHADOWS_SPOT)

        _frames(naive, 1)
        return 1000.0 * statistics.median(_frames(naive, frames))
    finally:
        stock.delete()


def _breakdown(w: int, h: int, gpu: bool, frames: int, reps: int, log: Callable[[str], None]) -> list[dict]:
    """Where the time goes at ``w`` x ``h`` with every effect: ours, ours less one optimisation each, and each
    effect's cost, timed interleaved; stock pyrender for scale."""
    from render.scene import INSTRUMENTS_FIRST_ORDER
    from render.stereo import StereoRenderer

    out = []
    ms = stock_pyrender_ms(w, h, max(2, frames // 3), membrane=False)
    out.append(_r(f"breakdown {w}x{h}: stock pyrender OffscreenRenderer", "ms_per_stereo_frame", ms, "ms", None,
                  "lower"))
    log(f"  stock pyrender: {ms:.1f} ms")
    msaa = 4 if gpu else 0
    base = _every_effect(gpu, msaa)
    sc, hand = _peel_scene(w, h, every_effect=True)
    with StereoRenderer(sc, base) as r:
        hand(r)
        name = r.gl.gl_renderer_name()
        fr = r.gl.renderer
        fr.keep_still_shadows = False  # each frame as one whose casters moved (see bench)

        def per_eye_shadow():
            r.render_eye("left", True)
            r.render_eye("right", True)

        def one_at_a_time():
            r.render_eye("left", True)
            r.render_eye("right", False)

        def knob(label: str, attr: str, value) -> Variant:
            kept = getattr(fr, attr)
            return Variant(label, r.render, lambda: setattr(fr, attr, value), lambda: setattr(fr, attr, kept))

        def setting(label: str, **changes) -> Variant:
            return Variant(label, r.render, lambda: setattr(r, "settings", replace(base, **changes)),
                           lambda: setattr(r, "settings", base))

        def hidden(label: str, mesh) -> Variant:
            return Variant(label, r.render, lambda: setattr(mesh, "is_visible", False),
                           lambda: setattr(mesh, "is_visible", True))

        # (variant, what it takes back: an optimisation, or an effect whose cost it shows)
        optimisations = [
            setting(f"ours with {'no' if gpu else '4x'} MSAA", msaa_samples=0 if gpu else 4),
            Variant("ours, shadow pass per eye", per_eye_shadow),
            Variant("ours, one view at a time (no stacked framebuffer)", one_at_a_time),
            knob("ours, every mesh casts", "shadow_casters", None),
            knob("ours, pyrender's draw order", "draw_order", None),
            setting(f"ours, pupil culling {'on' if gpu else 'off'}", pupil_culling=gpu),
            knob("ours, every mesh lit per fragment", "vertex_lit", frozenset()),
            knob("ours, every mesh shadowed", "unshadowed", frozenset()),
            setting(f"ours, {4 if gpu else 8} shadow taps", shadow_taps=4 if gpu else 8),
            setting("ours, 16 shadow taps (the smooth penumbra)", shadow_taps=16),
            setting(f"ours, shadow culling {'on' if gpu else 'off'}", shadow_culling=gpu),
            setting("ours, depth of field by full-resolution box levels", dof_method="box"),
            setting("ours, the eyes' depth of field one after the other", parallel_dof=False),
            knob("ours, each lamp's terms interpolated (no LIT_VERTEX_COLOR)", "lit_vertex_color", False),
            knob("ours, the instruments before the iris", "draw_order", INSTRUMENTS_FIRST_ORDER),
            setting(f"ours, the chandelier lit per {'vertex' if gpu else 'fragment'} on the retina",
                    chandelier_per_vertex=gpu),
            Variant("ours, issue 16's speed-ups taken back", r.render, *issue16_taken_back(r, base)),
        ]
        effects = [
            setting("effect: depth of field (taken off)", depth_of_field=False),
            Variant("effect: chandelier (taken off)", r.render,
                    lambda: setattr(sc.chandelier.light, "intensity", 0.0),
                    lambda: setattr(sc.chandelier.light, "intensity", sc.beams[sc.chandelier.light].settings.power)),
            hidden("effect: stained vitreous (taken off)", sc.vitreous.mesh),
            hidden("effect: stained ILM (taken off)", sc.ilm.mesh),
            setting("effect: shadows (taken off)", shadows=False),
        ]
        ours = Variant("ours, every effect", r.render)
        timed = interleaved([ours, *optimisations, *effects], reps, frames)
    base_t = timed[ours.name]
    out.append(_r(f"breakdown {w}x{h}: {ours.name}", "ms_per_stereo_frame", base_t[0], "ms", None, "lower"))
    out[-1].update(spread_ms=base_t[1], cpu_ms=base_t[2], gl_renderer=name)
    log(f"  {ours.name}: {base_t[0]:.1f} ms (spread {base_t[1]:.1f}; CPU {base_t[2]:.1f} ms) on {name}")
    for v in optimisations:
        t = timed[v.name]
        res = _r(f"breakdown {w}x{h}: {v.name}", "ms_per_stereo_frame", t[0], "ms", None, "lower")
        res.update(spread_ms=t[1], cpu_ms=t[2], optimisation=verdict(base_t[:2], t[:2]),
                   cpu_saved_ms=t[2] - base_t[2], optimisation_by_cpu=verdict(base_t[2:], t[2:]), gl_renderer=name)
        out.append(res)
        log(f"  {v.name}: {t[0]:.1f} ms (spread {t[1]:.1f}; CPU {t[2]:.1f} ms, {t[2] - base_t[2]:+.1f} on ours, "
            f"spread {t[3]:.1f}): the optimisation {res['optimisation']} here; by CPU time: "
            f"{res['optimisation_by_cpu']}")
    for v in effects:
        t = timed[v.name]
        res = _r(f"breakdown {w}x{h}: {v.name}", "ms_per_stereo_frame", t[0], "ms", None, "lower")
        res.update(spread_ms=t[1], cpu_ms=t[2], effect_cost_ms=base_t[0] - t[0], effect_cpu_ms=base_t[2] - t[2],
                   gl_renderer=name)
        out.append(res)
        log(f"  {v.name}: {t[0]:.1f} ms (spread {t[1]:.1f}; CPU {t[2]:.1f} ms): the effect costs "
            f"{base_t[0] - t[0]:.1f} ms ({base_t[2] - t[2]:.1f} ms of CPU)")
    return out
