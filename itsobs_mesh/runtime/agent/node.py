"""One AV as its own OS process: its Zenoh session around the protocol machine of ``core.py``.

The node only translates: Zenoh samples (ticks, neighbours' messages, ``ctl/``, liveliness, status
queries) become events, queued by Zenoh's threads; one thread — the process's main thread — feeds
them to :class:`~itsobs_mesh.runtime.agent.core.AgentCore`, polls it and turns its actions into puts.
The machine is touched by that thread only.  Zenoh's threads wake it only when something can move
it: a tick, a liveliness change, a control, a status query, or the last message the current wait
needs (a context switch per neighbour message saved); the machine's ``next_deadline`` bounds the wait.

What the session declares (docs/design.md §5): subscribers to ``world/sensor/<me>`` and to each
in-neighbour's ``av/<j>/msg`` (Zenoh's receiving thread, ``session.on_network_thread``) and to ``ctl/**``,
the ``av/<me>/status`` queryable, then the liveliness token ``alive/av/<me>`` (declarations travel in
order: whoever sees the token also sees the subscriptions).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace

from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.agent.core import AgentCore, CoreConfig, Log, Publish, PublishFinal
from itsobs_mesh.runtime.agent.setup import AgentOptions, AgentSetup, load_params, load_setup
from itsobs_mesh.runtime.agent.traffic import TrafficAgentCore, TrafficSetup
from itsobs_mesh.runtime.fault_view import FaultTimeline
from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.runtime.process import install_signal_handlers, quiet_gc, setup_logging
from itsobs_mesh.runtime.session import (
    KeyPublisher,
    Liveliness,
    SessionConfigError,
    make_config,
    on_network_thread,
    open_session,
    put_reliably,
)

log = logging.getLogger("itsobs_mesh.agent")


def _encoded(m: codec.AvMessage | codec.BeliefMessage) -> bytes:
    """The message stamped with this host's wall clock (for latency statistics only), encoded."""
    if type(m) is codec.BeliefMessage:
        return codec.encode_belief_message(dataclasses.replace(m, sent_at=time.time()))
    return codec.encode_av_message(
        codec.AvMessage(m.step, m.sender, m.estimate, m.measurement, time.time(), m.fresh, m.cuts)
    )


class AgentNode:
    """The Zenoh side of one agent: callbacks → events for ``core``, its actions → puts on ``session``."""

    def __init__(self, core: AgentCore, session, on_joined: Callable[[dict], None] | None = None) -> None:
        self.core = core
        self.session = session
        self._on_joined = on_joined  # called once, from the main thread, with the status at the first step taken
        self.keys = core.keys
        self._cond = threading.Condition()  # reentrant: the signal handler may notify from the main thread
        self._events: list[tuple] = []  # (callable, args) queued by Zenoh's threads
        self._woken = False
        self._signalled = threading.Event()
        # the wake filter: the keys of the messages the machine's current wait still needs, and its step
        self._await_step: int | None = None
        self._awaited: set[str] | None = None
        self._key_of = {j: core.inbound_key(j) for j in core.in_nbrs}
        self._pubs_to: dict[str, object] = {}  # moving traffic: a publisher per AV in range it put to

    # ------------------------------------------------------------------ Zenoh's threads
    def _post(self, fn, *args, wake: bool = True) -> None:
        with self._cond:
            self._events.append((fn, args))
            if wake:
                self._woken = True
                self._cond.notify()

    def _on_sensor(self, sample) -> None:
        self._post(self.core.on_tick, str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())

    def _on_msg(self, sample) -> None:
        key, payload, now = str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()
        with self._cond:
            self._events.append((self.core.on_message, (key, payload, now)))
            aw = self._awaited
            if aw is not None and key in aw and codec.peek_av_step(payload) == self._await_step:
                aw.discard(key)
                if not aw:  # the last message the wait needs: wake the machine
                    self._woken = True
                    self._cond.notify()

    def _on_ctl(self, sample) -> None:
        self._post(self.core.on_control, str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        self._post(self.core.on_alive, role, ident, alive, time.monotonic())

    def _on_status(self, query) -> None:
        self._post(self._reply_status, query)

    def signal_stop(self) -> None:
        """From a signal handler: leave at the next turn of the loop."""
        self._signalled.set()
        with self._cond:
            self._woken = True
            self._cond.notify()

    # ------------------------------------------------------------------ the main thread
    def _reply_status(self, query) -> None:
        st = {"run": self.keys.run, "pid": os.getpid(), **self.core.status()}
        try:
            query.reply(self.keys.status(self.core.me), json.dumps(st).encode())
        except Exception as exc:  # a vanished querier must not take the agent down
            log.debug("agent %s: status reply failed: %s", self.core.me, exc)

    def _perform(self, actions, pub) -> None:
        for a in actions:
            if type(a) is Publish:
                payload = _encoded(a.message)
                pub.put(payload)
                for j in a.to:
                    self._pub_to(j).put(payload)
            elif type(a) is PublishFinal:
                put_reliably(self.session, self.keys.final(self.core.me), _encoded(a.message))
            elif type(a) is Log:
                log.log(a.level, "%s", a.text)

    def _pub_to(self, j: str):
        p = self._pubs_to.get(j)
        if p is None:
            p = self._pubs_to[j] = KeyPublisher(self.session, self.keys.to(self.core.me, j))
        return p

    def run(self) -> None:
        """Declare, run the machine until it stops, undeclare."""
        core, keys, session = self.core, self.keys, self.session
        core.prepare()
        subs = [
            session.declare_subscriber(keys.sensor(core.me), on_network_thread(self._on_sensor)),
            session.declare_subscriber(keys.all_ctl, self._on_ctl),
        ]
        subs += [session.declare_subscriber(self._key_of[j], on_network_thread(self._on_msg)) for j in core.in_nbrs]
        pub = KeyPublisher(session, keys.msg(core.me))
        queryable = session.declare_queryable(keys.status(core.me), self._on_status)
        live = Liveliness(session, keys, self._on_alive)
        token = session.liveliness().declare_token(keys.alive("av", core.me))
        try:
            self._loop(pub)
        finally:
            token.undeclare()
            live.close()
            queryable.undeclare()
            pub.undeclare()
            for p in self._pubs_to.values():
                p.undeclare()
            for s in subs:
                s.undeclare()

    def _loop(self, pub) -> None:
        cond, core = self._cond, self.core
        while True:
            with cond:
                events, self._events = self._events, []
                self._woken = False
            t0 = time.perf_counter()
            for fn, args in events:
                fn(*args)
            if self._signalled.is_set():
                core.stop()
            self._perform(core.poll(time.monotonic()), pub)
            core.add_work_time(time.perf_counter() - t0)
            if self._on_joined is not None and core.started:
                joined, self._on_joined = self._on_joined, None
                joined(core.status())
            if core.stopped:
                return
            with cond:
                if not self._woken and self._arm_wake_filter():
                    due = core.next_deadline()
                    cond.wait(None if due is None else max(0.0, due - time.monotonic()))

    def _arm_wake_filter(self) -> bool:
        """Set the wake filter to what the machine's wait needs now, counting the messages queued since the
        last drain (they arrived before the filter knew of this wait); False if those complete it — then
        the loop goes on instead of waiting.  Every other event wakes the loop itself (under ``_cond``)."""
        aw = self.core.awaited()
        if aw is None:
            self._await_step, self._awaited = None, None
            return True
        step, keys = aw[0], {self._key_of[j] for j in aw[1]}
        on_message = self.core.on_message
        for fn, args in self._events:
            if fn == on_message and args[0] in keys and codec.peek_av_step(args[1]) == step:
                keys.discard(args[0])
        self._await_step, self._awaited = step, keys
        return bool(keys)


# --------------------------------------------------------------------------- entry point


def run_agent(
    options: AgentOptions,
    *,
    on_joined: Callable[[dict], None] | None = None,
    on_finished: Callable[[dict], None] | None = None,
) -> int:
    """Run one agent process until it stops; its exit code (2: bad options, 1: no session, 3: no world).

    ``on_joined(status)`` is called once the agent has taken its first step of the run, ``on_finished(status)``
    once it has left the run (not if it never had a session); ``status`` is the body of its status reply
    (``AgentCore.status``: steps done, in-neighbours, heard/missed at the last step, counters) with
    ``exit_reason`` ("" after a normal end).
    """
    import zenoh

    setup_logging()
    zenoh.init_log_from_env_or("warn")
    prog = f"agent {options.av_id}"
    try:
        if options.setup:
            setup = load_setup(options.setup)
        else:
            from itsobs_mesh.scenario import load_scenario

            scenario = load_scenario(options.scenario)
            if scenario.traffic.kind == "sumo":
                setup = TrafficSetup.from_scenario(scenario)
            else:
                params = load_params(scenario, options.design, liars=options.isolate is not False)
                setup = replace(
                    AgentSetup.from_scenario(scenario, params), isolate=options.isolate, fallback=options.fallback
                )
        keys = Keys(options.run or setup.name)
        config = CoreConfig(
            stall_timeout=options.stall_timeout,
            world_timeout=options.world_timeout,
            join_timeout=options.join_timeout,
            launcher=options.launcher,
            rejoin=options.rejoin,
            tamper=options.tamper,
        )
        machine = TrafficAgentCore if isinstance(setup, TrafficSetup) else AgentCore
        core = machine(setup, options.av_id, keys, FaultTimeline(), config, time.monotonic())
        conf = make_config(options.listen, options.connect, options.zenoh_config)
    except (ValueError, OSError) as exc:
        print(f"itsobs-mesh {prog}: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    node_box: list[AgentNode] = []
    install_signal_handlers(stop, lambda: node_box and node_box[0].signal_stop())
    try:
        session = open_session(conf)
    except SessionConfigError as exc:
        print(f"itsobs-mesh {prog}: error: {exc}", file=sys.stderr)
        return 1
    quiet_gc()
    node = AgentNode(core, session, on_joined)
    node_box.append(node)
    if stop.is_set():
        node.signal_stop()
    try:
        node.run()
    finally:
        session.close()
    if on_finished is not None:
        on_finished({**core.status(), "exit_reason": core.exit_reason})
    if core.exit_reason and not core.done:
        print(f"itsobs-mesh {prog}: {core.exit_reason} (finished step {core.k})", file=sys.stderr)
        if "join-timeout" in core.exit_reason:
            return 3
    return 0
