"""Isolation decision of the supervisor: which damper leaks, and when (a pure step function).

Each cycle the supervisor gets the four GLR scores of ``ecu.parity_space.glr_scores`` (residual
energy in noise variances that a fault at each corner alone explains). A corner is isolated
when its score is above ``detect_threshold`` and exceeds the runner-up by ``separation_ratio``
for ``persistence`` consecutive cycles; the decision then latches (a leak does not heal) and its
time is the cycle at which it is made. Thresholds come from fault-free runs
(``python -m hil.fdi_thresholds``), not from a scenario with a fault.

Physical consistency: a leak removes a share of the damper force (eq. 7: F_delta = (1 - alpha)
F_sa), so hypothesis i is admissible only while its estimate implies a loss ratio
F_hat_i / F_nominal,i between MIN_LOSS_RATIO and MAX_LOSS_RATIO, F_nominal computed from the
calibration and the measurements. Without this gate dampers a few percent off their
calibration raised false alarms (measured: b1 +-10 %, fc +-5 % on all four corners); with it,
leaks milder than alpha = 1 - MIN_LOSS_RATIO = 0.75 are not isolated.

Once isolated, the damper's remaining share alpha comes from a running least-squares loss ratio
(eq. 7) that the leaking corner and the supervisor both run, in integers on the raw counts
(``LossRatioIntegers``, ``nominal_force_int_n``, ``loss_ratio_step``, ``remaining_share_q15``:
the same arithmetic in the generated C, ``ecu.codegen``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numba
import numpy as np

from ecu.calibration import CORNERS

MIN_LOSS_RATIO = 0.25  # smaller apparent losses are calibration error, not a leak
MAX_LOSS_RATIO = 1.2  # a leak loses at most all of the force (20 % margin for noise)


def admissible_hypotheses(estimates_n: np.ndarray, nominal_force_n: np.ndarray) -> np.ndarray:
    """Per corner: is a leak there consistent with the estimate (sign and share of the force)?"""
    nominal = np.where(nominal_force_n == 0.0, np.inf, nominal_force_n)
    ratio = estimates_n / nominal
    return (ratio >= MIN_LOSS_RATIO) & (ratio <= MAX_LOSS_RATIO)


def nominal_damper_force_n(damper: dict, zdef_m: np.ndarray, zdefdot_mps: np.ndarray,
                           held_current_a: np.ndarray) -> np.ndarray:
    """Eq. (4) with the calibration: the healthy force the accelerations of this sample feel."""
    v = damper["a1_spm"] * zdefdot_mps + damper["a2_pm"] * zdef_m
    return (damper["b1_nspm"] * zdefdot_mps + damper["b2_npm"] * zdef_m
            + held_current_a * damper["fc_npa"] * np.tanh(v))


MAX_REMAINING_LOSS = 0.95  # a leak estimate never claims more than 95 % of the force lost
# the loss ratio's sums are halved together when the denominator reaches 2^LOSS_SUM_BITS (N^2):
# a running least squares that forgets only past an hour or so of samples, and stays in int64
LOSS_SUM_BITS = 40


@dataclass(frozen=True)
class LossRatioIntegers:
    """Eq. (4) with the calibration in integers on raw counts: the healthy force in whole newtons."""

    kb1_q16: int  # b1 * SuspDeflectionRate LSB, N per count, Q16
    kb2_q16: int  # b2 * SuspDeflection LSB
    kfc_q12: int  # fc * CurrentSetpoint LSB, N per count at tanh = 1, Q12

    def params(self) -> np.ndarray:
        return np.array([self.kb1_q16, self.kb2_q16, self.kfc_q12, round(MAX_REMAINING_LOSS * (1 << 15))],
                        dtype=np.int64)


def make_loss_ratio_integers(damper: dict, zdef_lsb_m: float, zdefdot_lsb_mps: float,
                             current_lsb_a: float) -> LossRatioIntegers:
    return LossRatioIntegers(round(damper["b1_nspm"] * zdefdot_lsb_mps * (1 << 16)),
                             round(damper["b2_npm"] * zdef_lsb_m * (1 << 16)),
                             round(damper["fc_npa"] * current_lsb_a * (1 << 12)))


@numba.njit(cache=True)
def nominal_force_int_n(p, zdef_raw, zdefdot_raw, held_q16, tanh_q15):
    """Eq. (4) at the sample in whole newtons (rounded half up): b1*zdot + b2*z + I*fc*tanh(v),
    I the held current in counts Q16 (``ecu.current_fixed_point``), tanh(v) in Q15."""
    passive = (p[0] * zdefdot_raw + p[1] * zdef_raw + (1 << 15)) >> 16
    mr = (held_q16 * p[2] * tanh_q15 + (1 << 42)) >> 43  # Q16 * Q12 * Q15
    return passive + mr


@numba.njit(cache=True)
def loss_ratio_step(loss_num, loss_den, estimate_n, nominal_force_n):
    """One sample of the isolated damper's running least-squares loss ratio (eq. 7:
    F_delta = (1 - alpha) F_sa), in integers (N^2): num += F_hat F_nominal, den += F_nominal^2,
    both halved (floor) when den reaches 2^LOSS_SUM_BITS. Corner and supervisor both run it, from
    the first cycle the corners know of the isolation (the cycle after the supervisor isolates),
    so their estimates agree sample for sample."""
    num = loss_num + estimate_n * nominal_force_n
    den = loss_den + nominal_force_n * nominal_force_n
    if den >= (np.int64(1) << LOSS_SUM_BITS):
        num, den = num >> 1, den >> 1
    return num, den


@numba.njit(cache=True)
def remaining_share_q15(p, loss_num, loss_den):
    """alpha of the isolated damper in Q15 from its loss ratio (2^15 before any sample): 1 - the
    ratio num/den (floor, Q15) within [0, MAX_REMAINING_LOSS]."""
    if loss_den <= 0:
        return np.int64(1 << 15)
    ratio = (loss_num << 15) // loss_den
    return (1 << 15) - min(max(ratio, 0), p[3])


@dataclass(frozen=True)
class IsolationSettings:
    detect_threshold: float
    separation_ratio: float
    persistence: int


@dataclass(frozen=True, slots=True)
class IsolationState:
    candidate: int | None = None
    run_length: int = 0
    run_start_s: float | None = None
    isolated: str | None = None
    isolated_at_s: float | None = None


def isolation_step(settings: IsolationSettings, state: IsolationState, scores: np.ndarray,
                   t_s: float, admissible: np.ndarray | None = None) -> IsolationState:
    if state.isolated is not None:
        return state
    order = np.argsort(scores)
    best, second = int(order[-1]), float(scores[order[-2]])
    strong = scores[best] > settings.detect_threshold and scores[best] > settings.separation_ratio * max(second, 1e-12)
    if admissible is not None:  # the gate vetoes the best hypothesis; it does not re-rank
        strong = strong and bool(admissible[best])
    return _persist(state, strong, best, t_s, settings.persistence)


def _persist(state: IsolationState, strong: bool, best: int, t_s: float, persistence: int) -> IsolationState:
    """Persistence and latch: ``persistence`` strong cycles in a row for the same corner isolate it."""
    if not strong:
        return IsolationState()
    if state.candidate == best:
        run, start = state.run_length + 1, state.run_start_s
    else:
        run, start = 1, t_s
    if run >= persistence:
        return IsolationState(best, run, start, CORNERS[best], t_s)
    return IsolationState(best, run, start)


# the integer decision saturates scores here (1.7e7 noise variances, far above any threshold; the
# largest the FDI's tables allow is about 2^48.3), so that score * 2^16 and the separation ratio
# (Q16, below 2^23: a ratio < 128) times a score stay within int64 (the C's arithmetic)
SCORE_SATURATION = (1 << 40) - 1
SEPARATION_Q16_LIMIT = 1 << 23


@dataclass(frozen=True)
class IsolationIntegers:
    """The isolation decision on the integer FDI's scores (Q(2*QE), ``ecu.fdi_fixed_point``), the
    supervisor's run time (``ecu.supervisor_ecu.supervisor_kernel``; its C in ``ecu.codegen``): score > threshold exactly as the float
    comparison with the scores in noise variances (floor(threshold * 2^(2 QE))), separation by a
    Q16 ratio, the eq. 7 gate by exact fractions of MIN_LOSS_RATIO and MAX_LOSS_RATIO."""

    threshold_q: int
    separation_q16: int
    persistence: int
    min_ratio: tuple[int, int]  # numerator, denominator
    max_ratio: tuple[int, int]

    @classmethod
    def from_settings(cls, settings: IsolationSettings, score_bits: int) -> "IsolationIntegers":
        threshold = settings.detect_threshold
        threshold_q = math.floor(threshold * 2 ** score_bits) if math.isfinite(threshold) else (1 << 62)
        separation_q16 = round(settings.separation_ratio * 2 ** 16) if math.isfinite(settings.separation_ratio) \
            else SEPARATION_Q16_LIMIT - 1  # (with an infinite threshold: nothing is isolated anyway)
        if separation_q16 >= SEPARATION_Q16_LIMIT:
            raise ValueError(f"separation ratio {settings.separation_ratio} too large for the integer decision "
                             f"(< 128)")
        fractions = [Fraction(r).limit_denominator(1000) for r in (MIN_LOSS_RATIO, MAX_LOSS_RATIO)]
        return cls(min(threshold_q, 1 << 62), separation_q16, min(int(settings.persistence), 1 << 30),
                   *((f.numerator, f.denominator) for f in fractions))
