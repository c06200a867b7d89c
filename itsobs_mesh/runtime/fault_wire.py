"""The fault protocol on the wire: a fault as ``ctl/`` arguments and back, and the request to the launcher.

One codec for every process: a :class:`codec.Control` ``(kind, {at, link, direction, av, avs, p,
ms})`` is a :class:`itsobs_mesh.scenario.FaultSpec`.  :func:`fault_to_args` writes it;
:func:`fault_from_control` reads it strictly, against the scenario (an unknown kind, AV or link,
a missing or extra field, a number out of range: :class:`FaultRequestError` naming it).  The
coordinator reads requests with it, the recorder the published ``ctl/fault`` events — so a
malformed message is refused everywhere, never turned into a half-empty fault.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from itsobs_mesh.fault_kind import FaultKind
from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.keys import CTL_REQUEST, Keys

if TYPE_CHECKING:
    from itsobs_mesh.scenario import FaultSpec, Scenario

#: Fields a request may carry besides the fault's own: ``at`` (scheduled faults) and ``source``.
REQUEST_FIELDS = frozenset({"at", "source"})
#: Fields the coordinator adds to a fault it publishes on ``ctl/fault``.
PUBLISHED_FIELDS = frozenset({"at", "id", "seq", "state", "raised", "cleared"})


class FaultRequestError(ValueError):
    """A fault request that cannot be applied; the message names the unknown AV, link or field."""


def fault_to_args(f: "FaultSpec") -> dict:
    """A FaultSpec as ``ctl/`` fault arguments (the kind is the control's command)."""
    return {"at": f.at, **f.to_fields()}


def _number(kind: FaultKind, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        if kind is FaultKind.LOSS:
            raise FaultRequestError(f"loss: p must be a probability in [0, 1], got {value!r}")
        raise FaultRequestError(f"{kind.value}: ms must be a number >= 0, got {value!r}")
    if kind is FaultKind.LOSS and value > 1:
        raise FaultRequestError(f"loss: p must be a probability in [0, 1], got {value!r}")
    if value == float("inf"):
        raise FaultRequestError(f"{kind.value}: {kind.parameter} must be finite, got {value!r}")
    return float(value)


def fault_from_control(c: codec.Control, scenario: "Scenario", at: int | None = None) -> "FaultSpec":
    """The FaultSpec a ``ctl/`` control carries, validated against ``scenario``.

    ``at`` given: a request (the coordinator decides its step; it may carry ``at`` and ``source``).
    ``at`` None: a published fault, whose ``at`` must be a step number (it may carry the fields the
    coordinator adds).  Raises :class:`FaultRequestError` naming what is wrong.
    """
    from itsobs_mesh.scenario import FaultSpec

    kind = FaultKind.parse(c.command)
    if kind is None:
        raise FaultRequestError(f"unknown fault kind {c.command!r} (expected one of {', '.join(FaultKind.names())})")
    a = c.args
    extra = sorted(set(a) - kind.fields - (REQUEST_FIELDS if at is not None else PUBLISHED_FIELDS))
    if extra:
        raise FaultRequestError(f"{kind.value}: {extra[0]!r} is not an argument of this fault")
    if at is None:
        at = a.get("at")
        if isinstance(at, bool) or not isinstance(at, int) or at < 0:
            raise FaultRequestError(f"{kind.value}: 'at' must be a step number, got {at!r}")
    ids = scenario.av_ids
    known = f"AVs of {scenario.name}: {', '.join(ids)}"
    if kind.is_link_fault:
        link = a.get("link")
        if not (isinstance(link, (list, tuple)) and len(link) == 2 and all(isinstance(x, str) for x in link)):
            raise FaultRequestError(f"{kind.value}: needs link [u, v], got {link!r}")
        for x in link:
            if x not in ids:
                raise FaultRequestError(f"{kind.value}: unknown AV {x!r} ({known})")
        u, v = link
        directed = scenario.network.directed
        direction = a.get("direction", "forward" if directed else "both")
        if direction not in ("both", "forward"):
            raise FaultRequestError(f"{kind.value}: direction {direction!r}, expected 'both' or 'forward'")
        arcs = scenario.fault_arcs()
        if (direction == "forward" and (u, v) not in arcs) or not ({(u, v), (v, u)} & arcs):
            raise FaultRequestError(f"{kind.value}: no link {u} -> {v} in the network of {scenario.name}")
        value = _number(kind, a.get(kind.parameter)) if kind.parameter else 0.0
        p = value if kind is FaultKind.LOSS else 0.0
        ms = value if kind is FaultKind.DELAY else 0.0
        return FaultSpec(at, kind.value, (u, v), direction, None, (), p, ms)
    if kind.target == "av":
        av = a.get("av")
        if av not in ids:
            raise FaultRequestError(f"{kind.value}: unknown AV {av!r} ({known})")
        return FaultSpec(at, kind.value, None, "both", av)
    avs = a.get("avs")
    if not (isinstance(avs, (list, tuple)) and avs and all(isinstance(x, str) for x in avs)):
        raise FaultRequestError(f"{kind.value}: needs a non-empty list of AVs, got {avs!r}")
    bad = [x for x in avs if x not in ids]
    if bad:
        raise FaultRequestError(f"{kind.value}: unknown AV {bad[0]!r} ({known})")
    return FaultSpec(at, kind.value, None, "both", None, tuple(avs))


def request_fault(session, keys: Keys, control: codec.Control, timeout: float) -> dict:
    """Send a fault request to the launcher and return its JSON reply (``{"ok": False, "error"}`` if none)."""
    for reply in session.get(keys.ctl(CTL_REQUEST), payload=codec.encode_control(control), timeout=timeout):
        try:
            return json.loads(reply.ok.payload.to_bytes())
        except Exception:
            continue
    return {"ok": False, "error": f"no launcher of run {keys.run!r} answered within {timeout:g} s", "no_reply": True}
