"""CPU time the hypervisor takes from this virtual machine, per vCPU (``steal`` of /proc/stat's cpuN lines),
for the benchmarks that judge a realtime run's clock: a run's late ticks are the world's only if the host
gave it the CPU.

:class:`StealSampler` runs a small process that reads /proc/stat every 5 ms while a run goes on, and
:func:`stalls` groups what it saw into *stalls*: a vCPU (or both) stopped for 20 ms or more.

Run as a script it asks the host how it takes that CPU: ``python benchmarks/host_steal.py --seconds 15 --reps 2``
burns one and then two processes (pure Python loops, nothing else), alternating, and prints the steal of
each side by side; ``--sample FILE`` is the sampler process itself.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STALL_MS = 20.0  # a stall: at least this much steal on the machine within one burst of increments
BURST_GAP_S = 0.06  # increments this close together are one burst
SAMPLE_S = 0.005


def _read() -> list[float]:
    """Steal so far of each vCPU, in ms (the kernel counts it in USER_HZ ticks, 10 ms here)."""
    tick = os.sysconf("SC_CLK_TCK")
    with open("/proc/stat") as f:
        rows = [line.split() for line in f if line.startswith("cpu") and not line.startswith("cpu ")]
    return [1000.0 * int(r[8]) / tick for r in rows]


def _sample(out: str) -> None:
    rows: list[list[float]] = []
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    while not stop:
        rows.append([time.monotonic(), *_read()])
        time.sleep(SAMPLE_S)
    Path(out).write_text(json.dumps(rows))


class StealSampler:
    """``start()`` before a run, ``stop()`` after it: the samples, [monotonic time, steal of vCPU 0 (ms), …]."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._out = Path(tempfile.mkstemp(prefix="steal-", suffix=".json")[1])

    def start(self) -> StealSampler:
        self._proc = subprocess.Popen([sys.executable, __file__, "--sample", str(self._out)])
        return self

    def stop(self) -> list[list[float]]:
        if self._proc is None:
            return []
        self._proc.terminate()
        self._proc.wait(timeout=30)
        try:
            return json.loads(self._out.read_text())
        except (OSError, ValueError):
            return []
        finally:
            self._out.unlink(missing_ok=True)


def stalls(samples: list[list[float]], start: float = -float("inf"), end: float = float("inf")) -> dict:
    """The stalls between monotonic times ``start`` and ``end``: how many, on one vCPU or on every one (each
    ≥ 10 ms), and the steal of each vCPU in the window (ms) against the window's length."""
    rows = [r for r in samples if start <= r[0] <= end]
    if len(rows) < 2:
        return {"window_s": 0.0, "stalls": 0, "stalls_all_cpus": 0, "steal_ms": [], "steal_fraction": None}
    bursts: list[list[float]] = []  # [first time, last time, steal per vCPU …]
    for before, after in zip(rows, rows[1:]):
        inc = [b - a for a, b in zip(before[1:], after[1:])]
        if sum(inc) <= 0:
            continue
        if bursts and after[0] - bursts[-1][1] < BURST_GAP_S:
            bursts[-1][1] = after[0]
            bursts[-1][2:] = [x + y for x, y in zip(bursts[-1][2:], inc)]
        else:
            bursts.append([after[0], after[0], *inc])
    big = [b for b in bursts if sum(b[2:]) >= STALL_MS]
    window = rows[-1][0] - rows[0][0]
    steal = [b - a for a, b in zip(rows[0][1:], rows[-1][1:])]
    return {
        "window_s": window,
        "stalls": len(big),
        "stalls_all_cpus": sum(1 for b in big if all(x >= 10.0 for x in b[2:])),
        "steal_ms": steal,
        "steal_fraction": sum(steal) / (1000.0 * window * len(steal)) if window > 0 else None,
    }


def _burn(seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sample", metavar="FILE", help="be the sampler: write the samples to FILE on SIGTERM")
    ap.add_argument("--seconds", type=float, default=15.0, help="each burn's length")
    ap.add_argument("--reps", type=int, default=2, help="burns of each size, alternating")
    a = ap.parse_args()
    if a.sample:
        _sample(a.sample)
        return 0
    print(f"Steal while 1 or 2 processes burn CPU for {a.seconds:g} s on {os.cpu_count()} vCPUs, alternating")
    for _ in range(a.reps):
        for n in (1, 2):
            sampler = StealSampler().start()
            time.sleep(0.5)
            t0 = time.monotonic()
            procs = [multiprocessing.Process(target=_burn, args=(a.seconds,)) for _ in range(n)]
            for p in procs:
                p.start()
            for p in procs:
                p.join()
            got = stalls(sampler.stop(), t0, time.monotonic())
            print(
                f"  {n} burning: steal {sum(got['steal_ms']):6.0f} ms ({100 * (got['steal_fraction'] or 0):.1f} % of "
                f"the vCPUs' time), stalls >= {STALL_MS:g} ms: {got['stalls']} ({got['stalls_all_cpus']} on every vCPU)",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
