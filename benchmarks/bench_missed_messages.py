"""What an AV's step costs when it misses messages at random, beside the same run with every message delivered.

A realtime AV that misses a neighbour's message steps with the others it heard, and each new set of heard AVs
needs its own affine map (``estimation/observer.StepPlans``) and its own gate structure
(``estimation/gate.NeighbourGate``).  If a set not seen lately costs several times a step, missed messages make
the AVs slower, which makes them miss more: on highway-32 realtime, one world tick sent late made misses that
lasted to the end of the run (docs/decisions/traffic-runtime.md).  This benchmark measures the cost that drives
that loop, in-process and without processes or Zenoh: ``simulate`` of a scenario as shipped, and of the same
scenario with a ``loss`` fault of probability ``--p`` on every link from step 1, alternating, the liar detector
off as in a realtime run.  It prints the CPU time per AV and step of each and their ratio (the whole
simulation's: the lossy side includes simulate's own loss draws, ~17 µs per arc and step under cProfile).

    python benchmarks/bench_missed_messages.py                 # highway-32, 300 steps, p = 0.3, 2 reps
    python benchmarks/bench_missed_messages.py --scenario platoon-16 --p 0.1
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from itsobs_mesh.design import simple_design  # noqa: E402
from itsobs_mesh.scenario import FaultSpec, Scenario, load_scenario  # noqa: E402
from itsobs_mesh.sim.simulate import simulate  # noqa: E402


def lossy(scenario: Scenario, p: float) -> Scenario:
    """The scenario with a ``loss`` fault of probability ``p`` on each of its links from step 1."""
    return dataclasses.replace(
        scenario, faults=tuple(FaultSpec(1, "loss", tuple(l), p=p) for l in scenario.network.links)
    )


def cpu_per_av_step(scenario, design, steps: int) -> float:
    t = time.process_time()
    simulate(scenario, design, steps=steps, isolate=False)
    return (time.process_time() - t) / (steps * len(scenario.av_ids))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="highway-32", help="a shipped scenario with [network] links")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--p", type=float, default=0.3, help="the loss probability of every link")
    ap.add_argument("--reps", type=int, default=2)
    a = ap.parse_args()
    path = ROOT / "deploy" / "scenarios" / f"{a.scenario}.toml"
    lossless = load_scenario(path)
    design = simple_design(lossless)  # the gains do not depend on the faults
    print(
        f"{lossless.name}: {len(lossless.av_ids)} AVs, {a.steps} steps, in-process simulate without the liar "
        f"detector; CPU per AV and step, {a.reps} alternating runs each"
    )
    got: dict[str, list[float]] = {"every message": [], f"loss {a.p:g} on every link": []}
    for _ in range(a.reps):
        for name, s in zip(got, (lossless, lossy(lossless, a.p))):
            got[name].append(cpu_per_av_step(s, design, a.steps))
            print(f"  {name:28s} {1e3 * got[name][-1]:.3f} ms", flush=True)
    base, lost = (min(v) for v in got.values())
    print(f"  best of each: {1e3 * base:.3f} / {1e3 * lost:.3f} ms = {lost / base:.2f}× with messages missed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
