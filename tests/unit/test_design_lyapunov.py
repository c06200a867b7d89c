"""The per-coordinate-group Lyapunov solves (design/lyapunov.py) equal the whole-block ones, and the
L-BFGS window stop of effort "full" never ends before fast's rule."""

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from itsobs_mesh import design as D
from itsobs_mesh.design.covariance import block_solution
from itsobs_mesh.design.lyapunov import solve_groups, state_groups
from itsobs_mesh.design.optimiser import FULL_STALL
from itsobs_mesh.design.solver import lbfgs
from itsobs_mesh.scenario import load_scenario

FIG1 = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "paper-fig1.toml"


def _whole_block(block, K):
    """Certificate and covariance of the block solved as one matrix (scipy's solver for P)."""
    Phi = D.block_closed_loop(block, K)
    cert = D.certify_matrix(Phi, block.hdv)
    if cert.rho >= 1.0:
        return cert, None
    P = scipy.linalg.solve_discrete_lyapunov(Phi, D.block_noise(block, K))
    return cert, 0.5 * (P + P.T)


@pytest.mark.parametrize("mode", ["paper", "per-hdv"])
def test_group_split_equals_the_whole_block_solve(mode):
    """Fig. 1's blocks (2 AV-major axes of 3 states each) split into x and y; ρ, the Lyapunov bound and P
    per group equal the whole-block solve to 1e-9, nominal and on every single failure."""
    s = load_scenario(FIG1)
    d = D.design_scenario(s, mode, fault_tolerant=False)
    nets = [None] + [fnet for _, fnet in D.single_failure_networks(s)]
    checked = 0
    for net in nets:
        for h, b in enumerate(D.hdv_blocks(s, d.weights, net)):
            K = d.gains[:, h]
            Phi, Sigma = D.block_closed_loop(b, K), D.block_noise(b, K)
            groups = state_groups(b.m, Phi, Sigma)
            assert len(groups) == 2 and sorted(np.concatenate(groups)) == list(range(Phi.shape[0]))
            whole, P_whole = _whole_block(b, K)
            cert, P = block_solution(b, K)
            if whole.rho >= 1.0:  # an unobservable mode: eigenvalues of its Jordan block at 1 are only
                # accurate to ~eps^(1/3), in either solve; neither certifies it
                assert cert.rho == pytest.approx(whole.rho, abs=1e-5)
                assert D.block_spectral_radius(b, K) == pytest.approx(whole.rho, abs=1e-5)
                assert not cert.certified and not whole.certified and np.all(np.isinf(P))
                continue
            assert cert.rho == pytest.approx(whole.rho, abs=1e-9)
            assert D.block_spectral_radius(b, K) == pytest.approx(whole.rho, abs=1e-9)
            assert cert.certified == whole.certified
            assert cert.lyapunov_bound == pytest.approx(whole.lyapunov_bound, abs=1e-9)
            assert cert.residual < 1e-9 and whole.residual < 1e-9
            assert np.max(np.abs(P - P_whole)) <= 1e-9 * np.max(np.abs(P_whole))
            alone = D.certify(b, K)  # the certificate without the covariance: the same groups, X alone
            assert alone.rho == cert.rho and alone.certified
            assert alone.lyapunov_bound == pytest.approx(cert.lyapunov_bound, abs=1e-12)
            checked += 1
    assert checked >= 10


def test_identical_axes_are_solved_once_and_coupling_gains_join_them():
    """x and y of a Fig. 1 block have equal Φ and Σ bit for bit: one solve serves both.  A gain that couples
    x and y joins them into one group, and the split still equals the whole-block solve."""
    s = load_scenario(FIG1)
    d = D.design_scenario(s, "per-hdv", fault_tolerant=False)
    b = D.hdv_blocks(s, d.weights)[0]
    K = d.gains[:, 0]
    Phi, Sigma = D.block_closed_loop(b, K), D.block_noise(b, K)
    solves = solve_groups(Phi, Sigma, state_groups(b.m, Phi, Sigma))
    assert len(solves) == 1 and len(solves[0].index) == 2
    coupled = K.copy()
    coupled[:, 0, 5] += 0.01  # the x acceleration corrected by the y position's innovation
    Phi_c = D.block_closed_loop(b, coupled)
    assert len(state_groups(b.m, Phi_c, D.block_noise(b, coupled))) == 1
    whole, P_whole = _whole_block(b, coupled)
    cert, P = block_solution(b, coupled)
    assert cert.rho == pytest.approx(whole.rho, abs=1e-9)
    assert np.max(np.abs(P - P_whole)) <= 1e-9 * np.max(np.abs(P_whole))


def test_unstable_group_fails_the_certificate():
    """One unstable group is enough: no certificate, an infinite covariance."""
    s = load_scenario(FIG1)
    base = D.design_scenario(s, "paper", fault_tolerant=False)
    zero = np.zeros_like(base.gains[:, 0])
    b = D.hdv_blocks(s, base.weights)[0]
    cert, P = block_solution(b, zero)
    assert not cert.certified and np.all(np.isinf(P))


def test_window_stop_ends_a_crawl_but_never_before_the_fast_rule():
    """A linear cost crawling down by ~1e-9 (relative) per iteration: fast's rule (three iterations below
    1e-7) stops at once, plain full (ftol 1e-10) runs to maxiter, the window stop ends it after one window;
    at 2e-8 per iteration a window gains more than 1e-6 and full runs on."""

    def run(slope, **kw):
        fun = lambda z: (1.0 - slope * float(z[0]), np.array([-slope]))  # noqa: E731
        return lbfgs(fun, np.zeros(1), 2000, **kw)[2]

    w = FULL_STALL[0]
    assert run(1e-9, ftol=1e-7) == 3
    assert run(1e-9, ftol=1e-10) == 2000
    assert run(1e-9, ftol=1e-10, stall=FULL_STALL) == w
    assert run(2e-8, ftol=1e-7) == 3
    assert run(2e-8, ftol=1e-10, stall=FULL_STALL) == 2000
