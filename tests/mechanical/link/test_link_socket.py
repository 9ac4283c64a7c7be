"""The emulator on ``socket://127.0.0.1:PORT``: it listens on localhost only, a reader opens it with pyserial's
socket URL, exposures come whole, and a connection dropped by the device is lost, reopened and recovered."""

from __future__ import annotations

import socket

from mechanical.link import LinkReader, SocketServerPort, frames_source, parse_faults, start_emulator

from .test_link_pty import N_CAMERAS, description, read_until_stopped, synthetic_frames


def test_the_server_listens_on_localhost_only_by_default():
    port = SocketServerPort()
    try:
        host, number = port.server.getsockname()[:2]
        assert host == "127.0.0.1" and port.url == f"socket://127.0.0.1:{number}"
        # another address of this machine does not reach it
        try:
            others = {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
        except OSError:  # a host name that does not resolve: only the loopback to try
            others = set()
        others = (others | {"127.0.0.2"}) - {"127.0.0.1"}  # 127.0.0.2 is this machine too, not the bound address
        for addr in others:
            s = socket.socket()
            s.settimeout(0.5)
            try:
                assert s.connect_ex((addr, number)) != 0
            finally:
                s.close()
    finally:
        port.close()


def test_a_socket_link_with_a_dropped_connection():
    desc = description(camera_hz=200.0, sensor_hz=50.0, lost_after_s=0.15, reconnect_s=0.05)
    port = SocketServerPort("127.0.0.1", 0)
    reader = LinkReader(port.url, desc, n_cameras=N_CAMERAS).open()
    frames = synthetic_frames(300, 200.0, 9)
    handle = start_emulator(frames_source(frames, N_CAMERAS, 200.0, desc), parse_faults("disconnect=0.5:0.4"),
                            description=desc, port=port)
    ex, events, report = read_until_stopped(reader, handle, 6.0, 0.05)
    ins = [e for e in events if e.kind.startswith("input_")]
    (i,) = [k for k, e in enumerate(ins) if e.kind == "input_lost" and e.data["reason"].startswith("port failed")]
    # the connection dropped for 0.4 s: lost at once, recovered once the device took the reader back
    assert ins[i + 1].kind == "input_recovered" and 0.3 < ins[i + 1].data["lost_s"] < 0.7, events
    assert reader.stats.opens >= 2 and reader.stats.corrupt == 0
    assert report.not_sent["disconnect"] > 0
    got = [e.frame for e in ex]
    assert got == sorted(set(got)) and got[0] == 0 and got[-1] == 299
    # every exposure before the drop and after the reconnection came whole
    assert all(e.complete for e in ex)
    assert len(got) >= 300 - report.not_sent["disconnect"] / 3 - 40
