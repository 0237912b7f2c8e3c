"""Eq. (22)-(25): the compensation matrix derived from the geometry."""

import numpy as np
import pytest

from ecu.reallocation import body_load_matrix, compensation_forces_n, compensation_matrix

TABLE_I = dict(lf_m=1.56, lr_m=2.11, tf_m=0.85, tr_m=0.85)


def paper_eq_25(tf, tr):
    return np.array([[0, 1, tr / tf, -tr / tf],
                     [1, 0, -tr / tf, tr / tf],
                     [tf / tr, -tf / tr, 0, 1],
                     [-tf / tr, tf / tr, 1, 0]])


@pytest.mark.parametrize("geometry", [TABLE_I, dict(lf_m=1.2, lr_m=1.6, tf_m=0.80, tr_m=0.75)])
def test_derived_matrix_equals_the_paper_eq_25(geometry):
    np.testing.assert_allclose(compensation_matrix(**geometry),
                               paper_eq_25(geometry["tf_m"], geometry["tr_m"]), atol=1e-12)


def test_fault_at_corner_1_gives_eq_24():
    r = compensation_matrix(**TABLE_I)
    np.testing.assert_allclose(r[:, 0], [0, 1, 1, -1], atol=1e-12)  # tf = tr


@pytest.mark.parametrize("geometry", [TABLE_I, dict(lf_m=1.2, lr_m=1.6, tf_m=0.80, tr_m=0.75)])
@pytest.mark.parametrize("faulty", range(4))
def test_compensation_restores_heave_roll_and_pitch_for_every_faulty_corner(geometry, faulty):
    """Eq. (22): the healthy corners' compensation reproduces the lost force's body loads."""
    g = body_load_matrix(**geometry)
    lost = np.zeros(4)
    lost[faulty] = 1000.0
    fc = compensation_matrix(**geometry) @ lost
    assert fc[faulty] == 0.0
    np.testing.assert_allclose(g @ fc, g @ lost, atol=1e-9)


def test_eq_22_as_written_for_corner_1():
    lf, lr, tf, tr = 1.56, 2.11, 0.85, 0.80
    fd = 700.0
    fc = compensation_matrix(lf, lr, tf, tr)[:, 0] * fd
    assert fd - fc[1] - fc[2] - fc[3] == pytest.approx(0, abs=1e-9)  # (22a)
    assert -tf * fd - tf * fc[1] + tr * fc[2] - tr * fc[3] == pytest.approx(0, abs=1e-9)  # (22b)
    assert lr * fc[3] + lr * fc[2] - lf * fc[1] + lf * fd == pytest.approx(0, abs=1e-9)  # (22c)


def test_forces_for_an_isolated_corner_and_for_none():
    r = compensation_matrix(**TABLE_I)
    np.testing.assert_allclose(compensation_forces_n(r, "RL", 200.0), [200, -200, 0, 200], atol=1e-9)
    assert np.all(compensation_forces_n(r, None, 500.0) == 0.0)
