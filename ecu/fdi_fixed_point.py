"""The parity-space FDI (s = 0) in integers, on raw CAN values (the supervisor/corner run time).

For s = 0 every FDI quantity is linear in the whitened residual e = L^-1 N (y - G_um I~-):
    e      = Ky @ y_raw - Ku @ (tanh(v) * I_prev_raw)   (Q``QE``; tanh(v) from the Q15 table),
    score_i = |Q_i^T e|^2                                (GLR, noise variances, Q(2*QE)),
    r_i    = W_i e                                      (eq. 15 residual, noise std),
    F_hat_i = E_i e                                      (N),
with Ky, Ku, Q, W, E quantised offline below 2^20 per block (one exponent each), int64
accumulators and the run-time rounding of ``ecu.lpv_fixed_point`` (round half up).
The float reference is ``ecu.parity_space`` / ``ecu.fdi``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from ecu.parity_space import ParityDesign
from ecu.lpv_fixed_point import shift_round_int64, signed_tanh_q15
from ecu.q_format import Q15, QV, exponent_for as _exponent, quantise as _q

QE = 8  # whitened residual in Q8 (1/256 noise std)


@dataclass(frozen=True)
class FixedPointFdi:
    ky: np.ndarray  # (m, 16), Q(qy) per raw sensor count -> e
    ku: np.ndarray  # (m, 4), Q(qu) per (Q15 tanh * raw current count) -> e
    qy: int
    qu: int
    bases: np.ndarray  # (4, m), Q(qb): Q_i^T rows (s = 0: one column per hypothesis)
    qb: int
    residual_rows: np.ndarray  # (4, m), Q(qr): eq. (15) residual from e
    qr: int
    estimate_rows: np.ndarray  # (4, m), Q(qf): F_hat (N) from e
    qf: int
    kv_zdot: int  # v (Q20) = kv_zdot * zdot_raw + kv_z * z_raw
    kv_z: int

    @cached_property
    def kernel_args(self) -> tuple:
        """The design as ``fdi_kernel``'s first argument."""
        return (self.ky, self.ku, self.bases, self.residual_rows, self.estimate_rows,
                np.array([self.qy, self.qu, self.qb, self.qr, self.qf, self.kv_zdot, self.kv_z], dtype=np.int64))


def design_fixed_point(design: ParityDesign, sensor_lsb: np.ndarray, current_lsb_a: float,
                       a1_spm: float, a2_pm: float) -> FixedPointFdi:
    if design.stacked.horizon != 0:
        raise ValueError("the integer FDI is made for horizon s = 0")
    whiten_n = design.whitening @ design.N  # e = whiten_n @ (y - G_um u-)
    ky = whiten_n * sensor_lsb  # per raw count
    ku = whiten_n @ design.stacked.G_um * current_lsb_a / 2.0 ** Q15  # per (tanh_q15 * raw)
    qy, qu = _exponent(ky), _exponent(ku)
    bases = np.array([b[:, 0] for b in design.hypothesis_bases])
    l = np.linalg.inv(design.whitening)  # eps = L e
    residual_rows = design.isolation @ l
    estimate_rows = np.array([est[-1] @ l for est in design.estimators])
    qb, qr, qf = _exponent(bases), _exponent(residual_rows), _exponent(estimate_rows)
    zdef_lsb, rate_lsb = sensor_lsb[8], sensor_lsb[12]
    return FixedPointFdi(_q(ky, qy), _q(ku, qu), qy, qu, _q(bases, qb), qb, _q(residual_rows, qr), qr,
                         _q(estimate_rows, qf), qf, round(a1_spm * rate_lsb * (1 << QV)),
                         round(a2_pm * zdef_lsb * (1 << QV)))


@dataclass(frozen=True, slots=True)
class FdiIntegers:
    e_q: np.ndarray  # whitened residual, Q(QE)
    scores_q: np.ndarray  # GLR scores, Q(2*QE)
    residuals_q: np.ndarray  # eq. (15), Q(QE)
    estimates_n: np.ndarray  # F_hat per corner, whole newtons (rounded)


@numba.njit(cache=True)
def fdi_kernel(fx, sensors_raw, held_raw, e, scores, residuals, estimates):
    """One cycle into ``e`` (m), ``scores``, ``residuals``, ``estimates`` (4 each, int64);
    ``fx``: ``FixedPointFdi.kernel_args``; the module docstring's formulas, every sum in int64."""
    ky, ku, bases, residual_rows, estimate_rows, q = fx
    qy, qu, kv_zdot, kv_z = q[0], q[1], q[5], q[6]
    felt = np.empty(4, dtype=np.int64)
    for j in range(4):  # tanh(v) * the held current, Q15 * raw
        felt[j] = signed_tanh_q15(kv_zdot * sensors_raw[12 + j] + kv_z * sensors_raw[8 + j]) * held_raw[j]
    for r in range(ky.shape[0]):
        ey = np.int64(0)
        for j in range(16):
            ey += ky[r, j] * sensors_raw[j]
        eu = np.int64(0)
        for j in range(4):
            eu += ku[r, j] * felt[j]
        e[r] = shift_round_int64(ey, qy - QE) - shift_round_int64(eu, qu - QE)
    projections(fx, e, scores, residuals, estimates)


@numba.njit(cache=True)
def projections(fx, e, scores, residuals, estimates):
    """The scores, eq. (15) residuals and F_hat of a whitened residual ``e`` (``fdi_kernel``'s last
    step; the supervisor's isolation also runs it on ``ecu.body_adaptation``'s adapted residual)."""
    ky, ku, bases, residual_rows, estimate_rows, q = fx
    qb, qr, qf = q[2], q[3], q[4]
    for i in range(4):
        projection, residual, estimate = np.int64(0), np.int64(0), np.int64(0)
        for r in range(ky.shape[0]):
            projection += bases[i, r] * e[r]
            residual += residual_rows[i, r] * e[r]
            estimate += estimate_rows[i, r] * e[r]
        projection = shift_round_int64(projection, qb)
        scores[i] = projection * projection
        residuals[i] = shift_round_int64(residual, qr)
        estimates[i] = shift_round_int64(estimate, qf + QE)


def fdi_step(fx: FixedPointFdi, sensors_raw: np.ndarray, previous_current_raw: np.ndarray) -> FdiIntegers:
    """One cycle: raw sensors (16 counts, DBC order) and the raw currents held over the last period."""
    out = FdiIntegers(np.empty(fx.ky.shape[0], dtype=np.int64), *(np.empty(4, dtype=np.int64) for _ in range(3)))
    fdi_kernel(fx.kernel_args, np.asarray(sensors_raw, dtype=np.int64),
               np.asarray(previous_current_raw, dtype=np.int64), out.e_q, out.scores_q, out.residuals_q,
               out.estimates_n)
    return out


def score_threshold_q(detect_threshold: float) -> int:
    """The float detection threshold (noise variances) in the integer score scale Q(2*QE)."""
    return int(round(detect_threshold * (1 << (2 * QE))))
