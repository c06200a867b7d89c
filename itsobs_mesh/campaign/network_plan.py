"""The whole network's observer step for the runs of a batch that share one configuration.

A *configuration* is what decides every AV's affine map at a step: which AVs are live, which hold an
estimate, and whose messages reached whom.  Runs that share one — every run of a fault-free batch, at
every step — step together here: the AVs' maps (the very ``StepPlans`` maps ``simulate`` uses) are
stacked into one network map, which is block-diagonal over the HDVs (docs/design.md §1: weights, gains
and sensor rows are per HDV), so the step is one batched product per HDV for all runs and AVs at once.
The neighbour gate's residual ``y_l − C_l A x̂_j`` is the same for every AV that judges ``j`` by ``l``:
it is computed once per (run, j, l) and every AV's tests read it through index arrays built with the
gate's own structure and prediction (``NeighbourGate._stacked``).  Blocks the gate drops are put back
as a correction ``M_ij,h (x̂_i,h − x̂_j,h)``, the same as using AV i's own block in their place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from itsobs_mesh.estimation.gate import gate_threshold, learn_scale


class Residuals:
    """Every reading's ``C_l A`` with the readings' rows grouped by (sensing AV l, HDV h), so that
    ‖y_l − C_l A x̂_j‖²_h of every (j, l, h) is one product and one grouped sum (``e2``)."""

    def __init__(self, C: np.ndarray, offsets: dict[int, tuple[int, int]], A_big: np.ndarray, N: int, m: int):
        groups: dict[tuple[int, int], list[int]] = {}
        for l in sorted(offsets):
            lo, hi = offsets[l]
            for row in range(lo, hi):
                for h in np.flatnonzero(np.abs(C[row].reshape(N, m)).sum(axis=1) > 0):
                    groups.setdefault((l, int(h)), []).append(row)  # (a sensor row measures one HDV)
        self.col_of = {g: c for c, g in enumerate(groups)}  # (l, h) -> column of e2
        self.ncols = len(groups)
        # each group padded to the largest with a zero reading row (index P), so the sum is over a fixed axis
        P = C.shape[0]
        self.width = max((len(rows) for rows in groups.values()), default=0)
        self.perm = np.array([rows + [P] * (self.width - len(rows)) for rows in groups.values()], dtype=np.int64)
        self.perm = self.perm.reshape(-1)
        CA = np.vstack([C @ A_big, np.zeros((1, C.shape[1]))])
        self.CA_T = np.ascontiguousarray(CA[self.perm].T)

    def e2(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """(R, n·ncols): ‖y_l − C_l A x̂_j‖² per (run, j, (l, h)) of estimates X (R, n, dim), readings Y (R, P)."""
        R, n = X.shape[:2]
        r = (X.reshape(R * n, -1) @ self.CA_T).reshape(R, n, -1)
        Yp = np.concatenate([Y, np.zeros((R, 1))], axis=1)
        r -= Yp[:, self.perm][:, None, :]
        r *= r
        r = r.reshape(R * n, self.ncols, self.width)
        e2 = r[:, :, 0].copy()
        for t in range(1, self.width):
            e2 += r[:, :, t]
        return e2.reshape(R, -1)


PLAN_CACHE = 256  # configurations kept (fault states and loss patterns come and go)
PER_HDV_FROM = 4  # HDVs from which the step is a product per HDV rather than one with the whole map


@dataclass(frozen=True)
class _GateTests:
    """Every gated AV's tests of one configuration as flat index arrays (see ``NetworkPlan.gate``)."""

    gated: np.ndarray  # AVs whose gate judges
    kids: np.ndarray  # their source-set ids (``_GateState.key_id``)
    srcs: tuple[tuple[int, ...], ...]  # their sources
    u_e2: np.ndarray  # per scale entry (i, l, h): own innovation's column in e2 (flattened over (n, ncols))
    u_scale: np.ndarray  # its index in the scale flattened over (n, n, N)
    t_e2: np.ndarray  # per test (i, j, l, h): e2's column of (j, l, h)
    t_u: np.ndarray  # the scale entry it is judged against
    t_ratio: np.ndarray  # tr S_jlh / tr S_ilh
    t_pred: np.ndarray  # tr S_jlh
    t_i: np.ndarray
    t_j: np.ndarray
    t_h: np.ndarray
    c_e2: np.ndarray  # the columns of e2 some test reads
    c_floor: np.ndarray  # the least threshold floor G² tr S among their tests


class NetworkPlan:
    """One configuration's step for all AVs: ``step`` writes the posteriors of the runs given."""

    def __init__(self, steppers, gs, residuals: Residuals, P: int, own, heard, live, gate_on: bool):
        p = steppers[0].params
        n, N, m, dim = p.n, p.N, p.m, p.dim
        self.n, self.N, self.m, self.dim = n, N, m, dim
        self.forget, self.sigmas = steppers[0].gate_obj.forget, steppers[0].gate_obj.sigmas
        cases = []
        for i, st in enumerate(steppers):
            c = None
            if live[i]:
                code = int(heard[i, st.nb].astype(np.int64) @ st.weights) if len(st.nb) else 0
                c = st.case(bool(own[i]), code)
            cases.append(c)
        M = np.zeros((n, dim, n, dim))
        G = np.zeros((n, dim, P))
        for i, c in enumerate(cases):
            if c is None:
                continue
            for t, j in enumerate(c.usable):
                M[i, :, j] = c.plan.M[:, t * dim : (t + 1) * dim]
            if c.used:
                G[i][:, c.y_index] = c.plan.G
        self.active = np.array([c is not None for c in cases])
        self.all_active = bool(self.active.all())
        M6 = M.reshape(n, N, m, n, N, m)
        diag = np.zeros_like(M6)
        for h in range(N):
            diag[:, h, :, :, h, :] = M6[:, h, :, :, h, :]
        # block-diagonal over the HDVs (always so: per-HDV weights, gains and sensor rows): one product per
        # HDV costs 1/N of the whole map's; with few HDVs the whole map wins (no reordering of the states)
        self.per_hdv = N >= PER_HDV_FROM and bool(np.array_equal(diag, M6))
        if self.per_hdv:  # (N, n·m, n·m), transposed for X @ Mᵀ
            self.MhT = np.ascontiguousarray(np.stack([M6[:, h, :, :, h, :].reshape(n * m, n * m).T for h in range(N)]))
        else:
            self.MT = np.ascontiguousarray(M.reshape(n * dim, n * dim).T)
        self.blocks = M.reshape(n, dim, n, N, m)  # for the gate's corrections
        self.GT = np.ascontiguousarray(G.reshape(n * dim, P).T) if P else None
        self.tests = _gate_tests(steppers, gs, cases, residuals, N) if gate_on and residuals.ncols else None

    def step(self, est, Y, runs, gs, new, new_has, residuals: Residuals) -> None:
        """Posteriors of ``runs`` (a slice or run indices) from ``est`` (R, n, dim) and readings ``Y``."""
        X = est[runs]
        Yr = Y[runs]
        Rg = X.shape[0]
        n, N, m, dim = self.n, self.N, self.m, self.dim
        wild = None
        if self.tests is not None and len(self.tests.gated):
            wild = self._gate(X, Yr, runs, gs, residuals)
        if self.per_hdv:  # (a loop of 2-D products: numpy's stacked matmul does not reach BLAS here)
            Xh = np.ascontiguousarray(X.reshape(Rg, n, N, m).transpose(2, 0, 1, 3)).reshape(N, Rg, n * m)
            post = np.empty((Rg, n, N, m))
            for h in range(N):
                post[:, :, h] = (Xh[h] @ self.MhT[h]).reshape(Rg, n, m)
            post = post.reshape(Rg, n * dim)
        else:
            post = X.reshape(Rg, n * dim) @ self.MT
        if self.GT is not None:
            post += Yr @ self.GT
        post = post.reshape(Rg, n, dim)
        if wild is not None:
            self._put_back(post, X, wild)
        if self.all_active:
            new[runs] = post
            new_has[runs] = True
        else:
            act = np.flatnonzero(self.active)
            if isinstance(runs, slice):
                new[:, act] = post[:, act]
                new_has[:, act] = True
            else:
                new[runs[:, None], act[None, :]] = post[:, act]
                new_has[runs[:, None], act[None, :]] = True

    def _gate(self, X, Yr, runs, gs, residuals: Residuals):
        """The gate of every gated AV for these runs: its clock and source memory, its scales, its tests;
        returns (run rows, AV, neighbour, HDV) of the blocks it drops, or None."""
        t = self.tests
        sl = isinstance(runs, slice)
        R = gs.calls.shape[0]
        if sl:
            gs.calls[:, t.gated] += 1
            calls = gs.calls[:, t.gated]
            changed = gs.key[:, t.gated] != t.kids
        else:
            gs.calls[runs[:, None], t.gated[None, :]] += 1
            calls = gs.calls[runs[:, None], t.gated[None, :]]
            changed = gs.key[runs[:, None], t.gated[None, :]] != t.kids
        if changed.any():  # a new set of sources for some AV: its memory rule (``_GateState.sources_changed``)
            rows = np.arange(R)[runs]
            for g in np.flatnonzero(changed.any(axis=0)):
                ch = changed[:, g]
                me = int(t.gated[g])
                gs.sources_changed(rows[ch], me, t.srcs[g], int(t.kids[g]), calls[ch, g], self.forget)
        scale = gs.scale.reshape(R, -1)
        s = scale[:, t.u_scale] if sl else scale[runs[:, None], t.u_scale[None, :]]
        e2 = residuals.e2(X, Yr)  # every AV's estimate against every reading, once
        own2 = e2[:, t.u_e2]
        s, upd = learn_scale(s, own2, self.forget)
        if sl:
            scale[:, t.u_scale] = upd
        else:
            scale[runs[:, None], t.u_scale[None, :]] = upd
        # a test fails only where e2 exceeds the threshold's floor G² tr S_jlh (which depends on (j, l, h)
        # alone: a zero scale): look there
        suspect = (e2[:, t.c_e2] > t.c_floor).any(axis=1)
        if not suspect.any():
            return None
        rs = np.flatnonzero(suspect)
        wild = e2[rs][:, t.t_e2] > gate_threshold(s[rs][:, t.t_u], t.t_ratio, t.t_pred, self.sigmas)
        if not wild.any():
            return None
        rr, tt = np.nonzero(wild)
        rr = rs[rr]
        keys = np.unique(np.stack([rr, t.t_i[tt], t.t_j[tt], t.t_h[tt]], axis=1), axis=0)
        return keys

    def _put_back(self, post, X, keys) -> None:
        """AV i uses its own block h in place of neighbour j's: add M_ij,h (x̂_i,h − x̂_j,h)."""
        Xb = X.reshape(X.shape[0], self.n, self.N, self.m)
        rr, ii, jj, hh = keys.T
        delta = Xb[rr, ii, hh] - Xb[rr, jj, hh]  # (K, m)
        B = self.blocks[ii, :, jj, hh, :]  # (K, dim, m): the columns of j's block h in AV i's map
        np.add.at(post, (rr, ii), np.einsum("kab,kb->ka", B, delta))


def _gate_tests(steppers, gs, cases, residuals: Residuals, N: int) -> _GateTests:
    """Index arrays of every gated AV's tests, from the gate's own cached structure (``_stacked``)."""
    n = len(steppers)
    col_of, ncols = residuals.col_of, residuals.ncols
    gated, kids, srcs = [], [], []
    u_e2, u_scale, u_at = [], [], {}
    t_e2, t_u, t_ratio, t_pred, t_i, t_j, t_h = [], [], [], [], [], [], []
    for i, c in enumerate(cases):
        if c is None or not c.gated:
            continue
        st = steppers[i]
        sources = [(l, st.meas_of[l]) for l in c.src]
        _, _, pred, ratio, sensed, judged, _ = st.gate_obj._stacked(st.params.A, i, c.usable, sources)
        gated.append(i)
        kids.append(gs.key_id(c.src))
        srcs.append(c.src)
        for t, l in enumerate(c.src):
            for h in range(N):
                col = t * N + h
                if not sensed[col]:
                    continue
                u_at[(i, l, h)] = len(u_e2)
                u_e2.append(i * ncols + col_of[(l, h)])
                u_scale.append((i * n + l) * N + h)
                for jr, j in enumerate(c.usable):
                    if judged[jr, col]:
                        t_e2.append(j * ncols + col_of[(l, h)])
                        t_u.append(u_at[(i, l, h)])
                        t_ratio.append(ratio[jr, col])
                        t_pred.append(pred[jr, col])
                        t_i.append(i)
                        t_j.append(j)
                        t_h.append(h)
    ints = lambda v: np.array(v, dtype=np.int64)  # noqa: E731
    least: dict[int, float] = {}
    for col, pr in zip(t_e2, t_pred):
        least[col] = min(pr, least.get(col, np.inf))
    return _GateTests(
        ints(gated),
        ints(kids),
        tuple(srcs),
        ints(u_e2),
        ints(u_scale),
        ints(t_e2),
        ints(t_u),
        np.array(t_ratio, dtype=float),
        np.array(t_pred, dtype=float),
        ints(t_i),
        ints(t_j),
        ints(t_h),
        ints(list(least)),
        gate_threshold(0.0, 0.0, np.array(list(least.values()), dtype=float), steppers[0].gate_obj.sigmas),
    )
