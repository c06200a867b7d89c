"""``design_scenario``: weights and gains for a scenario, from starting points through the nominal optimum
to a design that every tolerated single failure leaves stable.

Steps (``_Designer``, one method each):

1. **sub-problems** (``subproblems.build_subs``) and the optimisation problems over them: one per sub with
   fixed weights (``paper``), one for all subs sharing one W (``designed``), one per HDV (``per-hdv``).
2. **starting points** (``starts``).  With designed weights a constructive start is always stable: AVs
   that hear an observable set of sensors ("roots") use their local Kalman gain and weigh only
   themselves, every other AV puts almost all weight on an in-neighbour one hop closer to a root (a short
   delay line behind a well-observing AV), so Φ is nearly block-triangular with spectral radius max(ρ of
   the local filters, the small self-weight).  With fixed weights the start is the local Kalman gains and,
   if those are not stabilising, ``solver.solve`` runs its discount homotopy.  When the HDV is not
   detectable from the sensors an AV can ever hear, the reason says so before any optimisation.
3. **nominal design** (``solve_all``): the best start's L-BFGS optimum.
4. **fault tolerance**.  MSE-optimal nominal gains are fragile (on platoon-16, 18 of its 38 tolerated
   failures have ρ ≥ 1 with them, none with local Kalman gains).  When a tolerated case has ρ ≥ 1:

   * effort ``fast`` (the default): per problem, walk from the optimum towards the local Kalman gains and
     stop at the first point stable on every tolerated case (``blend_towards_local``: a grid, then
     bisection; eigenvalue checks only).  Where the local Kalman gains are not stable on every case
     either, the least unstable point of that line is kept and the design says which failures stay
     uncovered (``fault_tolerant`` False).
   * effort ``full``: from there, minimise J_nominal + λ/|cases| Σ log J_case over the failures not yet
     stable (an active set; a feasible start needs no homotopy).

``progress(done, total, stage)``, if given, is called as the problems of each step are solved (``total``
may grow when the fault-tolerant redesign adds rounds).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from itsobs_mesh.design.blas import blas_threads
from itsobs_mesh.design.fault_tolerance import tolerated_failure_networks
from itsobs_mesh.design.problem import Problem
from itsobs_mesh.design.record import Design, DesignError, certified_design
from itsobs_mesh.design.solver import Solve, solve
from itsobs_mesh.design.subproblems import Case, Sub, build_subs, local_gains_sub, nominal_case
from itsobs_mesh.graph.network import Network, scenario_weights, surviving_weights
from itsobs_mesh.graph.union_find import DisjointSets
from itsobs_mesh.scenario import Scenario

WEIGHT_DESIGNS = ("paper", "designed", "per-hdv")  # which weights a design optimises (the scenario's own: "paper")
EFFORTS = ("fast", "full")
OBJECTIVES = ("ratio", "mse")
METHOD_NAMES = {"paper": "paper-weights+optimal-K", "designed": "designed-W+K", "per-hdv": "per-hdv-W+K"}

Progress = Callable[[int, int, str], None]  # (problems done, problems in total so far, stage)

BLEND_GRID = (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 0.0)  # fractions from local gains to the optimum
ACTIVE_SET_ROUNDS = 6
# effort "full" runs L-BFGS up to 3000 iterations with ftol 1e-10, and stops earlier once 100 iterations
# together gained less than 1e-6 of the cost: past that point highway-32's problems crawl (1e-7 per 100
# iterations) at one Lyapunov pair per iteration.  Fast's stopping rule (300 iterations, three in a row
# below 1e-7) always fires first on the same path, so from each start full's nominal optimum is never
# worse than fast's.
FULL_STALL = (100, 1e-6)
# the discount homotopy of one fault-tolerant redesign (from a start that some failure leaves unstable):
# every stage costs its iterations on every active case, so it gets a budget; when no structured gain
# stabilises every case it stalls anyway, and the design then says which HDV stays uncovered
REDESIGN_STAGES = 12
REDESIGN_STAGE_ITER = 20
# L-BFGS iterations of one barrier descent (each costs one Lyapunov pair per active case; the start is
# already stable on every case, so stopping early keeps the certificate and costs only nominal MSE)
REDESIGN_MAXITER = 300


def design_scenario(
    scenario: Scenario,
    weights: str | None = None,
    *,
    W: np.ndarray | None = None,
    fault_tolerant: bool | None = None,
    effort: str = "fast",
    objective: str = "ratio",
    fault_weight: float = 0.01,
    progress: Progress | None = None,
) -> Design:
    """Design weights and gains for a scenario and certify the result.

    Parameters
    ----------
    weights : "paper" (the scenario's weights, or ``W`` if given, kept fixed), "designed" (one W),
        "per-hdv" (one W_h per HDV).  By default "per-hdv" when the scenario says ``weights = "designed"``,
        else "paper".
    W : fixed weights for "paper", (n, n) or (N, n, n).
    fault_tolerant : None checks every tolerated single failure and redesigns for the whole set only if one
        is not stable; True always designs for the set; False ignores failures.
    effort : "fast" (bounded iterations, a fault-tolerant blend) or "full" (tighter optimum, a fault-tolerant
        redesign).
    objective : "ratio" (mean MSE / information-delay bound over AVs) or "mse" (mean MSE).
    fault_weight : λ of the failure cases in a fault-tolerant redesign, whose cost is
        J_nominal + λ/|cases| Σ log J_case (a barrier: finite only while every case is stable, and small next
        to the nominal MSE).
    progress : called as ``progress(done, total, stage)`` while the work advances.
    """
    if weights is None:
        weights = "per-hdv" if scenario.network.weights == "designed" else "paper"
    if weights not in WEIGHT_DESIGNS:
        raise DesignError("design_scenario", "weights", f"expected one of {', '.join(WEIGHT_DESIGNS)}, got {weights!r}")
    if effort not in EFFORTS:
        raise DesignError("design_scenario", "effort", f"expected 'fast' or 'full', got {effort!r}")
    if objective not in OBJECTIVES:
        raise DesignError("design_scenario", "objective", f"expected 'ratio' or 'mse', got {objective!r}")
    with blas_threads(1):
        return _Designer(scenario, weights, W, effort, objective, progress).design(fault_tolerant, fault_weight)


def default_design(scenario: Scenario, progress: Progress | None = None, cache: bool = True) -> Design:
    """The design the simulator and the runtime use when none is given: ``design_scenario`` with its
    defaults (effort "fast": nominal optimum, made fault tolerant by blending towards local gains; per-HDV
    weights when the scenario says ``weights = "designed"``, else its own weights, e.g. the paper's random W).

    With ``cache`` the design is kept on disk keyed by the scenario's content and the code (``cache``)."""
    if not cache:
        return design_scenario(scenario, progress=progress)
    from itsobs_mesh.design.cache import cached_design

    return cached_design(scenario, "default_design/1", lambda: design_scenario(scenario, progress=progress))


@dataclass
class _Round:
    """The outcome of solving every problem of one set of cases."""

    results: list[tuple[Problem, np.ndarray]]
    J: float  # mean cost per sub (multiplicity-weighted)
    ok: bool  # every problem found a stabilising point
    notes: list[str]


class _Designer:
    """One design run: the scenario's sub-problems, the options, and the steps of ``design_scenario``."""

    def __init__(self, scenario: Scenario, weights: str, W, effort: str, objective: str, progress: Progress | None):
        self.t0 = time.perf_counter()
        self.scenario = scenario
        self.mode = weights
        self.effort = effort
        self.objective = objective
        self.maxiter = 300 if effort == "fast" else 3000
        self.ftol = 1e-7 if effort == "fast" else 1e-10
        self.stall = None if effort == "fast" else FULL_STALL
        self.net = Network.from_scenario(scenario)
        self.n, self.N = len(scenario.avs), len(scenario.hdvs)
        self.m = scenario.motion_model().m
        n, N = self.n, self.N
        self.W_base = scenario_weights(scenario, self.net) if W is None else np.asarray(W, dtype=float)
        if self.W_base.shape not in ((n, n), (N, n, n)):
            raise DesignError(
                "design_scenario", "W", f"expected shape ({n}, {n}) or ({N}, {n}, {n}), got {self.W_base.shape}"
            )
        self.subs, _, self.diagnosis = build_subs(scenario, self.W_base, objective == "ratio")
        self.adj = self.net.adjacency().astype(bool)
        self.nominal = [nominal_case(self.net)]
        self._progress = progress
        self._done = 0
        self._total = 0

    # -- progress
    def expect(self, count: int) -> None:
        """``count`` more problems will be solved."""
        self._total += count
        self.report("")

    def advance(self, stage: str) -> None:
        self._done += 1
        self.report(stage)

    def report(self, stage: str) -> None:
        if self._progress is not None:
            self._progress(self._done, max(self._total, self._done), stage)

    # -- step 1: the problems
    def problems(self, cases: list[Case]) -> list[Problem]:
        """One problem per sub (fixed weights), one for all subs (one W), or one per HDV (a W_h each)."""
        if self.mode == "paper":
            return [Problem([s], cases, self.adj, False) for s in self.subs]
        if self.mode == "designed":
            return [Problem(self.subs, cases, self.adj, True)]
        return [Problem(group, cases, self.adj, True) for group in _subs_by_hdv(self.subs)]

    # -- step 2: starting points
    def starts(self, prob: Problem) -> list[Callable[[], np.ndarray]]:
        """Candidate starting points (callables, tried in order), best first."""
        local = [local_gains_sub(s, self.adj) for s in prob.subs]
        Kloc = [K for K, _ in local]
        roots = [root for _, root in local]
        x_local = prob.pack_gains(Kloc)
        if not prob.free:
            return [lambda: x_local]
        cands = []
        x_tree = self.tree_start(prob, Kloc, roots)
        if x_tree is not None:
            cands.append(lambda: x_tree)
        cands.append(lambda: self.paper_start(prob, Kloc))
        return cands

    def tree_start(self, prob: Problem, Kloc: list[np.ndarray], roots: list[np.ndarray]) -> np.ndarray | None:
        """Roots keep their local Kalman gains and weigh themselves; the others follow a delay-line tree."""
        if not all(rt.any() for rt in roots):
            return None
        common = np.logical_and.reduce(roots)
        if not (self.mode != "designed" or len(prob.subs) == 1 or common.any()):
            return None
        Th = tree_weights(self.adj, common if common.any() else roots[0])
        if Th is None:
            return None
        Ks = []
        for K in Kloc:
            K2 = K.copy()
            K2[~common] = 0.0
            Ks.append(K2)
        return np.concatenate([prob.pack_gains(Ks), Th[prob.supp[:, 0], prob.supp[:, 1]]])

    def paper_start(self, prob: Problem, Kloc: list[np.ndarray]) -> np.ndarray:
        """The paper setting (fixed scenario weights, optimised K): a feasible point of the joint problem, so
        designed weights are never worse than the paper's."""
        W0 = prob.subs[0].W0
        th0 = np.log(np.maximum(W0[prob.supp[:, 0], prob.supp[:, 1]], 1e-300))
        Kp = []
        for s, K in zip(prob.subs, Kloc):
            fixed = Problem([s], prob.cases, self.adj, False)
            sol = solve(fixed, fixed.pack_gains([K]), self.maxiter, ftol=self.ftol, stall=self.stall)
            Kp.append(fixed.gains(sol.x)[0] if sol.stable else K)
        return np.concatenate([prob.pack_gains(Kp), th0])

    # -- step 3: solving
    def solve_all(self, cases: list[Case], starts: list[list] | None = None, first_stable: bool = False) -> _Round:
        """Every problem of ``cases`` from its starts; the best stable solution of each."""
        probs = self.problems(cases)
        self.expect(len(probs))
        out = _Round([], 0.0, True, [])
        for p_idx, prob in enumerate(probs):
            best = self.best_solution(prob, starts[p_idx] if starts is not None else self.starts(prob), first_stable)
            out.results.append((prob, best.x))
            if not best.stable:
                out.ok = False
                hd = sorted({self.scenario.hdv_ids[h] for s in prob.subs for h, _ in s.members})
                why = best.reason or f"no stabilising gain found (ρ = {best.rho:.5f})"
                out.notes.append(f"HDV {', '.join(hd)}: {why}")
            out.J += best.J / prob.total_weight() * sum(s.mult for s in prob.subs)
            self.advance("nominal" if len(cases) == 1 else "fault-tolerant")
        out.J /= max(1, sum(s.mult for s in self.subs))
        return out

    def best_solution(
        self,
        prob: Problem,
        cands: list,
        first_stable: bool,
        max_stages: int = 200,
        stage_iter: int = 40,
        maxiter: int | None = None,
    ) -> Solve:
        best: Solve | None = None
        for make in cands:
            sol = solve(
                prob,
                make(),
                self.maxiter if maxiter is None else maxiter,
                ftol=self.ftol,
                max_stages=max_stages,
                stage_iter=stage_iter,
                stall=self.stall,
            )
            if best is None or (sol.stable and (not best.stable or sol.J < best.J)):
                best = sol
            # the mean MSE/bound ratio is ≥ 1: within 0.1 % of it no other start can do better
            if self.objective == "ratio" and best.stable and best.J / prob.total_weight() <= 1.001:
                break
            if first_stable and best.stable:
                break
        if best is None:
            raise DesignError("design_scenario", "starts", "no candidate starting point")
        return best

    def assemble(self, results: list[tuple[Problem, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        """The (N, n, n) weights and (n, N, m, m) gains of the problems' solutions."""
        n, N, m = self.n, self.N, self.m
        Wb = np.broadcast_to(self.W_base, (N, n, n)) if self.W_base.ndim == 2 else self.W_base
        Wd = np.array(surviving_weights(Wb, self.net))
        gains = np.zeros((n, N, m, m))
        for prob, x in results:
            Ks = prob.gains(x)
            Wfree = prob.weights(x)[0] if prob.free else None
            for s, K in zip(prob.subs, Ks):
                for h, idx in s.members:
                    gains[:, h][:, np.array(idx)[:, None], np.array(idx)[None, :]] = K
                    if Wfree is not None:
                        Wd[h] = Wfree
        return Wd, gains

    # -- step 4: fault tolerance
    def case_rhos(self, results: list[tuple[Problem, np.ndarray]], tcases: list[Case]) -> np.ndarray:
        """ρ on every case, a cheap check on the (deduplicated, per-axis) sub-problems; ``design_report``
        re-certifies each case on the explicitly built full blocks."""
        out = np.zeros(len(tcases))
        for prob, x in results:
            p2 = Problem(prob.subs, tcases, self.adj, prob.free)
            out = np.maximum(out, p2.case_rhos(x))
        return out

    def hdvs_of(self, results, flags) -> list[str]:
        return sorted(
            {
                self.scenario.hdv_ids[h]
                for (prob, _), ok in zip(results, flags)
                if not ok
                for s in prob.subs
                for h, _ in s.members
            }
        )

    def design(self, fault_tolerant: bool | None, fault_weight: float) -> Design:
        notes: list[str] = []
        if self.diagnosis:
            notes.append("cannot stabilise: " + self.diagnosis)
        nominal = self.solve_all(self.nominal)
        notes += nominal.notes
        J = nominal.J
        results = nominal.results
        tolerant, how = False, ""  # how: how the nominal design was changed for the tolerated failures
        if fault_tolerant is not False and nominal.ok and not self.diagnosis:
            tcases = [
                Case(f.name, fnet.adjacency().astype(bool), np.array([a in fnet.alive for a in fnet.av_ids]))
                for f, fnet in tolerated_failure_networks(self.scenario)
            ]
            results, tolerant, how = self.make_fault_tolerant(results, tcases, fault_tolerant, fault_weight, notes)
            if how:
                J = nominal_objective(results)
        Wd, gains = self.assemble(results)
        self.report("certify")
        return certified_design(
            self.scenario,
            METHOD_NAMES[self.mode] + how,
            Wd,
            gains,
            reason="; ".join(notes),
            objective=float(J),
            seconds=time.perf_counter() - self.t0,
            fault_tolerant=tolerant,
        )

    def make_fault_tolerant(self, results, tcases: list[Case], fault_tolerant: bool | None, fault_weight: float, notes):
        """(results, fault tolerant, method suffix): the blend towards local gains, then (effort "full") the
        active-set redesign of every problem that its nominal optimum leaves unstable on a tolerated case."""
        if not tcases:
            return results, False, ""
        rhos = [Problem(prob.subs, tcases, self.adj, prob.free).case_rhos(x) for prob, x in results]
        unstable = [r >= 1.0 for r in rhos]  # per problem, per case, at the nominal optimum
        if fault_tolerant is not True and not any(u.any() for u in unstable):
            return results, True, ""
        how = ""
        blended = blend_towards_local(results, tcases, self.adj)
        feasible = [ok for _, _, ok in blended]  # stable on every tolerated failure (per problem)
        cur = [(prob, x) for prob, x, _ in blended]
        if any(bx is not x for (_, bx), (_, x) in zip(cur, results)):
            how = "+fault-blend"
        if self.effort == "fast":
            if not all(feasible):
                worst = self.case_rhos(cur, tcases)
                notes.append(
                    f"not fault tolerant: {int(np.sum(worst >= 1.0))} tolerated single failure(s) leave "
                    f"ρ ≥ 1 (worst {worst.max():.5f}; HDV {', '.join(self.hdvs_of(cur, feasible))}); "
                    "`itsobs-mesh design --effort full` redesigns for them"
                )
            return cur, all(feasible), how
        # effort "full": each problem on its own (problems share no parameters); one already stable on every
        # case at its nominal optimum keeps it, unless asked to design for the whole set
        todo = [p for p in range(len(cur)) if fault_tolerant is True or unstable[p].any()]
        self.expect(len(todo))
        out, ok_all, redesigned = list(cur), True, False
        for p in todo:
            prob, x = results[p]
            start_rhos = Problem(prob.subs, tcases, self.adj, prob.free).case_rhos(cur[p][1])
            active = (
                list(range(len(tcases)))
                if fault_tolerant is True
                else sorted(set(np.flatnonzero(unstable[p])) | set(np.flatnonzero(start_rhos >= 1.0)))
            )
            x_new = self.active_set_redesign(cur[p], feasible[p], tcases, active, fault_weight, notes)
            self.advance("fault-tolerant")
            if x_new is None:
                ok_all = ok_all and feasible[p]
                continue
            out[p] = (prob, x_new)
            redesigned = True
        return out, ok_all, "+fault-set" if redesigned and ok_all else how + ("+fault-set" if redesigned else "")

    def stabilise(self, prob: Problem, x: np.ndarray, tcases: list[Case]) -> np.ndarray | None:
        """A point stable on the nominal network and every tolerated case, or None: a homotopy on the plain
        sum of the unstable cases' costs, each weighted as the nominal one (a barrier's small weight would
        not push an unstable case back), repeated while cases it left out become unstable."""
        all_cases = Problem(prob.subs, tcases, self.adj, prob.free)
        include = np.zeros(len(tcases), dtype=bool)
        for _pass in range(ACTIVE_SET_ROUNDS):
            unstable = all_cases.case_rhos(x) >= 1.0
            if not unstable.any():
                return x
            include |= unstable
            problem = Problem(
                prob.subs, self.nominal + [tcases[k] for k in np.flatnonzero(include)], self.adj, prob.free
            )
            # designed weights sit on the floor, where the softmax is saturated and no gradient can revive a
            # link: for them also try the weights pulled towards uniform
            starts = [lambda x=x: x]
            if prob.free:
                starts += [(lambda x=x, b=b: problem.blend_uniform(x, b)) for b in (0.2, 0.5)]
            # once stable, a short descent on the cases' costs is enough: the barrier descent optimises
            sol = self.best_solution(
                problem,
                starts,
                first_stable=True,
                max_stages=REDESIGN_STAGES,
                stage_iter=REDESIGN_STAGE_ITER,
                maxiter=REDESIGN_STAGE_ITER,
            )
            if not sol.stable:
                return None
            x = sol.x
        return None

    def active_set_redesign(self, start, feasible: bool, tcases, active: list[int], fault_weight: float, notes):
        """One problem designed for the nominal network plus the failures in ``active`` (with a small total
        weight: their costs act as barriers keeping them stable, the nominal MSE stays the goal); failures that
        become unstable are added and it repeats.  The parameters, or None (and a note) if it failed."""
        prob, x0 = start
        hdvs = ", ".join(sorted({self.scenario.hdv_ids[h] for s in prob.subs for h, _ in s.members}))
        all_cases = Problem(prob.subs, tcases, self.adj, prob.free)
        if not feasible:
            x0 = self.stabilise(prob, x0, tcases)
            if x0 is None:
                notes.append(
                    f"fault-tolerant redesign failed for HDV {hdvs}: no gain found that keeps every tolerated "
                    "single failure stable"
                )
                return None
        for _round in range(ACTIVE_SET_ROUNDS):
            w = fault_weight / max(1, len(active))
            cases = self.nominal + [replace(tcases[k], weight=w, barrier=True) for k in active]
            problem = Problem(prob.subs, cases, self.adj, prob.free)
            # from a feasible point plain descent keeps every case stable
            best = self.best_solution(
                problem,
                [lambda: x0],
                first_stable=False,
                max_stages=REDESIGN_STAGES,
                stage_iter=REDESIGN_STAGE_ITER,
                maxiter=REDESIGN_MAXITER,
            )
            if not best.stable:
                why = best.reason or f"no stabilising gain found (ρ = {best.rho:.5f})"
                notes.append(f"fault-tolerant redesign failed for HDV {hdvs}: {why}")
                return None
            rhos = all_cases.case_rhos(best.x)
            more = [k for k in np.flatnonzero(rhos >= 1.0) if k not in active]
            if not more:
                return best.x
            active = sorted(set(active) | set(more))
            # again, from the point nearest this round's optimum that every case keeps stable (a warm start;
            # the barrier needs a feasible one)
            x0 = furthest_stable(all_cases, x0, best.x)
        notes.append(f"fault-tolerant redesign for HDV {hdvs}: the set of unstable single failures did not settle")
        return None


def _subs_by_hdv(subs: list[Sub]) -> list[list[Sub]]:
    """Subs grouped so that every HDV's subs share one group (a merged sub can serve several HDVs)."""
    sets = DisjointSets(len(subs))
    by_hdv: dict[int, list[int]] = {}
    for u, s in enumerate(subs):
        for h, _ in s.members:
            by_hdv.setdefault(h, []).append(u)
    for us in by_hdv.values():
        for u in us[1:]:
            sets.join(us[0], u)
    return [[subs[u] for u in group] for group in sets.groups()]


def nominal_objective(results: list[tuple[Problem, np.ndarray]]) -> float:
    """The mean nominal cost per sub of a set of solutions (the failure cases left out)."""
    J, tot = 0.0, 0
    for prob, x in results:
        nom = Problem(prob.subs, prob.cases[:1], prob.adj, prob.free)
        J += nom.fun(x, grad=False)
        tot += sum(s.mult for s in prob.subs)
    return J / max(tot, 1)


def blend_towards_local(results: list, tcases: list, adj: np.ndarray) -> list[tuple[Problem, np.ndarray, bool]]:
    """Per problem (prob, x, certified): its solution if stable on every case, else the point
    x_local + t (x − x_local) with the largest t (BLEND_GRID, then bisection) stable on every case;
    when the local start itself is not stable on every case, the least unstable point of the grid and
    ``certified`` False."""
    out = []
    for prob, x in results:
        p_all = Problem(prob.subs, tcases, adj, prob.free)
        if p_all.all_stable(x):
            out.append((prob, x, True))
            continue
        xr = local_start(prob, adj)
        if not p_all.all_stable(xr):  # no certified point on this line: the least unstable one
            t = min((1.0, *BLEND_GRID), key=lambda t: p_all.rho(xr + t * (x - xr)))
            out.append((prob, xr + t * (x - xr), False))
            continue

        out.append((prob, furthest_stable(p_all, xr, x), True))
    return out


def furthest_stable(p_all: Problem, x_ok: np.ndarray, x_to: np.ndarray) -> np.ndarray:
    """x_ok + t (x_to − x_ok) with the largest t of BLEND_GRID, then bisected to 1/32 of its step, that is
    stable on every case of ``p_all`` (x_ok is; x_to is not)."""

    def stable(t: float) -> bool:
        return t == 0.0 or p_all.all_stable(x_ok + t * (x_to - x_ok))

    lo, hi = 0.0, 1.0  # stable at lo, not at hi
    for t in BLEND_GRID:
        if stable(t):
            lo = t
            break
        hi = t
    for _ in range(5):  # refine to 1/32 of the grid step
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return x_ok + lo * (x_to - x_ok)


def local_start(prob: Problem, adj: np.ndarray) -> np.ndarray:
    """The parameters of local Kalman gains (and, for free weights, the sub's initial weights W0)."""
    x = prob.pack_gains([local_gains_sub(s, adj)[0] for s in prob.subs])
    if not prob.free:
        return x
    eps, k = prob.floor()
    W0 = prob.subs[0].W0
    S = np.clip((W0 - eps[:, None]) / (1.0 - k * eps)[:, None], 1e-12, None)
    return np.concatenate([x, np.log(S[prob.supp[:, 0], prob.supp[:, 1]])])


def tree_weights(adj: np.ndarray, roots: np.ndarray, self_w: float = 0.05, other_w: float = 1e-3) -> np.ndarray | None:
    """Logit matrix: roots weigh themselves; every other AV weighs an in-neighbour one hop closer to a root."""
    n = adj.shape[0]
    dist = np.full(n, np.inf)
    dist[roots] = 0
    frontier = list(np.flatnonzero(roots))
    while frontier:
        nxt = []
        for j in frontier:
            for i in np.flatnonzero(adj[:, j]):
                if i != j and not np.isfinite(dist[i]):
                    dist[i] = dist[j] + 1
                    nxt.append(i)
        frontier = nxt
    if not np.all(np.isfinite(dist)):
        return None
    Th = np.where(adj, np.log(other_w), -np.inf)
    for i in range(n):
        if roots[i]:
            Th[i, i] = 0.0
        else:
            cand = [j for j in np.flatnonzero(adj[i]) if j != i and dist[j] == dist[i] - 1]
            Th[i, cand[0]] = 0.0
            Th[i, i] = np.log(self_w)
    return Th
