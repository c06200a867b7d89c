"""What an AV does when it hears too little: its own readings through the model (docs/design.md §11).

The certified observer mixes the neighbours' estimates; a design may lean on them so much that an AV
left alone diverges even on an HDV it senses (its gain tuned for the consensus, not for its own
readings).  :class:`Fallback` watches what an AV hears and, when that is too little, runs it alone.

*The rule* (:class:`FallbackRule`).  Over the last ``window`` steps the AV took, it counts the
in-neighbour messages that entered its step (delivered, valid, of that step, with an estimate) against
the ``window``·|N_i| the nominal network sends it.  Once the window is full (``window`` steps since the
AV started or restarted), a fraction below ``enter_below`` makes it run *alone* from that step on: a
Kalman filter with its own readings (:class:`LocalFilter`) for the HDVs it senses, the model's
prediction for the others (named in the span's ``predicted_only``).  It returns to the distributed
observer at the first step whose window is back at ``leave_at`` or above: that step is the certified
observer's step from its local estimate and what it heard, so it adopts the consensus again.  The two
thresholds differ so that a rate near one of them does not switch every step.

Deterministic from the deliveries (the counts are all it reads), so the in-process run and a lockstep
agent switch at the same steps (``estimation/step.py`` calls it for both).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from itsobs_mesh.estimation.observer import Measurement, ObserverParams, block_diagonal

DIFFUSE_VARIANCE = 1.0e4  # the local filter's starting variance when the design predicts no covariance


@dataclass(frozen=True)
class FallbackRule:
    """When an AV runs alone (module docstring).

    Parameters
    ----------
    window : int
        W, the steps over which the fraction of expected neighbour messages is taken.
    enter_below : float
        Run alone once the fraction over a full window is below this.
    leave_at : float
        Back to the distributed observer once it is at least this (≥ ``enter_below``).
    """

    window: int = 20
    enter_below: float = 0.25
    leave_at: float = 0.5

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"fallback window {self.window}: at least one step")
        if not 0.0 <= self.enter_below <= self.leave_at <= 1.0:
            raise ValueError(f"fallback thresholds {self.enter_below}, {self.leave_at}: need 0 ≤ enter ≤ leave ≤ 1")

    def describe(self) -> str:
        return (
            f"alone when under {self.enter_below:.0%} of the expected neighbour messages arrived over the last "
            f"{self.window} steps, back at {self.leave_at:.0%}"
        )


DEFAULT_RULE = FallbackRule()


@dataclass
class FallbackSpan:
    """Steps ``start``..``end`` (inclusive; ``end`` None: still alone) that an AV ran alone, and the HDVs
    it only predicted (no reading of its own), as indices of ``ObserverParams.hdv_ids``."""

    start: int
    end: int | None = None
    predicted_only: tuple[int, ...] | None = None  # set at the span's first step

    def to_json(self, av: str, hdv_ids: tuple[str, ...]) -> dict:
        return {
            "av": av,
            "start_step": self.start,
            "end_step": self.end,
            "predicted_only": [hdv_ids[h] for h in self.predicted_only or ()],
        }


class LocalFilter:
    """AV i's Kalman filter on its own readings: x ← A x, P ← A P Aᵀ + Q, then the update with the AV's
    reading of the step, if any (Joseph form).  The blocks of HDVs it does not read are only predicted."""

    def __init__(self, params: ObserverParams, i: int):
        self.A = block_diagonal(params.A)
        dim = self.A.shape[0]
        self.Q = block_diagonal(params.process_noise) if params.process_noise is not None else np.zeros((dim, dim))
        self.P0 = (
            block_diagonal(params.error_cov[i]) if params.error_cov is not None else DIFFUSE_VARIANCE * np.eye(dim)
        )
        self.P = self.P0.copy()
        self.N, self.m = params.N, params.m

    def start(self) -> None:
        """From the covariance the design predicts for this AV (its estimate is the distributed one)."""
        self.P = self.P0.copy()

    def sensed(self, reading: Measurement | None) -> tuple[int, ...]:
        """The HDV blocks the AV's own reading touches."""
        if reading is None:
            return ()
        cols = np.any(reading.C != 0.0, axis=0).reshape(self.N, self.m)
        return tuple(int(h) for h in np.flatnonzero(cols.any(axis=1)))

    def step(self, x: np.ndarray, reading: Measurement | None) -> np.ndarray:
        x = self.A @ x
        P = self.A @ self.P @ self.A.T + self.Q
        if reading is not None:
            C, R = reading.C, reading.R
            S = C @ P @ C.T + R
            K = np.linalg.solve(S, C @ P).T
            x = x + K @ (reading.y - C @ x)
            F = np.eye(P.shape[0]) - K @ C
            P = F @ P @ F.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)
        return x


@dataclass
class Fallback:
    """One AV's fallback state: its window of counts, whether it runs alone, and its spans."""

    rule: FallbackRule
    expected: int  # |N_i|: the messages the nominal network sends this AV per step
    local: LocalFilter
    counts: deque = field(default_factory=deque)
    alone: bool = False
    spans: list[FallbackSpan] = field(default_factory=list)

    def fraction(self) -> float | None:
        """Received / expected over the window; None until the window is full (or nothing is expected)."""
        if len(self.counts) < self.rule.window or self.expected == 0:
            return None
        return sum(self.counts) / (self.expected * self.rule.window)

    def observe(self, k: int, received: int, can_start: bool) -> bool:
        """Step ``k`` heard ``received`` in-neighbours: whether the AV runs alone at this step."""
        self.counts.append(received)
        if len(self.counts) > self.rule.window:
            self.counts.popleft()
        f = self.fraction()
        if self.alone and f is not None and f >= self.rule.leave_at:
            self.alone = False
            self.spans[-1].end = k - 1
        elif not self.alone and can_start and f is not None and f < self.rule.enter_below:
            self.alone = True
            self.local.start()
            self.spans.append(FallbackSpan(k))
        return self.alone

    def step(self, own: np.ndarray, reading: Measurement | None) -> np.ndarray:
        span = self.spans[-1]
        if span.predicted_only is None:
            sensed = self.local.sensed(reading)
            span.predicted_only = tuple(h for h in range(self.local.N) if h not in sensed)
        return self.local.step(own, reading)
