"""Integer arithmetic shared by the ECU run-time code: Q formats, rounding, tables.

Rounding rule at run time, everywhere: round half up, (x + 2^(s-1)) >> s with an arithmetic
shift (what C code on the ECU does); offline coefficients are rounded to nearest.
"""

from __future__ import annotations

import math

import numpy as np

Q15 = 15
ONE_Q15 = 1 << Q15
QV = 20  # v, w in Q20
COEF_BITS = 20  # |coefficient| < 2^20
STATE_HEADROOM_BITS = 30  # bound on |state| < 2^30 (int32 leaves one more bit)
TABLE_STEP_SHIFT = 6  # table step 1/64 in v
TABLE_MAX = 16.0
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


def shift_round(value, shift: int):
    """value / 2^shift, rounded half up (arithmetic shift); shift <= 0 multiplies."""
    if shift > 0:
        return (value + (1 << (shift - 1))) >> shift
    return value << (-shift)


def _table(fn) -> np.ndarray:
    grid = np.arange(int(TABLE_MAX * (1 << TABLE_STEP_SHIFT)) + 2) / (1 << TABLE_STEP_SHIFT)
    return np.rint(fn(grid) * ONE_Q15).astype(np.int64)


TANH_Q15 = _table(np.tanh)
TANH_RATIO_Q15 = _table(lambda v: np.where(v == 0, 1.0, np.tanh(v) / np.where(v == 0, 1.0, v)))


def exponent_for(values: np.ndarray, bits: int = COEF_BITS) -> int:
    """Q exponent that keeps max |values| * 2^q below 2^(bits-1)."""
    peak = float(np.max(np.abs(values)))
    return bits - 1 - math.ceil(math.log2(peak)) if peak > 0 else bits - 1


def quantise(values: np.ndarray, exponent: int) -> np.ndarray:
    """round(values * 2^exponent) as int64 (offline: round to nearest)."""
    return np.rint(values * 2.0 ** exponent).astype(np.int64)
