"""An agent's inbox: the world's ticks and its in-neighbours' messages, filed by step, with the rules
for what is kept (pure: no Zenoh, no threads, no clock of its own).

Rules (docs/design.md §5):

* A neighbour's message is decoded and validated when it is filed; what fails is dropped and
  counted, never stored.  Per (sender, step) the first valid message is kept and later ones are
  duplicates: a flood of garbage look-alikes costs their own decoding, nothing else, and storage is
  one message per (sender, step) of the steps kept.
* Steps kept: from the AV's next step up to ``LOCKSTEP_AHEAD`` past the newest step it knows the world
  reached (its newest tick, or its last completed step).  Older steps are stale (in realtime a
  message up to ``STALE_KEEP`` steps old is *late*, counted as such); further ahead is an error —
  except while the AV may be left behind (lockstep after the start: paused or cut off, it can get
  its neighbours' messages of the current step before the tick it will skip to; or a restart before
  its first tick), when the newest ``LOCKSTEP_AHEAD + 1`` such steps are held *provisionally*.  The
  next tick settles them: those still more than ``LOCKSTEP_AHEAD`` past it are dropped and counted —
  a forged message for step k+50 is never used.
* A message on a delayed arc becomes usable ``delay`` ms after it arrived.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from itsobs_mesh.runtime import codec

LOCKSTEP_AHEAD = 2  # a neighbour may be at most this many steps past the newest step the world reached
STALE_KEEP = 50  # realtime: messages this many steps old are "late" (counted), older are errors
PROVISIONAL_STEPS = LOCKSTEP_AHEAD + 1  # an AV left behind needs the current step's messages only


@dataclass(frozen=True)
class Filed:
    """What became of one filed message: kept, late, or dropped with a reason (an error)."""

    kept: bool = False
    late: bool = False
    error: str = ""


KEPT, LATE = Filed(kept=True), Filed(late=True)


@dataclass
class Inbox:
    """One AV's ticks and neighbours' messages by step.

    ``me``, ``dim``: the AV and its state size; the matrix caches are the decoders' (seeded before the
    run by ``AgentCore.prepare``).  A moving-traffic run's inbox has ``traffic`` = (N, p), its ticks'
    readings shape, and ``decode`` (payload, sender) -> message for its neighbours' BeliefMessages."""

    me: str
    dim: int | None
    traffic: tuple[int, int] | None = None
    decode: Callable[[bytes, str], Any] | None = field(default=None, repr=False)
    own_matrices: codec.MatrixCache = field(default_factory=codec.MatrixCache, repr=False)
    matrices: codec.MatrixCache = field(default_factory=codec.MatrixCache, repr=False)
    ticks: dict[int, codec.SensorReading] = field(default_factory=dict)
    # step -> sender -> (message, monotonic time from which it may be used)
    msgs: dict[int, dict[str, tuple[codec.AvMessage, float]]] = field(default_factory=dict)
    newest_tick: int = 0  # the newest step of a tick received (taken or not)
    # moving traffic: a lockstep AV takes every tick in order (the world ticks every AV at every step and
    # goes on without the idle ones, whose ticks queue: none may be skipped, a step it is on the road in
    # could be among them)
    in_order: bool = False

    # ------------------------------------------------------------------ ticks
    def file_tick(self, payload: bytes, done: int) -> tuple[codec.SensorReading | None, str]:
        """Decode and file a tick; ``done`` is the AV's last completed step.  Returns (the reading, "") or
        (None, why it was dropped)."""
        try:
            r = codec.decode_sensor(payload, av=self.me, dim=self.dim, cache=self.own_matrices, traffic=self.traffic)
        except codec.CodecError as exc:
            return None, str(exc)
        if (r.traffic is None) != (self.traffic is None):
            return None, "a moving-traffic tick on a fixed-network run, or the other way round"
        if r.step <= done or r.step in self.ticks:
            return None, f"stale or duplicate sensor step {r.step} (finished {done})"
        self.ticks[r.step] = r
        self.newest_tick = max(self.newest_tick, r.step)
        return r, ""

    def settle_provisional(self, done: int) -> list[tuple[str, int]]:
        """Drop the messages held for steps more than ``LOCKSTEP_AHEAD`` past the newest step the world
        reached (after a tick arrived); returns their (sender, step)."""
        limit = max(done, self.newest_tick) + LOCKSTEP_AHEAD
        dropped = []
        for s in [s for s in self.msgs if s > limit]:
            dropped.extend((j, s) for j in self.msgs.pop(s))
        return dropped

    def skip_to(self, step: int) -> int | None:
        """The tick to jump to instead of the one of ``step``, if any.

        Lockstep: a tick past ``step`` means the world went on without this AV (paused or cut off, or it
        joins a running run): skip to its current step, the newest tick (a resumed AV that took its
        ticks in turn spent seconds on stale steps while its neighbours waited for it).  Realtime: only
        when the tick of ``step`` is missing (the AV fell behind the world's clock, or joins a running
        run), to the oldest tick it still has (a step whose next tick is here does not wait)."""
        later = [s for s in self.ticks if s > step]
        if not later or (self.in_order and step in self.ticks):
            return None
        newest = max(later)
        if self.ticks[newest].deadline_ms == 0:
            return newest
        return None if step in self.ticks else min(later)

    def drop_ticks_before(self, step: int) -> None:
        for s in [s for s in self.ticks if s < step]:
            del self.ticks[s]

    # ------------------------------------------------------------------ neighbours' messages
    def file_message(
        self, sender: str, payload: bytes, *, done: int, realtime: bool, behind_until: int, usable_at: float
    ) -> Filed:
        """Decode, validate and file ``sender``'s message.  ``done``: the AV's last completed step;
        ``behind_until``: while the AV may be left behind, the last step a far message may be of (then far
        steps are held provisionally, see the module docstring), else 0; ``usable_at``: when it may be
        used (its arrival, plus an arc's delay)."""
        step = codec.peek_av_step(payload)  # the step first: most rejections need no decoding
        m = None
        if step is None:  # not laid out as our encoder does: decode it here, to name what is wrong
            try:
                m = self._decode(payload, sender)
            except codec.CodecError as exc:
                return Filed(error=str(exc))
            step = m.step
        if step <= done:
            if realtime and step > done - STALE_KEEP:
                return LATE
            return Filed(error=f"stale step {step} (this AV finished step {done})")
        limit = max(done, self.newest_tick) + LOCKSTEP_AHEAD
        if step > limit and step > behind_until:
            return Filed(error=f"future step {step} (the world is at step {max(done, self.newest_tick)})")
        held = self.msgs.get(step)
        if held is not None and sender in held:
            return Filed(error=f"duplicate message for step {step}")
        if m is None:
            try:
                m = self._decode(payload, sender)
            except codec.CodecError as exc:
                return Filed(error=str(exc))
            if m.step != step:
                return Filed(error=f"its step {m.step} is not the step {step} it looked like")
        if held is None:
            held = self.msgs[step] = {}
        held[sender] = (m, usable_at)
        if step > limit:  # provisional: keep the newest few such steps
            far = sorted(s for s in self.msgs if s > limit)
            for s in far[:-PROVISIONAL_STEPS]:
                del self.msgs[s]
        return KEPT

    def _decode(self, payload: bytes, sender: str):
        if self.decode is not None:
            return self.decode(payload, sender)
        return codec.decode_av_message(payload, sender=sender, dim=self.dim, cache=self.matrices)

    def heard(self, step: int, now: float) -> tuple[dict[str, codec.AvMessage], float | None]:
        """The messages of ``step`` usable at ``now``, and when the next one held becomes usable (or None)."""
        got: dict[str, codec.AvMessage] = {}
        later = None
        for j, (m, at) in self.msgs.get(step, {}).items():
            if at <= now:
                got[j] = m
            elif later is None or at < later:
                later = at
        return got, later

    def drop_messages_through(self, step: int) -> None:
        for s in [s for s in self.msgs if s <= step]:
            del self.msgs[s]
