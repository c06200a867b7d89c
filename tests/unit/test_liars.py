"""The liar detector (estimation/liars.py): its yardstick, its verdicts, and that it changes nothing on
an honest run; a lying AV in simulate is isolated and named."""

from __future__ import annotations

import numpy as np
import pytest

from itsobs_mesh.design import default_design, steady_state
from itsobs_mesh.estimation.liars import LIAR_SIGMAS, LiarDetector, disagreement_sd
from itsobs_mesh.sim.simulate import simulate


def test_disagreement_sd_is_the_pair_covariance_propagated_by_A(load):
    from itsobs_mesh.graph.network import Network

    s = load("paper-fig1")
    d = default_design(s)
    p = d.params(s, liars=True)
    m = p.m

    def direct(P, rows, i, j, h):  # rows: the AV index of each block row of P
        r, q = rows.index(i), rows.index(j)
        b = lambda u, v: P[u * m : (u + 1) * m, v * m : (v + 1) * m]  # noqa: E731
        S = p.A[h] @ (b(r, r) + b(q, q) - b(r, q) - b(q, r)) @ p.A[h].T
        return np.sqrt(np.diag(S))

    ss = steady_state(s, d)
    nominal = disagreement_sd(p.A, ss.covariance, 4)
    minus_b = steady_state(s, d, Network.from_scenario(s).without_avs(["b"]))
    without_b = disagreement_sd(p.A, minus_b.covariance, 4, np.array([0, 2, 3]))
    for i, j, h in [(0, 2, 0), (2, 3, 1), (3, 0, 1)]:
        sl = slice(h * m, (h + 1) * m)
        np.testing.assert_allclose(nominal[i, j, sl], direct(ss.covariance[h], [0, 1, 2, 3], i, j, h), rtol=1e-12)
        np.testing.assert_allclose(without_b[i, j, sl], direct(minus_b.covariance[h], [0, 2, 3], i, j, h), rtol=1e-12)
    assert np.all(without_b[1] == 0) and np.all(nominal[np.arange(4), np.arange(4)] == 0)
    # the yardstick: the largest over the nominal network and every survivable single-AV loss
    assert p.isolable.tolist() == [True, True, False, False]  # c and d are critical AVs (analyze)
    assert np.all(p.disagreement_sd >= nominal) and np.all(p.disagreement_sd >= without_b)


def test_the_detector_isolates_beyond_G_sigma_and_judges_nothing_while_its_forecast_waits():
    A = np.eye(2)[None]
    sigma = np.array([[0.0, 0.0], [1.0, 2.0], [1.0, 1.0]])
    det = LiarDetector(0, A, sigma)
    assert det.judge(np.zeros(2), {}) == ((), ())
    own = np.zeros(2)
    far = {1: np.array([LIAR_SIGMAS * 1.5, 0.0]), 2: np.zeros(2)}
    assert det.judge(own, far, None) == ((), ())  # the forecast waits out a rejoin: nothing is judged
    assert det.judge(own, {1: np.array([0.0, 1.9 * LIAR_SIGMAS]), 2: np.zeros(2)}) == ((), ())  # inside 2σ·G
    assert det.peak == pytest.approx(0.95, rel=1e-5)
    # the forecast's σ raises the threshold where it is above the floor, never lowers it
    wide = np.array([[0.0, 0.0], [2.0, 0.5], [0.0, 0.0]])
    assert det.judge(own, far, wide) == ((), ())
    assert det.judge(own, far) == ((1,), ()) and det.isolated() == (1,) and det.isolated_at[1] == 5
    assert det.suspended  # one liar per neighbourhood: it stops judging
    assert det.judge(own, {2: np.array([1e9, 0])}) == ((), ())
    det.restart()
    assert det.isolated() == () and not det.suspended
    kept = LiarDetector(0, A, sigma, isolable=np.array([True, False, True]))  # 1's loss is not survivable
    assert kept.judge(own, far) == ((), (1,)) and kept.suspected() == (1,) and kept.isolated() == ()
    assert kept.suspended  # its lie is used: the yardstick no longer holds
    # a component the design fixes (σ = 0) is judged too, beyond rounding
    exact = LiarDetector(0, A, np.zeros((2, 2)))
    assert exact.judge(own, {1: np.array([1e-9, 0.0])}) == ((), ())
    assert exact.judge(own, {1: np.array([1e-3, 0.0])}) == ((1,), ())


def _lie(start, liar, value):
    def tamper(k, j, x):
        return x + value if (j == liar and k >= start) else x

    return tamper


def test_an_honest_run_is_exactly_the_certified_observer_and_a_liar_is_isolated_and_named(load):
    s = load("paper-fig1")
    d = default_design(s)
    steps = 60
    on = simulate(s, design=d, steps=steps, isolate=True)
    off = simulate(s, design=d, steps=steps, isolate=False)
    np.testing.assert_array_equal(on.estimates, off.estimates)  # a detector that never fires changes nothing
    assert on.isolations == () and on.summary()["isolated"] == [] and off.liar_peak == {}
    assert 0 < max(on.liar_peak.values()) < 1
    hears_b = {a for a in s.av_ids if a != "b" and d.params(s).hears[s.av_ids.index(a), 1]}
    for start in (1, 2, 25):  # from the first message on: the initial transient is judged too
        lie = simulate(s, design=d, steps=steps, tamper=_lie(start, 1, 20.0), isolate=True)  # +20 on all of b's
        summary = lie.summary()
        by_honest = [r for r in summary["isolated"] if r["av"] != "b"]
        assert {r["av"] for r in by_honest} == hears_b and hears_b
        assert all(r["isolated"] == "b" and r["step"] == start for r in by_honest)  # at its first lie, before use
        assert summary["liars"] == ["b"] and summary["suspected"] == []
        np.testing.assert_array_equal(lie.estimates[:start], on.estimates[:start])
    # c is a critical AV: without it some honest error has no steady state, so it is named, not dropped
    start = 25
    kept = simulate(s, design=d, steps=steps, tamper=_lie(start, 2, 20.0), isolate=True).summary()
    assert [r for r in kept["isolated"] if r["av"] != "c"] == [] and kept["liars"] == ["c"]
    assert {(r["step"], r["suspected"]) for r in kept["suspected"] if r["av"] != "c"} == {(start, "c")}


def test_a_run_that_diverged_or_lost_its_clock_says_so_and_exits_non_zero():
    from itsobs_mesh.runtime.launcher import EXIT_DIVERGED, EXIT_OVERLOADED, run_verdict

    steps = 400
    calm = np.full((steps + 1, 2), 0.1)
    growing = calm.copy()
    growing[:, 1] = np.exp(np.linspace(0, 30, steps + 1))
    phases = [{"start_step": 1, "end_step": steps, "per_av": {"a": {"bounded": True}, "b": {"bounded": False}}}]
    base = {"per_av": {"a": {}, "b": {}}, "steps": steps, "mode": "realtime", "phases": phases}
    calm_phases = [{"start_step": 1, "end_step": steps, "per_av": {"a": {"bounded": True}, "b": {"bounded": True}}}]
    s = dict(base, phases=calm_phases, world_overruns=3, world_overrun_spans=[[5, 7]])  # diverged: by the phases
    assert run_verdict(s, calm) == (0, []) and s["diverged"] == [] and s["overloaded"] is False
    s = dict(base, world_overruns=3)
    code, lines = run_verdict(s, growing)
    assert code == EXIT_DIVERGED and s["diverged"] == ["b"] and "DIVERGED: b" in lines[0] and "1–400" in lines[0]
    s = dict(base, world_overruns=300, world_overrun_spans=[[2, 301]])
    code, lines = run_verdict(s, growing)
    assert code == EXIT_OVERLOADED and s["overloaded"] and "300 of 400" in lines[-1] and "2–301" in lines[-1]
    s = dict(base, phases=calm_phases, mode="lockstep", world_overruns=300)
    assert run_verdict(s, calm)[0] == 0  # lockstep keeps no clock


def test_the_result_names_each_liar_says_what_its_cut_would_blind_and_exits_5_or_6(load):
    from itsobs_mesh.runtime.launcher import run_verdict
    from itsobs_mesh.sim.liar_report import EXIT_LIAR_ISOLATED, EXIT_LIAR_KEPT, cut_blinds, liar_verdict

    s = load("paper-fig1")
    d = default_design(s)
    cut = simulate(s, design=d, steps=40, tamper=_lie(3, 1, 20.0), isolate=True).summary()
    (rec,) = cut["liar_records"]
    assert rec["liar"] == "b" and rec["first_step"] == 3 and not rec["kept"] and rec["cut_blinds"] == {}
    assert rec["isolated_by"] and "b" not in rec["isolated_by"]
    code, lines = liar_verdict(cut["liar_records"])
    assert code == EXIT_LIAR_ISOLATED and lines[0].startswith("LIAR: b isolated from step 3 by ")
    kept = simulate(s, design=d, steps=40, tamper=_lie(3, 2, 20.0), isolate=True).summary()
    (rec,) = kept["liar_records"]
    assert rec["liar"] == "c" and rec["kept"] and rec["suspected_by"]
    assert rec["cut_blinds"] == cut_blinds(s, "c") and rec["cut_blinds"]  # c is critical: its cut blinds someone
    code, lines = liar_verdict(kept["liar_records"])
    assert code == EXIT_LIAR_KEPT and "still used" in lines[0] and "would lose" in lines[0]
    # run's verdict: the same codes, after divergence (3) and overload (4)
    phases = [{"start_step": 1, "end_step": 40, "per_av": {a: {"bounded": True} for a in s.av_ids}}]
    summary = {"per_av": {a: {} for a in s.av_ids}, "steps": 40, "mode": "lockstep", "phases": phases}
    assert run_verdict(dict(summary, liar_records=kept["liar_records"]), None)[0] == EXIT_LIAR_KEPT
    assert run_verdict(dict(summary, liar_records=[]), None) == (0, [])


def test_a_declared_isolation_is_forecast_from_its_step_even_when_it_arrives_late(load):
    """``declare`` takes the recursion back to the cut's step: the same σ as a forecast whose network had the
    arc blocked from that step on; the σ of the steps before it are unchanged."""
    from itsobs_mesh.estimation.liars import NOMINAL, forecast_of

    s = load("platoon-16")
    p = default_design(s).params(s, liars=True)
    arc, cut_at = ("av06", "av05"), 7

    def cut(step):
        return (frozenset(), frozenset({arc}), frozenset()) if step >= cut_at else NOMINAL

    told, known = forecast_of(p), forecast_of(p)
    before = [told.sd(k, lambda step: NOMINAL).copy() for k in range(1, 11)]
    told.declare({arc: cut_at})  # learnt at step 10, three steps after the cut
    for k in range(11, 40):
        got, want = told.sd(k, lambda step: NOMINAL), known.sd(k, cut)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    fresh = forecast_of(p)
    for k in range(1, cut_at + 1):
        np.testing.assert_allclose(before[k - 1], fresh.sd(k, lambda step: NOMINAL), rtol=1e-12)
    assert not np.allclose(told.sd(40, lambda step: NOMINAL), forecast_of(p).sd(40, lambda step: NOMINAL))


def test_a_declared_isolation_changes_the_forecast_only_and_never_drops_anyone(load):
    """A neighbour's declaration (even a forged one naming an honest AV) changes the network the receiver's
    forecast follows, never what it uses: the same posterior, no verdict; a malformed or impossible claim
    (no such arc, from the future, a second verdict step of the same isolator) is not taken in."""
    from itsobs_mesh.estimation.liars import NOMINAL, ForecastPool, forecast_of
    from itsobs_mesh.estimation.step import AvStep
    from itsobs_mesh.sim.world import initial_estimate

    s = load("paper-fig1")
    p = default_design(s).params(s, liars=True)
    a, b, c = 0, 1, 2
    x = initial_estimate(s)
    heard = {b: x.copy(), c: x.copy()}  # (the step-1 forecast is the floor: no disagreement at all)
    plain, told = AvStep(p, a, forecast=ForecastPool(lambda: forecast_of(p))), AvStep(p, a)
    for k in (1, 2, 3):
        plain.at_step(k, lambda step: NOMINAL)
        forged = {b: (("c", "b", 1), ("d", "b", 2), ("a", "zz", 1), ("c", "a", 9)), c: (("b", "c", 1),)}
        told.at_step(k, lambda step: NOMINAL, forged if k == 3 else None)
        np.testing.assert_array_equal(plain.step(x, heard, {}), told.step(x, heard, {}))
        assert plain.last_isolated == told.last_isolated == () and told.isolated == {}
    # taken in: c cut by b from step 1 (b's earliest verdict step; its step-2 claim goes), b cut by c
    assert told.declared() == (("b", "c", 1), ("c", "b", 1))
    assert told._state.forecast.cuts == {("c", "b"): 1, ("b", "c"): 1}


def test_an_av_message_carries_its_senders_declared_isolations():
    from itsobs_mesh.runtime import codec

    m = codec.AvMessage(4, "a", np.zeros(3), None, 0.0, False, (("b", "a", 3),))
    back = codec.decode_av_message(codec.encode_av_message(m), sender="a", dim=3)
    assert back.cuts == (("b", "a", 3),)
    assert codec.decode_av_message(codec.encode_av_message(codec.AvMessage(4, "a", np.zeros(3))), dim=3).cuts == ()
    for bad in ([["b", "a"]], [["b", "a", 0]], [["", "a", 1]], [["b", "a", True]], "x", [["b", "a", 1.5]]):
        payload = codec.encode_av_message(m)
        import msgpack

        o = msgpack.unpackb(payload, raw=False)
        o["c"] = bad
        with pytest.raises(codec.CodecError, match="^c: "):
            codec.decode_av_message(msgpack.packb(o, use_bin_type=True), dim=3)


def test_highway_like_isolation_reaches_the_avs_that_do_not_hear_the_liar(load):
    """platoon-16, a lie from step 1: its neighbours isolate it at once, their messages declare it, and the
    AVs two hops away know of the cut a step later (their forecast is that network): nobody honest named."""
    s = load("platoon-16")
    d = default_design(s)
    liar = s.av_ids.index("av06")
    r = simulate(s, design=d, steps=40, tamper=_lie(1, liar, 20.0))
    assert r.liars() == ["av06"]
    assert all(j == "av06" and k == 1 for k, _, j in r.isolations) and r.isolations
    assert r.suspicions == ()


@pytest.mark.parametrize("change", ["fault", "declared", "none"])
def test_the_nominal_prefix_gives_the_rows_of_the_agents_own_forecast(load, change):
    """The launcher's rows (``nominal_rows``) stand in for an agent's own forecast while the run is nominal, and
    hand over at the first step that is not (a link down from step 12) or the first declared isolation (at step
    15, of a cut from step 13): every σ an AV reads equals its own forecast's, on every step, through and
    after the hand-over."""
    from itsobs_mesh.estimation.liars import NOMINAL, NominalPrefix, forecast_of, nominal_rows

    s = load("platoon-16")
    p = default_design(s).params(s, liars=True)
    nbrs, rows = nominal_rows(p)
    assert rows[0].shape[0] > 10  # the recursion ran to convergence, not just a step
    arc = ("av06", "av05")
    i = s.av_ids.index("av05")

    def topology(step):
        if change == "fault" and step >= 12:
            return (frozenset(), frozenset({arc}), frozenset())
        return NOMINAL

    own = forecast_of(p)
    prefix = NominalPrefix(i, nbrs[i], rows[i], p.n, lambda start: forecast_of(p, start), p.error_dynamics, s.av_ids)
    for k in range(1, rows[i].shape[0] + 30):
        if change == "declared" and k >= 15:
            own.declare({arc: 13})
            prefix.declare({arc: 13})
        want, got = own.sd(k, topology), prefix.sd(k, topology)
        assert (want is None) == (got is None)
        if want is not None:
            np.testing.assert_array_equal(got[i][nbrs[i]], want[i][nbrs[i]], err_msg=f"step {k}")
        assert prefix.survives(s.av_ids.index("av06")) == own.survives(s.av_ids.index("av06"))
    assert (prefix.real is None) == (change == "none")
