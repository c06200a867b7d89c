"""The fallback of an AV that hears too little (estimation/fallback.py), in simulate."""

from __future__ import annotations

import numpy as np
import pytest
from builders_loss import consensus_reliant

from itsobs_mesh.design.arc_loss import ms_spectral_radius
from itsobs_mesh.estimation.fallback import DEFAULT_RULE, Fallback, FallbackRule, LocalFilter
from itsobs_mesh.estimation.observer import ObserverParams
from itsobs_mesh.estimation.step import AvStep
from itsobs_mesh.sim.simulate import simulate

W = DEFAULT_RULE.window


def test_the_built_design_is_certified_but_not_mean_square_stable_under_heavy_loss():
    s, d, _ = consensus_reliant()
    assert d.stable and d.spectral_radius < 0.9
    assert ms_spectral_radius(s, d, 0.5) < 1.0
    assert ms_spectral_radius(s, d, 0.95) > 1.1  # measured 1.128


def test_under_heavy_loss_the_plain_observer_diverges_and_the_fallback_stays_bounded():
    s, d, local_mse = consensus_reliant(loss=0.95, start=100, end=900)
    # the observers alone (the liar detector, on by default, is the next test's subject)
    plain = simulate(s, d, 1200, 1, isolate=False)
    alone = simulate(s, d, 1200, 1, fallback=DEFAULT_RULE, isolate=False)
    a, b = 0, 1
    assert plain.fallbacks == ()
    # plain: a's error (an HDV it reads) grows by orders of magnitude during the loss
    assert np.mean(plain.mse[700:900, a]) > 1e6 * local_mse
    assert np.mean(plain.mse[700:900, a]) > 1e3 * np.mean(plain.mse[300:500, a])
    # with the fallback the AVs that read h stay at the local Kalman filter's steady state
    for i in (a, b):
        assert np.mean(alone.mse[300:900, i]) < 2.0 * local_mse
        assert np.max(alone.mse[300:900, i]) < 20.0 * local_mse
    spans = {r["av"]: r for r in alone.summary()["fallback"]}
    assert set(spans) == {"a", "b", "c"} and len(alone.fallbacks) == 3
    for av, r in spans.items():
        assert 100 < r["start_step"] <= 100 + 2 * W  # once its window shows the loss
        assert 900 <= r["end_step"] <= 900 + W  # back once the window refills to leave_at
    assert spans["c"]["predicted_only"] == ["h"] and spans["a"]["predicted_only"] == []
    # back in the distributed observer: after the loss the two runs become the same observer again
    gap = np.linalg.norm(alone.estimates[-1] - plain.estimates[-1])
    assert gap < 1e-6 * np.linalg.norm(plain.estimates[-1])


def test_with_the_detector_on_a_diverging_plain_observer_names_honest_avs_and_the_fallback_does_not():
    """The liar detector (on by default) judges by the error the design predicts; the plain observer's error
    diverging under 95 % loss looks like lies (measured: c suspected b at step 359, a isolated c at 903),
    the fallback's bounded error does not."""
    s, d, _ = consensus_reliant(loss=0.95, start=100, end=900)
    plain = simulate(s, d, 1200, 1).summary()
    alone = simulate(s, d, 1200, 1, fallback=DEFAULT_RULE).summary()
    assert plain["isolated"] or plain["suspected"]
    assert alone["isolated"] == [] and alone["suspected"] == []


def test_without_loss_the_fallback_changes_nothing():
    s, d, _ = consensus_reliant()
    plain = simulate(s, d, 300, 2)
    with_rule = simulate(s, d, 300, 2, fallback=DEFAULT_RULE)
    assert with_rule.fallbacks == ()
    np.testing.assert_array_equal(plain.estimates, with_rule.estimates)


def _params():
    A = np.array([[[1.0]]])
    W = np.full((1, 3, 3), 1 / 3)
    K = np.full((3, 1, 1, 1), 0.5)
    return ObserverParams(("a", "b", "c"), ("h",), A, W, K, np.ones((3, 3), bool), process_noise=np.ones((1, 1, 1)))


def test_the_window_rule_enters_below_and_leaves_at_its_thresholds():
    rule = FallbackRule(window=4, enter_below=0.25, leave_at=0.5)
    fb = Fallback(rule, 2, LocalFilter(_params(), 0))
    seen = [fb.observe(k, n, True) for k, n in enumerate([2, 2, 2, 2, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2], start=1)]
    # windows (of 8 expected): ..., k=7: 2/8 (not < 1/4), k=8: 0 -> alone; k=11: 3/8 < 1/2, k=12: 4/8 -> back
    assert seen == [False] * 7 + [True] * 4 + [False] * 3
    assert [(sp.start, sp.end) for sp in fb.spans] == [(8, 11)]
    with pytest.raises(ValueError):
        FallbackRule(window=0)
    with pytest.raises(ValueError):
        FallbackRule(enter_below=0.6, leave_at=0.5)


def test_an_avstep_alone_predicts_and_keeps_its_spans_through_a_restart():
    step = AvStep(_params(), 0, gate=False, fallback=FallbackRule(window=2, enter_below=0.5, leave_at=0.5))
    x = np.array([1.0])
    for k in (1, 2, 3):
        step.at_step(k, None)
        x = step.step(x, {}, {})  # nobody heard, no reading: prediction through A
    assert step.alone and x[0] == 1.0
    step.restart()
    assert [(sp.start, sp.end) for sp in step.fallback_spans] == [(2, 3)] and not step.alone


def test_simulate_cli_reports_the_spans_alone_in_json_and_text(tmp_path, capsys):
    import json

    from itsobs_mesh.cli import main
    from itsobs_mesh.design import save_design
    from itsobs_mesh.scenario import scenario_to_toml

    s, d, _ = consensus_reliant(loss=0.95, start=20, end=150)
    scn_file, dfile = tmp_path / "cr.toml", tmp_path / "cr.npz"
    scn_file.write_text(scenario_to_toml(s))
    save_design(d, dfile, s)
    argv = ["simulate", str(scn_file), "--design", str(dfile), "--steps", "260", "--fallback"]
    main(argv + ["--json"])
    out = json.loads(capsys.readouterr().out)
    want = simulate(s, d, 260, s.seed, fallback=DEFAULT_RULE).summary()["fallback"]
    assert out["fallback"] == want and want
    main(argv)
    text = capsys.readouterr().out
    first = want[0]
    assert f"alone: {first['av']} from step {first['start_step']} to step {first['end_step']}" in text
    assert "predicted only (no reading of its own): h" in text  # c reads nothing
    main(argv[:-1] + ["--json"])  # the command line's default: the same spans
    assert json.loads(capsys.readouterr().out)["fallback"] == want
    main(argv[:-1] + ["--no-fallback", "--json"])  # opted out: no span
    assert json.loads(capsys.readouterr().out)["fallback"] == []
