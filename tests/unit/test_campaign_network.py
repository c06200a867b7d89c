"""The batched engine's whole-network path (campaign/network_plan.py) and the vectorised evaluation of a run."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import itsobs_mesh.campaign.network_plan as network_plan
from itsobs_mesh.campaign.batch import simulate_batch
from itsobs_mesh.campaign.execute import _finite_means
from itsobs_mesh.campaign.invariants import _unbounded, _unbounded_all
from itsobs_mesh.campaign.runs import downsample, with_faults
from itsobs_mesh.design import default_design
from itsobs_mesh.scenario import FaultSpec
from itsobs_mesh.sim.simulate import simulate


def _spy(monkeypatch, name: str) -> list[int]:
    calls = [0]
    original = getattr(network_plan.NetworkPlan, name)

    def counted(*args, **kw):
        calls[0] += 1
        return original(*args, **kw)

    monkeypatch.setattr(network_plan.NetworkPlan, name, counted)
    return calls


@pytest.mark.parametrize("name", ["paper-fig1", "platoon-16"])
def test_runs_sharing_a_configuration_step_as_one_network_and_equal_simulate(load, monkeypatch, name):
    """Ten runs: every step goes through network plans (nominal, then the paused network, then resumed),
    the gate drops blocks after the resume (the paused AV's stale estimate), and each run still equals
    ``simulate`` of its seed and schedule to 1e-9."""
    steps = 240
    s = with_faults(load(name).with_steps(steps), ())
    design = default_design(s)
    b = s.av_ids[1]
    pause = (FaultSpec(80, "pause", av=b), FaultSpec(160, "resume", av=b))
    seeds = list(range(1, 11))
    scheds = [()] * 2 + [pause] * 8  # 8 runs share the paused configuration: it gets a plan at once
    stepped, dropped = _spy(monkeypatch, "step"), _spy(monkeypatch, "_put_back")
    res = simulate_batch(s, design, seeds, scheds, steps, keep_estimates=True)
    assert stepped[0] >= steps  # every step had a configuration with a network plan
    assert dropped[0] > 0  # the gate fired on the network path
    for r in (0, 2, 9):
        ref = simulate(with_faults(s, scheds[r]), design, steps=steps, seed=seeds[r])
        assert np.array_equal(np.isnan(ref.estimates), np.isnan(res.estimates[r]))
        scale = np.nanmax(np.abs(ref.estimates)) + 1.0
        assert np.nanmax(np.abs(ref.estimates - res.estimates[r])) <= 1e-9 * scale
        assert np.allclose(ref.mse, res.mse[r], rtol=1e-9, atol=1e-12, equal_nan=True)


def test_a_non_finite_estimate_keeps_its_run_off_the_network_path(load):
    """A zero weight times a non-finite estimate is NaN, not zero: a run holding one is stepped per AV, so
    an AV that does not hear the broken one stays finite, as in ``simulate``."""
    from itsobs_mesh.campaign.batch import _Batch

    s = with_faults(load("paper-fig1").with_steps(20), ())
    design = default_design(s)
    batch = _Batch(s, design, list(range(1, 11)), [()] * 10, 20, True, False)
    for k in range(1, 6):
        batch.step(k)
    deaf = [i for i in range(len(s.av_ids)) if not batch.params.hears[i, 0]]
    assert deaf  # paper Fig. 1: not every AV hears a
    batch.est[3, 0, 0] = np.inf
    with np.errstate(invalid="ignore"):  # (∞ − ∞ in the broken run's own residuals)
        batch.step(6)
    assert np.isfinite(batch.est[3, deaf]).all()
    assert np.isfinite(batch.est[np.arange(10) != 3]).all()


def test_the_columns_boundedness_screen_equals_the_rule_of_each_column():
    rng = np.random.default_rng(4)
    T, n, N = 400, 3, 4
    seg = rng.random((T, n, N)) + 1.0
    seg[:, 0, 1] *= np.geomspace(1, 1e4, T)  # last quarter ~100× the second: past the factor
    seg[:, 1, 2] = np.geomspace(1, 25.0**2, T)  # last quarter ~25× the second: at the line
    seg[100:120, 2, 0] = np.nan  # a gap: judged by the column rule
    seg[:, 2, 3] = np.nan  # never finite
    got = _unbounded_all(seg, 25.0)
    want = {(a, h): _unbounded(seg[:, a, h], 25.0) for a in range(n) for h in range(N)}
    assert got == {k: v for k, v in want.items() if v}
    assert (0, 1) in got and (2, 0) in got
    short = seg[:30]
    assert _unbounded_all(short, 25.0) == {
        (a, h): p for a in range(n) for h in range(N) if (p := _unbounded(short[:, a, h], 25.0))
    }


def test_window_means_and_downsampled_series_equal_nanmean():
    rng = np.random.default_rng(5)
    x = rng.random((1003, 3, 2))
    x[10:900, 1, 0] = np.nan
    x[:, 2, 1] = np.nan
    means = _finite_means(x)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = np.nanmean(x, axis=0)
        for a in range(3):
            for h in range(2):
                if np.isnan(ref[a, h]):
                    assert means[a][h] is None
                else:
                    assert means[a][h] == pytest.approx(ref[a, h], rel=1e-12)
        steps, blocks = downsample(x[:, :, 0], points=40)
        size = int(np.ceil(1003 / 40))
        assert steps.tolist() == list(range(1, 1004, size))
        want = np.array([np.nanmean(x[i : i + size, :, 0], axis=0) for i in range(0, 1003, size)])
    assert np.array_equal(np.isnan(blocks), np.isnan(want))
    assert np.allclose(blocks, want, rtol=1e-12, equal_nan=True)
