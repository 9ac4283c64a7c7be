"""``ocusim rescore`` over a hundred recorded sessions on a local Dask cluster equals the serial result, before and
after the weights change."""

from __future__ import annotations

import json

import numpy as np
import pytest

N = 100


@pytest.fixture
def hundred(user_env, tmp_path, write_session, cli):
    """An admin and a student with N small navigation sessions of varied skill, recorded with their scores."""
    from training.auth import hash_password
    from training.curriculum import find_exercise
    from training.records import open_records
    from training.scoring import score_session
    from training.session_data import file_sha256, read_session

    ex = find_exercise("navigation")
    r = open_records()
    r.add_user("root", "admin", hash_password("rootpass1"))
    sam = r.add_user("sam", "student", "x")
    rng = np.random.default_rng(7)
    for i in range(N):
        reached = int(rng.integers(0, 5))
        events = [(0.0, "exercise_start", {"exercise": "navigation", "targets": 4})]
        events += [(0.2 + 0.3 * k, "target_reached", {"target": k, "distance_mm": 0.1}) for k in range(reached)]
        for c in range(int(rng.integers(0, 3))):
            events += [(1.5 + c, "retina_contact_start", {"trocar": "tool", "force_n": 0.002}),
                       (1.7 + c, "retina_contact_end", {"trocar": "tool", "peak_force_n": float(rng.uniform(0, 0.01)),
                                                        "duration_s": 0.2})]
        end = float(rng.uniform(3.0, 8.0))
        events.append((end, "exercise_end", {"exercise": "navigation", "peeled_fraction": 0.0,
                                             "targets_reached": reached}))
        t = np.linspace(0, end, 40)
        tool = np.column_stack([np.cumsum(rng.normal(0, 0.5, 40)), np.zeros(40), np.full(40, -11.0)])
        path = write_session(tmp_path / f"s{i:03d}.mcap", sorted(events, key=lambda e: e[0]), t, tool)
        score = score_session(ex, read_session(path).data).to_json()
        r.add_session(sam, path, file_sha256(path), path.stat().st_size, "navigation", score, "w0")
    r.close()
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    return tmp_path


def test_rescore_on_dask_equals_serial(hundred, cli, tmp_path):
    """After a change of weights (an expert's version of the exercise), every score is recomputed: on a local Dask
    cluster of two processes, the same as in this process."""
    from training.curriculum import CURRICULUM_DIR
    from training.records import open_records

    r = open_records()
    recorded = {s.id: s.scores[0].score for s in r.sessions()}
    text = (CURRICULUM_DIR / "01_navigation.toml").read_text().replace("points = 5.0", "points = 15.0")
    text = text.replace("weight = 40.0", "weight = 10.0")
    r.put_exercise("navigation", text, "w1", r.user("root"))
    r.close()
    code, out, err = cli("rescore", "--workers", "2", "--json")
    assert code == 0, err
    parallel = json.loads(out.strip().splitlines()[-1])["scores"]
    code, out, err = cli("rescore", "--serial", "--json")
    assert code == 0, err
    serial = json.loads(out.strip().splitlines()[-1])["scores"]
    assert len(serial) == N and parallel == serial
    assert sum(serial[str(k)] != v for k, v in recorded.items()) > N // 2
    r = open_records()
    assert all(len(s.scores) == 3 for s in r.sessions())
    assert [round(s.scores[1].score, 9) for s in r.sessions()] == [round(serial[str(s.id)], 9) for s in r.sessions()]
    r.close()


def test_rescore_api_on_a_cluster_by_address():
    """The scheduler option: a cluster started apart, reached by its address."""
    from dask.distributed import LocalCluster

    from training.errors import TrainingError
    from training.rescore import rescore

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        assert rescore([], cluster.scheduler_address) == []
        out = rescore([(1, "/nonexistent.mcap", "0" * 64, "name = 'x'", "x.toml")], cluster.scheduler_address)
        assert out[0].score is None and "/nonexistent.mcap: cannot be read" in out[0].error
    with pytest.raises(TrainingError, match=r"--scheduler tcp://127.0.0.1:9: cannot reach the Dask scheduler"):
        rescore([(1, "p", "s", "t", "x")], "tcp://127.0.0.1:9", timeout_s=1.0)


def test_rescore_names_a_score_unlike_its_file_s(user_env, tmp_path, write_session, cli):
    """A session whose new score differs from the one its file's ``/scores`` recorded (as after a change of the
    rules) is named with both figures, as a note (exit 0) and in ``--json``; one whose file agrees, or holds no
    ``/scores``, is not."""
    from training.auth import hash_password
    from training.curriculum import find_exercise
    from training.records import open_records
    from training.scoring import score_session
    from training.session_data import file_sha256, read_session

    ex = find_exercise("navigation")
    events = [(0.0, "exercise_start", {"exercise": "navigation", "targets": 4}),
              (1.0, "target_reached", {"target": 0, "distance_mm": 0.1}),
              (5.0, "exercise_end", {"exercise": "navigation", "peeled_fraction": 0.0, "targets_reached": 1})]
    t, tool = [0.0, 1.0], [[0, 0, -11], [1, 0, -11]]
    plain = write_session(tmp_path / "plain.mcap", events, t, tool)  # no /scores: nothing to compare
    true = score_session(ex, read_session(plain).data).to_json()  # what these events score to now
    stale = {**true, "score": true["score"] + (12.5 if true["score"] < 50 else -12.5)}  # a file of older rules
    files = {"plain": plain, "agrees": write_session(tmp_path / "agrees.mcap", events, t, tool, scores=[true]),
             "stale": write_session(tmp_path / "stale.mcap", events, t, tool, scores=[stale])}
    r = open_records()
    r.add_user("root", "admin", hash_password("rootpass1"))
    sam = r.add_user("sam", "student", "x")
    ids = {k: r.add_session(sam, p, file_sha256(p), p.stat().st_size, "navigation", true, "w").id
           for k, p in files.items()}
    r.close()
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    code, out, err = cli("rescore", "--serial")
    assert code == 0 and out == "rescored 3 of 3 sessions (1 unlike the score in their session file: named above)\n"
    assert err == (f"ocusim: note: session {ids['stale']} ({files['stale'].resolve()}): rescored {true['score']:.1f}, "
                   f"its file's /scores says {stale['score']:.1f}\n"), err
    code, out, err = cli("rescore", "--serial", "--json")
    assert code == 0 and err.count("\n") == 1 and f"session {ids['stale']} " in err, err
    doc = json.loads(out)
    assert doc["differ_from_file"] == {str(ids["stale"]): {"file": stale["score"], "rescored": true["score"]}}
    assert doc["scores"] == {str(i): true["score"] for i in ids.values()} and doc["refused"] == []


def test_two_scores_said_to_differ_never_print_the_same():
    """The review's case: ``differs`` counts 1e-9 points apart, and the note's figures stopped at 9 decimals, so two
    scores 1.5e-9 apart could print as one number."""
    from ocusim.commands.rescore import _figures
    from training.rescore import SAME_SCORE

    for a in (50.0, 87.123456789, 99.9999999994, 0.0):
        for gap in (1.5 * SAME_SCORE, 3e-12, 1e-3, 0.25):
            old, new = _figures(a, a + gap)
            assert old != new and float(old) <= float(new), (a, gap, old, new)
