"""Campaign speed: the batched in-process engine against a loop of ``simulate`` calls, side by side in one run,
and runs per hour of the runtime engine with ``--jobs 1`` and ``--jobs 2``.

    python3 benchmarks/bench_campaign.py                      # paper-fig1 1000 seeds, highway-32 100 seeds
    python3 benchmarks/bench_campaign.py --only paper-fig1    # one scenario's line
    python3 benchmarks/bench_campaign.py --quick              # 100 and 10 seeds, fewer loop samples
    python3 benchmarks/bench_campaign.py --runtime-only       # only the runtime engine's runs per hour

For each scenario: the wall time of the batched engine over all seeds × steps as a campaign runs it
(``batch.run_batched``: batches of at most ``MAX_BATCH_RUNS`` runs, rows and invariants included, the
design excluded: it is computed once per campaign), the part of it spent stepping (``simulate_batch``),
the wall time of ``simulate`` per seed measured on a sample of seeds, the loop's extrapolated time for
all seeds, and the ratio. Targets (issue "campaigns"): paper-fig1 1,000 seeds × 2,000 steps ≤ 10 s,
highway-32 100 seeds × 2,000 steps ≤ 120 s. The runtime engine (``--runtime``): ``--runtime-runs`` runs of
paper-fig1 at ``--runtime-steps`` steps, once with ``--jobs 1`` and once with ``--jobs 2``, as runs per
hour. Every line carries the load average it was measured under (the machine is shared): wall times are
noisy, the ratio of two figures measured side by side is the one to compare.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import itsobs_mesh.campaign.batch as batch  # noqa: E402
from itsobs_mesh.campaign.execute import Group  # noqa: E402
from itsobs_mesh.campaign.runs import RunSpec, with_faults  # noqa: E402
from itsobs_mesh.campaign.spec import InvariantSettings  # noqa: E402
from itsobs_mesh.design import default_design  # noqa: E402
from itsobs_mesh.scenario import load_scenario  # noqa: E402
from itsobs_mesh.sim.simulate import simulate  # noqa: E402

SCENARIOS = ROOT / "deploy" / "scenarios"


def _load() -> str:
    return "load %.1f" % os.getloadavg()[0]


def _batched(s, design, seeds, steps) -> tuple[float, float]:
    """(wall time of the campaign's batched path over these seeds, of which stepping)."""
    groups = [
        Group(
            s,
            design,
            RunSpec(f"r{seed}", s.name, seed, (), "nominal", (), None),
            (),
            "bench",
            InvariantSettings(),
            steps,
        )
        for seed in seeds
    ]
    stepping = [0.0]
    engine = batch.simulate_batch

    def timed(*args, **kw):
        t = time.perf_counter()
        out = engine(*args, **kw)
        stepping[0] += time.perf_counter() - t
        return out

    done = []
    batch.simulate_batch = timed
    try:
        t = time.perf_counter()
        batch.run_batched(list(enumerate(groups)), lambda i, res: done.append(i))
        wall = time.perf_counter() - t
    finally:
        batch.simulate_batch = engine
    assert len(done) == len(groups)
    return wall, stepping[0]


def _loop(s, design, seeds, steps) -> float:
    t = time.perf_counter()
    for seed in seeds:
        simulate(s, design, steps=steps, seed=seed)
    return (time.perf_counter() - t) / len(seeds)


def _runtime(jobs: int, steps: int, runs: int) -> None:
    import tempfile

    from itsobs_mesh.campaign.driver import run_campaign
    from itsobs_mesh.campaign.spec import campaign_from_dict

    doc = {
        "campaign": {
            "name": "bench-rt",
            "scenarios": ["paper-fig1.toml"],
            "seeds": {"start": 1, "count": runs},
            "steps": steps,
        }
    }
    spec = campaign_from_dict(doc, "bench.toml", SCENARIOS)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = run_campaign(spec, Path(tmp) / "c", engine="runtime", jobs=jobs)
        dt = time.perf_counter() - t
    print(
        f"| --jobs {jobs} | {out['runs']} × {steps} | {dt:.1f} | {3600 * out['runs'] / dt:.0f} | "
        f"{len(out['failed_invariants'])} | {_load()} |",
        flush=True,
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="10× fewer seeds")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--only", choices=("paper-fig1", "highway-32"), help="one scenario's line only")
    p.add_argument("--runtime", action="store_true", help="also measure the runtime engine's runs per hour")
    p.add_argument("--runtime-only", action="store_true", help="only the runtime engine's runs per hour")
    p.add_argument("--runtime-runs", type=int, default=6, help="runtime runs per --jobs setting")
    p.add_argument("--runtime-steps", type=int, default=300, help="steps of each runtime run")
    args = p.parse_args()
    cases = [("paper-fig1", 1000, 10.0, 8), ("highway-32", 100, 120.0, 3)]  # (…, seeds the loop is timed on)
    cases = [c for c in cases if args.only in (None, c[0])] if not args.runtime_only else []
    if cases:
        print(
            "| scenario | seeds × steps | batched (s) | of which stepping (s) | simulate per seed (s) "
            "| loop, all seeds (s) | loop / batched | target | load |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
    for name, count, target, samples in cases:
        count = max(2, count // 10) if args.quick else count
        s = with_faults(load_scenario(SCENARIOS / f"{name}.toml"), ()).with_steps(args.steps)
        design = default_design(s)
        seeds = list(range(1, count + 1))
        sample = seeds[: min(3, samples) if args.quick else samples]
        per_seed = _loop(s, design, sample, args.steps)
        wall, stepping = _batched(s, design, seeds, args.steps)
        loop = per_seed * count
        ok = "met" if wall <= target else "missed"
        print(
            f"| {name} | {count} × {args.steps} | {wall:.1f} | {stepping:.1f} | {per_seed:.2f} | {loop:.0f} | "
            f"{loop / wall:.1f}× | ≤ {target:g} s ({ok}) | {_load()} |",
            flush=True,
        )
    if args.runtime or args.runtime_only:
        print("\n| runtime engine, paper-fig1 | runs × steps | wall (s) | runs/hour | failed invariants | load |")
        print("|---|---|---|---|---|---|")
        for jobs in (1, 2):
            _runtime(jobs, args.runtime_steps, args.runtime_runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
