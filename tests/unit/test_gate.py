"""The neighbour gate (gate.py): honest networks are never gated; a wild neighbour is flagged and
cannot wreck the AVs that can check it against a sensor reading."""

from __future__ import annotations

import numpy as np
import pytest

from itsobs_mesh.design import default_design
from itsobs_mesh.estimation.gate import FALSE_ALARM_RATE, GATE_SIGMAS, NeighbourGate
from itsobs_mesh.estimation.observer import Measurement
from itsobs_mesh.sim.simulate import simulate


@pytest.mark.parametrize("name", ["paper-fig1", "paper-fig4-link-bc", "paper-fig5-av-b"])
def test_honest_paper_scenarios_are_never_gated(load, name):
    s = load(name)
    on = simulate(s, steps=1500)
    off = simulate(s, design=on.design, steps=1500, gate=False)
    assert on.gate_flags == {}
    np.testing.assert_array_equal(on.estimates, off.estimates)
    assert max(on.gate_peak.values()) < 0.5  # the largest honest innovation: under half the threshold


def test_the_threshold_is_the_predicted_innovation_covariance():
    """One HDV (v, p), position sensor of AV 1 judging neighbour 2 for AV 0: with AV 0's own innovation
    zero the threshold is exactly G² tr S_2 = G² (C (A P_2 Aᵀ + Q) Cᵀ + R); just inside passes, just
    outside is flagged."""
    T = 0.1
    A = np.array([[[1.0, 0.0], [T, 1.0]]])  # (v, p)
    C = np.array([[0.0, 1.0]])
    R = np.array([[0.01]])
    Q = np.array([[[0.02, 0.001], [0.001, 0.0001]]])
    P = np.zeros((3, 1, 2, 2))
    P[0, 0] = np.diag([0.1, 0.01])
    P[1, 0] = np.diag([0.1, 0.01])
    P[2, 0] = np.diag([1.0, 4.0])
    S2 = (C @ (A[0] @ P[2, 0] @ A[0].T + Q[0]) @ C.T + R).item()
    x = np.array([1.0, 5.0])
    y = Measurement(C @ A[0] @ x, C, R)  # noise-free: AV 0's own innovation is 0
    for factor, flagged in ((0.99, False), (1.01, True)):
        g = NeighbourGate(1, 2, error_cov=P, process_noise=Q)
        offset = np.sqrt(factor * GATE_SIGMAS**2 * S2) / (C @ A[0] @ np.array([0.0, 1.0])).item()
        out, who = g.filter(A, 0, {0: x, 2: x + np.array([0.0, offset])}, {1: y})
        assert (who == [2]) is flagged, (factor, who)
        assert g.peak == pytest.approx(factor, rel=1e-9)


def test_the_stated_false_alarm_rate_follows_from_the_chi2_tail():
    """P(‖ν‖² > G² tr S) ≤ P(χ²_p > G²) for Gaussian ν: for p ≤ 6 components and a thousand tests per
    AV-step (more than any shipped scenario runs) that is far below the stated 1e-6 per AV-step."""
    from scipy.stats import chi2

    assert max(chi2.sf(GATE_SIGMAS**2, p) for p in range(1, 7)) * 1000 < FALSE_ALARM_RATE
    rng = np.random.default_rng(0)  # and the trace bound itself, for a badly conditioned S
    L = np.array([[3.0, 0.0], [2.0, 0.1]])
    nu = rng.standard_normal((200_000, 2)) @ L.T
    S = L @ L.T
    assert np.mean((nu**2).sum(axis=1) > 9.0 * np.trace(S)) <= chi2.sf(9.0, 2)


_SHIPPED = ["paper-fig1", "paper-fig4-link-bc", "paper-fig5-av-b", "cd-failure", "platoon-16", "highway-32"]


@pytest.mark.slow
@pytest.mark.parametrize("name", _SHIPPED)
def test_no_honest_av_is_gated_on_any_shipped_scenario(load, name):
    """Every shipped scenario at its full length (highway-32: 2,000 steps, 64,000 AV-steps; platoon-16:
    20,000 steps; the paper ones 20,000–24,000): no false alarm, so the run is the certified observer.
    cd-failure is the one exception and it is not a false alarm: when link cd comes back, the blocks
    that were unobservable to their sender while it was down (the alarm's: c's hdv1, d's hdv2) are off
    by hundreds of σ, and only those are dropped, only just after the repair."""
    s = load(name)
    steps = max(s.steps, 20_000) if name == "platoon-16" else s.steps
    r = simulate(s, steps=steps)
    if name != "cd-failure":
        assert r.gate_flags == {}, r.gate_flags
        assert max(r.gate_peak.values()) < 0.5, r.gate_peak
        return
    repaired = {a.cleared_step for a in r.alarms}
    assert repaired == {14000}
    lost = {(av, a.hdv) for a in r.alarms for av in a.avs}
    assert {("c", "hdv1"), ("d", "hdv2")} <= lost
    assert set(r.gate_flags) <= {"c", "d"} and r.gate_flags.get("c", {}).keys() <= {"d"}
    assert r.gate_flags.get("d", {}).keys() <= {"c"}
    first = r.summary()["steady_state"][0]["per_av"]  # and the nominal phase never flagged anything
    early = simulate(s, design=r.design, steps=9999)
    assert early.gate_flags == {} and all(v["ratio"] is not None for v in first.values())


@pytest.mark.slow
def test_platoon16_runs_the_certified_observer(load, monkeypatch):
    """The failing case: platoon-16's honest run gated av07 ← av08 with the old yardstick (AV i's own
    innovation only: a neighbour whose error is larger than ours by design looked wild), so simulate
    no longer ran the observer ``design`` certified (av01 at 1.60× its predicted MSE).  With the
    design's prediction nobody is gated and every AV is at its prediction."""
    import dataclasses

    from itsobs_mesh.design import Design, design_scenario

    s = load("platoon-16")
    d = design_scenario(s, "paper")  # the failing case ran the paper's random weights (its default then)
    with monkeypatch.context() as mp:  # the old yardstick: no predicted covariance
        params = Design.params
        mp.setattr(Design, "params", lambda self, sc, **kw: dataclasses.replace(params(self, sc, **kw), error_cov=None))
        old = simulate(s, design=d, steps=3000)
    assert sum(sum(v.values()) for v in old.gate_flags.values()) > 0
    new = simulate(s, design=d, steps=20_000)
    off = simulate(s, design=d, steps=20_000, gate=False)
    assert new.gate_flags == {}
    np.testing.assert_array_equal(new.estimates, off.estimates)
    for av, v in new.summary()["steady_state"][0]["per_av"].items():
        assert 0.8 < v["ratio"] < 1.25, (av, v)


def _wild(at: int, who: int, offset: float):
    def tamper(k, j, x):
        return x + offset if (j == who and k >= at) else x

    return tamper


def test_a_wild_neighbour_is_flagged_and_its_influence_bounded(load):
    """fig1: from step 800 AV b sends its estimate + 500 m.  Without the gate every AV that hears it
    (a, c — and d through c) is wrecked; with it c and d, who hold readings of both HDVs (c via
    a's, b's and d's messages), stay at their nominal error, and a — who senses hdv2 but has no
    reading of hdv1 — loses only hdv1 (an honest limit, gate.py)."""
    s = load("paper-fig1")
    d = default_design(s)
    steps, at = 1500, 800
    ids = s.av_ids
    b = ids.index("b")
    nominal = simulate(s, design=d, steps=steps, isolate=False)
    gated = simulate(s, design=d, steps=steps, tamper=_wild(at, b, 500.0), isolate=False)
    open_ = simulate(s, design=d, steps=steps, gate=False, tamper=_wild(at, b, 500.0), isolate=False)
    late = slice(at + 100, steps + 1)
    m_nom = np.nanmean(nominal.mse[late], axis=0)
    m_gate = np.nanmean(gated.mse[late], axis=0)
    m_open = np.nanmean(open_.mse[late], axis=0)
    for av in ("c", "d"):
        i = ids.index(av)
        assert m_open[i] > 100 * m_nom[i], (av, m_open[i], m_nom[i])  # the attack works without the gate
        assert m_gate[i] < 1.5 * m_nom[i], (av, m_gate[i], m_nom[i])  # and not with it
    assert gated.gate_flags["c"]["b"] >= steps - at - 5 and gated.gate_flags["a"]["b"] >= steps - at - 5
    a = ids.index("a")
    err_a = np.nanmean(gated.hdv_error[late, a], axis=0)  # per-HDV error of a
    err_nom = np.nanmean(nominal.hdv_error[late, a], axis=0)
    hdv2 = s.hdv_ids.index("hdv2")
    assert err_a[hdv2] < 1.5 * err_nom[hdv2]


def test_gate_unit_behaviour():
    """One AV, one HDV (NCV-like 2-state), measuring position: a neighbour off by 100 σ is dropped
    block-wise, an honest one passes, the neighbour's own reading never judges it."""
    A = np.array([[[1.0, 0.1], [0.0, 1.0]]])
    g = NeighbourGate(N=1, m=2)
    rng = np.random.default_rng(0)
    x = np.array([0.0, 1.0])
    for k in range(200):
        x = A[0] @ x
        y = np.array([x[0] + 0.1 * rng.standard_normal()])
        meas = {0: Measurement(y, np.array([[1.0, 0.0]]), np.array([[0.01]]))}
        own = np.linalg.solve(A[0], x) + 0.05 * rng.standard_normal(2)
        honest = np.linalg.solve(A[0], x) + 0.05 * rng.standard_normal(2)
        wild = honest + np.array([10.0, 0.0])
        out, flagged = g.filter(A, 0, {0: own, 1: honest, 2: wild}, meas)
        assert 1 not in flagged
        if k > 5:
            assert flagged == [2] and np.array_equal(out[2], own) and np.array_equal(out[1], honest)
    # judged only by others' readings: a wild AV 2 cannot vouch for itself with its own reading
    g2 = NeighbourGate(N=1, m=2)
    lie = Measurement(np.array([x[0] + 10.0]), np.array([[1.0, 0.0]]), np.array([[0.01]]))
    out, flagged = g2.filter(A, 0, {0: own, 2: own + np.array([10.0, 0.0])}, {2: lie})
    assert flagged == []  # no independent reading: passes (documented limit)
    assert g.flagged[2] >= 190


def test_the_gates_structure_does_not_depend_on_the_order_of_its_inputs(load):
    """Agent.prepare builds the gate's cache in its own order; the step loop must hit it whatever order
    it gathered the estimates and readings in."""
    from itsobs_mesh.design import simple_design
    from itsobs_mesh.sim.world import sensor_models

    s = load("paper-fig1")
    p = simple_design(s).params(s)
    sens = sensor_models(s)
    rng = np.random.default_rng(4)
    est = {j: rng.normal(size=p.dim) for j in (2, 0, 1, 3)}
    meas = {
        j: Measurement(rng.normal(size=sens[s.av_ids[j]].C.shape[0]), sens[s.av_ids[j]].C, sens[s.av_ids[j]].R)
        for j in (3, 0, 1)
    }
    g = NeighbourGate(p.N, p.m)
    g.prepare(p.A, 2, dict(sorted(est.items())), dict(sorted(meas.items())))
    entry = dict(g._cache)
    g.filter(p.A, 2, est, meas)
    assert g._cache.keys() == entry.keys() and all(g._cache[k] is entry[k] for k in entry)


def test_the_gates_structure_from_its_caches_equals_a_fresh_one(load):
    """Missed messages make many heard sets; the gate builds each from caches per set of sources and per
    (AV, sensor).  Whatever it met before, a heard set's structure equals the one a fresh gate builds, and
    the predicted traces equal tr R_h + tr(C_h (A_h P_jh A_hᵀ + Q_h) C_hᵀ) computed here directly."""
    from itertools import combinations

    from itsobs_mesh.design import simple_design
    from itsobs_mesh.sim.world import sensor_models

    s = load("paper-fig1")
    p = simple_design(s).params(s)
    assert p.error_cov is not None and p.process_noise is not None
    sens = sensor_models(s)
    n, N, m = len(s.av_ids), p.N, p.m
    me = 1
    q = {
        j: Measurement(np.zeros(sens[a].C.shape[0]), sens[a].C, sens[a].R)
        for j, a in enumerate(s.av_ids)
        if a in sens  # c senses nothing
    }
    others = [j for j in range(n) if j != me]
    cases = [
        (tuple(sorted({me, *js})), tuple(sorted({me, *ls})))
        for r in range(len(others) + 1)
        for js in combinations(others, r)
        for ls in combinations(others, max(0, r - 1))
    ]
    warm = NeighbourGate.for_params(p)
    for js, ls in cases + cases[::-1]:
        sources = [(l, q[l]) for l in ls if l in q]
        if not sources:
            continue
        got = warm._stacked(p.A, me, js, sources)
        fresh = NeighbourGate.for_params(p)._stacked(p.A, me, js, sources)
        for a, b in zip(got, fresh):
            assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
        pred = got[2]
        for t, (_, ql) in enumerate(sources):
            rows = np.abs(ql.C.reshape(ql.C.shape[0], N, m)).sum(axis=2) > 0
            for h in range(N):
                C_h = ql.C[rows[:, h]][:, h * m : (h + 1) * m]
                for row, j in enumerate(js):
                    M = p.A[h] @ p.error_cov[j, h] @ p.A[h].T + p.process_noise[h]
                    want = np.trace(ql.R[np.ix_(rows[:, h], rows[:, h])]) + np.trace(C_h @ M @ C_h.T)
                    assert pred[row, t * N + h] == pytest.approx(want, rel=1e-12, abs=1e-15)
