"""The Zenoh key space of one run (docs/design.md §5): every key of run ``R`` lives under ``itsobs/R/``.

::

    itsobs/<run>/av/<id>/msg          one message per AV per step (estimate k-1, measurement k)
    itsobs/<run>/av/<id>/to/<j>       moving traffic: the same message, to AV j in range (the only one j hears)
    itsobs/<run>/av/<id>/final        the AV's last posterior, once, after its last step
    itsobs/<run>/av/<id>/status       queryable: step, neighbours heard/missed, counters
    itsobs/<run>/world/sensor/<id>    AV <id>'s sensor reading of step k (also its step tick)
    itsobs/<run>/world/truth          ground truth (recorder / monitor only; AVs never subscribe)
    itsobs/<run>/world/progress       the world's progress reports (step, live AVs, worst MSE)
    itsobs/<run>/world/status         queryable: the world's progress and, once done, its result
    itsobs/<run>/ctl/**               run control (start, stop); fault requests, faults, fault state, events
    itsobs/<run>/alive/<role>/<id>    liveliness tokens (av, world, launcher, reader, ...)

Pure string handling, no Zenoh import: ids are checked here once so that a key never has to be
escaped (the scenario loader already restricts AV ids to letters, digits, '-' and '_').
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass

ROOT = "itsobs"
_ID_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_RUN_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")

# the fault protocol's leaves under ctl/ (runtime/fault_coordinator.py)
CTL_REQUEST = "request"  # queryable of the launcher's fault coordinator: fault requests
CTL_FAULT = "fault"  # every fault the coordinator executed, with the fault state after it
CTL_FAULT_STATE = "fault-state"  # the current fault state, re-sent to AVs that (re)join
CTL_EVENT = "event"  # free events for the recorder (alarms caused by a lost AV, forged faults)


class KeySpaceError(ValueError):
    """A run id, AV id or key that does not fit the key space; the message names it."""


def check_run_id(run: str) -> str:
    if not isinstance(run, str) or not _RUN_RE.match(run):
        raise KeySpaceError(f"run id {run!r}: use letters, digits, '_', '.', '-' (it becomes a Zenoh key chunk)")
    return run


def check_id(av: str, what: str = "AV id") -> str:
    if not isinstance(av, str) or not _ID_RE.match(av):
        raise KeySpaceError(f"{what} {av!r}: use letters, digits, '_', '-' (it becomes a Zenoh key chunk)")
    return av


def new_run_id(prefix: str = "run") -> str:
    """A run id unique on this machine and very likely everywhere: time, pid and random bits."""
    return f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{os.urandom(3).hex()}"


@dataclass(frozen=True)
class Keys:
    """All keys of one run."""

    run: str

    def __post_init__(self) -> None:
        check_run_id(self.run)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run}"

    # AVs
    def msg(self, av: str) -> str:
        return f"{self.prefix}/av/{check_id(av)}/msg"

    def to(self, av: str, receiver: str) -> str:
        """Moving traffic: AV ``av``'s message of a step put to one AV its radio reaches this step."""
        return f"{self.prefix}/av/{check_id(av)}/to/{check_id(receiver)}"

    def final(self, av: str) -> str:
        return f"{self.prefix}/av/{check_id(av)}/final"

    def status(self, av: str) -> str:
        return f"{self.prefix}/av/{check_id(av)}/status"

    @property
    def all_msgs(self) -> str:
        return f"{self.prefix}/av/*/msg"

    @property
    def all_finals(self) -> str:
        return f"{self.prefix}/av/*/final"

    @property
    def all_status(self) -> str:
        return f"{self.prefix}/av/*/status"

    # world
    def sensor(self, av: str) -> str:
        return f"{self.prefix}/world/sensor/{check_id(av)}"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/world/truth"

    @property
    def progress(self) -> str:
        return f"{self.prefix}/world/progress"

    @property
    def world_status(self) -> str:
        return f"{self.prefix}/world/status"

    # control
    def ctl(self, what: str) -> str:
        return f"{self.prefix}/ctl/{what}"

    @property
    def all_ctl(self) -> str:
        return f"{self.prefix}/ctl/**"

    # liveliness
    def alive(self, role: str, ident: str) -> str:
        return f"{self.prefix}/alive/{check_id(role, 'role')}/{check_id(ident)}"

    def all_alive(self, role: str | None = None) -> str:
        return f"{self.prefix}/alive/{role}/*" if role else f"{self.prefix}/alive/**"

    # parsing
    def av_of(self, key: str, leaf: str = "msg") -> str | None:
        """The AV id in ``itsobs/<run>/av/<id>/<leaf>``, or None if ``key`` is not such a key."""
        head = f"{self.prefix}/av/"
        tail = f"/{leaf}"
        if not (key.startswith(head) and key.endswith(tail)):
            return None
        av = key[len(head) : len(key) - len(tail)]
        return av if _ID_RE.match(av) else None

    def alive_of(self, key: str) -> tuple[str, str] | None:
        """(role, id) of a liveliness key of this run, or None."""
        head = f"{self.prefix}/alive/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if len(parts) != 2 or not all(_ID_RE.match(p) for p in parts):
            return None
        return parts[0], parts[1]
