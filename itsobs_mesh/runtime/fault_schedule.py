"""The world's part of fault injection: the scenario's ``[[fault]]`` schedule, applied at its step boundaries.

The world owns the clock, so before it publishes the tick of step k it asks the launcher's
coordinator (``ctl/request``, source ``schedule``) to execute every fault of step k, waits for the
acknowledgement, then publishes the fault itself on ``ctl/fault`` *before* the tick — the same
session and path as the tick, so every AV applies it exactly at step k (lockstep runs are
deterministic and reproduce ``simulate``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING

from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.fault_view import FaultTimeline, is_fault_control
from itsobs_mesh.runtime.fault_wire import fault_to_args, request_fault
from itsobs_mesh.runtime.keys import CTL_FAULT, Keys
from itsobs_mesh.runtime.session import put_reliably

if TYPE_CHECKING:
    from itsobs_mesh.scenario import FaultSpec

log = logging.getLogger("itsobs_mesh.faults")


class WorldFaults:
    """The world's part: it applies the scenario's ``[[fault]]`` schedule at its step boundaries and
    follows every fault's state, so that its lockstep barrier does not wait for a paused or dead AV
    and it ignores a restarted AV's first (estimate-less) message."""

    def __init__(self, faults: Sequence["FaultSpec"], keys: Keys, request_timeout: float = 60.0):
        self.schedule: dict[int, list] = {}
        for f in faults:
            self.schedule.setdefault(f.at, []).append(f)
        self.keys = keys
        self.timeout = request_timeout
        self.timeline = FaultTimeline()
        self.applied: list[tuple[int, str]] = []
        self.applied_seq: dict[int, str] = {}  # seq of each applied scheduled fault -> its text
        self.refused: list[tuple[int, str, str]] = []

    def update(self, c: codec.Control) -> None:
        """A ``ctl/fault`` or ``ctl/fault-state`` control seen on the world's ``ctl/**`` subscription."""
        if is_fault_control(c):
            self.timeline.update(c)

    def silent(self, av: str, step: int) -> bool:
        return not self.timeline.waits_for(av, step)

    def fresh_step(self, av: str, step: int) -> bool:
        """Whether ``av``'s message of ``step`` is the first of a restarted AV (it carries no estimate)."""
        return (av, step) in self.timeline.state_at(step).fresh

    def apply_due(self, session, step: int) -> None:
        """Before the tick of ``step``: have the launcher execute every fault of ``step``, then publish
        each on ``ctl/fault`` (so that it reaches every AV before the tick, on the same path)."""
        for f in self.schedule.get(step, []):
            args = fault_to_args(f)
            args["source"] = "schedule"
            reply = request_fault(session, self.keys, codec.Control(f.kind, args), self.timeout)
            if not reply.get("ok"):
                log.error(
                    "world: scheduled fault at step %d (%s) not applied: %s", step, f.describe(), reply.get("error")
                )
                self.refused.append((step, f.describe(), str(reply.get("error"))))
                continue
            c = codec.Control(reply["control"]["cmd"], reply["control"]["args"])
            self.timeline.update(c)
            put_reliably(session, self.keys.ctl(CTL_FAULT), codec.encode_control(c))
            self.applied.append((step, f.describe()))
            if isinstance(c.args.get("seq"), int):
                self.applied_seq[c.args["seq"]] = f.describe()
