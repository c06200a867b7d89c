"""The launcher: one run = a world process + one process per AV (+ extra processes), over Zenoh.

``itsobs-mesh run SCENARIO [--mode lockstep|realtime] [--steps N] [--json]`` (:func:`launch` of a
:class:`RunOptions`); :func:`run_scenario` is the library entry point.  Children are started as
``python -m itsobs_mesh world|agent|recorder …``.

Topology (``topology=``, ``--topology``), both on loopback with explicit endpoints and multicast
scouting off (docs/design.md §6):

* ``router`` (default): the launcher's own session is a Zenoh router listening on one port; the
  world and the agents are clients of it.  33 links for 32 AVs, every message two hops.
* ``mesh``: router-less; every process is a peer listening on its own port and connecting to the
  launcher's and every earlier child's port (plus Zenoh's gossip), every message one hop.

Why router by default — measured here (2 loaded cores, bare Zenoh round of the same protocol):
at 32 AVs the router star ran 52 steps/s against the mesh's 26 (the mesh's 528 links, their
keep-alives and gossip cost more than the extra hop), and forming a 33-peer mesh raced: duplicate
simultaneous connects closed transports, liveliness tokens flickered and agents lost the world
("Undefined face context" errors from Zenoh).  The mesh wins for a few AVs (4 AVs: 760 vs 450
steps/s bare) and has no central process; choose it with ``--topology mesh``.  With a router,
``status`` and agents started by hand need only the launcher's endpoint.  Killing an AV (issue 6)
never touches the router; the launcher is the run's owner anyway (children leave when its token
goes).  A user who wants other routers (several hosts, secured runs: issue 8) passes
``--zenoh-config FILE`` and/or ``--connect ENDPOINT``, which replace these defaults in every process
(``--connect`` alone: the launcher and every child are clients of those endpoints, e.g. a router).

Life cycle: spawn (each child in its own session/process group, stdout+stderr to a log file in a
private work directory, removed at the end or, if the launcher was killed, by the next launcher's
start) → wait until every liveliness token (world, AVs, extras) is present → ``ctl/start``
(the world additionally waits until every AV reports ``ready``) → follow the world's progress
(``progress`` callback) → when the world reports done, query every agent's status (its counters
go into the result), ``ctl/stop``, reap.  On Ctrl-C, SIGTERM or any child's unexpected exit
everything is shut down: ``ctl/stop``, then SIGTERM to each child's process group, then SIGKILL
after a bounded wait; children also exit by themselves when the launcher's liveliness token
disappears (e.g. the launcher was SIGKILLed), so nothing is left behind.  The recorder is the one
child that is not critical (``ExtraProcess.records``): the world's result is assembled before its
exit is awaited, and its death, failure or overrun only marks ``summary["recording"]`` not ok.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from itsobs_mesh.graph.network import Network
from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.agent import AgentSetup, TrafficSetup, load_params, setup_logging
from itsobs_mesh.runtime.agent.setup import write_forecast_rows
from itsobs_mesh.runtime.fault_coordinator import FaultCoordinator, ProcessOps, signal_child
from itsobs_mesh.runtime.fault_wire import FaultRequestError
from itsobs_mesh.runtime.keys import Keys, new_run_id
from itsobs_mesh.runtime.remote import query_status
from itsobs_mesh.runtime.session import (
    Endpoints,
    Liveliness,
    default_config,
    free_ports,
    make_config,
    open_session,
    put_reliably,
)
from itsobs_mesh.scenario import Scenario, load_scenario

MODES = ("lockstep", "realtime")
TOPOLOGIES = ("mesh", "router")
# ``--agent-nice`` for a realtime run on a host that runs nothing else (``process.lower_priority``): an agent short
# of CPU misses deadlines instead of the world sending late ticks (docs/decisions/traffic-runtime.md).  Not the
# default: the agents would come after every other process of the machine too (seen: with 19 by default, two
# realtime CLI tests failed while three other test runs shared the host, their agents late on most steps).
DEDICATED_HOST_AGENT_NICE = 19


class RunError(RuntimeError):
    """A run that could not complete: a child crashed, the mesh did not form, or a timeout."""


@dataclass(frozen=True)
class ExtraProcess:
    """A further process of the run (e.g. issue 7's recorder).

    ``argv`` items are formatted with ``{python}``, ``{run}``, ``{scenario}``, ``{listen}`` (a free
    endpoint it may listen on) and ``{connect}`` (comma-separated endpoints to connect to: the
    launcher's router, or in a mesh every earlier process); an item equal to ``"{connect...}"``
    expands to one ``--connect ENDPOINT`` pair per such endpoint.  If ``token`` = (role, id) is
    given, the run starts only once that liveliness token is present.  A non-zero exit of an extra
    process ends the run as a crash; a zero exit is fine (a one-shot tool).  ``exit_timeout``: seconds
    it may take to finish after ``ctl/stop`` (a recorder flushing its file) before the run fails.

    ``records``: the recording file this process writes (the recorder).  Such a process is not
    critical: if it dies before joining or mid-run, exits non-zero or overruns ``exit_timeout`` (it
    is then killed), the run goes on and keeps its result, with ``summary["recording"]`` saying
    ``ok`` false, the error and how to repair the file, and a warning line on stderr.
    """

    name: str
    argv: tuple[str, ...]
    token: tuple[str, str] | None = None
    exit_timeout: float = 10.0
    records: str | None = None


@dataclass(frozen=True)
class RunResult:
    summary: dict
    mse: np.ndarray = field(repr=False)  # (steps+1, n), NaN where no estimate arrived
    estimates: np.ndarray = field(repr=False)  # (steps+1, n, Nm)
    truth: np.ndarray = field(repr=False)  # (steps+1, Nm)
    statuses: dict = field(default_factory=dict, repr=False)  # final status of each agent


class _Child:
    def __init__(self, name: str, argv: list[str], logdir: Path, env: dict):
        self.name = name
        self.argv = argv
        self.log_path = logdir / f"{name}.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True, env=env
        )
        self.expected_exit = False

    def poll(self) -> int | None:
        return self.proc.poll()

    def signal_group(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])

    def close(self) -> None:
        self._log.close()


class _Children:
    """The spawned processes; guarantees that :meth:`shutdown` leaves none behind."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.items: list[_Child] = []
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "warn")
        root = str(Path(__file__).resolve().parents[2])  # make `python -m itsobs_mesh...` work from anywhere
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.env = env

    def spawn(self, name: str, argv: list[str]) -> _Child:
        c = _Child(name, argv, self.logdir, self.env)
        self.items.append(c)
        return c

    def crashed(self) -> list[_Child]:
        """Children that exited although the run did not ask them to (extras may exit 0)."""
        out = []
        for c in self.items:
            rc = c.poll()
            if rc is not None and not c.expected_exit:
                out.append(c)
        return out

    def wait_all(self, timeout: float, items: Sequence[_Child] | None = None) -> bool:
        deadline = time.monotonic() + timeout
        for c in self.items if items is None else items:
            left = deadline - time.monotonic()
            try:
                c.proc.wait(max(left, 0.001))
            except subprocess.TimeoutExpired:
                return False
        return True

    def shutdown(self, grace: float = 3.0) -> None:
        """Bounded: wait ``grace`` s, SIGTERM every group, wait again, SIGKILL what is left, reap."""
        if not self.wait_all(grace):
            for c in self.items:
                c.signal_group(signal.SIGTERM)
            if not self.wait_all(grace):
                for c in self.items:
                    c.signal_group(signal.SIGKILL)
                self.wait_all(5.0)
        for c in self.items:
            # a child's own children (none today) would share its group: make sure the group is gone
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            c.close()


def _python() -> str:
    return sys.executable


def _command_argv(command: str) -> list[str]:
    """A child's command line: ``python -m itsobs_mesh COMMAND`` (the CLI parses its arguments)."""
    return [_python(), "-m", "itsobs_mesh", command]


WORKDIR_PREFIX = "itsobs-"
OWNER_FILE = "launcher.pid"
SETUP_FILE = "agent-setup.pkl"  # the agents' hand-over: scenario and design, pickled


def make_workdir(run_id: str, base: str | Path | None = None) -> Path:
    """A private (0700) work directory for one run, holding the launcher's pid (see :func:`clean_stale_workdirs`)."""
    workdir = Path(tempfile.mkdtemp(prefix=f"{WORKDIR_PREFIX}{run_id}-", dir=base))
    os.chmod(workdir, 0o700)
    (workdir / OWNER_FILE).write_text(str(os.getpid()))
    return workdir


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_workdirs(base: str | Path | None = None) -> list[Path]:
    """Remove the work directories that a killed launcher left (its pid is gone and its hand-over file is
    still there); a failed run's kept logs have no hand-over file and stay.  Returns what was removed."""
    removed = []
    root = Path(base or tempfile.gettempdir())
    for d in root.glob(f"{WORKDIR_PREFIX}*"):
        try:
            if not d.is_dir() or d.is_symlink() or d.stat().st_uid != os.getuid():
                continue
            pid = int((d / OWNER_FILE).read_text().strip())
        except (OSError, ValueError):
            continue
        if pid != os.getpid() and not _pid_alive(pid) and (d / SETUP_FILE).exists():
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


def run_scenario(
    scenario: str | Path,
    *,
    mode: str = "lockstep",
    steps: int | None = None,
    seed: int | None = None,
    run_id: str | None = None,
    design: object | None = None,
    zenoh_config: str | Path | None = None,
    connect: Sequence[str] = (),
    external: Sequence[str] = (),
    extra: Sequence[ExtraProcess] = (),
    progress: Callable[[codec.Progress], None] | None = None,
    join_timeout: float = 60.0,
    run_timeout: float | None = None,
    stall_timeout: float = 10.0,
    keep_logs: bool = False,
    on_ready: Callable[[dict], None] | None = None,
    topology: str = "router",
    on_started: Callable[[dict], None] | None = None,
    world_args: Sequence[str] = (),
    isolate: bool | None = None,
    fallback: bool = False,
    agent_nice: int = 0,
) -> RunResult:
    """Run ``scenario`` as a distributed system and return its result.

    ``design``: a ``Design`` object, a design file path (``load_design``), or None (the default
    design).  ``external``: AV ids the launcher does not spawn (started by hand with
    ``agent --connect``; their command lines are printed).  ``progress``: a callback receiving
    each :class:`codec.Progress` (the CLI draws its progress bar from it), None for quiet.
    ``run_timeout`` bounds the whole run (None: generous default from the scenario).
    ``on_started(info)`` is called once the launcher's session is open and before any child is
    spawned, ``on_ready(info)`` once every process has joined (just before ``ctl/start``); ``info``
    has ``run_id``, ``endpoints`` (the launcher's first; agents started by hand connect to it),
    ``workdir`` and, for ``on_ready``, the children's ``pids``.  ``world_args`` are appended to the world's
    command line (experiments: e.g. ``--catch-up-gap``, ``--deadline-fraction``).  ``isolate``: every
    agent runs its liar detector (``estimation/liars.py``), as ``simulate`` (None, the default: in a lockstep
    run, not in a realtime one — its forecast follows the fault state's deliveries, not the clock's misses; ``--no-isolate``;
    moving traffic has none and ignores it).
    ``fallback``: every agent runs alone while it hears too little (``estimation/fallback.py``, its
    ``DEFAULT_RULE``; opt-in: ``--fallback``).
    ``agent_nice``: the agents it spawns lower their CPU priority by this much (``process.lower_priority``;
    default 0; :data:`DEDICATED_HOST_AGENT_NICE` keeps a realtime run's clock on a host that runs nothing else).
    """
    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: expected one of {', '.join(MODES)}")
    if topology not in TOPOLOGIES:
        raise ValueError(f"topology {topology!r}: expected one of {', '.join(TOPOLOGIES)}")
    options = _RunSpec(
        scenario=Path(scenario),
        mode=mode,
        steps=steps,
        seed=seed,
        run_id=run_id,
        design=design,
        zenoh_config=zenoh_config,
        connect=tuple(connect),
        external=tuple(external),
        extra=tuple(extra),
        join_timeout=join_timeout,
        run_timeout=run_timeout,
        stall_timeout=stall_timeout,
        keep_logs=keep_logs,
        topology=topology,
        world_args=tuple(world_args),
        isolate=isolate,
        fallback=fallback,
        agent_nice=agent_nice,
    )
    return _Run(options, progress=progress, on_started=on_started, on_ready=on_ready).run()


@dataclass(frozen=True)
class _RunSpec:
    """:func:`run_scenario`'s arguments (checked there), as one value."""

    scenario: Path
    mode: str
    steps: int | None
    seed: int | None
    run_id: str | None
    design: object | None
    zenoh_config: str | Path | None
    connect: tuple[str, ...]
    external: tuple[str, ...]
    extra: tuple[ExtraProcess, ...]
    join_timeout: float
    run_timeout: float | None
    stall_timeout: float
    keep_logs: bool
    topology: str
    world_args: tuple[str, ...]
    isolate: bool | None = None  # every agent runs its liar detector (None: in lockstep; moving traffic ignores it)
    fallback: bool = False  # every agent runs alone while it hears too little (estimation/fallback.py)
    agent_nice: int = 0  # the agents lower their CPU priority by this (process.lower_priority)


class _Run:
    """One run of :func:`run_scenario`; each method is one stage of its life cycle (module docstring).

    :meth:`run` orders them: prepare the work directory and the network plan, open the session, declare
    (progress, liveliness, the fault coordinator, the launcher's token), spawn the world, the agents and
    the extras, wait for every join, start, supervise until the world is done, collect the result, and
    always shut down and clean up.
    """

    def __init__(self, spec: _RunSpec, *, progress, on_started, on_ready) -> None:
        if (
            spec.isolate is None
        ):  # the default: the liar detector in lockstep, not in realtime (docs/decisions/liars.md)
            spec = replace(spec, isolate=spec.mode != "realtime")
        if not isinstance(spec.agent_nice, int) or not 0 <= spec.agent_nice <= 19:
            raise ValueError(f"--agent-nice {spec.agent_nice!r}: expected an integer in 0..19")
        self.spec = spec
        self.on_progress = progress
        self.on_started = on_started
        self.on_ready = on_ready
        self.scn = load_scenario(spec.scenario)
        self.traffic = self.scn.traffic.kind == "sumo"
        if self.traffic and (spec.design is not None or spec.fallback):  # (the liar detector does not apply: ignored)
            raise ValueError(
                f"{spec.scenario}: traffic.kind: a moving-traffic run takes no --design or --fallback "
                "(its observer is the CI-diffusion filter, docs/design.md §9)"
            )
        self.steps = self.scn.steps if spec.steps is None else spec.steps
        self.run_id = spec.run_id or new_run_id(self.scn.name)
        self.keys = Keys(self.run_id)
        unknown = sorted(set(spec.external) - set(self.scn.av_ids))
        if unknown:
            raise ValueError(
                f"--external: {', '.join(unknown)} not AVs of {self.scn.name} ({', '.join(self.scn.av_ids)})"
            )
        self.spawned = [a for a in self.scn.av_ids if a not in set(spec.external)]
        self.launcher_id = f"l{os.getpid()}"
        self.latest: codec.Progress | None = None
        self.failed = True
        self.interrupted = False
        self.coord: FaultCoordinator | None = None
        self.av_argv: dict[str, list[str]] = {}
        self.av_child: dict[str, _Child] = {}
        self.extra_child: list[tuple[_Child, ExtraProcess]] = []
        self.restarts: dict[str, int] = {}
        self.recording_error: str | None = None  # the first failure of a non-critical (recording) extra

    # ------------------------------------------------------------------ the whole run
    def run(self) -> RunResult:
        self._prepare_workdir()
        self._plan_network()
        self.children = _Children(self.workdir)
        self.session = open_session(self.conf)
        try:
            self._declare()
            try:
                if self.on_started is not None:
                    self.on_started(self._info())
                self._spawn_world()
                self._spawn_agents()
                self._spawn_extras()
                self._announce_external()
                self._wait_for_joins()
                if self.on_ready is not None:
                    self.on_ready({**self._info(), "pids": {c.name: c.proc.pid for c in self.children.items}})
                self._start()
                self._supervise()
                result = self._collect()
                self.failed = False
                return result
            except KeyboardInterrupt:
                self.interrupted = True
                raise
            finally:
                self._undeclare()
        finally:
            self._clean_up()

    # ------------------------------------------------------------------ preparation
    def _prepare_workdir(self) -> None:
        """The private work directory with the agents' hand-over (scenario and design's parameters)."""
        design, scn = self.spec.design, self.scn
        clean_stale_workdirs()
        self.workdir = make_workdir(self.run_id)
        self.setup_file = self.workdir / SETUP_FILE
        self.result_file = self.workdir / "world.json"
        if self.traffic:  # moving traffic: the CI-diffusion observer needs no design (docs/design.md §9)
            self.params = None
            with open(self.setup_file, "wb") as f:
                pickle.dump(TrafficSetup.from_scenario(scn), f)
            return
        if design is None or hasattr(design, "params"):
            self.params = (
                design.params(scn, liars=self.spec.isolate)
                if design is not None
                else load_params(scn, liars=self.spec.isolate)
            )
        else:
            self.params = load_params(scn, design_file=design, liars=self.spec.isolate)
        rows = self.workdir / "forecast-rows.npz"  # the detector's nominal forecast, once for every agent
        have_rows = self.spec.isolate and write_forecast_rows(rows, self.params)
        with open(self.setup_file, "wb") as f:
            setup = AgentSetup.from_scenario(scn, self.params)
            setup = replace(
                setup,
                isolate=self.spec.isolate,
                fallback=self.spec.fallback,
                forecast_rows=str(rows) if have_rows else None,
            )
            pickle.dump(setup, f)

    def _plan_network(self) -> None:
        """Ports, the children's common arguments, the launcher's config and where others reach the run."""
        s = self.spec
        names = ["world", *(f"av-{a}" for a in self.spawned), *(e.name for e in s.extra)]
        self.ep = [f"tcp/127.0.0.1:{p}" for p in free_ports(1 + len(names))]
        self.common = ["--run", self.run_id, "--launcher", self.launcher_id]
        if s.zenoh_config is not None:
            self.common += ["--zenoh-config", str(s.zenoh_config)]
        # router topology without a config file: every child is a client of the launcher's router, or with
        # --connect of the given endpoints (a router that already runs), as is the launcher itself
        self.via_connect = s.topology == "router" and s.zenoh_config is None and bool(s.connect)
        if s.topology == "router" and s.zenoh_config is None:
            client_file = self.workdir / "client.json5"
            client_file.write_text(json.dumps(default_config(connect=list(s.connect) or [self.ep[0]], mode="client")))
            self.common += ["--zenoh-config", str(client_file)]
        if s.zenoh_config is not None:
            self.conf = make_config((), s.connect, s.zenoh_config)
            self.reach = _reachable_endpoints(self.conf)  # where status/inject and hand-started agents find the run
        elif self.via_connect:
            self.conf = make_config((), s.connect, mode="client")
            self.reach = list(s.connect)
        else:
            self.conf = make_config([self.ep[0]], s.connect, mode="router" if s.topology == "router" else "peer")
            self.reach = [self.ep[0]]
        self.remote_args = _remote_args(self.conf, s.zenoh_config, self.reach)

    def _net_args(self, i: int) -> list[str]:
        """Child i (1-based in ``ep``) listens on its own port and connects to all earlier ones."""
        s = self.spec
        if (s.zenoh_config is not None or s.topology == "router") and not s.connect:
            return []  # the config file says how to connect
        if self.via_connect:
            return []  # client.json5 says it
        if s.zenoh_config is None:  # the mesh: its own port, every earlier process (and the --connect endpoints)
            targets, out = [*s.connect, *self.ep[:i]], ["--listen", self.ep[i]]
        else:  # the config file's mode with these endpoints
            targets, out = list(s.connect), []
        for t in targets:
            out += ["--connect", t]
        return out

    def _info(self) -> dict:
        return {
            "run_id": self.run_id,
            "endpoints": self.reach,
            "remote_args": self.remote_args,
            "workdir": str(self.workdir),
        }

    # ------------------------------------------------------------------ the session's declarations
    def _declare(self) -> None:
        session, keys = self.session, self.keys
        self.prog_sub = session.declare_subscriber(keys.progress, self._on_progress_sample)
        self.live = Liveliness(session, keys, self._on_alive)
        ops = ProcessOps(
            kill=self._kill,
            pause=lambda av: self._av_proc(av).signal_group(signal.SIGSTOP),
            resume=lambda av: self._av_proc(av).signal_group(signal.SIGCONT),
            respawn=self._respawn,
        )
        coord = FaultCoordinator(self.scn, keys, session, self.live, ops, self.spec.mode)
        if self.traffic:  # the radio makes the links and the world tracks who sees whom (TrafficWorld)
            coord.base = Network(
                self.scn.av_ids, frozenset((u, v) for u in self.scn.av_ids for v in self.scn.av_ids if u != v)
            )
            coord.tracker = _NoAlarms()
        else:
            coord.certify = lambda net: topology_certificate(self.scn, self.params, net)
            coord.certificate = self.params.certificate
        self.coord = coord
        self.token = session.liveliness().declare_token(keys.alive("launcher", self.launcher_id))

    def _undeclare(self) -> None:
        if self.failed:
            try:
                self._put_control("stop")
            except Exception:
                pass
        self.token.undeclare()
        self.coord.close()
        self.live.close()
        self.prog_sub.undeclare()

    def _on_progress_sample(self, sample) -> None:
        try:
            p = codec.decode_progress(sample.payload.to_bytes())
        except codec.CodecError:
            return
        self.latest = p
        if self.coord is not None:
            self.coord.on_progress(p.step)
        if self.on_progress is not None:
            self.on_progress(p)

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        if self.coord is not None:
            self.coord.on_alive(role, ident, alive)

    def _put_control(self, command: str) -> None:
        put_reliably(self.session, self.keys.ctl(command), codec.encode_control(codec.Control(command)))

    # ------------------------------------------------------------------ the fault coordinator's process operations
    def _av_proc(self, av: str) -> _Child:
        if av not in self.av_child:
            raise FaultRequestError(f"AV {av} is not a process of this launcher (started with --external)")
        return self.av_child[av]

    def _kill(self, av: str) -> None:
        c = self._av_proc(av)
        c.expected_exit = True
        signal_child(c, signal.SIGKILL)

    def _respawn(self, av: str) -> None:
        self._av_proc(av)
        self.restarts[av] = self.restarts.get(av, 0) + 1
        self.av_child[av] = self.children.spawn(f"av-{av}-restart{self.restarts[av]}", [*self.av_argv[av], "--rejoin"])

    # ------------------------------------------------------------------ spawning
    def _spawn_world(self) -> None:
        s = self.spec
        wargs = [
            *_command_argv("world"),
            "--scenario",
            str(s.scenario),
            "--mode",
            s.mode,
            "--steps",
            str(self.steps),
            "--result",
            str(self.result_file),
            "--wait-start",
            "--stall-timeout",
            str(s.stall_timeout),
            "--join-timeout",
            str(s.join_timeout),
            *self.common,
            *self._net_args(1),
        ]
        if s.seed is not None:
            wargs += ["--seed", str(s.seed)]
        self.world = self.children.spawn("world", [*wargs, *s.world_args])

    def _spawn_agents(self) -> None:
        s = self.spec
        for i, a in enumerate(self.spawned, start=2):
            self.av_argv[a] = [
                *_command_argv("agent"),
                "--setup",
                str(self.setup_file),
                "--id",
                a,
                "--stall-timeout",
                str(s.stall_timeout),
                "--join-timeout",
                str(s.join_timeout + 30.0),
                *(["--nice", str(s.agent_nice)] if s.agent_nice else []),
                *self.common,
                *self._net_args(i),
            ]
            self.av_child[a] = self.children.spawn(f"av-{a}", self.av_argv[a])

    def _spawn_extras(self) -> None:
        s = self.spec
        for i, e in enumerate(s.extra, start=2 + len(self.spawned)):
            targets = list(s.connect) or (self.ep[:i] if s.topology == "mesh" else [self.ep[0]])
            argv = []
            for item in e.argv:
                if item == "{connect...}":
                    argv += [x for t in targets for x in ("--connect", t)]
                else:
                    argv.append(
                        item.format(
                            python=_python(),
                            run=self.run_id,
                            scenario=str(s.scenario),
                            listen=self.ep[i],
                            connect=",".join(targets),
                        )
                    )
            self.extra_child.append((self.children.spawn(e.name, argv), e))

    def _announce_external(self) -> None:
        design = self.spec.design
        for a in self.spec.external:
            command = agent_command(
                self.spec.scenario, a, self.run_id, self.remote_args, design if isinstance(design, str) else None
            )
            print(f"itsobs-mesh run: waiting for AV {a}: start it with\n  " + " ".join(command), file=sys.stderr)

    # ------------------------------------------------------------------ joining, starting, supervising
    def _wait_for_joins(self) -> None:
        s = self.spec
        core = {("world", "world"), *(("av", a) for a in self.scn.av_ids)}
        deadline = time.monotonic() + s.join_timeout
        while True:
            # a recorder that died before joining is not waited for (its failure is reported, the run goes on)
            alive = [e for c, e in self.extra_child if e.token and not (e.records and c.poll() is not None)]
            wanted = core | {e.token for e in alive}
            missing = self.live.wait_for(wanted, 0.1)
            if not missing:
                return
            self._note_recorder_exit()
            _raise_if_crashed(self.children)
            if time.monotonic() > deadline:
                raise RunError(
                    f"run {self.run_id}: not every process joined within {s.join_timeout:g} s; missing "
                    + ", ".join(f"{r}/{i}" for r, i in sorted(missing))
                )

    def _start(self) -> None:
        self._put_control("start")
        self.coord.started = True

    def _supervise(self) -> None:
        """Until the world reports done: crashes, fault requests, a repeated start, the run's time limit."""
        s, world = self.spec, self.world
        limit = (
            s.run_timeout
            if s.run_timeout is not None
            else (s.join_timeout + 30.0 + self.steps * (self.scn.dt * 1.5 if s.mode == "realtime" else 0.5))
        )
        t_end = time.monotonic() + limit
        last_start = time.monotonic()
        n_loop = 0
        while world.poll() is None:
            n_loop += 1
            if n_loop % 10 == 0:  # every 0.1 s: a waitpid per child at 100 Hz cost 3 % of a core at 32 AVs
                self._note_recorder_exit()
                _raise_if_crashed(self.children, skip=(world,))
            self.coord.poll()  # fault requests (inject, the world's schedule) and liveliness changes
            p = self.latest
            if p is None and time.monotonic() - last_start > 1.0:  # a start sent too early is repeated
                self._put_control("start")
                last_start = time.monotonic()
            if p is not None and p.done:
                break
            if time.monotonic() > t_end:
                raise RunError(f"run {self.run_id}: not done within {limit:.0f} s (at step {p.step if p else 0})")
            time.sleep(0.01)

    # ------------------------------------------------------------------ the end
    def _collect(self) -> RunResult:
        """Every agent's status, ``ctl/stop``, the children's exits, then the world's result."""
        coord, children, run_id = self.coord, self.children, self.run_id
        coord.poll()
        coord.done = True
        coord.resume_all()  # a paused AV must be able to exit
        statuses = query_status(self.session, self.keys, timeout=2.0)
        for c in children.items:
            c.expected_exit = True
        self._put_control("stop")
        extras = {id(c) for c, _ in self.extra_child}
        if not children.wait_all(10.0, [c for c in children.items if id(c) not in extras]):
            raise RunError(f"run {run_id}: children did not exit after ctl/stop")
        world = self.world
        if world.poll() != 0 or not self.result_file.exists():
            raise RunError(f"run {run_id}: the world exited with {world.poll()}:\n{world.tail()}")
        # the world's result first: whatever a recorder does from here on, it is kept
        result = _assemble(self.result_file, statuses, self.scn, self.params, self.spawned, self.spec.external)
        faults = coord.summary(result.mse, self.scn.av_ids, result.summary["steps"])
        if self.traffic:  # as simulate's: the world's alarms (blind AVs), its events and the faults, no phases
            s = result.summary
            faults["phases"], faults["alarms"] = [], s.pop("traffic_alarms")
            _at_world_steps(faults["events"], s.pop("fault_steps"))
            faults["events"] = sorted(s.pop("traffic_events") + faults["events"], key=lambda e: e["step"])
        result.summary.update(faults)
        result.summary["agent_nice"] = self.spec.agent_nice  # the spawned agents' CPU priority offset
        for c, e in self.extra_child:
            if e.records:
                self._finish_recorder(c, e)
                continue
            if not children.wait_all(e.exit_timeout, [c]):
                raise RunError(f"run {run_id}: {e.name} did not finish within {e.exit_timeout:g} s of ctl/stop")
            if c.poll() != 0:
                raise RunError(f"run {run_id}: {e.name} exited with {c.poll()}:\n{c.tail()}")
        recorders = [e for _, e in self.extra_child if e.records]
        if recorders:
            result.summary["recording"] = self._recording_summary(recorders[-1].records)
        return result

    # ------------------------------------------------------------------ the recorder: never critical
    def _note_recorder_exit(self) -> None:
        """A recording extra that exited during the run: its failure noted and warned about, the run goes on."""
        for c, e in self.extra_child:
            rc = c.poll()
            if e.records and rc is not None and not c.expected_exit:
                c.expected_exit = True
                if rc == 0:  # it saw the world's last step and closed its file
                    continue
                self._recording_failed(e, f"{e.name} exited with code {rc} during the run", c)

    def _finish_recorder(self, c: _Child, e: ExtraProcess) -> None:
        """After ``ctl/stop``: the recorder's own exit, bounded by ``exit_timeout`` (then it is killed)."""
        if self.children.wait_all(e.exit_timeout, [c]):
            if c.poll() != 0 and self.recording_error is None:
                self._recording_failed(e, f"{e.name} exited with code {c.poll()}", c)
            return
        c.signal_group(signal.SIGKILL)
        self.children.wait_all(5.0, [c])
        self._recording_failed(e, f"{e.name} did not finish within {e.exit_timeout:g} s of ctl/stop (killed)", c)

    def _recording_failed(self, e: ExtraProcess, error: str, c: _Child) -> None:
        if self.recording_error is not None:
            return
        last = c.tail(1) if (c.poll() or 0) > 0 else ""  # a Python error's last line; nothing for a signal
        self.recording_error = error + (f": {last}" if last else "")
        print(
            f"itsobs-mesh run: warning: recording {e.records} may be incomplete ({error}); the run goes on "
            f"and keeps its result; afterwards: itsobs-mesh recording repair {e.records}",
            file=sys.stderr,
            flush=True,
        )

    def _recording_summary(self, file: str) -> dict:
        if self.recording_error is None:
            return {"ok": True, "file": file}
        return {
            "ok": False,
            "file": file,
            "error": self.recording_error,
            "hint": f"itsobs-mesh recording repair {file}",
        }

    def _clean_up(self) -> None:
        """Every child gone, the session closed, the work directory removed (a failed run's logs kept)."""
        failed = self.failed
        try:
            self.children.shutdown(grace=3.0 if failed else 5.0)
        finally:
            self.session.close()
            if not self.spec.keep_logs and (self.interrupted or not failed):
                shutil.rmtree(self.workdir, ignore_errors=True)
            else:
                self.setup_file.unlink(missing_ok=True)  # the logs stay, the hand-over (the whole design) does not
                if failed:
                    print(f"itsobs-mesh run: logs of run {self.run_id} kept in {self.workdir}", file=sys.stderr)


def _at_world_steps(events: list[dict], in_force: list[dict]) -> None:
    """A moving-traffic run's fault events at the step the world's ticks first applied each fault
    (``traffic_world_node.py``: a live fault can take effect after the step the coordinator announced);
    matched in order by their text."""
    for f in in_force:
        for e in events:
            if e["event"] == f["event"] and not e.get("_matched"):
                e["step"], e["_matched"] = f["step"], True
                break
    for e in events:
        e.pop("_matched", None)


class _NoAlarms:
    """The coordinator's alarm tracker on a moving-traffic run: none (the world raises them, per step)."""

    alarms: list = []

    def open(self) -> list:
        return []

    def update(self, step: int, network) -> tuple[list, list]:
        return [], []


def _raise_if_crashed(children: _Children, skip: Sequence[_Child] = ()) -> None:
    for c in children.crashed():
        if c in skip:
            continue
        if c.name not in ("world",) and not c.name.startswith("av-") and c.poll() == 0:
            c.expected_exit = True  # a one-shot extra process that finished
            continue
        raise RunError(f"{c.name} exited unexpectedly with code {c.poll()}:\n{c.tail()}")


def _assemble(result_file: Path, statuses: dict, scn: Scenario, params, spawned, external) -> RunResult:
    summary = json.loads(result_file.read_text())
    data = np.load(result_file.with_suffix(".npz"))
    steps = max(summary["steps"], 1)
    delivered = 0
    for av, row in summary["per_av"].items():
        st = statuses.get(av, {})
        row["deadline_misses"] = st.get("deadline_misses")
        row["decode_errors"] = st.get("decode_errors")
        row["received"] = st.get("received")
        row["late"] = st.get("late")
        row["stalls"] = st.get("stalls")  # lockstep: live neighbours given up on after --stall-timeout
        row["miss_steps"] = [st.get("miss_first"), st.get("miss_last")] if st.get("miss_first") is not None else None
        if st.get("received") is not None:
            delivered += st["received"]
    n = len(scn.av_ids)
    summary.update(
        {
            "agents_reporting": sorted(statuses),
            "deliveries_per_step": delivered / steps,
            # moving traffic: the arcs the radio can make (every ordered pair of AVs)
            "arcs": n * (n - 1) if params is None else int(params.hears.sum() - params.n),
            "n_avs": n,
            "external": list(external),
            "spectral_radius": None if params is None else params.certificate,
            # as simulate's: {av: {neighbour: steps its estimate was (partly) not used}} (gate.py)
            "gate_flags": {av: st["gate_flags"] for av, st in sorted(statuses.items()) if st.get("gate_flags")},
            # as simulate's: who isolated (suspected) whom from which step (estimation/liars.py)
            **_verdicts(statuses, scn),
            # as simulate's: the spans each agent ran alone (estimation/fallback.py)
            "fallback": _fallback_spans(statuses, scn),
        }
    )
    return RunResult(summary, data["mse"], data["estimates"], data["truth"], statuses)


def _fallback_spans(statuses: dict[str, dict], scenario: Scenario) -> list[dict]:
    """The agents' spans alone in simulate's order (start step, then AV order)."""
    out = [dict(r, av=av) for av, st in statuses.items() for r in st.get("fallback") or ()]
    return sorted(out, key=lambda r: (r["start_step"], scenario.av_ids.index(r["av"])))


def _verdicts(statuses: dict[str, dict], scenario: Scenario) -> dict:
    """The agents' liar-detector verdicts in simulate's shape (``isolated``, ``suspected``, ``liars``,
    ``liar_records``)."""
    from itsobs_mesh.sim.liar_report import liar_records, liars_named

    out: dict[str, list] = {"isolated": [], "suspected": []}
    verdicts = []
    for av, st in sorted(statuses.items()):
        for field_name in out:
            for r in st.get(field_name) or ():
                if isinstance(r, dict):
                    name = "isolated" if field_name == "isolated" else "suspected"
                    out[field_name].append({"step": r["step"], "av": av, name: r["isolated"]})
                    verdicts.append((r["step"], av, r["isolated"]))
    for rows in out.values():
        rows.sort(key=lambda r: (r["step"], r["av"]))
    kept = [(r["step"], r["av"], r["suspected"]) for r in out["suspected"]]
    return {**out, "liars": liars_named(verdicts, kept), "liar_records": liar_records(scenario, *out.values())}


def topology_certificate(scenario: Scenario, params, net) -> float:
    """The spectral radius of the error dynamics of ``params``' weights and gains on ``net`` (a faulted
    topology: weights renormalised on the surviving arcs, dead AVs left out) — ≥ 1 when an HDV is lost."""
    from itsobs_mesh.analysis.decomposition import hdv_blocks
    from itsobs_mesh.design import block_spectral_radius

    blocks = hdv_blocks(scenario, params.W, net)
    return max((block_spectral_radius(b, params.K[:, h]) for h, b in enumerate(blocks)), default=0.0)


def _remote_args(conf, zenoh_config: str | Path | None, reach: Sequence[str]) -> list[str]:
    """How ``status``/``inject`` (and an agent started by hand) reach the run: with a client config, that
    config (it names the router and any credentials); else the endpoint the launcher listens on."""
    if zenoh_config is None:
        return ["--connect", reach[0]]
    try:
        mode = json.loads(conf.get_json("mode"))
    except Exception:
        mode = None
    tcp = [e for e in reach if e.startswith("tcp/")]
    if mode in ("peer", "router") and tcp:
        return ["--connect", tcp[0]]
    return ["--zenoh-config", str(zenoh_config)]


def _reachable_endpoints(conf) -> list[str]:
    """The endpoints a process of the run listens on or connects to, by a config (listen first)."""
    out = []
    for key in ("listen/endpoints", "connect/endpoints"):
        try:
            eps = json.loads(conf.get_json(key))
        except Exception:
            eps = None
        if isinstance(eps, dict):  # per-mode endpoints: {router: [...], peer: [...], client: [...]}
            eps = [e for v in eps.values() if isinstance(v, list) for e in v]
        out += [e for e in eps or () if isinstance(e, str)]
    return out or ["(see the Zenoh config)"]


def agent_command(
    scenario: str | Path, av: str, run_id: str, remote_args: Sequence[str], design: str | None = None
) -> list[str]:
    """The ``itsobs-mesh agent …`` command line that joins AV ``av`` to a run by hand."""
    argv = ["itsobs-mesh", "agent", "--scenario", str(scenario), "--id", av, "--run", run_id, *remote_args]
    if design is not None:
        argv += ["--design", str(design)]
    return argv


# --------------------------------------------------------------------------- the run command


@dataclass(frozen=True)
class RunOptions:
    """What ``itsobs-mesh run`` is asked to do; :func:`launch` runs it (see :func:`run_scenario`)."""

    scenario: str
    mode: str = "lockstep"
    steps: int | None = None
    seed: int | None = None
    run_id: str | None = None
    design: str | None = None  # a design file (default: the default design)
    endpoints: Endpoints = Endpoints()  # --connect / --zenoh-config (no --listen: the launcher picks ports)
    external: tuple[str, ...] = ()
    topology: str = "router"
    record: str | None = None  # a Rerun file written by a recorder process
    join_timeout: float = 60.0
    quiet_zenoh: bool = False  # Zenoh logs to stdout: keep a JSON report there parseable
    isolate: bool | None = None  # every agent runs its liar detector (None: in lockstep; moving traffic ignores it)
    fallback: bool = False  # every agent runs alone while it hears too little (estimation/fallback.py)
    agent_nice: int = 0  # the agents lower their CPU priority by this (run_scenario)


def launch(
    options: RunOptions,
    *,
    on_started: Callable[[dict], None] | None = None,
    progress: Callable[[codec.Progress], None] | None = None,
) -> RunResult:
    """Run ``options`` as ``itsobs-mesh run`` does: SIGINT and SIGTERM stop it like Ctrl-C
    (KeyboardInterrupt); RunError (or ValueError, OSError) if it could not complete."""
    o = options
    setup_logging()
    if not o.quiet_zenoh:
        import zenoh

        zenoh.init_log_from_env_or("warn")

    def on_term(signum, _frame):
        raise KeyboardInterrupt

    extra = []
    if o.record:
        from itsobs_mesh.runtime.recorder_node import launcher_extra

        Path(o.record).parent.mkdir(parents=True, exist_ok=True)
        extra.append(launcher_extra(o.record))
    old = signal.signal(signal.SIGTERM, on_term)
    # a launcher started from a non-interactive shell's background job inherits SIGINT ignored, and
    # Python then never raises KeyboardInterrupt: Ctrl-C (or kill -INT) would leave the run going
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return run_scenario(
            o.scenario,
            mode=o.mode,
            steps=o.steps,
            seed=o.seed,
            run_id=o.run_id,
            design=o.design,
            zenoh_config=o.endpoints.config_file,
            connect=o.endpoints.connect,
            external=o.external,
            progress=progress,
            join_timeout=o.join_timeout,
            topology=o.topology,
            on_started=on_started,
            extra=extra,
            isolate=o.isolate,
            fallback=o.fallback,
            agent_nice=o.agent_nice,
        )
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)


EXIT_DIVERGED = 3  # an AV's error diverged (README "Exit codes")
EXIT_OVERLOADED = 4  # realtime: the world could not hold its clock (README "Exit codes")
OVERLOAD_FRACTION = 0.05  # more than this fraction of a realtime run's ticks late by over dt/2: overloaded


def run_verdict(summary: dict, mse) -> tuple[int, list[str]]:
    """The run's exit code and the lines saying why it is not 0; fills ``summary["diverged"]`` and
    ``summary["overloaded"]``.  Overload wins: a world behind its clock makes every error meaningless;
    then divergence; then a liar (``sim/liar_report.liar_verdict``: 6 still used, 5 isolated)."""
    from itsobs_mesh.sim.liar_report import liar_verdict
    from itsobs_mesh.sim.metrics import diverged_before_end, diverged_text, last_phase_unbounded

    diverged = last_phase_unbounded(summary.get("phases") or [])  # as simulate's (sim/simulate.py)
    av_events = [(e["step"], e.get("kind"), e.get("target")) for e in summary.get("events") or ()]
    earlier = diverged_before_end(summary.get("phases") or [], summary.get("alarms") or [], av_events)
    summary["diverged_earlier"] = earlier
    steps = max(int(summary.get("steps") or 0), 1)
    late = int(summary.get("world_overruns") or 0)
    overloaded = summary.get("mode") == "realtime" and late > OVERLOAD_FRACTION * steps
    summary["diverged"], summary["overloaded"] = diverged, overloaded
    code, lines = liar_verdict(summary.get("liar_records") or [])
    if diverged or earlier:
        lines.append(diverged_text(diverged, summary.get("phases") or [], earlier, EXIT_DIVERGED))
        code = EXIT_DIVERGED
    if overloaded:
        spans = ", ".join(f"{a}–{b}" for a, b in summary.get("world_overrun_spans", [])[:10])
        lines.append(
            f"OVERLOADED: the world was late by more than dt/2 on {late} of {steps} ticks (steps {spans}"
            f"{' …' if len(summary.get('world_overrun_spans', [])) > 10 else ''}) (exit {EXIT_OVERLOADED})"
        )
        code = EXIT_OVERLOADED
    return code, lines
