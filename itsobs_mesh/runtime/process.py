"""What every runtime process (agent, world, recorder) sets up the same way: logging, signals, the GC,
and (an agent of a realtime run on one host) a lower scheduling priority than the world's clock.

Also the one grace period of a run's owners: a process whose owner's liveliness token (the launcher's,
or the world's after the last step) went away leaves only if it stays away ``OWNER_GRACE_S``.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from collections.abc import Callable

OWNER_GRACE_S = 3.0  # the launcher's token (or the world's, after the last step) must stay away this long


def setup_logging() -> None:
    """Log to stderr at ``$ITSOBS_LOG`` (default WARNING)."""
    logging.basicConfig(
        level=os.environ.get("ITSOBS_LOG", "WARNING").upper(),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def quiet_gc() -> None:
    """Keep Python's cyclic GC off the message path: freeze what exists after start-up and collect the
    young generation rarely (the per-message objects are acyclic and freed by reference counting, but
    the collector scanned the imports' long-lived objects every few thousand allocations; measured with
    py-spy on a 32-AV realtime run: ~25 % of an agent's samples)."""
    import gc

    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 100)


def install_signal_handlers(stop: threading.Event, on_stop: Callable[[], None] | None = None) -> None:
    """SIGINT and SIGTERM set ``stop`` (then call ``on_stop``)."""

    def handler(signum, _frame):
        stop.set()
        if on_stop is not None:
            on_stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def lower_priority(nice: int) -> str | None:
    """Lower this process's CPU priority by ``nice`` (1–19) before it starts any thread, so that every
    thread inherits it; None if it did, else what it did not do and why (the process runs on).

    Two settings, because on Linux a thread's nice value counts only against the threads of its own
    *autogroup* (``sched(7)``; one per session, and every runtime process is spawned in a session of
    its own): ``os.nice`` for the threads, and ``/proc/self/autogroup`` for the group, where the kernel
    has it.  An unprivileged process may lower its own priority, never raise it.

    Why an agent may do it in a realtime run on one host (``run --agent-nice``; docs/decisions/traffic-runtime.md):
    the world is the run's clock, and when the host has less CPU than the AVs want, an agent that waits for
    the CPU misses a deadline (counted, reported) while a world that waits sends every AV its tick late.
    The price: the agents then come after every other process of the machine as well.
    Measured, realtime dense-32, 400 steps: ticks late 397 of 400 with every process at nice 0; with the
    agents' threads at nice 10 but not their autogroups, still 396; with both, 50; with both at 19, 2–4."""
    if not isinstance(nice, int) or not 1 <= nice <= 19:
        raise ValueError(f"--nice {nice!r}: expected an integer in 1..19")
    try:
        os.nice(nice)
    except OSError as exc:
        return f"not applied: os.nice({nice}): {exc}"
    group = "/proc/self/autogroup"
    now = autogroup_nice()
    if now is None:
        # no autogroups in this kernel, or this process sits in a cgroup that sets its CPU share instead
        # (the file is then empty): the threads' nice is all there is to set
        return None if not os.path.exists(group) else f"its threads only: {group}: this process is in no autogroup"
    try:
        with open(group, "w") as f:
            f.write(str(min(19, now + nice)))
    except OSError as exc:
        return f"its threads only: {group}: {exc}"
    return None


def autogroup_nice(pid: int | str = "self") -> int | None:
    """The nice value of a process's autogroup (``/proc/<pid>/autogroup``: "/autogroup-123 nice 0"); None where
    the kernel has no autogroups or the process is in none (a cgroup with its own CPU share: the file is empty)."""
    try:
        with open(f"/proc/{pid}/autogroup") as f:
            fields = f.read().split()
    except OSError:
        return None
    try:
        return int(fields[-1]) if len(fields) == 3 and fields[1] == "nice" else None
    except ValueError:
        return None


def host_steal_ms() -> float | None:
    """CPU time the hypervisor has taken from this (virtual) machine since boot, in ms, summed over its CPUs
    (``steal`` of /proc/stat's first line); None where the kernel does not say.  A realtime world counts the
    late ticks that followed such a loss (``WorldProcess``), which no priority inside the machine can prevent."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return 1000.0 * int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None
