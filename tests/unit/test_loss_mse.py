"""The steady MSE under i.i.d. arc loss (design/arc_loss.steady_mse) against simulate with that loss.

Every link of the scenario gets a ``loss`` fault of probability p from step 1 (each arc, step and seed its
own keyed draw, delivery.py); the measured steady MSE per AV is the mean over seeds of each seed's time
average after a warm-up.  Stated tolerance: within 4 standard errors of the prediction, the standard
error taken from the spread of the per-seed means (the seeds are independent; the steps of one seed are
not, hence no per-step error bar).
"""

from __future__ import annotations

import numpy as np
import pytest

from itsobs_mesh.campaign.runs import with_faults
from itsobs_mesh.design import default_design, steady_state
from itsobs_mesh.design.arc_loss import steady_mse
from itsobs_mesh.scenario import FaultSpec
from itsobs_mesh.sim.simulate import simulate

Z_TOL = 4.0


def lossy(scenario, p: float):
    return with_faults(scenario, tuple(FaultSpec(1, "loss", link=tuple(link), p=p) for link in scenario.network.links))


def measured(scenario, design, p: float, steps: int, warmup: int, seeds: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean, standard error) over seeds of each AV's time-averaged MSE after ``warmup`` steps."""
    runs = [simulate(lossy(scenario, p), design, steps, seed) for seed in range(1, seeds + 1)]
    for r in runs:  # the gate (almost) never fired: the run is the jump system the prediction describes
        assert sum(c for flags in r.gate_flags.values() for c in flags.values()) <= 1e-3 * steps
    per_seed = np.array([r.mse[warmup:].mean(axis=0) for r in runs])
    return per_seed.mean(axis=0), per_seed.std(axis=0, ddof=1) / np.sqrt(seeds)


@pytest.mark.parametrize(
    ("name", "p", "steps", "warmup", "seeds"),
    [("paper-fig1", 0.5, 4500, 2000, 8), ("platoon-16", 0.5, 800, 200, 6)],
)
def test_predicted_steady_mse_under_loss_matches_simulate(load, name, p, steps, warmup, seeds):
    s = load(name)
    d = default_design(s)
    rho, predicted = steady_mse(s, d, p)
    assert rho < 1.0
    mean, se = measured(s, d, p, steps, warmup, seeds)
    z = (mean - predicted.mse) / se
    assert np.all(np.abs(z) <= Z_TOL), f"z = {np.round(z, 2)}, predicted {predicted.mse}, measured {mean}"
    # the loss matters: the no-loss steady state is far outside the same tolerance
    nominal = steady_state(s, d).mse
    assert np.all(np.abs(mean - nominal) / se > 2 * Z_TOL)


def test_prediction_is_the_no_loss_steady_state_at_p0_and_grows_with_p(load):
    for name in ("paper-fig1", "platoon-16"):
        s = load(name)
        d = default_design(s)
        rho0, at0 = steady_mse(s, d, 0.0)
        assert rho0 == pytest.approx(d.spectral_radius**2, abs=1e-8)
        np.testing.assert_allclose(at0.mse, steady_state(s, d).mse, rtol=1e-8)
        _, at3 = steady_mse(s, d, 0.3)
        _, at6 = steady_mse(s, d, 0.6)
        assert np.all(at3.mse > at0.mse * 1.01) and np.all(at6.mse > at3.mse * 1.01)


def test_gmres_fixed_point_equals_the_dense_solve(load, monkeypatch):
    import itsobs_mesh.design.arc_loss as arc_loss

    s = load("paper-fig1")  # its blocks are past DENSE_STATES: GMRES on the operator
    d = default_design(s)
    _, by_gmres = steady_mse(s, d, 0.7)
    monkeypatch.setattr(arc_loss, "DENSE_STATES", 10**6)  # T's whole matrix, solved directly
    _, dense = steady_mse(s, d, 0.7)
    np.testing.assert_allclose(by_gmres.mse, dense.mse, rtol=1e-7)


def test_an_unstable_loss_rate_predicts_no_finite_mse(load):
    s = load("paper-fig1")
    rho, ss = steady_mse(s, default_design(s), 1.0)
    assert rho >= 1.0 and not np.any(np.isfinite(ss.mse))


def test_design_loss_rate_p_prints_each_avs_mse_at_p_next_to_its_no_loss_mse(load, scenario_path, capsys):
    import json

    from itsobs_mesh.cli import main

    s = load("paper-fig1")
    _, at_half = steady_mse(s, default_design(s), 0.5)
    assert main(["design", str(scenario_path("paper-fig1")), "--loss-rate", "0.5", "--json"]) == 0
    loss = json.loads(capsys.readouterr().out)["loss"]
    assert loss["p"] == 0.5 and loss["rho_ms"] < 1.0 and loss["reason"] == ""
    for a, av in enumerate(s.av_ids):
        row = loss["per_av"][av]
        assert row["mse_at_p"] == pytest.approx(at_half.mse[a], rel=1e-9)
        assert row["ratio"] == pytest.approx(row["mse_at_p"] / row["mse_no_loss"])
    assert main(["design", str(scenario_path("paper-fig1")), "--loss-rate", "0.5"]) == 0
    assert "predicted steady MSE per AV" in capsys.readouterr().out
    with pytest.raises(SystemExit) as bad:
        main(["design", str(scenario_path("paper-fig1")), "--loss-rate", "1.5"])
    assert bad.value.code == 2
    assert "a loss probability is in [0, 1], not 1.5" in capsys.readouterr().err
