"""Isolating a lying neighbour: model-propagated consistency of neighbours' estimates (docs/design.md §10).

The neighbour gate (``gate.py``) judges a neighbour's estimate by the sensor readings AV i holds, so a
lie about what those readings do not measure (a velocity, an HDV nobody near i senses) passes it.  This
module judges what every estimate says, against what the design predicts for it.

The test.  At step k AV i holds its own x̂_{i,k-1} and neighbour j's x̂_{j,k-1}.  Propagated by the
model, both predict the HDVs' state of step k; in an honest run their difference

    δ_ij = A (x̂_{j,k-1} − x̂_{i,k-1}) = A (e_j − e_i)

has, per HDV, the covariance A (P_jj + P_ii − P_ij − P_ji) Aᵀ of the joint error covariance P_{k-1}
(cross terms included).  Its standard deviation σ_ij,c per component is the larger of

* the *forecast* (:class:`DisagreementForecast`): P_k = Φ_k P_{k-1} Φ_kᵀ + Σ_k, the time-varying
  Lyapunov recursion of the error covariance from the stated prior at step 0 (every AV starts from the
  same x̂_0, so P_0 = 11ᵀ⊗S₀), with Φ_k, Σ_k the design's error dynamics on the network of step k (the
  faults in force and the deliveries of that step, ``design.liar_yardstick.ErrorDynamics``, minus the
  arcs the isolations declared to AV i cut, below); so the initial transient and the transient after a
  fault are judged with the covariance they are predicted to have, and a steady state is reached by the
  recursion itself (it stops iterating once it has).  On a network that does not change it steps ahead
  a chunk at a time (in closed form for a small block: Φ's powers, kept per network) and computes the
  chunk's σ in one array operation;
* the *floor* ``sigma`` (``ObserverParams.disagreement_sd``, ``design.liar_yardstick``): the largest
  steady state over the nominal network and every network without one AV whose loss the design survives
  (``ObserverParams.isolable``), so that an isolation not yet known to a forecast (a message lost on the
  way) does not push honest pairs past it.

Declared isolations.  Each AV's message carries the isolations it knows (``codec.AvMessage.cuts``,
``step.AvStep.declared``): its own verdicts and those its neighbours' messages declared, as (liar,
isolator, first step the isolator did not use the liar).  A receiver takes them into its forecast only —
the network it judges on — and never isolates or drops anyone because of one; a cut that arrives after
its step takes the recursion back to it (:meth:`DisagreementForecast.declare`; one hop per step, so an
AV d hops from the isolator learns it d steps late, just when its cut reaches the errors it judges).

At the first step where some component has |δ_ij,c| > G σ_ij,c, G = ``LIAR_SIGMAS``, j is *isolated* if
it is isolable: AV i no longer uses anything j sends — neither its estimate nor the reading it carries —
for the rest of its life (:meth:`LiarDetector.restart` forgets): to AV i the liar is a failed in-link,
which the weights are renormalised over (``observer.StepPlans``) exactly as for a link down.  A
neighbour whose loss the design does not survive is *suspected* instead: named, still used (dropping it
would leave some honest error without a steady state).

A restarted AV starts from its neighbours' estimates: at that step its row of Φ mixes only what it
heard (``ErrorDynamics.of``'s ``restarted``), so the recursion carries it.  A resumed AV brings a stale
estimate: its block of P gets the HDVs' displacement over the pause (:meth:`DisagreementForecast._resume`),
but the neighbour gate drops that estimate at some receivers and not at others (measured on platoon-16:
five of six dropped it, the sixth then disagreed with them by 300 σ), which Φ does not model; so after a
resume the forecast judges nothing for ``rejoin`` steps (``design.liar_yardstick.rejoin_steps``: until the
design's slowest mode has shrunk an amplitude 10⁸-fold), the recursion going on meanwhile.

Why immediate, not over a window: a lie that is used once is averaged into AV i's estimate and then
into everyone's, and the contaminated honest AVs then disagree with their other neighbours too.  A
lie that crosses the threshold is dropped at the step it first does, by every neighbour of the liar at
once (all of them hold it), before anyone used it.  A lie that stays below G σ (a slow drift early on)
is averaged in; its effect on the honest AVs is bounded by that of a bias of G σ_ij (the drift is
isolated the step it crosses it).

False alarms.  For a Gaussian δ, P(|δ_c| > G σ_c) = erfc(G/√2): 1.5e-23 per component at G = 10, so
even highway-32 (a few thousand components per AV-step) stays many orders below the gate's stated
1e-6 per AV-step (``gate.FALSE_ALARM_RATE``).  A deterministic error (the zero prior's: x̂_0 = 0) is
carried as its second moment, which bounds it.  ``peak`` says how near an honest run came
(docs/decisions/liars.md).

Attacker model (docs/decisions/liars.md): any number of AVs may send any well-formed estimate on
their own key (the codec rejects the malformed); each honest AV judges its in-neighbours only and stops
judging after its first verdict (one liar per neighbourhood).  A liar may also declare false isolations
(of arcs of the scenario's network, one verdict step per isolator): they change only its receivers'
forecasts, never what anyone uses — mostly widening thresholds (a lie up to the disagreement the declared
cuts would cause is hidden), and, inside a transient only (never below the floor), possibly narrowing
one enough that an honest AV is named; docs/decisions/liars.md.  What a liar cannot hide is a lie larger
than G σ in one component, from step 1 on; what is not caught: lies in its readings (y and R are its own
claim; the gate's limit too), lies kept below G σ, lies within ``rejoin`` steps of a resume.  The honest
AVs stay on a stable observer when the isolated set is a failure the design tolerates (one AV for a
fault-tolerant design).

State, per AV (plain arrays, so a batched engine can mirror it):

* ``isolated_at`` — (n,) int64: the detector's step count at which AV j was isolated, −1 if not;
* ``peak`` — float: the largest max_c |δ_ij,c| / (G σ_ij,c) seen over the neighbours not isolated;
* ``calls`` — int: the steps seen so far (the clock of ``isolated_at``);
* ``suspended`` — bool: judging stopped for good once this AV isolated or suspected someone (without
  the liar the network is no longer the one the forecast follows: measured, fig1's honest AVs then
  isolated each other).

``sigma`` — (n, N·m) the floor of row i — is the design's and never changes.
"""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

ROUNDING_TOL = 1e-6  # |δ_c| within this × (1 + |A x̂_i|_c) beyond G σ_c is rounding (σ_c ≈ 0: a state the design fixes)
LIAR_SIGMAS = 10.0  # G: P(|δ_c| > 10 σ_c) = 1.5e-23 per component of a Gaussian δ (module docstring)


def pair_sd(Ah: np.ndarray, P: np.ndarray, a: int) -> np.ndarray:
    """(..., a, a, m): σ of each component of A_h(e_j − e_i) for every pair of the ``a`` AVs of P (..., a·m, a·m).

    Component c: var = Y_ii + Y_jj − Y_ij − Y_ji with Y_ij = a_c P_ij a_cᵀ, a_c row c of A_h."""
    m = Ah.shape[0]
    lead = P.shape[:-2]
    if a * m <= POWERS_MAX:  # small: (I ⊗ A) P (I ⊗ A)ᵀ in two products, its diagonal per component
        big = np.kron(np.eye(a), Ah)
        full = (big @ P @ big.T).reshape(lead + (a, m, a, m))
        Y = np.diagonal(full, axis1=-3, axis2=-1)  # (..., i, j, c)
    else:
        P6 = P.reshape(lead + (a, m, a, m)).swapaxes(-3, -2)  # (..., i, j, m, m) = P_ij
        Y = np.sum((P6 @ Ah.T) * Ah.T, axis=-2)  # (..., i, j, c) = Σ_ab A_ca P_ij,ab A_cb
    D = np.diagonal(Y, axis1=-3, axis2=-2).swapaxes(-1, -2)  # (..., i, c)
    var = D[..., :, None, :] + D[..., None, :, :] - Y - Y.swapaxes(-3, -2)
    return np.sqrt(np.clip(var, 0.0, None))


def disagreement_sd(
    A: np.ndarray, joint_cov: tuple[np.ndarray, ...] | list[np.ndarray], n: int, alive: np.ndarray | None = None
) -> np.ndarray:
    """(n, n, N·m): the steady-state standard deviation of each component of A(x̂_j − x̂_i), [i, j, :].

    ``A`` (N, m, m) the per-HDV transition; ``joint_cov`` per HDV the joint error covariance of the AVs
    ``alive`` (their indices, in the covariance's order; default all n) — ``design.steady_state``'s
    ``covariance``.  Pairs with a dead AV, and the diagonal, are 0; a non-finite covariance gives inf."""
    N, m = A.shape[0], A.shape[1]
    alive = np.arange(n) if alive is None else np.asarray(alive)
    a = len(alive)
    full = a == n
    out = np.zeros((n, n, N * m))
    for h in range(N):
        P = np.asarray(joint_cov[h])
        if not np.all(np.isfinite(P)):
            out[np.ix_(alive, alive)] = np.inf
            continue
        sd = pair_sd(A[h], P, a)
        if full:
            out[:, :, h * m : (h + 1) * m] = sd
        else:
            out[np.ix_(alive, alive, np.arange(h * m, (h + 1) * m))] = sd
    out[np.arange(n), np.arange(n)] = 0.0
    return out


@dataclass
class LiarDetector:
    """AV ``me``'s verdict on its neighbours' estimates: who is isolated, from which of its steps.

    Parameters
    ----------
    me : int
        The AV's index.
    A : numpy.ndarray
        (N, m, m) per-HDV transition.
    sigma : numpy.ndarray
        (n, N·m): σ of A(x̂_j − x̂_me) per component for each j (row ``me`` of
        ``ObserverParams.disagreement_sd``).
    sigmas : float
        G, the threshold in units of σ.
    isolable : numpy.ndarray or None
        (n,) bool: the AVs whose loss the design survives (``ObserverParams.isolable``); a neighbour
        that crosses the threshold but is not isolable is *suspected* (named, still used: without it
        some honest error has no steady state).  None: all isolable.
    """

    me: int
    A: np.ndarray = field(repr=False)
    sigma: np.ndarray = field(repr=False)
    sigmas: float = LIAR_SIGMAS
    isolable: np.ndarray | None = field(default=None, repr=False)
    suspended: bool = False
    isolated_at: np.ndarray = field(init=False, repr=False)
    suspected_at: np.ndarray = field(init=False, repr=False)
    peak: float = 0.0
    calls: int = 0

    def __post_init__(self) -> None:
        n = self.sigma.shape[0]
        self.isolated_at = np.full(n, -1, dtype=np.int64)
        self.suspected_at = np.full(n, -1, dtype=np.int64)
        if self.isolable is None:
            self.isolable = np.ones(n, dtype=bool)
        N, m = self.A.shape[0], self.A.shape[1]
        big = np.zeros((N * m, N * m))
        for h in range(N):
            big[h * m : (h + 1) * m, h * m : (h + 1) * m] = self.A[h]
        self._AT = np.ascontiguousarray(big.T)  # x @ _AT = the model's prediction of x, all HDVs at once
        self._Gsigma = self.sigmas * self.sigma
        self._gone: set[int] = set()  # judged no more: isolated or suspected
        self._isolated: tuple[int, ...] = ()

    def restart(self) -> None:
        """Forget every verdict (a new process)."""
        self.isolated_at[:] = -1
        self.suspected_at[:] = -1
        self._gone = set()
        self._isolated = ()
        self.peak = 0.0
        self.calls = 0
        self.suspended = False

    def isolated(self) -> tuple[int, ...]:
        return self._isolated

    def suspected(self) -> tuple[int, ...]:
        return tuple(int(j) for j in np.flatnonzero(self.suspected_at >= 0))

    def judge(
        self,
        own: np.ndarray,
        heard: Mapping[int, np.ndarray],
        forecast: np.ndarray | None | bool = True,
        survives=None,
    ) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Judge this step's ``heard`` = {j: x̂_{j,k-1}} against ``own`` = x̂_{me,k-1}; returns the
        neighbours isolated and those newly suspected at this step (neither is judged again).
        ``forecast``: (n, N·m) the σ of row ``me`` for this step, the larger of the forecast and the floor
        ``sigma`` (``DisagreementForecast.sd`` with its ``floor`` gives that), None while the forecast waits
        out a rejoin (nothing is judged), True: the floor alone.  ``survives(j)``: whether the design survives losing j on the network of this step
        (``DisagreementForecast.survives``; after a fault it may not); None: ``isolable``."""
        self.calls += 1
        if self.suspended or forecast is None or not heard:
            return (), ()
        me, gone = self.me, self._gone
        js = [j for j in heard if j != me and j not in gone]
        if not js:
            return (), ()
        # δ_j = A (x̂_j − x̂_me) for every heard j at once (one product), against G σ + rounding
        AT = self._AT
        pred = own @ AT
        delta = np.array([heard[j] for j in js]) @ AT
        delta -= pred
        np.abs(delta, out=delta)
        thr = self._Gsigma[js] if forecast is True else self.sigmas * forecast[js]  # (the forecast is floored)
        # rounding is no lie: a component the design predicts (nearly) exactly gets a relative tolerance
        np.abs(pred, out=pred)
        pred *= ROUNDING_TOL
        pred += ROUNDING_TOL
        thr += pred
        delta /= thr
        worst = delta.max(axis=1)  # > 1: outside (NaN too)
        top = float(worst.max())
        if top <= 1.0:  # the honest case: nobody outside
            if top > self.peak:
                self.peak = top
            return (), ()
        out = [j for j, w in zip(js, worst) if not w <= 1.0]
        ok = {j: (self.isolable[j] if survives is None else survives(j)) for j in out}
        new = tuple(j for j in out if ok[j])
        sus = tuple(j for j in out if not ok[j])
        self.isolated_at[list(new)] = self.calls
        self.suspected_at[list(sus)] = self.calls
        self._gone.update(out)
        self._isolated = tuple(int(j) for j in np.flatnonzero(self.isolated_at >= 0))
        self.suspended = True  # one liar per neighbourhood; a kept liar's lie is averaged in (module docstring)
        honest = worst[[w <= 1.0 for w in worst]]
        if honest.size and float(honest.max()) > self.peak:
            self.peak = float(honest.max())
        return new, sus


Topology = tuple[frozenset, frozenset, frozenset]  # (silent AVs, blocked arcs among the others, AVs restarted)
NOMINAL: Topology = (frozenset(), frozenset(), frozenset())
CONVERGED_TOL = 1e-12  # the recursion stops iterating once a step changes P by less than this, relatively
AHEAD_ELEMENTS = 1 << 17  # σ of this many components computed at once on an unchanged network (DisagreementForecast)
POWERS_MAX = 96  # a block up to this size steps ahead in closed form (Φ's powers), a larger one step by step
SPARSE_MIN, SPARSE_DENSITY = 48, 0.3  # Φ this large and this sparse is propagated as a sparse product


def step_topology(
    state, silent: frozenset, arcs, step: int, seed: int, deadline_ms: float, restarted: frozenset = frozenset()
) -> Topology:
    """The network of one step as the forecast needs it: the ``silent`` AVs (dead, paused), the arcs among
    the others whose message of ``step`` the delivery rule ``state.delivered`` does not deliver, and the AVs
    that restart at this step (they rejoin with no estimate of their own)."""
    blocked = frozenset(
        a for a in arcs if a[0] not in silent and a[1] not in silent and not state.delivered(a, step, seed, deadline_ms)
    )
    return frozenset(silent), blocked, frozenset(restarted)


def _rejoins(before: Topology, after: Topology) -> bool:
    """Someone comes back at ``after`` with a stale estimate: silent before and not now, not restarted (a
    restarted AV starts from its neighbours' estimates: the dynamics of that step carry it)."""
    return bool(before[0] - after[0] - after[2])


class DisagreementForecast:
    """σ of each component of A(e_j − e_i) at every step, from the time-varying error covariance (module
    docstring): P_k = Φ_k P_{k−1} Φ_kᵀ + Σ_k from P_0, per HDV, over the alive AVs of each step, on the
    network of each step as the caller's ``topology_of`` gives it minus the arcs the isolations declared
    to this forecast cut (:meth:`declare`).

    Parameters
    ----------
    dynamics : object
        ``of(silent, blocked)`` → per HDV (alive AV indices, Φ, Σ) (``design.liar_yardstick.ErrorDynamics``).
    A : numpy.ndarray
        (N, m, m) per-HDV transition.
    n : int
        Number of AVs.
    initial : sequence of numpy.ndarray
        Per HDV the (n·m)² second moment of the step-0 errors (``design.liar_yardstick.initial_error_covariance``).
    rejoin : int
        Steps judged by nobody after the forecast starts mid-run (``design.liar_yardstick.rejoin_steps``).
    start : int
        The step the forecast starts at; after step 0 (a process that joins a running run) it judges
        nothing for ``rejoin`` steps, its recursion started from ``initial``.
    truth, Q : sequence of numpy.ndarray
        Per HDV the second moment of the true state x_0 and the process noise: with them a resumed AV's
        stale error is carried (:meth:`_resume`); either way nothing is judged for ``rejoin`` steps after it.
    floor : numpy.ndarray or None
        (n, n, N·m) the detector's floor (``ObserverParams.disagreement_sd``): :meth:`sd` is at least it.
    history : int or None
        Steps of snapshots kept for :meth:`declare`: a declaration is at most the network's diameter of
        hops (steps) late (``forecast_of``: diameter + 2, at most ``HISTORY``); None: n + 2.

    One forecast serves every AV of a run that knows the same declared isolations (it depends on the step,
    the faults and those only): ``simulate`` shares them through a :class:`ForecastPool`, each agent process
    keeps its own.  P's arrays are replaced, never changed in place, so a snapshot or a clone is references.
    """

    HISTORY = 64  # steps of snapshots kept for :meth:`declare` at most (a declaration travels one hop per step)

    def __init__(
        self,
        dynamics,
        A: np.ndarray,
        n: int,
        initial,
        rejoin: int,
        start: int = 0,
        truth=None,
        Q=None,
        floor=None,
        history: int | None = None,
    ):
        self.dynamics, self.A, self.n, self.rejoin = dynamics, A, n, int(rejoin)
        self.floor = None if floor is None else np.asarray(floor, dtype=float)  # (n, n, N·m): σ is at least this
        self._memo: tuple | None = None  # (k, σ) of the last sd(k), for the other AVs asking at the same step
        self.m = A.shape[1]
        self.P = tuple(np.array(p, dtype=float) for p in initial)
        self.k = int(start)
        self.topology: Topology = NOMINAL
        self.converged = False
        self.wait_until = self.k + self.rejoin if self.k > 0 else -1
        self._sd: np.ndarray | None = None
        self._sd_silent: frozenset = frozenset()
        self._judged: Topology | None = None
        # the truth's second moment X_k = A X_{k-1} Aᵀ + Q (when given; computed when needed), and per silent
        # AV the step it went silent at with X of the step before (its last estimate's)
        self.Q = None if Q is None else np.asarray(Q, dtype=float)
        self._X0 = None if truth is None or Q is None else (self.k, np.array(truth, dtype=float))
        self._Xk = self._X0
        self._silent_since: dict[str, tuple[int, np.ndarray | None]] = {}
        self._resumed: set[tuple[str, int]] = set()
        self.cuts: dict[tuple[str, str], int] = {}  # declared isolations: arc (liar, isolator) → first step cut
        self._history: deque = deque(maxlen=min(self.HISTORY, n + 2) if history is None else int(history))
        self._ops: dict[int, tuple] = {}  # id(Φ) → (Φ, its sparse form or None)
        self._ids = tuple(getattr(dynamics, "av_ids", ()))
        # steps computed ahead on an unchanged network, with their σ computed at once (one array operation for
        # ``_chunk`` steps): (step, P before it, its topology, P after it, converged, σ)
        self._ahead: deque = deque()
        N = A.shape[0]
        self._chunk = int(np.clip(AHEAD_ELEMENTS // max(1, n * n * N * self.m), 1, 64))

    # ------------------------------------------------------------------ the recursion
    def advance(self, k: int, topology_of) -> None:
        """Carry P to step ``k`` (``topology_of(step)`` → the :data:`Topology` of that step)."""
        while self.k < k:
            self._history.append(self._snapshot())
            self.k += 1
            self._step(self._topology(self.k, topology_of))

    def sd(self, k: int, topology_of) -> np.ndarray | None:
        """(n, n, N·m): σ of A(e_j − e_i) for judging step ``k`` (the errors of step k−1); None while waiting
        out a rejoin."""
        self.advance(k - 1, topology_of)
        nxt = self._topology(k, topology_of)
        self._judged = nxt
        if _rejoins(self.topology, nxt):  # a stale estimate arrives at step k: carried in P_{k-1} and waited out
            if self._X0 is not None:
                self._resume(nxt, k)
            self._memo = (k, None)
            return None
        if self.k < self.wait_until:
            self._memo = (k, None)
            return None
        if self._sd is None or self._sd_silent != nxt[0]:  # the AVs that send at step k
            quiet = {self._ids.index(a) for a in nxt[0] if a in self._ids}
            alive = np.array([i for i in range(self.n) if i not in quiet], dtype=int)
            sd = disagreement_sd(self.A, self._alive_P(alive), self.n, alive)
            self._sd = sd if self.floor is None else np.maximum(sd, self.floor)
            self._sd_silent = nxt[0]
        self._memo = (k, self._sd)
        return self._sd

    def survives(self, j: int) -> bool:
        """Whether the design survives losing AV j on the network of the step last judged (every HDV
        block's error dynamics stable without it; ``ErrorDynamics.survives``)."""
        topo = self._judged if self._judged is not None else self.topology
        return bool(self.dynamics.survives(topo[0] | {self._ids[j]}, topo[1]))

    # ------------------------------------------------------------------ declared isolations
    def declare(self, cuts: Mapping[tuple[str, str], int]) -> None:
        """Arcs (liar, isolator) cut from the given step on, as the isolators declared them in their messages
        (``estimation/step.py``).  A cut from a step already forecast takes the recursion back to the step
        before it (a snapshot of the last ``HISTORY`` steps; an older one goes back as far as they reach)."""
        new = {a: int(s) for a, s in cuts.items() if int(s) < self.cuts.get(a, 1 << 62)}
        if not new:
            return
        self.cuts.update(new)
        target = min(new.values()) - 1  # the state before the first step with a new cut
        snap = None
        while self._history and self._history[-1][0] >= target:
            snap = self._history.pop()
            if snap[0] == target:
                break
        if snap is not None:
            self._restore(snap)
        self._sd, self._judged, self._memo = None, None, None

    def clone(self) -> "DisagreementForecast":
        """An independent copy (a new set of declared isolations goes on from here)."""
        c = copy.copy(self)
        c.cuts = dict(self.cuts)
        c._history = deque(self._history, maxlen=self._history.maxlen)
        c._silent_since = dict(self._silent_since)
        c._resumed = set(self._resumed)
        c._ahead = deque(self._ahead)
        return c

    def _topology(self, step: int, topology_of) -> Topology:
        t = topology_of(step)
        if not self.cuts:
            return t
        silent = t[0]
        cut = frozenset(a for a, s in self.cuts.items() if s <= step and a[0] not in silent and a[1] not in silent)
        return t if cut <= t[1] else (t[0], t[1] | cut, t[2])

    def _snapshot(self) -> tuple:
        return (
            self.k,
            self.P,
            self.topology,
            self.converged,
            self.wait_until,
            dict(self._silent_since) if self._silent_since else None,
            set(self._resumed) if self._resumed else None,
        )

    def _restore(self, snap: tuple) -> None:
        self.k, self.P, self.topology, self.converged, self.wait_until, silent, resumed = snap
        self._silent_since = dict(silent or {})
        self._resumed = set(resumed or ())

    # ------------------------------------------------------------------ helpers
    def _sel(self, alive: np.ndarray) -> np.ndarray:
        m = self.m
        return (alive[:, None] * m + np.arange(m)).ravel()

    def _alive_P(self, alive: np.ndarray) -> list[np.ndarray]:
        if len(alive) == self.n:
            return list(self.P)
        ix = np.ix_(self._sel(alive), self._sel(alive))
        return [P[ix] for P in self.P]

    def _X(self, k: int) -> np.ndarray:
        """X_k, the truth's second moment at step k."""
        kx, X = self._Xk if self._Xk[0] <= k else self._X0
        while kx < k:
            X = np.einsum("hab,hbc,hdc->had", self.A, X, self.A) + self.Q
            kx += 1
        self._Xk = (kx, X)
        return X

    def _powers(self, Phi: np.ndarray, S: np.ndarray, C: int) -> tuple[np.ndarray, np.ndarray]:
        """(Φ^{c+1}, Σ_{s≤c} Φ^s Σ Φ^sᵀ) for c < C, (C, d, d) each, kept per Φ (and Σ) object."""
        key = ("powers", id(Phi), id(S))
        hit = self._ops.get(key)
        if hit is None or hit[0] is not Phi or hit[1] is not S:
            powers, noise = np.empty((C,) + Phi.shape), np.empty((C,) + Phi.shape)
            powers[0], noise[0] = Phi, S
            for c in range(1, C):
                powers[c] = Phi @ powers[c - 1]
                noise[c] = Phi @ noise[c - 1] @ Phi.T + S
            if len(self._ops) >= 256:
                self._ops.clear()
            hit = self._ops[key] = (Phi, S, powers, noise)
        return hit[2], hit[3]

    def _propagate(self, Phi: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Φ P Φᵀ for a symmetric P; a large sparse Φ (each AV mixes only its in-neighbours) as a sparse product."""
        hit = self._ops.get(id(Phi))
        if hit is None or hit[0] is not Phi:
            op = None
            if Phi.shape[0] >= SPARSE_MIN and np.count_nonzero(Phi) < SPARSE_DENSITY * Phi.size:
                import scipy.sparse  # (only then: an agent's import stays free of scipy)

                op = scipy.sparse.csr_matrix(Phi)
            if len(self._ops) >= 256:
                self._ops.clear()
            hit = self._ops[id(Phi)] = (Phi, op)
        op = hit[1]
        if op is None:
            return Phi @ P @ Phi.T
        return np.asarray(op @ np.asarray(op @ P).T)  # Φ (Φ P)ᵀ = Φ P Φᵀ (P symmetric)

    def _resume(self, topology: Topology, k: int) -> None:
        """AVs silent before step ``k`` and back at it with their stale estimate x̂_{r,k0-1} (silent from step
        k0): its error at step k−1 is its error of step k0−1 plus the HDVs' displacement D = x_{k-1} −
        x_{k0-1} = (A^d − I) x_{k0-1} + Σ_s A^s w, d = k − k0, whose second moment (A^d − I) X (A^d − I)ᵀ +
        Σ_s A^s Q A^sᵀ is added to its block of P_{k-1}; its cross terms with the others (stale) are zeroed."""
        ids = self._ids
        m = self.m
        for r in self.topology[0] - topology[0] - topology[2]:
            if (r, k) in self._resumed or r not in ids:
                continue
            self._resumed.add((r, k))
            k0, X0 = self._silent_since.pop(r, (k, None))
            d = k - k0
            i = ids.index(r)
            sl = slice(i * m, (i + 1) * m)
            newP = []
            for h, P in enumerate(self.P):
                P = P.copy()
                A = self.A[h]
                Ad, noise = np.eye(m), np.zeros((m, m))
                for _ in range(d):
                    noise = A @ noise @ A.T + self.Q[h]
                    Ad = A @ Ad
                G = Ad - np.eye(m)
                drift = G @ X0[h] @ G.T if X0 is not None else np.zeros((m, m))
                stale = P[sl, sl] + drift + noise
                P[sl, :] = 0.0
                P[:, sl] = 0.0
                P[sl, sl] = stale
                newP.append(P)
            self.P = tuple(newP)
            self.converged, self._sd = False, None

    def _step(self, topology: Topology) -> None:
        if self._X0 is not None:
            if _rejoins(self.topology, topology):
                self._resume(topology, self.k)
            for r in topology[0] - self.topology[0]:
                self._silent_since[r] = (self.k, self._X(self.k - 1))  # X_{k-1}: its last estimate's step
        same = topology == self.topology
        if not same:
            if _rejoins(self.topology, topology):  # a stale error is waited out (module docstring)
                self.wait_until = self.k + self.rejoin
            self.topology, self.converged, self._sd = topology, False, None
        if self.converged:
            return
        ahead = self._ahead
        if ahead and not (ahead[0][0] == self.k and ahead[0][1] is self.P and ahead[0][2] == topology):
            ahead.clear()
        if not ahead and same and not topology[0]:  # the network of the step before, everyone alive
            self._fill_ahead(topology)
        if ahead:
            _, _, _, self.P, self.converged, self._sd = ahead.popleft()
            self._sd_silent = frozenset()
            return
        change = 0.0
        newP = []
        for h, (alive, Phi, S) in enumerate(self.dynamics.of(*topology)):
            P = self.P[h]
            full = len(alive) == self.n
            if full:
                Pa = P
            else:
                sel = self._sel(alive)
                ix = np.ix_(sel, sel)
                Pa = P[ix]
            Pn = self._propagate(Phi, Pa) + S
            Pn = 0.5 * (Pn + Pn.T)
            if Pn.size:
                scale = float(np.max(np.abs(Pn)))
                if scale > 0:
                    change = max(change, float(np.max(np.abs(Pn - Pa))) / scale)
            if not full:
                Pn, Pa = P.copy(), Pn
                Pn[ix] = Pa
            newP.append(Pn)
        self.P = tuple(newP)
        self._sd = None
        self.converged = change < CONVERGED_TOL

    def _fill_ahead(self, topology: Topology) -> None:
        """The next ``_chunk`` steps on ``topology`` (from step ``k``) and their σ at once: for a small block in
        closed form, P_{k+c} = Φ^{c+1} P Φ^{c+1}ᵀ + Σ_{s≤c} Φ^s Σ Φ^sᵀ (the powers kept per network, so a
        network that recurs costs two products per chunk), else step by step.  Converged is checked on the
        chunk's last step."""
        C = self._chunk
        stacks, change = [], 0.0
        for h, (_, Phi, S) in enumerate(self.dynamics.of(*topology)):
            P = self.P[h]
            if Phi.shape[0] <= POWERS_MAX:
                powers, noise = self._powers(Phi, S, C)
                st = powers @ P @ powers.swapaxes(1, 2)
                st += noise
                st = 0.5 * (st + st.swapaxes(1, 2))
            else:
                st = np.empty((C,) + P.shape)
                cur = P
                for c in range(C):
                    cur = self._propagate(Phi, cur) + S
                    cur = 0.5 * (cur + cur.T)
                    st[c] = cur
            if st.size:
                last, before = st[-1], st[-2] if C > 1 else P
                scale = float(np.max(np.abs(last)))
                if scale > 0:
                    change = max(change, float(np.max(np.abs(last - before))) / scale)
            stacks.append(st)
        done = change < CONVERGED_TOL
        P, entries = self.P, []
        for c in range(C):
            newP = tuple(st[c] for st in stacks)
            entries.append([self.k + c, P, topology, newP, done and c == C - 1, None])
            P = newP
        n, N, m = self.n, self.A.shape[0], self.m
        out = np.zeros((len(entries), n, n, N * m))
        for h in range(N):
            stack = np.stack([e[3][h] for e in entries])
            if np.all(np.isfinite(stack)):
                out[..., h * m : (h + 1) * m] = pair_sd(self.A[h], stack, n)
            else:
                out[..., h * m : (h + 1) * m] = np.inf
        out[:, np.arange(n), np.arange(n)] = 0.0
        if self.floor is not None:
            np.maximum(out, self.floor, out=out)
        for e, sd in zip(entries, out):
            e[5] = sd
            self._ahead.append(tuple(e))


_NO_CUTS: frozenset = frozenset()


class ForecastPool:
    """The forecasts of one in-process run, one per set of declared isolations some AV knows (``simulate``:
    an AV's forecast is the network as the messages it heard declare it; AVs that know the same share one,
    so an honest run keeps exactly one).  A new set starts as a clone of the largest known subset of it."""

    def __init__(self, make):
        self._make = make  # () → a DisagreementForecast from step 0
        self._by: dict[frozenset, list] = {}  # set of cuts → [forecast, the last step it was asked for]
        self._swept = -1

    def get(self, cuts: Mapping[tuple[str, str], int], k: int) -> DisagreementForecast:
        key = frozenset(cuts.items()) if cuts else _NO_CUTS
        hit = self._by.get(key)
        if hit is None:
            base = max((b for b in self._by if b <= key), key=len, default=None)
            f = self._make() if base is None else self._by[base][0].clone()
            f.declare(cuts)
            hit = self._by[key] = [f, k]
        hit[1] = k
        if len(self._by) > 1 and k != self._swept:
            self._swept = k  # knowledge only grows: a set nobody asked for since the step before is gone
            for b in [b for b, (_, used) in self._by.items() if used < k - 1]:
                del self._by[b]
        return hit[0]

    def __len__(self) -> int:
        return len(self._by)


MAX_PREFIX_STEPS = 5000  # nominal_rows gives up past this many steps without convergence


def nominal_rows(params) -> tuple[list[np.ndarray], list[np.ndarray]] | None:
    """Every AV's σ rows on the nominal network from step 1 until the forecast has converged, for
    :class:`NominalPrefix`: per AV i its in-neighbours (indices) and (K, their count, N·m) σ of A(e_j − e_i),
    step K's rows standing for every later step (a converged recursion no longer changes).  None without
    the detector's fields, or if the forecast has not converged within ``MAX_PREFIX_STEPS``."""
    f = forecast_of(params)
    if f is None:
        return None
    n = params.n
    nbrs = [np.array([j for j in np.flatnonzero(params.hears[i]) if j != i], dtype=int) for i in range(n)]
    rows: list[list[np.ndarray]] = [[] for _ in range(n)]
    for k in range(1, MAX_PREFIX_STEPS + 1):
        sd = f.sd(k, lambda _step: NOMINAL)
        for i in range(n):
            rows[i].append(sd[i, nbrs[i]])
        if f.converged:
            return nbrs, [np.stack(r) for r in rows]
    return None


class NominalPrefix:
    """One AV's forecast while its run is nominal, from rows computed once for the run (:func:`nominal_rows`,
    by the launcher): every agent process would otherwise run the same recursion itself, and on highway-32
    its transient (373 steps at ~10 ms) cost the 32 agents 647 ms of CPU per realtime step against 55 ms
    without the detector (docs/decisions/liars.md).  At the first step that is not nominal, the first
    declared isolation, or a start after step 1, it hands over to a forecast of its own (``make(start)``,
    ``forecast_of``), which computes from step 0 as it always would: the values it gives are that
    forecast's, bit for bit (``tests/unit/test_liars.py``).

    ``sd(k, ...)`` returns ``{i: row}`` — the one row its AV reads — with NaN for AVs that are not its
    in-neighbours (never judged)."""

    def __init__(self, i: int, nbrs: np.ndarray, rows: np.ndarray, n: int, make, dynamics, av_ids):
        self.i, self.nbrs, self.rows = i, np.asarray(nbrs, dtype=int), np.asarray(rows, dtype=float)
        self.n, self._make, self.dynamics, self._ids = n, make, dynamics, tuple(av_ids)
        self.real: DisagreementForecast | None = None
        self._seen = 0  # the last step it answered for on the nominal network

    def _hand_over(self, start: int) -> DisagreementForecast:
        if self.real is None:
            self.real = self._make(start)
        return self.real

    def sd(self, k: int, topology_of):
        if self.real is None and (k != self._seen + 1 or topology_of(k) != NOMINAL):
            self._hand_over(0 if self._seen > 0 or k <= 1 else k - 1)
        if self.real is not None:
            sd = self.real.sd(k, topology_of)
            return None if sd is None else {self.i: sd[self.i]}
        self._seen = k
        row = np.full((self.n, self.rows.shape[2]), np.nan)
        row[self.nbrs] = self.rows[min(k, self.rows.shape[0]) - 1]
        return {self.i: row}

    def declare(self, cuts: Mapping[tuple[str, str], int]) -> None:
        if cuts:
            self._hand_over(0).declare(cuts)

    def survives(self, j: int) -> bool:
        if self.real is not None:
            return self.real.survives(j)
        return bool(self.dynamics.survives(frozenset({self._ids[j]}), frozenset()))


def forecast_of(params, start: int = 0) -> DisagreementForecast | None:
    """The forecast of ``params`` (``ObserverParams`` with the detector's fields, else None) from ``start``."""
    if params.error_dynamics is None or params.initial_cov is None:
        return None
    return DisagreementForecast(
        params.error_dynamics,
        params.A,
        params.n,
        params.initial_cov,
        params.rejoin_steps,
        start,
        truth=params.truth_moment,
        Q=params.process_noise,
        floor=params.disagreement_sd,
        history=min(DisagreementForecast.HISTORY, _diameter(params.hears) + 2),
    )


def _diameter(hears: np.ndarray) -> int:
    """The most hops a declaration takes between two AVs of the network ``hears`` ([i, j]: i hears j)."""
    n = hears.shape[0]
    worst = 0
    for src in range(n):
        seen, frontier, d = {src}, [src], 0
        while frontier:
            nxt = [i for j in frontier for i in np.flatnonzero(hears[:, j]) if i not in seen]
            seen.update(nxt)
            frontier = list(dict.fromkeys(nxt))
            d += bool(frontier)
        worst = max(worst, d)
    return worst
