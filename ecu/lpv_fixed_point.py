"""The corner LPV controller in integers, on the raw CAN signal values (the ECU run-time).

Same algorithm as ``ecu.lpv_controller`` (the float reference), realised for fixed point:

* one balanced realisation shared by the four vertices (joint Gramians), so vertex matrices
  interpolate in common state coordinates and the states have comparable ranges;
* inputs are the raw integers of SuspDeflection / SuspDeflectionRate and the output is the raw
  CurrentSetpoint, with the DBC factors (read through the codec) folded into the coefficients;
* states int32 in Q``QX`` (chosen from the l1 norm of each vertex's y -> x response at the full
  DBC input range, so they cannot overflow), coefficients below 2^20 with one exponent per
  matrix block, int64 accumulators, saturation to int32;
* scheduling: v = a1*zdot + a2*z in Q20, tanh and tanh(x)/x by 1/64-step tables in Q15 with
  linear interpolation, polytope weights in Q15 that sum to exactly 2^15;
* the filter state is held as w = u_f/In0 in Q20, clamped to +-FILTER_LIMIT (anti-windup, as in
  the float reference).
Rounding: ``ecu.q_format`` (round half up at run time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import scipy.linalg

from ecu.lpv_controller import FILTER_LIMIT, LpvCornerController
from ecu.q_format import (INT32_MAX, INT32_MIN, ONE_Q15, Q15, QV, STATE_HEADROOM_BITS, TABLE_STEP_SHIFT,
                          TANH_Q15, TANH_RATIO_Q15, exponent_for, quantise)

# FixedPointCorner.kernel_params() in this order (the kernel's params[0..15]; ecu.codegen's struct)
KERNEL_PARAMS = ("qa", "qb", "qc", "qd", "qx", "kv_zdot", "kv_z", "filter_a_q30", "filter_b_q30", "w_limit_q20",
                 "rho1_min_q15", "rho1_span_inv_q15", "rho2_min_q15", "rho2_span_inv_q15", "current_unit_q15",
                 "current_raw_max")


@dataclass(frozen=True)
class FixedPointCorner:
    """Integer coefficients of one corner (derived deterministically from the float design)."""

    A: np.ndarray  # (4, n, n) int64, Q``qa``
    B: np.ndarray  # (4, n, 2), Q``qb`` per raw input count
    C: np.ndarray  # (4, 1, n), Q``qc``
    D: np.ndarray  # (4, 1, 2), Q``qd``
    qa: int
    qb: int
    qc: int
    qd: int
    qx: int  # states in Q(qx)
    kv_zdot: int  # v (Q20) = kv_zdot*zdot_raw + kv_z*z_raw
    kv_z: int
    filter_a_q30: int
    filter_b_q30: int
    w_limit_q20: int
    rho1_min_q15: int
    rho1_span_inv_q15: int  # 2^30 / span in Q15
    rho2_min_q15: int  # rho2 in units of In0 (Q15)
    rho2_span_inv_q15: int
    current_unit_q15: int  # In0 in raw CurrentSetpoint counts, Q15
    current_raw_max: int

    @property
    def stacked(self) -> np.ndarray:
        """(4, n + 1, n + 2): [[A, B], [C, D]] per vertex, blended in one product per step."""
        return self._stacked

    def kernel_params(self) -> np.ndarray:
        return self._params

    def __post_init__(self):
        params = np.array([getattr(self, name) for name in KERNEL_PARAMS], dtype=np.int64)
        object.__setattr__(self, "_params", params)
        top = np.concatenate([self.A, self.B], axis=2)
        bottom = np.concatenate([self.C, self.D], axis=2)
        object.__setattr__(self, "_stacked", np.concatenate([top, bottom], axis=1).reshape(4, -1))


@dataclass(frozen=True, slots=True)
class FixedPointState:
    x: np.ndarray  # int64 holding int32 values
    w_q20: int  # u_f / In0


def common_balanced_realisation(ctrl: LpvCornerController, input_scale: np.ndarray):
    """Vertex matrices in one balanced basis; inputs in raw counts (B, D absorb input_scale)."""
    B = ctrl.B * input_scale
    D = ctrl.D * input_scale
    wc = sum(scipy.linalg.solve_discrete_lyapunov(a, b @ b.T) for a, b in zip(ctrl.A, B))
    wo = sum(scipy.linalg.solve_discrete_lyapunov(a.T, c.T @ c) for a, c in zip(ctrl.A, ctrl.C))
    lc = np.linalg.cholesky(0.5 * (wc + wc.T))
    lo = np.linalg.cholesky(0.5 * (wo + wo.T))
    u, s, vt = np.linalg.svd(lo.T @ lc)
    t = lc @ vt.T / np.sqrt(s)  # x = T x_b
    ti = (np.sqrt(s)[:, None] * u.T) @ lo.T / s[:, None]
    return (np.array([ti @ a @ t for a in ctrl.A]), np.array([ti @ b for b in B]),
            np.array([c @ t for c in ctrl.C]), D)


def _l1_state_bound(A, B, input_max: np.ndarray, steps: int = 4000) -> float:
    """max over vertices and states of sum_k |A^k B| . input_max (the worst bounded input)."""
    worst = 0.0
    for a, b in zip(A, B):
        acc = np.zeros(a.shape[0])
        m = b.copy()
        for _ in range(steps):
            acc += np.abs(m) @ input_max
            m = a @ m
        worst = max(worst, float(acc.max()))
    return worst


def design_fixed_point(ctrl: LpvCornerController, zdef_factor: float, zdefdot_factor: float,
                       input_raw_max: tuple[int, int], current_factor: float,
                       current_raw_max: int) -> FixedPointCorner:
    """Quantised realisation of a float corner controller for raw CAN inputs and output."""
    i0 = ctrl.mean_current_a
    input_scale = ctrl.y_scale * np.array([zdef_factor, zdefdot_factor])
    A, B, C, D = common_balanced_realisation(ctrl, input_scale)
    C, D = C / i0, D / i0  # the output is w = u / In0
    bound = _l1_state_bound(A, B, np.array(input_raw_max, dtype=float))
    qx = STATE_HEADROOM_BITS - math.ceil(math.log2(bound))
    qa, qb, qc, qd = (exponent_for(m) for m in (A, B, C, D))
    af = ctrl.filter_pole
    box = ctrl.box
    return FixedPointCorner(
        A=quantise(A, qa), B=quantise(B, qb), C=quantise(C, qc), D=quantise(D, qd),
        qa=qa, qb=qb, qc=qc, qd=qd, qx=qx,
        kv_zdot=round(ctrl.a1_spm * zdefdot_factor * (1 << QV)),
        kv_z=round(ctrl.a2_pm * zdef_factor * (1 << QV)),
        filter_a_q30=round(af * (1 << 30)), filter_b_q30=round((1 - af) * (1 << 30)),
        w_limit_q20=round(FILTER_LIMIT * (1 << QV)),
        rho1_min_q15=round(box.rho1_min * ONE_Q15),
        rho1_span_inv_q15=round(ONE_Q15 / (box.rho1_max - box.rho1_min)),
        rho2_min_q15=round(box.rho2_min / i0 * ONE_Q15),
        rho2_span_inv_q15=round(ONE_Q15 * i0 / (box.rho2_max - box.rho2_min)),
        current_unit_q15=round(i0 / current_factor * ONE_Q15),
        current_raw_max=current_raw_max)


def initial_state(fx: FixedPointCorner) -> FixedPointState:
    return FixedPointState(x=np.zeros(fx.A.shape[1], dtype=np.int64), w_q20=0)


def polytope_weights_q15(fx: FixedPointCorner, rho1_q15: int, rho2_q15: int) -> np.ndarray:
    """The kernel's polytope weights (Q15, summing to exactly 2^15)."""
    p = fx.kernel_params()
    return np.array(_weights(np.int64(rho1_q15), np.int64(rho2_q15), p[10], p[11], p[12], p[13]), dtype=np.int64)


@numba.njit(cache=True)
def shift_round_int64(value, shift):
    """shift_round for int64 scalars inside the kernel."""
    if shift > 0:
        return (value + (np.int64(1) << (shift - 1))) >> shift
    return value << (-shift)


@numba.njit(cache=True)
def _lookup(table, v_q20, ratio):
    """Table at |v| (Q20), linear interpolation; past the table 1 (tanh) or ~1/v (tanh(v)/v)."""
    v = abs(v_q20)
    shift = QV - TABLE_STEP_SHIFT
    index = v >> shift
    if index >= table.shape[0] - 1:
        if ratio:
            return (np.int64(ONE_Q15) << QV) // v
        return np.int64(ONE_Q15)
    frac = v & ((np.int64(1) << shift) - 1)
    low = table[index]
    return low + shift_round_int64((table[index + 1] - low) * frac, shift)


@numba.njit(cache=True)
def _weights(rho1, rho2, r1min, r1inv, r2min, r2inv):
    """Bilinear convex coordinates on the 4 vertices, Q15, the last one closing the sum."""
    one = np.int64(ONE_Q15)
    a = min(max(shift_round_int64((rho1 - r1min) * r1inv, Q15), 0), one)
    b = min(max(shift_round_int64((rho2 - r2min) * r2inv, Q15), 0), one)
    xi0 = shift_round_int64((one - a) * (one - b), Q15)
    xi1 = shift_round_int64(a * (one - b), Q15)
    xi2 = shift_round_int64((one - a) * b, Q15)
    return xi0, xi1, xi2, one - xi0 - xi1 - xi2


@numba.njit(cache=True)
def step_kernel(stacked, n, params, tanh_table, ratio_table, x, w, zdef_raw, zdefdot_raw, comp_q15):
    """The integer step (see ``step``); params = FixedPointCorner.kernel_params()."""
    qa, qb, qc, qd, qx = params[0], params[1], params[2], params[3], params[4]
    kv_zdot, kv_z, fa, fb, wlim = params[5], params[6], params[7], params[8], params[9]
    r1min, r1inv, r2min, r2inv, unit, cmax = params[10], params[11], params[12], params[13], params[14], params[15]
    one = np.int64(ONE_Q15)
    v = kv_zdot * zdefdot_raw + kv_z * zdef_raw  # Q20
    tanh_v = _lookup(tanh_table, v, False)
    rho1 = shift_round_int64(tanh_v * _lookup(ratio_table, w, True), Q15)
    rho2 = shift_round_int64((one + comp_q15) * _lookup(ratio_table, v, True), Q15)
    xi0, xi1, xi2, xi3 = _weights(rho1, rho2, r1min, r1inv, r2min, r2inv)
    k_total = stacked.shape[1]
    blended = np.empty(k_total, dtype=np.int64)
    for k in range(k_total):  # every block blended with the Q15 weights
        blended[k] = shift_round_int64(xi0 * stacked[0, k] + xi1 * stacked[1, k] + xi2 * stacked[2, k]
                                       + xi3 * stacked[3, k], Q15)
    cols = n + 2
    acc_c = np.int64(0)
    for j in range(n):
        acc_c += blended[n * cols + j] * x[j]
    acc_d = blended[n * cols + n] * zdef_raw + blended[n * cols + n + 1] * zdefdot_raw
    # output u/In0, Q20, from the old state
    u_w = shift_round_int64(acc_c, qc + qx - QV) + shift_round_int64(acc_d, qd - QV)
    tanh_w = _lookup(tanh_table, w, False)
    if w < 0:
        tanh_w = -tanh_w
    signed = tanh_w if v >= 0 else -tanh_w
    current = min(max(shift_round_int64(unit * (one + signed), 2 * Q15), 0), cmax)
    x_new = np.empty(n, dtype=np.int64)
    for i in range(n):
        acc_a = np.int64(0)
        for j in range(n):
            acc_a += blended[i * cols + j] * x[j]
        acc_b = blended[i * cols + n] * zdef_raw + blended[i * cols + n + 1] * zdefdot_raw
        value = shift_round_int64(acc_a, qa) + shift_round_int64(acc_b, qb - qx)
        x_new[i] = min(max(value, INT32_MIN), INT32_MAX)
    w_new = min(max(shift_round_int64(fa * w + fb * u_w, 30), -wlim), wlim)
    return x_new, w_new, current


@numba.njit(cache=True)
def signed_tanh_q15(v_q20):
    """tanh(v) in Q15 for v in Q20 (the kernel's table, sign restored)."""
    t = _lookup(TANH_Q15, v_q20, False)
    return t if v_q20 >= 0 else -t


@numba.njit(cache=True)
def signed_tanh_q15_array(v_q20):
    """tanh(v) in Q15 for an int64 array v in Q20 (the kernel's table)."""
    out = np.empty(v_q20.shape[0], dtype=np.int64)
    for i in range(v_q20.shape[0]):
        out[i] = signed_tanh_q15(v_q20[i])
    return out


def step(fx: FixedPointCorner, state: FixedPointState, zdef_raw: int, zdefdot_raw: int,
         compensation_current_q15: int = 0) -> tuple[FixedPointState, int]:
    """One period on raw integers: (next state, CurrentSetpoint raw count).

    v = a1*zdot + a2*z (Q20); rho1 = |tanh v|*tanh(w)/w, rho2 = (1 + Ic/In0)*tanh(v)/v (Q15);
    polytope weights (Q15, summing to 2^15) blend [[A, B], [C, D]]; u/In0 = C x + D y (Q20) from
    the old state; the current of the period In0*(1 + sign(v)*tanh(w)) in raw counts; x+ = A x + B y
    saturated to int32; w+ = af*w + (1 - af)*u clamped (anti-windup). ``compensation_current_q15``
    is Ic in units of In0 (Q15). Compiled with numba; ``step_kernel.py_func`` is the same code
    in plain Python.
    """
    x_new, w_new, current = step_kernel(fx.stacked, fx.A.shape[1], fx.kernel_params(), TANH_Q15,
                                         TANH_RATIO_Q15, state.x, np.int64(state.w_q20),
                                         np.int64(zdef_raw), np.int64(zdefdot_raw),
                                         np.int64(compensation_current_q15))
    return FixedPointState(x=x_new, w_q20=int(w_new)), int(current)


def fixed_point_corners(controllers: dict, codec) -> dict[str, FixedPointCorner]:
    """Integer realisations of every corner, with the signal scales of the DBC."""
    zdef_factor, _ = codec.signal_scale("PLANT_SENSORS_FL", "SuspDeflection")
    zdefdot_factor, _ = codec.signal_scale("PLANT_SENSORS_FL", "SuspDeflectionRate")
    current_factor, _ = codec.signal_scale("ECU_FL_OUT", "CurrentSetpoint")
    raw_max = tuple(max(abs(x) for x in codec.signal_raw_range("PLANT_SENSORS_FL", s))
                    for s in ("SuspDeflection", "SuspDeflectionRate"))
    current_raw_max = codec.signal_raw_range("ECU_FL_OUT", "CurrentSetpoint")[1]
    return {corner: design_fixed_point(ctrl, zdef_factor, zdefdot_factor, raw_max, current_factor,
                                       current_raw_max)
            for corner, ctrl in controllers.items()}

