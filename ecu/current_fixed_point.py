"""A corner's currents in integers on raw CAN counts: eq. (29), the chassis-law current, the held currents.

The ECU run time (every node runs it on the same bus data, so all agree to the bit; the float
reference is ``ecu.current_allocation``). With v = a1*zdot_def + a2*z_def in Q20 from the raw
SuspDeflection / SuspDeflectionRate counts and tanh(v) from the Q15 table of ``ecu.q_format``
(``ecu.lpv_fixed_point.signed_tanh_q15``):

* eq. (29), I(F_c) = F_c*coth(v)/(alpha*fc): the compensation current in CurrentSetpoint counts
  Q8 (1/256 count), ``compensation_q8``: F_c (CompForce counts) * k_force / (alpha_q15 * tanh_q15),
  k_force = force LSB / (fc * current LSB) in Q16, rounded to nearest (ties up, ``div_round``),
  limited to [-In, min(Ic_max, Imax - In)] as the float reference (NOT_DISSIPATIVE at -In,
  SATURATED at the upper limit; tanh(v) = 0 asks an infinite current: the limit of its sign);
* the chassis-law current (``chassis_setpoint_raw``): F*coth(v)/fc with |tanh v| >= rho1_floor,
  the wrong sign (or v = 0) 0 A, within 0..Imax, in whole counts;
* the held currents (``held_currents_q16``): the dampers' currents at t_k modelled from the
  setpoints of k-1, in counts Q16: without a current lag the setpoints themselves; with one,
  S + (I0 - S)*decay (decay in Q30);
* a current in counts Q8 in the LPV law's Ic/In0 (Q15) by one multiply (``k_comp_q16``).
Rounding as everywhere at run time (``ecu.q_format``: half up). Every constant is derived from the
calibration and the DBC's signal scales in ``make_current_integers``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ecu.current_allocation import CompensationStatus, DamperModel
from ecu.q_format import ONE_Q15, Q15, QV

Q_COMP = 8  # compensation current: CurrentSetpoint counts in Q8
Q_HELD = 16  # held currents: counts in Q16
Q_DECAY = 30
# CompensationStatus as small integers (the C step's status codes)
STATUS_CODES = (CompensationStatus.NONE, CompensationStatus.DELIVERED, CompensationStatus.SATURATED,
                CompensationStatus.NOT_DISSIPATIVE)
STATUS_NONE, STATUS_DELIVERED, STATUS_SATURATED, STATUS_NOT_DISSIPATIVE = range(4)


@dataclass(frozen=True)
class CurrentIntegers:
    """Integer constants of a corner's current arithmetic (one set for all corners)."""

    kv_zdot: int  # v (Q20) = kv_zdot * zdot_raw + kv_z * z_raw
    kv_z: int
    k_force_q16: int  # current counts per CompForce count at tanh = 1, Q16
    compensation_max_q8: int  # Ic_max (eq. 29) in counts Q8
    current_raw_max: int  # Imax in counts
    rho1_floor_q15: int
    decay_q30: int  # the current lag's decay over a period (0: no lag)
    k_comp_q16: int  # Ic/In0 (Q15) = sr(compensation_q8 * k_comp_q16, 16)
    current_lsb_a: float  # for the diagnostics in amperes only

    def params(self) -> np.ndarray:
        """The kernels' constants in PARAM_NAMES order."""
        return np.array([getattr(self, name) for name in PARAM_NAMES], dtype=np.int64)


PARAM_NAMES = ("kv_zdot", "kv_z", "k_force_q16", "compensation_max_q8", "current_raw_max", "rho1_floor_q15",
               "decay_q30", "k_comp_q16")


def make_current_integers(damper: DamperModel, zdef_lsb_m: float, zdefdot_lsb_mps: float, current_lsb_a: float,
                          current_raw_max: int, force_lsb_n: float, rho1_floor: float = 0.0) -> CurrentIntegers:
    """The constants from the calibration's damper and the DBC's signal scales."""
    return CurrentIntegers(
        kv_zdot=round(damper.a1_spm * zdefdot_lsb_mps * (1 << QV)),
        kv_z=round(damper.a2_pm * zdef_lsb_m * (1 << QV)),
        k_force_q16=round(force_lsb_n / (damper.fc_npa * current_lsb_a) * (1 << 16)),
        compensation_max_q8=round(damper.compensation_max_a / current_lsb_a * (1 << Q_COMP)),
        current_raw_max=int(current_raw_max),
        rho1_floor_q15=round(rho1_floor * ONE_Q15),
        decay_q30=round(damper.lag.decay * (1 << Q_DECAY)),
        k_comp_q16=round(current_lsb_a / damper.nominal_mean_current_a * (1 << (Q15 - Q_COMP + 16))),
        current_lsb_a=current_lsb_a)


@numba.njit(cache=True)
def div_round(numerator, denominator):
    """numerator / denominator to the nearest integer, ties up (either sign of the denominator)."""
    if denominator < 0:
        numerator, denominator = -numerator, -denominator
    return (2 * numerator + denominator) // (2 * denominator)


@numba.njit(cache=True)
def v_q20(p, zdef_raw, zdefdot_raw):
    return p[0] * zdefdot_raw + p[1] * zdef_raw


@numba.njit(cache=True)
def compensation_q8(p, nominal_raw, force_raw, tanh_q15, authority_q15):
    """Eq. (29): (compensation current in counts Q8, status code) for CompForce ``force_raw``."""
    if force_raw == 0:
        return 0, STATUS_NONE
    nominal_q8 = nominal_raw << Q_COMP
    upper = min(p[3], (p[4] << Q_COMP) - nominal_q8)
    lower = -nominal_q8
    felt = authority_q15 * tanh_q15  # Q30
    if felt == 0:  # no MR force to be had: an infinite request, the limit of its sign
        return (upper, STATUS_SATURATED) if force_raw > 0 else (lower, STATUS_NOT_DISSIPATIVE)
    requested = div_round(force_raw * p[2] << (2 * Q15 + Q_COMP - 16), felt)
    if requested < lower:
        return lower, STATUS_NOT_DISSIPATIVE
    if requested > upper:
        return upper, STATUS_SATURATED
    return requested, STATUS_DELIVERED


@numba.njit(cache=True)
def total_setpoint_raw(p, nominal_raw, comp_q8):
    """The CurrentSetpoint count of nominal + compensation, rounded half up, within 0..Imax."""
    total = ((nominal_raw << Q_COMP) + comp_q8 + (1 << (Q_COMP - 1))) >> Q_COMP
    return min(max(total, 0), p[4])


@numba.njit(cache=True)
def chassis_setpoint_raw(p, force_raw, tanh_q15):
    """The chassis law's current for a whole-MR-force request (full authority), in counts."""
    if tanh_q15 == 0:
        return 0
    t = tanh_q15
    if abs(t) < p[5]:
        t = p[5] if t > 0 else -p[5]
    counts = div_round(force_raw * p[2], 2 * t)  # F*k/2^16 * 2^15/t
    return min(max(counts, 0), p[4])


@numba.njit(cache=True)
def comp_in_mean_current_q15(p, comp_q8):
    """A compensation current (counts Q8) as Ic/In0 in Q15, the LPV law's rho2 input (eq. 28)."""
    return (comp_q8 * p[7] + (1 << 15)) >> 16


@numba.njit(cache=True)
def held_currents_q16(p, held_before_q16, setpoints_raw):
    """(currents at t_k in counts Q16, the same in whole counts) from the setpoints of k-1."""
    held = np.empty(4, dtype=np.int64)
    raw = np.empty(4, dtype=np.int64)
    for j in range(4):
        s = np.int64(setpoints_raw[j]) << Q_HELD
        if p[6] == 0:
            held[j] = s
            raw[j] = setpoints_raw[j]
        else:
            held[j] = s + ((held_before_q16[j] - s) * p[6] + (1 << (Q_DECAY - 1)) >> Q_DECAY)
            raw[j] = min(max((held[j] + (1 << (Q_HELD - 1))) >> Q_HELD, 0), p[4])
    return held, raw


def held_currents_a(ints: CurrentIntegers, held_q16: np.ndarray) -> np.ndarray:
    """Held currents in amperes (for the float law parts: the chassis estimator, the FDI gate)."""
    return np.asarray(held_q16, dtype=np.int64) * ints.current_lsb_a / float(1 << Q_HELD)


def status_of(code: int) -> CompensationStatus:
    return STATUS_CODES[code]


def check_ranges(ints: CurrentIntegers, force_raw_max: int) -> None:
    """Raise ValueError if a product of the kernels could leave int64 (the C code's too)."""
    requested = force_raw_max * ints.k_force_q16 << (2 * Q15 + Q_COMP - 16)
    if 2 * requested >= 2 ** 62:
        raise ValueError("eq. (29)'s integer request would overflow int64 with these scales")
