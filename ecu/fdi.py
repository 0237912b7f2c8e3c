"""Fault detection, isolation and estimation per cycle (one pure step over explicit state).

Inputs of a cycle: the 16 sensor values (physical units, as decoded from the bus), the currents
held over the previous period and the ones chosen for this period. rho1 = tanh(a1*zdot_def +
a2*z_def) per corner is computed from the measurements and pulled into the current (eq. 13).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ecu import parity_space
from ecu.calibration import CORNERS, Calibration
from ecu.fault_isolation import (IsolationSettings, IsolationState, admissible_hypotheses, isolation_step,
                                 nominal_damper_force_n)
from ecu.vehicle_model import continuous_vehicle, discretise

HORIZON = 0  # see ecu/parity_space.py and benchmarks/parity_study.py for the choice
ZDEF, ZDEFDOT = slice(8, 12), slice(12, 16)


@dataclass(frozen=True)
class FdiState:
    parity: parity_space.ParityState
    isolation: IsolationState = field(default_factory=IsolationState)


@dataclass(frozen=True)
class FdiOutput:
    scores: np.ndarray  # GLR score per corner (noise variances)
    residuals: np.ndarray  # eq. (15) residual per corner (noise std units)
    isolated: str | None
    isolated_at_s: float | None
    fault_estimate_n: float  # F_hat of the isolated corner (0 before isolation)
    estimates_n: np.ndarray  # F_hat of every corner, each as if it were the leaking one


def make_design(calibration: Calibration, sensor_lsb: np.ndarray) -> parity_space.ParityDesign:
    """Parity design for all 16 sensors; noise = the DBC quantisation (LSB/sqrt(12))."""
    model = discretise(continuous_vehicle(calibration), calibration.ts_s)
    return parity_space.design(model, HORIZON, sensor_lsb / np.sqrt(12.0))


def initial_state(design: parity_space.ParityDesign) -> FdiState:
    return FdiState(parity_space.initial_state(design, 16))


def fdi_step(design, settings: IsolationSettings, damper: dict, state: FdiState,
             sensors: np.ndarray, current_prev_a: np.ndarray, current_now_a: np.ndarray,
             t_s: float) -> tuple[FdiState, FdiOutput]:
    """``damper``: the calibration's [damper] table (eq. 4 coefficients)."""
    rho1 = np.tanh(damper["a1_spm"] * sensors[ZDEFDOT] + damper["a2_pm"] * sensors[ZDEF])
    parity = parity_space.push(state.parity, sensors, rho1 * current_prev_a, rho1 * current_now_a)
    eps = parity_space.residual_vector(design, parity)
    if eps is None:
        return FdiState(parity, state.isolation), FdiOutput(np.zeros(4), np.zeros(4), None, None, 0.0,
                                                            np.zeros(4))
    scores = parity_space.glr_scores(design, eps)
    estimates = np.array([parity_space.fault_estimate_n(design, eps, i) for i in range(4)])
    nominal = nominal_damper_force_n(damper, sensors[ZDEF], sensors[ZDEFDOT], current_prev_a)
    isolation = isolation_step(settings, state.isolation, scores, t_s, admissible_hypotheses(estimates, nominal))
    estimate = 0.0
    if isolation.isolated is not None:
        estimate = float(estimates[CORNERS.index(isolation.isolated)])
    output = FdiOutput(scores, parity_space.isolation_residuals(design, eps), isolation.isolated,
                       isolation.isolated_at_s, estimate, estimates)
    return FdiState(parity, isolation), output
