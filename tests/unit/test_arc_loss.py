"""Mean-square stability under i.i.d. arc loss (design/arc_loss.py)."""

from __future__ import annotations

import pytest

from itsobs_mesh.design import default_design
from itsobs_mesh.design.arc_loss import ms_spectral_radius


def test_no_loss_is_the_nominal_certificate_squared_and_total_loss_is_not_certified(load):
    s = load("paper-fig1")
    d = default_design(s)
    assert ms_spectral_radius(s, d, 0.0) == pytest.approx(d.spectral_radius**2, abs=1e-9)
    assert ms_spectral_radius(s, d, 1.0) >= 1.0  # everyone alone: AVs without a sensor predict open loop
    with pytest.raises(ValueError, match="outside"):
        ms_spectral_radius(s, d, 1.5)


def test_the_operator_form_matches_the_dense_map_and_scales_past_40_states(load, monkeypatch):
    import itsobs_mesh.design.arc_loss as arc_loss
    from itsobs_mesh.design.arc_loss import max_tolerated_loss

    s = load("paper-fig1")
    d = default_design(s)
    arnoldi = ms_spectral_radius(s, d, 0.3)
    monkeypatch.setattr(arc_loss, "DENSE_STATES", 10**6)  # every eigenvalue of T's (n·m)² matrix
    assert arnoldi == pytest.approx(ms_spectral_radius(s, d, 0.3), abs=1e-7)
    monkeypatch.undo()
    assert 0.9 <= max_tolerated_loss(s, d) < 1.0  # measured 0.98 (docs/decisions/liars.md)
    p16 = load("platoon-16")  # 16 AVs × 4 states: a block of 64, past the dense map's former limit of 40
    d16 = default_design(p16)
    assert ms_spectral_radius(p16, d16, 0.0) == pytest.approx(d16.spectral_radius**2, abs=1e-8)
    assert ms_spectral_radius(p16, d16, 0.8) < 1.0  # measured 0.9528
