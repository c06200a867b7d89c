"""An agent's ``av/<id>/status`` reply as ``status`` and the launcher read it: validated, or refused.

A reply is a JSON object from whoever answers the query; in the plain layout that can be anyone.
It is used only if it names the AV of the key it came on and every field the readers use has its
type (counts are integers, neighbour lists are lists of AV ids, ...); anything else is refused
with a reason naming the key and field, and the reader goes on with the other replies.
"""

from __future__ import annotations

import json
from typing import Any

from itsobs_mesh.runtime.keys import Keys

_INT = "an integer"
_INT_OR_NULL = "an integer or null"
_NUMBER_OR_NULL = "a number or null"
_BOOL = "true or false"
_STR = "a string"
_IDS = "a list of AV ids"
_COUNTS = "a map of AV id to count"
_ISOLATIONS = "a list of {step: integer, isolated: AV id}"
_SPANS = "a list of {start_step: integer, end_step: integer or null, predicted_only: list of HDV ids}"

#: The fields ``status`` prints or the launcher sums, and what each must be.
FIELDS = {
    "run": _STR,
    "mode": _STR,
    "pid": _INT,
    "step": _INT,
    "steps": _INT,
    "ready": _BOOL,
    "done": _BOOL,
    "world_seen": _BOOL,
    "fresh": _BOOL,
    "fault_seq": _INT,
    "in_neighbours": _IDS,
    "heard_last": _IDS,
    "missed_last": _IDS,
    "absent_last": _IDS,
    "present_nbrs": _IDS,
    "certificate": _NUMBER_OR_NULL,
    "gate_flags": _COUNTS,
    "isolated": _ISOLATIONS,
    "suspected": _ISOLATIONS,
    "fallback": _SPANS,
    "received": _INT,
    "deadline_misses": _INT,
    "decode_errors": _INT,
    "late": _INT,
    "stalls": _INT,
    "miss_first": _INT_OR_NULL,
    "miss_last": _INT_OR_NULL,
}


class StatusReplyError(ValueError):
    """A status reply that cannot be used; the message names the key and the field."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _fits(v: Any, want: str) -> bool:
    if want == _INT:
        return _is_int(v)
    if want == _INT_OR_NULL:
        return v is None or _is_int(v)
    if want == _NUMBER_OR_NULL:
        return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))
    if want == _BOOL:
        return isinstance(v, bool)
    if want == _STR:
        return isinstance(v, str)
    if want == _IDS:
        return isinstance(v, list) and all(isinstance(x, str) for x in v)
    if want == _ISOLATIONS:
        return isinstance(v, list) and all(
            isinstance(r, dict)
            and set(r) == {"step", "isolated"}
            and _is_int(r["step"])
            and isinstance(r["isolated"], str)
            for r in v
        )
    if want == _SPANS:
        return isinstance(v, list) and all(
            isinstance(r, dict)
            and set(r) == {"start_step", "end_step", "predicted_only"}
            and _is_int(r["start_step"])
            and (r["end_step"] is None or _is_int(r["end_step"]))
            and isinstance(r["predicted_only"], list)
            and all(isinstance(h, str) for h in r["predicted_only"])
            for r in v
        )
    return isinstance(v, dict) and all(isinstance(k, str) and _is_int(n) for k, n in v.items())  # _COUNTS


def read_status_reply(key: str, payload: bytes, keys: Keys) -> dict:
    """The status dict of a reply on ``key``; StatusReplyError if it is not one an agent would send."""
    av = keys.av_of(key, "status")
    if av is None:
        raise StatusReplyError(f"{key}: not the status key of an AV of run {keys.run!r}")
    try:
        st = json.loads(payload)
    except (UnicodeDecodeError, ValueError) as exc:
        raise StatusReplyError(f"{key}: not JSON ({exc})") from None
    if not isinstance(st, dict):
        raise StatusReplyError(f"{key}: expected a JSON object, got {type(st).__name__}")
    if st.get("av") != av:
        raise StatusReplyError(f"{key}: field av: expected {av!r} (the AV of the key), got {st.get('av')!r}")
    for name, want in FIELDS.items():
        if name in st and not _fits(st[name], want):
            raise StatusReplyError(f"{key}: field {name}: expected {want}, got {st[name]!r:.60}")
    return st
