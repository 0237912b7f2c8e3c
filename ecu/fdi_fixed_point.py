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

import numpy as np

from ecu.parity_space import ParityDesign
from ecu.lpv_fixed_point import signed_tanh_q15_array
from ecu.q_format import Q15, QV, exponent_for as _exponent, quantise as _q, shift_round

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


def fdi_step(fx: FixedPointFdi, sensors_raw: np.ndarray, previous_current_raw: np.ndarray) -> FdiIntegers:
    """One cycle: raw sensors (16 counts, DBC order) and the raw currents held over the last period."""
    y = np.asarray(sensors_raw, dtype=np.int64)
    v = fx.kv_zdot * y[12:16] + fx.kv_z * y[8:12]  # Q20
    tanh_v = signed_tanh_q15_array(v)
    felt = tanh_v * np.asarray(previous_current_raw, dtype=np.int64)  # Q15 * raw
    e = shift_round(fx.ky @ y, fx.qy - QE) - shift_round(fx.ku @ felt, fx.qu - QE)
    projections = shift_round(fx.bases @ e, fx.qb)  # Q(QE)
    scores = projections * projections  # Q(2 QE)
    residuals = shift_round(fx.residual_rows @ e, fx.qr)
    estimates = shift_round(fx.estimate_rows @ e, fx.qf + QE)  # Q(qf + QE) -> whole newtons
    return FdiIntegers(e, scores, residuals, estimates)


def score_threshold_q(detect_threshold: float) -> int:
    """The float detection threshold (noise variances) in the integer score scale Q(2*QE)."""
    return int(round(detect_threshold * (1 << (2 * QE))))
