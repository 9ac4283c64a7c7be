"""Shadow footprints (render/footprint.py) without GL: the patch test against brute force, the taps' reach against
the shader's own tap pattern, the runs of patches against a plain loop.

References: a patch's triangles sampled densely (barycentric points) and each sample's neighbourhood looked up in
the mask one texel at a time; mesh.frag's tap offsets written out here from its formulas for every penumbra up to
the cap.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from render.culling import chunk_runs
from render.errors import SceneError
from render.footprint import MASK_PX, MAX_PENUMBRA_SHARE, Footprint, penumbra_share_of, reach_texels


def _perspective(fov_deg: float = 90.0, near: float = 0.2, far: float = 50.0) -> np.ndarray:
    """A lamp at the origin looking down -z, with the lit pass's bias matrix (clip -> [0, 1] texture coords)."""
    f = 1.0 / math.tan(math.radians(fov_deg) / 2.0)
    P = np.zeros((4, 4))
    P[0, 0] = P[1, 1] = f
    P[2, 2] = (far + near) / (near - far)
    P[2, 3] = 2.0 * far * near / (near - far)
    P[3, 2] = -1.0
    B = np.diag([0.5, 0.5, 0.5, 1.0])
    B[:3, 3] = 0.5
    return B @ P


def _uv(S: np.ndarray, p: np.ndarray) -> np.ndarray:
    h = p @ S[:3, :3].T + S[:3, 3]
    w = p @ S[3, :3] + S[3, 3]
    return h[:, :2] / w[:, None]


def _patches(rng, n: int, z: float = -10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` small random triangle pairs (quads) on a plane below the lamp: vertices, faces, patch ids."""
    centres = np.c_[rng.uniform(-9, 9, (n, 2)), np.full(n, z)]
    corners = np.array([[-0.6, -0.4, 0], [0.7, -0.5, 0.3], [0.5, 0.6, -0.2], [-0.5, 0.5, 0.1]])
    v = (centres[:, None, :] + corners[None] * rng.uniform(0.5, 1.5, (n, 1, 1))).reshape(-1, 3)
    ids = np.arange(4 * n).reshape(n, 4)
    faces = np.concatenate([ids[:, [0, 1, 2]], ids[:, [0, 2, 3]]])
    return v, faces, ids


def _brute_force(S, covered, reach, v, ids) -> np.ndarray:
    """Whether any point of a patch's two triangles (sampled) has a marked texel within ``reach`` texels along
    each axis: the mask dilated by OpenCV, looked up at every sample."""
    import cv2

    M = covered.shape[0]
    grown = cv2.dilate(covered.astype(np.uint8), np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)) > 0
    rng = np.random.default_rng(3)
    a, b = rng.random((2, 400))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    q = v[ids]  # (K, 4, 3)
    pts = [q[:, i0, None] + a[None, :, None] * (q[:, i1, None] - q[:, i0, None])
           + b[None, :, None] * (q[:, i2, None] - q[:, i0, None]) for i0, i1, i2 in ((0, 1, 2), (0, 2, 3))]
    p = np.concatenate(pts + [q], axis=1)  # (K, 804, 3)
    uv = _uv(S, p.reshape(-1, 3)).reshape(len(ids), -1, 2)
    ij = np.floor(uv * M).astype(int)
    inside = (ij >= 0).all(axis=2) & (ij < M).all(axis=2)
    hit = np.zeros(ij.shape[:2], bool)
    hit[inside] = grown[ij[inside][:, 1], ij[inside][:, 0]]
    return hit.any(axis=1)


def test_a_patch_is_kept_wherever_its_taps_could_reach_a_caster():
    rng = np.random.default_rng(0)
    S = _perspective()
    covered = np.zeros((MASK_PX, MASK_PX), bool)
    covered[60:64, 20:110] = True  # a thin shaft's shadow across the map
    covered[10:30, 90:93] = True
    reach = 3
    fp = Footprint(S, covered, reach)
    v, _, ids = _patches(rng, 300)
    got = fp.may_shadow(np.eye(4), v, ids)
    near = _brute_force(S, covered, reach - 1, v, ids)
    # Conservative: every patch a caster's texels are near (one texel less than the test's reach) is kept ...
    assert np.all(got[near]), np.flatnonzero(near & ~got)
    # ... and the test is not everything: most patches far from the casters are drawn without comparisons.
    far = ~_brute_force(S, covered, reach + 6, v, ids)
    assert far.sum() > 100 and got[far].mean() < 0.05


def test_the_pose_moves_the_patches_and_an_empty_footprint_keeps_none():
    rng = np.random.default_rng(1)
    S = _perspective()
    v, _, ids = _patches(rng, 50)
    covered = np.zeros((MASK_PX, MASK_PX), bool)
    covered[:, :MASK_PX // 2] = True  # the half of the map with u < 0.5: x < 0 seen from the lamp
    fp = Footprint(S, covered, 1)
    left = v[ids].mean(axis=1)[:, 0] < -1.0
    T = np.eye(4)
    T[0, 3] = 40.0  # every patch moved far to +x
    assert fp.may_shadow(np.eye(4), v, ids)[left].all()
    assert not fp.may_shadow(T, v, ids).any()
    assert not Footprint(S, np.zeros((MASK_PX, MASK_PX), bool), 8).may_shadow(np.eye(4), v, ids).any()


def test_patches_behind_the_lamp_are_lit_and_straddling_ones_kept():
    S = _perspective()
    covered = np.ones((MASK_PX, MASK_PX), bool)
    fp = Footprint(S, covered, 1)
    behind = np.array([[0, 0, 5.0], [1, 0, 5.0], [1, 1, 5.0], [0, 1, 5.0]])
    straddle = np.array([[0, 0, 5.0], [1, 0, -5.0], [1, 1, -5.0], [0, 1, 5.0]])
    v = np.concatenate([behind, straddle])
    assert fp.may_shadow(np.eye(4), v, np.array([[0, 1, 2, 3], [4, 5, 6, 7]])).tolist() == [False, True]


def test_off_the_map_is_lit():
    S = _perspective(fov_deg=30.0)
    fp = Footprint(S, np.ones((MASK_PX, MASK_PX), bool), 2)
    v = np.array([[30.0, 0, -10.0], [31, 0, -10], [31, 1, -10], [30, 1, -10]])  # far outside the 30 degree map
    assert not fp.may_shadow(np.eye(4), v, np.array([[0, 1, 2, 3]]))[0]


def _farthest_tap_texels(r: float, taps: int) -> float:
    """mesh.frag's largest tap offset along an axis, texels, for a penumbra half-width ``r`` texels, plus the
    texel its bilinear fetch reads beyond."""
    if taps == 8:
        o = max(math.floor(max(0.5 * r, 1.0)) + 0.5, math.floor(max(r, 2.0)) + 0.5)
    else:
        q = 0.7 * r
        o = q * (0.55 + 0.9) if q > 1.5 else 1.5  # the dither's largest factor
    return o + 1.0


@pytest.mark.parametrize("size", [256, 512, 1024, 2048])
def test_reach_covers_the_shaders_taps(size):
    for share in np.linspace(0.0, MAX_PENUMBRA_SHARE, 41):
        r = share * size
        need = max(_farthest_tap_texels(r, 4), _farthest_tap_texels(r, 8))
        # In footprint texels, with one to spare for the rasterisation.
        assert reach_texels(size, share) - 1 >= need * MASK_PX / size - 1e-9, (size, share)
    assert reach_texels(size, 1.0) == reach_texels(size, MAX_PENUMBRA_SHARE)  # the shader's cap


def test_penumbra_share_is_the_shaders_limit():
    f, a, d = 1.7, 0.4, 6.0
    fa4, inv_d = f * a / 4.0, 1.0 / d
    # mesh.frag: r(w) = fa4 * max(w / d - 1, 0) / w, growing with the receiver's depth w.
    deep = fa4 * max(1e6 * inv_d - 1.0, 0.0) / 1e6
    assert penumbra_share_of((fa4, inv_d)) == pytest.approx(deep, rel=1e-5)
    assert penumbra_share_of((10.0, 1.0)) == MAX_PENUMBRA_SHARE
    assert penumbra_share_of((0.0, 0.0)) == 0.0


def test_chunk_runs_match_a_loop():
    rng = np.random.default_rng(2)
    chunks = np.concatenate([[0], np.cumsum(rng.integers(1, 9, 60))])
    for _ in range(20):
        vis = rng.random(60) < 0.5
        expected, k = [], 0
        while k < 60:
            if vis[k]:
                j = k
                while j < 60 and vis[j]:
                    j += 1
                expected.append((int(chunks[k]), int(chunks[j] - chunks[k])))
                k = j
            else:
                k += 1
        assert chunk_runs(vis, chunks) == expected
    assert chunk_runs(np.zeros(60, bool), chunks) == []


def test_bad_shapes_are_named():
    with pytest.raises(SceneError, match="footprint"):
        Footprint(np.eye(3), np.zeros((4, 4), bool), 1)
    with pytest.raises(SceneError, match="footprint"):
        Footprint(np.eye(4), np.zeros((4, 5), bool), 1)
