"""CPU time of a run's child processes, for the benchmarks that time a distributed run: pass
:meth:`ChildCpu.ready` as ``run_scenario(..., on_ready=...)``; afterwards :meth:`spent` gives each child's
CPU seconds (utime + stime from /proc) since the clock started, not counting what joining cost."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path


class ChildCpu:
    def __init__(self, keep=lambda name: name == "world" or name.startswith("av-")) -> None:
        self.keep = keep  # which of the launcher's children (by name) to follow
        self.cpu: dict[str, float] = {}
        self.first: dict[str, float] = {}
        self._tick = os.sysconf("SC_CLK_TCK")

    def _sample(self, pids: dict) -> None:  # each child's utime + stime, until it is gone
        while pids:
            for name, pid in list(pids.items()):
                try:
                    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    self.cpu[name] = (int(f[11]) + int(f[12])) / self._tick
                except (OSError, IndexError, ValueError):
                    pids.pop(name)
            time.sleep(0.1)

    def ready(self, info: dict) -> None:
        """The launcher's on_ready: the clock starts now."""
        pids = {k: v for k, v in info["pids"].items() if self.keep(k)}
        threading.Thread(target=self._sample, args=(pids,), daemon=True).start()
        time.sleep(0.3)
        self.first.update(self.cpu)

    def spent(self, name: str) -> float:
        return self.cpu.get(name, 0.0) - self.first.get(name, 0.0)

    def total(self) -> float:
        return sum(self.spent(k) for k in self.cpu)
