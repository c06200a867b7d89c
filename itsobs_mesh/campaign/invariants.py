"""The invariants every campaign run is checked against; each is a named check whose failures say where.

``tracked-stays-bounded``
    An AV that the analysis says can track an HDV in a phase keeps a bounded error for it: over the
    phase, the mean of its per-HDV error in the last quarter is at most ``divergence_factor`` times the
    mean of the second quarter (and finite). A random walk's error grows linearly, so a blind AV fails
    this within a few hundred steps; a stationary error passes with a ratio near 1.
``blind-is-alarmed``
    An AV that the analysis says cannot track an HDV in a phase is named by an alarm for that HDV raised
    within ``alarm_latency`` steps of the phase's start, and the alarm is cleared within
    ``alarm_latency`` steps of the first later phase where the AV can track it again.
``mse-matches-design``
    In a phase whose topology the design certifies, with no loss or delay and at least
    ``min_settled_steps`` steps after the transient the design predicts (from the phase's starting error,
    decaying at its spectral radius, to 1 % of the steady state: ``runs.phase_transient``), each live
    AV's measured MSE averaged over the settled part lies within
    [1/f, f] × the design's closed-form prediction, f = ``design_factor``.
``runtime-equals-simulate`` / ``recording-complete`` (runtime engine only)
    The distributed run's estimates equal ``simulate`` of the same scenario, schedule and seed to
    1e-9, and its recording holds every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from itsobs_mesh.campaign.runs import Phase, RunSpec, phase_transient, settled_window
from itsobs_mesh.campaign.spec import InvariantSettings

CHECKS = (
    "tracked-stays-bounded",
    "blind-is-alarmed",
    "mse-matches-design",
    "runtime-equals-simulate",
    "recording-complete",
)


@dataclass(frozen=True)
class Violation:
    """One failed check of one run."""

    run: str
    seed: int
    check: str
    detail: str
    schedule: str

    def to_json(self) -> dict:
        return {
            "run": self.run,
            "seed": self.seed,
            "check": self.check,
            "detail": self.detail,
            "schedule": self.schedule,
        }


def schedule_text(spec: RunSpec) -> str:
    """A run's fault schedule as a violation quotes it."""
    return "; ".join(f"{f.at}: {f.describe()}" for f in spec.faults) or "(none)"


def check_run(
    scenario,
    spec: RunSpec,
    phases: list[Phase],
    verdicts: list[dict],
    hdv_error: np.ndarray,
    mse: np.ndarray,
    alarms: list[dict],
    settings: InvariantSettings,
) -> list[Violation]:
    """All in-process invariants of one run; ``verdicts[p]`` is TopologyVerdicts.of(phase p's network)."""
    av_ids, hdv_ids = scenario.av_ids, scenario.hdv_ids
    out: list[Violation] = []
    sched = schedule_text(spec)

    def fail(check: str, detail: str) -> None:
        out.append(Violation(spec.run, spec.seed, check, detail, sched))

    for p, (ph, v) in enumerate(zip(phases, verdicts)):
        growth = _unbounded_all(hdv_error[ph.start : ph.end + 1], settings.divergence_factor)
        for a, av in enumerate(av_ids):
            if av not in v["alive"]:
                continue
            for h, hdv in enumerate(hdv_ids):
                blind = av in v["lost"].get(hdv, set())
                if blind:
                    if not _alarmed(alarms, hdv, av, ph.start, settings.alarm_latency):
                        fail("blind-is-alarmed", f"{av} cannot track {hdv} from step {ph.start} but no alarm names it")
                    back = _recovery(phases, verdicts, p, av, hdv)
                    if back is not None and not _cleared(alarms, hdv, av, ph.start, back, settings.alarm_latency):
                        fail("blind-is-alarmed", f"{av} tracks {hdv} again at step {back} but its alarm is not cleared")
                    continue
                problem = growth.get((a, h))
                if problem:
                    fail("tracked-stays-bounded", f"{av}/{hdv} in steps {ph.start}–{ph.end} ({ph.kind}): {problem}")
        if v["certified"] and not ph.degraded:
            win = settled_window(ph, phase_transient(scenario, ph, v, mse), settings.min_settled_steps)
            if win is None:
                continue
            lo, hi = win
            for a, av in enumerate(av_ids):
                if av not in v["alive"] or any(av in s for s in v["lost"].values()):
                    continue
                measured = float(np.nanmean(mse[lo : hi + 1, a]))
                predicted = float(np.nanmean(v["predicted"][a]))
                f = settings.design_factor
                if not (predicted / f <= measured <= predicted * f):
                    fail(
                        "mse-matches-design",
                        f"{av} in steps {lo}–{hi} ({ph.kind}): MSE {measured:.4g} vs predicted {predicted:.4g} "
                        f"(ratio {measured / predicted:.3g}, allowed [1/{f:g}, {f:g}])",
                    )
    return out


def _unbounded_all(seg: np.ndarray, factor: float) -> dict[tuple[int, int], str]:
    """``_unbounded`` of every (AV, HDV) column of a (T, n, N) phase, by (a, h), only those with a problem:
    the columns without a NaN screened at once (and judged one by one where near the line), the others one
    by one."""
    out: dict[tuple[int, int], str] = {}
    finite = np.isfinite(seg).all(axis=0)
    T = seg.shape[0]
    if T >= 40 and finite.any():
        q = T // 4
        second, last = seg[q : 2 * q].mean(axis=0), seg[T - q :].mean(axis=0)
        near = last > (1 - 1e-9) * factor * np.maximum(second, 1e-12)  # a margin for rounding: then exactly
        for a, h in np.argwhere(finite & near):
            out[(int(a), int(h))] = _unbounded(seg[:, a, h], factor)
    for a, h in np.argwhere(~finite):
        problem = _unbounded(seg[:, a, h], factor)
        if problem:
            out[(int(a), int(h))] = problem
    return {k: v for k, v in out.items() if v}


def _unbounded(seg: np.ndarray, factor: float) -> str | None:
    s = seg[np.isfinite(seg)]
    if seg.size and not np.isfinite(seg).all() and s.size < seg.size:
        return "error is not finite"
    if s.size < 40:
        return None
    q = s.size // 4
    second, last = float(s[q : 2 * q].mean()), float(s[-q:].mean())
    if last > factor * max(second, 1e-12):
        return f"error grows: last quarter {last:.4g} > {factor:g} × second quarter {second:.4g}"
    return None


def _alarmed(alarms: list[dict], hdv: str, av: str, step: int, latency: int) -> bool:
    return any(
        a["hdv"] == hdv
        and av in a["avs"]
        and step <= a["step"] <= step + latency
        or a["hdv"] == hdv
        and av in a["avs"]
        and a["step"] <= step
        and (a["cleared_step"] or 1 << 62) > step
        for a in alarms
    )


def _cleared(alarms: list[dict], hdv: str, av: str, raised_by: int, back: int, latency: int) -> bool:
    for a in alarms:
        if a["hdv"] == hdv and av in a["avs"] and a["step"] <= raised_by + latency:
            c = a["cleared_step"]
            if c is not None and c <= back + latency:
                return True
    return False


def _recovery(phases: list[Phase], verdicts: list[dict], p: int, av: str, hdv: str) -> int | None:
    for q in range(p + 1, len(phases)):
        v = verdicts[q]
        if av in v["alive"] and av not in v["lost"].get(hdv, set()):
            return phases[q].start
    return None


def runtime_mismatch(runtime: np.ndarray, reference: np.ndarray, av_ids, tolerance: float = 1e-9) -> str | None:
    """``runtime-equals-simulate``: None if the (steps+1, n, Nm) estimates agree to ``tolerance``, else where not."""
    fin_r, fin_s = np.isfinite(runtime), np.isfinite(reference)
    if runtime.shape != reference.shape:
        return f"shapes differ: {runtime.shape} vs {reference.shape}"
    if not np.array_equal(fin_r, fin_s):
        k, a, _ = np.argwhere(fin_r != fin_s)[0]
        return f"an estimate exists in one run and not the other (step {k}, AV {av_ids[a]})"
    diff = np.where(fin_r, np.abs(runtime - reference), 0.0)
    if diff.size and diff.max() > tolerance:
        k, a, _ = np.unravel_index(diff.argmax(), diff.shape)
        return f"max |runtime − simulate| = {diff.max():.3g} (step {k}, AV {av_ids[a]})"
    return None


def recording_gaps(recorded: np.ndarray, reference_mse: np.ndarray, av_ids) -> str | None:
    """``recording-complete``: None if the recording's (steps, n) MSE matrix has a value wherever the reference
    run has one (steps 1…), else how many AV-steps are missing and the first."""
    expected = np.isfinite(reference_mse)
    have = np.zeros_like(expected)
    rows = min(recorded.shape[0], expected.shape[0])
    have[:rows] = np.isfinite(recorded[:rows])
    missing = expected[1:] & ~have[1:]
    if missing.any():
        k, a = np.argwhere(missing)[0]
        return f"{int(missing.sum())} AV-steps missing (first: step {k + 1}, AV {av_ids[a]})"
    return None
