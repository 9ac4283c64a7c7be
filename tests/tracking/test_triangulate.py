"""tracking.triangulate against independent references: OpenCV, mrcal's own triangulation, and a scipy ML solver."""

from __future__ import annotations

import cv2
import mrcal
import numpy as np
import pytest

from tracking.triangulate import (
    METHOD_NONE,
    METHOD_PAIR,
    METHOD_REFINED,
    METHOD_SPHERE,
    Triangulation,
    Triangulator,
    triangulate_ml,
)


@pytest.fixture(scope="module")
def models(rig):
    return [c.model for c in rig.cameras]


@pytest.fixture(scope="module")
def tri(models):
    return Triangulator(models)


def _observe(models, p, sigma_px=0.0, rng=None):
    """(N, C, 2) pixels of rig points p (N, 3) mm, straight from mrcal, plus Gaussian noise."""
    q = np.stack([mrcal.project(mrcal.transform_point_rt(m.rt_cam_ref(), p), *m.intrinsics()) for m in models], axis=1)
    if sigma_px:
        q = q + rng.normal(scale=sigma_px, size=q.shape)
    return q


def _in_eye(rng, n, radius_mm=11.5):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * radius_mm * rng.uniform(0, 1, (n, 1)) ** (1 / 3)


def _center(model):
    return mrcal.invert_rt(model.rt_cam_ref())[3:]


def _equator_seen_by(rng, n, model, radius_mm):
    """Equator points (z = 0) that face camera `model`, as an equator LED must to be seen."""
    c = _center(model)
    out = []
    while len(out) < n:
        a = rng.uniform(0, 2 * np.pi)
        p = radius_mm * np.array([np.cos(a), np.sin(a), 0.0])
        if np.dot(c - p, p / radius_mm) > 20.0:
            out.append(p)
    return np.array(out)


def _pinhole(model):
    lens, intr = model.intrinsics()
    return mrcal.cameramodel(
        intrinsics=("LENSMODEL_PINHOLE", intr[:4].copy()), imagersize=model.imagersize(), rt_cam_ref=model.rt_cam_ref()
    )


def _cv_P(model):
    """OpenCV projection matrix K [R | t] of a model, built with cv2.Rodrigues (not mrcal)."""
    fx, fy, cx, cy = model.intrinsics()[1][:4]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    rt = model.rt_cam_ref()
    R, _ = cv2.Rodrigues(rt[:3])
    return K, R, rt[3:], K @ np.hstack([R, rt[3:, None]])


def _cv_triangulate(P0, P1, q0, q1):
    X = cv2.triangulatePoints(P0, P1, q0.T.copy(), q1.T.copy())
    return (X[:3] / X[3]).T


def _two_cams(q, i, j):
    out = np.full_like(q, np.nan)
    out[:, [i, j]] = q[:, [i, j]]
    return out


# ----------------------------------------------------------------------------- (1) OpenCV


def test_pinhole_pair_matches_opencv(models):
    """Pinhole copies of cameras 0 and 1: noise-free, everything agrees with cv2.triangulatePoints (DLT)."""
    rng = np.random.default_rng(1)
    pin = [_pinhole(m) for m in models[:2]]
    tri = Triangulator(pin)
    p_true = _in_eye(rng, 200)
    q = _observe(pin, p_true)
    p_cv = _cv_triangulate(_cv_P(pin[0])[3], _cv_P(pin[1])[3], q[:, 0], q[:, 1])
    assert np.abs(p_cv - p_true).max() < 1e-6
    for refine in (False, True):
        res = tri.triangulate(q, refine=refine)
        np.testing.assert_allclose(res.p_mm, p_cv, atol=1e-6)
        assert res.used.all()


def test_refined_pair_matches_opencv_optimal_triangulation(models):
    """Noisy pinhole pair: the refined estimate is the 2-view maximum-likelihood point.

    OpenCV's cv2.correctMatches is Hartley-Sturm optimal triangulation: it moves both observations onto a common
    epipolar line by the least total squared pixel distance, exactly the cost our refinement minimises. Triangulating
    the corrected (now consistent) pixels with DLT is then exact, so the two must agree to solver precision.

    The unrefined Mid2 pair estimate and OpenCV's DLT are different estimators (angular vs algebraic error), so they
    are only expected to agree to a small fraction of their own error against the truth (~5 um here at 0.1 px).
    """
    rng = np.random.default_rng(2)
    pin = [_pinhole(m) for m in models[:2]]
    tri = Triangulator(pin)
    p_true = _in_eye(rng, 300)
    q = _observe(pin, p_true, 0.1, rng)
    (K0, R0, t0, P0), (K1, R1, t1, P1) = _cv_P(pin[0]), _cv_P(pin[1])
    R01, t01 = R1 @ R0.T, t1 - R1 @ R0.T @ t0
    tx = np.array([[0, -t01[2], t01[1]], [t01[2], 0, -t01[0]], [-t01[1], t01[0], 0]])
    F = np.linalg.inv(K1).T @ tx @ R01 @ np.linalg.inv(K0)
    c0, c1 = cv2.correctMatches(F, q[None, :, 0].copy(), q[None, :, 1].copy())
    p_optimal = _cv_triangulate(P0, P1, c0[0], c1[0])
    p_dlt = _cv_triangulate(P0, P1, q[:, 0], q[:, 1])

    refined = tri.triangulate(q)
    assert (refined.method == METHOD_REFINED).all()
    np.testing.assert_allclose(refined.p_mm, p_optimal, atol=1e-6)

    pair = tri.triangulate(q, refine=False)
    assert (pair.method == METHOD_PAIR).all()
    err = np.linalg.norm(p_dlt - p_true, axis=1)
    gap = np.linalg.norm(pair.p_mm - p_dlt, axis=1)
    assert 1e-3 < np.sqrt(np.mean(err**2)) < 2e-2  # the noise does matter at this level
    assert gap.max() < 1e-3
    assert np.sqrt(np.mean(gap**2)) < 0.1 * np.sqrt(np.mean(err**2))


def test_distorted_rig_matches_opencv_undistortion(models, tri):
    """The real OPENCV8 models, noise-free: OpenCV undistorts (its own distortion code) then triangulates."""
    rng = np.random.default_rng(3)
    p_true = _in_eye(rng, 200)
    q = _observe(models, p_true)
    undist = []
    for m in models[:2]:
        K, _, _, _ = _cv_P(m)
        dist = m.intrinsics()[1][4:]  # OPENCV8 stores k1 k2 p1 p2 k3 k4 k5 k6, OpenCV's order
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
        undist.append(cv2.undistortPoints(q[:, None, models.index(m)], K, dist, R=None, P=K, criteria=crit)[:, 0])
    p_cv = _cv_triangulate(_cv_P(models[0])[3], _cv_P(models[1])[3], *undist)
    res = tri.triangulate(_two_cams(q, 0, 1))
    np.testing.assert_allclose(res.p_mm, p_cv, atol=1e-6)
    np.testing.assert_allclose(res.p_mm, p_true, atol=1e-6)


# ----------------------------------------------------------------------------- (2) mrcal


@pytest.mark.parametrize(("i", "j"), [(0, 1), (0, 2), (1, 2)])
def test_pair_matches_mrcal_triangulate(models, tri, i, j):
    """With two cameras visible and no refinement, the estimate is mrcal.triangulate's Mid2 (camera-i frame) point."""
    rng = np.random.default_rng(10 + i + j)
    p_true = _in_eye(rng, 100)
    q = _observe(models, p_true, 0.3, rng)
    p_cam_i = mrcal.triangulate(np.stack([q[:, i], q[:, j]], axis=1), (models[i], models[j]))
    p_ref = mrcal.transform_point_rt(mrcal.invert_rt(models[i].rt_cam_ref()), p_cam_i)
    res = tri.triangulate(_two_cams(q, i, j), refine=False)
    assert (res.method == METHOD_PAIR).all()
    assert (res.used[:, [i, j]]).all() and res.used.sum() == 2 * len(p_true)
    np.testing.assert_allclose(res.p_mm, p_ref, atol=1e-9)


def test_best_pair_is_the_widest_and_matches_mid2(models, tri):
    """All three visible, no refinement: the pair used is the one whose rays are closest to 90 degrees (chosen here
    from the true geometry), and the point is mrcal.triangulate_leecivera_mid2 called in mrcal's own convention."""
    rng = np.random.default_rng(4)
    p_true = _in_eye(rng, 300)
    q = _observe(models, p_true, 0.05, rng)
    res = tri.triangulate(q, refine=False)
    centers = np.array([_center(m) for m in models])
    pairs = [(0, 1), (0, 2), (1, 2)]
    score = []
    for a, b in pairs:
        u, v = p_true - centers[a], p_true - centers[b]
        cos = np.sum(u * v, axis=1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
        score.append(np.abs(cos))
    score = np.array(score).T
    ordered = np.sort(score, axis=1)
    clear = ordered[:, 1] - ordered[:, 0] > 1e-3  # noise cannot swap these
    assert clear.sum() > 100
    for n in np.flatnonzero(clear):
        a, b = pairs[int(np.argmin(score[n]))]
        assert res.used[n].tolist() == [k in (a, b) for k in range(3)]
        Rt01 = mrcal.compose_Rt(models[a].Rt_cam_ref(), models[b].Rt_ref_cam())
        va = mrcal.unproject(q[n, a], *models[a].intrinsics())
        vb = mrcal.unproject(q[n, b], *models[b].intrinsics())
        p_a = mrcal.triangulate_leecivera_mid2(va, vb, Rt01=Rt01, v_are_local=True)
        p_ref = mrcal.transform_point_Rt(models[a].Rt_ref_cam(), p_a)
        np.testing.assert_allclose(res.p_mm[n], p_ref, atol=1e-9)


def test_ray_angle_and_project(models, tri):
    rng = np.random.default_rng(5)
    p = _in_eye(rng, 50)
    q = _observe(models, p)
    np.testing.assert_allclose(tri.project(p), q, atol=1e-9)
    for i, j in [(0, 1), (1, 2), (2, 0)]:
        # Rays from the observations, rotated into the rig frame with mrcal: independent of the camera centres.
        v = [
            mrcal.rotate_point_r(mrcal.invert_rt(m.rt_cam_ref())[:3], mrcal.unproject(q[:, k], *m.intrinsics()))
            for k, m in ((i, models[i]), (j, models[j]))
        ]
        cos = np.sum(v[0] * v[1], axis=1) / np.linalg.norm(v[0], axis=1) / np.linalg.norm(v[1], axis=1)
        np.testing.assert_allclose(tri.ray_angle(i, j, p), np.arccos(cos), atol=1e-9)
    assert np.isnan(tri.project(np.array([[0.0, 0.0, -500.0]]))).all()  # behind all cameras


# ----------------------------------------------------------------------------- (3) maximum likelihood


def _ml_by_scipy(models, q, p0):
    """An ML reference written here: all points at once with ``scipy.optimize.least_squares`` (trust region, finite
    differences over a block-diagonal sparsity), minimising each point's squared reprojection error through
    ``mrcal.project`` in every camera that sees it, from ``p0``."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    seen = np.isfinite(q[..., 0])  # (N, C)
    rows = [(n, c) for c in range(len(models)) for n in np.flatnonzero(seen[:, c])]

    def residuals(x):
        p = x.reshape(-1, 3)
        out = []
        for c, m in enumerate(models):
            k = seen[:, c]
            qc = mrcal.project(mrcal.transform_point_rt(m.rt_cam_ref(), p[k]), *m.intrinsics())
            out.append((qc - q[k, c]).ravel())
        return np.concatenate(out)

    sparsity = lil_matrix((2 * len(rows), 3 * len(p0)), dtype=int)
    for i, (n, _) in enumerate(rows):
        sparsity[2 * i:2 * i + 2, 3 * n:3 * n + 3] = 1
    sol = least_squares(residuals, np.asarray(p0, float).ravel(), jac_sparsity=sparsity, method="trf",
                        xtol=1e-14, ftol=1e-15, gtol=1e-14)
    assert sol.success, sol.message

    def cost(p):
        r = residuals(np.asarray(p, float).ravel()).reshape(-1, 2)
        per = np.zeros(len(p0))
        np.add.at(per, [n for n, _ in rows], np.sum(r ** 2, axis=1))
        return per

    return sol.x.reshape(-1, 3), cost


def test_refined_equals_ml_reference(models, tri):
    rng = np.random.default_rng(6)
    p_true = _in_eye(rng, 300)
    q = _observe(models, p_true, 0.2, rng)
    q[::5, 1] = np.nan  # some points seen by two cameras only
    q[2::5, 2] = np.nan
    p_ml = triangulate_ml(models, q)
    res = tri.triangulate(q)
    assert (res.method == METHOD_REFINED).all()
    assert np.array_equal(res.used, ~np.isnan(q[..., 0]))
    assert np.abs(res.p_mm - p_ml).max() < 1e-4
    # the independent reference (started from the truth, not from anything tracking computed)
    p_ref, cost = _ml_by_scipy(models, q, p_true)
    three = np.isfinite(q[..., 0]).all(axis=1)
    assert three.sum() == 180 and (~three).sum() == 120
    assert np.abs(res.p_mm - p_ref).max() < 1e-4, np.abs(res.p_mm - p_ref).max()
    assert np.abs(p_ml - p_ref).max() < 1e-4
    # and the refined points' reprojection cost (px^2) is the minimum's, point by point
    np.testing.assert_allclose(cost(res.p_mm), cost(p_ref), rtol=1e-6, atol=1e-9)
    err = np.sqrt(np.mean(np.sum((res.p_mm - p_true) ** 2, axis=1)))
    err_ml = np.sqrt(np.mean(np.sum((p_ml - p_true) ** 2, axis=1)))
    assert err <= 1.1 * err_ml
    err_pair = np.sqrt(np.mean(np.sum((tri.triangulate(q, refine=False).p_mm - p_true) ** 2, axis=1)))
    assert err < err_pair  # the third camera and the ML cost pay off over many points


def test_cameras_of_different_lens_models_refine_to_the_ml_reference(models):
    """A rig whose cameras are of two lens models (a pinhole copy of camera 1 among OPENCV8 ones: the refinement and
    the residuals project each model's cameras in a call of their own) reaches the maximum-likelihood point, with the
    residuals mrcal gives camera by camera."""
    rng = np.random.default_rng(26)
    mixed = [models[0], _pinhole(models[1]), models[2]]
    assert len({m.intrinsics()[0] for m in mixed}) == 2
    p_true = _in_eye(rng, 120)
    q = _observe(mixed, p_true, 0.2, rng)
    q[::4, 0] = np.nan
    q[1::4, 2] = np.nan
    res = Triangulator(mixed).triangulate(q)
    assert (res.method == METHOD_REFINED).all()
    assert np.abs(res.p_mm - triangulate_ml(mixed, q)).max() < 1e-4
    seen = ~np.isnan(q[..., 0])
    per_camera = np.stack([np.linalg.norm(
        mrcal.project(mrcal.transform_point_rt(m.rt_cam_ref(), res.p_mm), *m.intrinsics()) - q[:, c], axis=-1)
        for c, m in enumerate(mixed)], axis=1)
    rms = np.sqrt(np.sum(np.where(seen, per_camera, 0.0) ** 2, axis=1) / seen.sum(axis=1))
    np.testing.assert_allclose(res.residual_px, rms, rtol=1e-9, atol=1e-12)


def test_ml_reference_with_mrcal_s_gradients_is_the_one_with_finite_differences(models):
    """The reference's Jacobian from mrcal's gradients (its default, for speed) reaches the minimum that scipy's own
    finite differences reach, on noisy points seen by two and by three cameras, some far off-axis."""
    rng = np.random.default_rng(16)
    p_true = _in_eye(rng, 60)
    q = _observe(models, p_true, 0.5, rng)
    q[::3, 0] = np.nan
    q[1::3, 2] = np.nan
    analytic, numeric = triangulate_ml(models, q), triangulate_ml(models, q, analytic=False)
    assert np.isfinite(analytic).all()
    assert np.abs(analytic - numeric).max() < 1e-7
    assert np.abs(analytic - p_true).max() > 1e-3  # the noise is there: the minimum is not the truth


# ----------------------------------------------------------------------------- (4) occlusion and camera switching


def test_occlusion_switching_frame_by_frame(models, tri):
    """4 LEDs over 40 frames; camera 0, then 1, then 2 loses all of them, then all see them again."""
    rng = np.random.default_rng(7)
    n_frames = 40
    start, end = _in_eye(rng, 4, 8.0), _in_eye(rng, 4, 8.0)
    for k in range(n_frames):
        p = start + (end - start) * k / (n_frames - 1)
        q = _observe(models, p, 0.01, rng)
        hidden = k // 10 if k < 30 else None
        if hidden is not None:
            q[:, hidden] = np.nan
        expected = np.ones((4, 3), dtype=bool)
        if hidden is not None:
            expected[:, hidden] = False
        res = tri.triangulate(q)
        assert np.array_equal(res.used, expected), k
        assert (res.method == METHOD_REFINED).all()
        assert np.linalg.norm(res.p_mm - p, axis=1).max() < 2e-3
        assert (res.residual_px < 0.1).all()


def test_single_camera_on_sphere(rig, models, tri):
    rng = np.random.default_rng(8)
    center, radius = np.asarray(rig.eye_center_mm, dtype=float), float(rig.eye_radius_mm)
    for cam in range(3):
        p_true = center + _equator_seen_by(rng, 20, models[cam], radius)
        q = _observe(models, p_true, 0.01, rng)
        q[:, [k for k in range(3) if k != cam]] = np.nan
        res = tri.triangulate(q, sphere=(center, radius))
        assert (res.method == METHOD_SPHERE).all()
        assert np.array_equal(res.used, np.eye(3, dtype=bool)[[cam] * 20])
        np.testing.assert_allclose(np.linalg.norm(res.p_mm - center, axis=1), radius, atol=1e-9)
        assert np.linalg.norm(res.p_mm - p_true, axis=1).max() < 0.01
        # Without the prior a single ray is not a point.
        res = tri.triangulate(q)
        assert np.isnan(res.p_mm).all() and (res.method == METHOD_NONE).all() and not res.used.any()


def test_nothing_seen_or_sphere_missed(models, tri):
    q = np.full((3, 3, 2), np.nan)
    q[1, 0] = (5.0, 5.0)  # a corner pixel whose ray passes far from a small sphere
    q[2, 2] = (np.nan, 500.0)  # half a pixel is no observation
    res = tri.triangulate(q, sphere=(np.zeros(3), 1.0))
    assert isinstance(res, Triangulation)
    assert np.isnan(res.p_mm).all() and np.isnan(res.residual_px).all()
    assert (res.method == METHOD_NONE).all() and not res.used.any()
    assert res.method.dtype == np.int8 and res.used.dtype == bool
    empty = tri.triangulate(np.zeros((0, 3, 2)))
    assert empty.p_mm.shape == (0, 3) and empty.used.shape == (0, 3)


# ----------------------------------------------------------------------------- (5) outliers


def test_outlier_is_dropped(models, tri):
    rng = np.random.default_rng(9)
    n = 150
    p_true = _in_eye(rng, n)
    q = _observe(models, p_true, 0.05, rng)
    bad_cam = np.arange(n) % 3
    a = rng.uniform(0, 2 * np.pi, n)
    q[np.arange(n), bad_cam] += 20.0 * np.stack([np.cos(a), np.sin(a)], axis=1)

    plain = tri.triangulate(q)
    assert plain.used.all() and (plain.residual_px > 2).all()

    res = tri.triangulate(q, max_residual_px=2.0)
    expected = np.ones((n, 3), dtype=bool)
    expected[np.arange(n), bad_cam] = False
    assert np.array_equal(res.used, expected)
    assert (res.method == METHOD_REFINED).all()
    assert (res.residual_px < 0.5).all()
    assert np.linalg.norm(res.p_mm - p_true, axis=1).max() < 0.02

    clean = _observe(models, p_true, 0.05, rng)
    assert tri.triangulate(clean, max_residual_px=2.0).used.all()


def test_inconsistent_pair_is_rejected(models, tri):
    """Two cameras that disagree by 20 px cannot say which is wrong: no point rather than a wrong one."""
    rng = np.random.default_rng(11)
    p_true = _in_eye(rng, 10)
    q = _observe(models, p_true, 0.05, rng)
    q[:, 2] = np.nan
    q[:, 0, 0] += 20.0
    res = tri.triangulate(q, max_residual_px=2.0)
    assert (res.method == METHOD_NONE).all() and np.isnan(res.p_mm).all() and not res.used.any()


# ----------------------------------------------------------------------------- (6) bad input


@pytest.mark.parametrize(
    "q",
    [
        np.zeros((4, 3)),
        np.zeros((4, 2, 2)),
        np.zeros((4, 3, 3)),
        np.zeros((1, 4, 3, 2)),
        np.zeros((4, 3, 2), dtype=complex),
        np.full((4, 3, 2), "1"),
        np.array([[[np.inf, 0.0]] * 3]),
    ],
)
def test_bad_q(tri, q):
    with pytest.raises(ValueError, match="q"):
        tri.triangulate(q)


def test_bad_arguments(models, tri):
    q = np.full((1, 3, 2), 600.0)
    with pytest.raises(ValueError, match="sphere"):
        tri.triangulate(q, sphere=(np.zeros(2), 12.0))
    with pytest.raises(ValueError, match="sphere"):
        tri.triangulate(q, sphere=(np.zeros(3), -1.0))
    with pytest.raises(ValueError, match="sphere"):
        tri.triangulate(q, sphere=np.zeros(3))
    with pytest.raises(ValueError, match="max_residual_px"):
        tri.triangulate(q, max_residual_px=0.0)
    with pytest.raises(ValueError, match="max_residual_px"):
        tri.triangulate(q, refine=False, max_residual_px=2.0)
    with pytest.raises(ValueError, match="p_mm"):
        tri.project(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="p_mm"):
        tri.ray_angle(0, 1, np.array([[np.inf, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="j"):
        tri.ray_angle(0, 3, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="models"):
        Triangulator([])
    with pytest.raises(ValueError, match="q"):
        triangulate_ml(models, np.zeros((2, 2, 2)))


# ----------------------------------------------------------------------------- speed
