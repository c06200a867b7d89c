"""``simulate --record`` of a moving-traffic scenario: the road map, the V2V links and the summaries.

:class:`TrafficRecording` is the ``on_step`` of ``traffic.simulate.simulate_traffic``; it writes
through a :class:`RunRecording` (so ``read_recording``, ``report`` and ``recording repair`` work as
for any run) with a blueprint that opens on the map.  Entities beyond the package's layout:

* ``map``                       Transform3D per step: minus the AVs' centroid, so the default
                                view follows the AVs (a second tab shows the whole road).
* ``map/lanes``                 static LineStrips2D: every lane of the SUMO network (sumolib).
* ``map/vehicles/av``, ``…/hdv``, ``…/background``   Boxes2D per step: each vehicle on the road,
                                length × width, labelled with its id (AVs in their colour, tracked
                                HDVs in theirs, background vehicles grey and unlabelled-by-colour).
* ``map/links``                 LineStrips2D per step: the arcs that delivered (one line per pair).
* ``map/rays``                  LineStrips2D per step: AV → HDV range readings of the step.
* ``map/estimate/<av>``         Points2D per step: AV <av>'s estimate of each HDV it holds.
* ``mse/<av>``                  the AV's mean squared position error over the scored HDVs it holds (m²).
* ``position_error/<hdv>``      Scalars: mean position error (m) over the AVs holding an estimate.
* ``traffic/kappa_link``, ``traffic/kappa_node``, ``traffic/trackable_fraction``   Scalars per step.
* ``events``                    alarms (``alarm`` / ``alarm-cleared``), vehicles entering or leaving
                                (``traffic``), faults: the run's own event texts.

Map coordinates are SUMO's with y negated (Rerun's 2-D views draw y downwards).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from itsobs_mesh.runtime.recording.layout import RecordingError, av_colour, hdv_colour
from itsobs_mesh.runtime.recording.sdk import rr, rrb
from itsobs_mesh.runtime.recording.writer import RunRecording

LANE_COLOUR = (150, 150, 150)
LINK_COLOUR = (40, 120, 255, 90)
RAY_COLOUR = (255, 140, 0, 110)
BACKGROUND_COLOUR = (190, 190, 190)
FOLLOW_HALF_WIDTH = 100.0  # metres of road either side of the AVs' centroid in the default view
SCALAR_BATCH = 200  # steps of summaries buffered before they are sent as columns (one call per series)
TRAFFIC_SERIES = ("traffic/kappa_link", "traffic/kappa_node", "traffic/trackable_fraction")
_ALARM = re.compile(r"^alarm: (?P<av>\S+) blind to (?P<hdv>\S+)")
_CLEARED = re.compile(r"^alarm cleared: (?P<av>\S+) sees (?P<hdv>\S+) again")


def traffic_blueprint() -> rrb.Blueprint:
    """The map (large, left), the summaries (tabs, right), events below them."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(
                rrb.Spatial2DView(
                    origin="/",
                    contents=["/map/**"],
                    name="Map around the AVs: AVs, HDVs, V2V links, sensing rays, estimates",
                    visual_bounds=rrb.VisualBounds2D(
                        x_range=[-FOLLOW_HALF_WIDTH, FOLLOW_HALF_WIDTH], y_range=[-40, 40]
                    ),
                ),
                rrb.Spatial2DView(origin="/map", name="Whole road"),
            ),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="/mse_log10", name="log₁₀ MSE per AV"),
                    rrb.TimeSeriesView(origin="/position_error", name="position error per HDV (m)"),
                    rrb.TimeSeriesView(
                        origin="/traffic", contents=["/traffic/kappa_link", "/traffic/kappa_node"], name="κ(k)"
                    ),
                    rrb.TimeSeriesView(
                        origin="/traffic", contents=["/traffic/trackable_fraction"], name="trackable fraction"
                    ),
                ),
                rrb.Tabs(
                    rrb.TextLogView(origin="/events", name="Events"),
                    rrb.TextDocumentView(origin="/scenario", name="Scenario"),
                ),
                row_shares=[3, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step", state="collapsed"),
        collapse_panels=True,
    )


def lane_shapes(net_file: str | Path) -> list[list[tuple[float, float]]]:
    """Every (non-internal) lane's centre line of a SUMO ``.net.xml``, in SUMO coordinates."""
    import sumolib

    try:
        net = sumolib.net.readNet(str(net_file))
    except Exception as exc:  # sumolib raises whatever its XML parser raises
        raise RecordingError(f"{net_file}: cannot read the SUMO network for the map: {exc}") from None
    return [[(float(x), float(y)) for x, y in lane.getShape()] for e in net.getEdges() for lane in e.getLanes()]


def _flip(xy) -> list[float]:
    return [float(xy[0]), -float(xy[1])]


class TrafficRecording:
    """Writes a traffic run; pass :meth:`on_step` to ``simulate_traffic`` and close when done.

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` to write.
    scenario : Scenario
        A ``[traffic] kind = "sumo"`` scenario (its net draws the lanes).
    seed : int
        The run's seed (in the run id and the scenario document).
    """

    def __init__(self, path: str | Path, scenario: Any, seed: int, *, run_id: str | None = None) -> None:
        from itsobs_mesh.scenario import scenario_to_dict

        self.scenario = scenario
        self.av_ids, self.hdv_ids = scenario.av_ids, scenario.hdv_ids
        model = scenario.motion_model()
        self._pos = list(model.position_indices)
        self._sumo_av = {a.sumo_id: i for i, a in enumerate(scenario.avs)}
        self._sumo_hdv = {h.sumo_id: j for j, h in enumerate(scenario.hdvs)}
        lanes = lane_shapes(scenario.traffic.net)
        self._scalars: dict[str, tuple[list[int], list[float]]] = {}  # sent as columns every SCALAR_BATCH steps
        self.w = RunRecording(
            path,
            run_id or f"{scenario.name}-seed{seed}",
            self.av_ids,
            self.hdv_ids,
            dt=scenario.dt,
            blueprint=traffic_blueprint(),
        )
        try:
            self.w.log_scenario(scenario_to_dict(scenario), {"observer": "ci-diffusion", "seed": seed})
            self.w.log_entity(
                None,
                "map/lanes",
                rr.LineStrips2D([[_flip(p) for p in shape] for shape in lanes], colors=[LANE_COLOUR], radii=[1.6]),
            )
            self.w.log_entity(None, "traffic/kappa_link", rr.SeriesLines(names=["κ-link"], colors=[(31, 119, 180)]))
            self.w.log_entity(None, "traffic/kappa_node", rr.SeriesLines(names=["κ-node"], colors=[(214, 39, 40)]))
            self.w.log_entity(
                None, "traffic/trackable_fraction", rr.SeriesLines(names=["trackable"], colors=[(0, 158, 115)])
            )
            for j, h in enumerate(self.hdv_ids):
                self.w.log_entity(None, f"position_error/{h}", rr.SeriesLines(names=[h], colors=[hdv_colour(j)]))
        except BaseException:
            self.w.close()
            raise

    # ------------------------------------------------------------------ per step
    def on_step(self, frame: Any) -> None:
        """Record one ``traffic.simulate.TrafficFrame``."""
        k = frame.k
        w = self.w
        av_xy: dict[str, tuple[float, float]] = {}
        hdv_xy: dict[int, tuple[float, float]] = {}
        boxes: dict[str, tuple[list, list, list, list]] = {
            "av": ([], [], [], []),
            "hdv": ([], [], [], []),
            "background": ([], [], [], []),
        }
        for sid, x, y, length, width in frame.vehicles:
            if sid in self._sumo_av:
                i = self._sumo_av[sid]
                kind, label, colour = "av", self.av_ids[i], av_colour(i)
                av_xy[label] = (x, y)
            elif sid in self._sumo_hdv:
                j = self._sumo_hdv[sid]
                kind, label, colour = "hdv", self.hdv_ids[j], hdv_colour(j)
                hdv_xy[j] = (x, y)
            else:
                kind, label, colour = "background", sid, BACKGROUND_COLOUR
            c, s, lab, col = boxes[kind]
            c.append(_flip((x, y)))
            s.append([length, width])
            lab.append(label)
            col.append(colour)
        for kind, (c, s, lab, col) in boxes.items():
            radius = 0.35 if kind == "av" else 0.15
            w.log_entity(
                k,
                f"map/vehicles/{kind}",
                rr.Boxes2D(
                    centers=c, sizes=s, labels=lab, colors=col, radii=[radius], draw_order=[30 if kind == "av" else 20]
                ),
            )
        if av_xy:
            cx = float(np.mean([p[0] for p in av_xy.values()]))
            cy = float(np.mean([p[1] for p in av_xy.values()]))
            w.log_entity(k, "map", rr.Transform3D(translation=[-cx, cy, 0.0]))
        pairs = sorted({tuple(sorted(a)) for a in frame.delivered if a[0] in av_xy and a[1] in av_xy})
        w.log_entity(
            k,
            "map/links",
            rr.LineStrips2D([[_flip(av_xy[u]), _flip(av_xy[v])] for u, v in pairs], colors=[LINK_COLOUR], radii=[0.12]),
        )
        rays = [
            [_flip(av_xy[a]), _flip(hdv_xy[j])]
            for i, a in enumerate(self.av_ids)
            for j in np.flatnonzero(frame.reads[i])
            if a in av_xy and j in hdv_xy
        ]
        w.log_entity(k, "map/rays", rr.LineStrips2D(rays, colors=[RAY_COLOUR], radii=[0.08]))
        for i, a in enumerate(self.av_ids):
            b = frame.beliefs.get(i)
            if b is None or a not in frame.active:
                w.log_entity(k, f"map/estimate/{a}", rr.Points2D([]))
                continue
            held = np.flatnonzero(b.known)
            pts = [_flip(b.mean[j, self._pos]) for j in held]
            w.log_entity(
                k,
                f"map/estimate/{a}",
                rr.Points2D(
                    pts, colors=[av_colour(i)], radii=[rr.Radius.ui_points(3.5)], labels=[self.hdv_ids[j] for j in held]
                ),
            )
        # the summaries
        err = frame.err
        mse: dict[str, float] = {}
        for i, a in enumerate(self.av_ids):
            row = err[i][np.isfinite(err[i])]
            if row.size:
                mse[a] = float(np.mean(row**2))
        w.log_step(k, mse=mse)
        for j, h in enumerate(self.hdv_ids):
            col = err[:, j][np.isfinite(err[:, j])]
            if col.size:
                self._scalar(k, f"position_error/{h}", float(np.mean(col)))
        scored = np.isfinite(err) | np.isinf(err)
        if frame.kappa is not None:  # None: no κ for this step
            self._scalar(k, "traffic/kappa_link", float(frame.kappa[0]))
            self._scalar(k, "traffic/kappa_node", float(frame.kappa[1]))
        if scored.any():
            self._scalar(k, "traffic/trackable_fraction", float(np.mean(frame.trackable[scored])))
        for text in frame.events:
            self._event(k, text)
        if k % SCALAR_BATCH == 0:
            self._send_scalars()

    def _scalar(self, k: int, path: str, value: float) -> None:
        steps, values = self._scalars.setdefault(path, ([], []))
        steps.append(k)
        values.append(value)

    def _send_scalars(self) -> None:
        for path, (steps, values) in self._scalars.items():
            self.w.send_scalars(path, steps, values)
        self._scalars = {}

    def _event(self, k: int, text: str) -> None:
        if m := _ALARM.match(text):
            self.w.log_event(k, "alarm", m["hdv"], text, "WARN", data={"hdv": m["hdv"], "avs": [m["av"]]})
        elif m := _CLEARED.match(text):
            self.w.log_event(k, "alarm-cleared", m["hdv"], text, "INFO", data={"hdv": m["hdv"], "avs": [m["av"]]})
        elif text.endswith(" entered the road") or text.endswith(" left the road"):
            self.w.log_event(k, "traffic", text.split(" ", 1)[0], text, "INFO", boundary=False)
        else:  # a fault: FaultSpec.describe(), its kind first
            self.w.log_event(k, text.split(" ", 1)[0], text, text, "WARN")

    def close(self) -> None:
        try:
            self._send_scalars()
        finally:
            self.w.close()

    def __enter__(self) -> "TrafficRecording":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_traffic_recording(rec: Any) -> bool:
    """Whether a read-back recording is a traffic run's (it has the traffic summaries)."""
    return any(p in rec.scalars for p in TRAFFIC_SERIES)
