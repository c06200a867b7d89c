"""The world of a moving-traffic run, one step at a time: SUMO truth, faults, radio, range readings,
trackability and redundancy — everything but the AVs' filters.

:class:`TrafficWorld` is what ``traffic/simulate.py`` steps in-process, and what a world process
would step to tell each AV which arcs deliver and what it read (docs/design.md §9): one
implementation, so a distributed run can equal ``simulate``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from itsobs_mesh.delivery import DeliveryRule
from itsobs_mesh.faults import FaultState
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario, ScenarioError
from itsobs_mesh.traffic.radio import allowed_pairs, arcs_in_range, delivering_arcs
from itsobs_mesh.traffic.sensing import SensorNoise, readings, sensed, sensing_plan
from itsobs_mesh.traffic.sumo import SumoSource, TrafficStep
from itsobs_mesh.traffic.timeline import Redundancy, Trackability


@dataclass(frozen=True)
class WorldStep:
    """One step of the world: who is active, which arcs delivered, what every AV read."""

    k: int
    snap: TrafficStep = field(repr=False)
    active: frozenset[str]
    active_mask: np.ndarray = field(repr=False)  # (n,) bool, the scenario's AV order
    delivered: frozenset[tuple[str, str]]
    senders: dict[int, list[int]] = field(repr=False)  # AV index -> sorted indices of the AVs it heard
    live_existing: frozenset[tuple[str, str]] = field(repr=False)  # arcs in range, not blocked, between active AVs
    reads: np.ndarray = field(repr=False)  # (n, N) bool
    readings: np.ndarray = field(repr=False)  # (n, N, p), NaN where not read
    trackable: np.ndarray = field(repr=False)  # (n, N) bool
    kappa: tuple[int, int] = (0, 0)
    events: tuple[str, ...] = ()  # this step's events (faults, road entries, alarms)


class TrafficWorld:
    """Steps a ``[traffic] kind = "sumo"`` scenario's world; a context manager (it holds SUMO)."""

    def __init__(self, scenario: Scenario, seed: int, *, defer_redundancy: bool = False):
        self.scenario, self.seed = scenario, seed
        self.av_ids, self.hdv_ids = scenario.av_ids, scenario.hdv_ids
        n, N = len(self.av_ids), len(self.hdv_ids)
        model = scenario.motion_model()
        try:
            self.plan = sensing_plan(scenario)
        except ValueError as exc:
            raise ScenarioError(scenario.source, "av", str(exc)) from None
        self.p = len(self.plan.indices)
        self.sigma = np.nan_to_num(self.plan.sigma, nan=1.0)  # (n, N)
        self.pos_idx = list(model.position_indices)
        self.allowed = allowed_pairs(scenario)
        self.base = Network(self.av_ids, frozenset((u, v) for u in self.av_ids for v in self.av_ids if u != v))
        self.schedule: dict[int, list] = {}
        for f in scenario.faults:
            self.schedule.setdefault(f.at, []).append(f)
        self.deadline_ms = scenario.dt * 1000.0
        dt = scenario.dt
        self.track = Trackability(
            self.av_ids,
            self.hdv_ids,
            horizon=int(round(scenario.traffic.horizon / dt)),
            alarm_after=int(round(scenario.traffic.alarm_after / dt)),
        )
        self.red = Redundancy(self.av_ids, self.hdv_ids)
        # a realtime world process has no time for κ at every tick: it keeps the inputs and computes the
        # same Redundancy after the run (redundancy()); WorldStep.kappa is then (0, 0)
        self.defer_redundancy = defer_redundancy
        self._red_inputs: list[tuple[frozenset, frozenset, np.ndarray]] = []
        self.noise = SensorNoise(seed, (n, N, self.p))
        self.state = FaultState()
        self.events: list[tuple[int, str]] = []
        self.gone: set[str] = set()
        self.src = SumoSource(scenario, seed)
        self.index = {a: i for i, a in enumerate(self.av_ids)}
        self.k = 0
        self._first = 0
        self._snap: TrafficStep | None = None
        self._noise: np.ndarray | None = None

    def step(self, faults: DeliveryRule | None = None) -> WorldStep:
        """The next step: :meth:`advance` then :meth:`resolve` (``faults``: see there)."""
        self.advance()
        return self.resolve(faults)

    def advance(self) -> TrafficStep:
        """The fault-independent half of the next step: the scenario's own fault schedule, SUMO's step (its
        road events) and the step's sensor noise.  A world process does it ahead, while the AVs work."""
        k = self.k = self.k + 1
        self._first = len(self.events)
        for f in self.schedule.get(k, []):
            self.state = self.state.apply(f, self.base)
            self.events.append((k, f.describe()))
        snap = self.src.step()
        for name in snap.entered:
            self.events.append((k, f"{name} entered the road"))
        for name in snap.left:
            self.events.append((k, f"{name} left the road"))
            if name in self.av_ids:
                self.gone.add(name)  # an AV that leaves is handled like a kill
        self._snap, self._noise = snap, self.noise.draw()
        return snap

    def resolve(self, faults: DeliveryRule | None = None) -> WorldStep:
        """The rest of the step :meth:`advance` began: who is active, which arcs deliver, what every AV
        reads, trackability and κ.  ``faults``: the fault state in force at this step (a world process's
        view of the run's faults, ``runtime/fault_view.ArcFaults``: its ``silent`` AVs are dead or
        paused); None: the scenario's own schedule, as ``simulate`` applies it."""
        k, snap = self.k, self._snap
        sc, av_ids = self.scenario, self.av_ids
        if faults is None:
            state, silent = self.state, self.state.dead | self.state.paused
        else:
            state, silent = faults, faults.silent
        on_road = set(snap.av_position) - self.gone
        # a silent (dead or paused) AV's radio and sensors are off: no arc of it delivers, it reads nothing
        active = frozenset(a for a in on_road if a not in silent)
        active_mask = np.array([a in active for a in av_ids])
        positions = {a: snap.av_position[a] for a in active}
        in_range = arcs_in_range(positions, sc.radio, self.allowed)
        # positions hold only the active AVs: every arc is between active ones; with no arc fault in force
        # (the common case) the delivery rule passes every arc, and is not asked arc by arc
        arc_faults = bool(state.down or state.partitions or state.loss or state.delay_ms)
        existing = {a: d for a, d in in_range.items() if not state.arc_blocked(a)} if arc_faults else in_range
        radio = delivering_arcs(existing, sc.radio, self.seed, k)
        delivered = (
            frozenset(a for a in radio if state.delivered(a, k, self.seed, self.deadline_ms)) if arc_faults else radio
        )
        hdv_pos = snap.hdv_position(tuple(self.pos_idx))
        reads = sensed(self.plan, positions, hdv_pos, snap.hdv_present) & active_mask[:, None]
        Y = readings(self.plan, snap.hdv_truth, reads, self._noise)
        trackable, raised, cleared = self.track.update(k, delivered, reads, active_mask, snap.hdv_present)
        self.events.extend((k, f"alarm: {a.describe()}") for a in raised)
        self.events.extend((k, f"alarm cleared: {a.av} sees {a.hdv} again") for a in cleared)
        live_existing = frozenset(existing)
        if self.defer_redundancy:
            last = self._red_inputs[-1] if self._red_inputs else None
            if last is not None and last[0] == live_existing:
                live_existing = last[0]  # one object per topology: the kept inputs stay small
            self._red_inputs.append((live_existing, active, reads))
            kappa = (0, 0)
        else:
            kappa = self.red.update(live_existing, active, reads)
        senders: dict[int, list[int]] = {i: [] for i in range(len(av_ids))}
        index = self.index
        for u, v in delivered:
            senders[index[v]].append(index[u])
        for js in senders.values():
            js.sort()
        return WorldStep(
            k,
            snap,
            active,
            active_mask,
            delivered,
            senders,
            live_existing,
            reads,
            Y,
            trackable,
            kappa,
            tuple(e for _, e in self.events[self._first :]),
        )

    def redundancy(self) -> Redundancy:
        """The run's Redundancy so far (with ``defer_redundancy``, computed now from the kept inputs)."""
        for args in self._red_inputs:
            self.red.update(*args)
        self._red_inputs.clear()
        return self.red

    def close(self) -> None:
        self.src.close()

    def __enter__(self) -> "TrafficWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
