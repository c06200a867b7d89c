"""How good an estimate is: MSE (docs/design.md §3), steady-state level, divergence, and per-phase summaries.

MSE_i(k) = ‖x̂_{i,k|k} − x_k‖² / (N·m).  A series is *diverged* (its error grows without bound) when its
last tenth averages more than ``DIVERGENCE_FACTOR`` times its calmest tenth; for a bounded, stationary
error that ratio stays near 1 whatever the noise level, while an error with no measurement behind it
(a random walk or worse) passes it within a few hundred steps.

A *phase* (the steps between two faults) is judged by its own trend only, so the verdict does not
depend on how long the run is or on what came before (``is_growing``): it is unbounded when the means
of its ``TREND_WINDOWS`` consecutive windows rise with a one-sided exact Kendall-trend p-value
≤ ``TREND_ALPHA`` *and* its last window averages more than ``GROWTH_FACTOR`` times its first.  For a
stationary error whose window means are exchangeable (windows longer than the error's correlation
time), the false-alarm rate is at most ``TREND_ALPHA`` per phase and AV whatever the factor; the
factor keeps a rise to a new, bounded level after a fault (measured: ≤ 10× on the paper scenarios)
from counting, while an error with no measurement behind it grows past it.  Measured on synthetic
4,000-step phases (tests/unit/test_metrics.py): an error that integrates an unmeasured velocity
random walk — an unobservable HDV's position error under every shipped model — is caught in 99–100 of
100; a bare random walk (linear growth, 19× over ten windows in expectation) in about half: what one
phase can tell on its own.
"""

from __future__ import annotations

import numpy as np

DIVERGENCE_FACTOR = 25.0
TREND_WINDOWS = 10
TREND_ALPHA = 1e-3
GROWTH_FACTOR = 10.0
TRANSIENT_TOL = 0.01  # a transient is over when what is left of it is 1 % of the steady state


def mse(estimate: np.ndarray, truth: np.ndarray) -> float:
    d = np.asarray(estimate) - np.asarray(truth)
    return float(d @ d) / d.size


def hdv_errors(estimate: np.ndarray, truth: np.ndarray, N: int) -> np.ndarray:
    """Per-HDV mean squared error of one AV's estimate (length N)."""
    d = (np.asarray(estimate) - np.asarray(truth)).reshape(N, -1)
    return (d**2).mean(axis=1)


def steady_state(series: np.ndarray) -> float:
    """Time average of the second half of the finite part of a series."""
    s = np.asarray(series, dtype=float)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return float("nan")
    return float(s[s.size // 2 :].mean())


def _windows(s: np.ndarray, parts: int = 10) -> list[np.ndarray]:
    size = max(1, s.size // parts)
    return [s[k : k + size] for k in range(0, s.size - size + 1, size)]


def calm_level(series: np.ndarray) -> float:
    """Mean of the calmest tenth of the (finite) series: the reference for 'bounded'."""
    s = np.asarray(series, dtype=float)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return float("nan")
    return float(min(w.mean() for w in _windows(s)))


def is_diverged(series: np.ndarray) -> bool:
    s = np.asarray(series, dtype=float)
    s = s[np.isfinite(s)]
    if s.size < 20:
        return False
    ref = calm_level(s)
    last = float(s[-max(1, s.size // 10) :].mean())
    return last > DIVERGENCE_FACTOR * max(ref, 1e-300)


def _mahonian_tail(n: int) -> np.ndarray:
    """P(D ≤ d) for the number of inversions D of a uniformly random permutation of n (Mahonian numbers)."""
    counts = np.ones(1)
    for k in range(2, n + 1):
        nxt = np.zeros(counts.size + k - 1)
        for shift in range(k):
            nxt[shift : shift + counts.size] += counts
        counts = nxt
    return np.cumsum(counts) / counts.sum()


_TAIL = _mahonian_tail(TREND_WINDOWS)


def trend_p_value(values: np.ndarray) -> float:
    """One-sided exact Kendall-trend p-value that ``values`` (length TREND_WINDOWS) rise with their index:
    P(a random order has at most as many decreasing pairs).  Ties count as half a decreasing pair."""
    v = np.asarray(values, dtype=float)
    if v.size != TREND_WINDOWS:
        raise ValueError(f"expected {TREND_WINDOWS} values, got {v.size}")
    d = v[None, :] - v[:, None]  # d[a, b] = v[b] − v[a]
    upper = np.triu(np.ones_like(d, dtype=bool), 1)
    inversions = float(np.sum((d < 0) & upper) + 0.5 * np.sum((d == 0) & upper))
    return float(_TAIL[int(np.floor(inversions))])


def window_means(series: np.ndarray, parts: int = TREND_WINDOWS) -> np.ndarray:
    """Means of ``parts`` consecutive, equal windows of the finite part of a series (the tail that does
    not fill a window is left out)."""
    s = np.asarray(series, dtype=float)
    s = s[np.isfinite(s)]
    size = s.size // parts
    if size == 0:
        return np.zeros(0)
    return s[: size * parts].reshape(parts, size).mean(axis=1)


def is_growing(series: np.ndarray) -> bool:
    """Whether a phase's error grows (module docstring): a significant upward trend of its window means
    and a last window more than GROWTH_FACTOR times its first.  Too short a phase (fewer than two
    steps per window) is not judged growing."""
    w = window_means(series)
    if w.size < TREND_WINDOWS or np.asarray(series).size < 2 * TREND_WINDOWS:
        return False
    if not np.all(np.isfinite(w)):
        return True  # the error overflowed
    return trend_p_value(w) <= TREND_ALPHA and w[-1] > GROWTH_FACTOR * max(w[0], 1e-300)


def transient_steps(rho: float, start_ms: float, steady_ms: float, tol: float = TRANSIENT_TOL) -> float:
    """Steps until an error of mean square ``start_ms`` decaying as ρ^k has fallen to ``tol`` × ``steady_ms``
    (the transient the design predicts from the closed-loop spectral radius); inf if ρ ≥ 1 or there is
    no finite steady state, 0 if it starts there already."""
    if not (rho < 1.0 and np.isfinite(steady_ms) and steady_ms > 0):
        return float("inf")
    if rho <= 0.0 or start_ms <= tol * steady_ms:
        return 0.0
    return float(np.ceil(np.log(tol * steady_ms / start_ms) / (2.0 * np.log(rho))))


def phases(mse_series: np.ndarray, av_ids, boundaries: list[tuple[int, list[str]]], steps: int) -> list[dict]:
    """Split a run (mse_series: (steps+1, n), row k = step k) at fault steps.

    ``boundaries`` are (step, [event descriptions]) in step order; the first phase starts at step 1.
    Each phase reports per AV the mean and max MSE and whether it stayed bounded (``is_growing`` on the
    phase's own steps: the verdict depends neither on the run's length nor on the other phases).
    """
    cuts = sorted({b for b, _ in boundaries if 1 <= b <= steps})
    events = {}
    for b, ev in boundaries:
        events.setdefault(b, []).extend(ev)
    starts = [1] + [c for c in cuts if c > 1]
    out = []
    for idx, start in enumerate(starts):
        end = starts[idx + 1] - 1 if idx + 1 < len(starts) else steps
        per_av = {}
        for a, av in enumerate(av_ids):
            seg = mse_series[start : end + 1, a]
            seg = seg[np.isfinite(seg)]
            if seg.size == 0:
                per_av[av] = {"mse_mean": None, "mse_max": None, "bounded": None}
                continue
            per_av[av] = {
                "mse_mean": float(seg.mean()),
                "mse_max": float(seg.max()),
                "bounded": not is_growing(seg),
            }
        out.append({"start_step": start, "end_step": end, "events": events.get(start, []), "per_av": per_av})
    return out


def last_phase_unbounded(phase_list: list[dict]) -> list[str]:
    """The AVs whose error the last phase of a run (``phases``) judges unbounded: what "diverged" means."""
    if not phase_list:
        return []
    return [av for av, v in phase_list[-1]["per_av"].items() if v.get("bounded") is False]


_SILENCING = frozenset({"kill", "pause", "av-lost"})  # the AV takes no step from then on
_WAKING = frozenset({"restart", "resume", "av-back"})


def diverged_before_end(phase_list: list[dict], alarms: list[dict], av_events) -> list[dict]:
    """The divergences the end-of-run verdict does not see: a phase before the last in which an AV's error
    was judged unbounded (``is_growing``) although it took every step of the phase and no observability
    alarm named it then (a blind AV's growing error is the alarm's story).  ``alarms``: ``Alarm.to_json``
    rows; ``av_events``: (step, kind, av) of the AV faults (kill, pause, resume, restart; the runtime's
    av-lost and av-back).  Rows {av, start_step, end_step}, in phase then AV order."""
    events = sorted((int(k), kind, av) for k, kind, av in av_events if kind in _SILENCING | _WAKING)
    out = []
    for ph in phase_list[:-1]:
        start, end = ph["start_step"], ph["end_step"]
        silent: set[str] = set()
        for k, kind, av in events:  # silent at the phase's start, or silenced during it
            if k > end:
                break
            if kind in _SILENCING:
                silent.add(av)
            elif k <= start:
                silent.discard(av)
        blind = {
            av
            for a in alarms
            if a["step"] <= end and (a.get("cleared_step") is None or a["cleared_step"] > start)
            for av in a["avs"]
        }
        for av, v in ph["per_av"].items():
            if v.get("bounded") is False and av not in silent and av not in blind:
                out.append({"av": av, "start_step": start, "end_step": end})
    return out


def diverged_text(diverged: list[str], phase_list: list[dict], earlier: list[dict], code: int) -> str:
    """The DIVERGED line of simulate and run: the AVs whose error grows at the end and the phases judged
    unbounded, then the earlier divergences (``diverged_before_end``) the run recovered from."""
    parts = []
    if diverged:
        where = [
            f"{ph['start_step']}–{ph['end_step']}"
            for ph in phase_list
            if any(v.get("bounded") is False for v in ph.get("per_av", {}).values())
        ]
        parts.append(f"{', '.join(diverged)}; unbounded in phase(s) {', '.join(where) or 'none judged'}")
    if earlier:
        rows = ", ".join(f"{r['av']} in {r['start_step']}–{r['end_step']}" for r in earlier)
        parts.append(f"diverged in an earlier phase (bounded again later): {rows}")
    return f"DIVERGED: {'; '.join(parts)} (exit {code})"
