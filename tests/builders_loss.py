"""A built case for the fallback (estimation/fallback.py): a certified design that leans on the consensus.

Three AVs on a triangle track one NCV HDV; a and b read its position (σ = 0.2 m), c reads nothing.  AV a
puts 0.8 of its weight on b and runs 8× the local Kalman gain: on its own that gain overshoots
(ρ((I − K_a C_aᵀC_a) A) = 1.105), in the consensus the design is certified (ρ = 0.861).  Under heavy
i.i.d. loss a is alone most steps: the jump system is mean-square unstable (ρ_ms = 1.128 at p = 0.95,
design/arc_loss.py) and the plain observer diverges, a's error first.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from itsobs_mesh.analysis.decomposition import hdv_blocks
from itsobs_mesh.design.record import certified_design
from itsobs_mesh.scenario import FaultSpec, parse_scenario

TOML = """
[scenario]
name = "consensus-reliant"
steps = 1200
seed = 3
dt = 0.05

[model]
kind = "ncv"
q = 0.5
input = { kind = "gaussian", sigma = 1.0 }

[[hdv]]
id = "h"
initial = [10.0, 1.0, 0.0, 0.0]

[[av]]
id = "a"
position = [0.0, 0.0]
sensors = [{ hdv = "h", measure = "position", sigma = 0.2 }]

[[av]]
id = "b"
position = [5.0, 0.0]
sensors = [{ hdv = "h", measure = "position", sigma = 0.2 }]

[[av]]
id = "c"
position = [10.0, 0.0]
sensors = []

[network]
links = [["a", "b"], ["b", "c"], ["c", "a"]]
weights = "uniform"
"""

AGGRESSION = 8.0  # a's gain / the local Kalman gain
WEIGHTS = np.array([[[0.1, 0.8, 0.1], [0.1, 0.8, 0.1], [0.4, 0.4, 0.2]]])


def consensus_reliant(loss: float = 0.0, start: int = 100, end: int = 900, faults: str = ""):
    """(scenario, design, local Kalman steady MSE of a sensing AV): every link loses with probability
    ``loss`` from ``start`` to ``end`` (no loss fault when 0)."""
    s = parse_scenario(TOML + faults, "consensus-reliant")
    if loss > 0.0:
        from itsobs_mesh.campaign.runs import with_faults

        on = tuple(FaultSpec(start, "loss", link=link, p=loss) for link in s.network.links)
        off = tuple(FaultSpec(end, "loss", link=link, p=0.0) for link in s.network.links)
        s = with_faults(s, s.faults + on + off)
    b = hdv_blocks(s)[0]
    C, R = b.C[0], b.R[0]
    P = scipy.linalg.solve_discrete_are(b.A.T, C.T, b.Q, R)  # the prior's steady covariance
    K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    posterior = (np.eye(b.m) - K @ C) @ P
    gains = np.zeros((3, 1, b.m, b.m))
    gains[0, 0] = AGGRESSION * K @ C
    gains[1, 0] = K @ C
    design = certified_design(s, "consensus-reliant (built)", WEIGHTS, gains)
    return s, design, float(np.trace(posterior)) / b.m
