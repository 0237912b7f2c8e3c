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

import numpy as np
import scipy.linalg

from ecu.lpv_controller import FILTER_LIMIT, LpvCornerController
from ecu.q_format import (ONE_Q15, Q15, QV, STATE_HEADROOM_BITS, INT32_MAX, INT32_MIN, exponent_for,
                          quantise, shift_round, signed_tanh_q15, tanh_q15, tanh_ratio_q15)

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

    def __post_init__(self):
        top = np.concatenate([self.A, self.B], axis=2)
        bottom = np.concatenate([self.C, self.D], axis=2)
        object.__setattr__(self, "_stacked", np.concatenate([top, bottom], axis=1).reshape(4, -1))


@dataclass(frozen=True)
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


def _clip_q15(value: int) -> int:
    return min(max(value, 0), ONE_Q15)


def polytope_weights_q15(fx: FixedPointCorner, rho1_q15: int, rho2_q15: int) -> np.ndarray:
    a = _clip_q15(shift_round((rho1_q15 - fx.rho1_min_q15) * fx.rho1_span_inv_q15, Q15))
    b = _clip_q15(shift_round((rho2_q15 - fx.rho2_min_q15) * fx.rho2_span_inv_q15, Q15))
    xi0 = shift_round((ONE_Q15 - a) * (ONE_Q15 - b), Q15)
    xi1 = shift_round(a * (ONE_Q15 - b), Q15)
    xi2 = shift_round((ONE_Q15 - a) * b, Q15)
    return np.array([xi0, xi1, xi2, ONE_Q15 - xi0 - xi1 - xi2], dtype=np.int64)


def step(fx: FixedPointCorner, state: FixedPointState, zdef_raw: int, zdefdot_raw: int,
         compensation_current_q15: int = 0) -> tuple[FixedPointState, int]:
    """One period on raw integers: (next state, CurrentSetpoint raw count).

    ``compensation_current_q15`` is Ic in units of In0 (Q15), for rho2's mean current.
    """
    v = fx.kv_zdot * int(zdefdot_raw) + fx.kv_z * int(zdef_raw)  # Q20
    tanh_v = tanh_q15(v)
    w = state.w_q20
    rho1 = shift_round(tanh_v * tanh_ratio_q15(w), Q15)
    rho2 = shift_round((ONE_Q15 + compensation_current_q15) * tanh_ratio_q15(v), Q15)
    xi = polytope_weights_q15(fx, rho1, rho2)
    n = fx.A.shape[1]
    blended = shift_round(xi @ fx.stacked, Q15).reshape(n + 1, n + 2)  # every block: Q15 weights
    a, b = blended[:n, :n], blended[:n, n:]
    c, d = blended[n:, :n], blended[n:, n:]
    y = np.array([int(zdef_raw), int(zdefdot_raw)], dtype=np.int64)
    # output u/In0 in Q20, from the state before the update
    u_w = int(shift_round(int(c[0] @ state.x), fx.qc + fx.qx - QV) + shift_round(int(d[0] @ y), fx.qd - QV))
    # current of this period from w before the update: In = In0*(1 + sign(v)*tanh(w))
    tanh_w = signed_tanh_q15(w)
    signed = tanh_w if v >= 0 else -tanh_w
    current_raw = shift_round(fx.current_unit_q15 * (ONE_Q15 + signed), 2 * Q15)
    current_raw = min(max(current_raw, 0), fx.current_raw_max)
    x_new = shift_round(a @ state.x, fx.qa) + shift_round(b @ y, fx.qb - fx.qx)
    x_new = np.clip(x_new, INT32_MIN, INT32_MAX)
    w_new = shift_round(fx.filter_a_q30 * w + fx.filter_b_q30 * u_w, 30)
    w_new = min(max(w_new, -fx.w_limit_q20), fx.w_limit_q20)
    return FixedPointState(x=x_new, w_q20=w_new), current_raw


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
