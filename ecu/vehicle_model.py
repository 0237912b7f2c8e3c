"""Linear full-vehicle model of the ECUs (eq. 11-13), built from their own calibration.

States (eq. 11): x = [z_sc, z_us1..4, theta, phi, zdot_sc, zdot_us1..4, thetadot, phidot].
Inputs: I~ = rho1*I per corner with rho1 = tanh(a1*zdot_def + a2*z_def) pulled out of the
damper (eq. 13), the road z_r per corner, the lost force F_delta per corner, and an unknown
vertical force on the body at its centre of mass (N, up): what a sprung mass other than the
calibration's looks like to the model (payload: the ECUs' ms is off the truth, the body's
accelerations are those of the calibrated mass plus this force). The damper force of corner i is
b1*zdot_def + b2*z_def + fc*I~_i - F_delta,i, so the model is linear.
Outputs (the sensor set, chosen in ``ecu.parity_space``): the 8 accelerometers (z''_s1..4 at the
corners, z''_us1..4), z_def and zdot_def per corner.

Discrete time (Ts) with the plant's timing: over [t_k, t_k+1) the current I_k is held (I~ taken
with rho1 at t_k) and F_delta is held; the road is linear between samples (first-order hold,
exact for piecewise-linear roads); the accelerations at t_k feel the current held over the
previous period, I_(k-1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from ecu.calibration import Calibration

N_STATES = 14
SENSOR_GROUPS = ("acc_s", "acc_us", "zdef", "zdefdot")


@dataclass(frozen=True)
class ContinuousVehicle:
    A: np.ndarray  # 14 x 14
    B_current: np.ndarray  # 14 x 4, per unit I~ (A)
    B_road: np.ndarray  # 14 x 4
    B_fault: np.ndarray  # 14 x 4, per N of F_delta
    B_heave: np.ndarray  # 14 x 1, per N of vertical force on the body's centre of mass
    C: dict  # sensor group -> (C 4x14, D_current 4x4, D_road 4x4, D_fault 4x4, D_heave 4x1)


@dataclass(frozen=True)
class DiscreteVehicle:
    """x+ = A x + Bi I~_k + Br0 r_k + Br1 r_k+1 + Bf f_k + Bh h_k;
    y_k = C x_k + Di I~-_k + Dr r_k + Df f_k + Dh h_k (h: the body heave force, held like f)."""

    A: np.ndarray
    Bi: np.ndarray
    Br0: np.ndarray
    Br1: np.ndarray
    Bf: np.ndarray
    C: np.ndarray
    Di: np.ndarray
    Dr: np.ndarray
    Df: np.ndarray
    Bh: np.ndarray
    Dh: np.ndarray
    sensor_groups: tuple[str, ...]
    ts_s: float


def continuous_vehicle(calibration: Calibration) -> ContinuousVehicle:
    v, d = calibration.vehicle, calibration.damper
    pitch_arm = np.array([v["lf_m"], v["lf_m"], -v["lr_m"], -v["lr_m"]])
    roll_arm = np.array([-v["tf_m"], v["tf_m"], -v["tr_m"], v["tr_m"]])
    ks = np.array([v["ks_front_npm"]] * 2 + [v["ks_rear_npm"]] * 2)
    mus = np.array([v["mus_front_kg"]] * 2 + [v["mus_rear_kg"]] * 2)
    kt = v["kt_npm"]
    # z_def = E x, zdot_def = E xdot-part; corner sprung position = z_sc + pitch*phi + roll*theta
    pos = np.zeros((4, 7))  # over q = [z_sc, z_us1..4, theta, phi]
    pos[:, 0] = 1.0
    pos[:, 5] = roll_arm
    pos[:, 6] = pitch_arm
    zdef = pos.copy()
    zdef[np.arange(4), 1 + np.arange(4)] = -1.0
    k_susp = ks + d["b2_npm"]
    c_susp = np.full(4, d["b1_nspm"])
    # generalised forces on q from corner suspension forces F (F pulls the body corner down)
    body_map = np.zeros((7, 4))  # q-force per unit corner force
    body_map[0, :] = -1.0
    body_map[5, :] = -roll_arm
    body_map[6, :] = -pitch_arm
    body_map[1 + np.arange(4), np.arange(4)] = 1.0
    mass = np.array([v["ms_kg"], *mus, v["ixx_kgm2"], v["iyy_kgm2"]])
    minv = np.diag(1.0 / mass)
    # M q'' = body_map (K z_def + C zdot_def + fc I~ - F_delta) - kt (z_us - z_r)
    stiffness = body_map @ np.diag(k_susp) @ zdef
    damping = body_map @ np.diag(c_susp) @ zdef
    tyre = np.zeros((7, 7))
    tyre[1 + np.arange(4), 1 + np.arange(4)] = -kt
    A = np.zeros((N_STATES, N_STATES))
    A[:7, 7:] = np.eye(7)
    A[7:, :7] = minv @ (stiffness + tyre)
    A[7:, 7:] = minv @ damping
    force_in = minv @ body_map  # q'' per unit corner force
    B_current = np.zeros((N_STATES, 4))
    B_current[7:] = force_in * d["fc_npa"]
    B_fault = np.zeros((N_STATES, 4))
    B_fault[7:] = -force_in
    B_road = np.zeros((N_STATES, 4))
    B_road[7 + 1 + np.arange(4), np.arange(4)] = kt / mus
    B_heave = np.zeros((N_STATES, 1))
    B_heave[7, 0] = 1.0 / v["ms_kg"]
    # outputs
    acc_rows = A[7:], B_current[7:], B_road[7:], B_fault[7:], B_heave[7:]
    body_acc = [m[[0, 5, 6]] for m in acc_rows]  # z_sc'', theta'', phi''

    def corner_acc(m3):
        return m3[0][None, :] * 1.0 + roll_arm[:, None] * m3[1][None, :] + pitch_arm[:, None] * m3[2][None, :]

    groups = {
        "acc_s": tuple(corner_acc(m) for m in body_acc),
        "acc_us": tuple(m[1:5] for m in acc_rows),
        "zdef": (np.hstack([zdef, np.zeros((4, 7))]), np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4)),
                 np.zeros((4, 1))),
        "zdefdot": (np.hstack([np.zeros((4, 7)), zdef]), np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4)),
                    np.zeros((4, 1))),
    }
    return ContinuousVehicle(A, B_current, B_road, B_fault, B_heave, groups)


def discretise(model: ContinuousVehicle, ts: float, sensor_groups=SENSOR_GROUPS) -> DiscreteVehicle:
    """ZOH for current, fault and body heave force, first-order hold for the road."""
    n = N_STATES
    # augmented exponential for ZOH (inputs u) and FOH (road r, slope (r1 - r0)/ts)
    b = np.hstack([model.B_current, model.B_fault, model.B_heave, model.B_road])
    m = b.shape[1]
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = model.A * ts
    big[:n, n:n + m] = b * ts
    big[n:n + m, n + m:] = np.eye(m)  # ramp input
    phi = expm(big)
    ad = phi[:n, :n]
    gamma1 = phi[:n, n:n + m]  # ZOH input matrix
    gamma2 = phi[:n, n + m:]  # ramp part (per unit input over the step)
    bi, bf, bh = gamma1[:, :4], gamma1[:, 4:8], gamma1[:, 8:9]
    road_zoh, road_ramp = gamma1[:, 9:13], gamma2[:, 9:13]
    br1 = road_ramp  # road r(t) = r0 + (r1 - r0) t/ts
    br0 = road_zoh - road_ramp
    rows = [model.C[g] for g in sensor_groups]
    C, Di, Dr, Df, Dh = (np.vstack([r[i] for r in rows]) for i in range(5))
    return DiscreteVehicle(ad, bi, br0, br1, bf, C, Di, Dr, Df, bh, Dh, tuple(sensor_groups), ts)
