"""What an integration test starts by hand beside a run, as a user on another host would: an
``itsobs-mesh agent`` that joins it with ``--connect``, an ``itsobs-mesh inject``; and the cleanup that
leaves no such process behind."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

from itsobs_mesh.runtime.launcher import RunResult, run_scenario

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT))


def run_with_hand_started_agent(scenario: Path, av: str, agent_args: list[str], **run_kwargs) -> tuple[RunResult, str]:
    """``run_scenario(scenario, external=[av], **run_kwargs)`` with AV ``av`` started by hand once the launcher's
    session is open (``agent --scenario --id --run --connect`` and ``agent_args``); it must leave with exit 0
    on the launcher's stop within 15 s.  The run's result and what the agent printed on stdout."""
    hand: list[subprocess.Popen] = []
    out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")  # files: a full pipe would block it

    def start(info: dict) -> None:
        cmd = [sys.executable, "-m", "itsobs_mesh", "agent", "--scenario", str(scenario), "--id", av]
        cmd += ["--run", info["run_id"], "--connect", info["endpoints"][0], *agent_args]
        hand.append(subprocess.Popen(cmd, env=_env(), stdout=out, stderr=err, text=True))

    with out, err:
        try:
            res = run_scenario(scenario, external=[av], on_started=start, **run_kwargs)
            code = hand[0].wait(15)
            err.seek(0)
            assert code == 0, err.read()[-2000:]  # it leaves on the launcher's ctl/stop
        finally:
            for p in hand:
                if p.poll() is None:
                    p.kill()
                    p.wait(5)
        out.seek(0)
        return res, out.read()


def inject(run_id: str, endpoint: str, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    """``itsobs-mesh inject --run RUN --connect ENDPOINT ARGS...``, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "itsobs_mesh", "inject", "--run", run_id, "--connect", endpoint, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_env(),
    )
