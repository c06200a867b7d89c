"""Scenario files: typed, frozen dataclasses and a TOML loader that validates every field.

A scenario says which HDVs exist and how they move, which AVs measure what, the AV network and its
weights, and which faults happen when.  ``load_scenario(path)`` either returns a fully validated
``Scenario`` or raises ``ScenarioError`` naming the file, the field and what was expected.

Schema (see deploy/scenarios/*.toml for complete examples)::

    [scenario]  name, steps, seed, dt, prior = "zero" | {sigma = [m numbers]} (optional)
    [model]     kind = "nca-paper"|"nca-paper-consistent"|"ncv"|"nca"|"singer" (+ q | tau, sigma_a),
                input = {kind="uniform", low, high} | {kind="gaussian", sigma}
                (q and sigma_a² are intensities for a unit-variance input: Q = var(u)·B Bᵀ, model/motion.py)
    [[hdv]]     id, initial = [m numbers] (optional)
    [[av]]      id, position = [x, y] (optional), sensors = [{hdv, measure, sigma}]
                measure = "position" | "full" | [state indices]
    [network]   directed, links = [[u, v], ...], weights = "random"|"uniform"|"designed"|{av = {nbr = w}},
                weight_seed
    [[fault]]   at, kind, and per kind: link = [u, v] (+ direction), av, avs, p, ms
    [traffic]   kind = "model" (default: the linear-model world) | "sumo" with net, routes (relative to
                the scenario file), start, horizon, alarm_after; then [[av]] and [[hdv]] take sumo_id,
                sensors may read every HDV within range (hdv = "*", range), [network] is optional
    [radio]     range (+ reliable_range, delivery_at_range): the V2V arcs of a step, from distance
"""

from __future__ import annotations

import math
import re
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from itsobs_mesh.fault_kind import FaultKind, format_target
from itsobs_mesh.model.motion import MODEL_KINDS, MODEL_PARAMS, MotionModel, make_model

FAULT_KINDS = FaultKind.names()
WEIGHT_MODES = ("random", "uniform", "designed")


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file, the field and what was expected."""

    def __init__(self, source: str, fieldname: str, message: str):
        self.source = source
        self.field = fieldname
        self.detail = message
        super().__init__(f"{source}: {fieldname}: {message}")


@dataclass(frozen=True)
class InputSpec:
    kind: str  # "uniform" | "gaussian"
    low: float = -1.0
    high: float = 1.0
    sigma: float = 1.0

    @property
    def variance(self) -> float:
        if self.kind == "uniform":
            return (self.high - self.low) ** 2 / 12.0
        return self.sigma**2

    @property
    def mean(self) -> float:
        return 0.5 * (self.low + self.high) if self.kind == "uniform" else 0.0

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        if self.kind == "uniform":
            return rng.uniform(self.low, self.high, size)
        return rng.normal(0.0, self.sigma, size)


@dataclass(frozen=True)
class ModelSpec:
    kind: str
    params: tuple[tuple[str, float], ...] = ()
    input: InputSpec = InputSpec("uniform")

    def build(self, dt: float) -> MotionModel:
        return make_model(self.kind, dt, **dict(self.params))


@dataclass(frozen=True)
class PriorSpec:
    """What the AVs know at step 0 (sim/world.py ``initial_estimate``).

    ``kind = "zero"``: every AV starts from x̂ = 0 and the HDVs start exactly at their ``initial``
    states.  ``kind = "stated"``: every AV starts from the HDVs' ``initial`` states (the prior mean)
    and the world draws each HDV's true initial state from N(initial, diag(sigma²)) (seeded), so
    the initial error is what the prior says it is.  ``sigma`` has one entry per state of one HDV.
    """

    kind: str = "zero"  # "zero" | "stated"
    sigma: tuple[float, ...] = ()


@dataclass(frozen=True)
class HdvSpec:
    id: str
    initial: tuple[float, ...] | None = None
    sumo_id: str | None = None  # the SUMO vehicle that is this HDV ([traffic] kind = "sumo")


@dataclass(frozen=True)
class SensorSpec:
    hdv: str
    indices: tuple[int, ...]  # measured state indices of that HDV's block
    sigma: float
    measure: str = "position"  # as written: "position" | "full" | "indices"
    range: float | None = None  # metres: reads the HDV only when within range; hdv = "*" reads every one


@dataclass(frozen=True)
class AvSpec:
    id: str
    sensors: tuple[SensorSpec, ...] = ()
    position: tuple[float, float] | None = None
    sumo_id: str | None = None  # the SUMO vehicle that is this AV ([traffic] kind = "sumo")


@dataclass(frozen=True)
class NetworkSpec:
    directed: bool
    links: tuple[tuple[str, str], ...]
    weights: str | tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = "random"
    weight_seed: int = 0

    @property
    def weight_table(self) -> dict[str, dict[str, float]] | None:
        if isinstance(self.weights, str):
            return None
        return {i: dict(row) for i, row in self.weights}


@dataclass(frozen=True)
class FaultSpec:
    """One scheduled fault of a scenario (``[[fault]]``) or one live fault (``inject``).

    Attributes
    ----------
    at : the step from which it acts.
    kind : a ``FaultKind`` value: link-down, link-up, kill, pause, resume, restart, loss, delay,
        partition, heal.
    link : ``(u, v)`` for link kinds; ``direction`` "both" (both arcs) or "forward" (u → v only).
    av : the AV of kill, pause, resume, restart.
    avs : the group of partition and heal.
    p, ms : the loss probability (``loss``) or the added delay in milliseconds (``delay``).

    Examples
    --------
    >>> FaultSpec(1000, "link-down", ("b", "c")).describe()
    'link-down b<->c'
    >>> FaultSpec(1000, "kill", av="b").to_fields()
    {'av': 'b'}
    """

    at: int
    kind: str
    link: tuple[str, str] | None = None
    direction: str = "both"  # "both" | "forward" (u -> v only)
    av: str | None = None
    avs: tuple[str, ...] = ()
    p: float = 0.0
    ms: float = 0.0

    def to_fields(self) -> dict[str, Any]:
        """Its fields besides ``at`` and ``kind``, as a scenario file and a ``ctl/`` message write them."""
        out: dict[str, Any] = {}
        if self.link is not None:
            out.update(link=list(self.link), direction=self.direction)
        if self.av is not None:
            out["av"] = self.av
        if self.avs:
            out["avs"] = list(self.avs)
        parameter = FaultKind(self.kind).parameter
        if parameter is not None:
            out[parameter] = self.p if parameter == "p" else self.ms
        return out

    @property
    def target(self) -> str:
        """What it acts on, as events name it: ``b<->c``, ``b->c``, ``b`` or ``a,b``."""
        return format_target(self.link, self.direction, self.av, self.avs)

    def describe(self) -> str:
        if self.link is not None:
            parameter = FaultKind(self.kind).parameter
            extra = f" p={self.p:g}" if parameter == "p" else f" {self.ms:g} ms" if parameter == "ms" else ""
            return f"{self.kind} {self.target}{extra}"
        if self.av is not None:
            return f"{self.kind} {self.av}"
        return f"{self.kind} {{{', '.join(self.avs)}}}"


TRAFFIC_KINDS = ("model", "sumo")
ANY_HDV = "*"  # a sensor's hdv: every HDV within its range


@dataclass(frozen=True)
class TrafficSpec:
    """Where the vehicles' truth comes from: the linear model (``"model"``) or a SUMO road (``"sumo"``).

    ``net`` and ``routes`` are resolved against the scenario file's folder.  ``start`` is the SUMO
    warm-up (seconds simulated before step 1).  An AV can *track* an HDV at a step when a reading of
    it at most ``horizon`` seconds old can have reached the AV over the graphs of those steps; it is
    *blind* otherwise, and an alarm opens when it has been blind for more than ``alarm_after`` seconds.
    """

    kind: str = "model"
    net: str | None = None
    routes: str | None = None
    start: float = 0.0
    horizon: float = 1.0
    alarm_after: float = 2.0


@dataclass(frozen=True)
class RadioSpec:
    """V2V links from distance: arc i→j exists at a step iff the AVs are within ``range`` metres.

    A message on an arc up to ``reliable_range`` long is delivered; beyond it the delivery probability
    falls linearly to ``delivery_at_range`` at ``range`` (drawn per arc and step from the run seed).
    ``restrict_to_links``: only the scenario's ``[network] links`` can carry messages (set when it has any).
    """

    range: float
    reliable_range: float
    delivery_at_range: float = 1.0
    restrict_to_links: bool = False

    def delivery_probability(self, distance: float) -> float:
        if distance > self.range:
            return 0.0
        if distance <= self.reliable_range or self.range <= self.reliable_range:
            return 1.0
        f = (distance - self.reliable_range) / (self.range - self.reliable_range)
        return 1.0 + f * (self.delivery_at_range - 1.0)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario file: the HDVs and their motion model, the AVs and their sensors, the network,
    the faults, and the traffic source (``load_scenario`` reads one; every field is checked on load).

    Attributes
    ----------
    name, steps, seed, dt : the run's name, length, world seed and step length (s).
    model : the HDV motion model (``ModelSpec``; eq. 8 and the other kinds of model/motion.py).
    hdvs, avs : the vehicles, in scenario order (the order of every matrix and message).
    network : the AV network G_W (links, directed or not, weights and their seed).
    faults : the fault schedule, in step order.
    source : the file it was read from (errors name it).
    traffic, radio : the traffic source (``kind = "model"`` or ``"sumo"``) and, for moving traffic, the
        radio range that makes the links.
    prior : the AVs' initial estimate (zero, or the HDVs' stated initial states with their σ).

    Examples
    --------
    >>> s = load_scenario("deploy/scenarios/paper-fig1.toml")  # doctest: +SKIP
    >>> s.av_ids, s.sensing()["hdv1"]  # doctest: +SKIP
    (('a', 'b', 'c', 'd'), ('d',))
    """

    name: str
    steps: int
    seed: int
    dt: float
    model: ModelSpec
    hdvs: tuple[HdvSpec, ...]
    avs: tuple[AvSpec, ...]
    network: NetworkSpec
    faults: tuple[FaultSpec, ...] = ()
    source: str = "<memory>"
    traffic: TrafficSpec = TrafficSpec()
    radio: RadioSpec | None = None
    prior: PriorSpec = PriorSpec()

    @property
    def av_ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.avs)

    @property
    def hdv_ids(self) -> tuple[str, ...]:
        return tuple(h.id for h in self.hdvs)

    def motion_model(self) -> MotionModel:
        return self.model.build(self.dt)

    def fault_arcs(self) -> frozenset[tuple[str, str]]:
        """The arcs a link fault may name: the network's, or on moving traffic whose radio is not restricted to
        ``[network] links``, every ordered pair of AVs (the radio may link any two)."""
        ids = self.av_ids
        return _fault_arcs(self.network, ids, self.traffic.kind == "sumo" and not self.radio.restrict_to_links)

    def av(self, av_id: str) -> AvSpec:
        for a in self.avs:
            if a.id == av_id:
                return a
        raise KeyError(av_id)

    def sensing(self) -> dict[str, tuple[str, ...]]:
        """HDV id -> AVs whose sensors measure it."""
        out: dict[str, list[str]] = {h: [] for h in self.hdv_ids}
        for a in self.avs:
            for s in a.sensors:
                if s.hdv == ANY_HDV:
                    continue  # a range sensor's HDVs change with the traffic (itsobs_mesh/traffic/)
                if a.id not in out[s.hdv]:
                    out[s.hdv].append(a.id)
        return {h: tuple(v) for h, v in out.items()}

    def with_steps(self, steps: int) -> "Scenario":
        return replace(self, steps=steps)

    def with_seed(self, seed: int) -> "Scenario":
        return replace(self, seed=seed)


# --------------------------------------------------------------------------- loading


class _Reader:
    """Walks one TOML document, turning every problem into a ScenarioError naming the field."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, fieldname: str, message: str) -> ScenarioError:
        return ScenarioError(self.source, fieldname, message)

    def table(self, doc: dict, key: str, where: str, allowed: set[str], required: bool = True) -> dict:
        if key not in doc:
            if required:
                raise self.fail(f"{where}{key}", "missing table")
            return {}
        value = doc[key]
        if not isinstance(value, dict):
            raise self.fail(f"{where}{key}", f"expected a table, got {type(value).__name__}")
        self.keys(value, f"{where}{key}", allowed)
        return value

    def keys(self, value: dict, where: str, allowed: set[str]) -> None:
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(f"{where}.{unknown[0]}", f"unknown key; expected one of {', '.join(sorted(allowed))}")

    def string(self, value: Any, where: str) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(where, f"expected a non-empty string, got {value!r}")
        return value

    def ident(self, value: Any, where: str) -> str:
        s = self.string(value, where)
        if not all(ch.isalnum() or ch in "-_" for ch in s):
            raise self.fail(
                where, f"ids may hold only letters, digits, '-' and '_' (they become Zenoh keys), got {s!r}"
            )
        return s

    def integer(self, value: Any, where: str, minimum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.fail(where, f"expected an integer ≥ {minimum}, got {value}")
        return value

    def number(self, value: Any, where: str, positive: bool = False, nonneg: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(where, f"expected a number, got {value!r}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(where, f"expected a finite number, got {value!r}")
        if positive and x <= 0:
            raise self.fail(where, f"expected a positive number, got {value!r}")
        if nonneg and x < 0:
            raise self.fail(where, f"expected a non-negative number, got {value!r}")
        return x

    def boolean(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(where, f"expected true or false, got {value!r}")
        return value

    def array(self, value: Any, where: str) -> list:
        if not isinstance(value, list):
            raise self.fail(where, f"expected an array, got {value!r}")
        return value


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    p = Path(path)
    source = str(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ScenarioError(source, "<file>", f"cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ScenarioError(
            source, "<file>", f"not UTF-8 text: byte 0x{data[exc.start]:02x} at line {line} (TOML files are UTF-8)"
        ) from None
    return parse_scenario(text, source)


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "<toml>", f"not valid TOML: {exc}") from None
    return scenario_from_dict(doc, source)


def scenario_from_dict(doc: dict, source: str = "<dict>") -> Scenario:
    r = _Reader(source)
    r.keys(doc, "<top>", {"scenario", "model", "hdv", "av", "network", "fault", "traffic", "radio"})

    head = r.table(doc, "scenario", "", {"name", "steps", "seed", "dt", "prior"})
    name = r.string(head.get("name", Path(source).stem), "scenario.name")
    steps = r.integer(head.get("steps", 1000), "scenario.steps", minimum=1)
    seed = r.integer(head.get("seed", 0), "scenario.seed", minimum=0)
    dt = r.number(head.get("dt", 0.05), "scenario.dt", positive=True)

    model = _read_model(r, doc, dt)
    mm = model.build(dt)
    m = mm.m

    traffic = _read_traffic(r, doc)
    sumo = traffic.kind == "sumo"
    hdvs = _read_hdvs(r, doc, m)
    hdv_ids = {h.id for h in hdvs}
    avs = _read_avs(r, doc, hdv_ids, mm)
    av_ids = [a.id for a in avs]
    if sumo:
        hdvs, avs = _check_sumo_vehicles(r, traffic, hdvs, avs)
    elif any(s.range is not None for a in avs for s in a.sensors):
        raise r.fail("av", 'sensors with a range need moving vehicles: [traffic] kind = "sumo"')
    if not sumo and "network" not in doc:
        raise r.fail("network", "missing table")
    network = _read_network(r, doc, av_ids)
    radio = _read_radio(r, doc, sumo, bool(network.links))
    any_pair = sumo and not radio.restrict_to_links
    faults = _read_faults(r, doc, set(av_ids), network, steps, _fault_arcs(network, av_ids, any_pair))
    prior = _read_prior(r, head.get("prior", "zero"), m)
    return Scenario(name, steps, seed, dt, model, hdvs, avs, network, faults, source, traffic, radio, prior)


def _read_traffic(r: _Reader, doc: dict) -> TrafficSpec:
    t = r.table(
        doc, "traffic", "", {"kind", "net", "routes", "config", "start", "horizon", "alarm_after"}, required=False
    )
    kind = r.string(t.get("kind", "model"), "traffic.kind")
    if kind not in TRAFFIC_KINDS:
        raise r.fail("traffic.kind", f"expected one of {', '.join(TRAFFIC_KINDS)}, got {kind!r}")
    if kind == "model":
        extra = sorted(set(t) - {"kind"})
        if extra:
            raise r.fail(f"traffic.{extra[0]}", 'only a [traffic] kind = "sumo" takes this field')
        return TrafficSpec()
    base = Path(r.source).parent
    files = {}
    if "config" in t:
        if "net" in t or "routes" in t:
            raise r.fail("traffic.config", "give either config (a .sumocfg) or net and routes, not both")
        files = _sumocfg_files(r, base / r.string(t["config"], "traffic.config"))
    for key in ("net", "routes"):
        if key in files:
            continue
        if key not in t:
            raise r.fail(f"traffic.{key}", "missing SUMO file (a path relative to the scenario file)")
        path = base / r.string(t[key], f"traffic.{key}")
        if not path.is_file():
            raise r.fail(f"traffic.{key}", f"no such SUMO file: {path}")
        files[key] = str(path)
    _check_net(r, files["net"])
    start = r.number(t.get("start", 0.0), "traffic.start", nonneg=True)
    horizon = r.number(t.get("horizon", 1.0), "traffic.horizon", positive=True)
    alarm_after = r.number(t.get("alarm_after", 2.0), "traffic.alarm_after", nonneg=True)
    return TrafficSpec("sumo", files["net"], files["routes"], start, horizon, alarm_after)


def _sumocfg_files(r: _Reader, config: Path) -> dict[str, str]:
    """The net and routes files a .sumocfg names (relative to it); one routes file."""
    try:
        root = ET.parse(config).getroot()
    except (ET.ParseError, OSError) as exc:
        raise r.fail("traffic.config", f"{config}: not a readable SUMO configuration: {exc}") from None
    out = {}
    for key, tag in (("net", "net-file"), ("routes", "route-files")):
        node = root.find(f".//{tag}")
        value = node.get("value", "").strip() if node is not None else ""
        if not value or "," in value:
            raise r.fail("traffic.config", f"{config}: expected one <{tag} value=…/>, got {value!r}")
        path = config.parent / value
        if not path.is_file():
            raise r.fail("traffic.config", f"{config}: {tag}: no such SUMO file: {path}")
        out[key] = str(path)
    return out


def _check_net(r: _Reader, net: str) -> None:
    """A SUMO network file: well-formed XML, a <net> root and lanes with shapes.

    libsumo crashes the process on some malformed networks instead of raising, so the loader looks first.
    """
    try:
        root = ET.parse(net).getroot()
    except (ET.ParseError, OSError) as exc:
        raise r.fail("traffic.net", f"{net}: not a readable SUMO network: {exc}") from None
    if root.tag != "net" or not any(lane.get("shape") for lane in root.iter("lane")):
        raise r.fail("traffic.net", f"{net}: not a SUMO network (expected <net> with <edge><lane shape=…>)")


def _route_vehicles(r: _Reader, routes: str) -> tuple[set[str], set[str]]:
    """Vehicle ids a SUMO routes file defines, and the ids of its flows (whose vehicles are FLOW.N)."""
    try:
        root = ET.parse(routes).getroot()
    except (ET.ParseError, OSError) as exc:
        raise r.fail("traffic.routes", f"{routes}: not a readable SUMO routes file: {exc}") from None
    vehicles = {e.get("id") for tag in ("vehicle", "trip") for e in root.iter(tag) if e.get("id")}
    flows = {e.get("id") for e in root.iter("flow") if e.get("id")}
    return vehicles, flows


def _check_sumo_vehicles(r: _Reader, traffic: TrafficSpec, hdvs, avs):
    """Every [[av]] and [[hdv]] names a distinct SUMO vehicle (``sumo_id``, default: its id) of the routes."""
    vehicles, flows = _route_vehicles(r, traffic.routes)
    flow_id = re.compile(r"^(.*)\.\d+$")
    seen: dict[str, str] = {}
    out = []
    for kind, entries in (("hdv", hdvs), ("av", avs)):
        fixed = []
        for k, e in enumerate(entries):
            sid = e.sumo_id or e.id
            where = f"{kind}[{k}].sumo_id"
            match = flow_id.match(sid)
            if sid not in vehicles and not (match and match.group(1) in flows):
                raise r.fail(where, f"SUMO vehicle {sid!r} never appears in {traffic.routes}")
            if sid in seen:
                raise r.fail(where, f"SUMO vehicle {sid!r} is already {seen[sid]!r}")
            seen[sid] = e.id
            fixed.append(replace(e, sumo_id=sid))
        out.append(tuple(fixed))
    return out[0], out[1]


def _read_radio(r: _Reader, doc: dict, sumo: bool, has_links: bool) -> RadioSpec | None:
    t = r.table(doc, "radio", "", {"range", "reliable_range", "delivery_at_range"}, required=False)
    if not t:
        if sumo:
            raise r.fail("radio.range", 'a [traffic] kind = "sumo" scenario needs [radio] range (metres)')
        return None
    if not sumo:
        raise r.fail("radio", 'a radio range needs moving vehicles: [traffic] kind = "sumo"')
    if "range" not in t:
        raise r.fail("radio.range", "missing radio range (metres)")
    rng = r.number(t["range"], "radio.range", positive=True)
    reliable = r.number(t.get("reliable_range", rng), "radio.reliable_range", nonneg=True)
    if reliable > rng:
        raise r.fail("radio.reliable_range", f"expected at most the range {rng:g}, got {reliable:g}")
    p = r.number(t.get("delivery_at_range", 1.0), "radio.delivery_at_range", nonneg=True)
    if p > 1:
        raise r.fail("radio.delivery_at_range", f"expected a probability in [0, 1], got {p:g}")
    return RadioSpec(rng, reliable, p, has_links)


def _read_prior(r: _Reader, raw: Any, m: int) -> PriorSpec:
    if raw == "zero":
        return PriorSpec()
    if not isinstance(raw, dict):
        raise r.fail("scenario.prior", f'expected "zero" or a table {{sigma = [{m} numbers]}}, got {raw!r}')
    r.keys(raw, "scenario.prior", {"sigma"})
    vals = r.array(raw.get("sigma"), "scenario.prior.sigma")
    if len(vals) != m:
        raise r.fail("scenario.prior.sigma", f"expected {m} numbers (one per state of an HDV), got {len(vals)}")
    return PriorSpec(
        "stated", tuple(r.number(v, f"scenario.prior.sigma[{i}]", nonneg=True) for i, v in enumerate(vals))
    )


def _read_model(r: _Reader, doc: dict, dt: float) -> ModelSpec:
    allowed = {"kind", "input", "q", "tau", "sigma_a"}
    t = r.table(doc, "model", "", allowed)
    kind = r.string(t.get("kind", "nca-paper"), "model.kind")
    if kind not in MODEL_KINDS:
        raise r.fail("model.kind", f"expected one of {', '.join(MODEL_KINDS)}, got {kind!r}")
    params = []
    for key in ("q", "tau", "sigma_a"):
        if key in t:
            if key not in MODEL_PARAMS[kind]:
                raise r.fail(
                    f"model.{key}",
                    f"model {kind!r} takes no parameter {key!r}"
                    + (f" (it takes {', '.join(MODEL_PARAMS[kind])})" if MODEL_PARAMS[kind] else ""),
                )
            params.append((key, r.number(t[key], f"model.{key}", positive=True)))
    default_input = (
        {"kind": "uniform", "low": -1.0, "high": 1.0}
        if kind.startswith("nca-paper")
        else {"kind": "gaussian", "sigma": 1.0}
    )
    raw = t.get("input", default_input)
    if not isinstance(raw, dict):
        raise r.fail("model.input", 'expected a table {kind="uniform", low, high} or {kind="gaussian", sigma}')
    ikind = r.string(raw.get("kind", ""), "model.input.kind")
    if ikind == "uniform":
        r.keys(raw, "model.input", {"kind", "low", "high"})
        low = r.number(raw.get("low", -1.0), "model.input.low")
        high = r.number(raw.get("high", 1.0), "model.input.high")
        if not low < high:
            raise r.fail("model.input.high", f"expected high > low, got low={low:g}, high={high:g}")
        inp = InputSpec("uniform", low=low, high=high)
    elif ikind == "gaussian":
        r.keys(raw, "model.input", {"kind", "sigma"})
        inp = InputSpec("gaussian", sigma=r.number(raw.get("sigma", 1.0), "model.input.sigma", nonneg=True))
    else:
        raise r.fail("model.input.kind", f'expected "uniform" or "gaussian", got {ikind!r}')
    spec = ModelSpec(kind, tuple(params), inp)
    try:
        spec.build(dt)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise r.fail("model", f"cannot build the model: {exc}") from None
    return spec


def _read_hdvs(r: _Reader, doc: dict, m: int) -> tuple[HdvSpec, ...]:
    raw = r.array(doc.get("hdv", []), "hdv")
    if not raw:
        raise r.fail("hdv", "expected at least one [[hdv]] entry")
    out, seen = [], set()
    for k, h in enumerate(raw):
        where = f"hdv[{k}]"
        if not isinstance(h, dict):
            raise r.fail(where, "expected a table")
        r.keys(h, where, {"id", "initial", "sumo_id"})
        hid = r.ident(h.get("id"), f"{where}.id")
        if hid in seen:
            raise r.fail(f"{where}.id", f"duplicate HDV id {hid!r}")
        seen.add(hid)
        initial = None
        if "initial" in h:
            vals = r.array(h["initial"], f"{where}.initial")
            if len(vals) != m:
                raise r.fail(f"{where}.initial", f"expected {m} numbers (the model's state), got {len(vals)}")
            initial = tuple(r.number(v, f"{where}.initial[{i}]") for i, v in enumerate(vals))
        sumo_id = r.string(h["sumo_id"], f"{where}.sumo_id") if "sumo_id" in h else None
        out.append(HdvSpec(hid, initial, sumo_id))
    return tuple(out)


def _read_avs(r: _Reader, doc: dict, hdv_ids: set[str], mm: MotionModel) -> tuple[AvSpec, ...]:
    raw = r.array(doc.get("av", []), "av")
    if not raw:
        raise r.fail("av", "expected at least one [[av]] entry")
    out, seen = [], set()
    for k, a in enumerate(raw):
        where = f"av[{k}]"
        if not isinstance(a, dict):
            raise r.fail(where, "expected a table")
        r.keys(a, where, {"id", "sensors", "position", "sumo_id"})
        aid = r.ident(a.get("id"), f"{where}.id")
        if aid in seen:
            raise r.fail(f"{where}.id", f"duplicate AV id {aid!r}")
        if aid in hdv_ids:
            raise r.fail(f"{where}.id", f"AV id {aid!r} is also an HDV id")
        seen.add(aid)
        position = None
        if "position" in a:
            pos = r.array(a["position"], f"{where}.position")
            if len(pos) != 2:
                raise r.fail(f"{where}.position", f"expected [x, y], got {len(pos)} numbers")
            position = (r.number(pos[0], f"{where}.position[0]"), r.number(pos[1], f"{where}.position[1]"))
        sensors = []
        for s_i, s in enumerate(r.array(a.get("sensors", []), f"{where}.sensors")):
            sw = f"{where}.sensors[{s_i}]"
            if not isinstance(s, dict):
                raise r.fail(sw, "expected a table {hdv, measure, sigma}")
            r.keys(s, sw, {"hdv", "measure", "sigma", "range"})
            sense_range = r.number(s["range"], f"{sw}.range", positive=True) if "range" in s else None
            hdv = ANY_HDV if s.get("hdv") == ANY_HDV else r.ident(s.get("hdv"), f"{sw}.hdv")
            if hdv == ANY_HDV and sense_range is None:
                raise r.fail(f"{sw}.range", 'a sensor on every HDV (hdv = "*") needs a range (metres)')
            if hdv != ANY_HDV and hdv not in hdv_ids:
                raise r.fail(f"{sw}.hdv", f"no HDV {hdv!r} in this scenario (HDVs: {', '.join(sorted(hdv_ids))})")
            measure = s.get("measure", "position")
            if measure == "position":
                indices = mm.position_indices
            elif measure == "full":
                indices = tuple(range(mm.m))
            elif isinstance(measure, list):
                if not measure:
                    raise r.fail(f"{sw}.measure", "expected at least one state index")
                indices = tuple(r.integer(x, f"{sw}.measure[{j}]", minimum=0) for j, x in enumerate(measure))
                bad = [x for x in indices if x >= mm.m]
                if bad:
                    raise r.fail(
                        f"{sw}.measure", f"state index {bad[0]} out of range 0..{mm.m - 1} ({', '.join(mm.labels)})"
                    )
                if len(set(indices)) != len(indices):
                    raise r.fail(f"{sw}.measure", "repeated state index")
                measure = "indices"
            else:
                raise r.fail(
                    f"{sw}.measure", f'expected "position", "full" or a list of state indices, got {measure!r}'
                )
            if "sigma" not in s:
                raise r.fail(f"{sw}.sigma", "missing measurement noise standard deviation")
            sigma = r.number(s["sigma"], f"{sw}.sigma", positive=True)
            if any(x.hdv in (hdv, ANY_HDV) for x in sensors) or (hdv == ANY_HDV and sensors):
                raise r.fail(f"{sw}.hdv", f"AV {aid!r} already has a sensor on {hdv!r}; merge them into one")
            sensors.append(SensorSpec(hdv, tuple(indices), sigma, measure, sense_range))
        sumo_id = r.string(a["sumo_id"], f"{where}.sumo_id") if "sumo_id" in a else None
        out.append(AvSpec(aid, tuple(sensors), position, sumo_id))
    return tuple(out)


def _read_link(r: _Reader, value: Any, where: str, av_ids: set[str] | list[str]) -> tuple[str, str]:
    pair = r.array(value, where)
    if len(pair) != 2:
        raise r.fail(where, f"expected a pair [u, v], got {pair!r}")
    u, v = (r.ident(x, f"{where}[{i}]") for i, x in enumerate(pair))
    for i, x in enumerate((u, v)):
        if x not in av_ids:
            raise r.fail(f"{where}[{i}]", f"no AV {x!r} in this scenario")
    if u == v:
        raise r.fail(where, f"a link joins two different AVs, got [{u!r}, {v!r}]")
    return u, v


def _read_network(r: _Reader, doc: dict, av_ids: list[str]) -> NetworkSpec:
    t = r.table(doc, "network", "", {"directed", "links", "weights", "weight_seed"}, required=False)
    directed = r.boolean(t.get("directed", False), "network.directed")
    links, seen = [], set()
    for k, pair in enumerate(r.array(t.get("links", []), "network.links")):
        u, v = _read_link(r, pair, f"network.links[{k}]", av_ids)
        key = (u, v) if directed else tuple(sorted((u, v)))
        if key in seen:
            raise r.fail(f"network.links[{k}]", f"duplicate link [{u!r}, {v!r}]")
        seen.add(key)
        links.append((u, v))
    weight_seed = r.integer(t.get("weight_seed", 0), "network.weight_seed", minimum=0)
    weights = t.get("weights", "random")
    if isinstance(weights, str):
        if weights not in WEIGHT_MODES:
            raise r.fail("network.weights", f"expected one of {', '.join(WEIGHT_MODES)} or a table, got {weights!r}")
        wspec: Any = weights
    elif isinstance(weights, dict):
        hears = {i: {i} for i in av_ids}
        for u, v in links:
            hears[v].add(u)
            if not directed:
                hears[u].add(v)
        rows = []
        for i, row in weights.items():
            if i not in hears:
                raise r.fail(f"network.weights.{i}", f"no AV {i!r} in this scenario")
            if not isinstance(row, dict):
                raise r.fail(f"network.weights.{i}", "expected a table {neighbour = weight}")
            vals = []
            for j, w in row.items():
                if j not in hears[i]:
                    raise r.fail(f"network.weights.{i}.{j}", f"AV {i!r} does not hear {j!r} (no link {j} -> {i})")
                vals.append((j, r.number(w, f"network.weights.{i}.{j}", nonneg=True)))
            d = dict(vals)
            if d.get(i, 0.0) <= 0:
                raise r.fail(f"network.weights.{i}.{i}", "the self weight w_ii must be positive")
            total = sum(d.values())
            if abs(total - 1.0) > 1e-9:
                raise r.fail(
                    f"network.weights.{i}", f"weights must sum to 1 (row-stochastic W), they sum to {total:.12g}"
                )
            rows.append((i, tuple(vals)))
        missing = [i for i in av_ids if i not in weights]
        if missing:
            raise r.fail("network.weights", f"no weight row for AV {missing[0]!r}")
        wspec = tuple(rows)
    else:
        raise r.fail("network.weights", f"expected a string or a table, got {weights!r}")
    return NetworkSpec(directed, tuple(links), wspec, weight_seed)


def _fault_arcs(net: NetworkSpec, av_ids, any_pair: bool) -> frozenset[tuple[str, str]]:
    if any_pair:
        return frozenset((u, v) for u in av_ids for v in av_ids if u != v)
    arcs = set()
    for u, v in net.links:
        arcs.add((u, v))
        if not net.directed:
            arcs.add((v, u))
    return frozenset(arcs)


def _read_faults(
    r: _Reader, doc: dict, av_ids: set[str], net: NetworkSpec, steps: int, arcs: frozenset[tuple[str, str]]
) -> tuple[FaultSpec, ...]:
    out = []
    for k, f in enumerate(r.array(doc.get("fault", []), "fault")):
        where = f"fault[{k}]"
        if not isinstance(f, dict):
            raise r.fail(where, "expected a table")
        r.keys(f, where, {"at", "kind", "link", "direction", "av", "avs", "p", "ms"})
        at = r.integer(f.get("at"), f"{where}.at", minimum=0)
        if at > steps:
            raise r.fail(f"{where}.at", f"step {at} is after the run's last step {steps}")
        kind = r.string(f.get("kind"), f"{where}.kind")
        fault_kind = FaultKind.parse(kind)
        if fault_kind is None:
            raise r.fail(f"{where}.kind", f"expected one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        link = av = None
        avs: tuple[str, ...] = ()
        p = ms = 0.0
        direction = "both"
        if fault_kind.is_link_fault:
            if "link" not in f:
                raise r.fail(f"{where}.link", f"fault {kind!r} needs link = [u, v]")
            link = _read_link(r, f["link"], f"{where}.link", av_ids)
            direction = f.get("direction", "both" if not net.directed else "forward")
            if direction not in ("both", "forward"):
                raise r.fail(f"{where}.direction", f'expected "both" or "forward", got {direction!r}')
            need = [link] if direction == "forward" else [link, link[::-1]]
            if not any(a in arcs for a in need) or (direction == "forward" and link not in arcs):
                raise r.fail(f"{where}.link", f"no link {link[0]} -> {link[1]} in the network")
            if fault_kind is FaultKind.LOSS:
                p = r.number(f.get("p"), f"{where}.p", nonneg=True)
                if p > 1:
                    raise r.fail(f"{where}.p", f"expected a probability in [0, 1], got {p:g}")
            if fault_kind is FaultKind.DELAY:
                ms = r.number(f.get("ms"), f"{where}.ms", nonneg=True)
        elif fault_kind.target == "av":
            av = r.ident(f.get("av"), f"{where}.av")
            if av not in av_ids:
                raise r.fail(f"{where}.av", f"no AV {av!r} in this scenario")
        else:  # partition / heal
            avs = tuple(
                r.ident(x, f"{where}.avs[{i}]") for i, x in enumerate(r.array(f.get("avs", []), f"{where}.avs"))
            )
            if not avs:
                raise r.fail(f"{where}.avs", f"fault {kind!r} needs a non-empty list of AVs")
            for i, x in enumerate(avs):
                if x not in av_ids:
                    raise r.fail(f"{where}.avs[{i}]", f"no AV {x!r} in this scenario")
        extra = set(f) - {"at", "kind"} - fault_kind.fields
        if extra:
            raise r.fail(f"{where}.{sorted(extra)[0]}", f"not a field of fault {kind!r}")
        out.append(FaultSpec(at, kind, link, direction, av, avs, p, ms))
    out.sort(key=lambda x: x.at)
    return tuple(out)


# --------------------------------------------------------------------------- writing


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if all(ch.isalnum() or ch in "-_" for ch in k) else _toml_value(k)


def scenario_to_dict(s: Scenario) -> dict:
    """The scenario as the plain dict its TOML file holds (round-trips through ``scenario_from_dict``)."""
    model: dict[str, Any] = {"kind": s.model.kind, **dict(s.model.params)}
    inp = s.model.input
    model["input"] = (
        {"kind": "uniform", "low": inp.low, "high": inp.high}
        if inp.kind == "uniform"
        else {"kind": "gaussian", "sigma": inp.sigma}
    )
    hdvs = []
    for h in s.hdvs:
        d: dict[str, Any] = {"id": h.id}
        if h.initial is not None:
            d["initial"] = list(h.initial)
        if h.sumo_id is not None:
            d["sumo_id"] = h.sumo_id
        hdvs.append(d)
    avs = []
    for a in s.avs:
        d = {"id": a.id}
        if a.position is not None:
            d["position"] = list(a.position)
        if a.sumo_id is not None:
            d["sumo_id"] = a.sumo_id
        d["sensors"] = [
            {"hdv": x.hdv, "measure": x.measure if x.measure != "indices" else list(x.indices), "sigma": x.sigma}
            | ({"range": x.range} if x.range is not None else {})
            for x in a.sensors
        ]
        avs.append(d)
    weights: Any = (
        s.network.weights if isinstance(s.network.weights, str) else {i: dict(row) for i, row in s.network.weights}
    )
    faults = []
    for f in s.faults:
        faults.append({"at": f.at, "kind": f.kind, **f.to_fields()})
    head: dict[str, Any] = {"name": s.name, "steps": s.steps, "seed": s.seed, "dt": s.dt}
    if s.prior.kind == "stated":
        head["prior"] = {"sigma": list(s.prior.sigma)}
    out = {
        "scenario": head,
        "model": model,
        "hdv": hdvs,
        "av": avs,
        "network": {
            "directed": s.network.directed,
            "links": [list(x) for x in s.network.links],
            "weights": weights,
            "weight_seed": s.network.weight_seed,
        },
    }
    if faults:
        out["fault"] = faults
    if s.traffic.kind == "sumo":
        base = Path(s.source).parent
        out["traffic"] = {
            "kind": "sumo",
            "net": str(Path(s.traffic.net).relative_to(base)) if base in Path(s.traffic.net).parents else s.traffic.net,
            "routes": (
                str(Path(s.traffic.routes).relative_to(base))
                if base in Path(s.traffic.routes).parents
                else s.traffic.routes
            ),
            "start": s.traffic.start,
            "horizon": s.traffic.horizon,
            "alarm_after": s.traffic.alarm_after,
        }
    if s.radio is not None:
        out["radio"] = {
            "range": s.radio.range,
            "reliable_range": s.radio.reliable_range,
            "delivery_at_range": s.radio.delivery_at_range,
        }
    return out


def scenario_to_toml(s: Scenario) -> str:
    """Serialise a scenario to TOML text that ``load_scenario`` reads back to an equal scenario."""
    d = scenario_to_dict(s)
    lines = ["[scenario]"] + [f"{k} = {_toml_value(v)}" for k, v in d["scenario"].items()]
    lines += ["", "[model]"] + [f"{k} = {_toml_value(v)}" for k, v in d["model"].items()]
    for h in d["hdv"]:
        lines += ["", "[[hdv]]"] + [f"{k} = {_toml_value(v)}" for k, v in h.items()]
    for a in d["av"]:
        lines += ["", "[[av]]"] + [f"{k} = {_toml_value(v)}" for k, v in a.items()]
    net = d["network"]
    lines += ["", "[network]"]
    for k in ("directed", "weight_seed"):
        lines.append(f"{k} = {_toml_value(net[k])}")
    lines.append("links = [\n" + "".join(f"  {_toml_value(l)},\n" for l in net["links"]) + "]")
    if isinstance(net["weights"], str):
        lines.append(f"weights = {_toml_value(net['weights'])}")
    else:
        lines += ["", "[network.weights]"] + [f"{_key(i)} = {_toml_value(row)}" for i, row in net["weights"].items()]
    for f in d.get("fault", []):
        lines += ["", "[[fault]]"] + [f"{k} = {_toml_value(v)}" for k, v in f.items()]
    for section in ("traffic", "radio"):
        if section in d:
            lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in d[section].items()]
    return "\n".join(lines) + "\n"
