"""The neighbour gate: one bad or compromised vehicle cannot silently wreck its neighbours' estimates.

Validation in depth beyond the codec (which only proves a message well formed).  AV i judges each
in-neighbour's estimate by the sensor readings of step k it holds — its own and those its other
neighbours' messages carry: for a source l sensing HDV h, the innovation ν = y_l − C_l A x̂_{j,k-1}
says how well neighbour j's estimate predicts what l measures now.

The yardstick is what the design predicts for that innovation.  With e_j = x̂_{j,k-1} − x_{k-1},
ν = −C_l A e_j + C_l w_k + μ_{l,k}, three independent terms, so in steady state

    S_jlh = C_lh (A_h P_jh A_hᵀ + Q_h) C_lhᵀ + R_lh,

P_jh the design's steady-state error covariance of AV j for HDV h (``ObserverParams.error_cov``).
For a Gaussian ν, P(‖ν‖² > G² tr S) ≤ P(χ²_p > G²) (tr S ≥ λ_max(S)), p the measured components:
with G = ``sigmas`` = 10 and p ≤ 6 that is below 1e-15 per test, so an AV running a few hundred tests
per step has a false-alarm rate far below the 1e-6 per AV-step we state and test
(tests/unit/test_gate.py, every shipped scenario).  Faults and transients change the errors the
design predicts for the nominal network, so the prediction is scaled by how AV i's *own*
innovation actually behaves: s_lh, an exponentially weighted mean of AV i's own ‖ν_h‖² (forgetting
factor ``forget``).  The threshold is

    ‖ν_jlh‖² > G² · max(s_lh · tr S_jlh / tr S_ilh,  tr S_jlh)

(in steady state s_lh ≈ tr S_ilh and both terms are G² tr S_jlh; when AV i's own innovation grows —
a fault, the start of a run — the threshold grows in proportion).  Without a prediction
(``error_cov`` None) the ratio is 1 and tr S is tr R_lh: the threshold is G² · max(s_lh, tr R_lh).
A neighbour whose block violates it for a source other than itself is *flagged* and that block is
not used this step (AV i uses its own estimate in its place: the block's influence is zero, the
neighbour's other blocks still count).  A neighbour cannot move s_lh: it is learnt from AV i's own
estimate.  The prediction is the design's, so a gate that never fires leaves simulate and the
runtime running exactly the observer ``design`` certified.

Why by the sensor and not by the disagreement x̂_j − x̂_i: in this observer the AVs agree so tightly
that a legitimate topology change (the paper's Fig. 4 link loss) makes disagreements jump by more
than 400× their learnt mean square — measured: a disagreement gate at 20σ flagged honest AVs in
Figs. 4 and 5 and made the cd-failure errors of a and b 20× worse.  A sensor judges the estimate,
not the neighbour's mood: after any fault an honest estimate still predicts the measurement.

What it does not do: an AV judges only the HDVs some reading it holds covers (the others pass
ungated; AVs nearer the sensors gate what it passes on), and only the measured components.  A
vehicle that lies in its *measurements* (y and R are its own claim) is not caught.  An AV with no estimate of its own (a restart) takes its neighbours'
estimates ungated.  Simulate and the runtime both call this module, so they agree to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from itsobs_mesh.estimation.observer import Measurement, block_diagonal

GATE_SIGMAS = 10.0  # P(‖ν‖² > 100 tr S) ≤ P(χ²_p > 100) < 1e-15 for p ≤ 6 (module docstring)
GATE_FORGET = 0.02
FALSE_ALARM_RATE = 1e-6  # stated bound per AV-step on honest runs (tested on every shipped scenario)


# The gate's rules as array functions (they broadcast, so the batched campaign engine judges many runs at
# once with the very same rules: campaign/batch.py, campaign/network_plan.py).
def gate_threshold(scale, ratio, pred, sigmas: float = GATE_SIGMAS):
    """G² · max(s_lh · tr S_jlh / tr S_ilh, tr S_jlh): a block is flagged when ‖ν_jlh‖² exceeds it."""
    return sigmas**2 * np.maximum(scale * ratio, pred)


def learn_scale(scale, own2, forget: float = GATE_FORGET):
    """(the scale s_lh a step judges by, the one it leaves) after AV i's own ‖ν_h‖² ``own2``; a scale not
    learnt yet (NaN) starts at ``own2``."""
    s = np.where(np.isnan(scale), own2, scale)
    return s, s + forget * (own2 - s)


def scale_forgotten(calls, last_heard, forget: float = GATE_FORGET):
    """A source last heard ``calls − last_heard`` judgements ago starts afresh: its scale no longer says how
    AV i's estimate does now (memory 1/forget)."""
    return calls - last_heard > 1.0 / forget


@dataclass
class NeighbourGate:
    """The gate state of one AV: its own innovation scale per sensor source and HDV, and the flag counts.

    Parameters
    ----------
    N, m
        HDVs and states per HDV.
    error_cov
        (n, N, m, m): every AV's predicted steady-state error covariance per HDV (the design's,
        ``ObserverParams.error_cov``); None: judge by AV i's own innovation and the sensor noise only.
    process_noise
        (N, m, m): each HDV's per-step process noise Q (needed with ``error_cov``).
    sigmas
        G, the threshold in units of the predicted innovation's RMS.
    forget
        Forgetting factor of AV i's own innovation scale s_lh.
    """

    N: int  # HDVs
    m: int  # states per HDV
    error_cov: np.ndarray | None = field(default=None, repr=False)
    process_noise: np.ndarray | None = field(default=None, repr=False)
    sigmas: float = GATE_SIGMAS
    forget: float = GATE_FORGET
    scale: dict[int, np.ndarray] = field(default_factory=dict)  # source l -> (N,) s_lh of sources no longer heard
    flagged: dict[int, int] = field(default_factory=dict)  # j -> steps with at least one dropped block
    peak: float = 0.0  # the largest ‖ν‖² / threshold seen: how near an honest run came to being gated
    _cache: dict = field(default_factory=dict, repr=False)
    _by_sources: dict = field(default_factory=dict, repr=False)  # _of_sources
    _by_reader: dict = field(default_factory=dict, repr=False)  # _predicted
    _s_key: tuple | None = field(default=None, repr=False)  # the sources whose scales _s_all holds
    _s_all: np.ndarray | None = field(default=None, repr=False)
    _calls: int = field(default=0, repr=False)  # steps judged (the clock of the scales' memory)
    _last_heard: dict = field(default_factory=dict, repr=False)  # source l -> the last step (_calls) it was heard

    @classmethod
    def for_params(cls, params) -> "NeighbourGate":
        """The gate of an AV running ``params`` (an ``ObserverParams``), with the design's prediction."""
        return cls(params.N, params.m, params.error_cov, params.process_noise)

    def filter(
        self, A: np.ndarray, me: int, estimates: Mapping[int, np.ndarray], meas: Mapping[int, Measurement]
    ) -> tuple[dict[int, np.ndarray], list[int]]:
        """``estimates`` (of step k−1, keyed by AV index, ``me``'s own included) with flagged blocks
        replaced by ``me``'s own.  ``A`` (N, m, m): per-HDV transition; ``meas``: the measurements of
        step k ``me`` holds (its own and its neighbours', keyed by sensing AV).  Neighbour j is judged
        by every source but its own.  Returns the estimates and who was flagged."""
        own = estimates.get(me)
        sources = _sources(meas)
        if own is None or not sources:
            return dict(estimates), []
        N, m = self.N, self.m
        js = tuple(sorted(estimates))
        CAT, G, pred, ratio, sensed, judged, me_row = self._stacked(A, me, js, sources)
        X = np.array([estimates[j] for j in js])
        y_all = np.concatenate([q.y for _, q in sources])
        r = X @ CAT
        r -= y_all
        e2 = (r * r) @ G  # (J, S·N): ‖y_l − C_l A x̂_j‖²_h for each source l, HDV h
        own2 = e2[me_row]
        s_all, learnt = learn_scale(self._scales(tuple(l for l, _ in sources)), own2, self.forget)
        with np.errstate(divide="ignore", invalid="ignore"):  # (columns nobody senses are not judged)
            q = e2 / gate_threshold(s_all[None, :], ratio, pred, self.sigmas)  # > 1: outside the gate
        q = np.where(judged, np.nan_to_num(q, nan=0.0), 0.0)
        peak = float(q.max())
        if peak > self.peak:
            self.peak = peak
        wild = q > 1.0
        self._s_all = np.where(sensed, learnt, np.nan)
        out = dict(estimates)
        flagged: list[int] = []
        if not wild.any():  # the common case: nobody is flagged
            return out, flagged
        wild = wild.reshape(len(js), -1, N).any(axis=1)
        for row in np.flatnonzero(wild.any(axis=1)):
            j = js[row]
            xb = out[j].reshape(N, m).copy()
            xb[wild[row]] = own.reshape(N, m)[wild[row]]
            out[j] = xb.reshape(-1)
            flagged.append(j)
            self.flagged[j] = self.flagged.get(j, 0) + 1
        return out, flagged

    def prepare(
        self, A: np.ndarray, me: int, estimates: Mapping[int, np.ndarray], meas: Mapping[int, Measurement]
    ) -> None:
        """Build the cached structure ``filter`` will use for these heard AVs and sensors, without judging
        anyone or touching the scales."""
        sources = _sources(meas)
        if me in estimates and sources:
            self._stacked(A, me, tuple(sorted(estimates)), sources)

    def _scales(self, key: tuple) -> np.ndarray:
        """The scales s_lh of the current sources as one vector (kept as such while the sources stay the
        same; written back per source when they change).  A new source, or one unheard for longer than
        the scale's memory (1/forget steps: a link that was down, whose scale no longer says how AV i's
        estimate does now), is NaN: it starts at AV i's current innovation (``learn_scale``)."""
        self._calls += 1
        if key != self._s_key:
            if self._s_key is not None:
                for l, row in zip(self._s_key, self._s_all.reshape(len(self._s_key), self.N)):
                    self.scale[l] = row
                    self._last_heard[l] = self._calls - 1
            nan = np.full(self.N, np.nan)
            self._s_key = key
            self._s_all = np.concatenate(
                [
                    nan
                    if scale_forgotten(self._calls, self._last_heard.get(l, -np.inf), self.forget)
                    else self.scale[l]
                    for l in key
                ]
            )
        return self._s_all

    def _stacked(self, A: np.ndarray, me: int, js: tuple, sources: list):
        """What only depends on who is heard and on the sensors' matrices, cached: (C_all·A_big)ᵀ (the stacked
        sensors applied to the prediction), the component → (source, HDV) map G (P, S·N), the (J, S·N)
        predicted innovation traces tr S_jlh and their ratios to ``me``'s, "sensed" per (source, HDV), the
        (J, S·N) mask of who may judge whom (not ``me``, not itself), and ``me``'s row.  The world and the
        codec's matrix cache hand the same matrix objects every step."""
        key = (me, js, tuple(l for l, _ in sources))
        hit = self._cache.get(key)
        if _same_sensors(hit, A, sources):
            return hit[2]
        N = self.N
        S = len(sources)
        CAT, G, sensed, noise = self._of_sources(A, sources)
        pred = np.empty((len(js), S * N))
        for t, (_, q) in enumerate(sources):
            pred[:, t * N : (t + 1) * N] = noise[t]
            if self.error_cov is not None:
                for row, j in enumerate(js):
                    pred[row, t * N : (t + 1) * N] += self._predicted(A, j, q.C)
        ls = np.array([l for l, _ in sources])
        jarr = np.array(js)
        judged = np.repeat((jarr[:, None] != ls[None, :]) & (jarr != me)[:, None], N, axis=1) & sensed[None, :]
        me_row = js.index(me)
        safe = np.where(pred[me_row] > 0, pred[me_row], 1.0)
        ratio = np.where(pred[me_row] > 0, pred / safe, 1.0)
        stacked = (CAT, G, pred, ratio, sensed, judged, me_row)
        if len(self._cache) > 64:  # fault states come and go: keep the cache small
            self._cache.clear()
        self._cache[key] = (A, [(q.C, q.R) for _, q in sources], stacked)
        return stacked

    def _of_sources(self, A: np.ndarray, sources: list):
        """What depends on the sensing AVs alone, cached per set of sources: (C_all·A_big)ᵀ, G, "sensed",
        and each source's tr R per HDV (S, N).  Messages missed at random make many heard sets of few
        sources; a heard set not seen lately then costs little (docs/decisions/traffic-runtime.md)."""
        key = tuple(l for l, _ in sources)
        hit = self._by_sources.get(key)
        if _same_sensors(hit, A, sources):
            return hit[2]
        N, m = self.N, self.m
        S = len(sources)
        Cs, Gs = [], []
        noise = np.zeros((S, N))
        for t, (_, q) in enumerate(sources):
            rows = _sensed_rows(q.C, N, m)
            g = np.zeros((q.C.shape[0], S * N))
            g[:, t * N : (t + 1) * N] = rows
            Cs.append(q.C)
            Gs.append(g)
            for h in range(N):
                noise[t, h] = float(np.trace(q.R[np.ix_(rows[:, h], rows[:, h])]))
        G = np.vstack(Gs)
        out = (np.ascontiguousarray((np.vstack(Cs) @ block_diagonal(A)).T), G, G.any(axis=0), noise)
        if len(self._by_sources) > 256:
            self._by_sources.clear()
        self._by_sources[key] = (A, [(q.C, q.R) for _, q in sources], out)
        return out

    def _predicted(self, A: np.ndarray, j: int, C: np.ndarray) -> np.ndarray:
        """(N,): tr(C_h (A_h P_jh A_hᵀ + Q_h) C_hᵀ) per HDV h that C senses (0 elsewhere): what AV j's error
        adds to a reading of C's innovation against j's prediction (the docstring's M), cached per (j, C)."""
        key = (j, id(C))
        hit = self._by_reader.get(key)
        if hit is not None and hit[0] is A and hit[1] is C:
            return hit[2]
        N, m = self.N, self.m
        rows = _sensed_rows(C, N, m)
        out = np.zeros(N)
        for h in range(N):
            if rows[:, h].any():
                C_h = C[rows[:, h]][:, h * m : (h + 1) * m]
                A_h = A[h]
                M = A_h @ self.error_cov[j, h] @ A_h.T + self.process_noise[h]  # covariance of C_h's argument
                out[h] = float(np.trace(C_h @ M @ C_h.T))
        if len(self._by_reader) > 4096:
            self._by_reader.clear()
        self._by_reader[key] = (A, C, out)
        return out


def _same_sensors(hit, A: np.ndarray, sources: list) -> bool:
    """Whether a cache entry (A, [(C, R) per source], value) was built for this A and these sensor matrices."""
    return hit is not None and hit[0] is A and all(c is q.C and r is q.R for (c, r), (_, q) in zip(hit[1], sources))


def _sensed_rows(C: np.ndarray, N: int, m: int) -> np.ndarray:
    """(p, N): which of C's rows read which HDV."""
    return np.abs(C.reshape(C.shape[0], N, m)).sum(axis=2) > 0


def _sources(meas: Mapping[int, Measurement]) -> list[tuple[int, Measurement]]:
    """The readings that measure something, by sensing AV: sorted, so the cached structure of a step does
    not depend on the order its caller gathered them in."""
    return sorted(((l, q) for l, q in meas.items() if q.C.shape[0]), key=lambda lq: lq[0])
