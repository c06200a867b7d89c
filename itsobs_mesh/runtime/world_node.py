"""The world process: HDV truth and sensor readings over Zenoh, the run's clock, and its scorekeeper.

``itsobs-mesh world --scenario FILE --run RUN [--mode lockstep|realtime]`` (the launcher's child;
:func:`run_world` is its entry point)

It steps the very same :class:`itsobs_mesh.sim.world.World` as ``simulate`` (all randomness of a run is
drawn here, seeded), and each step publishes every AV's reading on ``world/sensor/<id>`` (an AV
without sensors gets an empty one: it is also the step tick) and the truth on ``world/truth``
(the recorder's; AVs never subscribe to it).

Clock: *lockstep* — step k+1 is published once every AV whose liveliness token is present has
published its message of step k (an AV that vanishes is no longer waited for; a live one silent
for ``--stall-timeout`` is given up on, logged), and tick k+1 names the AVs it went on without at step k
(their neighbours stop waiting for them too).  *realtime* — step k is published at t0 + (k−1)·dt
of wall-clock time whatever the AVs do (a world that fell behind catches up with ticks ``--catch-up-gap``·dt
apart, not back to back); AVs wait for their neighbours until the next tick, or ``deadline_fraction``·dt
when that is less than a step.

Scorekeeping: it subscribes to ``av/*/msg`` and ``av/*/final`` (the estimates x̂_{j,k-1|k-1} ride
on the step-k messages), so it knows every AV's MSE — it is the only process that holds both truth
and estimates; the AVs never see truth.  It publishes :class:`codec.Progress` on
``world/progress`` (≤ 10 per second and at the end), answers ``world/status`` and writes the
result (JSON, and an ``.npz`` with the MSE, estimates and truth series) when the run is done.

It starts only after every scenario AV's liveliness token is present, every AV reports ``ready``
in its status (it has seen its neighbours), and — with ``--wait-start`` — the launcher said
``ctl/start``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.fault_schedule import WorldFaults
from itsobs_mesh.runtime.fault_view import is_fault_control
from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.runtime.process import OWNER_GRACE_S, host_steal_ms, install_signal_handlers, quiet_gc, setup_logging
from itsobs_mesh.runtime.session import Endpoints, KeyPublisher, Liveliness, SessionConfigError, open_session
from itsobs_mesh.scenario import Scenario, load_scenario
from itsobs_mesh.sim.metrics import mse as mse_of
from itsobs_mesh.sim.metrics import steady_state
from itsobs_mesh.sim.world import World

log = logging.getLogger("itsobs_mesh.world")

MODES = ("lockstep", "realtime")
PROGRESS_PERIOD_S = 0.1
MAX_OVERRUN_SPANS = 100  # the run's result names at most this many spans of late ticks
# realtime: the AVs' messages wait in Zenoh's queue for the clock's thread (``WorldProcess._drain``); this many
# (some 500 steps of 32 AVs) before Zenoh's receiving thread waits for room
MSG_QUEUE = 16384
# realtime: a span of late ticks counts as after host steal when the hypervisor took at least this much CPU time
# from the machine in the interval before its first tick (process.host_steal_ms).  Measured on this 2-vCPU VM, dense-32 at 20 Hz with the
# world first (docs/decisions/traffic-runtime.md): each of the world's oversleeps of 11–63 ms followed 50–100 ms
# of steal; 6 % of the other intervals had any.
HOST_STEAL_MS = 20.0
# realtime: a world behind its clock (descheduled, a host stall) sends its late ticks at least this many dt
# apart, counted from the end of the previous fan-out (see ``_steps``; the AVs wait for their neighbours until
# the next tick, ``AgentCore._realtime_wait``).  Measured with ``benchmarks/bench_runtime.py --only stalls``
# (highway-32, the world stopped 5 times): deadline misses per run with the late ticks back to back
# (``--catch-up-gap 0``) / 0.5 dt apart — 60 ms stops: 50, 75, 216 / 0, 0, 28; 150 ms stops: 1896, 1898 / 0, 37;
# since heard sets are cheap (docs/decisions/traffic-runtime.md), 60 ms stops: 0, 9 / 0, 0 (1, the clock slips: 0, 0).
CATCH_UP_GAP = 0.5
# realtime: clock threads, each pinned to a CPU of its own (as many as the process may use, at most this many);
# the first awake sends the due tick.  A timer fires on the CPU its thread slept on, and the hypervisor of a
# busy VM stopped one vCPU at a time, mostly for 100 ms (benchmarks/host_steal.py: 32 one-vCPU stalls against 5
# of both in 100 s): a thread on the other vCPU is then on time.  On a host that stole nothing, dense-32 at
# 20 Hz (bench_traffic.py --only realtime --clock-threads 1 --clock-threads 2): 0 late ticks either way, in
# 5 runs each (docs/decisions/traffic-runtime.md); the gain under steal is not measured side by side.
CLOCK_THREADS = 2


class WorldProcess:
    def __init__(
        self,
        scenario: Scenario,
        keys: Keys,
        mode: str = "lockstep",
        steps: int | None = None,
        seed: int | None = None,
        wait_start: bool = False,
        launcher: str | None = None,
        stall_timeout: float = 10.0,
        join_timeout: float = 120.0,
        deadline_fraction: float = 1.0,
        catch_up_gap: float = CATCH_UP_GAP,
        clock_threads: int = CLOCK_THREADS,
    ):
        if mode not in MODES:
            raise ValueError(f"--mode {mode!r}: expected one of {', '.join(MODES)}")
        if not 0 < deadline_fraction <= 1:
            raise ValueError(f"--deadline-fraction {deadline_fraction}: expected a number in (0, 1]")
        if not 0 <= catch_up_gap <= 1:
            raise ValueError(f"--catch-up-gap {catch_up_gap}: expected a number in [0, 1]")
        self.catch_up_gap = catch_up_gap
        if clock_threads < 1:
            raise ValueError(f"--clock-threads {clock_threads}: expected at least 1")
        self.clock_threads = clock_threads
        self.scenario = scenario
        self.keys = keys
        self.mode = mode
        self.steps = scenario.steps if steps is None else steps
        if self.steps < 1:
            raise ValueError(f"--steps {self.steps}: expected at least 1")
        self.seed = scenario.seed if seed is None else seed
        self.ids = scenario.av_ids
        self.idx = {a: i for i, a in enumerate(self.ids)}
        self.n = len(self.ids)
        self.wait_start = wait_start
        self.launcher = launcher
        self.stall_timeout = stall_timeout
        self.join_timeout = join_timeout
        self.deadline_ms = deadline_fraction * scenario.dt * 1000.0 if mode == "realtime" else 0.0
        self.stop = threading.Event()
        self.started = threading.Event()
        self.cond = threading.Condition()
        self.latest = {a: 0 for a in self.ids}  # highest step whose message each AV has published
        self.per_step_msgs = np.zeros(self.steps + 2, dtype=int)  # AV messages seen per step
        self._init_world()
        self.finals: set[str] = set()
        # a final is taken only once the last tick is going out, and only the first one of an AV: in the
        # plain layout anyone can put on av/<id>/final, so two different finals of one AV mean one is
        # forged, and neither is scored (the secured layout's ACL lets only AV <id> put there)
        self.finals_open = False
        self.final_conflicts: set[str] = set()
        self.decode_errors = 0
        self.k = 0
        self.overruns = 0
        self.overruns_after_steal = 0  # of them, late after the host took CPU from this machine (HOST_STEAL_MS)
        self.overrun_spans: list[list[int]] = []  # [first, last] step of each run of late ticks (bounded)
        self.clock_slip_s = 0.0  # realtime, catch_up_gap 1: how far the clock's schedule moved for its late ticks
        self.fanout_max_s = 0.0  # longest time from a tick's first to its last sensor put
        self.fanout_slow: list[int] = []  # realtime: steps whose fan-out took more than a quarter of dt
        self.stalls = 0
        self.t_start = self.t_end = None
        self.tick_times: list[float] = []  # when each tick's fan-out ended (monotonic)
        self.tick_cpu: list[float] = []  # this process's CPU time then (first and last tick only)
        self._msg_queue = None  # realtime: the Zenoh queue of the AVs' messages (run), taken by _drain
        self.done = False
        self.exit_reason = ""
        self.live: Liveliness | None = None
        self.faults = WorldFaults(scenario.faults, keys)  # the [[fault]] schedule and fault states
        self.appeared_step: dict[str, int] = {}  # the world's step when each AV's token last appeared
        self._awaited: set[str] | None = None  # lockstep: whom the barrier of step self.k waits for (under cond)
        self.session = None

    def _init_world(self) -> None:
        """The world it steps and the score's arrays (moving traffic has its own: ``traffic_world_node.py``)."""
        self.world = World(self.scenario, self.seed)
        self.dim = self.world.x.size
        self.est = np.full((self.steps + 1, self.n, self.dim), np.nan)
        self.est[0] = 0.0  # every AV starts from x̂_0 = 0, as in simulate
        self.truth = np.zeros((self.steps + 1, self.dim))
        self.truth[0] = self.world.x

    # ----------------------------------------------------------------- callbacks
    def _decode(self, payload: bytes, av: str):
        """AV ``av``'s message (CodecError if it is not one)."""
        return codec.decode_av_message(payload, sender=av, dim=self.dim, measurement=False)

    def _admit(self, key: str, leaf: str, payload: bytes):
        """(AV, message) when ``key`` is a scenario AV's and its message decodes and names a step in range for
        ``leaf``; else None, the message dropped and counted (``_bad``)."""
        av = self.keys.av_of(key, leaf)
        if av not in self.idx:
            self._bad(key, "not the key of a scenario AV")
            return None
        try:
            m = self._decode(payload, av)
        except codec.CodecError as exc:
            self._bad(key, str(exc))
            return None
        s = m.step
        if not 1 <= s <= self.steps + 1 or (leaf == "final") != (s == self.steps + 1):
            self._bad(key, f"step {s} out of range for a {leaf} message of a {self.steps}-step run")
            return None
        return av, m

    def _count_in(self, av: str, s: int) -> None:
        """AV ``av``'s message of step ``s`` is in: the lockstep barrier's bookkeeping (call under cond)."""
        self.per_step_msgs[s] += 1
        self.latest[av] = max(self.latest[av], s)
        awaited = self._awaited
        if s == self.k and awaited is not None and av in awaited:
            awaited.discard(av)
            if not awaited:
                self.cond.notify_all()  # the last one the barrier waits for

    def _record(self, key: str, leaf: str, payload: bytes) -> None:
        got = self._admit(key, leaf, payload)
        if got is None:
            return
        av, m = got
        if leaf == "final":
            self._record_final(key, av, m)
            return
        s = m.step
        with self.cond:
            if not (m.fresh or self.faults.fresh_step(av, s)):  # a restarting AV's first message carries
                self.est[s - 1, self.idx[av]] = m.estimate  # the estimate of step s, not s-1
            self._count_in(av, s)

    def _record_final(self, key: str, av: str, m: codec.AvMessage) -> None:
        """AV ``av``'s final ``m`` is scored if it comes after the last tick went out and is its first
        (a different second one withdraws both: which of the two is forged cannot be told)."""
        i = self.idx[av]
        with self.cond:
            if not self.finals_open:
                reason = "a final before the run's last tick"
            elif av not in self.finals:
                self.est[self.steps, i] = m.estimate
                self.finals.add(av)
                self.cond.notify_all()
                return
            elif av not in self.final_conflicts and np.array_equal(self.est[self.steps, i], m.estimate):
                return  # the same final again
            else:
                self.final_conflicts.add(av)
                self.est[self.steps, i] = np.nan
                reason = f"a second, different final of AV {av}: neither is scored"
        self._bad(key, reason)

    def _drain(self) -> None:
        """Realtime: every AV message queued since the last call, taken as the callback takes it (a no-op in
        lockstep, where the callback does)."""
        q = self._msg_queue
        if q is None:
            return
        while (sample := q.try_recv()) is not None:
            self._on_msg(sample)

    def _bad(self, key: str, reason: str) -> None:
        with self.cond:
            self.decode_errors += 1
        log.warning("world: dropped message on %s: %s", key, reason)

    def _on_msg(self, sample) -> None:
        self._record(str(sample.key_expr), "msg", sample.payload.to_bytes())

    def _on_final(self, sample) -> None:
        self._record(str(sample.key_expr), "final", sample.payload.to_bytes())

    def _on_ctl(self, sample) -> None:
        try:
            c = codec.decode_control(sample.payload.to_bytes())
        except codec.CodecError as exc:
            self._bad(str(sample.key_expr), str(exc))
            return
        if is_fault_control(c):
            self.faults.update(c)  # the barrier must not wait for a paused or dead AV
        if c.command == "start":
            self.started.set()
        elif c.command == "stop":
            self.exit_reason = "stopped by ctl/stop"
            self.stop.set()
        with self.cond:
            self.cond.notify_all()

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        if alive and role == "av":
            with self.cond:
                self.appeared_step[ident] = self.k
        if not alive and role == "launcher" and ident == self.launcher:
            t = threading.Timer(OWNER_GRACE_S, self._launcher_check, args=(ident,))
            t.daemon = True
            t.start()
        with self.cond:
            self.cond.notify_all()

    def _launcher_check(self, ident: str) -> None:
        if self.live is not None and not self.live.is_alive("launcher", ident) and not self.stop.is_set():
            self.exit_reason = f"the launcher's liveliness token went away (for {OWNER_GRACE_S:g} s)"
            self.stop.set()
            with self.cond:
                self.cond.notify_all()

    def _on_status(self, query) -> None:
        try:
            query.reply(self.keys.world_status, json.dumps(self.status()).encode())
        except Exception as exc:
            log.debug("world: status reply failed: %s", exc)

    # ----------------------------------------------------------------- reports
    def live_avs(self) -> tuple[str, ...]:
        present = self.live.present("av") if self.live else set()
        return tuple(a for a in self.ids if a in present)

    def mse_series(self) -> np.ndarray:
        """metrics.mse of every (step, AV); NaN where an estimate never arrived."""
        out = np.full(self.est.shape[:2], np.nan)
        for k in range(self.est.shape[0]):
            for a in range(self.n):
                if np.isfinite(self.est[k, a, 0]):
                    out[k, a] = mse_of(self.est[k, a], self.truth[k])
        return out

    def worst_mse(self) -> float:
        with self.cond:
            s = min(self.k, max(self.latest.values()) - 1) if not self.done else self.steps
            row = self.est[max(s, 0)]
            t = self.truth[max(s, 0)]
        vals = [mse_of(e, t) for e in row if np.all(np.isfinite(e))]
        return max(vals) if vals else float("nan")

    def progress(self) -> codec.Progress:
        return codec.Progress(self.k, self.steps, self.live_avs(), self.worst_mse(), self.done)

    def status(self) -> dict:
        p = self.progress()
        return {
            "role": "world",
            "run": self.keys.run,
            "pid": os.getpid(),
            "mode": self.mode,
            "step": p.step,
            "steps": p.steps,
            "live": list(p.live),
            "worst_mse": p.worst_mse,
            "done": p.done,
            "decode_errors": self.decode_errors,
            "started": self.started.is_set(),
        }

    def result(self) -> dict:
        mse = self.mse_series()
        per_av = {}
        for a, av in enumerate(self.ids):
            col = mse[1:, a]
            finite = col[np.isfinite(col)]
            per_av[av] = {
                "mse_steady": steady_state(col),
                "mse_final": float(col[-1]) if np.isfinite(col[-1]) else (float(finite[-1]) if finite.size else None),
                "steps_with_estimate": int(finite.size),
            }
        counts = self.per_step_msgs[1 : self.k + 1]
        wall = (self.t_end or time.monotonic()) - (self.t_start or time.monotonic())
        return {
            "scenario": self.scenario.name,
            "run_id": self.keys.run,
            "mode": self.mode,
            "steps": self.k,
            "steps_requested": self.steps,
            "seed": self.seed,
            "dt": self.scenario.dt,
            "completed": self.done,
            "wall_s": wall,
            "steps_per_s": self.k / wall if wall > 0 else None,
            # the clock alone: from the first tick to the last (wall_s also holds the start and the finals)
            "ticks_per_s": (len(self.tick_times) - 1) / (self.tick_times[-1] - self.tick_times[0])
            if len(self.tick_times) > 1 and self.tick_times[-1] > self.tick_times[0]
            else None,
            # the world's CPU (every thread) from the first tick to the last: not what it does before or after
            "cpu_s_ticks": self.tick_cpu[-1] - self.tick_cpu[0] if self.tick_cpu else None,
            "per_av": per_av,
            "messages_per_step": float(counts.mean()) if counts.size else 0.0,
            "messages_per_step_min": int(counts.min()) if counts.size else 0,
            "world_decode_errors": self.decode_errors,
            "final_conflicts": sorted(self.final_conflicts),
            "world_overruns": self.overruns,
            "world_overruns_after_steal": self.overruns_after_steal,
            "world_overrun_spans": self.overrun_spans,
            "world_clock_slip_s": self.clock_slip_s,
            "world_fanout_max_ms": 1000.0 * self.fanout_max_s,
            "world_fanout_slow_steps": list(self.fanout_slow),
            "world_stalls": self.stalls,
            "exit_reason": self.exit_reason,
        }

    # ----------------------------------------------------------------- the run
    def run(self, session) -> int:
        keys = self.keys
        self.session = session
        # the AVs' messages: in lockstep a callback with the default Python thread of its own (unlike the agents'
        # data, see session.on_network_thread), which wakes the barrier when the last one it waits for arrives; on
        # the world's receiving thread their decoding would share the GIL with the tick fan-out (measured either
        # way, highway-32 realtime, 1200 steps: 0, 17, 27 misses with it, 0, 0, 459, 1, 207 without).  In realtime
        # they queue in Zenoh and the clock's thread takes them after each fan-out (_drain): no thread of the
        # world's competes with its clock for the GIL (docs/decisions/traffic-runtime.md)
        realtime = self.mode == "realtime"
        handler = zenoh.handlers.FifoChannel(MSG_QUEUE) if realtime else self._on_msg
        subs = [
            session.declare_subscriber(keys.all_msgs, handler),
            session.declare_subscriber(keys.all_finals, self._on_final),
            session.declare_subscriber(keys.all_ctl, self._on_ctl),
        ]
        self._msg_queue = subs[0] if realtime else None
        sensor_pubs = {a: KeyPublisher(session, keys.sensor(a)) for a in self.ids}  # (not declared: see there)
        truth_pub = KeyPublisher(session, keys.truth)
        progress_pub = KeyPublisher(session, keys.progress)
        queryable = session.declare_queryable(keys.world_status, self._on_status)
        self.live = Liveliness(session, keys, self._on_alive)
        token = session.liveliness().declare_token(keys.alive("world", "world"))
        reporter = threading.Thread(target=self._report, args=(progress_pub,), daemon=True)
        try:
            if not self._wait_ready(session):
                return 3 if "join-timeout" in self.exit_reason else 0
            reporter.start()
            self._steps(sensor_pubs, truth_pub)
            self._collect_finals()
            self.t_end = time.monotonic()
            self.done = self.k == self.steps
            progress_pub.put(codec.encode_progress(self.progress()))
            if self.launcher is not None:
                # stay (and keep answering status) until the launcher says stop or goes away, so the
                # agents, which leave when the world's token disappears, can still be queried
                self.stop.wait()
            return 0
        finally:
            self.stop.set()
            if reporter.is_alive():
                reporter.join(1.0)
            token.undeclare()
            self.live.close()
            queryable.undeclare()
            for p in (*sensor_pubs.values(), truth_pub, progress_pub):
                p.undeclare()
            for s in subs:
                s.undeclare()

    def close(self) -> None:
        """Release what the world holds (SUMO, on a moving-traffic run)."""

    def _report(self, pub) -> None:
        while not self.stop.wait(PROGRESS_PERIOD_S):
            try:
                pub.put(codec.encode_progress(self.progress()))
            except Exception as exc:  # session closing under us
                log.debug("world: progress put failed: %s", exc)
                return

    def _wait_ready(self, session) -> bool:
        deadline = time.monotonic() + self.join_timeout
        wanted = {("av", a) for a in self.ids}
        if self.wait_start:
            while not self.started.wait(0.05):
                if self.stop.is_set():
                    return False
                if time.monotonic() > deadline:
                    self.exit_reason = f"no ctl/start within --join-timeout {self.join_timeout:g} s"
                    return False
        missing = self.live.wait_for(wanted, max(0.0, deadline - time.monotonic()), self.stop)
        if missing:
            if not self.stop.is_set():
                self.exit_reason = (
                    f"AVs {', '.join(sorted(i for _, i in missing))} did not appear within "
                    f"--join-timeout {self.join_timeout:g} s"
                )
            return False
        pending = set(self.ids)
        while pending and not self.stop.is_set():
            if time.monotonic() > deadline:
                self.exit_reason = (
                    f"AVs {', '.join(sorted(pending))} not ready within --join-timeout {self.join_timeout:g} s"
                )
                return False
            for reply in session.get(self.keys.all_status, timeout=1.0):
                try:
                    st = json.loads(reply.ok.payload.to_bytes())
                except Exception:
                    continue
                if st.get("ready") and st.get("av") in pending:
                    pending.discard(st["av"])
            if pending:
                time.sleep(0.02)
        return not self.stop.is_set()

    def _prepare_step(self):
        """Draw the next step and encode its payloads (done while the AVs work on the current one)."""
        k, x, readings = self.world.step()
        truth = codec.encode_truth(codec.Truth(k, x))
        # the tick time is stamped at publication; it only feeds latency statistics, so the
        # readings carry the preparation time plus at most one step
        now = time.time()
        seq = self.faults.timeline.seq
        # whom this tick will name: a guess now (those the current tick names — a dead or paused AV stays
        # skipped, and its tick need not be encoded again at every step), checked when it is published
        skipped = self._skipped(k - 1)
        return k, x, truth, readings, now, seq, skipped, self._encode_sensors(k, readings, now, seq, skipped)

    def _encode_sensors(
        self, k: int, readings: dict, now: float, seq: int, skipped: tuple[str, ...] = ()
    ) -> dict[str, bytes]:
        return {
            a: codec.encode_sensor(
                codec.SensorReading(k, a, self.steps, readings.get(a), now, self.deadline_ms, seq, skipped)
            )
            for a in self.ids
        }

    def _skipped(self, k: int) -> tuple[str, ...]:
        """Lockstep: the AVs whose message of step k−1 the world goes on without.  The tick of step k names
        them, so that their neighbours stop waiting for it too: an AV decides by liveliness whom to wait
        for, and a neighbour whose token reappeared just before its tick k−1 (a resumed or reconnected AV)
        may not have got that tick, which the world published before it reappeared — measured: 1 run in 3
        of fig1 with AV b paused for 6 s stalled 10 s so, b's neighbours waiting for b's message of that step."""
        if self.mode != "lockstep" or k <= 1:
            return ()
        # the gone and the silent too: an AV's view of who is present, or of a fault's step, can differ
        # from the world's
        with self.cond:
            return tuple(a for a in self.ids if self.latest[a] < k - 1)

    def _publish(self, prepared, sensor_pubs, truth_pub) -> None:
        k, x, truth, readings, now, seq, guess, sensors = prepared
        skipped = self._skipped(k)
        if self.faults.timeline.seq != seq or skipped != guess:  # re-encoded, rarely: a fault announced
            # since (the ticks name it, agents wait for it), or others skipped than guessed
            sensors = self._encode_sensors(k, readings, now, self.faults.timeline.seq, skipped)
        self.truth[k] = x
        if k == self.steps:
            with self.cond:
                self.finals_open = True  # before the fan-out: an AV's final can only follow its last tick
        truth_pub.put(truth)
        t0 = time.monotonic()
        for a, pub in sensor_pubs.items():
            pub.put(sensors[a])
        took = time.monotonic() - t0  # an AV ticked late waits for nobody, but its neighbours wait for it
        self.fanout_max_s = max(self.fanout_max_s, took)
        if self.mode == "realtime" and took > 0.25 * self.scenario.dt and len(self.fanout_slow) < 1000:
            self.fanout_slow.append(k)
        with self.cond:
            self.k = k

    def _steps(self, sensor_pubs, truth_pub) -> None:
        self.t_start = time.monotonic()
        self._last_tick = -math.inf
        self._steal = host_steal_ms() if self.mode == "realtime" else None
        self._span_stolen = False  # whether the current span of late ticks began after host steal
        self._next_k = 1
        self._nxt = self._prepare_step()
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if self.mode != "realtime" or self.clock_threads < 2 or len(cpus) < 2:
            for k in range(1, self.steps + 1):
                if self.stop.is_set() or not self._await_due(k):
                    return
                self._tick(k, sensor_pubs, truth_pub)
                if self.mode == "lockstep":
                    self._barrier(k)
            return
        # realtime on a host of several CPUs: a clock thread on each of clock_threads CPUs, each sleeping until
        # the next tick is due, and the first awake sends it (and prepares the one after).  A timer fires on the
        # CPU its thread slept on, and a virtual machine's host stops one vCPU for 100 ms at times: a thread on
        # the other is then on time (docs/decisions/traffic-runtime.md)
        lock = threading.Lock()
        failed: list[BaseException] = []

        def clock(cpu: int) -> None:
            try:
                os.sched_setaffinity(0, {cpu})  # this thread only
            except OSError as exc:
                log.debug("world: clock thread not pinned to CPU %d: %s", cpu, exc)
            while not self.stop.is_set():
                k = self._next_k
                if k > self.steps or not self._await_due(k):
                    return
                with lock:
                    if self._next_k != k:  # another clock thread sent it
                        continue
                    try:
                        self._tick(k, sensor_pubs, truth_pub)
                    except BaseException as exc:
                        failed.append(exc)
                        self.stop.set()
                        return
                    self._next_k = k + 1

        threads = [
            threading.Thread(target=clock, args=(cpu,), name=f"clock-{cpu}", daemon=True)
            for cpu in cpus[: self.clock_threads]
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if failed:
            raise failed[0]

    def _await_due(self, k: int) -> bool:
        """Realtime: sleep until tick k is due; False if the run was stopped meanwhile."""
        if self.mode != "realtime":
            return True
        dt = self.scenario.dt
        nominal = self.t_start + self.clock_slip_s + (k - 1) * dt
        # a late world catches up, but no faster than a tick every catch_up_gap·dt: the AVs end a step's wait for
        # their neighbours at the next tick, so ticks sent back to back would make every AV miss every neighbour.
        # At 1 it never catches up: its schedule slips by the lateness of a late tick, the next one due dt after it
        due = nominal if self.catch_up_gap >= 1.0 else max(nominal, self._last_tick + self.catch_up_gap * dt)
        wait = due - time.monotonic()
        return not (wait > 0 and self.stop.wait(wait))

    def _tick(self, k: int, sensor_pubs, truth_pub) -> None:
        """Send tick k (prepared by the tick before), take the AVs' messages that came, prepare tick k+1;
        realtime: count the tick late if it is more than dt/2 behind its schedule."""
        if self.mode == "realtime":
            dt = self.scenario.dt
            now_steal = host_steal_ms() if self._steal is not None else None
            late = time.monotonic() - (self.t_start + self.clock_slip_s + (k - 1) * dt)
            if late > 0.5 * dt:
                self.overruns += 1
                if self.catch_up_gap >= 1.0:
                    self.clock_slip_s += late
                spans = self.overrun_spans
                if not (spans and spans[-1][1] == k - 1):  # a span starts: steal in the interval just before?
                    self._span_stolen = now_steal is not None and now_steal - self._steal >= HOST_STEAL_MS
                # the ticks that catch up after the first late one are late too: theirs is the span's cause
                self.overruns_after_steal += self._span_stolen
                if spans and spans[-1][1] == k - 1:
                    spans[-1][1] = k
                elif len(spans) < MAX_OVERRUN_SPANS:
                    spans.append([k, k])
            else:
                self._steal = now_steal
        if k in self.faults.schedule:  # executed by the launcher, announced before the tick
            self.faults.apply_due(self.session, k)
        self._publish(self._nxt, sensor_pubs, truth_pub)
        self._last_tick = time.monotonic()  # the fan-out's end: its last AV, too, gets CATCH_UP_GAP·dt
        self._drain()
        self.tick_times.append(self._last_tick)
        cpu = time.process_time()
        if len(self.tick_cpu) < 2:
            self.tick_cpu.append(cpu)
        else:
            self.tick_cpu[1] = cpu
        if k < self.steps:
            self._nxt = self._prepare_step()

    def _barrier(self, k: int) -> None:
        """Lockstep: wait until every live AV has published its message of step k."""
        deadline = time.monotonic() + self.stall_timeout
        with self.cond:
            while not self.stop.is_set():
                waiting = self._waiting(k)
                if not waiting:
                    self._awaited = None
                    return
                self._awaited = set(waiting)  # a message only wakes us when it is the last of these
                left = deadline - time.monotonic()
                if left <= 0:
                    self.stalls += 1
                    log.warning(
                        "world: step %d: gave up waiting for %s after %.1f s", k, ", ".join(waiting), self.stall_timeout
                    )
                    self._awaited = None
                    return
                self.cond.wait(min(left, 0.2))

    def _waiting(self, k: int) -> list[str]:
        """AVs whose message of step k the lockstep barrier waits for: token present, not paused or
        dead by the fault state, present before tick k was published, not heard yet (call under cond)."""
        present = self.live.present("av")
        return [
            a
            for a in self.ids
            if a in present
            and self.latest[a] < k
            and not self.faults.silent(a, k)
            and self.appeared_step.get(a, -1) < k
        ]

    def _collect_finals(self, timeout: float = 5.0) -> None:
        """After the last step, wait (bounded) for every live AV's final posterior."""
        if self.mode == "realtime":
            self.stop.wait(self.scenario.dt)  # the last step's deadline
            self._drain()
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                present = self.live.present("av")
                missing = [a for a in self.ids if a in present and a not in self.finals]
                left = deadline - time.monotonic()
                if not missing or left <= 0 or self.exit_reason:
                    break
                self.cond.wait(min(left, 0.1))
        self._drain()  # the last steps' messages that came while it waited


def write_result(wp: WorldProcess, path: str | Path) -> None:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(wp.result(), indent=1, allow_nan=True))
    os.replace(tmp, path)
    npz = path.with_suffix(".npz")
    np.savez(npz, mse=wp.mse_series(), estimates=wp.est, truth=wp.truth, av_ids=np.array(wp.ids))


def world_process(scenario: Scenario, keys: Keys, *args) -> WorldProcess:
    """The world process of ``scenario``: a moving-traffic one (``traffic_world_node.py``) or the model's."""
    if scenario.traffic.kind == "sumo":
        from itsobs_mesh.runtime.traffic_world_node import TrafficWorldProcess

        return TrafficWorldProcess(scenario, keys, *args)
    return WorldProcess(scenario, keys, *args)


@dataclass(frozen=True)
class WorldOptions:
    """What ``itsobs-mesh world`` (the launcher's world child) is asked to do; see :class:`WorldProcess`."""

    scenario: str
    endpoints: Endpoints = Endpoints()
    run: str | None = None  # default: the scenario's name
    mode: str = "lockstep"
    steps: int | None = None
    seed: int | None = None
    result: str | None = None  # write the result JSON here (and its .npz beside it)
    wait_start: bool = False  # start only on ctl/start
    launcher: str | None = None  # exit when this launcher's token goes
    stall_timeout: float = 10.0
    join_timeout: float = 120.0
    deadline_fraction: float = 1.0
    catch_up_gap: float = CATCH_UP_GAP
    clock_threads: int = CLOCK_THREADS


def run_world(options: WorldOptions) -> int:
    """Run the world process until the run is done: 0; bad options or scenario: 2; no session: 1."""
    import zenoh

    o = options
    setup_logging()
    zenoh.init_log_from_env_or("warn")
    try:
        scenario = load_scenario(o.scenario)
        wp = world_process(
            scenario,
            Keys(o.run or scenario.name),
            o.mode,
            o.steps,
            o.seed,
            o.wait_start,
            o.launcher,
            o.stall_timeout,
            o.join_timeout,
            o.deadline_fraction,
            o.catch_up_gap,
            o.clock_threads,
        )
        conf = o.endpoints.config()
    except (ValueError, OSError) as exc:
        print(f"itsobs-mesh world: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers(wp.stop)
    try:
        session = open_session(conf)
    except SessionConfigError as exc:
        print(f"itsobs-mesh world: error: {exc}", file=sys.stderr)
        return 1
    quiet_gc()
    try:
        rc = wp.run(session)
    finally:
        session.close()
    wp.close()
    if o.result:
        write_result(wp, o.result)
    if wp.exit_reason and not wp.done:
        print(f"itsobs-mesh world: {wp.exit_reason} (at step {wp.k})", file=sys.stderr)
    return rc
