"""Wire format of every runtime message: msgpack maps with a schema version and typed payloads.

Each message is a msgpack map ``{"v": SCHEMA_VERSION, "t": <type tag>, ...}``; numpy arrays travel
as ``{"d": "<f8", "s": [shape...], "b": <raw little-endian bytes>}``.  Decoding is strict: anything
that is not exactly a valid message of the expected type (not msgpack, unknown version or tag,
missing or extra field, wrong dtype or shape, NaN/Inf, a sender that does not match the key it came
on) raises :class:`CodecError` with a one-line reason.  Receivers count and drop such messages —
they never crash on them (see ``runtime/agent/inbox.py``).

Message types (all frozen dataclasses):

* :class:`AvMessage` — AV j's one message of step k: x̂_{j,k-1|k-1} and, if it senses, (y_{j,k}, C_j, R_j)
  (a *fresh* one — an AV restarting from its neighbours' estimates — carries no x̂_{j,k-1|k-1}).
* :class:`SensorReading` — the world's step-k tick to AV j, with its measurement when it senses (on a
  moving-traffic run, a :class:`TrafficTick`: whether j is on the road, which arcs deliver to it, its
  range readings).
* :class:`Truth` — the world's x_k (for the recorder; AVs never subscribe to it).
* :class:`Progress` — the world's progress report (step, live AVs, worst MSE so far).
* :class:`Control` — a run-control or fault command on ``ctl/`` (a command name and plain arguments).
* :class:`BeliefMessage` — moving traffic: AV j's CI belief of step k−1 (information form) and its
  range readings of step k.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Mapping

import msgpack
import numpy as np

from itsobs_mesh.estimation.observer import Measurement

# 2: a sensor reading names the AVs the world went on without at the step before; 3: an AV message says
# when it carries no estimate of the step before (``AvMessage.fresh``); 4: a sensor reading of a
# moving-traffic run carries a :class:`TrafficTick`; 5: an AV message declares the isolations its sender
# knows (``AvMessage.cuts``), and a BeliefMessage packs its numbers in one array, Ω as its upper triangle
SCHEMA_VERSION = 5
MAX_CUTS = 4096  # declared isolations per AV message at most (a network of this many arcs)
MAX_PAYLOAD = 8 * 1024 * 1024  # bytes; a bigger payload is rejected before unpacking
_F8 = np.dtype("<f8")
_DTYPES = {"<f8": _F8}


class CodecError(ValueError):
    """A payload that is not a valid message of the expected type; ``str()`` is the reason."""


# --------------------------------------------------------------------------- message types


@dataclass(frozen=True)
class AvMessage:
    """The one message an AV publishes per step on ``av/<id>/msg`` (docs/design.md §1, §5).

    Attributes
    ----------
    step : the step k it belongs to.
    sender : the AV id (it must match the key it arrives on).
    estimate : x̂_{sender, k-1|k-1}, shape (N·m,), or x̂_{k|k} when ``fresh``.
    measurement : y_{sender, k} with the C and R it used, or None for an AV without sensors.
    sent_at : the sender's wall clock, for latency statistics only.
    fresh : the sender had no estimate of step k-1 (restarted, joined late, cut off long): receivers use
        none of it.
    cuts : the isolations the sender knows when it sends (its own liar detector's and those its
        neighbours declared to it): (liar, isolator, first step the isolator did not use the liar).
        Receivers use them only in their detector's forecast, never to drop anyone (docs/design.md §10).
    """

    step: int
    sender: str
    estimate: np.ndarray = field(repr=False)  # x̂_{sender, step-1 | step-1}, shape (dim,)
    measurement: Measurement | None = field(default=None, repr=False)  # y_{sender, step} with C, R
    sent_at: float = 0.0  # sender's wall clock (time.time()), for latency statistics only
    # the sender had no estimate of step-1 (it restarts from its neighbours' estimates: restarted, joined a
    # running run, or cut off for long): ``estimate`` is its x̂_{step|step}, and receivers use none of it
    fresh: bool = False
    cuts: tuple[tuple[str, str, int], ...] = ()


@dataclass(frozen=True)
class SensorReading:
    """The world's tick for one AV (``world/sensor/<id>``): the step, and that AV's reading of it.

    Attributes
    ----------
    step, steps : this step and the run's length (the AV publishes its final estimate after the last).
    av : the AV it is for (it must match the key).
    measurement : the AV's sensor reading with C and R, or None for an AV without sensors.
    tick_at, deadline_ms : when the step started (world clock) and, in realtime, how long the AV waits for
        its neighbours (0: lockstep).
    fault_seq : the newest fault state the world announced before this tick (-1: none).
    skipped : the AVs whose message of the step before the world went on without.
    """

    step: int
    av: str
    steps: int  # total steps of the run (the AV publishes its final estimate after this one)
    measurement: Measurement | None = field(default=None, repr=False)  # None: the AV has no sensors
    tick_at: float = 0.0  # world's wall clock when the step started
    deadline_ms: float = 0.0  # realtime mode: how long the AV waits for neighbours; 0 = lockstep
    fault_seq: int = -1  # the newest fault the world announced (ctl/fault seq) before this tick; -1: none
    # lockstep: the AVs whose message of the previous step the world went on without (paused, cut off,
    # joined after that step's tick, given up on): their neighbours stop waiting for it too
    skipped: tuple[str, ...] = ()
    traffic: "TrafficTick | None" = field(default=None, repr=False)  # moving traffic only


@dataclass(frozen=True)
class TrafficTick:
    """What the world tells AV i at step k of a moving-traffic run (docs/design.md §9).

    Attributes
    ----------
    active : i is on the road, alive and not paused: it takes step k (else it keeps its belief).
    senders : the AVs whose message of step k reaches i (the radio's deliveries under the faults in
        force), in scenario order; i uses exactly these and ignores every other message.
    receivers : the AVs i's message of step k reaches (i puts it to each of them, ``av/<i>/to/<j>``).
    readings : (N, p) i's range readings of step k, NaN where it read no HDV (None when not active).
    sigma : (N,) their standard deviations (None when not active).
    """

    active: bool
    senders: tuple[str, ...] = ()
    readings: np.ndarray | None = field(default=None, repr=False)
    sigma: np.ndarray | None = field(default=None, repr=False)
    receivers: tuple[str, ...] = ()


@dataclass(frozen=True)
class Truth:
    step: int
    x: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Progress:
    step: int  # last step every live AV has published (lockstep) / last tick (realtime)
    steps: int  # total steps of the run
    live: tuple[str, ...]  # AVs whose liveliness token is present
    worst_mse: float  # worst MSE over AVs at the last step with estimates (NaN before any)
    done: bool = False


@dataclass(frozen=True)
class Control:
    """A run-control message on ``ctl/**`` (start, stop, fault states, fault requests).

    Attributes
    ----------
    command : what to do; ``args``: its fields (a fault's as ``FaultSpec.to_fields`` writes them).
    """

    command: str
    args: Mapping[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- arrays


def pack_array(a: np.ndarray) -> dict:
    """The array record of a message (what a decoder's MatrixCache compares)."""
    a = np.ascontiguousarray(a, dtype="<f8")
    return {"d": "<f8", "s": list(a.shape), "b": a.tobytes()}


_PACKED: dict[int, tuple[np.ndarray, dict]] = {}  # id -> (read-only array, its record)


def _immutable(a: object) -> bool:
    """Not writeable, and neither is anything it views (down to its own memory or a bytes object)."""
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            return False
        a = a.base
    return a is None or isinstance(a, bytes)


def _pack_constant(a: np.ndarray) -> dict:
    """``pack_array`` of an array that cannot change (not writeable, e.g. a sensor's C and R, or what a
    decoder returned), remembered by identity: every step's message carries the same C and R, and
    re-packing them cost the world and each AV a few array copies per step.  A writeable array is
    packed afresh every time (it could have changed since); an array whose owner makes it writeable again
    after it was packed would be served stale, so nothing in itsobs-mesh ever does."""
    hit = _PACKED.get(id(a))
    if hit is not None and hit[0] is a:
        return hit[1]
    rec = pack_array(a)
    if _immutable(a):
        if len(_PACKED) >= 256:
            _PACKED.clear()
        _PACKED[id(a)] = (a, rec)  # the reference keeps the id from being reused while cached
    return rec


def _unpack_array(obj: Any, what: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Decode one array and check its shape (None = any length on that axis) and finiteness."""
    # the common case first, with the fewest Python operations (every AV decodes every neighbour's
    # message each step): a float64 vector of the expected length, its bytes of the right size
    if type(obj) is dict and len(obj) == 3 and len(shape) == 1:
        s, b = obj.get("s"), obj.get("b")
        if (
            obj.get("d") == "<f8"
            and type(s) is list
            and len(s) == 1
            and type(b) is bytes
            and type(s[0]) is int
            and (shape[0] is None or s[0] == shape[0])
            and len(b) == 8 * s[0]
        ):
            a = np.frombuffer(b, dtype=_F8)
            if not math.isfinite(a.sum()) and not np.isfinite(a).all():  # the sum overflows only near 1e308
                raise CodecError(f"{what}: contains NaN or Inf")
            return a
    if not isinstance(obj, dict) or set(obj) != {"d", "s", "b"}:
        raise CodecError(f"{what}: not an array record")
    dt = _DTYPES.get(obj["d"]) if isinstance(obj["d"], str) else None
    if dt is None:
        raise CodecError(f"{what}: dtype {obj['d']!r} not supported (expected '<f8')")
    s = obj["s"]
    if not isinstance(s, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in s):
        raise CodecError(f"{what}: bad shape {s!r}")
    if len(s) != len(shape) or any(e is not None and e != d for e, d in zip(shape, s)):
        raise CodecError(f"{what}: shape {tuple(s)} != expected {tuple('*' if e is None else e for e in shape)}")
    b = obj["b"]
    if not isinstance(b, bytes) or len(b) != math.prod(s) * dt.itemsize:
        raise CodecError(
            f"{what}: {len(b) if isinstance(b, bytes) else type(b).__name__} bytes do not fit shape {tuple(s)}"
        )
    a = np.frombuffer(b, dtype=dt).reshape(s)
    if not np.isfinite(a).all():
        raise CodecError(f"{what}: contains NaN or Inf")
    return a


def _pack_measurement(m: Measurement | None) -> dict | None:
    if m is None:
        return None
    return {"y": pack_array(m.y), "C": _pack_constant(m.C), "R": _pack_constant(m.R)}


class MatrixCache:
    """Remembers the last validated (C, R) per sender: a sensor's C and R rarely change, so an
    identical byte string (compared, not trusted) is not decoded and validated again."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[Any, Any, np.ndarray, np.ndarray]] = {}

    def get(self, sender: str, c_obj: Any, r_obj: Any) -> tuple[np.ndarray, np.ndarray] | None:
        hit = self._last.get(sender)
        if hit is not None and hit[0] == c_obj and hit[1] == r_obj:
            return hit[2], hit[3]
        return None

    def put(self, sender: str, c_obj: Any, r_obj: Any, C: np.ndarray, R: np.ndarray) -> None:
        self._last[sender] = (c_obj, r_obj, C, R)


_MEAS_FIELDS = frozenset({"y", "C", "R"})


def _unpack_measurement(
    obj: Any, dim: int | None, cache: MatrixCache | None = None, sender: str = ""
) -> Measurement | None:
    if obj is None:
        return None
    if not isinstance(obj, dict) or obj.keys() != _MEAS_FIELDS:
        raise CodecError("measurement: expected fields y, C, R")
    y = _unpack_array(obj["y"], "measurement.y", (None,))
    p = y.shape[0]
    if p == 0:
        raise CodecError("measurement.y: empty")
    hit = cache.get(sender, obj["C"], obj["R"]) if cache is not None else None
    if hit is not None and hit[0].shape == (p, dim if dim is not None else hit[0].shape[1]):
        return Measurement(y, *hit)
    C = _unpack_array(obj["C"], "measurement.C", (p, dim))
    R = _unpack_array(obj["R"], "measurement.R", (p, p))
    if cache is not None:
        cache.put(sender, obj["C"], obj["R"], C, R)
    return Measurement(y, C, R)


# --------------------------------------------------------------------------- envelopes


def _pack(tag: str, body: dict) -> bytes:
    body = {"v": SCHEMA_VERSION, "t": tag, **body}
    return msgpack.packb(body, use_bin_type=True)


def _unpack(payload: bytes, tag: str, fields: frozenset[str]) -> dict:
    """The checked envelope of a message: a msgpack map of this schema version and type with exactly
    ``fields`` (besides ``v`` and ``t``)."""
    if type(payload) is bytes and len(payload) <= MAX_PAYLOAD:  # the common case in the fewest operations
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
        except Exception:
            obj = None
        if (
            type(obj) is dict
            and obj.get("v") == SCHEMA_VERSION
            and obj.get("t") == tag
            and obj.keys() == _with_envelope(fields)
        ):
            return obj
    return _unpack_strictly(payload, tag, fields)


_ENVELOPE = frozenset({"v", "t"})
_KEYS: dict[frozenset, frozenset] = {}


def _with_envelope(fields: frozenset[str]) -> frozenset[str]:
    keys = _KEYS.get(fields)
    if keys is None:
        keys = _KEYS[fields] = fields | _ENVELOPE
    return keys


def _unpack_strictly(payload: bytes, tag: str, fields: frozenset[str]) -> dict:
    """``_unpack`` step by step, with the reason of the first failure."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise CodecError(f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD:
        raise CodecError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise CodecError(f"not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise CodecError(f"not a msgpack map but {type(obj).__name__}")
    v = obj.get("v")
    if v != SCHEMA_VERSION:
        raise CodecError(f"unknown schema version {v!r} (this build speaks {SCHEMA_VERSION})")
    if obj.get("t") != tag:
        raise CodecError(f"message type {obj.get('t')!r}, expected {tag!r}")
    got = set(obj) - {"v", "t"}
    if got != fields:
        missing, extra = sorted(fields - got), sorted(got - fields)
        raise CodecError(
            f"{tag}: "
            + "; ".join(
                x
                for x in (
                    f"missing {', '.join(missing)}" if missing else "",
                    f"unexpected {', '.join(extra)}" if extra else "",
                )
                if x
            )
        )
    return obj


def _int(obj: dict, name: str, minimum: int = 0) -> int:
    x = obj[name]
    if isinstance(x, bool) or not isinstance(x, int) or x < minimum:
        raise CodecError(f"{name}: expected an integer >= {minimum}, got {x!r}")
    return x


def _float(obj: dict, name: str) -> float:
    x = obj[name]
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise CodecError(f"{name}: expected a finite number, got {x!r}")
    return float(x)


def _str(obj: dict, name: str) -> str:
    x = obj[name]
    if not isinstance(x, str) or not x:
        raise CodecError(f"{name}: expected a non-empty string, got {x!r}")
    return x


# AvMessage ------------------------------------------------------------------


def encode_av_message(m: AvMessage) -> bytes:
    return _pack(
        "av",
        {
            "k": m.step,
            "s": m.sender,
            "x": pack_array(m.estimate),
            "m": _pack_measurement(m.measurement),
            "at": float(m.sent_at),
            "f": bool(m.fresh),
            "c": [[a, b, int(k)] for a, b, k in m.cuts],
        },
    )


_AV_FIELDS = frozenset({"k", "s", "x", "m", "at", "f", "c"})


def decode_av_message(
    payload: bytes,
    *,
    sender: str | None = None,
    dim: int | None = None,
    measurement: bool = True,
    cache: MatrixCache | None = None,
) -> AvMessage:
    """Decode and validate; ``sender`` is the AV the key says it is from, ``dim`` the state size Nm.

    ``measurement=False`` (the world's scorekeeping, which needs only the estimate) skips decoding
    the measurement part and returns it as None.
    """
    o = _unpack(payload, "av", _AV_FIELDS)
    step = _int(o, "k", 0)
    who = _str(o, "s")
    if sender is not None and who != sender:
        raise CodecError(f"sender {who!r} does not match its key (AV {sender!r})")
    x = _unpack_array(o["x"], "estimate", (dim,))
    meas = _unpack_measurement(o["m"], x.shape[0], cache, who) if measurement else None
    fresh = o["f"]
    if type(fresh) is not bool:
        raise CodecError(f"f: expected true or false, got {fresh!r}")
    return AvMessage(step, who, x, meas, _float(o, "at"), fresh, _cuts(o["c"]))


def _cuts(obj: Any) -> tuple[tuple[str, str, int], ...]:
    """An AV message's declared isolations: a list (at most ``MAX_CUTS``) of [liar, isolator, step ≥ 1]."""
    if type(obj) is not list or len(obj) > MAX_CUTS:
        raise CodecError(f"c: expected a list of at most {MAX_CUTS} [liar, isolator, step], got {type(obj).__name__}")
    out = []
    for e in obj:
        if (
            type(e) is not list
            or len(e) != 3
            or not isinstance(e[0], str)
            or not isinstance(e[1], str)
            or not e[0]
            or not e[1]
            or isinstance(e[2], bool)
            or not isinstance(e[2], int)
            or e[2] < 1
        ):
            raise CodecError(f"c: expected [liar, isolator, step >= 1], got {e!r}")
        out.append((e[0], e[1], e[2]))
    return tuple(out)


def _av_prefix() -> bytes:
    head = msgpack.packb({"v": SCHEMA_VERSION, "t": "av", "k": 0, **{f: None for f in sorted(_AV_FIELDS - {"k"})}})
    return head[: head.index(msgpack.packb("k")) + 2]  # the map's header and first entries, up to "k"


_AV_PREFIX = _av_prefix()


def _belief_prefix() -> bytes:
    head = msgpack.packb({"v": SCHEMA_VERSION, "t": "ci", "k": 0, **{f: None for f in sorted(_BELIEF_FIELDS - {"k"})}})
    return head[: head.index(msgpack.packb("k")) + 2]


def peek_av_step(payload: bytes) -> int | None:
    """The step of an AV message (or a BeliefMessage) laid out as ``encode_av_message`` lays it out (msgpack leaves the order
    of a map to its encoder: ours starts with ``v``, ``t``, ``k``), read from its first bytes; None for
    any other layout.  A look for filing the message, not a check: ``decode_av_message`` still checks
    everything, the step included.

    Why: an agent's network callback, which runs once per neighbour message on a thread just woken with
    cold caches, only needs the step; it costs a few byte comparisons instead of unpacking the message,
    and the decoding happens on the one thread that runs the agent's protocol machine (``agent/node.py``).
    Measured with both agents in the same run (``benchmarks/bench_agent_ab.py``'s method, highway-32
    lockstep): 0.973, 0.936, 0.992, 0.954 of the CPU per step of an agent decoding in its callbacks
    (the same code on both sides: 0.96–1.02)."""
    if type(payload) is not bytes:
        return None
    prefix = _AV_PREFIX if payload.startswith(_AV_PREFIX) else _BELIEF_PREFIX  # a moving-traffic BeliefMessage
    n = len(prefix)
    if not payload.startswith(prefix) or len(payload) < n + 5:
        return None
    t = payload[n]
    if t < 0x80:  # positive fixint
        return t
    width = _UINT_WIDTH.get(t)
    return None if width is None else int.from_bytes(payload[n + 1 : n + 1 + width], "big")


_UINT_WIDTH = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}  # msgpack's uint 8/16/32/64 markers


# SensorReading ----------------------------------------------------------------


def encode_sensor(r: SensorReading) -> bytes:
    return _pack(
        "sensor",
        {
            "k": r.step,
            "av": r.av,
            "n": r.steps,
            "m": _pack_measurement(r.measurement),
            "at": float(r.tick_at),
            "dl": float(r.deadline_ms),
            "fs": int(r.fault_seq),
            "sk": list(r.skipped),
            "tr": None if r.traffic is None else _pack_traffic(r.traffic),
        },
    )


_SENSOR_FIELDS = frozenset({"k", "av", "n", "m", "at", "dl", "fs", "sk", "tr"})


def _pack_traffic(t: TrafficTick) -> dict:
    if not t.active:
        return {"a": False, "hs": list(t.senders), "rc": list(t.receivers), "y": None, "rd": None, "sg": None}
    y = np.asarray(t.readings, dtype=float)
    read = np.isfinite(y).all(axis=1)
    return {
        "a": True,
        "hs": list(t.senders),
        "rc": list(t.receivers),
        "y": pack_array(np.where(read[:, None], y, 0.0)),  # absent readings travel as 0 with rd false
        "rd": [bool(x) for x in read],
        "sg": pack_array(t.sigma),
    }


_TRAFFIC_FIELDS = frozenset({"a", "hs", "rc", "y", "rd", "sg"})


def _unpack_traffic(obj: Any, shape: tuple[int, int] | None) -> TrafficTick | None:
    if obj is None:
        return None
    if not isinstance(obj, dict) or obj.keys() != _TRAFFIC_FIELDS:
        raise CodecError(f"traffic: expected fields {', '.join(sorted(_TRAFFIC_FIELDS))}")
    active, hs, rc = obj["a"], obj["hs"], obj["rc"]
    if type(active) is not bool:
        raise CodecError(f"traffic.a: expected true or false, got {active!r}")
    for name, ids in (("hs", hs), ("rc", rc)):
        if type(ids) is not list or not all(type(a) is str and a for a in ids) or len(set(ids)) != len(ids):
            raise CodecError(f"traffic.{name}: expected a list of distinct AV ids, got {ids!r}"[:200])
    if not active:
        if obj["y"] is not None or obj["rd"] is not None or obj["sg"] is not None or hs or rc:
            raise CodecError("traffic: an inactive tick carries no readings, senders or receivers")
        return TrafficTick(False)
    N, p = shape if shape is not None else (None, None)
    y = _unpack_array(obj["y"], "traffic.y", (N, p))
    read = _bools(obj, "rd", y.shape[0])
    sigma = _unpack_array(obj["sg"], "traffic.sg", (y.shape[0],))
    if np.any(sigma[read] <= 0):
        raise CodecError("traffic.sg: must be > 0 where a reading is sent")
    return TrafficTick(True, tuple(hs), np.where(read[:, None], y, np.nan), sigma, tuple(rc))


def decode_sensor(
    payload: bytes,
    *,
    av: str | None = None,
    dim: int | None = None,
    cache: MatrixCache | None = None,
    traffic: tuple[int, int] | None = None,
) -> SensorReading:
    """Decode and validate a tick; ``traffic`` = (N, p), the readings' shape of a moving-traffic run."""
    o = _unpack(payload, "sensor", _SENSOR_FIELDS)
    who = _str(o, "av")
    if av is not None and who != av:
        raise CodecError(f"sensor reading for AV {who!r} arrived on the key of AV {av!r}")
    dl = _float(o, "dl")
    if dl < 0:
        raise CodecError(f"deadline_ms: negative ({dl})")
    step, steps = _int(o, "k", 1), _int(o, "n", 1)
    if step > steps:
        raise CodecError(f"step {step} is past the run's {steps} steps")
    sk = o["sk"]
    if type(sk) is not list or not all(type(a) is str and a for a in sk):
        raise CodecError(f"skipped: expected a list of AV ids, got {sk!r}")
    return SensorReading(
        step,
        who,
        steps,
        _unpack_measurement(o["m"], dim, cache, who),
        _float(o, "at"),
        dl,
        _int(o, "fs", -1),
        tuple(sk),
        _unpack_traffic(o["tr"], traffic),
    )


# Truth --------------------------------------------------------------------------


def encode_truth(t: Truth) -> bytes:
    return _pack("truth", {"k": t.step, "x": pack_array(t.x)})


_TRUTH_FIELDS = frozenset({"k", "x"})


def decode_truth(payload: bytes, *, dim: int | None = None) -> Truth:
    o = _unpack(payload, "truth", _TRUTH_FIELDS)
    return Truth(_int(o, "k", 0), _unpack_array(o["x"], "truth", (dim,)))


# Progress -----------------------------------------------------------------------


def encode_progress(p: Progress) -> bytes:
    return _pack(
        "progress", {"k": p.step, "n": p.steps, "live": list(p.live), "mse": float(p.worst_mse), "done": bool(p.done)}
    )


_PROGRESS_FIELDS = frozenset({"k", "n", "live", "mse", "done"})


def decode_progress(payload: bytes) -> Progress:
    o = _unpack(payload, "progress", _PROGRESS_FIELDS)
    live = o["live"]
    if not isinstance(live, list) or not all(isinstance(a, str) for a in live):
        raise CodecError("live: expected a list of AV ids")
    mse = o["mse"]
    if isinstance(mse, bool) or not isinstance(mse, (int, float)):
        raise CodecError(f"mse: expected a number, got {mse!r}")
    if not isinstance(o["done"], bool):
        raise CodecError("done: expected a boolean")
    return Progress(_int(o, "k", 0), _int(o, "n", 0), tuple(live), float(mse), o["done"])


# Control ------------------------------------------------------------------------


def encode_control(c: Control) -> bytes:
    return _pack("ctl", {"cmd": c.command, "args": dict(c.args)})


_CONTROL_FIELDS = frozenset({"cmd", "args"})


def decode_control(payload: bytes) -> Control:
    o = _unpack(payload, "ctl", _CONTROL_FIELDS)
    if not isinstance(o["args"], dict):
        raise CodecError("args: expected a map")
    return Control(_str(o, "cmd"), o["args"])


# BeliefMessage (moving traffic) -------------------------------------------------


@dataclass(frozen=True)
class BeliefMessage:
    """AV j's message of step k on a moving-traffic run (the CI-diffusion observer, docs/design.md §9).

    Its posterior of k−1 in information form (``info`` (N, m, m), ``vec`` (N, m), ``known`` (N,)),
    and its range readings of step k: ``readings`` (N, p), NaN where it read no HDV, with their
    ``sigma`` (N,).  Exactly what ``estimation/ci_diffusion.ci_diffusion_step`` takes of a neighbour:
    with ``trace`` (N,), tr P of each block it knows (NaN elsewhere) — the sender's CI weight, computed
    once by the sender (``Belief.trace``) instead of by every receiver from Ω (None: computed on encoding).
    A decoded message has the attributes of a ``Belief`` that fusion reads (info, vec, known, trace).
    ``fresh``: the sender has taken no step yet (a new process: its belief is the initial one, no posterior
    of k−1 for the world to score).
    """

    step: int
    sender: str
    info: np.ndarray = field(repr=False)
    vec: np.ndarray = field(repr=False)
    known: np.ndarray = field(repr=False)
    readings: np.ndarray = field(repr=False)
    sigma: np.ndarray = field(repr=False)
    sent_at: float = 0.0
    trace: np.ndarray | None = field(default=None, repr=False)
    fresh: bool = False


_BELIEF_FIELDS = frozenset({"k", "s", "sh", "a", "kn", "rd", "at", "fr"})
_BELIEF_PREFIX = _belief_prefix()


@functools.lru_cache(maxsize=8)
def _triangle(m: int) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """The upper triangle's (rows, cols) of an m×m matrix, and for each of the m² entries (row-major) its
    position in that triangle: a symmetric matrix travels as its m(m+1)/2 upper entries and is rebuilt,
    exactly, with one take."""
    rows, cols = np.triu_indices(m)
    where = np.empty((m, m), dtype=np.intp)
    where[rows, cols] = where[cols, rows] = np.arange(rows.size)
    return (rows, cols), where.ravel()


def encode_belief_message(m: BeliefMessage) -> bytes:
    """One packed array of float64 (``a``) carries every number: per HDV block, the upper triangle of Ω,
    then q, tr P (0 where unknown), the readings (0 where absent) and σ; ``kn`` and ``rd`` carry one byte
    (0/1) per HDV.  Ω travels as its triangle, so what arrives is symmetric by construction (a belief's Ω
    is: ``ci_diffusion.Belief`` symmetrises it) and costs 21 numbers of 36 for a 6-state model."""
    info = np.asarray(m.info, dtype=float)
    N, mm = info.shape[0], info.shape[1]
    y = np.asarray(m.readings, dtype=float).reshape(N, -1)
    read = np.isfinite(y).all(axis=1)
    known = np.asarray(m.known, dtype=bool)
    trace = m.trace
    if trace is None:
        trace = np.full(known.shape, np.nan)
        trace[known] = np.trace(np.linalg.inv(info[known]), axis1=1, axis2=2)
    (rows, cols), _ = _triangle(mm)
    blob = np.concatenate(
        [
            info[:, rows, cols].ravel(),
            np.asarray(m.vec, dtype=float).ravel(),
            np.where(known, trace, 0.0),  # unknown blocks travel as 0
            np.where(read[:, None], y, 0.0).ravel(),  # absent readings travel as 0 with rd 0
            np.asarray(m.sigma, dtype=float).ravel(),
        ]
    )
    return _pack(
        "ci",
        {
            "k": m.step,
            "s": m.sender,
            "sh": [N, mm, y.shape[1]],
            "a": blob.astype("<f8", copy=False).tobytes(),
            "kn": known.astype(np.uint8).tobytes(),
            "rd": read.astype(np.uint8).tobytes(),
            "at": float(m.sent_at),
            "fr": bool(m.fresh),
        },
    )


def _bools(obj: dict, name: str, n: int) -> np.ndarray:
    x = obj[name]
    if not isinstance(x, list) or len(x) != n or not all(type(b) is bool for b in x):
        raise CodecError(f"{name}: expected {n} booleans, got {x!r}"[:200])
    return np.array(x, dtype=bool)


_BELIEF_PARTS = ("info", "vec", "trace", "readings", "sigma")


@dataclass(frozen=True)
class BeliefEnvelope:
    """A :class:`BeliefMessage` whose envelope is checked (:func:`decode_belief_envelope`) and whose numbers
    are not yet: :func:`decode_belief_batch` checks and unpacks those of many messages at once."""

    step: int
    sender: str
    shape: tuple[int, int, int]  # (N, m, p)
    blob: bytes = field(repr=False)  # the packed float64 array (``encode_belief_message``)
    kn: bytes = field(repr=False)
    rd: bytes = field(repr=False)
    sent_at: float = 0.0
    fresh: bool = False


def decode_belief_envelope(
    payload: bytes, *, sender: str | None = None, hdvs: int | None = None, m: int | None = None, p: int | None = None
) -> BeliefEnvelope:
    """Decode and check everything of a :class:`BeliefMessage` but its numbers (``hdvs``, ``m``, ``p`` the
    shapes expected: N, state, readings): the msgpack envelope, step, sender, shape, the array's and the
    flags' lengths, the clock stamp and ``fresh``."""
    o = _unpack(payload, "ci", _BELIEF_FIELDS)
    step = _int(o, "k", 0)
    who = _str(o, "s")
    if sender is not None and who != sender:
        raise CodecError(f"sender {who!r} does not match its key (AV {sender!r})")
    sh = o["sh"]
    if type(sh) is not list or len(sh) != 3 or not all(type(d) is int and 0 < d <= 100_000 for d in sh):
        raise CodecError(f"sh: expected [HDVs, state size, readings] as 3 positive integers, got {sh!r}"[:200])
    N, mm, pp = sh
    for name, want, got in (("HDVs", hdvs, N), ("state size", m, mm), ("readings", p, pp)):
        if want is not None and got != want:
            raise CodecError(f"sh: shape {tuple(sh)} != expected ({hdvs}, {m}, {p}): {name} {got} != {want}")
    size = 8 * _belief_layout(N, mm, pp)[-1]
    blob = o["a"]
    if type(blob) is not bytes or len(blob) != size:
        got = len(blob) if type(blob) is bytes else type(blob).__name__
        raise CodecError(f"a: expected {size} bytes for shape {tuple(sh)}, got {got}")
    for name in ("kn", "rd"):
        x = o[name]
        if type(x) is not bytes or len(x) != N:
            raise CodecError(f"{name}: expected {N} bytes of 0/1, got {x!r}"[:200])
    fresh = o["fr"]
    if type(fresh) is not bool:
        raise CodecError(f"fr: expected true or false, got {fresh!r}")
    return BeliefEnvelope(step, who, (N, mm, pp), blob, o["kn"], o["rd"], _float(o, "at"), fresh)


@dataclass(frozen=True)
class BeliefBatch:
    """The checked numbers of n :class:`BeliefMessage` of one shape, stacked (first axis: the message).

    ``info`` (n, N, m, m), ``vec`` (n, N, m), ``known`` (n, N), ``trace`` (n, N, NaN where unknown),
    ``readings`` (n, N, p, NaN where absent), ``sigma`` (n, N): what fusion reads of the senders'
    beliefs, without a copy per message (``estimation/ci_diffusion.fuse`` takes :attr:`stacked`)."""

    envelopes: tuple[BeliefEnvelope, ...]
    info: np.ndarray = field(repr=False)
    vec: np.ndarray = field(repr=False)
    known: np.ndarray = field(repr=False)
    trace: np.ndarray = field(repr=False)
    readings: np.ndarray = field(repr=False)
    sigma: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.envelopes)

    @property
    def stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(info, vec, known, trace) of every message."""
        return self.info, self.vec, self.known, self.trace

    def message(self, i: int) -> BeliefMessage:
        e = self.envelopes[i]
        return BeliefMessage(
            e.step,
            e.sender,
            self.info[i],
            self.vec[i],
            self.known[i],
            self.readings[i],
            self.sigma[i],
            e.sent_at,
            self.trace[i],
            e.fresh,
        )


def _belief_layout(N: int, m: int, p: int) -> tuple[int, int, int, int, int]:
    """Where each part of a BeliefMessage's packed array ends (``encode_belief_message``): Ω's triangles, q,
    tr P, the readings, σ — the last is the array's length."""
    i1 = N * (m * (m + 1) // 2)
    i2 = i1 + N * m
    i3 = i2 + N
    i4 = i3 + N * p
    return i1, i2, i3, i4, i4 + N


def _belief_numbers(envelopes: Sequence[BeliefEnvelope]) -> BeliefBatch:
    """The numbers of ``envelopes`` (one shape) checked together: finite, flags 0/1, ``info`` positive
    definite on every block a message says it knows (symmetric it is by its layout), ``trace`` positive
    there, ``sigma`` positive where it read.  CodecError names the first part that fails (of any message)."""
    n = len(envelopes)
    N, mm, pp = envelopes[0].shape
    T = mm * (mm + 1) // 2
    i1, i2, i3, i4, size = _belief_layout(N, mm, pp)
    a = np.frombuffer(b"".join(e.blob for e in envelopes), dtype=_F8).reshape(n, size)
    if not math.isfinite(a.sum()) and not np.isfinite(a).all():  # the sum overflows only near 1e308
        parts = np.split(a, (i1, i2, i3, i4), axis=1)
        bad = next(name for name, part in zip(_BELIEF_PARTS, parts) if not np.isfinite(part).all())
        raise CodecError(f"{bad}: contains NaN or Inf")
    flags = np.frombuffer(b"".join(e.kn + e.rd for e in envelopes), dtype=np.uint8).reshape(n, 2, N)
    if flags.max(initial=0) > 1:
        which = "kn" if flags[:, 0].max(initial=0) > 1 else "rd"
        raise CodecError(f"{which}: expected bytes of 0/1")
    flags = flags.view(bool)
    known, read = flags[:, 0], flags[:, 1]
    info = a[:, :i1].reshape(n, N, T)[:, :, _triangle(mm)[1]].reshape(n, N, mm, mm)
    trace = a[:, i2:i3]
    sigma = a[:, i4:]
    if known.any():
        whole = known.all()  # the common case: no masked copies
        try:
            np.linalg.cholesky(info if whole else info[known])
        except np.linalg.LinAlgError:
            raise CodecError("info: not positive definite on a block it says it knows") from None
        if (trace if whole else trace[known]).min() <= 0:
            raise CodecError("trace: must be > 0 on every block it says it knows")
    if read.any() and sigma[read].min() <= 0:
        raise CodecError("sigma: must be > 0 where a reading is sent")
    y = a[:, i3:i4].reshape(n, N, pp)
    return BeliefBatch(
        tuple(envelopes),
        info,
        a[:, i1:i2].reshape(n, N, mm),
        known,
        np.where(known, trace, np.nan),
        np.where(read[..., None], y, np.nan),
        sigma,
    )


def decode_belief_batch(envelopes: Sequence[BeliefEnvelope]) -> tuple[BeliefBatch | None, dict[int, str]]:
    """The numbers of many checked envelopes of one shape (:func:`decode_belief_envelope`), checked in a
    handful of numpy calls for all of them: the batch of those that pass (None if none does) and, for
    each one that does not (by its index), what is wrong with it.  An AV decodes ~12 neighbours' messages
    a step (docs/decisions/traffic-runtime.md)."""
    if not envelopes:
        return None, {}
    try:
        return _belief_numbers(envelopes), {}
    except CodecError:
        if len(envelopes) == 1:
            raise
    good, errors = [], {}
    for i, e in enumerate(envelopes):  # which ones: each on its own
        try:
            _belief_numbers([e])
            good.append(e)
        except CodecError as exc:
            errors[i] = str(exc)
    return (_belief_numbers(good) if good else None), errors


def decode_belief_message(
    payload: bytes, *, sender: str | None = None, hdvs: int | None = None, m: int | None = None, p: int | None = None
) -> BeliefMessage:
    """Decode and validate a :class:`BeliefMessage`; ``hdvs``, ``m``, ``p`` the shapes expected (N, state, read):
    its envelope (:func:`decode_belief_envelope`), then its numbers (:func:`decode_belief_batch`)."""
    e = decode_belief_envelope(payload, sender=sender, hdvs=hdvs, m=m, p=p)
    batch, _ = decode_belief_batch([e])
    return batch.message(0)


# TrafficSnapshot (moving traffic, for the recorder) -------------------------------------


@dataclass(frozen=True)
class TrafficSnapshot:
    """What the recorder draws of step k of a moving-traffic run, from the world (``world/truth``).

    Attributes
    ----------
    step : k.
    vehicles : every vehicle on the road, (SUMO id, x, y, length, width).
    delivered : the arcs (u, v) whose message of k was delivered.
    active : (n,) bool, the AVs that took step k.
    reads : (n, N) bool, who read whom at k;  ``trackable`` (n, N) bool.
    err : (n, N) position errors of the AVs' posteriors of k (NaN: not scored, inf: no estimate).
    estimates : (n, N, 2) their position estimates (NaN where none).
    events : the step's events (faults in force from k, road entries, blind alarms).
    kappa : (κ-link, κ-node) of the links that exist at k (capped as ``traffic/timeline.py`` caps them), or None.
    """

    step: int
    vehicles: tuple[tuple[str, float, float, float, float], ...]
    delivered: tuple[tuple[str, str], ...]
    active: np.ndarray = field(repr=False)
    reads: np.ndarray = field(repr=False)
    trackable: np.ndarray = field(repr=False)
    err: np.ndarray = field(repr=False)
    estimates: np.ndarray = field(repr=False)
    events: tuple[str, ...] = ()
    kappa: tuple[int, int] | None = None


_SNAPSHOT_FIELDS = frozenset({"k", "veh", "dl", "act", "rd", "tk", "err", "est", "ev", "kp"})


def _raw(a: np.ndarray, dtype: str) -> dict:
    a = np.ascontiguousarray(a, dtype=dtype)
    return {"d": dtype, "s": list(a.shape), "b": a.tobytes()}


def _from_raw(obj: Any, what: str, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """An array of ``dtype`` ('|b1' or '<f8', NaN and inf allowed) of ``shape`` (None: any length)."""
    if not isinstance(obj, dict) or set(obj) != {"d", "s", "b"} or obj["d"] != dtype:
        raise CodecError(f"{what}: not a {dtype} array record")
    s, b = obj["s"], obj["b"]
    if not isinstance(s, list) or len(s) != len(shape) or not all(type(d) is int and d >= 0 for d in s):
        raise CodecError(f"{what}: bad shape {s!r}")
    if any(e is not None and e != d for e, d in zip(shape, s)):
        raise CodecError(f"{what}: shape {tuple(s)} != expected {shape}")
    dt = np.dtype(dtype)
    if not isinstance(b, bytes) or len(b) != math.prod(s) * dt.itemsize:
        raise CodecError(f"{what}: its bytes do not fit shape {tuple(s)}")
    a = np.frombuffer(b, dtype=dt).reshape(s)
    if dtype == "|b1" and not np.isin(np.frombuffer(b, dtype=np.uint8), (0, 1)).all():
        raise CodecError(f"{what}: not booleans")
    if dtype == "<f8" and np.isneginf(a).any():
        raise CodecError(f"{what}: contains -inf")
    return a


def encode_traffic_snapshot(s: TrafficSnapshot) -> bytes:
    return _pack(
        "tf",
        {
            "k": s.step,
            "veh": [[v[0], float(v[1]), float(v[2]), float(v[3]), float(v[4])] for v in s.vehicles],
            "dl": [list(a) for a in s.delivered],
            "act": _raw(s.active, "|b1"),
            "rd": _raw(s.reads, "|b1"),
            "tk": _raw(s.trackable, "|b1"),
            "err": _raw(s.err, "<f8"),
            "est": _raw(s.estimates, "<f8"),
            "ev": list(s.events),
            "kp": None if s.kappa is None else [int(s.kappa[0]), int(s.kappa[1])],
        },
    )


def decode_traffic_snapshot(payload: bytes, *, avs: int | None = None, hdvs: int | None = None) -> TrafficSnapshot:
    """Decode and validate a :class:`TrafficSnapshot` of ``avs`` AVs and ``hdvs`` HDVs."""
    o = _unpack(payload, "tf", _SNAPSHOT_FIELDS)
    veh = o["veh"]
    ok = isinstance(veh, list) and all(
        isinstance(v, list)
        and len(v) == 5
        and isinstance(v[0], str)
        and all(isinstance(x, float) and math.isfinite(x) for x in v[1:])
        for v in veh
    )
    if not ok:
        raise CodecError("vehicles: expected [[sumo id, x, y, length, width], ...]")
    dl = o["dl"]
    if not isinstance(dl, list) or not all(
        isinstance(a, list) and len(a) == 2 and all(type(x) is str for x in a) for a in dl
    ):
        raise CodecError("delivered: expected [[u, v], ...]")
    ev = o["ev"]
    if not isinstance(ev, list) or not all(type(e) is str for e in ev):
        raise CodecError("events: expected a list of strings")
    kp = o["kp"]
    if kp is not None and not (isinstance(kp, list) and len(kp) == 2 and all(type(x) is int and x >= 0 for x in kp)):
        raise CodecError(f"kappa: expected null or [κ-link, κ-node] (integers >= 0), got {kp!r}")
    act = _from_raw(o["act"], "active", "|b1", (avs,))
    n = act.shape[0]
    reads = _from_raw(o["rd"], "reads", "|b1", (n, hdvs))
    N = reads.shape[1]
    return TrafficSnapshot(
        _int(o, "k", 1),
        tuple((v[0], v[1], v[2], v[3], v[4]) for v in veh),
        tuple((a[0], a[1]) for a in dl),
        act,
        reads,
        _from_raw(o["tk"], "trackable", "|b1", (n, N)),
        _from_raw(o["err"], "err", "<f8", (n, N)),
        _from_raw(o["est"], "estimates", "<f8", (n, N, 2)),
        tuple(ev),
        None if kp is None else (kp[0], kp[1]),
    )
