"""The neighbour gate: one bad or compromised vehicle cannot silently wreck its neighbours' estimates.

Validation in depth beyond the codec (which only proves a message well formed).  AV i judges each
in-neighbour's estimate by the sensor readings of step k it holds — its own and those its other
neighbours' messages carry: for a source l sensing HDV h, the innovation ν = y_l − C_l A x̂_{j,k-1}
says how well neighbour j's estimate predicts what l measures now.  AV i's *own* innovation
y_l − C_l A x̂_{i,k-1} gives the yardstick: s_lh, an exponentially weighted mean of its ‖ν_h‖²
(forgetting factor ``forget``), never below tr(R_lh) (the sensor noise alone).  A neighbour whose
block violates ‖ν_h‖² > G² s_lh (G = ``sigmas``) for a source other than itself is *flagged* and
that block is not used this step (AV i uses its own estimate in its place: the block's influence
is zero, the neighbour's other blocks still count).  A neighbour cannot move s_lh: it is learnt
from AV i's own estimate.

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

from itsobs_mesh.observer import Measurement

GATE_SIGMAS = 10.0  # honest neighbours whose error variance is r× ours exceed it with P ≈ exp(−100/r) per step
GATE_FORGET = 0.02


@dataclass
class NeighbourGate:
    """The gate state of one AV: its own innovation scale per sensor source and HDV, and the flag counts."""

    N: int  # HDVs
    m: int  # states per HDV
    sigmas: float = GATE_SIGMAS
    forget: float = GATE_FORGET
    scale: dict[int, np.ndarray] = field(default_factory=dict)  # source l -> (N,) s_lh (NaN: l does not sense h)
    flagged: dict[int, int] = field(default_factory=dict)  # j -> steps with at least one dropped block
    _cache: dict = field(default_factory=dict, repr=False)

    def filter(self, A: np.ndarray, me: int, estimates: Mapping[int, np.ndarray],
               meas: Mapping[int, Measurement]) -> tuple[dict[int, np.ndarray], list[int]]:
        """``estimates`` (of step k−1, keyed by AV index, ``me``'s own included) with flagged blocks
        replaced by ``me``'s own.  ``A`` (N, m, m): per-HDV transition; ``meas``: the measurements of
        step k ``me`` holds (its own and its neighbours', keyed by sensing AV).  Neighbour j is judged
        by every source but its own.  Returns the estimates and who was flagged."""
        own = estimates.get(me)
        sources = [(l, q) for l, q in meas.items() if q.C.shape[0]]
        if own is None or not sources:
            return dict(estimates), []
        N, m = self.N, self.m
        S = len(sources)
        ls = np.array([l for l, _ in sources])
        C_all, G, noise, sensed = self._stacked(sources)
        js = list(estimates)
        X = np.stack([estimates[j] for j in js])
        pred = np.einsum("hab,jhb->jha", A, X.reshape(len(js), N, m)).reshape(len(js), N * m)  # predicted to step k
        y_all = np.concatenate([q.y for _, q in sources])
        e2 = ((y_all[None, :] - pred @ C_all.T) ** 2) @ G  # (J, S·N): ‖ν_h‖² of each estimate against each source
        me_row = js.index(me)
        own2 = e2[me_row]
        nan = np.full(N, np.nan)
        s_all = np.concatenate([self.scale.get(int(l), nan) for l in ls])
        s_all = np.where(np.isnan(s_all), own2, s_all)  # a new source: its first own innovation
        jarr = np.array(js)
        judged = np.repeat((jarr[:, None] != ls[None, :]) & (jarr != me)[:, None], N, axis=1)  # not by itself
        limit = self.sigmas**2 * np.maximum(s_all, noise)
        wild = (judged & sensed[None, :] & (e2 > limit[None, :])).reshape(len(js), S, N).any(axis=1)
        new = np.where(sensed, s_all + self.forget * (own2 - s_all), np.nan).reshape(S, N)
        for l, row in zip(ls, new):
            self.scale[int(l)] = row
        out: dict[int, np.ndarray] = {}
        flagged: list[int] = []
        own_b = own.reshape(N, m)
        for r, j in enumerate(js):
            x = estimates[j]
            if wild[r].any():
                xb = x.reshape(N, m).copy()
                xb[wild[r]] = own_b[wild[r]]
                x = xb.reshape(-1)
                flagged.append(j)
                self.flagged[j] = self.flagged.get(j, 0) + 1
            out[j] = x
        return out, flagged

    def _stacked(self, sources: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For the sources' sensors stacked: C_all (P, Nm), the component → (source, HDV) map G (P, S·N),
        tr(R_h) per (source, HDV) and which of them are sensed; cached while the sources' matrices stay
        the same objects (the world and the codec's matrix cache reuse them)."""
        key = tuple(l for l, _ in sources)
        hit = self._cache.get(key)
        if hit is not None and all(c is q.C and r is q.R for (c, r), (_, q) in zip(hit[0], sources)):
            return hit[1]
        N, m = self.N, self.m
        Cs, Gs, noise = [], [], []
        S = len(sources)
        for t, (_, q) in enumerate(sources):
            rows = np.abs(q.C.reshape(q.C.shape[0], N, m)).sum(axis=2) > 0  # (p, N)
            g = np.zeros((q.C.shape[0], S * N))
            g[:, t * N:(t + 1) * N] = rows
            Cs.append(q.C)
            Gs.append(g)
            noise.extend(np.trace(q.R[np.ix_(rows[:, h], rows[:, h])]) for h in range(N))
        G = np.vstack(Gs)
        stacked = (np.vstack(Cs), G, np.array(noise), G.any(axis=0))
        if len(self._cache) > 64:  # fault states come and go: keep the cache small
            self._cache.clear()
        self._cache[key] = ([(q.C, q.R) for _, q in sources], stacked)
        return stacked
