"""The gel under the instruments: each cut removes exactly the elements in the port, and nothing else changes the
gel's volume; traction appears only where attached gel is pulled, and moves with the detachment state; a pull too
strong at the vitreous base tears the retina; a shaft that teleports pushes the gel aside, never tunnels through it
or explodes it; the membrane moves with the cortical gel it lies under and is freed by cutting it."""

from __future__ import annotations

import numpy as np
import pytest

from biomech import World, make_membrane
from biomech.vitreous import (
    UNIT_MM,
    Lattice,
    VitrectorSettings,
    Vitreous,
    VitreousParams,
    bite_radius_mm,
    link_limits,
    link_violations,
)
from tests.biomech.vitreous.conftest import EYE_R, eye_vitreous, on_sphere, vitrector


def tick(vit, tools, dt=1e-3):
    vit._instruments.set(tools)
    return vit.step(dt)


def test_each_cut_removes_exactly_the_elements_in_the_port_and_volume_is_otherwise_conserved():
    lat = Lattice.box(12, 0.5, origin_mm=(-2.75, -2.75, -2.75))
    vit = Vitreous(lat.finalize("cpu"), VitreousParams(tick_hz=1000.0))
    h3 = lat.spacing_mm**3
    total = int(lat.inside.sum())
    # suction with the cutter off: gel is drawn into the port, none is removed
    vit.set_vitrector(VitrectorSettings(gauge=25, cut_rate_cpm=0.0, vacuum_mmhg=650.0))
    for _ in range(40):
        st = tick(vit, {"tool": vitrector([0.1, 0.0, 0.0], suction=1.0)})
        assert st.cuts == 0 and st.removed_elements == 0 and st.elements == total
    assert int(vit.state.alive.numpy().sum()) == total
    # then cutting, the port wandering: each cut takes exactly what lies in the port at that moment
    vit.set_vitrector(VitrectorSettings(gauge=25, cut_rate_cpm=20000.0, vacuum_mmhg=650.0))
    removed = 0
    cut_ticks = 0
    for k in range(30):
        port = np.array([0.1 + 0.05 * k, 0.02 * k, -0.03 * k])
        before = vit.state.alive.numpy().astype(bool).copy()
        st = tick(vit, {"tool": vitrector(port + [0.0, 0.0, -0.3], suction=1.0)})
        after = vit.state.alive.numpy().astype(bool)
        gone = before & ~after
        q = vit.state.pos.numpy().astype(float) * UNIT_MM
        # the port's reach (no shaft: its radius, or half an element), or the sphere of one cycle's flow
        bite = max(0.3 * 0.5144, 0.5 * lat.spacing_mm,
                   bite_radius_mm(VitrectorSettings(25, 20000.0, 650.0), 0.0))
        inside = before & (np.linalg.norm(q - port, axis=1) < bite)
        if st.cuts:
            assert vit.last_bite_mm == pytest.approx(bite)
            cut_ticks += 1
            assert np.array_equal(gone, inside)
            assert st.cut_elements == int(gone.sum())
        else:
            assert not gone.any()
        removed += int(gone.sum())
        assert st.removed_elements == removed and st.elements == total - removed
        assert st.removed_volume_mm3 == pytest.approx(removed * h3)
    assert cut_ticks >= 9 and removed > 0


def _traction(vit, tools, ticks=30):
    peak = {}
    for _ in range(ticks):
        st = tick(vit, tools)
        for r, f in st.traction_peak_mn.items():
            peak[r] = max(peak.get(r, 0.0), f)
    return peak


def test_traction_appears_only_where_attached_gel_is_pulled_and_follows_the_detachment_state():
    h = 2 * (EYE_R - 0.1) / 20
    posterior = on_sphere(180.0, 0.0, EYE_R - 0.1 - 1.6 * h) + [2.0, 0.0, 0.0]
    base = on_sphere(60.0, 90.0, EYE_R - 0.1 - 1.6 * h)
    console = VitrectorSettings(gauge=23, cut_rate_cpm=0.0, vacuum_mmhg=650.0)
    # no suction: nothing pulls, no traction anywhere
    vit = eye_vitreous(pvd="attached")
    assert max(_traction(vit, {"tool": vitrector(posterior, suction=0.0)}, 10).values()) == 0.0
    # suction behind the equator with the posterior cortex attached: traction there; at the base, across the eye,
    # only the share of the refused pull a point load leaves that far (D⁻⁵: under 1e-5 of the posterior's)
    vit.set_vitrector(console)
    peak = _traction(vit, {"tool": vitrector(posterior, suction=1.0)})
    assert peak["posterior"] > 0.1 and peak["base"] < 1e-5 * peak["posterior"], peak
    # the same pull after a complete detachment: the posterior gel is free, nothing pulls on the retina there
    vit = eye_vitreous(pvd="complete")
    vit.set_vitrector(console)
    peak = _traction(vit, {"tool": vitrector(posterior, suction=1.0)})
    assert max(peak.values()) == 0.0
    # at the vitreous base, which never detaches, the pull is felt whatever the state
    vit = eye_vitreous(pvd="complete")
    vit.set_vitrector(console)
    peak = _traction(vit, {"tool": vitrector(base, axis=-base, suction=1.0)})
    assert peak["base"] > 0.1 and peak["posterior"] == 0.0


def test_a_strong_pull_at_the_base_tears_the_retina_once_a_weak_one_does_not():
    h = 2 * (EYE_R - 0.1) / 20
    base = on_sphere(60.0, 90.0, EYE_R - 0.1 - 1.6 * h)
    found = {}
    for threshold in (0.5, 50.0):
        vit = eye_vitreous(pvd="complete", break_traction_mn=threshold)
        vit.set_vitrector(VitrectorSettings(gauge=23, cut_rate_cpm=0.0, vacuum_mmhg=650.0))
        breaks = []
        for _ in range(60):
            breaks += tick(vit, {"tool": vitrector(base, axis=-base, suction=1.0)}).breaks
        found[threshold] = breaks
    assert not found[50.0]
    assert len(found[0.5]) >= 1
    b = found[0.5][0]
    assert b.region == "base" and b.traction_mn > 0.5 and b.size_mm > 0
    polar = np.degrees(np.arccos(b.position_mm[2] / np.linalg.norm(b.position_mm)))
    assert 45.0 < polar < 75.0  # on the base's band about the ora serrata


def test_a_refused_pull_is_shared_by_the_attachments_as_a_point_load_spreads():
    """650 mmHg through a 25-gauge port held 1.6 elements off the vitreous base (swaying along it, 0.2 mm a tick),
    the cutter off, the mode's 32³ gel and break threshold: the gel refuses the pull; every held attachment takes
    its share of the refused pull as Boussinesq's point load spreads, falling as D⁻⁵ with its distance D from the
    port (the kernel's shares against that, computed here in numpy over the attachments the model holds, at ports
    that move), the shares add up to the refused pull, and the attachments' pulls to at least it; held so close,
    the nearest tear (a break at the base past the threshold)."""
    from biomech.vitreous.model import REGION_CODE

    h = 2 * (EYE_R - 0.1) / 32
    base = on_sphere(60.0, 90.0, EYE_R - 0.1 - 1.6 * h)
    inward = -base / np.linalg.norm(base)
    along = np.cross(inward, [0.0, 0.0, 1.0])
    along /= np.linalg.norm(along)
    vit = eye_vitreous(lattice=32, pvd="complete")
    vit.set_vitrector(VitrectorSettings(gauge=25, cut_rate_cpm=0.0, vacuum_mmhg=650.0))
    breaks, ports = [], []
    for k in range(60):
        tip = base + 0.2 * (k % 3 - 1) * along
        st = tick(vit, {"tool": vitrector(tip, axis=inward, suction=1.0)})
        breaks += st.breaks
        if not st.taut:
            continue
        assert sum(st.traction_mn.values()) >= 0.99 * st.refused_pull_mn > 0
        if len(ports) < 3 and not st.breaks:  # the shares, against the formula (a break frees its anchors after)
            m = vit.model
            attach = m.attach_np
            held = (vit.state.alive.numpy()[attach] != 0) & ((vit.chainmail.fixed.numpy()[attach] & 1) != 0)
            assert set(m.region_np[attach][held]) == {REGION_CODE["base"]}  # a complete PVD: only the base holds
            port = tip - 0.3 * inward  # the tip less the port's offset along the axis
            dist = np.linalg.norm(vit.state.pos.numpy()[attach].astype(float) * UNIT_MM - port, axis=1)
            w = np.where(held, np.maximum(dist, 0.5 * m.spacing_mm) ** -5.0, 0.0)
            share = vit._taut_weight.numpy() / vit._taut_total.numpy()[0]
            np.testing.assert_allclose(share, w / w.sum(), rtol=2e-3, atol=1e-7)
            ports.append(tuple(np.round(port, 6)))
    assert len(set(ports)) == 3, ports  # three ports, each a launch replayed with its own
    threshold = VitreousParams().break_traction_mn
    assert breaks and breaks[0].region == "base" and breaks[0].traction_mn > threshold


@pytest.mark.parametrize("substeps", [None, 1])
def test_a_teleporting_shaft_never_tunnels_through_or_explodes_the_gel(substeps, monkeypatch):
    import biomech.vitreous.vitreous as V

    if substeps is not None:
        monkeypatch.setattr(V, "MAX_SHAFT_STEPS", substeps)
    vit = eye_vitreous(lattice=24, pvd="complete", liquefied_share=0.0)
    axis = np.array([0.0, 1.0, 0.0])
    z0 = vit.model.rest_mm_np[:, 2][np.argmin(np.abs(vit.model.rest_mm_np[:, 2] + 1.0))]  # a plane of elements
    start = np.array([-3.0, 3.0, z0])
    tools = {"tool": vitrector(start, axis=axis, radius=0.32, length=6.0)}
    for _ in range(3):
        tick(vit, tools)
    jump = np.array([7.0, 0.0, 0.0])  # 7 mm in one tick
    tick(vit, {"tool": vitrector(start + jump, axis=axis, radius=0.32, length=6.0)})
    m = vit.model
    q = vit.state.pos.numpy().astype(float) * UNIT_MM
    alive = vit.state.alive.numpy().astype(bool)
    free = alive & (vit.chainmail.fixed.numpy() == 0)
    # elements whose rest lay in the slab the shaft swept through
    a, b = start + jump, start + jump - 6.0 * axis
    rest = m.rest_mm_np
    swept = free & (np.abs(rest[:, 2] - z0) < 1e-6) & (rest[:, 1] > b[1]) & (rest[:, 1] < a[1]) & \
        (rest[:, 0] > start[0] + 0.5) & (rest[:, 0] < a[0] - 0.5)
    behind = np.abs(q[:, 2] - z0) < 0.25  # inside the slab the shaft swept (not gone around it)
    lo, hi, sh = link_limits(m.lattice, m.h_units)
    assert np.all(np.isfinite(q)) and np.all(np.linalg.norm(q[alive], axis=1) < EYE_R)
    assert link_violations(m.n, vit.state.pos.numpy(), alive, lo, hi, sh) == 0
    tunnelled = int(np.sum(swept & behind & (q[:, 0] < a[0] - 1.0)))
    if substeps is None:
        assert swept.sum() > 0 and tunnelled == 0  # everything in the path was carried along, not passed through
    else:
        assert tunnelled > 0  # followed in one step, the shaft would have passed through the gel


def test_a_complete_detachment_has_lifted_the_cortex_off_the_membrane():
    """A complete PVD: the cortex is off the retina and what lies on it, so no node is carried and the membrane stays
    where it is, however the gel moves; the state changed back, the cortex over it carries it again."""
    membrane = make_membrane(EYE_R)
    vit = eye_vitreous(pvd="complete")
    world = World("cpu")
    world.add(membrane)
    world.add(vit)
    assert vit.couple(membrane) == 0 and len(vit.coupled()[0]) == 0
    q0 = membrane.view().vertices_mm.astype(float)
    nodes_mm = membrane.state.particle_q.numpy().astype(float)
    cortex = np.flatnonzero(vit.model.cortex_np & vit.model.inside_np & ((vit.chainmail.fixed.numpy() & 1) == 0))
    near = cortex[np.linalg.norm(vit.model.rest_mm_np[cortex][:, None] - nodes_mm[None, ::25], axis=2).min(axis=1)
                  < 1.5 * vit.model.spacing_mm]
    assert len(near) > 20
    vit.chainmail.set_sponsors(near, vit.state.pos.numpy()[near].astype(np.int64) + [int(0.3 / UNIT_MM), 0, 0])
    assert vit.chainmail.propagate(vit.state).accepted == 1.0
    world.step(1e-3, {})
    assert np.abs(membrane.view().vertices_mm.astype(float) - q0).max() < 1e-6
    vit.set_pvd("partial")
    assert len(vit.coupled()[0]) > 50
    vit.set_pvd("complete")
    assert len(vit.coupled()[0]) == 0


def test_the_membrane_moves_with_the_gel_it_lies_under_and_is_freed_by_cutting_it():
    membrane = make_membrane(EYE_R)
    # a partial detachment, the hyaloid still on the posterior pole, with no adhesion at the disc or the macula: the
    # cortex over the membrane is free to move
    vit = eye_vitreous(pvd="partial", macula_radius_mm=0.0, disc_radius_mm=0.0)
    world = World("cpu")
    world.add(membrane)
    world.add(vit)
    assert vit.couple(membrane) > 50
    nodes, elems = vit.coupled()
    assert not np.any(vit.chainmail.fixed.numpy()[elems] & 1)
    q0 = membrane.view().vertices_mm.astype(float)
    # the cortical gel over the membrane moves 0.3 mm along x
    targets = vit.state.pos.numpy()[np.unique(elems)].astype(np.int64) + [int(0.3 / UNIT_MM), 0, 0]
    vit.chainmail.set_sponsors(np.unique(elems), targets)
    assert vit.chainmail.propagate(vit.state).accepted == 1.0
    world.step(1e-3, {})
    q1 = membrane.view().vertices_mm.astype(float)
    moved = (q1 - q0)[nodes, 0]
    others = np.setdiff1d(np.arange(len(q0)), nodes)
    assert np.median(moved) > 0.15 and np.median(np.abs((q1 - q0)[others, 0])) < np.median(moved)
    # cut half of that gel away: its nodes are freed and no longer follow
    cut = np.unique(elems)[::2]
    alive = vit.state.alive.numpy()
    alive[cut] = 0
    vit.state.alive.assign(alive)
    world.step(1e-3, {})
    freed = np.isin(elems, cut)
    assert vit.status().freed_nodes == int(freed.sum()) > 0  # none of the anchored gel's nodes were cut
    keep = np.unique(elems)[1::2]
    vit.chainmail.set_sponsors(keep, vit.state.pos.numpy()[keep].astype(np.int64) + [int(0.3 / UNIT_MM), 0, 0])
    assert vit.chainmail.propagate(vit.state).accepted == 1.0
    q2 = membrane.view().vertices_mm.astype(float)
    world.step(1e-3, {})
    q3 = membrane.view().vertices_mm.astype(float)
    step = (q3 - q2)[nodes, 0]
    assert np.median(step[~freed]) > 0.15
    assert np.median(step[freed]) < 0.5 * np.median(step[~freed])
