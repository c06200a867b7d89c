"""The world process of a moving-traffic run: SUMO, the radio and the range sensors over Zenoh.

:class:`TrafficWorldProcess` is :class:`~itsobs_mesh.runtime.world_node.WorldProcess` (the same clock,
barrier, fault schedule, progress and status) stepping :class:`itsobs_mesh.traffic.world.TrafficWorld`,
the world ``simulate`` steps (docs/design.md §9).  Per step k it advances SUMO ahead, while the AVs
work on k−1; at the tick it resolves the step under the run's fault state in force at k (the
coordinator's, scheduled and live faults alike) and sends each AV a :class:`codec.TrafficTick`: whether
it is on the road, the senders whose message of k reaches it, and its range readings.  An AV that left
the road is never active again (a kill); an HDV that left is no longer scored.

Score: every AV's :class:`codec.BeliefMessage` of step k carries its posterior of k−1; the world scores
it against the truth of k−1 when the AV took step k−1 (and the finals, the last step), into the
arrays ``traffic/simulate.Score`` summarises for ``simulate`` — one implementation of the score.  The
posterior of an AV's last step before a kill, pause or restart is left unscored, by simulate's rule
(``traffic/simulate.py``): its next message is the one that would carry it, and a killed or replaced
process never sends it (a resumed one does, late).  A restarted AV's first message carries its initial
belief, not a posterior: it says so (``BeliefMessage.fresh``) and is not scored.

Faults: a live fault (``inject``) reaches the world on ``ctl/fault`` while it runs, so the step it takes
effect from is the first tick the world resolves under it, which can be later than the ``at`` the
coordinator announced; the world reports that step (``fault_steps``) and the launcher gives it to the
fault's event, so the run's events say where each fault took effect (docs/design.md §9).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.agent.traffic import TrafficSetup
from itsobs_mesh.runtime.fault_view import ArcFaults, is_fault_control
from itsobs_mesh.runtime.fault_wire import FaultRequestError, fault_from_control
from itsobs_mesh.runtime.keys import CTL_FAULT_STATE
from itsobs_mesh.runtime.world_node import WorldProcess
from itsobs_mesh.traffic.simulate import Score
from itsobs_mesh.traffic.world import TrafficWorld, WorldStep

log = logging.getLogger("itsobs_mesh.world")


class TrafficWorldProcess(WorldProcess):
    """The world process of a ``[traffic] kind = "sumo"`` scenario (see the module docstring)."""

    def _init_world(self) -> None:
        sc, steps, n = self.scenario, self.steps, self.n
        self.shape = TrafficSetup.from_scenario(sc).shape  # (N, m, p)
        N, m, _ = self.shape
        self.tw = TrafficWorld(sc, self.seed, defer_redundancy=True)  # κ after the run, off the clock
        self.tw.schedule = {}  # its faults come from the run's fault state (resolve's argument)
        self.pos_idx = list(self.tw.pos_idx)
        self.dim = N * m
        self.err = np.full((steps + 1, n, N), np.nan)  # traffic/simulate.Score's convention
        self.est = np.full((steps + 1, n, N, len(self.pos_idx)), np.nan)  # every scored position estimate
        self.truth = np.full((steps + 1, N, m), np.nan)
        self.active = np.zeros((steps + 2, n), dtype=bool)
        self.present = np.zeros((steps + 1, N), dtype=bool)
        self.trackable = np.zeros((steps + 1, n, N), dtype=bool)
        # the AVs a tick's fault state kills, stops or restarts: their posterior of the step before is not scored
        self.silenced = np.zeros((steps + 2, n), dtype=bool)
        self._fault_text: dict[int, str] = {}  # seq of a fault control seen -> its fault's text
        self._seq_in_force = -1
        self.fault_steps: list[dict] = []  # {step, seq, event}: the tick each fault first took effect at
        self.nees_sum, self.nees_count = 0.0, 0
        self.last_step: WorldStep | None = None
        # with a recorder in the run: each step's world and vehicles, until its snapshot is sent
        self._frames: dict[int, tuple[WorldStep, tuple]] = {}
        self._truth_pub = None
        self._unscored: list[tuple[int, int, codec.BeliefMessage]] = []  # (AV, step, message) not yet scored
        self._score_lock = threading.Lock()

    def close(self) -> None:
        self.tw.close()

    # ----------------------------------------------------------------- the AVs' messages: the score
    def _decode(self, payload: bytes, av: str) -> codec.BeliefMessage:
        N, m, p = self.shape
        return codec.decode_belief_message(payload, sender=av, hdvs=N, m=m, p=p)

    def _record(self, key: str, leaf: str, payload: bytes) -> None:
        """Decoded (and so checked) on arrival; scored later, in batches, by :meth:`_flush_scores`: on Zenoh's
        thread the score of 32 messages a step held the GIL against the tick fan-out."""
        got = self._admit(key, leaf, payload)
        if got is None:
            return
        av, b = got
        s = b.step
        i = self.idx[av]
        if leaf == "final":
            with self.cond:
                early, again = not self.finals_open, av in self.finals
            if early:
                self._bad(key, "a final before the run's last tick")
                return
            if again:
                return  # a final is scored once
            with self.cond:
                self._unscored.append((i, s - 1, b))
            self._flush_scores()
            with self.cond:  # scored before it counts as in: the last snapshots follow the finals
                self.finals.add(av)
                self.cond.notify_all()
            return
        with self.cond:
            self._unscored.append((i, s - 1, b))
            self._count_in(av, s)

    def _flush_scores(self) -> None:
        """Score every posterior received since the last call (:meth:`_score`), whichever thread calls."""
        with self._score_lock:
            with self.cond:
                batch, self._unscored = self._unscored, []
            if batch:
                self._score(batch)

    def _score(self, batch: list[tuple[int, int, codec.BeliefMessage]]) -> None:
        """AV i's posterior of step k, for each (i, k, message) of ``batch`` of an AV that took step k: position
        errors, estimates and NEES (simulate's ``traffic/simulate._score``, which a lockstep run equals), every
        block of the batch in one inverse.  A (k, i) already scored (a message repeated) keeps its first."""
        seen, rows = set(), []
        for i, k, b in batch:
            if k < 1 or b.fresh or not self.active[k, i] or self.silenced[k + 1, i] or (k, i) in seen:
                continue
            if np.isfinite(self.err[k, i]).any() or np.isinf(self.err[k, i]).any():
                continue
            seen.add((k, i))
            rows.append((i, k, b))
        if not rows:
            return
        ii = np.array([r[0] for r in rows])
        kk = np.array([r[1] for r in rows])
        info = np.stack([r[2].info for r in rows])  # (n, N, m, m), symmetric by the codec's layout
        vec = np.stack([r[2].vec for r in rows])
        known = np.stack([r[2].known for r in rows])
        mean = np.full(vec.shape, np.nan)
        if known.any():
            mean[known] = np.einsum("hab,hb->ha", np.linalg.inv(info[known]), vec[known])  # Belief's mean
        truth, present = self.truth[kk], self.present[kk]
        pos = self.pos_idx
        d = mean[:, :, pos] - truth[:, :, pos]
        e = np.where(known, np.sqrt((d**2).sum(axis=2)), np.inf)
        ok = present & known
        full = mean[ok] - truth[ok]
        nees = np.einsum("ha,hab,hb->h", full, info[ok], full) / full.shape[1] if ok.any() else np.zeros(0)
        with self.cond:
            self.err[kk, ii] = np.where(present, e, np.nan)
            self.est[kk, ii] = np.where(present[:, :, None], mean[:, :, pos], np.nan)
            self.nees_sum += float(nees.sum())
            self.nees_count += int(ok.sum())

    # ----------------------------------------------------------------- the clock
    def _prepare_step(self):
        """SUMO's step k (and its sensor noise) ahead of its tick; the rest waits for k's fault state."""
        snap = self.tw.advance()
        return snap.k, snap

    def _publish(self, prepared, sensor_pubs, truth_pub) -> None:
        k, _snap = prepared
        timeline = self.faults.timeline
        faults = timeline.state_at(k) if timeline.seq >= 0 else ArcFaults()
        in_force = self._note_faults_in_force(k, timeline.seq)
        # before the tick goes out: its AV's message of k (the posterior of k−1) may follow at once
        self.silenced[k] = [a in faults.silent or (a, k) in faults.fresh for a in self.ids]
        w = self.tw.resolve(faults)
        self.last_step = w
        self._truth_pub = truth_pub
        if self.live is not None and self.live.present("recorder"):
            self._frames[k] = (w, self.tw.src.vehicles(), in_force)
        self.truth[k] = w.snap.hdv_truth
        self.present[k] = w.snap.hdv_present
        self.trackable[k] = w.trackable
        self.active[k] = w.active_mask
        ids, now, seq, sigma = self.ids, time.time(), timeline.seq, self.tw.sigma
        skipped = self._skipped(k)
        receivers: dict[int, list[int]] = {i: [] for i in range(len(ids))}
        for i, js in w.senders.items():
            for j in js:
                receivers[j].append(i)
        sensors = {}
        for i, a in enumerate(ids):
            if w.active_mask[i]:
                tick = codec.TrafficTick(
                    True,
                    tuple(ids[j] for j in w.senders[i]),
                    w.readings[i],
                    sigma[i],
                    tuple(ids[j] for j in sorted(receivers[i])),
                )
            else:
                tick = codec.TrafficTick(False)
            r = codec.SensorReading(k, a, self.steps, None, now, self.deadline_ms, seq, skipped, tick)
            sensors[a] = codec.encode_sensor(r)
        if k == self.steps:
            with self.cond:
                self.finals_open = True  # before the fan-out: an AV's final can only follow its last tick
        t0 = time.monotonic()
        for a, pub in sensor_pubs.items():
            pub.put(sensors[a])
        took = time.monotonic() - t0
        self.fanout_max_s = max(self.fanout_max_s, took)
        if self.mode == "realtime" and took > 0.25 * self.scenario.dt and len(self.fanout_slow) < 1000:
            self.fanout_slow.append(k)
        with self.cond:
            self.k = k
        self._flush_scores()  # after the fan-out, on the clock's thread
        # the lockstep barrier of step k−1 is behind us: every posterior of k−2 has arrived
        self._send_snapshot(k - 2)

    def _on_ctl(self, sample) -> None:
        """As the world's, and the text of every fault control, for the step it takes effect at.  The text is
        kept first: once the world's handler has applied the fault, the next tick may resolve under it, and a
        fault whose text was not there yet went into neither ``fault_steps`` nor the recording (seen once,
        under load: a live link-down missing from the recording)."""
        try:
            c = codec.decode_control(sample.payload.to_bytes())
        except codec.CodecError:
            c = None  # counted by the world's own handler
        seq = None if c is None else c.args.get("seq")
        if c is not None and is_fault_control(c) and c.command != CTL_FAULT_STATE and isinstance(seq, int):
            try:
                text = fault_from_control(codec.Control(c.command, _fault_args(c.args)), self.scenario, 0).describe()
            except (FaultRequestError, ValueError, TypeError):
                text = c.command
            with self.cond:
                self._fault_text.setdefault(seq, text)
        super()._on_ctl(sample)

    def _note_faults_in_force(self, k: int, seq: int) -> tuple[str, ...]:
        """Every fault whose state a tick of step k first resolves under (``fault_steps``): their texts."""
        if seq <= self._seq_in_force:
            return ()
        with self.cond:
            texts = {**self.faults.applied_seq, **self._fault_text}  # the scheduled ones, and what ctl/fault said
            new = [(s, texts[s]) for s in sorted(texts) if self._seq_in_force < s <= seq]
            self.fault_steps.extend({"step": k, "seq": s, "event": text} for s, text in new)
        self._seq_in_force = seq
        return tuple(text for _, text in new)

    def _send_snapshot(self, k: int) -> None:
        """Step k for the recorder (``codec.TrafficSnapshot`` on ``world/truth``), if one records the run."""
        frame = self._frames.pop(k, None)
        if frame is None or self._truth_pub is None:
            return
        w, vehicles, faults = frame
        with self.cond:
            err, est, active = self.err[k].copy(), self.est[k].copy(), self.active[k].copy()
        # κ of the step for the map's plot, only while recording: cached per topology, 6.8 ms of CPU per step
        # on dense-32, 0.1 ms on the merge (docs/decisions/traffic-runtime.md)
        kappa = self.tw.red.kappa(w.live_existing, w.active)
        events = faults + w.events  # simulate's order: the step's faults first
        snap = codec.TrafficSnapshot(
            k, vehicles, tuple(sorted(w.delivered)), active, w.reads, w.trackable, err, est, events, kappa
        )
        try:
            self._truth_pub.put(codec.encode_traffic_snapshot(snap))
        except Exception as exc:  # the session closing under us: the recording is not the run's result
            log.debug("world: snapshot of step %d not sent: %s", k, exc)

    def _waiting(self, k: int) -> list[str]:
        """The lockstep barrier waits only for the AVs that take step k, or took step k−1 (their message of k
        carries that posterior: an AV that just left the road, say)."""
        sends = self.active[k] | self.active[k - 1]
        return [a for a in super()._waiting(k) if sends[self.idx[a]]]

    def _collect_finals(self, timeout: float = 5.0) -> None:
        """After the last step, every AV that took it sends its final (an idle one's is not waited for)."""
        if self.mode == "realtime":
            self.stop.wait(self.scenario.dt)
            self._drain()
        deadline = time.monotonic() + timeout
        last = self.active[self.steps]
        with self.cond:
            while True:
                present = self.live.present("av")
                missing = [a for i, a in enumerate(self.ids) if last[i] and a in present and a not in self.finals]
                left = deadline - time.monotonic()
                if not missing or left <= 0 or self.exit_reason:
                    break
                self.cond.wait(min(left, 0.1))
        self._drain()  # the last steps' messages that came while it waited
        self._flush_scores()
        for k in sorted(self._frames):  # the last steps' posteriors (the finals) are in
            self._send_snapshot(k)
        self.tw.redundancy()  # κ of every step, deferred off the clock: before the world reports done

    # ----------------------------------------------------------------- reports
    def mse_series(self) -> np.ndarray:
        """Per (step, AV): the mean squared position error over the HDVs it holds an estimate of."""
        self._flush_scores()
        with np.errstate(invalid="ignore"):
            e = np.where(np.isfinite(self.err), self.err**2, np.nan)
            out = np.full(self.err.shape[:2], np.nan)
            has = np.isfinite(e).any(axis=2)
            out[has] = np.nanmean(e[has], axis=1)
        return out

    def worst_mse(self) -> float:
        self._flush_scores()
        with self.cond:
            s = max(min(self.k, max(self.latest.values()) - 1), 0) if not self.done else self.steps
            e = self.err[s]
        finite = e[np.isfinite(e)]
        return float((finite**2).max()) if finite.size else float("nan")

    def result(self) -> dict:
        self._flush_scores()
        out = super().result()
        sc = self.scenario
        score = Score(self.err, self.nees_sum, self.nees_count)
        summary = score.summary(self.trackable, sc.av_ids, sc.hdv_ids)
        per_av = out["per_av"]
        for av, row in summary.pop("per_av").items():
            per_av[av].update(row)
        tw = self.tw
        out.update(
            {
                "traffic": "sumo",
                "observer": "ci-diffusion",
                **summary,
                "trackability": tw.track.summary(sc.dt),
                "redundancy": tw.redundancy().summary(),
                "traffic_events": [{"step": k, "event": e} for k, e in tw.events],
                "fault_steps": list(self.fault_steps),
                "traffic_alarms": [a.to_json() for a in tw.track.alarms],
            }
        )
        return out


def _fault_args(args: dict) -> dict:
    """A published fault control's arguments without what the coordinator added to it."""
    from itsobs_mesh.runtime.fault_wire import PUBLISHED_FIELDS

    return {k: v for k, v in args.items() if k not in PUBLISHED_FIELDS and k != "source"}
