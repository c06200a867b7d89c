"""The attack table: one lying AV against the liar detector (estimation/liars.py), side by side with the
honest run of the same scenario, seed and design.

For each scenario and each start of the lie (``--when``): the honest run, then one AV (the isolable
one nearest the middle of the scenario's order) sending, from that step on, its estimate with: +20 m/s
on every velocity; a velocity drift of 0.01 m/s per step; +1 m on every position; +500 on every
component.  Starts: ``1`` (its first message: inside the initial transient), ``settled`` (the step after
the design's predicted initial transient, ``design.liar_yardstick.initial_transient_steps``), ``fault``
(the step right after a tolerated link failure, not one of the liar's and one after which the design
still survives the liar's loss, injected at step ``--fault-at``; the honest run then has that fault too).  Printed per lie: the honest AVs' mean MSE over the last
``--window`` steps divided by the honest run's over the same steps (worst honest AV, and the mean), who
isolated the liar and how many steps after the lie began, and whether anyone honest was isolated.
The honest run's line gives its isolations (false alarms: must be 0) and the largest |δ|/(Gσ) seen.

    PYTHONPATH=. python3 benchmarks/bench_attacks.py [--scenarios paper-fig1 platoon-16 highway-32]
        [--when 1 settled fault] [--lies velocity position]

``--only cost``: the detector's price instead, side by side in one run: per scenario the CPU time
(``time.process_time``) of ``simulate`` with the detector (the default) and without it (``isolate=False``),
alternated ``--reps`` times, the smallest of each (a shared machine's load only adds); then the detector's
one-off setup (its yardstick, ``design.liar_yardstick.computed_liar_yardstick``, as a cold cache computes it)
and the per-step price after the forecast has converged.

    PYTHONPATH=. python3 benchmarks/bench_attacks.py --only cost [--cost-steps paper-fig1=3000 ...]

``--only realtime``: the detector's price in the distributed run, side by side in one run: per scenario a
realtime ``run`` of ``--rt-steps`` steps with the detector (the default) and without it, the CPU per step
of every agent process together (read from /proc), the rate the world held and its late ticks.

    PYTHONPATH=. python3 benchmarks/bench_attacks.py --only realtime [--scenarios highway-32] [--rt-steps 400]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from itsobs_mesh.campaign.runs import with_faults
from itsobs_mesh.design import default_design
from itsobs_mesh.design.fault_tolerance import tolerated_failure_networks
from itsobs_mesh.design.liar_yardstick import initial_transient_steps
from itsobs_mesh.scenario import FaultSpec, load_scenario
from itsobs_mesh.sim.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]


def lies(model, start: int) -> dict:
    labels = model.labels
    vel = np.array([lab.startswith("v") for lab in labels])
    pos = np.array([lab.startswith("p") for lab in labels])

    def on(mask, value):
        def fn(k, x):
            N = x.size // mask.size
            return x + np.tile(mask, N) * value(k)

        return fn

    return {
        "velocity +20 m/s": on(vel, lambda k: 20.0),
        "velocity drift 0.01 m/s/step": on(vel, lambda k: 0.01 * (k - start + 1)),
        "position +1 m": on(pos, lambda k: 1.0),
        "every component +500": lambda k, x: x + 500.0,
    }


def _link_fault(scn, params, liar: str, at: int):
    """A tolerated link failure that does not touch the liar, preferably one after which the design still
    survives the liar's loss (else it is only named: see docs/decisions/liars.md), as a FaultSpec at ``at``."""
    links = [f for f, _ in tolerated_failure_networks(scn) if f.kind == "link" and liar not in f.target]
    keep = [f for f in links if params.error_dynamics.survives(frozenset({liar}), frozenset(f.arcs))]
    for f in keep or links:  # none: the first, after which the liar can only be named
        return FaultSpec(at, "link-down", tuple(f.target), direction="forward" if f.directed else "both")
    return None


COST_STEPS = {"paper-fig1": 3000, "platoon-16": 3000, "highway-32": 300}


def cost(names, steps_of: dict, reps: int) -> None:
    """The detector-on / detector-off CPU ratio of simulate per scenario (module docstring)."""
    from itsobs_mesh.design.liar_yardstick import computed_liar_yardstick

    for name in names:
        scn = load_scenario(ROOT / "deploy" / "scenarios" / f"{name}.toml")
        design = default_design(scn)
        params = design.params(scn, liars=True)  # the yardstick from the design cache (or computed once here)
        steps = steps_of.get(name, COST_STEPS.get(name, 2000))
        t = time.process_time()
        computed_liar_yardstick(scn, design, params.A)
        setup = time.process_time() - t
        on, off = [], []
        for _ in range(reps):
            t = time.process_time()
            simulate(scn, design=design, steps=steps, isolate=False)
            off.append(time.process_time() - t)
            t = time.process_time()
            r = simulate(scn, design=design, steps=steps)
            on.append(time.process_time() - t)
        verdicts = len(r.isolations) + len(r.suspicions)
        print(
            f"{name}: {steps} steps, CPU detector off {min(off):.2f} s, on {min(on):.2f} s: x{min(on) / min(off):.3f} "
            f"(smallest of {reps}; {1e3 * (min(on) - min(off)) / steps:.3f} ms per step more); verdicts {verdicts}; "
            f"uncached yardstick (one-off) {setup:.1f} s",
            flush=True,
        )


def realtime_cost(names: list[str], steps: int) -> None:
    from child_cpu import ChildCpu

    from itsobs_mesh.runtime.launcher import run_scenario

    for name in names:
        path = ROOT / "deploy" / "scenarios" / f"{name}.toml"
        rows = {}
        for isolate in (True, False):
            agents_cpu = ChildCpu(keep=lambda child: child.startswith("av-"))  # CPU spent joining is not the steps'
            res = run_scenario(
                path, mode="realtime", steps=steps, isolate=isolate, on_ready=agents_cpu.ready, join_timeout=120
            )
            d = res.summary
            agents = agents_cpu.total()
            rows[isolate] = (1000 * agents / max(d["steps"], 1), d["steps"] / d["wall_s"], d["world_overruns"], d)
        on, off = rows[True], rows[False]
        print(
            f"{name}: realtime {steps} steps; agents' CPU per step with the detector {on[0]:.1f} ms, without "
            f"{off[0]:.1f} ms: x{on[0] / max(off[0], 1e-9):.2f}; held {on[1]:.1f} Hz vs {off[1]:.1f} Hz, late ticks "
            f"{on[2]} vs {off[2]}; verdicts {len(on[3]['isolated']) + len(on[3]['suspected'])}",
            flush=True,
        )
        with open("/proc/loadavg") as f:
            print(f"   host load average (1 min) at the end: {f.read().split()[0]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--only", choices=["cost", "realtime"], help="the detector's CPU price (in simulate, or in a realtime run)"
    )
    ap.add_argument("--rt-steps", type=int, default=400, help="--only realtime: steps per run")
    ap.add_argument("--reps", type=int, default=3, help="--only cost: alternated runs per scenario")
    ap.add_argument("--cost-steps", nargs="*", default=[], metavar="NAME=STEPS", help="--only cost: run lengths")
    ap.add_argument("--scenarios", nargs="+", default=["paper-fig1", "platoon-16", "highway-32"])
    ap.add_argument("--when", nargs="+", default=["1", "settled", "fault"], choices=["1", "settled", "fault"])
    ap.add_argument("--lies", nargs="+", default=None, help="substrings of the lies to run (default: all)")
    ap.add_argument("--fault-at", type=int, default=200, help="step of the link failure of --when fault")
    ap.add_argument("--after", type=int, default=1000, help="steps run after the lie begins")
    ap.add_argument("--window", type=int, default=500, help="the last steps the MSE is measured over")
    a = ap.parse_args(argv)
    if a.only == "realtime":
        realtime_cost(a.scenarios, a.rt_steps)
        return 0
    if a.only == "cost":
        cost(a.scenarios, {k: int(v) for k, v in (x.split("=", 1) for x in a.cost_steps)}, a.reps)
        return 0
    for name in a.scenarios:
        base_scn = load_scenario(ROOT / "deploy" / "scenarios" / f"{name}.toml")
        design = default_design(base_scn)
        params = design.params(base_scn, liars=True)
        n = len(base_scn.av_ids)
        # the isolable AV nearest the middle (an AV whose loss the design does not survive is only named)
        liar = min(np.flatnonzero(params.isolable), key=lambda i: abs(i - n // 2), default=n // 2)
        honest = [i for i in range(n) if i != liar]
        for when in a.when:
            t0 = time.monotonic()
            scn, note = base_scn, ""
            if when == "1":
                start = 1
            elif when == "settled":
                start = initial_transient_steps(base_scn, design) + 1
            else:
                fault = _link_fault(base_scn, params, base_scn.av_ids[liar], a.fault_at)
                if fault is None:
                    print(f"{name}: no tolerated link failure without the liar: --when fault skipped")
                    continue
                scn, start, note = with_faults(base_scn, (fault,)), a.fault_at + 1, f" after {fault.describe()}"
            steps = start + a.after
            nominal = simulate(scn, design=design, steps=steps)
            win = slice(steps + 1 - a.window, steps + 1)
            base = nominal.mse[win][:, honest].mean(axis=0)
            print(
                f"{name}: {n} AVs, liar {scn.av_ids[liar]}, lie from step {start} ({when}{note}), {steps} steps, "
                f"MSE over the last {a.window}; design {design.method}; isolable AVs {int(params.isolable.sum())}/{n}"
            )
            print(
                f"  honest run: verdicts {len(nominal.isolations) + len(nominal.suspicions)} (false alarms), "
                f"largest |δ|/(Gσ) {max(nominal.liar_peak.values(), default=0.0):.3g}, honest mean MSE {base.mean():.4g}"
            )
            for lie, fn in lies(scn.motion_model(), start).items():
                if a.lies and not any(w in lie for w in a.lies):
                    continue

                def tamper(k, j, x, fn=fn):
                    return fn(k, x) if (j == liar and k >= start) else x

                r = simulate(scn, design=design, steps=steps, tamper=tamper)
                plain = simulate(scn, design=design, steps=steps, tamper=tamper, isolate=False)
                unprotected = np.nanmax(plain.mse[win][:, honest].mean(axis=0) / base)
                got = r.mse[win][:, honest].mean(axis=0)
                ratio = got / base
                by = sorted((av, k - start) for k, av, j in r.isolations if j == scn.av_ids[liar])
                sus = sorted(av for k, av, j in r.suspicions if j == scn.av_ids[liar])
                wrong = [(k, av, j) for k, av, j in r.isolations + r.suspicions if scn.av_ids[liar] not in (av, j)]
                delay = max((d for _, d in by), default=None)
                print(
                    f"  {lie:30s} honest MSE x{np.nanmax(ratio):10.4g} worst, x{np.nanmean(ratio):10.4g} mean; "
                    f"isolated by {len(by)} AV(s) within {delay} steps of the lie; honest named: {len(wrong)}; "
                    f"suspected by {len(sus)}; liars {r.liars()}; without the detector x{unprotected:.4g} worst"
                )
                if wrong:
                    print(f"    honest named (step, by, whom): {wrong[:6]}")
            print(f"  ({time.monotonic() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
