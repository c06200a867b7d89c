"""The in-process run of a traffic scenario: SUMO truth, radio, range sensing, every AV's CI-diffusion
step, the over-time analysis, and the score (coverage, RMSE) — optionally with the baselines.

``simulate_traffic(scenario)`` is what ``simulate`` dispatches to for ``[traffic] kind = "sumo"``.
Scored: every (AV, HDV, step) with the AV alive on the road and the HDV on the road, except an AV's last
step before a kill, pause or restart (docs/design.md §9: that posterior would travel with the AV's next
message, which a distributed run's killed, paused or restarted process never sends).  A restarted AV
starts again from the initial belief (a new process has lost its memory), as a distributed run's does;
its message of the restart step carries that belief.  An AV that holds
no estimate of a scored HDV counts as a miss in coverage and is left out of the RMSE
(``estimated_fraction`` says how often that happened).  Baselines, each scored on the same
(AV, HDV, step) set: ``central`` (one Kalman filter with every reading of the step), ``local``
(each AV's Kalman filter on its own readings, no V2V), ``paper`` (the fixed-gain observer with
renormalised weights, fixed_gain_switching.py; with the spectral radius of each frozen topology met).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from itsobs_mesh.estimation.ci_diffusion import Belief, FilterModel, ci_diffusion_step
from itsobs_mesh.estimation.fixed_gain_switching import FixedGain, fixed_gain_step, frozen_spectral_radius
from itsobs_mesh.scenario import Scenario, ScenarioError
from itsobs_mesh.traffic.world import TrafficWorld

METHODS = ("ci", "central", "local", "paper")
MAX_FROZEN_TOPOLOGIES = 400  # the paper baseline's spectral radii: at most this many distinct ones


@dataclass
class Score:
    """Position errors of one method: err[k, i, h] (NaN: not scored; inf: no estimate)."""

    err: np.ndarray = field(repr=False)
    nees_sum: float = 0.0
    nees_count: int = 0

    def summary(self, trackable: np.ndarray, av_ids, hdv_ids) -> dict:
        err = self.err
        scored = np.isfinite(err) | np.isinf(err)

        def block(mask: np.ndarray) -> dict:
            e = err[mask]
            finite = e[np.isfinite(e)]
            return {
                "coverage": {"1m": _frac(e < 1.0), "0.5m": _frac(e < 0.5)},
                "rmse_position": float(np.sqrt(np.mean(finite**2))) if finite.size else None,
                "estimated_fraction": _frac(np.isfinite(e)),
            }

        every = block(scored)
        track = block(scored & trackable)
        out = {
            "coverage": every["coverage"],
            "coverage_trackable": track["coverage"],
            "trackable_fraction": _frac(trackable[scored]),
            "rmse_position": every["rmse_position"],
            "rmse_position_trackable": track["rmse_position"],
            "estimated_fraction": every["estimated_fraction"],
            "per_av": {a: block(scored & _axis(err, 1, i)) for i, a in enumerate(av_ids)},
            "per_hdv": {h: block(scored & _axis(err, 2, j)) for j, h in enumerate(hdv_ids)},
        }
        if self.nees_count:
            out["nees"] = self.nees_sum / self.nees_count
        return out


def _axis(err: np.ndarray, axis: int, index: int) -> np.ndarray:
    mask = np.zeros(err.shape, dtype=bool)
    sl = [slice(None)] * 3
    sl[axis] = index
    mask[tuple(sl)] = True
    return mask


def _frac(mask: np.ndarray) -> float | None:
    return float(np.mean(mask)) if mask.size else None


@dataclass(frozen=True)
class TrafficFrame:
    """What one step of a traffic run looked like, for a recording (``simulate --record``).

    ``vehicles``: every vehicle on the road (tracked and background) as (SUMO id, x, y, length,
    width); ``beliefs``: AV index -> its CI belief after the step; ``kappa``: (κ-link, κ-node) of the
    links that exist.
    """

    k: int
    snap: object = field(repr=False)  # traffic.sumo.TrafficStep
    vehicles: tuple = field(repr=False)
    delivered: frozenset = field(repr=False)
    reads: np.ndarray = field(repr=False)  # (n, N) bool
    active: frozenset = field(repr=False)
    beliefs: dict = field(repr=False)
    trackable: np.ndarray = field(repr=False)  # (n, N) bool
    err: np.ndarray = field(repr=False)  # (n, N) position error, NaN not scored, inf no estimate
    kappa: tuple[int, int] = (0, 0)
    events: tuple[str, ...] = ()


@dataclass(frozen=True)
class TrafficResult:
    scenario: Scenario
    steps: int
    seed: int
    trackable: np.ndarray = field(repr=False)  # (steps+1, n, N)
    scores: dict = field(repr=False)  # method -> Score
    events: tuple[tuple[int, str], ...] = ()
    alarms: tuple = ()
    trackability: dict = field(default_factory=dict)
    redundancy: dict = field(default_factory=dict)
    frozen: dict = field(default_factory=dict)

    def summary(self) -> dict:
        av_ids, hdv_ids = self.scenario.av_ids, self.scenario.hdv_ids
        main = self.scores["ci"].summary(self.trackable, av_ids, hdv_ids)
        out = {
            "scenario": self.scenario.name,
            "traffic": "sumo",
            "steps": self.steps,
            "seed": self.seed,
            "observer": "ci-diffusion",
            **main,
            "trackability": self.trackability,
            "redundancy": self.redundancy,
            "events": [{"step": k, "event": e} for k, e in self.events],
            "alarms": [a.to_json() for a in self.alarms],
        }
        base = {m: s for m, s in self.scores.items() if m != "ci"}
        if base:
            out["baselines"] = {m: s.summary(self.trackable, av_ids, hdv_ids) for m, s in base.items()}
            if "paper" in out["baselines"]:
                out["baselines"]["paper"]["frozen_topologies"] = self.frozen
        return out


def simulate_traffic(
    scenario: Scenario,
    steps: int | None = None,
    seed: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    baselines: bool = False,
    on_step: Callable[[TrafficFrame], None] | None = None,
) -> TrafficResult:
    """Run a ``[traffic] kind = "sumo"`` scenario in-process; see the module docstring.

    ``on_step`` (a recording) is called after every step with its :class:`TrafficFrame`.
    """
    steps = scenario.steps if steps is None else steps
    seed = scenario.seed if seed is None else seed
    av_ids, hdv_ids = scenario.av_ids, scenario.hdv_ids
    n, N = len(av_ids), len(hdv_ids)
    model = scenario.motion_model()
    methods = METHODS if baselines else ("ci",)
    scores = {m: Score(np.full((steps + 1, n, N), np.nan)) for m in methods}
    trackable_out = np.zeros((steps + 1, n, N), dtype=bool)
    rho_cache: dict = {}
    rho_met = 0

    with TrafficWorld(scenario, seed) as world:
        plan, sig, pos_idx = world.plan, world.sigma, world.pos_idx
        try:
            fm = FilterModel.from_model(model, scenario.model.input.variance, plan.indices)
        except ValueError as exc:
            raise ScenarioError(scenario.source, "model.kind", str(exc)) from None
        ci = {i: Belief.initial(fm, N) for i in range(n)}
        local = {i: Belief.initial(fm, N) for i in range(n)} if baselines else {}
        central = Belief.initial(fm, N)
        gain = FixedGain.design(model.A, fm.Q, plan.indices, float(np.nanmin(plan.sigma))) if baselines else None
        paper = {i: (np.full((N, model.m), np.nan), np.zeros(N, dtype=bool)) for i in range(n)} if baselines else {}
        for k in range(1, steps + 1):
            w = world.step()
            for i in _restarted(world.schedule.get(k, ()), av_ids):
                ci[i] = Belief.initial(fm, N)  # a new process: it has lost its memory
                if baselines:
                    local[i] = Belief.initial(fm, N)
                    paper[i] = (np.full((N, model.m), np.nan), np.zeros(N, dtype=bool))
            snap, active, active_mask, reads, Y, senders = (
                w.snap,
                w.active,
                w.active_mask,
                w.reads,
                w.readings,
                w.senders,
            )
            trackable_out[k] = w.trackable
            new = {}
            for i in range(n):
                if not active_mask[i]:
                    continue
                new[i] = ci_diffusion_step(
                    fm, ci[i], [ci[j] for j in senders[i]], Y[[i, *senders[i]]], sig[[i, *senders[i]]]
                )
            ci.update(new)
            if baselines:
                rows = list(np.flatnonzero(active_mask))
                central = ci_diffusion_step(fm, central, [], Y[rows], sig[rows])
                nl, npp = {}, {}
                for i in rows:
                    nl[i] = ci_diffusion_step(fm, local[i], [], Y[[i]], sig[[i]])
                    js = senders[i]
                    npp[i] = fixed_gain_step(gain, paper[i], [paper[j] for j in js], Y[[i, *js]])
                local.update(nl)
                paper.update(npp)
                actives = tuple(a for a in av_ids if a in active)
                for h in range(N):
                    if not snap.hdv_present[h]:
                        continue
                    readers = frozenset(av_ids[i] for i in np.flatnonzero(reads[:, h]))
                    key = (w.live_existing, readers, actives)
                    if key not in rho_cache and len(rho_cache) < MAX_FROZEN_TOPOLOGIES:
                        rho_cache[key] = frozen_spectral_radius(gain, actives, w.live_existing, readers)
                    rho_met += key in rho_cache
            # score
            scored = active_mask[:, None] & snap.hdv_present[None, :]
            scored[_silenced(world.schedule.get(k + 1, ()), av_ids)] = False  # its posterior never leaves it
            truth = snap.hdv_truth
            _score(scores["ci"], k, scored, {i: ci[i] for i in range(n)}, truth, pos_idx)
            if baselines:
                _score(scores["central"], k, scored, {i: central for i in range(n)}, truth, pos_idx)
                _score(scores["local"], k, scored, local, truth, pos_idx)
                est = {i: paper[i][0] for i in range(n)}
                _score_means(scores["paper"], k, scored, est, truth, pos_idx)
            if on_step is not None:
                on_step(
                    TrafficFrame(
                        k,
                        snap,
                        world.src.vehicles(),
                        w.delivered,
                        reads,
                        active,
                        dict(ci),
                        w.trackable,
                        scores["ci"].err[k].copy(),
                        w.kappa,
                        w.events,
                    )
                )
            if progress is not None:
                progress(k, steps)
        track, red, events = world.track, world.red, world.events
    frozen = {}
    if baselines and rho_cache:
        rhos = np.array(list(rho_cache.values()))
        frozen = {
            "distinct_met": len(rho_cache),
            "capped_at": MAX_FROZEN_TOPOLOGIES,
            "spectral_radius_min": float(rhos.min()),
            "spectral_radius_median": float(np.median(rhos)),
            "spectral_radius_max": float(rhos.max()),
            "fraction_unstable": float(np.mean(rhos >= 1.0 - 1e-12)),
        }
    return TrafficResult(
        scenario,
        steps,
        seed,
        trackable_out,
        scores,
        tuple(events),
        tuple(track.alarms),
        track.summary(scenario.dt),
        red.summary(),
        frozen,
    )


def _restarted(faults, av_ids) -> list[int]:
    """The AVs a fault of this step restarts."""
    return [av_ids.index(f.av) for f in faults if f.kind == "restart" and f.av in av_ids]


def _silenced(faults, av_ids) -> list[int]:
    """The AVs whose process a fault of the next step kills, stops or replaces: their posterior of this step
    is not scored (see the module docstring)."""
    return [av_ids.index(f.av) for f in faults if f.kind in ("kill", "pause", "restart") and f.av in av_ids]


def _score(score: Score, k: int, scored: np.ndarray, beliefs: dict, truth: np.ndarray, pos_idx: list) -> None:
    for i, b in beliefs.items():
        row = scored[i]
        if not row.any():
            continue
        d = b.mean[:, pos_idx] - truth[:, pos_idx]
        e = np.sqrt((d**2).sum(axis=1))
        e = np.where(b.known, e, np.inf)
        score.err[k, i] = np.where(row, e, np.nan)
        ok = row & b.known
        if ok.any():
            full = b.mean[ok] - truth[ok]
            nees = np.einsum("ha,hab,hb->h", full, b.info[ok], full) / full.shape[1]
            score.nees_sum += float(nees.sum())
            score.nees_count += int(ok.sum())


def _score_means(score: Score, k: int, scored: np.ndarray, means: dict, truth: np.ndarray, pos_idx: list) -> None:
    for i, x in means.items():
        row = scored[i]
        if not row.any():
            continue
        d = x[:, pos_idx] - truth[:, pos_idx]
        e = np.sqrt((d**2).sum(axis=1))
        e = np.where(np.isfinite(e), e, np.inf)
        score.err[k, i] = np.where(row, e, np.nan)


def report_lines(summary: dict) -> list[str]:
    """The human-readable report of a traffic run's summary (what `simulate` prints without --json)."""

    def pct(x) -> str:
        return "—" if x is None else f"{100 * x:5.1f} %"

    def metres(x) -> str:
        return "—" if x is None else f"{x:.3f} m"

    red = summary["redundancy"]
    lines = [
        f"Simulated {summary['scenario']} (SUMO): {summary['steps']} steps, seed {summary['seed']}, "
        f"observer {summary['observer']}",
        f"  trackable {pct(summary['trackable_fraction'])} of scored AV×HDV×steps; "
        f"2-link-connected {pct(red['fraction_2_link_connected'])}, "
        f"2-node-connected {pct(red['fraction_2_node_connected'])} of steps",
        f"  {'method':10s} {'<1 m':>8s} {'<0.5 m':>8s} {'<1 m trk':>9s} {'<0.5 m trk':>10s} {'RMSE':>10s} "
        f"{'RMSE trk':>10s}",
    ]
    rows = [("ci", summary)] + list(summary.get("baselines", {}).items())
    for name, s in rows:
        lines.append(
            f"  {name:10s} {pct(s['coverage']['1m']):>8s} {pct(s['coverage']['0.5m']):>8s} "
            f"{pct(s['coverage_trackable']['1m']):>9s} {pct(s['coverage_trackable']['0.5m']):>10s} "
            f"{metres(s['rmse_position']):>10s} {metres(s['rmse_position_trackable']):>10s}"
        )
    lines.append(f"  {len(summary['alarms'])} blind alarms, {len(summary['events'])} events")
    return lines
