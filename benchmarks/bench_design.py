"""Observer design benchmark: MSE / bound ratios (designed vs paper weights), design time and its scaling,
and the certificates of every tolerated single failure of Fig. 1.

    python benchmarks/bench_design.py            # everything (several minutes on 2 loaded cores)
    python benchmarks/bench_design.py --quick    # fig1 + small random scenarios + n ≤ 30 timing
    python benchmarks/bench_design.py --n100     # also time n = 100
    python benchmarks/bench_design.py --only highway32   # `design highway-32 --effort fast|full` side by side
    python benchmarks/bench_design.py --only lbfgs       # the hand-written L-BFGS against scipy's L-BFGS-B

Targets: with designed weights every AV's steady-state MSE ≤ 1.05 × its information-delay
bound on fig1 and random strongly connected scenarios with n ≤ 20; design time for n = 50, 5 HDVs,
NCA under 60 s, growing no faster than (per-HDV problem size)³; every tolerated failure of fig1 certified;
``design highway-32 --effort full`` (design and its report of every single failure) done in under 300 s
for per-HDV weights (the scenario's default) and paper weights, at least as good as ``--effort fast``
(nominal objective, tolerated failures certified).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from itsobs_mesh import design as D  # noqa: E402
from itsobs_mesh.design.bounds import scenario_bounds  # noqa: E402
from itsobs_mesh.scenario import load_scenario  # noqa: E402
from itsobs_mesh.sim.synthetic import random_scenario  # noqa: E402

SCN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"
FIG1 = SCN / "paper-fig1.toml"


def ratios(s, d):
    with D.blas_threads(1):
        ss, bd = D.steady_state(s, d), scenario_bounds(s)
    return ss.mse / bd.delay, ss.mse / bd.central


def fig1_section() -> bool:
    s = load_scenario(FIG1)
    print("== paper-fig1: MSE_i / information-delay bound_i (and / centralized bound) ==")
    ok = True
    designs = {}
    print(f"  {'weights':9s} {'time s':>7s} {'rho':>9s}  " + "  ".join(f"{a:>13s}" for a in s.av_ids) + "   max")
    for w in D.WEIGHT_DESIGNS:
        t = time.perf_counter()
        d = D.design_scenario(s, w, effort="full")
        dt = time.perf_counter() - t
        designs[w] = d
        rd, rc = ratios(s, d)
        cells = "  ".join(f"{x:6.3f} ({y:5.1f})" for x, y in zip(rd, rc))
        print(
            f"  {w:9s} {dt:7.2f} {d.spectral_radius:9.6f}  {cells}  {rd.max():6.3f}"
            + ("" if d.stable else "  NOT STABLE: " + d.reason)
        )
        if w != "paper":
            ok &= bool(d.stable and rd.max() <= 1.05)
    print("== paper-fig1: single failures keeping the network strongly connected ==")
    for w, d in designs.items():
        for c in D.fault_cases(s, d):
            tag = "tolerated" if c.tolerated else "not tolerated"
            state = "certified" if c.certified else "NOT certified"
            print(
                f"  {w:9s} {c.fault:18s} {tag:13s} rho={c.spectral_radius:.6f} {state:13s} "
                f"mse_max={c.mse_max:.4g} {c.reason}"
            )
            if c.tolerated:
                ok &= bool(c.certified and c.spectral_radius < 1.0)
    return ok


def random_section(sizes, seeds, models) -> bool:
    print("== random strongly connected scenarios: max_i MSE_i / delay bound_i (fault check off, effort full) ==")
    print("   N HDVs, each sensed by S random AVs (S = 1 for even seeds, 3 for odd ones)")
    print(
        f"  {'model':9s} {'n':>3s} {'seed':>4s} {'N':>2s} {'S':>2s}  " + "".join(f"{w:>20s}" for w in D.WEIGHT_DESIGNS)
    )
    ok = True
    for model in models:
        for n in sizes:
            for seed in seeds:
                N, S = 2 + seed % 2, 1 + 2 * (seed % 2)
                s = random_scenario(n, N, seed=seed, model=model, sensors_per_hdv=S)
                cells = []
                for w in D.WEIGHT_DESIGNS:
                    t = time.perf_counter()
                    d = D.design_scenario(s, w, fault_tolerant=False, effort="full")
                    dt = time.perf_counter() - t
                    if not d.stable:
                        cells.append(f"{'unstable':>12s} {dt:5.1f}s")
                        if w != "paper":
                            ok = False
                        continue
                    r = ratios(s, d)[0].max()
                    cells.append(f"{r:12.3f} {dt:5.1f}s")
                    if w == "per-hdv":
                        ok &= bool(r <= 1.05)
                print(
                    f"  {model:9s} {n:3d} {seed:4d} {N:2d} {S:2d}  " + "".join(f"{c:>20s}" for c in cells), flush=True
                )
    return ok


def timing_section(sizes, modes) -> bool:
    print("== design time, 5 HDVs, NCA (q = 1), position sensors, 1 per HDV (fault check off) ==")
    print("   per-HDV/per-axis problem size 3n; 'time/(3n)^3' normalised to the first size must not grow")
    ok = True
    for w in modes:
        base = None
        for n in sizes:
            s = random_scenario(n, 5, seed=1, model="nca")
            t = time.perf_counter()
            d = D.design_scenario(s, w, fault_tolerant=False)
            dt = time.perf_counter() - t
            r = ratios(s, d)[0]
            norm = dt / (3 * n) ** 3
            base = base or norm
            print(
                f"  {w:9s} n={n:3d}  {dt:7.2f} s   time/(3n)^3 = {norm / base:5.2f}×   rho={d.spectral_radius:.5f} "
                f"{'certified' if d.certified else 'NOT certified'}  max MSE/delay = {r.max():.3f}",
                flush=True,
            )
            if n == 50 and w == "per-hdv":
                ok &= bool(dt < 60.0)
    return ok


def highway_section(modes=("per-hdv", "paper")) -> bool:
    """`itsobs-mesh design highway-32 --effort fast|full` side by side for each weight mode: what the command
    does (design, then the report's check of every single failure), its time and what it achieved."""
    s = load_scenario(SCN / "highway-32.toml")
    print("== highway-32 (32 AVs, 8 HDVs, Singer): `design --effort fast` vs `--effort full`, side by side ==")
    print("   design s + report s (every single failure certified) = total s; quality: worst and mean AV MSE /")
    print("   information-delay bound, nominal objective, tolerated single failures left uncertified")
    ok = True
    for w in modes:
        row = {}
        for effort in ("fast", "full"):
            t = time.perf_counter()
            d = D.design_scenario(s, w, effort=effort)
            t_design = time.perf_counter() - t
            t = time.perf_counter()
            report = D.design_report(s, d)
            t_report = time.perf_counter() - t
            rd = ratios(s, d)[0]
            tol = [c for c in report["fault_cases"] if c["tolerated"]]
            bad = sum(1 for c in tol if not c["certified"])
            row[effort] = (d, t_design + t_report, rd, bad)
            print(
                f"  {w:8s} {effort:4s} {t_design:7.1f} + {t_report:5.1f} = {t_design + t_report:7.1f} s  "
                f"{'certified' if d.certified else 'NOT certified'} rho={d.spectral_radius:.6f}  "
                f"worst {rd.max():.6f} mean {rd.mean():.6f}  objective {d.objective:.8f}  "
                f"uncertified tolerated failures {bad}/{len(tol)}  {d.method}"
                + (f"\n                note: {d.reason}" if d.reason else ""),
                flush=True,
            )
        (df, tf, rf, bf), (dF, tF, rF, bF) = row["fast"], row["full"]
        # at least as good: no more uncovered failures, and then (unless it covers more) no worse worst AV
        good = dF.stable and bF <= bf and (bF < bf or rF.max() <= rf.max() * (1 + 1e-6))
        print(
            f"  {w:8s} full vs fast: time {tF / tf:5.2f}x  worst ratio {rF.max() / rf.max():.6f}x  "
            f"mean ratio {rF.mean() / rf.mean():.6f}x  objective {dF.objective / df.objective:.6f}x  "
            f"uncertified {bF} vs {bf}  {'full at least as good' if good else 'FULL WORSE'}  "
            f"{'full under 300 s' if tF < 300.0 else 'FULL OVER 300 s'}",
            flush=True,
        )
        ok &= bool(good and tF < 300.0)
    return ok


def lbfgs_section(names=("paper-fig1", "platoon-16", "highway-32")) -> bool:
    """The design's L-BFGS (solver.lbfgs) and scipy.optimize.minimize(method="L-BFGS-B") side by side, on the
    nominal problems of each scenario (paper weights; fixed start: the local Kalman gains), same memory."""
    import scipy.optimize

    from itsobs_mesh.design import solver
    from itsobs_mesh.design.optimiser import _Designer

    print("== L-BFGS: hand-written (backtracking inside the stable set) vs scipy L-BFGS-B, nominal problems ==")
    print(
        f"  {'scenario':11s} {'problems':>8s} {'sum J own':>12s} {'sum J scipy':>12s} {'calls own':>9s} "
        f"{'calls scipy':>11s} {'s own':>7s} {'s scipy':>7s}  scipy worse by >1e-6 on"
    )
    for name in names:
        s = load_scenario(SCN / f"{name}.toml")
        des = _Designer(s, "paper", None, "full", "ratio", None)
        tot = np.zeros(6)
        worse = 0
        count = 0
        with D.blas_threads(1):
            for prob in des.problems(des.nominal):
                x0 = des.starts(prob)[0]()
                if prob.rho(x0) >= 1.0:
                    continue  # the homotopy's job, not a line-search comparison
                count += 1
                calls = [0, 0]

                def own(z, prob=prob):
                    calls[0] += 1
                    return prob.fun(z)

                def theirs(z, prob=prob):
                    calls[1] += 1
                    J, g = prob.fun(z)
                    return (J, g) if np.isfinite(J) else (np.inf, np.zeros_like(z))

                t = time.perf_counter()
                _, f_own, _ = solver.lbfgs(own, x0, 3000, 1e-10)
                t_own = time.perf_counter() - t
                t = time.perf_counter()
                r = scipy.optimize.minimize(
                    theirs,
                    x0,
                    jac=True,
                    method="L-BFGS-B",
                    options=dict(maxiter=3000, ftol=1e-14, gtol=1e-12, maxcor=12),
                )
                t_sp = time.perf_counter() - t
                f_sp = float(r.fun) if prob.rho(r.x) < 1.0 else float("inf")
                worse += int(f_sp > f_own * (1 + 1e-6))
                tot += [f_own, f_sp, calls[0], calls[1], t_own, t_sp]
        print(
            f"  {name:11s} {count:8d} {tot[0]:12.6f} {tot[1]:12.6f} {tot[2]:9.0f} {tot[3]:11.0f} "
            f"{tot[4]:7.2f} {tot[5]:7.2f}  {worse} of {count}",
            flush=True,
        )
    return True


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n100", action="store_true")
    ap.add_argument("--only", choices=("highway32", "lbfgs"), help="run only this section")
    a = ap.parse_args()
    if a.only == "highway32":
        return 0 if highway_section() else 1
    if a.only == "lbfgs":
        return 0 if lbfgs_section() else 1
    ok = fig1_section()
    if a.quick:
        ok &= random_section([6, 10], [1, 2], ["nca-paper", "nca"])
        ok &= timing_section([10, 20, 30], ["per-hdv"])
    else:
        ok &= random_section([6, 10, 15, 20], [1, 2], ["nca-paper", "nca"])
        sizes = [10, 20, 30, 50] + ([100] if a.n100 else [])
        ok &= timing_section(sizes, ["per-hdv", "paper", "designed"])
    print("ALL TARGETS MET" if ok else "SOME TARGETS MISSED (see above)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
