"""A traffic run whose AVs share their beliefs only as encoded BeliefMessages equals simulate_traffic.

The world (traffic/world.py) says which arcs deliver and what each AV read; each AV keeps only its own
belief and steps on the messages it decodes (fusing the decoded messages themselves, with the trace
their sender computed) — what a distributed run does, without Zenoh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from itsobs_mesh.estimation.ci_diffusion import Belief, FilterModel, ci_diffusion_step
from itsobs_mesh.runtime.codec import BeliefMessage, decode_belief_message, encode_belief_message
from itsobs_mesh.scenario import load_scenario
from itsobs_mesh.traffic.simulate import simulate_traffic
from itsobs_mesh.traffic.world import TrafficWorld

MERGE = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "highway-merge.toml"
STEPS = 80


def test_message_passing_equals_simulate():
    sc = load_scenario(MERGE)
    reference = []
    simulate_traffic(sc, steps=STEPS, on_step=lambda f: reference.append(f.beliefs))
    av_ids, N = sc.av_ids, len(sc.hdv_ids)
    m = sc.motion_model().m
    exchanged = 0
    with TrafficWorld(sc, sc.seed) as world:
        fm = FilterModel.from_model(sc.motion_model(), sc.model.input.variance, world.plan.indices)
        p = len(world.plan.indices)
        belief = {i: Belief.initial(fm, N) for i in range(len(av_ids))}
        for k in range(1, STEPS + 1):
            w = world.step()
            bus = {
                a: encode_belief_message(
                    BeliefMessage(
                        k,
                        a,
                        belief[i].info,
                        belief[i].vec,
                        belief[i].known,
                        w.readings[i],
                        world.sigma[i],
                        trace=belief[i].trace,
                    )
                )
                for i, a in enumerate(av_ids)
                if w.active_mask[i]
            }
            new = {}
            for i, a in enumerate(av_ids):
                if not w.active_mask[i]:
                    continue
                # only the arcs the world says deliver: j -> i
                heard = [
                    decode_belief_message(bus[av_ids[j]], sender=av_ids[j], hdvs=N, m=m, p=p) for j in w.senders[i]
                ]
                exchanged += len(heard)
                own = decode_belief_message(bus[a], sender=a, hdvs=N, m=m, p=p)
                new[i] = ci_diffusion_step(
                    fm,
                    belief[i],
                    heard,  # as the agent does (runtime/agent/traffic.py): the decoded messages themselves
                    np.stack([own.readings, *(h.readings for h in heard)]),
                    np.stack([own.sigma, *(h.sigma for h in heard)]),
                )
            belief.update(new)
            for i in range(len(av_ids)):
                ref = reference[k - 1][i]
                assert np.array_equal(belief[i].known, ref.known), (k, i)
                assert np.allclose(belief[i].info, ref.info, rtol=1e-12, atol=1e-9), (k, i)
                assert np.allclose(belief[i].vec, ref.vec, rtol=1e-12, atol=1e-9), (k, i)
                known = ref.known
                assert np.abs(belief[i].mean[known] - ref.mean[known]).max(initial=0.0) <= 1e-9, (k, i)
    assert exchanged > STEPS  # the AVs did hear each other
