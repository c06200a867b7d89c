"""Opening a runtime process's Zenoh session, and watching the run's liveliness tokens.

Owns: the default loopback configuration of runtime processes (peer mode, an explicit listen
endpoint on 127.0.0.1, explicit connect endpoints, multicast scouting off, a 1 s link lease so a
paused peer is noticed in about a second — docs/design.md §6), how ``--zenoh-config FILE`` and
``--connect``/``--listen`` override it, the size of Zenoh's thread pools by the session's mode
(:func:`zenoh_runtime_for`), and :class:`Liveliness`, a thread-safe view of which tokens of a run
are present.

The launcher (see ``launcher.py``) picks the topology: by default its own session is a router and
every other process a client of it; ``--topology mesh`` makes every process a peer with its own
listen port.  A config file (e.g. issue 8's client-via-router or secured configs) replaces these
defaults as a whole; ``--connect``/``--listen`` given on the command line then replace its endpoints.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.runtime.security import LEASE_MS, lease_transport

# Zenoh's thread pools (its ZENOH_RUNTIME variable, RON syntax), chosen by the session's mode; Zenoh's
# defaults are two receiving workers, one sending, one accepting.  A client (agents, world, recorder:
# one link, to the router) runs every Zenoh task on one worker: fewer threads to wake on a machine with
# far more processes than cores (measured, highway-32 realtime 1200 steps: see the runtime benchmark).
# Routers and peers keep Zenoh's defaults.  Zenoh 1.10 sets SO_LINGER to 10 s, so a router's link that
# dies without a reset (a cut host, a paused peer whose socket buffers are full) blocks a receiving
# thread in close() (router.ROUTER_RX_THREADS).  Measured: a launcher's router that ran its sending and
# accepting tasks on its receiving workers cut realtime misses (0 and 57 against 3499 and 5400) and
# tick fan-outs (8-12 ms against 23-34 ms), but in a lockstep run with an AV paused for 6 s it stopped
# keeping its clients' links alive: 9 of 10 runs failed (AVs left), 2 of 3 with four receiving
# workers, 0 of 5 with Zenoh's defaults.
CLIENT_ZENOH_RUNTIME = "(rx: (handover: app), acc: (handover: app), tx: (handover: app))"


def zenoh_runtime_for(conf: zenoh.Config) -> str | None:
    """The ``ZENOH_RUNTIME`` :func:`open_session` uses for a session of this config (None: Zenoh's own)."""
    try:
        mode = json.loads(conf.get_json("mode"))
    except Exception:  # no mode set: Zenoh's default (peer)
        return None
    return CLIENT_ZENOH_RUNTIME if mode == "client" else None


class SessionConfigError(ValueError):
    """A Zenoh configuration (file or endpoint flag) that cannot be used; the message names it."""


def _check_endpoint(e: str, what: str) -> str:
    if not isinstance(e, str) or "/" not in e or not e.split("/", 1)[1]:
        raise SessionConfigError(
            f"{what}: endpoint {e!r} is not of the form <proto>/<address>, e.g. tcp/127.0.0.1:7447"
        )
    return e


def default_config(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer") -> dict[str, Any]:
    """The loopback default as a dict (listen on nothing = only outgoing links)."""
    return {
        "mode": mode,
        "listen": {"endpoints": [_check_endpoint(e, "--listen") for e in listen]},
        "connect": {
            "endpoints": [_check_endpoint(e, "--connect") for e in connect],
            # measured with 1.10: -1 = open() tries for ~0.5 s, then returns and keeps retrying
            # unreachable endpoints in the background (0 would give up on them for good)
            "timeout_ms": -1,
            "exit_on_failure": False,
            "retry": {"period_init_ms": 20, "period_max_ms": 500, "period_increase_factor": 1.5},
        },
        "scouting": {"multicast": {"enabled": False}},
        "transport": lease_transport(LEASE_MS),
    }


def make_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), config_file: str | Path | None = None, mode: str = "peer"
) -> zenoh.Config:
    """The Zenoh config of a runtime process.

    Without ``config_file`` it is :func:`default_config`.  With it, the file (JSON5) is used as is,
    multicast scouting is turned off unless the file sets it, and non-empty ``listen``/``connect``
    replace the file's endpoints.
    """
    if config_file is None:
        return zenoh.Config.from_json5(json.dumps(default_config(listen, connect, mode)))
    path = Path(config_file)
    if not path.is_file():
        raise SessionConfigError(f"--zenoh-config: {path}: no such file")
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as exc:  # ZError carries the parser's message
        raise SessionConfigError(f"--zenoh-config: {path}: not a valid Zenoh config: {exc}") from None

    def put(key: str, value: Any) -> None:
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise SessionConfigError(f"--zenoh-config: {path}: cannot set {key!r} to {value!r}: {exc}") from None

    if json.loads(conf.get_json("scouting/multicast/enabled")) is None:
        put("scouting/multicast/enabled", False)
    if listen:
        put("listen/endpoints", [_check_endpoint(e, "--listen") for e in listen])
    if connect:
        put("connect/endpoints", [_check_endpoint(e, "--connect") for e in connect])
    return conf


@dataclass(frozen=True)
class Endpoints:
    """How a runtime process joins Zenoh: endpoints to listen on and connect to, and a config file.

    The command line's ``--listen``/``--connect``/``--zenoh-config``; :meth:`config` is
    :func:`make_config` of them.
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None

    def config(self, mode: str = "peer") -> zenoh.Config:
        return make_config(self.listen, self.connect, self.config_file, mode=mode)


def free_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct TCP ports that were free a moment ago (bound together, then released)."""
    socks = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


class Liveliness:
    """The set of (role, id) tokens of one run that are present now, fed by a liveliness subscriber.

    ``on_change(role, ident, alive)`` is called (from Zenoh's thread) after each change.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, on_change: Callable[[str, str, bool], None] | None = None):
        self._keys = keys
        self._present: set[tuple[str, str]] = set()
        self._by_role: dict[str, set[str]] = {}  # the ids of _present per role (present() is on every step's path)
        self._ever: set[tuple[str, str]] = set()
        self._cond = threading.Condition()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(keys.all_alive(), self._handle, history=True)

    def _handle(self, sample: zenoh.Sample) -> None:
        parsed = self._keys.alive_of(str(sample.key_expr))
        if parsed is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                self._present.add(parsed)
                self._ever.add(parsed)
                self._by_role.setdefault(parsed[0], set()).add(parsed[1])
            else:
                self._present.discard(parsed)
                self._by_role.get(parsed[0], set()).discard(parsed[1])
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(parsed[0], parsed[1], alive)

    def present(self, role: str) -> set[str]:
        with self._cond:
            return set(self._by_role.get(role, ()))

    def is_alive(self, role: str, ident: str) -> bool:
        with self._cond:
            return (role, ident) in self._present

    def seen(self, role: str, ident: str) -> bool:
        with self._cond:
            return (role, ident) in self._ever

    def wait_for(
        self, wanted: Iterable[tuple[str, str]], timeout: float, stop: threading.Event | None = None
    ) -> set[tuple[str, str]]:
        """Wait until every wanted token is present; returns those still missing (empty = all there)."""
        wanted = set(wanted)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = wanted - self._present
                left = deadline - time.monotonic()
                if not missing or left <= 0 or (stop is not None and stop.is_set()):
                    return missing
                self._cond.wait(min(left, 0.1))

    def close(self) -> None:
        self._sub.undeclare()


def on_network_thread(callback: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback:
    """A subscriber callback run on Zenoh's receiving thread (``indirect=False``) instead of a Python
    thread of its own — for an agent's per-step data (its ticks, its neighbours' messages), whose
    callbacks are short and only take the inbox's lock.

    Measured (highway-32, realtime, 400 steps, before ``AgentCore.prepare`` removed the start-up misses):
    171 and 155 deadline misses against 516 and 606 in alternating runs, 200–316 in four later runs with
    it; ~5 % less CPU.  With the default every subscriber has its own Python thread fed by a
    channel: an agent with 7 in-neighbours woke 8 threads per step, and on a loaded machine a woken
    thread that waits for the CPU and then for the GIL turns into a late message.  (zenoh-python marks
    ``indirect`` unstable; we pin its version.)  Control, liveliness and queries stay indirect: their
    callbacks may take longer.
    """
    return zenoh.handlers.Callback(callback, indirect=False)


class KeyPublisher:
    """Puts on one key through the session (``Session.put``), in place of a declared Zenoh publisher.

    A declared Zenoh 1.x publisher filters on the writer's side: it sends only while the router has told it
    of a matching subscriber.  Measured, lockstep dense-32 (32 agents, ~12 receivers each, load 8–20;
    docs/decisions/traffic-runtime.md): with declared publishers every run had AVs giving up on a neighbour
    after the 10 s stall timeout (3 to 29 stalls in 150–200 steps: the sender's message of that step missing
    at some receivers while its put of the same step on another key arrived), so the run no longer equalled
    ``simulate``; with the AVs' puts through the session the AVs' stalls went (0 in 5 runs) but the world
    still missed AVs' messages at step 2 in 2 of them; with every put through the session, 0 stalls in 3
    runs.  A session put costs ~5 µs more (20 against 15 µs of CPU for a 6 kB payload)."""

    __slots__ = ("_session", "key")

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._session, self.key = session, key

    def put(self, payload: bytes) -> None:
        self._session.put(self.key, payload)

    def undeclare(self) -> None:
        """Nothing to undeclare (the interface of a declared publisher)."""


def put_reliably(session: zenoh.Session, key: str, payload: bytes) -> None:
    """Put a message that must not be lost: run control (``ctl/``: faults, fault states, events,
    start/stop) and an AV's final posterior.

    Zenoh's default congestion control for ``put`` is *drop*: when a subscriber's link is backed up
    (its process busy, a loaded machine) the router silently drops messages to it.  A lost
    ``ctl/fault`` leaves that AV with a stale fault timeline (seen once in CI: an AV still heard a
    neighbour after its scheduled link-down).  Control messages block instead; same priority as the
    data, so they keep their place in the order (a fault still precedes the tick it applies to).
    """
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session, turning Zenoh's error (e.g. a port already in use) into SessionConfigError.

    Zenoh sizes its thread pools once per process, from ``ZENOH_RUNTIME`` as it is when it starts (at the
    first session): unless the variable is set, it is set to :func:`zenoh_runtime_for` ``conf`` for that
    moment only, so that this process's first session picks it and no child process inherits it."""
    preset = os.environ.get("ZENOH_RUNTIME")
    wanted = zenoh_runtime_for(conf) if preset is None else None
    if wanted is not None:
        os.environ["ZENOH_RUNTIME"] = wanted
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        eps = conf.get_json("listen/endpoints")
        raise SessionConfigError(f"cannot open a Zenoh session (listen {eps}): {exc}") from None
    finally:
        if wanted is not None:
            os.environ.pop("ZENOH_RUNTIME", None)
