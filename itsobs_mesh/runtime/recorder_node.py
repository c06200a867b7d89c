"""The recorder process: subscribes to one run over Zenoh and writes its ``.rrd`` (via ``runtime/recording/``).

``itsobs-mesh recorder --scenario FILE --run RUN --out FILE.rrd [--connect EP] [--listen EP]`` (the launcher's
child; :func:`run_recorder` is its entry point)

For the launcher: ``run_scenario(..., extra=[launcher_extra(FILE)])`` (an ``ExtraProcess`` with the
token ``alive/recorder/recorder``) — the run then starts only once the recorder listens, so it misses
nothing.

What it listens to (``itsobs/<run>/…``; explicit key expressions rather than ``**`` so that the
world's sensor readings, the bulk of the traffic, are never delivered to it):

* ``world/truth`` — x_k;  ``av/*/msg`` — AV j's message of step k carries x̂_{j,k-1|k-1};
  ``av/*/final`` — x̂_{j,K|K} after the last step K.  Step k is written once its truth and the
  estimate of every AV whose liveliness token is present have arrived — or, when one is missing
  (a paused AV, a lost message), once ``--settle`` seconds have passed *and* the world has published
  two more steps (in lockstep the world only does so after every live AV sent that estimate), or
  after 8 × ``--settle`` whatever happens.  An estimate that comes later still is counted as
  ``late`` and dropped.  Steps are written in order.  A truth or estimate more than
  :data:`MAX_AHEAD` steps beyond the step being assembled is ignored and counted as ``far``:
  one message with step 10¹² must cost one message, not a pending entry per step up to it.
  Per step: MSE and per-HDV error of every AV (``metrics.mse`` / ``metrics.hdv_errors``, the very
  functions of ``simulate`` and the world's scorekeeping), true and estimated HDV positions.
* ``ctl/**`` — fault commands: a :class:`codec.Control` whose ``command`` is a ``FaultKind`` and
  whose ``args`` are the fields of ``scenario.FaultSpec`` (read strictly by
  ``fault_wire.fault_from_control``: a malformed one is counted and dropped) is applied to the recorder's
  ``FaultState``: it becomes an event (text ``FaultSpec.describe()``, like ``simulate``), the graph
  is re-logged, and the observability alarms are re-checked with ``AlarmTracker`` exactly as
  ``simulate`` does.  A ``Control("event", {step, kind, target, text, level, boundary, data})``
  is logged as a free event (never a phase boundary unless it says so).  ``stop`` ends recording.
* ``alive/**`` — liveliness: an AV whose token vanishes without a kill/pause is shown dead in the
  graph (event ``av-lost``, not a phase boundary); the world's token vanishing ends recording.
* ``world/progress`` — ``done`` ends recording once the last step is written.

Ending (normal end, ``ctl/stop``, SIGINT/SIGTERM, the world or launcher gone): every pending step
is written, then :meth:`RunRecording.close` writes the footer.  If the recorder itself is killed,
``itsobs-mesh recording repair FILE`` restores the file; what is lost is the writer's last ~0.5 s
(``RunRecording``'s flush interval) plus any step still waiting for a missing estimate.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from itsobs_mesh.analysis.alarms import AlarmTracker
from itsobs_mesh.fault_kind import FaultKind
from itsobs_mesh.faults import FaultState, topology_changes
from itsobs_mesh.graph.network import Network
from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.fault_wire import fault_from_control
from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.runtime.recording import RunRecording
from itsobs_mesh.runtime.session import Endpoints
from itsobs_mesh.scenario import FaultSpec, Scenario, load_scenario, scenario_to_dict
from itsobs_mesh.sim import metrics

log = logging.getLogger("itsobs_mesh.recorder")

TOKEN = ("recorder", "recorder")
MAX_AHEAD = 1000  # steps beyond the one being assembled that are still taken (the recorder never lags this far)


@dataclass
class Counters:
    steps_written: int = 0
    steps_incomplete: int = 0  # written with some live AV's estimate missing
    late: int = 0  # estimates or truths that arrived after their step was written
    far: int = 0  # truths or estimates for a step more than MAX_AHEAD beyond the current one: ignored
    skipped: int = 0  # steps never written because their truth never came (at close)
    decode_errors: int = 0
    events: int = 0


def queueing_callback(inbox: deque, wake: threading.Event, what: str):
    """A subscriber callback for a recorder: Zenoh's thread only queues ``(what, key, payload)`` on ``inbox``
    and sets ``wake``; the recorder's main thread decodes and writes (both recorder processes use it)."""

    def cb(sample) -> None:
        inbox.append((what, str(sample.key_expr), sample.payload.to_bytes()))
        wake.set()

    return cb


@dataclass
class _Pending:
    truth: np.ndarray | None = None
    truth_at: float | None = None
    est: dict[str, np.ndarray] = field(default_factory=dict)


class Recorder:
    """Assembles the run's messages into steps and feeds a :class:`RunRecording`.

    The ``on_*`` methods take decoded values and are thread-safe (Zenoh calls them from its
    threads); :meth:`pump` writes every step that is ready and is called from the main loop.
    """

    def __init__(
        self,
        scenario: Scenario,
        run_id: str,
        path: str | Path,
        *,
        settle_s: float = 0.5,
        certificate: dict | None = None,
        recording: RunRecording | None = None,
    ):
        self.scenario = scenario
        self.ids = scenario.av_ids
        self.hdvs = scenario.hdv_ids
        self.N = len(self.hdvs)
        model = scenario.motion_model()
        self.m = model.m
        self.ix, self.iy = model.position_indices
        self.settle_s = float(settle_s)
        self.base = Network.from_scenario(scenario)
        self.sensing = [(a, h) for h, avs in scenario.sensing().items() for a in avs]
        self.state = FaultState()
        self.tracker = AlarmTracker(scenario)
        self.lost: set[str] = set()  # AVs whose token vanished without a fault saying why
        self.present: set[str] = set(self.ids)  # optimistic until liveliness says otherwise
        self.lock = threading.RLock()
        self.pending: dict[int, _Pending] = {}
        self.next_step = 1  # the world publishes truth from step 1 (x_0 is never sent)
        self.newest_truth = 0
        self.counters = Counters()
        self.rec = recording or RunRecording(path, run_id, self.ids, self.hdvs, dt=scenario.dt)
        self.rec.log_scenario(scenario_to_dict(scenario), certificate or {})
        self.rec.log_graph(0, *self._graph(), self.sensing)

    # ----------------------------------------------------------------- inputs (any thread)
    def on_truth(self, step: int, x: np.ndarray, *, now: float | None = None) -> None:
        """x_step from the world; ``now`` (monotonic seconds, default the clock) starts its settle wait."""
        with self.lock:
            if step < self.next_step:
                self.counters.late += 1
                return
            if step > self.next_step + MAX_AHEAD:
                self.counters.far += 1
                return
            p = self.pending.setdefault(step, _Pending())
            p.truth, p.truth_at = np.array(x, dtype=float), time.monotonic() if now is None else float(now)
            self.newest_truth = max(self.newest_truth, step)

    def on_estimate(self, av: str, step: int, x: np.ndarray) -> None:
        """``x`` = x̂_{av, step|step} (from the message of step+1, or the final one)."""
        with self.lock:
            if step < self.next_step:
                if step >= 1:
                    self.counters.late += 1
                return
            if step > max(self.next_step, self.newest_truth) + MAX_AHEAD:
                self.counters.far += 1
                return
            self.pending.setdefault(step, _Pending()).est[av] = np.array(x, dtype=float)

    def on_alive(self, av: str, alive: bool) -> None:
        with self.lock:
            if alive:
                self.present.add(av)
                if av in self.lost:
                    self.lost.discard(av)
                    self._event(
                        self._current_step(), "av-back", av, f"AV {av} is back (liveliness)", "INFO", boundary=False
                    )
                    self._log_graph(self._current_step())
            else:
                self.present.discard(av)
                if av not in self.state.dead and av not in self.state.paused and av not in self.lost:
                    self.lost.add(av)
                    self._event(
                        self._current_step(),
                        "av-lost",
                        av,
                        f"AV {av} lost (liveliness token gone)",
                        "WARN",
                        boundary=False,
                    )
                    self._log_graph(self._current_step())

    def on_fault(self, f: FaultSpec) -> None:
        with self.lock:
            self.state = self.state.apply(f, self.base)
            self._event(f.at, f.kind, f.target, f.describe(), FaultKind(f.kind).level)
            if topology_changes(f):  # the rule of simulate: only topology changes re-check
                raised, cleared = self.tracker.update(f.at, self.state.network(self.base))
                for a in raised:
                    self._event(
                        f.at, "alarm", a.hdv, f"alarm: {a.describe()}", "WARN", data={"hdv": a.hdv, "avs": list(a.avs)}
                    )
                for a in cleared:
                    self._event(
                        f.at,
                        "alarm-cleared",
                        a.hdv,
                        f"alarm cleared: {a.describe()}",
                        "INFO",
                        data={"hdv": a.hdv, "avs": list(a.avs)},
                    )
            self._log_graph(f.at)

    def on_event(self, args: dict[str, Any]) -> None:
        step = args.get("step")
        kind = args.get("kind")
        if isinstance(step, bool) or not isinstance(step, int) or not isinstance(kind, str) or not kind:
            raise ValueError(f"event needs an integer 'step' and a 'kind', got {args!r}")
        with self.lock:
            self._event(
                step,
                kind,
                str(args.get("target", "")),
                str(args.get("text", "")),
                str(args.get("level", "INFO")),
                boundary=bool(args.get("boundary", False)),
                data=args.get("data") or {},
            )

    # ----------------------------------------------------------------- output
    def _current_step(self) -> int:
        return max(self.next_step - 1, 0)

    def _event(
        self,
        step: int,
        kind: str,
        target: str,
        text: str,
        level: str,
        *,
        boundary: bool | None = None,
        data: dict | None = None,
    ) -> None:
        self.rec.log_event(step, kind, target, text, level, boundary=boundary, data=data)
        self.counters.events += 1

    def _graph(self) -> tuple[dict[str, str], dict[tuple[str, str], str]]:
        nodes = {
            a: ("dead" if a in self.state.dead or a in self.lost else "paused" if a in self.state.paused else "alive")
            for a in self.ids
        }
        arcs = {arc: ("down" if self.state.arc_blocked(arc) else "up") for arc in self.base.arcs}
        return nodes, arcs

    def _log_graph(self, step: int) -> None:
        self.rec.log_graph(step, *self._graph(), self.sensing)

    def _expected(self) -> set[str]:
        return {a for a in self.ids if a in self.present and a not in self.state.dead and a not in self.lost}

    def _write(self, k: int, p: _Pending) -> None:
        truth = p.truth
        N, m = self.N, self.m
        t = truth.reshape(N, m)
        mse, err, est = {}, {}, {}
        for a in self.ids:
            x = p.est.get(a)
            if x is None or x.shape != truth.shape:
                continue
            mse[a] = metrics.mse(x, truth)
            err[a] = dict(zip(self.hdvs, map(float, metrics.hdv_errors(x, truth, N))))
            e = x.reshape(N, m)
            est[a] = {h: (e[j, self.ix], e[j, self.iy]) for j, h in enumerate(self.hdvs)}
        if not self._expected() <= set(mse):
            self.counters.steps_incomplete += 1
        self.rec.log_step(
            k,
            mse=mse,
            error=err,
            truth={h: (t[j, self.ix], t[j, self.iy]) for j, h in enumerate(self.hdvs)},
            estimates=est,
        )
        self.counters.steps_written += 1

    def pump(self, *, now: float | None = None, final: bool = False) -> int:
        """Write every step that is ready at ``now`` (monotonic seconds, default the clock; all of them
        if ``final``); returns how many were written."""
        wrote = 0
        now = time.monotonic() if now is None else float(now)
        with self.lock:
            while True:
                k = self.next_step
                p = self.pending.get(k)
                if p is None or p.truth is None:
                    if final and self._skip_to_next_truth():
                        continue
                    break
                complete = self._expected() <= set(p.est)
                waited = now - p.truth_at
                # give up on a missing estimate only when the run has moved on (the world published
                # two more steps: in lockstep that means every live AV had sent it) or much later:
                # a machine that stalls as a whole must not make the recorder drop data
                moved_on = self.newest_truth >= k + 2 and waited >= self.settle_s
                if not (complete or final or moved_on or waited >= 8 * self.settle_s):
                    break
                self._write(k, self.pending.pop(k))
                self.next_step += 1
                wrote += 1
        return wrote

    def _skip_to_next_truth(self) -> bool:
        """At the end: jump over the steps whose truth never came to the next one that has it."""
        later = [s for s, q in self.pending.items() if s > self.next_step and q.truth is not None]
        if not later:
            return False
        target = min(later)
        self.counters.skipped += target - self.next_step
        for s in [s for s in self.pending if s < target]:
            del self.pending[s]
        self.next_step = target
        return True

    def close(self) -> None:
        with self.lock:
            self.pump(final=True)
        self.rec.close()


# =============================================================================== the Zenoh side


class RecorderProcess:
    """Zenoh subscriptions and life cycle around a :class:`Recorder`.

    Zenoh callbacks only append ``(what, key, payload)`` to a deque and return: a subscriber that
    blocks makes Zenoh's default congestion control drop the publishers' messages to it (measured:
    ~8 % of the AV messages were lost while the callbacks waited for the writer's lock).  The main
    thread decodes, assembles and writes.
    """

    def __init__(
        self,
        scenario: Scenario,
        keys: Keys,
        out: str | Path,
        *,
        settle_s: float = 0.5,
        launcher: str | None = None,
        end_wait_s: float = 2.0,
    ):
        self.scenario = scenario
        self.keys = keys
        self.out = Path(out)
        self.settle_s = settle_s
        self.launcher = launcher
        self.end_wait_s = end_wait_s
        self.dim = scenario.motion_model().m * len(scenario.hdvs)
        self.stop = threading.Event()
        self.wake = threading.Event()
        self.inbox: deque[tuple[str, str, Any]] = deque()
        self.reason = ""
        self.recorder: Recorder | None = None
        self.steps_total: int | None = None
        self.world_seen = False
        self.done = False

    # Zenoh threads: enqueue only ----------------------------------------------
    def _enqueue(self, what: str):
        return queueing_callback(self.inbox, self.wake, what)

    def _on_alive_cb(self, role: str, ident: str, alive: bool) -> None:
        self.inbox.append(("alive", role, (ident, alive)))
        if role in ("world", "launcher") and not alive:
            self.wake.set()

    # main thread ----------------------------------------------------------------
    def _bad(self, key: str, reason: str) -> None:
        self.recorder.counters.decode_errors += 1
        log.warning("recorder: dropped message on %s: %s", key, reason)

    def _dispatch(self, what: str, key: str, payload: Any) -> None:
        rec = self.recorder
        if what == "alive":
            ident, alive = payload
            self._on_alive(key, ident, alive)
            return
        try:
            if what == "truth":
                t = codec.decode_truth(payload, dim=self.dim)
                rec.on_truth(t.step, t.x)
            elif what in ("msg", "final"):
                av = self.keys.av_of(key, what)
                if av not in self.scenario.av_ids:
                    return self._bad(key, "not the key of a scenario AV")
                m = codec.decode_av_message(payload, sender=av, dim=self.dim)
                if m.step >= 1 and not m.fresh:  # a fresh message has no estimate of step - 1
                    rec.on_estimate(av, m.step - 1, m.estimate)
            elif what == "progress":
                p = codec.decode_progress(payload)
                self.steps_total = p.steps
                self.done = self.done or p.done
            elif what == "ctl":
                c = codec.decode_control(payload)
                if c.command == "stop":
                    self.reason = self.reason or "ctl/stop"
                    self.stop.set()
                elif c.command == "event":
                    rec.on_event(dict(c.args))
                elif FaultKind.parse(c.command) is not None:
                    rec.on_fault(fault_from_control(c, self.scenario))
        except (codec.CodecError, ValueError) as exc:  # FaultRequestError too: nothing half-read is logged
            self._bad(key, str(exc))
        except Exception as exc:  # a message must never end the recording: count it, keep going
            log.exception("recorder: message on %s could not be handled", key)
            self._bad(key, f"{type(exc).__name__}: {exc}")

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        if role == "av" and ident in self.scenario.av_ids:
            if not self.done:  # AVs leaving after the run are not events
                self.recorder.on_alive(ident, alive)
        elif role == "world":
            if alive:
                self.world_seen = True
            elif self.world_seen:
                self.reason = self.reason or "the world's liveliness token went away"
                self.stop.set()
        elif role == "launcher" and ident == self.launcher and not alive:
            self.reason = self.reason or "the launcher's liveliness token went away"
            self.stop.set()

    def _drain(self) -> None:
        while self.inbox:
            self._dispatch(*self.inbox.popleft())

    def _certificate(self, session) -> dict:
        """The spectral radius the agents report (their design's certificate), if they answer quickly."""
        try:
            for reply in session.get(self.keys.all_status, timeout=1.0):
                try:
                    st = json.loads(reply.ok.payload.to_bytes())
                except Exception:
                    continue
                if isinstance(st, dict) and st.get("certificate") is not None:
                    return {"spectral_radius": st["certificate"], "source": f"status of AV {st.get('av')}"}
        except Exception as exc:
            log.debug("recorder: status query failed: %s", exc)
        return {}

    def run(self, session) -> int:
        from itsobs_mesh.runtime.session import Liveliness

        keys = self.keys
        self.recorder = Recorder(self.scenario, keys.run, self.out, settle_s=self.settle_s)
        subs = [
            session.declare_subscriber(keys.truth, self._enqueue("truth")),
            session.declare_subscriber(keys.all_msgs, self._enqueue("msg")),
            session.declare_subscriber(keys.all_finals, self._enqueue("final")),
            session.declare_subscriber(keys.all_ctl, self._enqueue("ctl")),
            session.declare_subscriber(keys.progress, self._enqueue("progress")),
        ]
        live = Liveliness(session, keys, self._on_alive_cb)
        token = session.liveliness().declare_token(keys.alive(*TOKEN))
        cert_asked = False
        done_at: float | None = None
        try:
            while not self.stop.is_set():
                self.wake.wait(0.05)
                self.wake.clear()
                self._drain()
                self.recorder.pump()
                if not cert_asked and live.present("av") >= set(self.scenario.av_ids):
                    cert_asked = True
                    cert = self._certificate(session)
                    if cert:
                        self.recorder.rec.log_scenario(scenario_to_dict(self.scenario), cert)
                if self.done:
                    done_at = done_at or time.monotonic()
                    finished = self.steps_total is not None and self.recorder.next_step > self.steps_total
                    if finished or time.monotonic() - done_at > self.end_wait_s:
                        self.reason = "the run is done"
                        break
        finally:
            token.undeclare()
            live.close()
            for s in subs:
                s.undeclare()
            self._drain()
            self.recorder.close()
        c = self.recorder.counters
        log.info(
            "recorder: %s; %d steps written (%d incomplete, %d skipped), %d late, %d far ahead, %d dropped, "
            "%d events -> %s",
            self.reason,
            c.steps_written,
            c.steps_incomplete,
            c.skipped,
            c.late,
            c.far,
            c.decode_errors,
            c.events,
            self.out,
        )
        return 0


def launcher_extra(out: str | Path, *, settle_s: float = 0.5):
    """The recorder as a launcher ``ExtraProcess``: ``run_scenario(..., extra=[launcher_extra("run.rrd")])``.

    The run starts only once the recorder's liveliness token is present (it then misses nothing).
    """
    from itsobs_mesh.runtime.launcher import ExtraProcess

    out = Path(out).resolve()
    if "{" in str(out) or "}" in str(out):
        raise ValueError(f"--record {out}: braces are not allowed in the path (the launcher formats its arguments)")
    return ExtraProcess(
        "recorder",
        (
            "{python}",
            "-m",
            "itsobs_mesh",
            "recorder",
            "--scenario",
            "{scenario}",
            "--run",
            "{run}",
            "--out",
            str(out),
            "--settle",
            str(settle_s),
            "--listen",
            "{listen}",
            "{connect...}",
        ),
        token=TOKEN,
        exit_timeout=60.0,  # the last steps' settle wait, then closing (footer) the file
        records=str(out),  # not critical: its failure never costs the run's result
    )


@dataclass(frozen=True)
class RecorderOptions:
    """What ``itsobs-mesh recorder`` (the launcher's recorder child) is asked to do; see :class:`RecorderProcess`."""

    scenario: str
    out: str
    endpoints: Endpoints = Endpoints()
    run: str | None = None  # default: the scenario's name
    settle: float = 0.5  # seconds to wait for a step's missing estimates before writing it without them
    launcher: str | None = None  # exit when this launcher's token goes


def run_recorder(options: RecorderOptions) -> int:
    """Record one run until it ends: 0; bad options or scenario: 2; no session: 1."""
    import zenoh

    from itsobs_mesh.runtime.process import install_signal_handlers, setup_logging
    from itsobs_mesh.runtime.session import SessionConfigError, open_session

    o = options
    setup_logging()
    zenoh.init_log_from_env_or("warn")
    try:
        scenario = load_scenario(o.scenario)
        if not o.settle > 0:
            raise ValueError(f"--settle {o.settle}: expected a positive number of seconds")
        if scenario.traffic.kind == "sumo":  # moving traffic: the world's snapshots (traffic_recorder_node.py)
            from itsobs_mesh.runtime.traffic_recorder_node import TrafficRecorderProcess

            proc = TrafficRecorderProcess(scenario, Keys(o.run or scenario.name), o.out, launcher=o.launcher)
        else:
            proc = RecorderProcess(
                scenario, Keys(o.run or scenario.name), o.out, settle_s=o.settle, launcher=o.launcher
            )
        conf = o.endpoints.config()
    except (ValueError, OSError) as exc:
        print(f"itsobs-mesh recorder: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers(proc.stop)
    try:
        session = open_session(conf)
    except SessionConfigError as exc:
        print(f"itsobs-mesh recorder: error: {exc}", file=sys.stderr)
        return 1
    try:
        return proc.run(session)
    finally:
        session.close()
