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

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
FIG1 = ROOT / "deploy" / "scenarios" / "paper-fig1.toml"
AUTOGROUP = Path("/proc/self/autogroup")


def _autogroup_writable() -> bool:
    """Whether this host lets a process lower its autogroup's priority (a kernel with autogroups, /proc
    writable): where not, ``lower_priority`` says so and the agents run on with their threads' nice only."""
    code = "from itsobs_mesh.runtime.process import lower_priority; print(lower_priority(1))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, start_new_session=True
    )
    return AUTOGROUP.exists() and out.stdout.strip() == "None"


def _nice_of(pid: int) -> int:
    """The nice value of a process's main thread (field 19 of /proc/<pid>/stat)."""
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


def _group_nice(pid: int) -> int | None:
    path = Path(f"/proc/{pid}/autogroup")
    return int(path.read_text().split()[-1]) if path.exists() else None


def test_host_steal_is_read_where_the_kernel_gives_it():
    from itsobs_mesh.runtime.process import host_steal_ms

    got = host_steal_ms()
    assert got is None or got >= 0.0
    if Path("/proc/stat").exists():
        assert isinstance(got, float)


def test_lower_priority_sets_the_threads_and_the_autogroup():
    code = (
        "import os, threading; from itsobs_mesh.runtime.process import lower_priority\n"
        "why = lower_priority(7); assert why is None or 'autogroup' in why, why\n"
        "t = threading.Thread(target=lambda: print(os.nice(0))); t.start(); t.join()\n"  # a later thread inherits
        "print(open('/proc/self/autogroup').read().split()[-1] if os.path.exists('/proc/self/autogroup') else 'none')"
    )
    # a session of its own, as the launcher's children: its autogroup is its own, not this test's
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, start_new_session=True, check=True
    ).stdout.split()
    assert int(out[0]) == min(19, os.nice(0) + 7)
    if _autogroup_writable():
        assert int(out[1]) == min(19, _group_nice(os.getpid()) + 7)
    for bad in (0, 20, -1):
        with pytest.raises(ValueError, match="--nice"):
            from itsobs_mesh.runtime.process import lower_priority

            lower_priority(bad)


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
                    seen[name] = (_nice_of(pid), _group_nice(pid))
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
    if _autogroup_writable():
        world_group = seen["world"][1]
        assert all(group == min(19, world_group + want) for _, group in agents.values()), seen
