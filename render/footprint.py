"""Shadow footprints: where on a lamp's shadow map a caster can darken anything, so that the patches of a receiver
that lie elsewhere are drawn without the shadow's depth comparisons.

On a CPU rasteriser a shadowed fragment's comparisons are most of its cost (the retina's alone were 19 ms of CPU a
stereo frame at 640x480 with both lamps on llvmpipe), and a branch in the shader saves nothing: llvmpipe runs
both sides of it, also when every pixel of a block takes the same one (measured: a loop of taps whose count was 0
for every fragment cost what 4 taps did). The casters are thin instruments and a flap, so most of the retina the
pupil shows is far from every shadow: its patches are drawn by a program without the comparisons, which gives the
same colour (a lit fraction of 1), and only the patches a shadow can reach by the shader's own taps keep them.

A footprint is the casters drawn once a frame into a small depth map from the lamp (:data:`MASK_PX` square, the
same projection as the shadow map), filled and again as their edges, so that a caster thinner than a texel still
marks the texels it crosses. A patch can be shadowed only if the box around its vertices' shadow-map
coordinates, grown by how far the shader's taps reach (:func:`reach_texels`: over the lamp's own largest penumbra)
and a texel for the rasterisation,
holds a marked texel; a patch with a vertex behind the lamp is kept shadowed (its projection is not bounded by its
vertices'), one wholly behind it is lit (the shader lights what is behind the lamp). The test is conservative:
it keeps the comparisons wherever they could change a pixel.
"""

from __future__ import annotations

import math

import numpy as np

from render.errors import SceneError

__all__ = ["MASK_PX", "MAX_PENUMBRA_SHARE", "Footprint", "penumbra_share_of", "reach_texels"]

MASK_PX = 128  # the footprint's side, texels
MAX_PENUMBRA_SHARE = 0.05  # the shader's cap on the penumbra's half-width, a share of the shadow map (mesh.frag)


def reach_texels(shadow_map_px: int, penumbra_share: float = MAX_PENUMBRA_SHARE, mask_px: int = MASK_PX) -> int:
    """How far (footprint texels) a shadowed fragment's taps reach from its own shadow-map coordinate, plus one
    texel for the footprint's own rasterisation.

    mesh.frag's ``lit_fraction`` spreads its taps over a penumbra of half-width ``r`` texels, at most
    ``penumbra_share`` of the map (its cap, or the largest the lamp's beam gives: :func:`penumbra_share_of`); the
    farthest tap lies ``max(r, 2) + 0.5`` texels off along each axis (4 taps: ``1.5`` or ``0.7 r`` times at most
    1.45; 8 taps: ``floor(max(r, 2)) + 0.5``), and its bilinear fetch reads one texel beyond.
    """
    share = min(max(float(penumbra_share), 0.0), MAX_PENUMBRA_SHARE)
    return int(math.ceil((max(share * shadow_map_px, 2.0) + 1.5) / shadow_map_px * mask_px)) + 1


def penumbra_share_of(spot_penumbra: tuple[float, float]) -> float:
    """The largest penumbra half-width, as a share of the map, that mesh.frag draws for a lamp's
    ``spot_penumbra`` ``(f a / 4, 1 / d_blocker)``: ``f a / 4 (1 / d_blocker - 1 / w)`` grows with the receiver's
    depth ``w`` towards ``f a / (4 d_blocker)``, capped at :data:`MAX_PENUMBRA_SHARE`."""
    return min(max(float(spot_penumbra[0]) * float(spot_penumbra[1]), 0.0), MAX_PENUMBRA_SHARE)


class Footprint:
    """One lamp's footprint in one frame.

    Args:
        shadow_matrix: (4, 4) world (mm) -> the lamp's shadow-map texture coordinates (homogeneous; ``x / w`` and
            ``y / w`` in [0, 1] over the map), as the lit pass's ``spot_shadow_matrix``.
        covered: (M, M) bool, the texels a caster was drawn into, row 0 at the map's ``y = 0``.
        reach: texels a fragment's taps reach (:func:`reach_texels`).

    Raises:
        SceneError: a matrix or mask of the wrong shape.
    """

    def __init__(self, shadow_matrix: np.ndarray, covered: np.ndarray, reach: int):
        S = np.asarray(shadow_matrix, float)
        c = np.asarray(covered, bool)
        if S.shape != (4, 4) or c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] < 1:
            raise SceneError(f"footprint: matrix {S.shape} and mask {c.shape}, expected (4, 4) and (M, M)")
        self.shadow_matrix = S
        self.size = c.shape[0]
        self.reach = int(reach)
        self.empty = not c.any()
        # A summed-area table: whether a box holds a marked texel is four look-ups.
        self._sat = np.zeros((self.size + 1, self.size + 1), np.int32)
        self._sat[1:, 1:] = c.astype(np.int32).cumsum(0).cumsum(1)

    def may_shadow(self, T_world_mesh: np.ndarray, vertices: np.ndarray, patch_ids: np.ndarray) -> np.ndarray:
        """Which patches of a mesh a caster's shadow may reach (see the module docstring).

        Args:
            T_world_mesh: (4, 4) the mesh's pose.
            vertices: (N, 3) mm, the mesh's frame.
            patch_ids: (K, V) each patch's vertex ids (a patch's list padded by repeating one of its own).

        Returns:
            (K,) bool.
        """
        K = len(patch_ids)
        if self.empty:
            return np.zeros(K, bool)
        S = self.shadow_matrix @ np.asarray(T_world_mesh, float)
        v = np.asarray(vertices, float)
        h = v @ S[:2, :3].T + S[:2, 3]  # (N, 2) x and y, homogeneous
        w = v @ S[3, :3] + S[3, 3]
        front = w > 1e-9
        safe = np.where(front, w, 1.0)
        u, t = h[:, 0] / safe, h[:, 1] / safe
        f = front[patch_ids]
        all_front, any_front = f.all(axis=1), f.any(axis=1)
        pu, pt = u[patch_ids], t[patch_ids]
        M, r = self.size, self.reach
        i0 = np.floor(pu.min(axis=1) * M).astype(np.int64) - r
        i1 = np.floor(pu.max(axis=1) * M).astype(np.int64) + r
        j0 = np.floor(pt.min(axis=1) * M).astype(np.int64) - r
        j1 = np.floor(pt.max(axis=1) * M).astype(np.int64) + r
        outside = (i1 < 0) | (j1 < 0) | (i0 >= M) | (j0 >= M)  # off the map: its border compares as lit
        i0, j0 = np.clip(i0, 0, M - 1), np.clip(j0, 0, M - 1)
        i1, j1 = np.clip(i1, 0, M - 1) + 1, np.clip(j1, 0, M - 1) + 1
        s = self._sat
        hits = (s[j1, i1] - s[j0, i1] - s[j1, i0] + s[j0, i0]) > 0
        return np.where(all_front, hits & ~outside, any_front)

