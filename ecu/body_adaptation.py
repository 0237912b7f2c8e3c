"""The body's mass and inertia errors, learnt online by the supervisor and taken out of the
residual its isolation decides on (integers on raw counts; issue 12).

The parity FDI (eq. 14-18, s = 0, ``ecu.fdi_fixed_point``) is designed on the calibration's sprung
mass and roll / pitch inertias. With the true ones J_true,l = (1 + theta_l) J_cal,l (l = heave,
roll, pitch) the body needs the extra load -theta_l J_cal,l a_l on each axis to accelerate as it
does, a load the calibrated model does not have, so the whitened residual carries

    e = e_0 + sum_l theta_l f_l,   f_l = -w_l J_cal,l a_l,

w_l the whitened residual per unit load on axis l (the sensors' response to it: only the sprung
accelerometers, 1/m, roll arm/Ixx, pitch arm/Iyy) and a_l the body's acceleration on it, the
least-squares fit of the four sprung accelerometers (the corners' positions over eq. 5's arms).
A payload or passengers make such errors: measured (in process, chassis law, T2), a roll or pitch
inertia 10 % off raised the largest fault-free score held for the isolation's persistence from
156 to 17 000-29 000 noise variances against a threshold of 832, and at a leak's onset it could
decide the corner (T2: RR isolated as RL with Ixx + 10 %, FL as RL with Iyy + 10 %).

Each axis is a scalar running least squares, theta_l = sum f_l.e / (sum |f_l|^2 + prior), on the
raw residual of every cycle (no forgetting: the sums are halved together when one reaches
2^SUM_BITS, as the loss ratio's are), and the isolation takes its scores and its eq. 7 gate's
estimate on the a-priori residual e - sum_l theta_l(k-1) f_l(k) (``adapted_residual``): a leak
appears there at once, while theta moves with the information of the whole run. The prior
(``[fdi] body_adaptation_prior``, in the units of |f|^2: squared noise standard deviations
per unit theta; 0: no adaptation) holds theta back on little excitation: a leak present from the
start, whose own loads drive the body's motion, is otherwise learnt as an inertia error (a
training chirp with a front leak from 0 s isolated the wrong corner at 1e2-1e4). Chosen by
``benchmarks/body_adaptation_study.py`` on training runs (not T1 / T2). The F_hat the corners and
the supervisor use for the loss ratio and the allocations is not adapted (the corners, which
compute their own, would otherwise differ from the supervisor). The float reference FDI
(``--float-fdi``, ``ecu.fdi``) decides without it.

Integers: f_l = (K_l @ acc_raw) / 2^qk, K (3, m, 4) the offline product of w_l, J_cal,l, the
least-squares rows and the accelerometers' LSB, in whole noise standard deviations; the residual
e in Q(QE) (``fdi_fixed_point``); theta in Q(THETA_Q) by a floor division; the correction
rounded half up into Q(QE).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from ecu.calibration import Calibration
from ecu.fdi_fixed_point import QE
from ecu.lpv_fixed_point import shift_round_int64
from ecu.q_format import exponent_for, quantise

AXES = ("heave", "roll", "pitch")
THETA_Q = 16  # theta (relative inertia error) in Q16
# the sums (numerator Q(QE) x whole stds, denominator squared whole stds) are halved together when
# the denominator reaches 2^SUM_BITS or the numerator 2^NUM_BITS: num << (THETA_Q - QE) stays in int64
SUM_BITS = 44
NUM_BITS = 52
# sum_l theta_l f_l (Q(THETA_Q) x whole stds) into Q(QE): shift by THETA_Q - QE
CORRECTION_SHIFT = THETA_Q - QE


@dataclass(frozen=True)
class BodyAdaptation:
    k_q: np.ndarray  # (3, m, 4) int64: f_l (whole noise stds) = K_l @ acc_raw / 2^qk
    qk: int
    prior: int  # the ridge on each axis (squared noise stds); 0 with the adaptation off
    enabled: bool

    @cached_property
    def kernel_args(self) -> tuple:
        return self.k_q, np.array([self.qk, self.prior, int(self.enabled)], dtype=np.int64)


def load_directions(design, calibration: Calibration, sensor_lsb: np.ndarray) -> np.ndarray:
    """K (3, m, 4) in float: f_l (whitened residual per unit theta_l, noise stds) per raw count of
    each sprung accelerometer, from the float parity design (``ecu.fdi.make_design``)."""
    v = calibration.vehicle
    roll_arm = np.array([-v["tf_m"], v["tf_m"], -v["tr_m"], v["tr_m"]])
    pitch_arm = np.array([v["lf_m"], v["lf_m"], -v["lr_m"], -v["lr_m"]])
    inertia = np.array([v["ms_kg"], v["ixx_kgm2"], v["iyy_kgm2"]])
    # body accelerations (z'', roll'', pitch'') from the corners' sprung accelerations (eq. 5's arms)
    body_rows = np.linalg.pinv(np.column_stack([np.ones(4), roll_arm, pitch_arm]))
    loads = np.zeros((16, 3))  # sensors per unit load on each body axis (s = 0: the accelerometers)
    loads[0:4, 0], loads[0:4, 1], loads[0:4, 2] = 1.0 / inertia[0], roll_arm / inertia[1], pitch_arm / inertia[2]
    w = design.whitening @ design.N @ loads  # (m, 3) whitened residual per unit load
    return -w.T[:, :, None] * (inertia[:, None] * body_rows * np.asarray(sensor_lsb)[None, 0:4])[:, None, :]


def make_body_adaptation(design, calibration: Calibration, sensor_lsb: np.ndarray) -> BodyAdaptation:
    """The integer tables (``load_directions`` quantised) and the calibration's prior."""
    k = load_directions(design, calibration, sensor_lsb)
    qk = exponent_for(k)
    prior = float((calibration.fdi or {}).get("body_adaptation_prior", 0.0))
    return BodyAdaptation(quantise(k, qk), qk, int(round(prior)), prior > 0)


@numba.njit(cache=True)
def adapted_residual(args, sums, sensors_raw, e, e_adapted, sums_new):
    """One cycle: ``e_adapted`` = e - sum_l theta_l f_l with theta of the sums so far (``sums``:
    numerators then denominators, 3 each), ``sums_new`` those sums with this cycle's e and f (the
    module docstring). Without the adaptation ``e_adapted`` is ``e`` and the sums stay 0."""
    k_q, p = args
    qk, prior, enabled = p[0], p[1], p[2]
    m = e.shape[0]
    for r in range(m):
        e_adapted[r] = e[r]
    for i in range(6):
        sums_new[i] = sums[i]
    if enabled == 0:
        return
    f = np.empty((3, m), dtype=np.int64)
    for axis in range(3):
        for r in range(m):
            acc = np.int64(0)
            for j in range(4):
                acc += k_q[axis, r, j] * sensors_raw[j]
            f[axis, r] = shift_round_int64(acc, qk)
    theta_q = np.empty(3, dtype=np.int64)
    for axis in range(3):
        theta_q[axis] = (sums[axis] << (THETA_Q - QE)) // (sums[3 + axis] + prior)  # floor
    for r in range(m):
        correction = np.int64(0)
        for axis in range(3):
            correction += theta_q[axis] * f[axis, r]
        e_adapted[r] = e[r] - shift_round_int64(correction, CORRECTION_SHIFT)
    for axis in range(3):
        num, den = np.int64(0), np.int64(0)
        for r in range(m):
            num += f[axis, r] * e[r]
            den += f[axis, r] * f[axis, r]
        num, den = sums[axis] + num, sums[3 + axis] + den
        if den >= (np.int64(1) << SUM_BITS) or abs(num) >= (np.int64(1) << NUM_BITS):
            num, den = num >> 1, den >> 1
        sums_new[axis], sums_new[3 + axis] = num, den
