"""The window's process: pyglet windows showing the stereo frames that :class:`render.sinks.WindowSink` sends.

The window lives in a process of its own. A window's GL context (GLX) and the renderer's EGL context do not mix
in one thread: drawn from the render thread, the window stayed black (checked under Xvfb). A process of its own
also keeps the simulation loop from waiting on the display: frames go through shared memory, two slots, and a
frame that finds both slots still being shown is dropped, not waited for.

The viewer is ``python -m render.viewer SHM WIDTH HEIGHT MODE TITLE``, a fresh interpreter (no GL state, no
threads, no re-run of the caller's main script). Lines on its stdin: ``frame SLOT``, ``quit``; on its stdout:
``ready`` or ``error TEXT`` once at start, ``shown SLOT`` when a slot is free again, ``closed`` when the user closed
a window. It also ends when its stdin closes (the parent went away).

Where the environment names a Unix datagram socket in ``OCUSIM_VIEWER_EVENTS``, the windows' keys and pointer go
there, one datagram each: ``key_press NAME``, ``key_release NAME`` (pyglet's key names: ``A``, ``SPACE``, ``UP``),
``drag DX DY BUTTONS`` (pixels, pyglet's button mask: 1 left, 4 right) and ``scroll DY`` (a live run moves the
instruments with them; a replay's tape reads its keys). A datagram that cannot be sent is dropped: the window never
waits for its reader.
"""

from __future__ import annotations

import os
import select
import signal
import sys
from multiprocessing import resource_tracker, shared_memory

import numpy as np

POLL_S = 0.004  # the viewer's wait for a message between event dispatches


def slots(shm: shared_memory.SharedMemory, height: int, width: int) -> np.ndarray:
    """The shared frames: (2 slots, 2 eyes, H, W, 3) uint8 over ``shm``'s buffer."""
    return np.ndarray((2, 2, height, width, 3), np.uint8, buffer=shm.buf)


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def main(shm_name: str, width: int, height: int, mode: str, title: str) -> int:
    """The viewer process: open the windows, then show each frame announced on stdin until told to quit, stdin
    closes or a window is closed."""
    # Ctrl-C in the terminal reaches the whole process group: the parent decides, and ends the viewer with
    # ``quit`` or by closing its stdin.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import pyglet

        shm = shared_memory.SharedMemory(name=shm_name)
        # The parent owns the memory: Python 3.12 registers an attached segment with this process's resource
        # tracker too, which would unlink it when the viewer ends.
        resource_tracker.unregister(shm._name, "shared_memory")
        if mode == "side_by_side":
            windows = {"both": pyglet.window.Window(2 * width, height, caption=title)}
        else:
            # One display per eye where there are two screens, else side by side on the one.
            screens = pyglet.display.get_display().get_screens()
            windows = {}
            for i, k in enumerate(("left", "right")):
                screen = screens[i] if len(screens) > 1 else screens[0]
                w = windows[k] = pyglet.window.Window(width, height, caption=f"{title} ({k})", screen=screen)
                w.set_location(screen.x + (0 if len(screens) > 1 else i * width), screen.y)
    except Exception as e:  # noqa: BLE001 - any failure to open is reported to the parent, which raises it
        _say(f"error {type(e).__name__}: {e}".replace("\n", " "))
        return 1
    closed: list[bool] = []
    for w in windows.values():
        w.on_close = lambda: closed.append(True)
    _forward_input(pyglet, windows)
    frames = slots(shm, height, width)
    _say("ready")
    try:
        _show_frames(pyglet, windows, frames, mode, closed)
        if closed:
            _say("closed")
    except (BrokenPipeError, ConnectionResetError):
        pass  # the parent went away: nobody to tell
    finally:
        for w in windows.values():
            w.close()
        del frames
        shm.close()
    return 0


def _forward_input(pyglet, windows: dict) -> None:
    """Send the windows' keys and pointer to ``OCUSIM_VIEWER_EVENTS`` (see the module docstring), if set."""
    import socket

    path = os.environ.get("OCUSIM_VIEWER_EVENTS")
    if not path:
        return
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setblocking(False)

    def send(text: str) -> None:
        try:
            sock.sendto(text.encode(), path)
        except OSError:
            pass  # the reader is gone or full: a dropped key, never a stalled window

    key = pyglet.window.key
    for w in windows.values():
        # Escape would close a pyglet window by default: here it is a key like the others
        w.on_key_press = lambda symbol, modifiers: (send(f"key_press {key.symbol_string(symbol)}"), True)[1]
        w.on_key_release = lambda symbol, modifiers: send(f"key_release {key.symbol_string(symbol)}")
        w.on_mouse_drag = lambda x, y, dx, dy, buttons, modifiers: send(f"drag {dx} {-dy} {buttons}")
        w.on_mouse_scroll = lambda x, y, scroll_x, scroll_y: send(f"scroll {scroll_y}")


class LineReader:
    """Lines from a file descriptor, without blocking (Python's buffered readers hide lines from ``select``); both
    ends of the viewer's pipes read with it."""

    def __init__(self, fd: int):
        self.fd = fd
        self.buf = b""
        self.eof = False

    def read(self, timeout_s: float) -> list[bytes]:
        """The complete lines that arrived within ``timeout_s`` (all of those waiting, none if none came)."""
        if select.select([self.fd], [], [], timeout_s)[0]:
            chunk = os.read(self.fd, 65536)
            if not chunk:
                self.eof = True
            self.buf += chunk
        *lines, self.buf = self.buf.split(b"\n")
        return lines


def _show_frames(pyglet, windows: dict, frames: np.ndarray, mode: str, closed: list) -> None:
    import ctypes

    from pyglet import gl

    stdin = LineReader(sys.stdin.fileno())
    textures: dict = {}  # a window's texture, made once (an image blitted makes a texture of its own every frame)
    while not closed:
        for w in windows.values():
            w.dispatch_events()
        lines = stdin.read(POLL_S)
        if b"quit" in lines or stdin.eof:
            return
        slots_waiting = [int(line.split()[1]) for line in lines if line.startswith(b"frame ")]
        if not slots_waiting:
            continue
        # Only the newest of the frames waiting is drawn; the older ones' slots are handed back at once. Each eye
        # copied out of its slot with its rows bottom-up, as GL's textures run: one copy, before the slot goes back.
        k = slots_waiting[-1]
        left, right = (np.ascontiguousarray(frames[k, e, ::-1]) for e in (0, 1))
        for slot in slots_waiting:
            _say(f"shown {slot}")
        parts = {"both": ((left, 0), (right, left.shape[1]))} if mode == "side_by_side" else \
            {"left": ((left, 0),), "right": ((right, 0),)}
        for key, w in windows.items():
            w.switch_to()
            tex = textures.get(key)
            if tex is None:
                h = parts[key][0][0].shape[0]
                wd = sum(img.shape[1] for img, _ in parts[key])
                tex = textures[key] = pyglet.image.Texture.create(wd, h, internalformat=gl.GL_RGB8, fmt=gl.GL_RGB)
            gl.glBindTexture(tex.target, tex.id)
            gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)
            for img, x in parts[key]:
                gl.glTexSubImage2D(tex.target, 0, x, 0, img.shape[1], img.shape[0], gl.GL_RGB, gl.GL_UNSIGNED_BYTE,
                                   img.ctypes.data_as(ctypes.POINTER(ctypes.c_ubyte)))
            w.clear()
            tex.blit(0, 0)
            w.flip()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]))
