"""The window sink under a real X server (Xvfb): what the windows show is read back from the server's screen."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from render.sinks import WindowError, WindowSink


def _screen(display: str) -> np.ndarray:
    from PIL import ImageGrab

    return np.asarray(ImageGrab.grab(xdisplay=display).convert("RGB"))


def _frame(h: int, w: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {k: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for k in ("left", "right")}


def _wait_for(display: str, region, expected: np.ndarray, timeout_s: float = 10.0) -> np.ndarray:
    end = time.monotonic() + timeout_s
    while True:
        got = _screen(display)[region]
        if np.array_equal(got, expected) or time.monotonic() > end:
            return got


def test_side_by_side_window_shows_the_pair(xdisplay, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    h, w = 96, 128
    with WindowSink(w, h) as sink:
        for seed in range(3):  # each frame replaces the last on screen
            views = _frame(h, w, seed)
            assert sink.show(views)
            got = _wait_for(xdisplay, np.s_[:h, :2 * w], np.concatenate([views["left"], views["right"]], axis=1))
            np.testing.assert_array_equal(got[:, :w], views["left"])
            np.testing.assert_array_equal(got[:, w:], views["right"])
        assert sink.shown == 3


def test_two_windows_one_per_eye(xdisplay, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    h, w = 80, 100
    with WindowSink(w, h, mode="two") as sink:
        views = _frame(h, w, 7)
        assert sink.show(views)
        got = _wait_for(xdisplay, np.s_[:h, :2 * w], np.concatenate([views["left"], views["right"]], axis=1))
        np.testing.assert_array_equal(got[:, :w], views["left"])
        np.testing.assert_array_equal(got[:, w:], views["right"])


def test_viewer_gone_means_closed_not_an_error(xdisplay, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    with WindowSink(64, 48) as sink:
        assert sink.show(_frame(48, 64, 0))
        os.kill(sink.pid, signal.SIGKILL)
        end = time.monotonic() + 10.0
        while sink.show(_frame(48, 64, 1)) and time.monotonic() < end:
            time.sleep(0.05)
        assert sink.closed and not sink.closed_by_user
        assert sink.failure == "the viewer process ended with code -9 (signal 9)"
        assert not sink.show(_frame(48, 64, 2))


def test_frames_of_the_wrong_size_are_refused(xdisplay, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    with WindowSink(64, 48) as sink:
        with pytest.raises(ValueError, match=r"views\['left'\]: shape \(48, 65, 3\)"):
            sink.show({"left": np.zeros((48, 65, 3), np.uint8), "right": np.zeros((48, 64, 3), np.uint8)})
        with pytest.raises(ValueError, match=r"views\['right'\]: missing"):
            sink.show({"left": np.zeros((48, 64, 3), np.uint8)})


def test_no_display_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("DISPLAY", ":9876")  # no server there
    with pytest.raises(RuntimeError, match=r"window: could not open \(.*\); a window needs a display "
                                           r"\(DISPLAY=':9876'\)"):
        WindowSink(64, 48, start_timeout_s=20.0)


def test_a_burst_never_blocks_and_the_newest_frame_is_shown(xdisplay, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    h, w = 240, 320
    with WindowSink(w, h) as sink:
        t0 = time.perf_counter()
        for seed in range(40):
            assert sink.show(_frame(h, w, seed))
        assert time.perf_counter() - t0 < 5.0
        assert sink.shown + sink.dropped == 40 and sink.shown >= 2
        last = _frame(h, w, 99)
        end = time.monotonic() + 10.0
        shown = sink.shown
        while sink.shown == shown and time.monotonic() < end:  # until a slot is free for it
            sink.show(last)
            time.sleep(0.01)
        got = _wait_for(xdisplay, np.s_[:h, :2 * w], np.concatenate([last["left"], last["right"]], axis=1))
        np.testing.assert_array_equal(got[:, :w], last["left"])


def _close_window(display: str, title: str) -> int:
    """Ask the top-level windows named ``title`` to close, as a window manager's close button does
    (``WM_DELETE_WINDOW``); how many were asked."""
    import ctypes

    from pyglet.libs.x11 import xlib

    d = xlib.XOpenDisplay(display.encode())
    assert d, f"cannot open {display}"
    try:
        root = xlib.XDefaultRootWindow(d)
        root_ret, parent = xlib.Window(), xlib.Window()
        children = ctypes.POINTER(xlib.Window)()
        n = ctypes.c_uint()
        xlib.XQueryTree(d, root, ctypes.byref(root_ret), ctypes.byref(parent), ctypes.byref(children),
                        ctypes.byref(n))
        protocols = xlib.XInternAtom(d, b"WM_PROTOCOLS", False)
        delete = xlib.XInternAtom(d, b"WM_DELETE_WINDOW", False)
        asked = 0
        for i in range(n.value):
            name = ctypes.c_char_p()
            if not xlib.XFetchName(d, children[i], ctypes.byref(name)) or not name.value:
                continue
            if name.value.decode() == title:
                ev = xlib.XEvent()
                ev.xclient.type = xlib.ClientMessage
                ev.xclient.window = children[i]
                ev.xclient.message_type = protocols
                ev.xclient.format = 32
                ev.xclient.data.l[0] = delete
                ev.xclient.data.l[1] = xlib.CurrentTime
                xlib.XSendEvent(d, children[i], False, xlib.NoEventMask, ctypes.byref(ev))
                asked += 1
        if children:
            xlib.XFree(children)
        xlib.XFlush(d)
        return asked
    finally:
        xlib.XCloseDisplay(d)


def test_closing_the_window_is_seen_and_the_viewer_ends(xdisplay, monkeypatch):
    monkeypatch.setenv("DISPLAY", xdisplay)
    with WindowSink(64, 48, title="ocusim close test") as sink:
        assert sink.show(_frame(48, 64, 0))
        proc = sink._proc
        assert _close_window(xdisplay, "ocusim close test") == 1
        end = time.monotonic() + 10.0
        while sink.show(_frame(48, 64, 1)) and time.monotonic() < end:
            time.sleep(0.02)
        assert sink.closed and sink.closed_by_user and sink.failure is None
        assert proc.wait(10) == 0  # the viewer ended by itself, cleanly


def test_ctrl_c_in_the_terminal_is_the_callers_to_handle(xdisplay, monkeypatch):
    # The terminal sends SIGINT to the whole process group: the viewer leaves it to the caller, which ends the
    # run and then closes the window.
    monkeypatch.setenv("DISPLAY", xdisplay)
    with WindowSink(64, 48) as sink:
        assert sink.show(_frame(48, 64, 0))
        os.kill(sink.pid, signal.SIGINT)
        time.sleep(0.3)
        views = _frame(48, 64, 1)
        assert sink.show(views) and not sink.closed
        got = _wait_for(xdisplay, np.s_[:48, :128], np.concatenate([views["left"], views["right"]], axis=1))
        np.testing.assert_array_equal(got[:, :64], views["left"])


def test_a_failed_start_leaves_no_viewer_and_no_shared_memory(monkeypatch):
    before = set(os.listdir("/dev/shm"))
    monkeypatch.setenv("DISPLAY", ":9874")
    with pytest.raises(WindowError):
        WindowSink(64, 48, start_timeout_s=20.0)
    assert set(os.listdir("/dev/shm")) - before == set()
