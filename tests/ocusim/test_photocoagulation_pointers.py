"""What the LED-stream commands and ``ocusim run`` say of the photocoagulation mode: a demo's stream (no session: no
checksums) is not pointed to ``ocusim session info``, which refuses it, while a run's session is; ``--duration``
is held to one physics tick, the mode having no cameras whose exposure it could be held to."""

from __future__ import annotations

from ocusim.cli import main


def _run(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, " ".join(out.out.split()), " ".join(out.err.split())


def test_the_stream_commands_point_a_demo_s_stream_and_a_session_where_they_are_read(capsys, tmp_path):
    out = tmp_path / "d"
    assert _run(capsys, "demo", "--mode", "photocoagulation", "--duration", "0.5", "--no-render", "--out", out,
                "--quiet")[0] == 0
    stream = out / "stream.mcap"
    code, said, _ = _run(capsys, "stream", "info", stream)
    assert code == 0 and "no camera exposure to track: a recording of the photocoagulation mode" in said, said
    assert "it is no session" in said and f"`ocusim session info {stream}`" not in said, said
    assert _run(capsys, "session", "info", stream)[0] == 1  # refused: what the pointer must not send one to
    code, _, err = _run(capsys, "replay", stream, "--quiet")
    assert code == 1 and "laser_exercise_end" in err and "it is no session" in err, err
    session = tmp_path / "s.mcap"
    assert _run(capsys, "run", "--mode", "photocoagulation", "--script", "--no-render", "--duration", "0.3",
                "--session", session, "--quiet")[0] == 0
    code, said, _ = _run(capsys, "stream", "info", session)
    assert code == 0 and f"`ocusim session info {session}`" in said and "--check" in said, said
    assert _run(capsys, "session", "info", session)[0] == 0


def test_duration_is_held_to_one_physics_tick_in_the_slit_lamp_mode(capsys, tmp_path):
    session = tmp_path / "s.mcap"
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", "--script", "--no-render", "--duration", "0.0005",
                        "--session", session)
    assert code == 2 and "shorter than one physics tick: must be at least 0.001 s" in err, err
    assert "[loop] physics_hz = 1000 Hz" in err and "camera" not in err.replace("has no cameras", ""), err
    assert not session.exists()
    cfg = tmp_path / "c.toml"
    cfg.write_text("[loop]\nphysics_hz = 500\ncamera_hz = 250\n")
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", "--script", "--no-render", "--duration", "0.001",
                        "--session", session, "--config", cfg)
    assert code == 1 and f"[loop] physics_hz of {cfg} = 500 Hz" in err, err  # the file's rate: the file's fault too
    # one tick is a run (the vitrectomy mode still needs one exposure)
    assert _run(capsys, "run", "--mode", "photocoagulation", "--script", "--no-render", "--duration", "0.001",
                "--session", session, "--quiet")[0] == 0
    assert _run(capsys, "session", "replay", session, "--check")[0] == 0
    code, _, err = _run(capsys, "run", "--no-render", "--duration", "0.001", "--session", tmp_path / "v.mcap")
    assert code == 2 and "one exposure at [loop] camera_hz = 250 Hz" in err, err
    code, _, err = _run(capsys, "run", "--mode", "photocoagulation", "--script", "--no-render", "--duration", "-1",
                        "--session", session, "--force")
    assert code == 2 and "out of range" in err, err
