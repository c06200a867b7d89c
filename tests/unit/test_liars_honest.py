"""The evidence the liar detector (``--isolate``) never names an honest AV — on the paper scenarios and
platoon-16 and highway-32 (the moving-traffic ones run the CI filter, which has no detector), several seeds,
their scheduled faults (moved into the initial transient, which is judged too), and the fault schedules
a campaign generates (kill, pause/resume, restart, link-down/up, loss bursts, delay, partitions)."""

from __future__ import annotations

import dataclasses

import pytest

from itsobs_mesh.campaign.runs import with_faults
from itsobs_mesh.campaign.schedules import GENERATED_KINDS, GeneratorSpec, generate_schedule
from itsobs_mesh.design import default_design
from itsobs_mesh.sim.simulate import simulate

SEEDS = (1, 2, 3)


def _early(s, first: int, gap: int):
    """The scenario's faults from step ``first`` on, ``gap`` steps apart, in their order."""
    faults = tuple(dataclasses.replace(f, at=first + gap * n) for n, f in enumerate(s.faults))
    return dataclasses.replace(s, faults=faults)


def _verdicts(r) -> tuple:
    return r.isolations + r.suspicions


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-fig1", "paper-fig4-link-bc", "paper-fig5-av-b", "cd-failure"])
def test_no_honest_av_is_named_on_the_paper_scenarios_through_their_faults(load, name):
    s = load(name)
    d = default_design(s)
    s = _early(s, 300, 600)  # inside fig1's ~3,800-step initial transient: both transients are judged
    for seed in SEEDS:
        r = simulate(s, design=d, steps=1500, seed=seed, isolate=True)
        assert _verdicts(r) == (), (name, seed, _verdicts(r)[:4])
        assert max(r.liar_peak.values()) < 1.0


def _chaos(s, seed: int, start: int, rate: float, duration: float):
    spec = GeneratorSpec(
        seed=7,
        kinds=GENERATED_KINDS,
        rates=tuple((k, rate) for k in GENERATED_KINDS),
        mean_durations=tuple((k, duration) for k in GENERATED_KINDS),
        max_concurrent=2,
        only="tolerated",
        start=start,
    )
    return with_faults(s, generate_schedule(spec, s, seed))


@pytest.mark.slow
def test_no_honest_av_is_named_on_platoon_16_under_generated_chaos(load):
    s = load("platoon-16")
    d = default_design(s)
    r = simulate(s, design=d, steps=600, seed=1, isolate=True)  # its own schedule (none): the zero prior's transient
    assert _verdicts(r) == ()
    kinds = set()
    for seed in SEEDS:
        faulted = _chaos(s, seed, start=20, rate=0.006, duration=100)
        kinds |= {f.kind for f in faulted.faults}
        r = simulate(faulted, design=d, steps=800, seed=seed, isolate=True)
        assert _verdicts(r) == (), (seed, _verdicts(r)[:4])
    assert {"kill", "pause", "resume", "restart", "link-down", "loss", "delay"} <= kinds


@pytest.mark.slow
def test_no_honest_av_is_named_on_highway_32_under_generated_chaos(load):
    s = load("highway-32")
    d = default_design(s)
    faulted = _chaos(s, 1, start=10, rate=0.003, duration=60)
    assert len([f for f in faulted.faults if f.at <= 250]) >= 3
    r = simulate(faulted, design=d, steps=250, seed=1, isolate=True)
    assert _verdicts(r) == (), _verdicts(r)[:4]
