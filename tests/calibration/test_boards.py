"""Corner detection on rendered boards against their exact projections, ChArUco partial views, corners.vnl."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.boards import Board, BoardError, detect_corners, read_corners_vnl, write_corners_vnl


def test_chessboard_corners_on_rendered_images_match_truth(synthetic):
    errors, missed = [], 0
    for f in range(4):
        for c in range(3):
            obs, reason = detect_corners(synthetic.render(f, c, seed=f), synthetic.board)
            if obs is None:  # the detector gives up on some boards tilted 40-45 degrees: listed, not fatal
                missed += 1
                continue
            errors.append(obs[..., :2] - synthetic.q_true[f, c])  # same corner order in every camera
            assert np.all(obs[..., 2] > 0.9)
    assert missed <= 3
    e = np.concatenate([x.reshape(-1, 2) for x in errors])
    assert np.sqrt(np.mean(e**2)) < 0.1 and np.abs(e.mean(axis=0)).max() < 0.02, (np.sqrt(np.mean(e**2)), e.mean(0))


def test_charuco_partly_seen_keeps_seen_corners_or_skips(tmp_path):
    import cv2

    board = Board(7, 5, 10.0, kind="charuco", marker_mm=7.0)
    img = board.charuco_board().generateImage((800, 600), marginSize=20)
    obs, reason = detect_corners(img, board)
    assert reason == "ok" and np.all(obs[..., 2] > 0)
    half = img.copy()
    half[:, 560:] = 255  # the right part of the board out of view
    obs, reason = detect_corners(half, board)
    assert reason == "ok" and 0 < np.sum(obs[..., 2] < 0) < board.n_corners / 2
    assert np.all(obs[obs[..., 2] < 0][:, :2] == -1)
    little = img.copy()
    little[:, 250:] = 255
    obs, reason = detect_corners(little, board)
    assert obs is None and (reason.startswith("partly seen") or reason == "board not found")
    blank = np.full((480, 640), 128, np.uint8)
    assert detect_corners(blank, board) == (None, "board not found")
    assert cv2 is not None


def test_corners_vnl_round_trip_and_errors(tmp_path, synthetic):
    d = synthetic.detections(0.3)
    d.detections[1].observations = None
    d.detections[1].reason = "board not found"
    path = write_corners_vnl(tmp_path / "corners.vnl", d, note="test")
    back = read_corners_vnl(path, d.board, sources=["cam0/*.png", "cam1/*.png", "cam2/*.png"],
                            imagersizes=[(1280, 1024)] * 3)
    assert len(back.detections) == len(d.detections)
    a = {(x.camera, x.frame): x for x in d.detections}
    for x in back.detections:
        y = a[(x.camera, x.frame)]
        assert (x.observations is None) == (y.observations is None)
        if x.observations is not None:
            np.testing.assert_allclose(x.observations, y.observations, atol=1e-4)
    bad = tmp_path / "bad.vnl"
    bad.write_text("# filename x y weight\ncam0/frame000.png 1 2 1\n")
    with pytest.raises(BoardError, match="has 1 corners, the board 88"):
        read_corners_vnl(bad, d.board, imagersizes=[(1280, 1024)])
