"""Compensation forces of the healthy dampers for a leaking one (paper eq. 21-25).

A damper force F_j (sign convention of F_sa: positive pulls the body corner down) acts on the
body's heave, roll and pitch through g_j = [1, -roll_arm_j, -pitch_arm_j] (eq. 1a-1c with the
corner lever arms of eq. 5). A leak at corner i removes F_delta,i from that corner; the three
healthy corners j != i restore the three body loads when

    sum_{j != i} g_j Fc_j = g_i F_delta,i      (eq. 22, 23: M Fc = -N F_delta),

so Fc = M^-1 g_i F_delta,i, with M = [g_j]_{j != i} invertible (det = -2 tr (lf + lr) for
corner 1). Stacking the four faulty cases gives the 4x4 matrix of eq. (25), derived here from the
geometry so that any lf, lr, tf, tr work. For a fault at corner 1 it gives eq. (24):
Fc2 = F_delta1, Fc3 = (tf/tr) F_delta1, Fc4 = -(tf/tr) F_delta1.
"""

from __future__ import annotations

import numpy as np

from ecu.calibration import CORNERS, Calibration


def body_load_matrix(lf_m: float, lr_m: float, tf_m: float, tr_m: float) -> np.ndarray:
    """3 x 4: rows heave force, roll moment, pitch moment per unit damper force at FL, FR, RL, RR."""
    pitch_arm = np.array([lf_m, lf_m, -lr_m, -lr_m])
    roll_arm = np.array([-tf_m, tf_m, -tr_m, tr_m])
    return np.vstack([np.ones(4), -roll_arm, -pitch_arm])


def compensation_matrix(lf_m: float, lr_m: float, tf_m: float, tr_m: float) -> np.ndarray:
    """The 4x4 matrix R of eq. (25): Fc = R @ F_delta_hat, with zeros on the diagonal."""
    g = body_load_matrix(lf_m, lr_m, tf_m, tr_m)
    matrix = np.zeros((4, 4))
    for faulty in range(4):
        healthy = [j for j in range(4) if j != faulty]
        matrix[healthy, faulty] = np.linalg.solve(g[:, healthy], g[:, faulty])
    return matrix


def compensation_matrix_from(calibration: Calibration) -> np.ndarray:
    v = calibration.vehicle
    return compensation_matrix(v["lf_m"], v["lr_m"], v["tf_m"], v["tr_m"])


def compensation_forces_n(matrix: np.ndarray, faulty_corner: str | None, fault_estimate_n: float) -> np.ndarray:
    """Fc per corner (N) for the isolated corner's estimate; zeros when no corner is isolated."""
    forces = np.zeros(4)
    if faulty_corner is not None:
        column = CORNERS.index(faulty_corner)
        forces = matrix[:, column] * fault_estimate_n
    return forces
