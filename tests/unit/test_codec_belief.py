"""The moving-traffic wire message (codec.BeliefMessage): lossless for the CI step, strict on garbage."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgpack
import numpy as np
import pytest

from itsobs_mesh.estimation.ci_diffusion import Belief, FilterModel, ci_diffusion_step
from itsobs_mesh.runtime.codec import (
    BeliefMessage,
    CodecError,
    decode_belief_message,
    encode_belief_message,
)
from itsobs_mesh.scenario import load_scenario
from itsobs_mesh.traffic.sensing import sensing_plan
from itsobs_mesh.traffic.simulate import simulate_traffic

MERGE = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "highway-merge.toml"


@pytest.fixture(scope="module")
def frames():
    sc = load_scenario(MERGE)
    got = []
    simulate_traffic(sc, steps=30, on_step=got.append)
    plan = sensing_plan(sc)
    fm = FilterModel.from_model(sc.motion_model(), sc.model.input.variance, plan.indices)
    return sc, fm, plan, got


def _message(frame, plan, i: int, sender: str) -> BeliefMessage:
    b = frame.beliefs[i]
    y = np.where(frame.reads[i][:, None], frame.snap.hdv_truth[:, list(plan.indices)] + 0.25, np.nan)
    return BeliefMessage(frame.k, sender, b.info, b.vec, b.known, y, np.nan_to_num(plan.sigma[i], nan=1.0), 12.5)


def test_a_real_belief_travels_bit_for_bit_and_the_step_on_it_is_unchanged(frames):
    sc, fm, plan, got = frames
    frame = got[-1]
    N, m, p = len(sc.hdv_ids), sc.motion_model().m, len(plan.indices)
    for i, a in enumerate(sc.av_ids[:3]):
        msg = _message(frame, plan, i, a)
        back = decode_belief_message(encode_belief_message(msg), sender=a, hdvs=N, m=m, p=p)
        assert back.step == frame.k and back.sender == a and back.sent_at == 12.5
        for name in ("info", "vec", "known", "sigma"):
            assert np.array_equal(getattr(back, name), getattr(msg, name)), name
        assert np.array_equal(np.isnan(back.readings), np.isnan(msg.readings))
        assert np.array_equal(np.nan_to_num(back.readings), np.nan_to_num(msg.readings))
    # AV 0's step on AV 1's decoded message equals its step on AV 1's belief in memory
    own, nb = frame.beliefs[0], frame.beliefs[1]
    msg = _message(frame, plan, 1, sc.av_ids[1])
    back = decode_belief_message(encode_belief_message(msg))
    heard = Belief(back.info, back.vec, back.known)
    ys = np.stack([msg.readings, back.readings])
    sg = np.stack([msg.sigma, back.sigma])
    direct = ci_diffusion_step(fm, own, [nb], ys, sg)
    wired = ci_diffusion_step(fm, own, [heard], ys, sg)
    assert np.array_equal(direct.info, wired.info) and np.array_equal(direct.vec, wired.vec)
    assert frame.beliefs[1].known.any()  # the run had something to send


def _payload(frames, **change) -> bytes:
    sc, _, plan, got = frames
    raw = msgpack.unpackb(encode_belief_message(_message(got[-1], plan, 1, sc.av_ids[1])), raw=False)
    raw.update(change)
    return msgpack.packb(raw, use_bin_type=True)


def _packed(frames, info=None, vec=None, **fields) -> bytes:
    """AV 1's last message with its Ω or q replaced (through the encoder: the layout stays valid) and
    then any envelope field replaced."""
    sc, _, plan, got = frames
    msg = _message(got[-1], plan, 1, sc.av_ids[1])
    if info is not None or vec is not None:
        msg = dataclasses.replace(
            msg, info=msg.info if info is None else info, vec=msg.vec if vec is None else vec, trace=msg.trace
        )
    raw = msgpack.unpackb(encode_belief_message(msg), raw=False)
    raw.update(fields)
    return msgpack.packb(raw, use_bin_type=True)


def test_garbage_is_rejected_with_the_field(frames):
    sc, _, plan, got = frames
    b = got[-1].beliefs[1]
    N, m = b.vec.shape
    p = len(plan.indices)
    j = int(np.flatnonzero(b.known)[0])
    bad_pd = b.info.copy()
    bad_pd[j] = -np.eye(m)
    nan = b.vec.copy()
    nan[0, 0] = np.nan
    good = msgpack.unpackb(_packed(frames), raw=False)
    blob = np.frombuffer(good["a"], dtype="<f8").copy()
    no_sigma = blob.copy()
    no_sigma[-N:] = 0.0  # σ is the last N numbers
    cases = {
        "info: not positive definite": {"info": bad_pd},
        "vec: contains NaN": {"vec": nan},
        "a: expected .* for shape": {"sh": [N + 1, m, p]},  # a shape its numbers do not fill
        "sh: expected": {"sh": [N, m]},
        "a: expected": {"a": good["a"][:-8]},
        "kn: expected": {"kn": [1] * N},
        "kn: expected bytes of 0/1": {"kn": bytes([2] * N)},
        "sigma: must be > 0": {"a": no_sigma.tobytes(), "rd": bytes([1] * N)},
        "fr: expected": {"fr": 1},
        "unexpected x": {"x": 1},
    }
    for reason, change in cases.items():
        with pytest.raises(CodecError, match=reason):
            decode_belief_message(_packed(frames, **change))
    with pytest.raises(CodecError, match="does not match its key"):
        decode_belief_message(_packed(frames), sender="someone-else")
    with pytest.raises(CodecError, match="shape"):
        decode_belief_message(_packed(frames), hdvs=N + 1)
    with pytest.raises(CodecError, match="not msgpack|not a msgpack map"):
        decode_belief_message(b"\xc1garbage")


def test_fuzzed_messages_decode_or_fail_with_a_codec_error(frames):
    """500 mutations of a real message (seeded): flipped bytes, truncations, fields swapped for other values.
    Each one either decodes to a message as strict as a real one (finite, Ω positive definite where known)
    or raises CodecError; never another exception."""
    sc, _, plan, got = frames
    N, m, p = len(sc.hdv_ids), sc.motion_model().m, len(plan.indices)
    good = _packed(frames)
    fields = msgpack.unpackb(good, raw=False)
    values = [None, True, 0, -1, 2**40, 1.5, "x", b"", b"\x00" * 8, [], [N, m, p], {"d": "<f8"}, [1] * N]
    rng = np.random.default_rng(20261217)
    outcomes = {"decoded": 0, "rejected": 0}
    for _ in range(500):
        kind = rng.integers(3)
        if kind == 0:
            raw = bytearray(good)
            for at in rng.integers(len(raw), size=rng.integers(1, 6)):
                raw[at] = int(rng.integers(256))
            payload = bytes(raw)
        elif kind == 1:
            payload = good[: int(rng.integers(len(good)))]
        else:
            o = dict(fields)
            o[sorted(o)[int(rng.integers(len(o)))]] = values[int(rng.integers(len(values)))]
            payload = msgpack.packb(o, use_bin_type=True)
        try:
            back = decode_belief_message(payload, hdvs=N, m=m, p=p)
        except CodecError:
            outcomes["rejected"] += 1
            continue
        outcomes["decoded"] += 1
        assert np.isfinite(back.info).all() and np.isfinite(back.vec).all()
        assert np.array_equal(back.info, np.swapaxes(back.info, 1, 2))
        if back.known.any():
            np.linalg.cholesky(back.info[back.known])
    assert outcomes["rejected"] > 100 and outcomes["decoded"] > 0, outcomes


def test_a_belief_message_is_smaller_than_its_arrays(frames):
    """Ω travels as its upper triangle: the payload is below what the full arrays take."""
    sc, _, plan, got = frames
    msg = _message(got[-1], plan, 1, sc.av_ids[1])
    full = 8 * (msg.info.size + msg.vec.size + msg.readings.size + 2 * msg.sigma.size)
    assert len(encode_belief_message(msg)) < full
