"""The recorder of a moving-traffic run: the world's per-step snapshots into the map recording of ``simulate``.

``run --record F.rrd`` on a ``[traffic] kind = "sumo"`` scenario starts ``itsobs-mesh recorder`` as for any
run; :func:`~itsobs_mesh.runtime.recorder_node.run_recorder` hands a traffic scenario to
:class:`TrafficRecorderProcess`.  The world, which holds the truth and scores every posterior, sends each
step as a :class:`codec.TrafficSnapshot` on ``world/truth`` once that step's posteriors are in (two
ticks later, and the last ones after the finals), while a recorder's token is present; the recorder
writes it with ``recording/traffic.TrafficRecording`` — the writer of ``simulate --record``, one layout
(the lanes, every vehicle, the delivered links, the sensing rays, each AV's estimates; errors, the
trackable fraction, κ(k) and the events).  The faults are events of the snapshot of the step the world's
ticks first applied them (a live fault can land after the ``at`` its ``ctl/fault`` announces), as in
``run --json``; ``ctl/stop``, the world's or the launcher's token gone, or the last step written end it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.runtime.recorder_node import queueing_callback
from itsobs_mesh.scenario import Scenario

log = logging.getLogger("itsobs_mesh.recorder")

TOKEN = ("recorder", "recorder")


@dataclass(frozen=True)
class _Held:
    """An AV's estimates as the map draws them (``TrafficRecording`` reads ``mean`` and ``known``)."""

    mean: np.ndarray = field(repr=False)
    known: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class _Frame:
    """A snapshot in the shape of ``traffic.simulate.TrafficFrame`` (what ``TrafficRecording.on_step`` reads)."""

    k: int
    vehicles: tuple
    delivered: frozenset
    reads: np.ndarray
    active: frozenset
    beliefs: dict
    trackable: np.ndarray
    err: np.ndarray
    kappa: tuple | None = None
    events: tuple = ()


class TrafficRecorderProcess:
    """Zenoh subscriptions around a ``TrafficRecording`` (callbacks only enqueue; the main thread writes)."""

    def __init__(
        self, scenario: Scenario, keys: Keys, out: str | Path, *, launcher: str | None = None, end_wait_s: float = 5.0
    ):
        self.scenario, self.keys, self.out = scenario, keys, Path(out)
        self.launcher, self.end_wait_s = launcher, end_wait_s
        self.stop = threading.Event()
        self.wake = threading.Event()
        self.inbox: deque[tuple[str, str, Any]] = deque()
        self.reason = ""
        self.steps_total: int | None = None
        self.last_written = 0
        self.done = False
        self.world_seen = False
        self.written = self.decode_errors = 0
        self._pos = list(scenario.motion_model().position_indices)
        self._m = scenario.motion_model().m

    def _enqueue(self, what: str):
        return queueing_callback(self.inbox, self.wake, what)

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        if role == "world":
            self.world_seen = self.world_seen or alive
            if not alive and self.world_seen:
                self.reason = self.reason or "the world's liveliness token went away"
                self.stop.set()
        elif role == "launcher" and ident == self.launcher and not alive:
            self.reason = self.reason or "the launcher's liveliness token went away"
            self.stop.set()
        self.wake.set()

    def _frame(self, s: codec.TrafficSnapshot) -> _Frame:
        ids = self.scenario.av_ids
        beliefs = {}
        for i in range(len(ids)):
            mean = np.full((s.estimates.shape[1], self._m), np.nan)
            mean[:, self._pos] = s.estimates[i]
            beliefs[i] = _Held(mean, np.isfinite(s.estimates[i]).all(axis=1))
        active = frozenset(a for a, on in zip(ids, s.active) if on)
        return _Frame(
            s.step, s.vehicles, frozenset(s.delivered), s.reads, active, beliefs, s.trackable, s.err, s.kappa, s.events
        )

    def _dispatch(self, rec, what: str, key: str, payload: bytes) -> None:
        sc = self.scenario
        try:
            if what == "frame":
                s = codec.decode_traffic_snapshot(payload, avs=len(sc.av_ids), hdvs=len(sc.hdv_ids))
                if s.step <= self.last_written:
                    return
                rec.on_step(self._frame(s))
                self.last_written = s.step
                self.written += 1
            elif what == "progress":
                p = codec.decode_progress(payload)
                self.steps_total, self.done = p.steps, self.done or p.done
            elif what == "ctl":
                c = codec.decode_control(payload)
                if c.command == "stop":
                    self.reason = self.reason or "ctl/stop"
                    self.stop.set()
        except (codec.CodecError, ValueError) as exc:
            self.decode_errors += 1
            log.warning("recorder: dropped message on %s: %s", key, exc)
        except Exception as exc:  # a message must never end the recording
            self.decode_errors += 1
            log.exception("recorder: message on %s could not be handled: %s", key, exc)

    def run(self, session) -> int:
        from itsobs_mesh.runtime.recording.traffic import TrafficRecording
        from itsobs_mesh.runtime.session import Liveliness

        keys, sc = self.keys, self.scenario
        rec = TrafficRecording(self.out, sc, sc.seed, run_id=keys.run)
        subs = [
            session.declare_subscriber(keys.truth, self._enqueue("frame")),
            session.declare_subscriber(keys.all_ctl, self._enqueue("ctl")),
            session.declare_subscriber(keys.progress, self._enqueue("progress")),
        ]
        live = Liveliness(session, keys, self._on_alive)
        token = session.liveliness().declare_token(keys.alive(*TOKEN))
        done_at: float | None = None
        try:
            while not self.stop.is_set():
                self.wake.wait(0.05)
                self.wake.clear()
                while self.inbox:
                    self._dispatch(rec, *self.inbox.popleft())
                if self.done:
                    done_at = done_at or time.monotonic()
                    if (self.steps_total is not None and self.last_written >= self.steps_total) or (
                        time.monotonic() - done_at > self.end_wait_s
                    ):
                        self.reason = "the run is done"
                        break
        finally:
            token.undeclare()
            live.close()
            for s in subs:
                s.undeclare()
            while self.inbox:
                self._dispatch(rec, *self.inbox.popleft())
            rec.close()
        log.info(
            "recorder: %s; %d traffic steps written, %d dropped -> %s",
            self.reason,
            self.written,
            self.decode_errors,
            self.out,
        )
        return 0
