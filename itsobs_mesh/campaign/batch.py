"""The in-process campaign engine: many runs of one scenario and design stepped at once.

``simulate_batch`` is ``sim/simulate.py``'s loop with a leading *run* axis through the world, the fault
state, the neighbour gate and the observer step: the truth of all runs advances in one matrix product;
runs that share a configuration (who is live, who holds an estimate, whose messages arrived) step as one
network (``network_plan.NetworkPlan``: the AVs' maps stacked, the gate's residuals computed once for all
AVs); the others step per AV, each AV's posterior for every run in the same case one product with that
case's affine map (the very ``StepPlans`` map ``simulate`` uses). The gate's rules are
``estimation/gate.py``'s own array functions, its learnt scales kept per run. Random numbers come from each run's own streams, drawn in blocks in the order ``World`` draws
them, and message loss from the same keyed hash, so each run equals ``simulate`` of its seed and
schedule to rounding (tests/unit/test_campaign_batch.py checks 1e-9).

Runs are grouped by campaign group (a fault-free twin and its faulted runs); ``run_batched`` packs
groups of one scenario × grid point into batches of at most ``MAX_BATCH_RUNS`` runs (and
``MAX_BATCH_BYTES`` of result series).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from itsobs_mesh.analysis.alarms import AlarmTracker
from itsobs_mesh.analysis.observability import analyse_network
from itsobs_mesh.campaign.execute import Group, RunData, evaluate_group
from itsobs_mesh.campaign.network_plan import PLAN_CACHE, NetworkPlan, Residuals
from itsobs_mesh.campaign.runs import RunSpec, TopologyVerdicts
from itsobs_mesh.delivery import loss_draw
from itsobs_mesh.estimation.gate import NeighbourGate, gate_threshold, learn_scale, scale_forgotten
from itsobs_mesh.estimation.observer import Measurement, StepPlans
from itsobs_mesh.faults import FaultState, topology_changes
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import FaultSpec, Scenario
from itsobs_mesh.sim.world import World, initial_estimate, sensor_models

MAX_BATCH_RUNS = 1024
MAX_BATCH_BYTES = 1 << 30  # the result series of one batch (per run: (steps+1) × n × (N+1) float64)
DRAW_BLOCK = 256  # steps of random numbers drawn per run at a time
NETWORK_MIN_RUNS = 8  # runs sharing a configuration that earn it a network plan (or seen this often)


@dataclass(frozen=True)
class BatchResult:
    hdv_error: np.ndarray  # (R, steps+1, n, N)
    mse: np.ndarray  # (R, steps+1, n)
    estimates: np.ndarray | None  # (R, steps+1, n, Nm) when asked for
    alarms: list[list[dict]]


class _Streams:
    """Each run's random numbers, from its own ``World`` (``World.draw_block``), ``DRAW_BLOCK`` steps at a time."""

    def __init__(self, worlds: list):
        self.worlds = worlds
        self.block_start = 1
        self.U = self.Z = None

    def at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self.U is None or k >= self.block_start + DRAW_BLOCK:
            self.block_start = k
            blocks = [w.draw_block(DRAW_BLOCK) for w in self.worlds]
            self.U = np.stack([u for u, _ in blocks])
            self.Z = np.stack([z for _, z in blocks])
        t = k - self.block_start
        return self.U[:, t], self.Z[:, t]


class _Analysis:
    """analyse_network with a cache: the same topologies recur across runs."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.cache: dict = {}

    def __call__(self, scenario: Scenario, net: Network, with_pair: bool = False):
        key = (net.arcs, net.alive)
        hit = self.cache.get(key)
        if hit is None:
            hit = self.cache[key] = analyse_network(scenario, net, with_pair=False)
        return hit


def simulate_batch(
    scenario: Scenario,
    design: Any,
    seeds: list[int],
    schedules: list[tuple[FaultSpec, ...]],
    steps: int,
    *,
    gate: bool = True,
    keep_estimates: bool = False,
) -> BatchResult:
    """Run ``len(seeds)`` runs of ``scenario`` with ``design``, run r with seed ``seeds[r]`` and fault
    schedule ``schedules[r]``; equal to ``simulate(with_faults(scenario, schedules[r]), design, steps,
    seeds[r])`` for each r to rounding."""
    with _single_blas_thread():
        return _simulate_batch(scenario, design, seeds, schedules, steps, gate, keep_estimates)


def _single_blas_thread():
    from itsobs_mesh.design import blas_threads  # many small products: BLAS threads only oversubscribe

    return blas_threads(1)


def _simulate_batch(scenario, design, seeds, schedules, steps, gate, keep_estimates) -> BatchResult:
    batch = _Batch(scenario, design, seeds, schedules, steps, gate, keep_estimates)
    for k in range(1, steps + 1):
        batch.step(k)
    return batch.result()


def _mean_of_last_axis(a: np.ndarray, out: np.ndarray) -> None:
    """``out[:] = a.mean(axis=1)`` for a (K, few) array, as column sums (a reduction over a short last axis is
    several times slower)."""
    np.copyto(out, a[:, 0])
    for t in range(1, a.shape[1]):
        out += a[:, t]
    out *= 1.0 / a.shape[1]


class _Sensors:
    """The sensing AVs' stacked rows: one reading vector per run holds every sensing AV's, in AV order."""

    def __init__(self, scenario: Scenario, dim: int):
        sensors = sensor_models(scenario)
        av_ids = scenario.av_ids
        self.sensing = [i for i, a in enumerate(av_ids) if a in sensors]
        self.offsets: dict[int, tuple[int, int]] = {}
        off = 0
        for i in self.sensing:
            p = len(sensors[av_ids[i]].sigma)
            self.offsets[i] = (off, off + p)
            off += p
        rows = [sensors[av_ids[i]] for i in self.sensing]
        self.C = np.vstack([sm.C for sm in rows]) if rows else np.zeros((0, dim))
        self.sigma = np.concatenate([sm.sigma for sm in rows]) if rows else np.zeros(0)
        self.meas_of = {i: Measurement(np.zeros(0), sensors[av_ids[i]].C, sensors[av_ids[i]].R) for i in self.sensing}


class _Batch:
    """The state of every run of a batch, and one step of all of them (``simulate``'s loop body)."""

    def __init__(self, scenario, design, seeds, schedules, steps, gate, keep_estimates):
        self.scenario, self.seeds = scenario, list(seeds)
        self.params = params = design.params(scenario)
        R, n, N, dim = len(seeds), params.n, params.N, params.dim
        self.R, self.n, self.N, self.m = R, n, N, params.m
        self.base = Network.from_scenario(scenario)
        model = scenario.motion_model()
        self.A_big = np.kron(np.eye(N), model.A)
        self.B_big = np.kron(np.eye(N), model.B)
        self.sensors = _Sensors(scenario, dim)
        first = World(scenario, seeds[0])
        worlds = [first] + [first.with_seed(seed) for seed in seeds[1:]]
        self.streams = _Streams(worlds)
        self.deadline_ms = scenario.dt * 1000.0
        self.in_nbrs = [tuple(j for j in range(n) if j != i and params.hears[i, j]) for i in range(n)]
        gates = [NeighbourGate.for_params(params) for _ in range(n)]  # structure and prediction; state below
        self.gstate = _GateState(R, n, N)
        self.steppers = [
            _AvStepper(
                i,
                params,
                StepPlans(params, i),
                gates[i],
                gate,
                self.in_nbrs[i],
                self.sensors.offsets,
                self.sensors.meas_of,
            )
            for i in range(n)
        ]
        self.x = np.stack([w.x for w in worlds])
        self.est = np.tile(initial_estimate(scenario), (R, n, 1))
        self.has = np.ones((R, n), dtype=bool)
        # step-major while running: a step writes one contiguous slab (result() hands them run-major)
        self.mse = np.empty((steps + 1, R, n))
        self.err = np.empty((steps + 1, R, n, N))
        self.kept = np.empty((steps + 1, R, n, dim)) if keep_estimates else None
        self.gate_on = gate
        self.residuals = Residuals(self.sensors.C, self.sensors.offsets, self.A_big, N, params.m)
        self.plans: dict[bytes, NetworkPlan] = {}
        self.seen: dict[bytes, int] = {}
        self._record(0)
        self.states = [FaultState() for _ in range(R)]
        self.by_step: list[dict[int, list[FaultSpec]]] = []
        for sched in schedules:
            d: dict[int, list[FaultSpec]] = defaultdict(list)
            for f in sched:
                d[f.at].append(f)
            self.by_step.append(d)
        self.fault_steps = {k for d in self.by_step for k in d}
        analysis = _Analysis(scenario)
        self.trackers = [AlarmTracker(scenario, analyse=analysis) for _ in range(R)]
        self._delivery_cache: dict[FaultState, tuple[np.ndarray, np.ndarray, list]] = {}
        self.nominal_D, self.nominal_active, _ = self._delivery(FaultState())
        self.faulted = np.zeros(R, dtype=bool)

    def _record(self, k: int) -> None:
        d = self.est - self.x[:, None, :]
        d *= d
        e = self.err[k]  # per-HDV MSE (the mean over its m states); the AV's MSE is their mean
        _mean_of_last_axis(d.reshape(-1, self.m), e.reshape(-1))
        if not self.has.all():
            e[~self.has] = np.nan
        _mean_of_last_axis(e.reshape(-1, self.N), self.mse[k].reshape(-1))
        if self.kept is not None:
            self.kept[k] = np.where(self.has[:, :, None], self.est, np.nan)

    def _delivery(self, state: FaultState):
        """Per fault state: D[i, j] (j's message reaches i before loss draws), who is active, the lossy arcs."""
        hit = self._delivery_cache.get(state)
        if hit is None:
            av_ids, n = self.scenario.av_ids, self.n
            D = np.zeros((n, n), dtype=bool)
            lossy = []
            for i in range(n):
                for j in self.in_nbrs[i]:
                    arc = (av_ids[j], av_ids[i])
                    if state.arc_blocked(arc) or state.silent(arc[0]) or state.delay_of(arc) >= self.deadline_ms:
                        continue
                    D[i, j] = True
                    p = state.loss_of(arc)
                    if p > 0:
                        lossy.append((i, j, arc, p))
            active = np.array([not state.silent(a) for a in av_ids])
            hit = self._delivery_cache[state] = (D, active, lossy)
        return hit

    def _apply_faults(self, k: int) -> None:
        av_ids = self.scenario.av_ids
        for r in range(self.R):
            fs = self.by_step[r].get(k)
            if not fs:
                continue
            for f in fs:
                self.states[r] = self.states[r].apply(f, self.base)
                if f.kind in ("kill", "restart"):
                    a = av_ids.index(f.av)
                    self.has[r, a] = False
                    if f.kind == "restart":
                        self.gstate.reset(r, a)
            if any(topology_changes(f) for f in fs):
                self.trackers[r].update(k, self.states[r].network(self.base))
            self.faulted[r] = self.states[r] != FaultState()

    def _deliveries(self, k: int):
        """(heard_by, active): the nominal (n, n) matrix and None when no run has a fault, else per run."""
        if not self.faulted.any():
            return self.nominal_D, None
        R, n = self.R, self.n
        Ds = np.broadcast_to(self.nominal_D, (R, n, n)).copy()
        act = np.broadcast_to(self.nominal_active, (R, n)).copy()
        for r in np.flatnonzero(self.faulted):
            D, a_r, lossy = self._delivery(self.states[r])
            Ds[r], act[r] = D, a_r
            for i, j, arc, p in lossy:
                if loss_draw(self.seeds[r], k, arc) < p:
                    Ds[r, i, j] = False
        return Ds, act

    def step(self, k: int) -> None:
        if k in self.fault_steps:
            self._apply_faults(k)
        u, z = self.streams.at(k)
        self.x = self.x @ self.A_big.T + u @ self.B_big.T
        Y = self.x @ self.sensors.C.T + self.sensors.sigma * z  # (R, P)
        heard_by, act = self._deliveries(k)
        new, new_has = self.est.copy(), self.has.copy()
        rest = self._network_step(heard_by, act, Y, new, new_has)
        if rest is None or len(rest):
            for st in self.steppers:
                st.step(self.est, self.has, Y, heard_by, act, self.gstate, new, new_has, self.N, self.m, rest)
        self.est, self.has = new, new_has
        self._record(k)

    def _network_step(self, heard_by, act, Y, new, new_has) -> np.ndarray | None:
        """Step the runs whose configuration has a network plan (``network_plan.py``); returns the runs
        left for the per-AV steppers (None: all of them)."""
        finite = np.ones(self.R, dtype=bool)
        # a zero weight times a non-finite estimate is not zero: such runs go per AV (a sum is finite when
        # every term is, barring overflow, which only sends runs per AV too)
        if not np.isfinite(self.est.sum()):
            finite = np.isfinite(self.est).all(axis=(1, 2))
            if not finite.any():
                return None
        elif heard_by.ndim == 2 and act is None and self.has.all():  # every run in the nominal configuration
            plan = self._plan(b"nominal", self.R, np.ones(self.n, bool), heard_by, np.ones(self.n, bool))
            if plan is None:
                return None
            plan.step(self.est, Y, slice(None), self.gstate, new, new_has, self.residuals)
            return np.zeros(0, dtype=np.int64)
        R, n = self.R, self.n
        live = act if act is not None else np.ones((R, n), dtype=bool)
        H = (heard_by if heard_by.ndim == 3 else heard_by[None]) & self.has[:, None, :] & live[:, :, None]
        own = self.has & live
        packed = np.packbits(np.concatenate([H.reshape(R, -1), own, live], axis=1), axis=1)
        keys, inverse, counts = np.unique(packed, axis=0, return_inverse=True, return_counts=True)
        order = np.argsort(inverse.ravel(), kind="stable")
        rest = [order[:0]]
        for u, runs in enumerate(np.split(order, np.cumsum(counts)[:-1])):
            if not finite.all():
                rest.append(runs[~finite[runs]])
                runs = runs[finite[runs]]
                if not len(runs):
                    continue
            r0 = int(runs[0])
            plan = self._plan(keys[u].tobytes(), len(runs), own[r0], H[r0], live[r0])
            if plan is None:
                rest.append(runs)
                continue
            plan.step(self.est, Y, runs, self.gstate, new, new_has, self.residuals)
        return np.sort(np.concatenate(rest))

    def _plan(self, key: bytes, runs: int, own, heard, live) -> NetworkPlan | None:
        """The configuration's network plan: built when enough runs share it or it keeps recurring."""
        plan = self.plans.get(key)
        if plan is None:
            seen = self.seen[key] = self.seen.get(key, 0) + 1
            if runs < NETWORK_MIN_RUNS and seen < 3:
                if len(self.seen) > 100 * PLAN_CACHE:
                    self.seen.clear()
                return None
            if len(self.plans) >= PLAN_CACHE:
                self.plans.clear()
            plan = self.plans[key] = NetworkPlan(
                self.steppers, self.gstate, self.residuals, self.sensors.C.shape[0], own, heard, live, self.gate_on
            )
        return plan

    def result(self) -> BatchResult:
        alarms = [[a.to_json() for a in t.alarms] for t in self.trackers]
        # run-major, each run contiguous: what reads a run (rows, invariants) then stays within its own memory
        err, mse = (np.ascontiguousarray(np.moveaxis(a, 0, 1)) for a in (self.err, self.mse))
        kept = None if self.kept is None else np.ascontiguousarray(np.moveaxis(self.kept, 0, 1))
        return BatchResult(err, mse, kept, alarms)


@dataclass(frozen=True)
class _Case:
    """What AV i does in the runs of one case (own estimate present, which neighbours heard)."""

    usable: tuple[int, ...]  # estimates that enter the prior (sorted; i itself if present)
    src: tuple[int, ...]  # readings the gate judges by (own, if it has an estimate, and heard neighbours')
    used: tuple[int, ...]  # readings that enter the update
    gated: bool
    plan: Any
    y_index: np.ndarray  # columns of Y holding the used readings, in order
    src_index: np.ndarray  # columns of Y holding the gate's sources, in order


class _AvStepper:
    """AV i's step for every run of a batch, grouped by case."""

    def __init__(self, i, params, plan, gate_obj, gate, nbrs, offsets, meas_of):
        self.i, self.params, self.plan, self.gate_obj, self.gate = i, params, plan, gate_obj, gate
        self.nb = np.array(nbrs, dtype=int)
        self.offsets, self.meas_of = offsets, meas_of
        self.weights = 2 ** np.arange(len(nbrs))[::-1]
        self.cases: dict[tuple[bool, int], _Case | None] = {}

    def _cols(self, avs) -> np.ndarray:
        cols = [np.arange(*self.offsets[j]) for j in avs]
        return np.concatenate(cols) if cols else np.zeros(0, dtype=int)

    def case(self, own: bool, code: int) -> _Case | None:
        key = (own, code)
        if key in self.cases:
            return self.cases[key]
        i, offsets = self.i, self.offsets
        bits = [(code >> (len(self.nb) - 1 - t)) & 1 for t in range(len(self.nb))]
        js = [int(j) for j, b in zip(self.nb, bits) if b]
        usable = tuple(sorted(([i] if own else []) + js))
        if not usable:
            self.cases[key] = None  # a restarted AV that heard nobody yet waits
            return None
        src = [j for j in js if j in offsets]
        if own and i in offsets:
            src = sorted(src + [i])
        used = tuple(sorted(src + ([i] if (not own and i in offsets) else [])))
        plan = self.plan._plan(usable, used, {j: self.meas_of[j] for j in used})
        c = _Case(usable, tuple(src), used, bool(self.gate and own and src), plan, self._cols(used), self._cols(src))
        self.cases[key] = c
        return c

    def step(self, est, has, Y, heard_by, live, gstate, new, new_has, N, m, sel=None) -> None:
        """AV i's posterior in the runs ``sel`` (run indices; None: all), grouped by case."""
        i = self.i
        rows = slice(None) if sel is None else sel
        own = has[rows, i]
        if len(self.nb):
            if heard_by.ndim == 3:
                hb = heard_by[:, i, self.nb] if sel is None else heard_by[sel, i][:, self.nb]
            else:
                hb = heard_by[i, self.nb][None, :]
            heard = hb & has[rows][:, self.nb]
            codes = heard.astype(np.int64) @ self.weights
        else:
            codes = np.zeros(own.shape[0], dtype=np.int64)
        key = codes * 2 + own
        if live is not None:
            key = np.where(live[rows, i], key, -1)
        first = int(key[0])
        if (key == first).all():
            groups = [(first, rows)]
        else:
            everyone = np.arange(has.shape[0]) if sel is None else sel
            groups = [(int(k), everyone[key == k]) for k in np.unique(key)]
        for k, runs in groups:
            if k < 0:
                continue
            c = self.case(bool(k & 1), k >> 1)
            if c is None:
                continue
            X = est[runs][:, c.usable]
            Yr = Y[runs]
            if c.gated:
                X = _gate(self.gate_obj, self.params, i, self.meas_of, c, X, Yr, gstate, runs, N, m)
            post = X.reshape(X.shape[0], -1) @ c.plan.M.T
            if c.used:
                post += Yr[:, c.y_index] @ c.plan.G.T
            new[runs, i] = post
            new_has[runs, i] = True


class _GateState:
    """Every run's ``NeighbourGate`` state, as arrays: the learnt scales s_lh per (run, AV, source, HDV), the
    number of steps each AV's gate has judged, the step each source was last among them (written, as the
    gate does, when the set of sources changes), and which set of sources the gate held at its last
    judgement (``key``: -1 none yet)."""

    def __init__(self, R: int, n: int, N: int):
        self.scale = np.full((R, n, n, N), np.nan)
        self.calls = np.zeros((R, n), dtype=np.int64)
        self.last = np.full((R, n, n), -(1 << 40), dtype=np.int64)
        self.key = np.full((R, n), -1, dtype=np.int64)
        self.keys: dict[tuple, int] = {}
        self.sources: list[tuple] = []  # key id -> its sources

    def reset(self, r: int, a: int) -> None:
        """A restarted AV is a new process: its gate starts afresh."""
        self.scale[r, a] = np.nan
        self.calls[r, a] = 0
        self.last[r, a] = -(1 << 40)
        self.key[r, a] = -1

    def key_id(self, src: tuple) -> int:
        kid = self.keys.setdefault(src, len(self.keys))
        if kid == len(self.sources):
            self.sources.append(src)
        return kid

    def sources_changed(self, runs: np.ndarray, me: int, src: tuple, kid: int, calls: np.ndarray, forget: float):
        """AV ``me`` judges by a new set of sources ``src`` in ``runs`` (its clock now ``calls``): the old set
        was last heard at the judgement before, and a source unheard for longer than the scales' memory
        starts afresh (``NeighbourGate._scales``)."""
        old = self.key[runs, me]
        for k in np.unique(old[old >= 0]):
            rk = old == k
            self.last[runs[rk][:, None], me, np.array(self.sources[k])[None, :]] = (calls[rk] - 1)[:, None]
        cols = np.array(src)
        stale = scale_forgotten(calls[:, None], self.last[runs, me][:, cols], forget)
        sc = self.scale[runs, me][:, cols]
        sc[stale] = np.nan
        self.scale[runs[:, None], me, cols[None, :]] = sc
        self.key[runs, me] = kid


def _gate(gate_obj, params, me, meas_of, c: _Case, X, Yr, gs: _GateState, runs, N, m):
    """``NeighbourGate.filter`` for many runs at once: the gate's own cached structure and predicted
    innovation covariances, its threshold, and its scale bookkeeping (``_scales``), per run."""
    sources = [(l, meas_of[l]) for l in c.src]
    CAT, G, pred, ratio, sensed, judged, me_row = gate_obj._stacked(params.A, me, c.usable, sources)
    src = list(c.src)
    sl = isinstance(runs, slice)
    rows = slice(None) if sl else runs
    gs.calls[rows, me] += 1
    calls = gs.calls[rows, me]
    kid = gs.key_id(c.src)
    changed = gs.key[rows, me] != kid
    if changed.any():  # a new set of sources
        gs.sources_changed(np.arange(gs.key.shape[0])[rows][changed], me, c.src, kid, calls[changed], gate_obj.forget)
    s_all = gs.scale[:, me, src] if sl else gs.scale[runs, me][:, src]
    Rg, J = X.shape[:2]
    r = (X.reshape(Rg * J, -1) @ CAT).reshape(Rg, J, -1)  # (2-D products: numpy's 3-D ones miss BLAS)
    r -= Yr[:, c.src_index][:, None, :]
    r *= r
    e2 = (r.reshape(Rg * J, -1) @ G).reshape(Rg, J, -1)  # (Rg, J, S·N)
    own2 = e2[:, me_row]
    s_all, learnt = learn_scale(s_all.reshape(own2.shape), own2, gate_obj.forget)
    # the gate's q = e2 / threshold > 1, without the division (the threshold is ≥ 0; 0 only when nothing is predicted)
    wild = judged[None] & (e2 > gate_threshold(s_all[:, None, :], ratio[None], pred[None], gate_obj.sigmas))
    upd = np.where(sensed[None], learnt, np.nan).reshape(-1, len(src), N)
    if sl:
        gs.scale[:, me, src] = upd
    else:
        gs.scale[runs[:, None], me, np.array(src)[None, :]] = upd
    if not wild.any():
        return X
    w = wild.reshape(X.shape[0], J, len(src), N).any(axis=2)  # (Rg, J, N)
    Xb = X.reshape(X.shape[0], J, N, m)
    Xb = np.where(w[..., None], Xb[:, me_row][:, None], Xb)
    return Xb.reshape(X.shape)


def run_batched(pending: list, finished: Callable, jobs: int = 1) -> None:
    """Run pending (index, group) pairs batch by batch; ``finished(index, result)`` per group."""
    batches = _batches(pending)
    if jobs <= 1:
        for batch in batches:
            for i, res in _run_batch(batch):
                finished(i, res)
        return
    from concurrent.futures import as_completed

    from itsobs_mesh.campaign.workers import worker_pool

    with worker_pool(jobs) as pool:
        futures = [pool.submit(_run_batch, b) for b in _split(batches, jobs)]
        for fut in as_completed(futures):
            for i, res in fut.result():
                finished(i, res)


def _batches(pending: list) -> list[list]:
    by_key: dict[tuple, list] = defaultdict(list)
    for i, g in pending:
        by_key[(g.twin.scenario, g.twin.point, g.steps)].append((i, g))
    out = []
    for items in by_key.values():
        g0 = items[0][1]
        n, N = len(g0.scenario.avs), len(g0.scenario.hdvs)
        cap = max(1, min(MAX_BATCH_RUNS, MAX_BATCH_BYTES // ((g0.steps + 1) * n * (N + 1) * 8)))
        cur, size = [], 0
        for i, g in items:
            runs = 1 + len(g.runs)
            if cur and size + runs > cap:
                out.append(cur)
                cur, size = [], 0
            cur.append((i, g))
            size += runs
        if cur:
            out.append(cur)
    return out


def _split(batches: list[list], jobs: int) -> list[list]:
    """Split batches so that every worker has work (a batch is cut into parts of whole groups)."""
    out = []
    for b in batches:
        parts = min(jobs, len(b)) if len(batches) < jobs else 1
        size = -(-len(b) // parts)
        out += [b[t : t + size] for t in range(0, len(b), size)]
    return out


def _run_batch(batch: list) -> list:
    g0: Group = batch[0][1]
    runs: list[RunSpec] = [r for _, g in batch for r in (g.twin, *g.runs)]
    res = simulate_batch(g0.scenario, g0.design, [r.seed for r in runs], [r.faults for r in runs], g0.steps)
    index = {r.run: t for t, r in enumerate(runs)}
    verdicts = TopologyVerdicts(g0.scenario, g0.design)  # the batch's groups share scenario and design
    out = []
    for i, g in batch:
        data = {}
        for r in (g.twin, *g.runs):
            t = index[r.run]
            data[r.run] = RunData(res.hdv_error[t], res.mse[t], res.alarms[t])
        out.append((i, evaluate_group(g, data, verdicts)))
    return out
