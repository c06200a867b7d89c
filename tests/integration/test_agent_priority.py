"""``run --agent-nice N``: the agents lower their CPU priority (threads and autogroup) so that a realtime run's
clock keeps time on a host short of CPU; by default they do not; ``lower_priority`` itself (runtime/process.py)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from itsobs_mesh.runtime.launcher import DEDICATED_HOST_AGENT_NICE, run_scenario
from itsobs_mesh.runtime.process import autogroup_nice, lower_priority

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
FIG1 = ROOT / "deploy" / "scenarios" / "paper-fig1.toml"


def _nice_of(pid: int) -> int:
    """The nice value of a process's main thread (field 19 of /proc/<pid>/stat)."""
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


def test_host_steal_is_read_where_the_kernel_gives_it():
    from itsobs_mesh.runtime.process import host_steal_ms

    got = host_steal_ms()
    assert got is None or got >= 0.0
    if Path("/proc/stat").exists():
        assert isinstance(got, float)


def test_lower_priority_sets_the_threads_and_the_autogroup():
    code = (
        "import os, threading; from itsobs_mesh.runtime.process import autogroup_nice, lower_priority\n"
        "before = autogroup_nice()\n"
        "why = lower_priority(7)\n"
        "t = threading.Thread(target=lambda: print(os.nice(0))); t.start(); t.join()\n"  # a later thread inherits
        "print(before, autogroup_nice(), repr(why))"
    )
    # a session of its own, as the launcher's children: its autogroup is its own, not this test's
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, start_new_session=True, check=True
    ).stdout.split(maxsplit=3)
    threads, before, after, why = int(out[0]), out[1], out[2], out[3].strip()
    assert threads == min(19, os.nice(0) + 7)
    if before == "None":  # no autogroup here (none in the kernel, or a cgroup holds the process): threads only
        assert after == "None" and (why == "None" or "its threads only" in why), out
    elif why == "None":  # where /proc lets a process lower its own group
        assert int(after) == min(19, int(before) + 7), out
    else:
        assert "its threads only" in why and after == before, out
    for bad in (0, 20, -1):
        with pytest.raises(ValueError, match="--nice"):
            lower_priority(bad)


def test_a_process_in_no_autogroup_lowers_its_threads_and_says_so():
    """As on a host whose processes sit in a cgroup with its own CPU share (/proc/<pid>/autogroup empty)."""
    code = (
        "import os; from itsobs_mesh.runtime import process\n"
        "process.autogroup_nice = lambda pid='self': None\n"
        "why = process.lower_priority(3); print(os.nice(0)); print(why)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, start_new_session=True, check=True
    ).stdout.splitlines()
    assert int(out[0]) == min(19, os.nice(0) + 3)
    assert out[1] == (
        "its threads only: /proc/self/autogroup: this process is in no autogroup"
        if Path("/proc/self/autogroup").exists()
        else "None"
    )


def test_autogroup_nice_reads_what_the_kernel_gives():
    assert autogroup_nice(os.getpid()) == autogroup_nice()
    assert autogroup_nice(2**22 + 12345) is None  # no such process
    got = autogroup_nice()
    if got is not None:
        assert -20 <= got <= 19


@pytest.mark.parametrize(
    "mode, nice", [("realtime", DEDICATED_HOST_AGENT_NICE), ("realtime", 0), ("lockstep", 0), ("lockstep", 5)]
)
def test_agents_run_below_the_world_by_agent_nice(mode, nice):
    seen: dict[str, tuple[int, int | None]] = {}

    def ready(info: dict) -> None:
        def read() -> None:
            time.sleep(0.2)
            for name, pid in info["pids"].items():
                try:
                    seen[name] = (_nice_of(pid), autogroup_nice(pid))
                except OSError:
                    pass

        threading.Thread(target=read, daemon=True).start()

    res = run_scenario(FIG1, mode=mode, steps=60, join_timeout=60, run_timeout=120, on_ready=ready, agent_nice=nice)
    s = res.summary
    assert s["completed"], s["exit_reason"]
    assert s["agent_nice"] == nice
    # the clock's own rate and CPU, and the late ticks that followed the host's steal (a subset of all late ones)
    assert s["ticks_per_s"] > 0 and s["cpu_s_ticks"] > 0
    assert 0 <= s["world_overruns_after_steal"] <= s["world_overruns"]
    if mode == "lockstep":
        assert s["world_overruns"] == 0
    agents = {k: v for k, v in seen.items() if k.startswith("av-")}
    assert len(agents) == 4 and "world" in seen, seen
    want = nice
    base = os.nice(0)
    assert all(nice == min(19, base + want) for nice, _ in agents.values()), seen
    assert seen["world"][0] == base, seen
    world_group = seen["world"][1]
    if world_group is not None and all(group is not None for _, group in agents.values()):
        # every process in a session (an autogroup) of its own, each starting at the same nice: where /proc
        # lets an agent lower its own, it is ``nice`` below the world's
        lowered = [group == min(19, world_group + want) for _, group in agents.values()]
        assert all(lowered) or (want and not any(lowered)), seen
