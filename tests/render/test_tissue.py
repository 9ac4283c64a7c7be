"""The ILM's patches (render.tissue.SheetPatches) without GL: the faces' order against a cell-by-cell loop."""

from __future__ import annotations

import numpy as np

from render.tissue import PATCH_GRID, SheetPatches, membrane_disc


def _cells_by_loop(v: np.ndarray, t: np.ndarray, grid: int) -> list[int]:
    """Each face's cell, worked out one face at a time along the sheet's mean direction from the eye centre."""
    dirs = []
    for tri in t:
        c = v[tri].astype(np.float64).mean(axis=0)
        dirs.append(c / np.linalg.norm(c))
    axis = np.mean(dirs, axis=0)
    axis /= np.linalg.norm(axis)
    e1 = np.cross(axis, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    xy = [(float(d @ e1), float(d @ e2)) for d in dirs]
    xs, ys = [p[0] for p in xy], [p[1] for p in xy]
    out = []
    for x, y in xy:
        i = min(int((x - min(xs)) / (max(xs) - min(xs)) * grid), grid - 1)
        j = min(int((y - min(ys)) / (max(ys) - min(ys)) * grid), grid - 1)
        out.append(j * grid + i)
    return out


def test_the_faces_go_cell_by_cell_in_their_order_within_a_cell():
    d = membrane_disc(12.0, center_polar_deg=2.0, extent_mm=4.0, rings=16, height_mm=0.02, hole=(-1.4, 0.0, 0.9))
    v, t = d["vertices"], d["triangles"]
    order, chunks = SheetPatches.order(v, t)
    cells = _cells_by_loop(v, t, PATCH_GRID)
    assert sorted(order.tolist()) == list(range(len(t)))  # each face once
    expected = sorted(range(len(t)), key=lambda k: (cells[k], k))
    assert order.tolist() == expected
    used = sorted(set(cells))
    assert chunks.tolist() == [0] + np.cumsum([cells.count(c) for c in used]).tolist()
    # A patch's vertices are its faces'; padding repeats one of them.
    faces = t[order]
    p = SheetPatches(v, faces, chunks)
    for k in (0, len(chunks) // 2, len(chunks) - 2):
        assert set(p.patch_ids[k].tolist()) == set(faces[chunks[k]:chunks[k + 1]].ravel().tolist())
    assert p.visible(np.zeros(3)).all() and len(p.visible(np.zeros(3))) == len(chunks) - 1


def test_one_triangle_is_one_patch():
    v = np.array([[0.0, 0.0, -12.0], [0.5, 0.0, -11.99], [0.0, 0.5, -11.99]], np.float32)
    order, chunks = SheetPatches.order(v, np.array([[0, 1, 2]]))
    assert order.tolist() == [0] and chunks.tolist() == [0, 1]


def test_a_new_vertex_count_sends_the_casters_triangles_again():
    """A sheet refilled with another vertex count and, as before, no flap: the caster's (placeholder) triangles go
    up with its new vertices (the renderer refuses vertices of a new count without them)."""
    from render.tissue import MembraneArrays, MembraneLayer

    layer = MembraneLayer("ilm")
    big, small = membrane_disc(12.0, rings=16), membrane_disc(12.0, rings=10)
    layer.build(MembraneArrays(big["vertices"], big["triangles"], big["detached"], 0))
    up = layer.update(MembraneArrays(small["vertices"], small["triangles"], small["detached"], 0))
    assert up.triangles is not None and layer.shadow_update.triangles is not None
    assert len(layer.shadow_update.positions) == len(small["vertices"])
    # The same sheet again: nothing to send at all; moved, with the same count: nothing but the positions.
    assert layer.update(MembraneArrays(small["vertices"], small["triangles"], small["detached"], 0)) is None
    assert layer.shadow_update is None
    layer.update(MembraneArrays(small["vertices"] * 1.001, small["triangles"], small["detached"], 0))
    assert layer.shadow_update.triangles is None
