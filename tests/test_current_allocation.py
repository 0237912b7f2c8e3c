"""Eq. (29): inverse MR model, semi-activeness and the compensation share."""

import math

import pytest

from ecu.current_allocation import CompensationStatus, DamperModel, allocate_current, inverse_mr_current_a

DAMPER = DamperModel(fc_npa=600.9, a1_spm=37.8, a2_pm=22.1, imax_a=6.0, nominal_mean_current_a=1.0)


def mr_force(current_a, zdef, zdefdot):
    return current_a * DAMPER.fc_npa * math.tanh(DAMPER.a1_spm * zdefdot + DAMPER.a2_pm * zdef)


def test_inverse_model_inverts_eq_4b():
    for zdef, zdefdot, current in [(0.01, 0.1, 2.0), (-0.02, -0.05, 0.7), (0.0, 0.01, 3.3)]:
        assert inverse_mr_current_a(DAMPER, mr_force(current, zdef, zdefdot), zdef, zdefdot) == pytest.approx(current)


def test_compensation_share_follows_the_paper():
    # In0 + Ic0 = Imax/2 -> Ic0 = 2 A; Icmax = 2*Ic0 + In0 = 5 A
    assert DAMPER.compensation_max_a == pytest.approx(5.0)


def test_deliverable_request_is_delivered_exactly():
    zdef, zdefdot = 0.01, 0.2  # extension: damper force positive
    command = allocate_current(DAMPER, 1.2, 800.0, zdef, zdefdot)
    assert command.status is CompensationStatus.DELIVERED
    assert command.delivered_force_n == pytest.approx(800.0)
    assert command.total_current_a == pytest.approx(1.2 + command.compensation_current_a)


def test_a_force_against_the_mr_force_is_made_by_lowering_the_current_to_zero_at_most():
    zdef, zdefdot = 0.01, 0.2  # extending: the MR force is positive
    small = allocate_current(DAMPER, 1.2, -300.0, zdef, zdefdot)
    assert small.status is CompensationStatus.DELIVERED
    assert small.delivered_force_n == pytest.approx(-300.0) and small.total_current_a < 1.2
    large = allocate_current(DAMPER, 1.2, -5000.0, zdef, zdefdot)  # beyond what 1.2 A holds
    assert large.status is CompensationStatus.NOT_DISSIPATIVE
    assert large.total_current_a == 0.0
    assert large.delivered_force_n == pytest.approx(mr_force(-1.2, zdef, zdefdot))  # only what was there
    assert large.delivered_force_n > -5000.0


def test_large_requests_saturate_at_the_share_and_at_imax():
    command = allocate_current(DAMPER, 0.5, 1e5, 0.01, 0.2)
    assert command.status is CompensationStatus.SATURATED
    assert command.compensation_current_a == pytest.approx(5.0)
    assert command.delivered_force_n == pytest.approx(mr_force(5.0, 0.01, 0.2))
    command = allocate_current(DAMPER, 1.8, 1e5, 0.01, 0.2)
    assert command.total_current_a == pytest.approx(6.0)  # Imax caps before Icmax
    assert command.compensation_current_a == pytest.approx(4.2)


def test_no_motion_means_no_force_can_be_made():
    command = allocate_current(DAMPER, 1.0, 300.0, 0.0, 0.0)
    assert command.status is CompensationStatus.SATURATED
    assert command.delivered_force_n == 0.0


def test_nominal_current_is_kept_in_range_without_compensation():
    assert allocate_current(DAMPER, 7.0, 0.0, 0.0, 0.1).total_current_a == 6.0
    assert allocate_current(DAMPER, -1.0, 0.0, 0.0, 0.1).total_current_a == 0.0
    assert allocate_current(DAMPER, 1.0, 0.0, 0.0, 0.1).status is CompensationStatus.NONE
