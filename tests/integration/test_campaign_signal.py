"""A campaign stopped by a signal leaves none of its worker processes behind (campaign/workers.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PLATOON = ROOT / "deploy" / "scenarios" / "paper-fig1.toml"


def _children(pid: int) -> set[int]:
    out = set()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.add(int(d))
    return out


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for p in pids:
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.add(p)
    return alive


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_a_stopped_campaign_leaves_no_worker_behind(tmp_path, sig):
    """SIGTERM: the campaign stops its workers and exits 143 saying so; SIGKILL (no clean-up possible): each
    worker sees its parent gone and exits by itself."""
    spec = tmp_path / "long.toml"
    spec.write_text(f'[campaign]\nname = "long"\nscenarios = ["{PLATOON}"]\nseeds = {{ start = 1, count = 4000 }}\n')
    out = tmp_path / "out"
    log = (tmp_path / "stderr").open("w")  # a file, not a pipe: a worker left behind would hold a pipe open
    p = subprocess.Popen(
        [sys.executable, "-m", "itsobs_mesh", "campaign", str(spec), "-o", str(out), "--jobs", "2"],
        stdout=subprocess.DEVNULL,
        stderr=log,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        start_new_session=True,
    )
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and p.poll() is None:
            workers |= _children(p.pid)
            if len(_alive(workers)) >= 2:
                break
            time.sleep(0.2)
        assert len(_alive(workers)) >= 2, f"the campaign never ran two workers ({p.poll()})"
        time.sleep(1.0)
        workers |= _children(p.pid)
        p.send_signal(sig)
        p.wait(timeout=60)
        err = (tmp_path / "stderr").read_text()
        if sig == signal.SIGTERM:
            assert p.returncode == 143, err
            assert "terminated (SIGTERM)" in err and "--resume" in err, err
        else:
            assert p.returncode == -signal.SIGKILL
        deadline = time.monotonic() + 20
        while _alive(workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(workers), f"workers left behind: {_alive(workers)}"
    finally:
        log.close()
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
        for w in _alive(workers):
            os.kill(w, signal.SIGKILL)
