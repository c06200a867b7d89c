"""An agent's protocol as a state machine: events in, actions out (sans-I/O: no Zenoh, no threads, no clock).

The Zenoh node (``node.py``) turns samples into events and actions into puts; tests drive the machine
directly.  Every event and :meth:`AgentCore.poll` take ``now``, a monotonic time in seconds.

Events: :meth:`~AgentCore.on_tick` (the world's reading of a step, the step's tick),
:meth:`~AgentCore.on_message` (an in-neighbour's message), :meth:`~AgentCore.on_alive` (a liveliness
token came or went), :meth:`~AgentCore.on_control` (``ctl/``), :meth:`~AgentCore.stop` (a signal).
:meth:`~AgentCore.poll` advances the machine as far as it can at ``now`` and returns the actions —
:class:`Publish` (this AV's message of a step), :class:`PublishFinal`, :class:`Log` — and
:meth:`~AgentCore.next_deadline` says when to poll again if no event comes first.

The protocol (docs/design.md §1, §5), per step k:

1. *Tick*: wait for the tick of step k (``Phase.TICK``).  In lockstep a newer tick means the world went
   on without this AV (paused, cut off, joining): it skips to the newest one, keeping its estimate —
   or, if it joins a running run or was cut off for more than ``REJOIN_GAP`` ticks, restarting from
   its neighbours' estimates (*fresh*).  In realtime it skips only a missing tick.
2. *Fault*: a tick that names a fault (``fault_seq``) not received yet waits for it, at most
   ``FAULT_WAIT_S`` (``Phase.FAULT``), so the step applies the world's fault state.
3. *Neighbours*: publish this AV's message of step k (x̂_{k-1|k-1}, y_k; a fresh AV publishes after
   the step, marked), then wait for the in-neighbours' messages of step k (``Phase.NEIGHBOURS``):
   every in-neighbour whose token is present, not silent by the fault state, present when the tick
   came, and not named by the next tick as one the world went on without.  Lockstep: until all are
   heard, ``stall_timeout`` passed (a stall), or a tick two steps on shows the world went on without
   this AV.  Realtime: until all are heard or the next tick comes, or the world's shorter deadline.
4. *Step*: what was heard and delivered by the fault state → ``estimation/step.py`` → x̂_{k|k}; after
   the run's last step, the final posterior.

Leaving: ``ctl/stop``, a signal, the launcher's token gone ``OWNER_GRACE_S``, the world's gone
``world_timeout`` mid-run (``OWNER_GRACE_S`` after the last step), no tick within ``join_timeout``.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import asdict, dataclass, field, replace
from typing import Protocol

import numpy as np

from itsobs_mesh.estimation.fallback import DEFAULT_RULE
from itsobs_mesh.estimation.liars import NOMINAL, step_topology
from itsobs_mesh.estimation.observer import Measurement
from itsobs_mesh.estimation.step import AvStep
from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.agent.inbox import Inbox
from itsobs_mesh.runtime.agent.setup import WORLD_TIMEOUT_S, AgentSetup, nominal_prefix
from itsobs_mesh.runtime.fault_view import ArcFaults, is_fault_control
from itsobs_mesh.runtime.keys import Keys, check_id
from itsobs_mesh.runtime.process import OWNER_GRACE_S

FAULT_WAIT_S = 5.0  # how long a tick may wait for the fault the world announced before it
REJOIN_GAP = 20  # cut off from the world for more ticks than this, the AV restarts from its neighbours' estimates
NOMINAL_FAULTS = ArcFaults()  # the state of a step no fault touches
GATE_LOG_COUNTS = (1, 10, 100, 1000)  # a flagged neighbour is logged at these counts


class FaultView(Protocol):
    """What the agent asks of its fault timeline (``runtime/fault_view.FaultTimeline``)."""

    seq: int

    def update(self, command: codec.Control) -> bool: ...

    def state_at(self, step: int): ...  # has .silent, .delivered(arc, step, seed, deadline_ms), .delay_of(arc)


# --------------------------------------------------------------------------- actions


@dataclass(frozen=True)
class Publish:
    """Put this AV's message of a step on its ``av/<me>/msg`` key."""

    message: codec.AvMessage | codec.BeliefMessage  # a BeliefMessage on a moving-traffic run
    to: tuple[str, ...] = ()  # moving traffic: also put to these AVs in range (``av/<me>/to/<j>``)


@dataclass(frozen=True)
class PublishFinal:
    """Put this AV's final posterior on ``av/<me>/final`` (reliably)."""

    message: codec.AvMessage | codec.BeliefMessage  # a BeliefMessage on a moving-traffic run


@dataclass(frozen=True)
class Log:
    level: int
    text: str


Action = Publish | PublishFinal | Log


# --------------------------------------------------------------------------- state


class Phase(enum.Enum):
    TICK = "waiting for the tick"
    FAULT = "waiting for the announced fault"
    NEIGHBOURS = "waiting for the neighbours"


@dataclass(frozen=True)
class CoreConfig:
    """The agent's timing policy and role (see :class:`itsobs_mesh.runtime.agent.setup.AgentOptions`)."""

    stall_timeout: float = 10.0
    world_timeout: float = WORLD_TIMEOUT_S
    join_timeout: float = 120.0
    launcher: str | None = None
    rejoin: bool = False
    tamper: tuple[int, float] | None = None


@dataclass
class Counters:
    """What an agent counts (its status reply carries them)."""

    decode_errors: int = 0
    deadline_misses: int = 0
    late: int = 0  # realtime: messages that arrived after their step was finished
    skipped_gone: int = 0  # neighbour messages not waited for because the neighbour's token was gone
    stalls: int = 0  # lockstep: live neighbours given up on after the stall timeout
    received: int = 0  # valid neighbour messages of the steps it took (deliveries to this AV)
    published: int = 0
    not_delivered: int = 0  # heard but dropped by the fault state (link down, loss, delay)
    fresh_heard: int = 0  # fresh messages of restarting neighbours: no estimate of the step before, not used
    far_steps: int = 0  # messages held for a step far ahead that the next tick showed implausible (also errors)
    wait_sensor_s: float = 0.0  # time spent waiting for the world's tick
    wait_nbrs_s: float = 0.0  # time spent waiting for neighbours' messages
    work_s: float = 0.0  # time spent publishing and computing (measured by the node)
    rejoins: int = 0  # times the AV was cut off for > REJOIN_GAP ticks and restarted from its neighbours
    fault_lag: int = 0  # ticks that named a fault which had not arrived within FAULT_WAIT_S
    unused: int = 0  # moving traffic: messages of a finished step that its tick did not name (out of range)
    predicted_only: int = 0  # moving traffic, realtime: steps on the road skipped behind the clock (predicted)
    miss_first: int | None = None  # the first and last step with a deadline miss
    miss_last: int | None = None

    def note_misses(self, first: int, last: int) -> None:
        """Steps first..last had deadline misses."""
        if self.miss_first is None:
            self.miss_first = first
        self.miss_last = last


@dataclass
class Presence:
    """The run's liveliness tokens as this AV has seen them, and the owners whose return it waits for."""

    ids: dict[str, set[str]] = field(default_factory=dict)  # role -> ids whose token is present
    appeared: dict[str, float] = field(default_factory=dict)  # when each AV's token last appeared
    checks: list[tuple[float, str, str, float]] = field(default_factory=list)  # (due, role, id, waited)

    def update(self, role: str, ident: str, alive: bool, now: float) -> None:
        ids = self.ids.setdefault(role, set())
        if alive:
            ids.add(ident)
            if role == "av":
                self.appeared[ident] = now
        else:
            ids.discard(ident)

    def has(self, role: str, ident: str) -> bool:
        return ident in self.ids.get(role, ())

    def avs(self) -> set[str]:
        return self.ids.get("av", set())

    def expect_back(self, role: str, ident: str, wait: float, now: float) -> None:
        """Check at ``now + wait`` whether this token came back."""
        self.checks.append((now + wait, role, ident, wait))

    def still_gone(self, now: float) -> list[tuple[str, float]]:
        """(role, how long waited) of the tokens due for a check by ``now`` that did not come back."""
        due = [t for t in self.checks if t[0] <= now]
        if not due:
            return []
        self.checks = [t for t in self.checks if t[0] > now]
        return [(role, waited) for _, role, ident, waited in due if not self.has(role, ident)]

    def next_check(self) -> float | None:
        return min((t[0] for t in self.checks), default=None)


@dataclass(slots=True)
class _Step:
    """The step in progress: its tick and the wait's bookkeeping."""

    reading: codec.SensorReading
    t_tick: float
    fresh: bool
    deadline: float = 0.0
    fault_deadline: float = 0.0
    t_wait: float = 0.0
    overtaken: int = 0  # lockstep: the later tick that ended the wait (the world went on without us)
    got: dict[str, codec.AvMessage] = field(default_factory=dict)
    unheard: tuple[str, ...] = ()
    next_usable: float | None = None


@dataclass(slots=True)
class _Heard:
    """A step's messages sorted: what enters the AV's step, and the tallies of what does not."""

    estimates: dict[int, np.ndarray] = field(default_factory=dict)
    readings: dict[int, Measurement] = field(default_factory=dict)
    heard: list[str] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    gone: int = 0
    fresh: int = 0
    undelivered: int = 0
    cuts: dict[int, tuple] = field(default_factory=dict)  # the isolations the used messages declare (liars.py)


class AgentCore:
    """One AV's protocol state machine (see the module docstring).

    Parameters
    ----------
    setup : AgentSetup
        The scenario's part: AV ids, observer parameters, sensors.
    me : str
        This AV's id.
    keys : Keys
        The run's key space (which key is whose).
    timeline : FaultView
        The fault states by step (fed by ``ctl/fault``/``ctl/fault-state`` through :meth:`on_control`).
    config : CoreConfig
        Timeouts and role.
    now : float
        The monotonic time the agent starts (the join timeout counts from it).
    """

    def __init__(
        self, setup: AgentSetup, me: str, keys: Keys, timeline: FaultView, config: CoreConfig, now: float
    ) -> None:
        self.setup, self.keys, self.timeline, self.config = setup, keys, timeline, config
        self.me = check_id(me)
        if me not in setup.av_ids:
            raise ValueError(f"--id {me!r}: not an AV of scenario {setup.name!r} (AVs: {', '.join(setup.av_ids)})")
        self.ids = setup.av_ids
        self.i = self.ids.index(me)
        self._index = {a: j for j, a in enumerate(self.ids)}
        self.deadline_ms_nominal = setup.dt * 1000.0
        self._init_observer(setup)
        self._sender_of = {self.inbound_key(j): j for j in self.in_nbrs}
        self.counters = Counters()
        self.isolations: list[tuple[int, str]] = []  # (step, neighbour this AV isolated from then on)
        self.suspicions: list[tuple[int, str]] = []  # (step, neighbour past the threshold, not isolable)
        # protocol state
        self.k = 0  # last completed step
        self.phase = Phase.TICK
        self.mode = "waiting"
        self.steps_total: int | None = None
        self.started = False
        self.done = False
        self.fresh = False  # no estimate of its own until it heard a neighbour (joined a running run, restart)
        self.lost_world = False  # the world's token went away mid-run (until the next tick arrives)
        self.stopped = False
        self.exit_reason = ""
        self.heard_last: tuple[str, ...] = ()
        self.missed_last: tuple[str, ...] = ()
        self.absent_last: tuple[str, ...] = ()
        self._step: _Step | None = None
        self._fault_given_up = -1  # the newest announced fault seq we stopped waiting for
        self.presence = Presence()
        self._join_deadline = now + config.join_timeout
        self._idle_since = now
        self._logs: list[Log] = []  # logged by events, returned by the next poll

    def _init_observer(self, setup: AgentSetup) -> None:
        """The observer's part: parameters, neighbours, the step, the inbox, the estimate x̂_{me,0|0}
        (moving traffic has its own: ``agent/traffic.py``)."""
        params = self.params = setup.params
        me = self.me
        self.in_nbrs = tuple(self.ids[j] for j in range(params.n) if j != self.i and params.hears[self.i, j])
        self.out_nbrs = tuple(self.ids[j] for j in range(params.n) if j != self.i and params.hears[j, self.i])
        self.dim = params.dim
        rule = DEFAULT_RULE if getattr(setup, "fallback", False) else None  # (estimation/fallback.py)
        isolate, rows = getattr(setup, "isolate", True) is not False, getattr(setup, "forecast_rows", None)
        # the launcher's nominal forecast rows, where it wrote them: this process need not run the recursion
        forecast = nominal_prefix(rows, params, self.i) if isolate and rows else None
        self.avstep = AvStep(params, self.i, isolate=isolate, forecast=forecast, fallback=rule)
        self._arcs = tuple(  # every arc of the scenario's network (sender, receiver), for _topology
            (self.ids[j], self.ids[i])
            for i in range(params.n)
            for j in range(params.n)
            if i != j and params.hears[i, j]
        )
        self.inbox = Inbox(me, self.dim)
        self.est = np.zeros(self.dim) if setup.initial is None else setup.initial.copy()  # x̂_{me,k|k}

    def inbound_key(self, j: str) -> str:
        """The key in-neighbour j's messages to this AV come on."""
        return self.keys.msg(j)

    # ------------------------------------------------------------------ events
    def on_tick(self, key: str, payload: bytes, now: float) -> None:
        """The world's reading of a step for this AV, on ``world/sensor/<me>``."""
        if key != self.keys.sensor(self.me):
            return self._bad(key, "not this AV's sensor key")
        r, why = self.inbox.file_tick(payload, self.k if self._step is None else self._step.reading.step)
        if r is None:
            return self._bad(key, why)
        if self.steps_total is not None and (
            r.steps != self.steps_total or (self.started and (r.deadline_ms > 0) != (self.mode == "realtime"))
        ):
            del self.inbox.ticks[r.step]
            return self._bad(
                key, f"tick of step {r.step} does not match the run's ({self.steps_total} steps, {self.mode})"
            )
        if self.steps_total is None:
            self.steps_total = r.steps  # every tick names the run's length (the status reports it)
        for j, s in self.inbox.settle_provisional(self.k):
            self.counters.far_steps += 1
            self._bad(self.keys.msg(j), f"step {s} is far from the world's step {self.inbox.newest_tick}")

    def on_message(self, key: str, payload: bytes, now: float) -> None:
        """A message on an in-neighbour's ``av/<j>/msg`` key."""
        sender = self._sender_of.get(key)
        if sender is None:
            return self._bad(key, "not the key of an in-neighbour")
        delay = 0.0
        if self.timeline.seq >= 0:  # a delayed arc: the message is usable only `delay` ms after it arrived
            step = codec.peek_av_step(payload)
            if step is not None:
                delay = self.timeline.state_at(step).delay_of((sender, self.me))
        filed = self.inbox.file_message(
            sender,
            payload,
            done=self.k,
            realtime=self.mode == "realtime",
            behind_until=self._behind_until(),
            usable_at=now + delay / 1000.0,
        )
        if filed.late:
            self.counters.late += 1
        elif not filed.kept:
            self._bad(key, filed.error)

    def on_alive(self, role: str, ident: str, alive: bool, now: float) -> None:
        """A liveliness token of the run came (``alive``) or went."""
        self.presence.update(role, ident, alive, now)
        if alive:
            return
        if (role == "world" and self.started) or (role == "launcher" and ident == self.config.launcher):
            # a link can drop and come back (lease on a starved machine, a cut host link): leave only if
            # it stays gone; mid-run the world gets the longer world_timeout
            wait = self.config.world_timeout if role == "world" and not self.done else OWNER_GRACE_S
            if role == "world" and not self.done:
                self.lost_world = True
                self._log(
                    logging.WARNING, f"lost the world at step {self.k}; waiting up to {wait:g} s for it to come back"
                )
            self.presence.expect_back(role, ident, wait, now)

    def on_control(self, key: str, payload: bytes, now: float) -> None:
        """A ``ctl/`` message: ``stop``; fault states go to the timeline."""
        try:
            c = codec.decode_control(payload)
        except codec.CodecError as exc:
            return self._bad(key, str(exc))
        if c.command == "stop":
            self.stop("stopped by ctl/stop")
        elif is_fault_control(c):
            self.timeline.update(c)
        elif c.command not in ("start", "event"):
            self._log(logging.INFO, f"ignoring control command {c.command!r}")

    def stop(self, reason: str = "") -> None:
        """Leave (a signal: no reason)."""
        if not self.stopped:
            self.stopped = True
            self.exit_reason = reason

    # ------------------------------------------------------------------ the machine
    def poll(self, now: float) -> list[Action]:
        """Advance as far as possible at ``now``; the actions to carry out, in order."""
        out: list[Action] = []
        self._check_timers(now)
        while not self.stopped:
            if self.phase is Phase.TICK and not self._take_tick(now, out):
                break
            if self.phase is Phase.FAULT and not self._fault_arrived(now, out):
                break
            if self.phase is Phase.NEIGHBOURS:
                if not self._neighbours_done(now):
                    break
                self._finish_step(now, out)
        out.extend(self._logs)
        self._logs.clear()
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`poll` must run again if no event comes first (None: only an event can move it)."""
        check = self.presence.next_check()
        times = [] if check is None else [check]
        if not self.started:
            times.append(self._join_deadline)
        st = self._step
        if st is not None and self.phase is Phase.FAULT:
            times.append(st.fault_deadline)
        elif st is not None and self.phase is Phase.NEIGHBOURS:
            times.append(st.deadline)
            if st.next_usable is not None:
                times.append(st.next_usable)
        return min(times) if times else None

    def awaited(self) -> tuple[int, frozenset[str]] | None:
        """The step and the in-neighbours whose messages the current wait needs (the node wakes the machine
        when the last of them arrives); None when not waiting for neighbours."""
        st = self._step
        if self.phase is not Phase.NEIGHBOURS or st is None:
            return None
        return st.reading.step, frozenset(st.unheard)

    def add_work_time(self, seconds: float) -> None:
        self.counters.work_s += seconds

    # ------------------------------------------------------------------ phases
    def _take_tick(self, now: float, out: list[Action]) -> bool:
        step = self.k + 1
        nxt = self.inbox.skip_to(step)
        if nxt is not None:
            self._catch_up(step, nxt)
            return True
        r = self.inbox.ticks.pop(step, None)
        if r is None:
            return False
        self.counters.wait_sensor_s += max(0.0, now - self._idle_since)
        self.started = True
        self.lost_world = False
        self.steps_total = r.steps
        self.mode = "realtime" if r.deadline_ms > 0 else "lockstep"
        if self.mode == "realtime" and getattr(self.setup, "isolate", True) is None and self.avstep.isolate:
            # a hand-started agent left to the default joins a realtime run: no liar detector, as the launcher's
            # own agents there (its forecast follows the fault state's deliveries, not the clock's misses)
            self.avstep = replace(self.avstep, isolate=False)
            self.avstep.restart()
        self._step = _Step(r, now, self.fresh)
        if r.fault_seq > max(self.timeline.seq, self._fault_given_up):
            self._step.fault_deadline = now + FAULT_WAIT_S
            self.phase = Phase.FAULT
        else:
            self._begin_wait(now, out)
        return True

    def _catch_up(self, step: int, nxt: int) -> None:
        """The world went on without this AV (or it joins a running run): skip to the tick of ``nxt``."""
        self.inbox.drop_ticks_before(nxt)
        skipped = nxt - step
        self.k = nxt - 1
        self.inbox.drop_messages_through(self.k)
        if not self.started:  # joining a running run: start from the neighbours' estimates
            self.fresh = True
            self._log(logging.WARNING, f"joined the running run at step {nxt}")
            return
        rejoin = self.lost_world and skipped > REJOIN_GAP and bool(self.in_nbrs)
        c = self.counters
        c.deadline_misses += skipped * len(self.in_nbrs)
        if self.in_nbrs:
            c.note_misses(step, nxt - 1)
        c.rejoins += rejoin
        if rejoin:  # cut off: our estimate is that many steps old, our neighbours' are current
            self.fresh = True
        self._log(
            logging.WARNING,
            f"behind the world's clock, skipped {skipped} step(s) to {nxt}"
            + (" (restarting from the neighbours' estimates)" if self.fresh else ""),
        )

    def _fault_arrived(self, now: float, out: list[Action]) -> bool:
        st = self._step
        seq = st.reading.fault_seq
        if self.timeline.seq < seq:
            if now < st.fault_deadline:
                return False
            self.counters.fault_lag += 1
            self._log(
                logging.WARNING,
                f"step {st.reading.step}: fault {seq} announced by the world has not arrived after "
                f"{FAULT_WAIT_S:g} s; going on with fault {self.timeline.seq}",
            )
            self._fault_given_up = seq  # wait once per fault, not at every tick
        self._begin_wait(now, out)
        return True

    def _begin_wait(self, now: float, out: list[Action]) -> None:
        st = self._step
        r = st.reading
        if not st.fresh:  # a fresh AV has no estimate yet: it publishes once it has one (_finish_step)
            out.append(Publish(self._message(r)))
            self.counters.published += 1
        wait = self._realtime_wait(r) if r.deadline_ms > 0 else self.config.stall_timeout
        st.deadline = st.t_tick + wait
        st.t_wait = now
        self.phase = Phase.NEIGHBOURS

    def _realtime_wait(self, r: codec.SensorReading) -> float:
        """How long after its tick a realtime step waits for the neighbours at most (the next tick ends the
        wait sooner).  A deadline of a whole step means "before step k+1 starts", and step k+1 starts
        with its tick, whenever the world sends it (the stall timeout bounds the wait if none comes)."""
        if r.deadline_ms >= 1000.0 * self.setup.dt * (1 - 1e-9):
            return self.config.stall_timeout
        return r.deadline_ms / 1000.0

    def _neighbours_done(self, now: float) -> bool:
        st = self._step
        step = st.reading.step
        st.got, st.next_usable = self.inbox.heard(step, now)
        waiting = self._waiting(step, st.got)
        st.unheard = tuple(waiting)
        if not waiting:
            return True
        realtime = st.reading.deadline_ms > 0
        newest = max(self.inbox.ticks, default=0)
        if newest > step + (0 if realtime else 1):
            # realtime: the next tick is here, this step's deadline has passed; lockstep: a tick two steps
            # on means the world went on without us (we were paused)
            st.overtaken = 0 if realtime else newest
            return True
        return now >= st.deadline

    def _waiting(self, step: int, got: dict) -> list[str]:
        """In-neighbours whose message of ``step`` is still awaited: not heard yet, token present, not
        silent by the fault state, present when this step's tick came (one that rejoins mid-step did not
        get that tick), and not named by the next tick as one the world went on without."""
        present = self.presence.avs()
        appeared = self.presence.appeared
        silent = self.timeline.state_at(step).silent if self.timeline.seq >= 0 else ()
        nxt = self.inbox.ticks.get(step + 1)
        skipped = nxt.skipped if nxt is not None else ()
        t_tick = self._step.t_tick
        return [
            j
            for j in self._candidates()
            if j not in got and j in present and j not in silent and appeared.get(j, 0.0) <= t_tick and j not in skipped
        ]

    def _candidates(self) -> tuple[str, ...]:
        """The in-neighbours a step may wait for (moving traffic: those the tick says deliver)."""
        return self.in_nbrs

    def _finish_step(self, now: float, out: list[Action]) -> None:
        st = self._step
        r, step = st.reading, st.reading.step
        self.counters.wait_nbrs_s += max(0.0, now - st.t_wait)
        used = self._sort_heard(st)
        # the liar detector's threshold of this step, on the network the messages' declared isolations cut (liars.py)
        self.avstep.at_step(step, self._topology, used.cuts)
        post = self.avstep.step(None if st.fresh else self.est, used.estimates, used.readings)
        for jj in self.avstep.last_suspected:
            self.suspicions.append((step, self.ids[jj]))
            self._log(
                logging.WARNING,
                f"step {step}: neighbour {self.ids[jj]} suspected: its estimate disagrees with this AV's beyond "
                "what the design predicts, but the design does not survive its loss; it is still used",
            )
        for jj in self.avstep.last_isolated:
            self.isolations.append((step, self.ids[jj]))
            self._log(
                logging.WARNING,
                f"step {step}: neighbour {self.ids[jj]} isolated: its estimate disagrees with this AV's beyond "
                "what the design predicts; nothing it sends is used from now on",
            )
        if post is not None:  # None: a fresh AV that heard nobody keeps waiting (as in simulate)
            self.est = post
            self.fresh = False
            self._log_flagged(step)
        if st.fresh:  # its message of this step, after the fact: marked, so that nobody takes its x̂_{k|k}
            out.append(Publish(self._message(r, fresh=True)))
            self.counters.published += 1
        self.k = step
        self.inbox.drop_messages_through(step)
        self._account(st, used)
        if step == r.steps:
            out.append(PublishFinal(codec.AvMessage(step + 1, self.me, self.est, None, 0.0)))
            self.done = True
        self._step = None
        self.phase = Phase.TICK
        self._idle_since = now

    def _topology(self, step: int):
        """The network of ``step`` as simulate gives it to the liar detector's forecast (liars.step_topology)."""
        arcs = self.timeline.state_at(step) if self.timeline.seq >= 0 else NOMINAL_FAULTS
        if arcs == NOMINAL_FAULTS:
            return NOMINAL
        back = frozenset(a for a, k in arcs.fresh if k == step)
        return step_topology(arcs, arcs.silent, self._arcs, step, self.setup.seed, self.deadline_ms_nominal, back)

    def _sort_heard(self, st: _Step) -> _Heard:
        """What of the step's messages enters the step (delivered by the fault state, not fresh), and why the
        others do not."""
        step, got, unheard = st.reading.step, st.got, set(st.unheard)
        arcs = self.timeline.state_at(step) if self.timeline.seq >= 0 else None
        used = _Heard()
        if st.reading.measurement is not None:
            used.readings[self.i] = st.reading.measurement
        for j in self.in_nbrs:
            m = got.get(j)
            if m is None:
                if j in unheard:
                    used.missed.append(j)
                else:
                    used.gone += 1
            elif m.fresh:  # it restarts from our estimates: its estimate is not one of the step before
                used.fresh += 1
            elif arcs is not None and not arcs.delivered((j, self.me), step, self.setup.seed, self.deadline_ms_nominal):
                used.undelivered += 1
            else:
                jj = self._index[j]
                used.estimates[jj] = m.estimate
                if m.measurement is not None:
                    used.readings[jj] = m.measurement
                if m.cuts:
                    used.cuts[jj] = m.cuts
                used.heard.append(j)
        return used

    def _log_flagged(self, step: int) -> None:
        flags = self.avstep.gate_flags
        for jj in self.avstep.last_flagged:
            if flags.get(jj) in GATE_LOG_COUNTS:
                self._log(
                    logging.WARNING,
                    f"step {step}: neighbour {self.ids[jj]}'s estimate is far outside this AV's innovation "
                    f"statistics ({flags[jj]} time(s)); its wild blocks are not used",
                )

    def _account(self, st: _Step, used: _Heard) -> None:
        """The step's counters, its heard/missed lists, and the log line of a miss."""
        step, realtime, missed = st.reading.step, st.reading.deadline_ms > 0, used.missed
        c = self.counters
        self.heard_last, self.missed_last = tuple(used.heard), tuple(missed)
        self.absent_last = tuple(j for j in self.in_nbrs if j not in used.heard)
        c.received += len(st.got)
        c.skipped_gone += used.gone
        c.not_delivered += used.undelivered
        c.fresh_heard += used.fresh
        if not missed:
            return
        c.note_misses(step, step)
        c.deadline_misses += len(missed)
        if st.overtaken:
            self._log(
                logging.WARNING,
                f"step {step}: the world went on to step {st.overtaken} without this AV; "
                f"not waiting for {', '.join(missed)}",
            )
        elif not realtime:
            c.stalls += len(missed)
            self._log(
                logging.WARNING,
                f"step {step}: gave up on {', '.join(missed)} after {self.config.stall_timeout:.1f} s without a message"
                f" (held of them: {self._held_of(missed)}; unused so far {c.unused})",
            )

    # ------------------------------------------------------------------ helpers
    def _held_of(self, senders) -> str:
        """Which steps' messages of ``senders`` the inbox holds (a stall's diagnosis: none came, or the
        wrong step's did)."""
        held = {j: sorted(s for s, got in self.inbox.msgs.items() if j in got) for j in senders}
        return ", ".join(f"{j} steps {v or 'none'}" for j, v in held.items())

    def _message(self, r: codec.SensorReading, fresh: bool = False) -> codec.AvMessage:
        """This AV's one message of a step: its estimate (tampered with, when it plays a compromised
        vehicle) and its reading of the step.  ``sent_at`` is set by the node (a wall clock)."""
        x = self.est
        tamper = self.config.tamper
        if tamper is not None and r.step >= tamper[0]:
            x = x + tamper[1]
        return codec.AvMessage(r.step, self.me, x, r.measurement, 0.0, fresh, self.avstep.declared())

    def _behind_until(self) -> int:
        """While this AV may be left behind the world, so that a neighbour's message of a step far ahead may
        be of the world's current step, the last step of the run (else 0): in lockstep after the start
        (paused, or its link cut), or a restart before its first tick (any step may be current)."""
        if self.started:
            return self.steps_total if self.mode == "lockstep" else 0
        return 1 << 62 if self.config.rejoin and not self.inbox.ticks else 0

    def _check_timers(self, now: float) -> None:
        if not self.started and not self.stopped and now >= self._join_deadline:
            self.stop(f"no reading from the world within --join-timeout {self.config.join_timeout:g} s")
        for role, waited in self.presence.still_gone(now):
            self.stop(f"the {role}'s liveliness token went away (for {waited:g} s)")

    def _bad(self, key: str, reason: str) -> None:
        self.counters.decode_errors += 1
        self._log(logging.WARNING, f"dropped message on {key}: {reason}")

    def _log(self, level: int, text: str) -> None:
        self._logs.append(Log(level, f"agent {self.me}: {text}"))

    # ------------------------------------------------------------------ status
    def ready(self) -> bool:
        present = self.presence.avs()
        return self.presence.has("world", "world") and all(j in present for j in set(self.in_nbrs) | set(self.out_nbrs))

    def status(self) -> dict:
        """The status reply's body (the node adds the run id and pid)."""
        nbrs = set(self.in_nbrs) | set(self.out_nbrs)
        return {
            "av": self.me,
            "step": self.k,
            "steps": self.steps_total or 0,  # 0: no tick yet
            "mode": self.mode,
            "ready": self.ready(),
            "done": self.done,
            "in_neighbours": list(self.in_nbrs),
            "heard_last": list(self.heard_last),
            "missed_last": list(self.missed_last),
            "absent_last": list(self.absent_last),
            "fresh": self.fresh,
            "world_seen": self.presence.has("world", "world"),
            "present_nbrs": sorted(self.presence.avs() & nbrs),
            "fault_seq": self.timeline.seq,
            **self._observer_status(),
            "isolated": [{"step": k, "isolated": j} for k, j in self.isolations],
            "suspected": [{"step": k, "isolated": j} for k, j in self.suspicions],
            **asdict(self.counters),
        }

    def _observer_status(self) -> dict:
        return {
            "certificate": self.params.certificate,
            "gate_flags": {self.ids[j]: n for j, n in self.avstep.gate_flags.items()},
            "fallback": [
                {k: v for k, v in sp.to_json(self.me, self.params.hdv_ids).items() if k != "av"}
                for sp in self.avstep.fallback_spans
            ],
        }

    # ------------------------------------------------------------------ before the clock starts
    def prepare(self) -> None:
        """Build, before the first tick, what the first step would otherwise build: the decoders' matrix
        caches (seeded with the sensors' (C, R) as they arrive on the wire), the step's plan and gate
        structure for the nominal step (every in-neighbour heard), and every codec path once.

        Why: in realtime all AVs start together, and a first step costing several times a steady one,
        paid by all AVs at once, put AVs behind the clock for the first steps.  Changes no state the
        run uses (estimates, gate scales and counts stay as they are)."""
        sensors = self.setup.sensors
        for av, (C, R) in sensors.items():
            C.setflags(write=False)  # constants (the encoder packs the AV's own once: codec._pack_constant)
            R.setflags(write=False)
            cache = self.inbox.own_matrices if av == self.me else self.inbox.matrices
            if av == self.me or av in self.in_nbrs:
                cache.put(av, codec.pack_array(C), codec.pack_array(R), C, R)
        dim = self.dim
        heard: dict[int, np.ndarray] = {}
        meas: dict[int, Measurement] = {}
        if self.me in sensors:
            meas[self.i] = Measurement(np.zeros(sensors[self.me][0].shape[0]), *sensors[self.me])
        for j in self.in_nbrs:
            heard[self._index[j]] = np.zeros(dim)
            if j in sensors:
                meas[self._index[j]] = Measurement(np.zeros(sensors[j][0].shape[0]), *sensors[j])
        self.avstep.prepare(np.zeros(dim), heard, meas)
        own = meas.get(self.i)
        payload = codec.encode_av_message(codec.AvMessage(1, self.me, np.zeros(dim), own, 0.0))
        codec.decode_av_message(payload, sender=self.me, dim=dim)
        codec.decode_sensor(
            codec.encode_sensor(codec.SensorReading(1, self.me, 1, own, 0.0, 1.0, 0)), av=self.me, dim=dim
        )
