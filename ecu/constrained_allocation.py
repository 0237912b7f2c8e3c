"""Constrained compensation over all four dampers (beyond eq. 25), a pure step function.

Eq. (25) asks the three healthy dampers for fixed multiples of F_hat; a semi-active damper can
only change its force within an interval set by its motion and its current range, so much of
that request is not deliverable. Here the supervisor chooses the compensation force of every
damper, the leaking one included, inside its achievable interval, so that the heave force and
the roll and pitch moments best reproduce the healthy vehicle's:

    minimise |W (G Fc - G e_i F_hat_i)|^2   subject to  lo_j <= Fc_j <= hi_j,

G the 3x4 body-load matrix (ecu.reallocation), e_i the isolated corner, W the weights of heave,
roll and pitch (angular/linear accelerations, roll weighted up: the comfort index is roll).
Interval of damper j: force change per ampere m_j = alpha_j * fc * tanh(v_j) (alpha_j the
estimated remaining share for the leaking damper, 1 otherwise), current change within
[-In_j, Imax - In_j] around the corner's latest nominal current (from its ECU_OUT frame; In0 if
unknown), so [lo_j, hi_j] = m_j * that range (sorted). The target is the loss at nominal
current: the leaking damper's estimate also contains the share (1 - alpha) of its own
compensation, which is taken out (without that correction the scheme chased its own request
and roll got worse the more it was weighted).

Solver: cyclic coordinate descent with exact clipped 1-D minimisation and a small ridge, a
fixed number of sweeps (deterministic, no branch on convergence): per cycle SWEEPS * 4 * ~10
multiply-adds and 4 divisions by precomputed constants - about 800 operations at 20 sweeps.
Measured against scipy's lsq_linear on 300 random cases: worst cost excess 0.17 % of |target|^2
at 20 sweeps (0.32 % at 12, 0.016 % at 50); the columns are strongly correlated, which slows
coordinate descent, and this accuracy is far below the estimation and timing errors.

The ECU run time computes it in integers (``ConstrainedIntegers``, ``constrained_forces_raw``; the
C of ``ecu.codegen`` reproduces it bit for bit), on raw counts: tanh(v) in Q15 from the LPV
law's table, forces in N Q4, the weighted load matrix in Q16 (loads and residuals Q20), the
intervals from N per current count at tanh = 1 (fc x the CurrentSetpoint LSB, Q16), each
coordinate step one rounded division (``current_fixed_point.div_round``) by its constant
|A_j|^2 + mu (Q32), the forces in CompForce counts by a Q24 reciprocal of its LSB, rounded half
up and saturated to the signal's range. The float functions above are its reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ecu.current_fixed_point import Q_COMP, div_round
from ecu.q_format import ONE_Q15
from ecu.reallocation import body_load_matrix

SWEEPS = 20
RIDGE = 0.02
ROLL_WEIGHT = 1.0


LOAD_WEIGHTS = np.array([1.0, ROLL_WEIGHT, 1.0])  # W on [heave N, roll N m, pitch N m]
Q_FORCE = 4  # allocation forces and intervals: N in Q4
Q_LOAD = 16  # the weighted load matrix: Q16 (loads and residuals Q20, the steps' numerators Q36)
Q_COUNTS = 24  # CompForce counts per newton: Q24
Q_NPC = 16  # N per current count at tanh = 1: Q16
# N per current count (Q16) x alpha (Q15) x tanh (Q15) x counts = N in Q46, to Q4
Q_INTERVAL_SHIFT = Q_NPC + 2 * 15 - Q_FORCE


def achievable_intervals(tanh_v: np.ndarray, alpha: np.ndarray, fc_npa: float, nominal_current_a,
                         imax_a: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) compensation force of each damper, N, for current changes in [-In, Imax - In]."""
    per_amp = alpha * fc_npa * tanh_v
    a, b = per_amp * -nominal_current_a, per_amp * (imax_a - nominal_current_a)
    return np.minimum(a, b), np.maximum(a, b)


def allocate_forces(weighted_g: np.ndarray, target: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    sweeps: int = SWEEPS, ridge: float = RIDGE) -> np.ndarray:
    """min |A x - t|^2 + mu |x|^2, lo <= x <= hi, by cyclic coordinate descent.

    Four forces for three loads leave a null space along which plain coordinate descent drifts
    slowly (6 % cost excess after 12 sweeps, measured); the small ridge mu = ridge * mean |A_j|^2
    makes the problem strictly convex, the solution unique and the smallest forces preferred.
    """
    x = np.clip(np.zeros(4), lo, hi)
    residual = weighted_g @ x - target
    col_norm2 = np.einsum("ij,ij->j", weighted_g, weighted_g)
    mu = ridge * float(col_norm2.mean())
    for _ in range(sweeps):
        for j in range(4):
            step = -(weighted_g[:, j] @ residual + mu * x[j]) / (col_norm2[j] + mu)
            new = min(max(x[j] + step, lo[j]), hi[j])
            residual += weighted_g[:, j] * (new - x[j])
            x[j] = new
    return x


@dataclass(frozen=True)
class ConstrainedIntegers:
    """The integer constants of the supervisor's constrained allocation (one vehicle, one damper)."""

    a_q16: np.ndarray  # 3x4: LOAD_WEIGHTS x the body-load matrix (ecu.reallocation), Q16
    col_norm2_q32: np.ndarray  # |A_j|^2, Q32 (exact, from a_q16)
    mu_q32: int  # the ridge RIDGE x mean |A_j|^2, Q32
    newton_per_count_q16: int  # MR force per CurrentSetpoint count at tanh(v) = 1: fc x its LSB, Q16
    counts_per_newton_q24: int  # CompForce counts per newton, Q24
    nominal_default_raw: int  # In0 in CurrentSetpoint counts: a corner's nominal current when not observable
    sweeps: int

    def params(self) -> np.ndarray:
        """The scalar constants in PARAM_NAMES order (``constrained_forces_raw``'s ``params``)."""
        return np.array([getattr(self, name) for name in PARAM_NAMES], dtype=np.int64)


PARAM_NAMES = ("mu_q32", "newton_per_count_q16", "counts_per_newton_q24", "nominal_default_raw", "sweeps")


def make_constrained_integers(vehicle: dict, damper, current_lsb_a: float, force_lsb_n: float,
                              sweeps: int = SWEEPS) -> ConstrainedIntegers:
    """The constants from the calibration (vehicle geometry, ``current_allocation.DamperModel``)
    and the DBC's CurrentSetpoint and CompForce scales."""
    g = body_load_matrix(vehicle["lf_m"], vehicle["lr_m"], vehicle["tf_m"], vehicle["tr_m"])
    a_q16 = np.rint(LOAD_WEIGHTS[:, None] * g * (1 << Q_LOAD)).astype(np.int64)
    col_norm2 = np.einsum("ij,ij->j", a_q16, a_q16)
    return ConstrainedIntegers(a_q16, col_norm2, int(round(RIDGE * int(col_norm2.sum()) / 4)),
                               round(damper.fc_npa * current_lsb_a * (1 << Q_NPC)),
                               round((1 << Q_COUNTS) / force_lsb_n),
                               round(damper.nominal_mean_current_a / current_lsb_a), sweeps)


@numba.njit(cache=True)
def shadow_compensation_raw(p, nominal_default_raw, setpoint_raw, force_raw, tanh_q15, authority_q15):
    """The compensation a corner added to reach CurrentSetpoint ``setpoint_raw`` for CompForce
    ``force_raw`` (eq. 29 as ``current_fixed_point.compensation_q8`` computes it, inverted), in
    whole counts; ``p``: ``CurrentIntegers.params()``. The corner clips its request within
    [-In, min(Ic_max, Imax - In)], and where a limit was hit In is not observable: taken as In0
    (at 0 A) or as the largest one the limit allows (at Imax)."""
    if force_raw == 0:
        return 0
    felt = authority_q15 * tanh_q15
    icmax_q8 = p[3]
    infinite = felt == 0
    requested_q8 = 0 if infinite else div_round(force_raw * p[2] << (2 * 15 + Q_COMP - 16), felt)
    negative = force_raw < 0 if infinite else requested_q8 < 0
    positive = force_raw > 0 if infinite else requested_q8 > 0
    half = 1 << (Q_COMP - 1)
    if setpoint_raw <= 0 and negative:
        return -nominal_default_raw if infinite else -min(nominal_default_raw, -((requested_q8 + half) >> Q_COMP))
    if setpoint_raw >= p[4] and positive:
        return (icmax_q8 + half) >> Q_COMP if infinite else (min(requested_q8, icmax_q8) + half) >> Q_COMP
    if infinite:
        return 0
    nominal = min(max(setpoint_raw - ((min(requested_q8, icmax_q8) + half) >> Q_COMP), 0), p[4])
    return setpoint_raw - nominal


@numba.njit(cache=True)
def constrained_forces_raw(a_q16, col_norm2_q32, params, current_raw_max, force_min, force_max, isolated,
                           estimate_n, remaining_q15, tanh_q15, nominal_raw, own_compensation_raw):
    """The compensation force of every damper in CompForce counts (module docstring, in integers).

    ``isolated``: the leaking corner (0..3); ``estimate_n``: its F_hat (whole newtons);
    ``remaining_q15``: its estimated remaining share alpha; ``tanh_q15``: tanh(v) of each corner at
    this cycle's sensors; ``nominal_raw``: each corner's nominal current (counts) of the last
    cycle; ``own_compensation_raw``: the leaking corner's own compensation current then (counts),
    whose share (1 - alpha) F_hat also contains and which is taken out of the target."""
    mu, npc, counts_q24, sweeps = params[0], params[1], params[2], params[4]
    shift = Q_INTERVAL_SHIFT
    half = np.int64(1) << (shift - 1)
    # the loss at nominal current, N Q4
    own = (ONE_Q15 - remaining_q15) * tanh_q15[isolated] * own_compensation_raw * npc
    loss_q4 = (np.int64(estimate_n) << Q_FORCE) - ((own + half) >> shift)
    lo = np.empty(4, dtype=np.int64)
    hi = np.empty(4, dtype=np.int64)
    for j in range(4):
        share = remaining_q15 if j == isolated else ONE_Q15
        per_count = share * tanh_q15[j] * npc  # N per count, Q46
        a = (per_count * -nominal_raw[j] + half) >> shift
        b = (per_count * (current_raw_max - nominal_raw[j]) + half) >> shift
        lo[j], hi[j] = min(a, b), max(a, b)
    x = np.empty(4, dtype=np.int64)
    residual = np.empty(3, dtype=np.int64)  # A x - target, Q20
    for j in range(4):
        x[j] = min(max(0, lo[j]), hi[j])
    for r in range(3):
        total = -a_q16[r, isolated] * loss_q4
        for j in range(4):
            total += a_q16[r, j] * x[j]
        residual[r] = total
    for _ in range(sweeps):
        for j in range(4):
            numerator = mu * x[j]
            for r in range(3):
                numerator += a_q16[r, j] * residual[r]
            new = min(max(x[j] + div_round(-numerator, col_norm2_q32[j] + mu), lo[j]), hi[j])
            for r in range(3):
                residual[r] += a_q16[r, j] * (new - x[j])
            x[j] = new
    forces = np.empty(4, dtype=np.int64)
    round_half = np.int64(1) << (Q_FORCE + Q_COUNTS - 1)
    for j in range(4):
        forces[j] = min(max((x[j] * counts_q24 + round_half) >> (Q_FORCE + Q_COUNTS), force_min), force_max)
    return forces
