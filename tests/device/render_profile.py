"""Device run: where a stereo frame's time goes at 1280x1024 per eye on the GPU (EGL), as JSON on stdout
(``render_profile.py [W H] [--every-effect]``); or, with ``--passes``, pass by pass on any GL, llvmpipe included
(``render_profile.py 640 480 --passes [--threads 1,2]``); with ``--fps``, the stereo frames/s with every effect on
(``render_profile.py 640 480 --fps``), and with ``--against DIR`` those of this tree and of the checkout ``DIR``
(``git worktree add /tmp/render_base REV``), in two processes taking turns, the load beside them.

Splits the synchronous frame into the CPU's submission, the wait for the GPU (``glFinish``) and the readback, and
times the readback variants: RGB (what the renderer does), RGBA, and a pixel-buffer object read one frame late
(the GPU's copy overlaps the next frame's submission).

``--passes``: one every-effect stereo frame (the benchmark's scene and settings) timed pass by pass, each pass
between two ``glFinish``: the footprints, each lamp's shadow map, the clear, each eye's lit pass (with the main
thread's CPU time in it: Python, pyrender's objects, the driver's vertex work and binning on llvmpipe), the
readbacks, each eye's depth of field; wall and process CPU time (every thread, the rasteriser's included) per frame.
``--threads 1,2`` runs it once per ``LP_NUM_THREADS`` value, each in a process of its own; ``--live`` profiles the
look ``ocusim run`` draws by default (shadows, the membrane, ``--gel`` the stained vitreous; :func:`live_scene`)
instead.

``--features [NAME,...]`` (with ``--live [--gel]`` for the live look): what each of mesh.frag's per-fragment features
costs on this GL, taken out one at a time (``ocusim.bench.render.SHADER_FEATURES``; all of them by default), each
variant in a process of its own beside the unchanged shaders, interleaved, with its image's difference from ours
(``render_profile.py 640 480 --features "soft shadow taps,specular" --live --gel``).
"""

import ctypes
import json
import os
import statistics
import sys
import time
from dataclasses import replace

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
from OpenGL import GL  # noqa: E402

from ocusim.bench.render import _peel_scene  # noqa: E402
from render.stereo import RenderSettings, StereoRenderer  # noqa: E402

W, H = (int(x) for x in (sys.argv[1:3] if len(sys.argv) > 2 and sys.argv[1].isdigit() else (1280, 1024)))
EVERY_EFFECT = "--every-effect" in sys.argv  # the chandelier, the flap, the stains, the damage (not the blur)
FRAMES = 60
LIVE = "--live" in sys.argv  # --passes of the live run's look (ocusim run's defaults) instead of every effect


def live_scene(width: int, height: int):
    """The look ``ocusim run`` draws by default (``ocusim.live.run_live``'s render stage: a 1024-px retina texture
    at 800 px or less, the lamp's shadows, the membrane; no chandelier, no depth of field; the stained vitreous'
    specks with ``--gel``, as a run with a vitreous stage draws them) at the peel maneuver's 2 s: (scene, what to
    hand the renderer each frame)."""
    from mechanical.rig import default_rig
    from ocusim.bench.render import _gel, peel_posed
    from render.tissue import membrane_disc

    R = default_rig().eye_radius_mm
    sc = peel_posed(width, height, texture_px=1024 if width <= 800 else 2048)
    sc.stain_vitreous(True)
    disc, gel = membrane_disc(R), _gel(R) if "--gel" in sys.argv else None

    def hand(r):
        r.set_membrane(disc)
        if gel is not None:
            r.set_vitreous(gel)

    return sc, hand


def median_ms(ts):
    return round(1000.0 * statistics.median(ts), 3)


def profile(msaa: int, out: dict) -> dict:
    """One sample count's timings."""
    sc, hand = _peel_scene(W, H, every_effect=EVERY_EFFECT)
    with StereoRenderer(sc, RenderSettings(shadows=True, msaa_samples=msaa)) as r:
        hand(r)
        fr = r.gl.renderer
        fr.keep_still_shadows = False  # the shadow maps drawn every frame, as in a frame whose casters moved
        out["gl_renderer"] = r.gl.gl_renderer_name()
        for _ in range(5):
            r.render()
        total = []
        for _ in range(FRAMES):
            t0 = time.perf_counter()
            r.render()
            total.append(time.perf_counter() - t0)
        # The same frames, split: submission, GPU wait, readback.
        orig = fr._read_rows
        parts = {"finish": [], "read": []}

        def timed(h):
            t0 = time.perf_counter()
            GL.glFinish()
            t1 = time.perf_counter()
            px = orig(h)
            parts["finish"].append(t1 - t0)
            parts["read"].append(time.perf_counter() - t1)
            return px

        fr._read_rows = timed
        split = []
        for _ in range(FRAMES):
            t0 = time.perf_counter()
            r.render()
            split.append(time.perf_counter() - t0)
        fr._read_rows = orig
        sub = [a - b - c for a, b, c in zip(split, parts["finish"], parts["read"], strict=True)]
        key = f"msaa{msaa}"
        out[key] = {"frame_ms": median_ms(total), "submit_ms": median_ms(sub),
                    "gpu_wait_ms": median_ms(parts["finish"]), "readback_rgb_ms": median_ms(parts["read"])}
        # Readback variants on the finished framebuffer.
        h2 = 2 * H
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, fr._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        for fmt, n, name in ((GL.GL_RGBA, 4, "readback_rgba_ms"), (GL.GL_BGRA, 4, "readback_bgra_ms"),
                             (GL.GL_RGB, 3, "readback_rgb_again_ms")):
            buf = np.empty((h2, W, n), np.uint8)
            ts = []
            for _ in range(20):
                GL.glFinish()
                t0 = time.perf_counter()
                GL.glReadPixels(0, 0, W, h2, fmt, GL.GL_UNSIGNED_BYTE, buf)
                ts.append(time.perf_counter() - t0)
            out[key][name] = median_ms(ts)
        # Pixel-buffer objects: read into one while the other, filled last frame, is mapped and copied.
        size = h2 * W * 3
        pbos = GL.glGenBuffers(2)
        for b in pbos:
            GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, b)
            GL.glBufferData(GL.GL_PIXEL_PACK_BUFFER, size, None, GL.GL_STREAM_READ)
        GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, 0)

        k = [0]

        def pbo_read(h):
            w = fr.viewport_width
            fr._bind_for_readback(h)
            GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, pbos[k[0] % 2])
            GL.glReadPixels(0, 0, w, h, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, ctypes.c_void_p(0))
            GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, pbos[(k[0] + 1) % 2])
            px = np.empty((h, w, 3), np.uint8)
            if k[0] > 0:
                ptr = GL.glMapBufferRange(GL.GL_PIXEL_PACK_BUFFER, 0, size, GL.GL_MAP_READ_BIT)
                ctypes.memmove(px.ctypes.data, ptr, size)
                GL.glUnmapBuffer(GL.GL_PIXEL_PACK_BUFFER)
            GL.glBindBuffer(GL.GL_PIXEL_PACK_BUFFER, 0)
            k[0] += 1
            return px

        fr._read_rows = pbo_read
        for _ in range(3):
            r.render()
        ts = []
        for _ in range(FRAMES):
            t0 = time.perf_counter()
            r.render()
            ts.append(time.perf_counter() - t0)
        fr._read_rows = orig
        out[key]["frame_pbo_one_late_ms"] = median_ms(ts)
        GL.glDeleteBuffers(2, pbos)
    return out[key]


def passes(frames: int = 12) -> dict:
    """The ``--passes`` profile (see the module docstring): name -> median ms per frame (wall, CPU)."""
    from ocusim.bench.render import _every_effect

    gpu = "--gpu" in sys.argv
    if LIVE:
        sc, hand = live_scene(W, H)
        settings = RenderSettings(shadows=True, msaa_samples=4 if gpu else 0)
    else:
        sc, hand = _peel_scene(W, H, every_effect=True)
        # The eyes' depth of field one after the other: each timed between two glFinish of this thread's context.
        settings = replace(_every_effect(gpu, 4 if gpu else 0), parallel_dof=False)
    with StereoRenderer(sc, settings) as r:
        hand(r)
        fr = r.gl.renderer
        fr.keep_still_shadows = False  # the shadow maps drawn every frame, as in a frame whose casters moved
        rows: dict[str, list] = {}
        current = {"frame": 0}

        def timed(obj, attr: str, name):
            orig = getattr(obj, attr)

            def call(*a, **k):
                GL.glFinish()
                w0, c0, t0 = time.perf_counter(), time.process_time(), time.thread_time()
                out = orig(*a, **k)
                t1 = time.thread_time()
                GL.glFinish()
                label = name(*a) if callable(name) else name
                rows.setdefault(label, {}).setdefault(current["frame"], [0.0, 0.0, 0.0])
                acc = rows[label][current["frame"]]
                acc[0] += time.perf_counter() - w0
                acc[1] += time.process_time() - c0
                acc[2] += t1 - t0
                return out

            setattr(obj, attr, call)

        eye = {0: "left", 1: "right"}
        timed(fr, "_footprint_pass", lambda scene, ln, poses: f"footprint {ln.name}")
        timed(fr, "_shadow_pass", lambda scene, ln, poses: f"shadow map {ln.name}")
        timed(fr, "_clear", "clear")
        timed(fr, "_lit_pass", lambda scene, cam, lamps, shadows, slot, poses: f"lit pass {eye.get(slot, slot)}")
        timed(fr, "_read_rows", "colour readback")
        timed(fr, "read_depth", "depth readback")
        if r._dof is not None:
            dof = r._dof
            n = {"k": 0}

            def which(*a):
                n["k"] += 1
                return f"depth of field {eye[(n['k'] - 1) % 2]}"

            timed(dof, "of_depth_buffer", which)
        for _ in range(3):
            r.render()
        rows.clear()
        whole = []
        for k in range(frames):
            current["frame"] = k
            w0, c0 = time.perf_counter(), time.process_time()
            if LIVE:  # a live frame hands the renderer the membrane's and the gel's views anew
                hand(r)
                t_up = time.perf_counter() - w0, time.process_time() - c0, 0.0
                rows.setdefault("membrane and gel uploads", {})[k] = list(t_up)
            r.render()
            whole.append((time.perf_counter() - w0, time.process_time() - c0))
        # The same frames without the glFinish between passes.
        for name in ("_footprint_pass", "_shadow_pass", "_clear", "_lit_pass", "_read_rows", "read_depth"):
            delattr(fr, name) if name in vars(fr) else None
        if r._dof is not None and "of_depth_buffer" in vars(dof):
            del dof.of_depth_buffer
        free = []
        for _ in range(frames):
            w0, c0 = time.perf_counter(), time.process_time()
            if LIVE:
                hand(r)
            r.render()
            free.append((time.perf_counter() - w0, time.process_time() - c0))
        out = {"gl_renderer": r.gl.gl_renderer_name(), "size": f"{W}x{H}",
               "lp_num_threads": os.environ.get("LP_NUM_THREADS", "(default)"), "load_1min": os.getloadavg()[0]}
        for label, per_frame in rows.items():
            v = list(per_frame.values())
            out[label] = {"wall_ms": median_ms([a[0] for a in v]), "cpu_ms": median_ms([a[1] for a in v]),
                          "main_thread_cpu_ms": median_ms([a[2] for a in v])}
        out["frame, split by glFinish"] = {"wall_ms": median_ms([a for a, _ in whole]),
                                           "cpu_ms": median_ms([b for _, b in whole])}
        out["frame"] = {"wall_ms": median_ms([a for a, _ in free]), "cpu_ms": median_ms([b for _, b in free])}
    return out


# A worker of --fps/--against: the every-effect peel scene of the tree it runs in (its cwd, first on sys.path), warmed
# up; each line "N" on stdin renders N stereo frames and answers a JSON list of [wall s, process CPU s] a frame.
# With a third argument (--features), a directory of shaders the renderer draws with, the look of this script's flags
# (--live, --gel: its live_scene, which a live frame hands the membrane and gel anew) and, fourth, where the last
# warm-up frame's stereo image goes (.npy).
WORKER = """
import json, os, sys, time
sys.path.insert(0, os.getcwd())
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
from ocusim.bench.render import _every_effect, _peel_scene
from render.stereo import RenderSettings, StereoRenderer
W, H = int(sys.argv[1]), int(sys.argv[2])
feature_run = len(sys.argv) > 4
if feature_run:
    from pathlib import Path
    import render.programs
    render.programs.SHADER_DIR = Path(sys.argv[3])
live = feature_run and "--live" in sys.argv
if live:
    sys.path.insert(0, os.path.join(os.getcwd(), "tests", "device"))
    from render_profile import live_scene
    sc, hand = live_scene(W, H)
    settings = RenderSettings(shadows=True, msaa_samples=0)
else:
    sc, hand = _peel_scene(W, H, every_effect=True)
    settings = _every_effect(False, 0)
r = StereoRenderer(sc, settings)
hand(r)
r.gl.renderer.keep_still_shadows = False  # the shadow maps drawn every frame (an attribute unread by older trees)
for _ in range(5):
    img = r.render()
if feature_run:
    import numpy as np
    np.save(sys.argv[4], np.concatenate([img["left"], img["right"]], axis=1))
print(json.dumps(r.gl.gl_renderer_name()), flush=True)
for line in sys.stdin:
    out = []
    for _ in range(int(line)):
        w0, c0 = time.perf_counter(), time.process_time()
        if live:
            hand(r)
        r.render()
        out.append([time.perf_counter() - w0, time.process_time() - c0])
    print(json.dumps(out), flush=True)
"""


def fps(trees: dict[str, str], rounds: int = 8, frames: int = 6, extra: dict[str, list[str]] | None = None) -> dict:
    """Stereo frames/s with every effect on, at W x H per eye, of each tree (name -> directory): one process a tree,
    each warmed up, then ``rounds`` rounds of ``frames`` frames, the trees taking turns (round k starts with the
    k-th tree); medians over every frame of the wall and the process's CPU time (its every thread), and the load.
    ``extra``: more arguments of a tree's worker (name -> list; :func:`features`)."""
    import subprocess

    extra = extra or {}
    procs = {name: subprocess.Popen([sys.executable, "-c", WORKER, str(W), str(H), *extra.get(name, [])], cwd=d,
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for name, d in trees.items()}
    try:
        gl = {name: json.loads(p.stdout.readline()) for name, p in procs.items()}
        times: dict[str, list] = {name: [] for name in trees}
        names = list(trees)
        load = [os.getloadavg()[0]]
        for k in range(rounds):
            for name in names[k % len(names):] + names[:k % len(names)]:
                p = procs[name]
                p.stdin.write(f"{frames}\n")
                p.stdin.flush()
                times[name] += json.loads(p.stdout.readline())
            load.append(os.getloadavg()[0])
    finally:
        for p in procs.values():
            p.stdin.close()
            p.wait()
    out = {"size": f"{W}x{H}", "load_1min": [round(min(load), 2), round(max(load), 2)],
           "frames_each": rounds * frames}
    for name, ts in times.items():
        wall = statistics.median(t[0] for t in ts)
        out[name] = {"stereo_frames_per_s": round(1.0 / wall, 2), "wall_ms": median_ms([t[0] for t in ts]),
                     "cpu_ms": median_ms([t[1] for t in ts]), "gl_renderer": gl[name]}
    return out


def features(names: list[str], rounds: int = 8, frames: int = 5) -> dict:
    """The ``--features`` profile: the CPU time of a stereo frame (every effect, or ``--live [--gel]``'s look) with
    each of mesh.frag's features taken out (``ocusim.bench.render.SHADER_FEATURES``, ``names``), one process a
    variant beside one drawing with the shaders unchanged ("ours"), interleaved as :func:`fps` does; and each
    variant's image against ours (grey levels: the largest difference, the mean, the share of channels off by
    more than 2), so that what a feature costs is set beside what it draws. ``LP_NUM_THREADS`` as the caller's
    (1 by default here: a rasteriser thread's time adds up in the process's CPU time alike under any load)."""
    import tempfile

    from ocusim.bench.render import shader_variant

    os.environ.setdefault("LP_NUM_THREADS", "1")
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    flags = [f for f in ("--live", "--gel") if f in sys.argv]
    with tempfile.TemporaryDirectory(prefix="ocusim-features-") as tmp:
        variants = {"ours": []} | {name: [name] for name in names}
        extra = {}
        for k, (label, taken) in enumerate(variants.items()):
            d = shader_variant(taken, os.path.join(tmp, f"shaders{k}"))
            extra[label] = [str(d), os.path.join(tmp, f"image{k}.npy"), *flags]
        res = fps({label: here for label in variants}, rounds=rounds, frames=frames, extra=extra)
        ours = np.load(extra["ours"][1]).astype(np.int16)
        for label in variants:
            diff = np.abs(np.load(extra[label][1]).astype(np.int16) - ours)
            res[label].pop("stereo_frames_per_s")
            res[label] |= {"cpu_saved_ms": round(res["ours"]["cpu_ms"] - res[label]["cpu_ms"], 2),
                           "image_max_diff": int(diff.max()), "image_mean_diff": round(float(diff.mean()), 3),
                           "image_share_off_by_more_than_2": round(float((diff > 2).mean()), 4)}
    res["look"] = "live" + (" with the gel" if "--gel" in flags else "") if "--live" in flags else "every effect"
    res["lp_num_threads"] = os.environ["LP_NUM_THREADS"]
    return res


def main() -> None:
    if "--features" in sys.argv:
        from ocusim.bench.render import SHADER_FEATURES

        i = sys.argv.index("--features")
        arg = sys.argv[i + 1] if len(sys.argv) > i + 1 and not sys.argv[i + 1].startswith("--") else ""
        names = [n.strip() for n in arg.split(",") if n.strip()] or list(SHADER_FEATURES)
        res = features(names)
        print(json.dumps(res))
        for name in ["ours", *names]:
            v = res[name]
            print(f"{name}: CPU {v['cpu_ms']} ms a stereo frame ({v['cpu_saved_ms']:+} saved), image off by up to "
                  f"{v['image_max_diff']} grey levels (mean {v['image_mean_diff']})")
        print(f"{res['look']}, {res['size']} per eye, LP_NUM_THREADS {res['lp_num_threads']}, load "
              f"{res['load_1min'][0]}-{res['load_1min'][1]}")
        return
    if "--fps" in sys.argv or "--against" in sys.argv:
        here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        trees = {"this tree": here}
        if "--against" in sys.argv:
            trees["against"] = os.path.abspath(sys.argv[sys.argv.index("--against") + 1])
        res = fps(trees)
        print(json.dumps(res))
        for name in trees:
            print(f"{name}: {res[name]['stereo_frames_per_s']} stereo frames/s at {res['size']} per eye, every effect "
                  f"(wall {res[name]['wall_ms']} ms, CPU {res[name]['cpu_ms']} ms a frame; load "
                  f"{res['load_1min'][0]}-{res['load_1min'][1]})")
        return
    if "--passes" in sys.argv:
        if "--threads" in sys.argv:
            import subprocess

            values = sys.argv[sys.argv.index("--threads") + 1].split(",")
            args = [a for i, a in enumerate(sys.argv) if a != "--threads" and sys.argv[i - 1] != "--threads"]
            res = []
            for t in values:
                env = dict(os.environ, LP_NUM_THREADS=t)
                run = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True, check=True)
                res.append(json.loads(run.stdout.strip().splitlines()[-1]))
            print(json.dumps(res))
        else:
            print(json.dumps(passes()))
        return
    out: dict = {"size": f"{W}x{H}"}
    for msaa in (4, 0):
        profile(msaa, out)
    print(json.dumps(out))

if __name__ == "__main__":
    main()
