"""``ocusim session replay FILE`` in the window like a tape (``ocusim.session_replay.Tape``), under Xvfb: pause, single
step, speed and seeks over real sessions of ``ocusim run``, with the keys pressed at replayed times
(``ScriptedKeys``).

What the view shows is checked against an independent replay: a photocoagulation session's every drawn frame holds the
retina's texels of a headless replay (``build_replay``) at that frame's tick, bit for bit, before and after a seek
back (no later burn left, none painted twice); a retinopexy session's view (the endolaser attached) paints exactly the
recorded ``endolaser_shot`` events up to each frame's time, on a retina unpainted again after the seek.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np
import pytest

from ocusim.cli import main
from ocusim.live_photocoagulation import build_replay
from ocusim.recording import EVENTS_TOPIC
from ocusim.session import Session
from ocusim.session_replay import ScriptedKeys, Tape, load_session_config
from ocusim.sessionfile import read_session

SMALL = "[render]\nwidth = 160\nheight = 120\n"


def _record(tmp_path, *argv):
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL)
    session = tmp_path / "s.mcap"
    assert main(["run", *argv, "--no-window", "--config", str(cfg), "--session", str(session), "--quiet"]) == 0
    return session


@pytest.fixture(scope="module")
def photo_session(tmp_path_factory):
    """3 s of the scripted barrage (shots at 0.68, 1.33, 1.98 and 2.63 s), recorded without a view."""
    return _record(tmp_path_factory.mktemp("tape_photo"), "--mode", "photocoagulation", "--script", "--duration", "3")


class _RetinaProbe:
    """The headless replay's retina digest at the given ticks (after the laser, where the tape's view takes its
    snapshot)."""

    name = "probe"

    def __init__(self, layer, ticks: set[int]):
        self.layer, self.ticks, self.digests = layer, ticks, {}

    def open(self, sim) -> None:
        pass

    def run(self, tick, sim) -> None:
        if tick.index in self.ticks:
            texels = np.ascontiguousarray(self.layer.texture.source[..., :3])
            self.digests[tick.index] = hashlib.sha256(texels).hexdigest()

    def close(self) -> None:
        pass


class _KeysAfterFrames(ScriptedKeys):
    """A seek key (LEFT) held back until the view has drawn, in this run of the replay, a frame at or after ``lead`` s
    before the key's time (a loaded machine's view drops frames: the seek must come after frames that show the
    burns). ``frame_times()`` gives the view's frames' times so far."""

    def __init__(self, keys, frame_times, lead: float):
        super().__init__(keys)
        self.frame_times, self.lead = frame_times, lead

    def __call__(self, t: float) -> list[str]:
        if self.keys and self.keys[0][1] == "LEFT":
            times = self.frame_times()
            splits = _splits(times)
            if not any(x >= self.keys[0][0] - self.lead for x in times[splits[-1] if splits else 0:]):
                return []
        return super().__call__(t)


def _replayed_digests(path, times: list[float]) -> dict[float, str]:
    """The retina's digest in a headless replay of the session at ``path`` (3 s), at the tick of each of ``times``
    (s): time -> digest, every tick asked for hashed."""
    sf = read_session(path)
    run, _ = build_replay(sf, load_session_config(sf))
    base = run.loop.base_hz
    ticks = {round(t * base) for t in times}
    probe = _RetinaProbe(run.stages["laser"].photo.layer, ticks)
    run.loop.add(probe, base)
    Session(run.loop, run.sim, mode="replay", source="test").run(3.0)
    assert set(probe.digests) == ticks
    return {t: probe.digests[round(t * base)] for t in times}


def _splits(times: list[float]) -> list[int]:
    """Where the frames' time goes back (a new run of the replay)."""
    return [i for i in range(1, len(times)) if times[i] < times[i - 1]]


def test_a_photocoagulation_tape_shows_the_burns_of_the_replayed_time(xdisplay, photo_session, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    lines: list[str] = []
    # play to 2.2 s (three burns), seek back to 0, pause at 0.8 s, step one frame, play on, speed up at 1.2 s
    tape = Tape(photo_session, "side_by_side", speed=1.0, say=lines.append, keep_digests=True)
    tape.keys = keys = _KeysAfterFrames([(2.2, "LEFT"), (0.8, "SPACE"), (0.8, "PERIOD"), (0.8, "SPACE"), (1.2, "UP")],
                                        lambda: [t for t, _ in tape.view.inner.digests] if tape.view else [], 0.3)
    assert tape.play() == pytest.approx(3.0)
    assert tape.seeks == [0.0] and not keys.keys
    assert any(line.startswith("paused at 0.8") for line in lines) and "speed x2" in lines, lines
    frames = tape.view.inner.digests
    times = [t for t, _ in frames]
    splits = _splits(times)
    assert len(splits) == 1, times  # one seek back: the second run's frames start again near 0
    before, after = frames[:splits[0]], frames[splits[0]:]
    assert max(t for t, _ in before) > 1.9 and min(t for t, _ in after) < 0.5, times
    # the reference: a headless replay of the file, the retina hashed at every frame's tick
    reference = _replayed_digests(photo_session, times)
    wrong = [(t, d[:12], reference[t][:12]) for t, d in frames if d != reference[t]]
    assert not wrong, wrong
    # and the burns are there to be seen: the view's retina changes with the shots, and after the seek back its
    # frames before the first shot are those of an unburned retina again
    events = read_session(photo_session).topic(EVENTS_TOPIC)
    shots = [e["t"] for e in events if e["kind"] == "laser_shot" and e["data"]["grade"] != "none"]
    assert shots and shots[0] < 0.8
    early = {d for t, d in after if t < shots[0]}
    late = {d for t, d in before if t > shots[1] + 0.1}
    assert early and late and not early & late


def test_the_endolaser_s_shots_in_the_tape_up_to_the_replayed_time(xdisplay, tmp_path, monkeypatch):
    """A retinopexy session of 2 s (shots from 1.07 s on, every 0.45 s): played past the first shot, sought back to
    0 and played to the end, the view paints each shot once a run and only from its time; after the seek its retina
    is the unpainted one again."""
    session = _record(tmp_path, "--maneuver", "retinopexy", "--duration", "2")
    sf = read_session(session)
    shots = [e["t"] for e in sf.topic(EVENTS_TOPIC) if e["kind"] == "endolaser_shot"
             and e["data"]["position_mm"] is not None]
    assert len(shots) >= 2 and shots[0] < 1.3
    assert not [e for e in sf.topic(EVENTS_TOPIC) if e["kind"] in ("retina_contact_start", "retinal_break")]
    monkeypatch.setenv("DISPLAY", xdisplay)
    tape = Tape(session, "side_by_side", speed=1.0, keep_digests=True)
    # the seek waits for a frame after the first shot (up to the end of the run: a loaded machine's view is slow)
    tape.keys = keys = _KeysAfterFrames([(1.8, "LEFT")],
                                        lambda: [t for t, _, _ in tape.view.inner.frames] if tape.view else [],
                                        1.8 - shots[0] - 0.05)
    assert tape.play() == pytest.approx(2.0)
    assert tape.seeks == [0.0] and not keys.keys
    frames = tape.view.inner.frames
    times = [t for t, _, _ in frames]
    splits = _splits(times)
    assert len(splits) == 1, times
    for t, painted, _ in frames:
        assert painted == sum(1 for s in shots if s <= t + 1e-9), (t, painted)
    first = frames[0][2]  # the first frame, before any shot: the unpainted retina
    runs = (frames[:splits[0]], frames[splits[0]:])
    for part in runs:
        assert any(t > shots[0] for t, _, _ in part)
        assert all(d == first for t, _, d in part if t < shots[0])
        assert all(d != first for t, _, d in part if t > shots[0])


def test_a_seek_ahead_runs_on_from_the_current_time_and_shows_its_progress(xdisplay, photo_session, monkeypatch):
    """RIGHT at 0.4 s seeks to the end (3 s): the replay runs on in the same run (never again from 0), its progress
    on the band and in the tape's lines (target, time reached, share), each progress frame the replay's state."""
    monkeypatch.setenv("DISPLAY", xdisplay)
    lines: list[str] = []
    tape = Tape(photo_session, "side_by_side", speed=1.0, say=lines.append, keys=ScriptedKeys([(0.4, "RIGHT")]),
                keep_digests=True)
    tape.progress_every_s = 0.05  # a line and a frame every 50 ms of the seek
    assert tape.play() == pytest.approx(3.0)
    assert tape.seeks == [3.0] and tape.runs == 1
    assert "seek to 3.00 s: ahead from 0.40 s" in lines, lines
    progress = [line for line in lines if line.startswith("seeking to 3.00 s: at ")]
    assert progress and "%" in progress[-1], lines
    assert any(text.startswith("seeking to 3.00 s: at ") for _, text in tape.bands), tape.bands
    times = [t for t, _ in tape.view.inner.digests]
    assert not _splits(times), times  # never from 0 again
    assert any(0.5 < t < 2.9 for t in times), times  # frames of the seek's progress
    reference = _replayed_digests(photo_session, times)
    assert all(d == reference[t] for t, d in tape.view.inner.digests)


def test_a_seek_that_outruns_the_view_still_shows_a_progress_frame(xdisplay, photo_session, monkeypatch):
    """The frame at the seek's start takes 2 s to draw, longer than the whole seek (2.6 simulated s run ahead in
    well under a second): the seek's progress frame waits for the view rather than finding it busy all through the
    seek (which showed no frame of it), and is the replay's state at its time."""
    from ocusim.stages.slitlamp_view import SlitLampDraw

    monkeypatch.setenv("DISPLAY", xdisplay)
    draw = SlitLampDraw.run
    slow: list[float] = []

    def run(self, tick, sim):
        if tick.t >= 0.4 - 1e-9 and not slow:
            slow.append(tick.t)
            time.sleep(2.0)
        draw(self, tick, sim)

    monkeypatch.setattr(SlitLampDraw, "run", run)
    lines: list[str] = []
    tape = Tape(photo_session, "side_by_side", speed=1.0, say=lines.append, keys=ScriptedKeys([(0.4, "RIGHT")]),
                keep_digests=True, hold_at_end=False)
    tape.progress_every_s = 0.05
    assert tape.play() == pytest.approx(3.0)
    times = [t for t, _ in tape.view.inner.digests]
    assert any(0.4 + 1e-6 < t < 2.9 for t in times), (times, lines)
    reference = _replayed_digests(photo_session, times)
    assert all(d == reference[t] for t, d in tape.view.inner.digests)


def test_a_single_step_says_the_time_it_stepped_to(xdisplay, photo_session, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    lines: list[str] = []

    class Keys(ScriptedKeys):  # play on once the step said where it went (a scripted key would come mid-step)
        def __call__(self, t: float) -> list[str]:
            if not self.keys and any(line.startswith("step to ") for line in lines) and not self.pressed[2:]:
                self.pressed.append((t, "SPACE"))
                return ["SPACE"]
            return super().__call__(t)

    tape = Tape(photo_session, "side_by_side", speed=4.0, say=lines.append,
                keys=Keys([(0.5, "SPACE"), (0.5, "PERIOD")]))
    assert tape.play() == pytest.approx(3.0)
    steps = [line for line in lines if line.startswith("step to ")]
    assert len(steps) == 1, lines
    stepped = float(steps[0].split()[2])
    paused = float(next(line for line in lines if line.startswith("paused at ")).split()[2])
    assert 0 < stepped - paused <= 1 / load_session_config(read_session(photo_session)).render.display_hz + 1e-6
    assert any(text.startswith(f"paused at {stepped:.3f} s") for _, text in tape.bands), tape.bands


END = "end of the session at t = 3.000 s: seek back or close the window"


def test_the_tape_holds_its_last_frame_at_the_end_until_esc(xdisplay, photo_session, monkeypatch):
    """With ``hold_at_end`` the end holds (the band says so, the last frame drawn again): LEFT there seeks back and
    plays to the end again, where ESCAPE ends the tape."""
    monkeypatch.setenv("DISPLAY", xdisplay)
    lines: list[str] = []
    tape = Tape(photo_session, "side_by_side", speed=4.0, say=lines.append,
                keys=ScriptedKeys([(3.0, "LEFT"), (3.0, "ESCAPE")]), keep_digests=True, hold_at_end=True)
    tape.redraw_every_s = 0.05
    assert tape.play() == pytest.approx(3.0)
    assert tape.seeks == [0.0] and tape.runs == 2
    assert sum(1 for line in lines if line.startswith(END)) == 2, lines
    assert sum(1 for _, text in tape.bands if text.startswith(END)) == 2, tape.bands
    times = [t for t, _ in tape.view.inner.digests]
    assert len(_splits(times)) == 1 and max(times[:_splits(times)[0]]) > 2.9, times


def test_the_held_end_ends_when_the_window_goes(xdisplay, photo_session, monkeypatch):
    """Held at the end, the tape ends once the window is gone (its viewer process ended here)."""
    import os
    import signal

    monkeypatch.setenv("DISPLAY", xdisplay)
    lines: list[str] = []
    killed: list[int] = []

    class Keys(ScriptedKeys):
        def __call__(self, t: float) -> list[str]:
            if not killed and any(line.startswith(END) for line in lines):
                killed.append(tape.view.inner.window.pid)
                os.kill(killed[0], signal.SIGKILL)
            return []

    tape = Tape(photo_session, "side_by_side", speed=8.0, say=lines.append, keys=Keys([]), hold_at_end=True)
    tape.redraw_every_s = 0.05
    assert tape.play() == pytest.approx(3.0)
    assert killed and not tape.seeks
