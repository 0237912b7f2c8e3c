"""One scenario run in process: the plant plus the five ECU step functions, no bus.

Timing (the same as on the lockstep bus): at cycle k the plant's sensors are quantised to the
DBC resolution; each corner computes its nominal LPV current (fixed point), adds the
compensation current for the force the supervisor commanded at cycle k-1 (eq. 29), and its
fault estimate; the supervisor isolates from the parity residuals and turns the isolated
corner's estimate into compensation forces for cycle k+1 (eq. 25).
With s = 0 the residual of cycle k needs only the currents held over the previous period, which
every node has from the previous cycle's frames. This is the one closed loop of the project's
in-process studies; the isolation thresholds are derived from it too (ecu.fdi_thresholds).

Controllers: ``passive`` (0 A), ``lpv`` (nominal LPV, no FDI/FTC), ``ftc`` (LPV + FDI + compensation).
The FDI runs in integers on the raw CAN values (``ecu.fdi_fixed_point``) unless ``float_fdi``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ecu import fdi, fdi_fixed_point, lpv_fixed_point
from ecu.calibration import CORNERS, Calibration
from ecu.constrained_allocation import ConstrainedAllocator
from ecu.current_allocation import CompensationStatus, DamperModel, allocate_current
from ecu.fault_isolation import (IsolationSettings, IsolationState, admissible_hypotheses, isolation_step,
                                 nominal_damper_force_n)
from ecu.lpv_controller import load_controllers
from ecu.reallocation import compensation_forces_n, compensation_matrix_from
from hil.in_process import ZDEF, ZDEFDOT, sensor_quantiser
from plant_sim import dynamics
from plant_sim.simulation import PlantSimulation

CONTROLLERS = ("passive", "lpv", "ftc")
ALLOCATIONS = ("paper", "constrained")  # eq. (25) on the healthy dampers / ecu.constrained_allocation


@dataclass(frozen=True)
class ScenarioResult:
    table: np.ndarray  # plant truth per sample
    fault_estimates_n: np.ndarray  # (n+1, 4): each corner's own F_hat
    compensation_forces_n: np.ndarray  # (n+1, 4) commanded
    compensation_status: np.ndarray  # (n+1, 4) CompensationStatus values as strings
    residuals: np.ndarray  # (n+1, 4) eq. (15)
    scores: np.ndarray  # (n+1, 4) GLR score per hypothesis (noise variances)
    isolated_corner: str | None
    isolation_time_s: float | None
    wall_s: float


class InProcessBench:
    """The ECU algorithms of one run, wired as on the bus but called directly."""

    def __init__(self, calibration: Calibration, codec, settings: IsolationSettings, controller: str,
                 float_fdi: bool = False, allocation: str = "paper"):
        if controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; expected {', '.join(CONTROLLERS)}")
        if allocation not in ALLOCATIONS:
            raise ValueError(f"unknown allocation {allocation!r}; expected {', '.join(ALLOCATIONS)}")
        self.allocation = allocation
        self.controller = controller
        self.calibration = calibration
        self.quantise = sensor_quantiser(codec)
        self.fixed = lpv_fixed_point.fixed_point_corners(load_controllers(calibration), codec)
        self.current_lsb, _ = codec.signal_scale("ECU_FL_OUT", "CurrentSetpoint")
        self.design = fdi.make_design(calibration, self.quantise.lsb)
        self.float_fdi = float_fdi
        self.fdi_fixed = fdi_fixed_point.design_fixed_point(
            self.design, self.quantise.lsb, self.current_lsb, calibration.damper["a1_spm"],
            calibration.damper["a2_pm"])
        self.settings = settings
        self.realloc = compensation_matrix_from(calibration)
        d = calibration.damper
        self.damper = DamperModel(d["fc_npa"], d["a1_spm"], d["a2_pm"], d["imax_a"],
                                  calibration.control["nominal_mean_current_a"])
        self.a1, self.a2 = d["a1_spm"], d["a2_pm"]
        self.allocator = ConstrainedAllocator(calibration.vehicle, d, self.damper.nominal_mean_current_a)

    def run(self, sim: PlantSimulation) -> ScenarioResult:
        started = time.perf_counter()
        n = sim.n_periods
        table = np.empty((n + 1, dynamics.N_OUTPUTS))
        estimates = np.zeros((n + 1, 4))
        forces_log = np.zeros((n + 1, 4))
        status_log = np.full((n + 1, 4), CompensationStatus.NONE.value, dtype=object)
        residual_log = np.zeros((n + 1, 4))
        score_log = np.zeros((n + 1, 4))
        state = sim.initial_state()
        sample = sim.sample(state)
        table[0] = sample.truth
        lpv_states = {c: lpv_fixed_point.initial_state(self.fixed[c]) for c in CORNERS}
        fdi_state = fdi.initial_state(self.design)
        isolation = IsolationState()
        previous_currents = np.zeros(4)
        commanded_forces = np.zeros(4)  # from the supervisor's previous cycle
        compensation_currents = np.zeros(4)
        i0 = self.damper.nominal_mean_current_a
        loss_num = loss_den = 0.0  # running loss-ratio estimate of the isolated corner
        authority = np.ones(4)
        nominal_currents = np.full(4, i0)
        for k in range(n):
            measured = self.quantise(sample.sensors)
            zdef, zdefdot = measured[ZDEF], measured[ZDEFDOT]
            currents = np.zeros(4)
            felt_compensation = compensation_currents.copy()  # held over the period just ended
            if self.controller != "passive":
                raw = np.rint(measured / self.quantise.lsb).astype(np.int64)
                zdef_raw, rate_raw = raw[ZDEF], raw[ZDEFDOT]
                comp_q15 = np.rint(compensation_currents / i0 * 2 ** 15).astype(np.int64)
                for i, corner in enumerate(CORNERS):
                    lpv_states[corner], raw = lpv_fixed_point.step(
                        self.fixed[corner], lpv_states[corner], zdef_raw[i], rate_raw[i], comp_q15[i])
                    nominal_currents[i] = raw * self.current_lsb
                    command = allocate_current(self.damper, raw * self.current_lsb, commanded_forces[i],
                                               zdef[i], zdefdot[i], authority[i])
                    # the setpoint as the bus carries it (DBC resolution, the codec's rounding)
                    currents[i] = np.rint(command.total_current_a / self.current_lsb) * self.current_lsb
                    compensation_currents[i] = command.compensation_current_a
                    status_log[k, i] = command.status.value
            forces_log[k] = commanded_forces
            if self.controller == "ftc":
                nominal = nominal_damper_force_n(self.calibration.damper, zdef, zdefdot, previous_currents)
                if self.float_fdi:
                    fdi_state, out = fdi.fdi_step(self.design, self.settings, self.calibration.damper,
                                                  fdi_state, measured, previous_currents, currents, sample.t_s)
                    residual_log[k], estimates[k], score_log[k] = out.residuals, out.estimates_n, out.scores
                    isolation = fdi_state.isolation
                else:
                    out = fdi_fixed_point.fdi_step(self.fdi_fixed, np.rint(measured / self.quantise.lsb),
                                                   np.rint(previous_currents / self.current_lsb))
                    residual_log[k] = out.residuals_q / 2.0 ** fdi_fixed_point.QE
                    estimates[k] = out.estimates_n
                    score_log[k] = out.scores_q / 2.0 ** (2 * fdi_fixed_point.QE)
                    isolation = isolation_step(self.settings, isolation, score_log[k], sample.t_s,
                                               admissible_hypotheses(estimates[k], nominal))
                if isolation.isolated is not None:
                    c = CORNERS.index(isolation.isolated)
                    loss_num += estimates[k, c] * nominal[c]
                    loss_den += nominal[c] ** 2
                    remaining = 1.0 - min(max(loss_num / loss_den, 0.0), 0.95) if loss_den > 0 else 1.0
                    if self.allocation == "paper":
                        commanded_forces = compensation_forces_n(self.realloc, isolation.isolated,
                                                                 estimates[k, c])
                    else:
                        authority[c] = remaining
                        # F_hat measures the loss at the current actually held, which includes the
                        # leaking damper's own compensation; the target is the loss at nominal current.
                        tanh_c = np.tanh(self.a1 * zdefdot[c] + self.a2 * zdef[c])
                        nominal_loss = estimates[k, c] - (1.0 - remaining) * self.damper.fc_npa * tanh_c * felt_compensation[c]
                        commanded_forces = self.allocator.forces(c, nominal_loss, remaining, zdef, zdefdot,
                                                                 nominal_currents)
            previous_currents = currents
            state, sample = sim.step(state, currents)
            table[k + 1] = sample.truth
        return ScenarioResult(table, estimates, forces_log, status_log, residual_log, score_log,
                              isolation.isolated, isolation.isolated_at_s, time.perf_counter() - started)


def metrics(sim: PlantSimulation, result: ScenarioResult) -> dict:
    """The metrics.json keys of section 'In-process runs' (issue 5), plus road holding and FTC detail."""
    t = result.table
    fault = sim.fault
    rms = lambda col, n=1: float(np.sqrt(np.mean(t[:, col:col + n] ** 2)))
    false_alarms = 0
    if result.isolated_corner is not None:
        wrong = result.isolated_corner != fault.corner
        early = fault.corner is not None and result.isolation_time_s < fault.onset_s
        false_alarms = int(wrong or early)
    estimate_error = None
    if result.isolated_corner is not None and result.isolated_corner == fault.corner:
        i = CORNERS.index(fault.corner)
        k0 = int(round(result.isolation_time_s / sim.ecu_period_s))
        true = t[k0:-1, dynamics.OUT_FDELTA + i]
        est = result.fault_estimates_n[k0:-1, i]
        denominator = float(np.sqrt(np.mean(true ** 2)))
        if denominator > 0:
            estimate_error = float(np.sqrt(np.mean((est - true) ** 2)) / denominator)
    statuses = result.compensation_status[:-1]
    requested = statuses != CompensationStatus.NONE.value
    return {
        "roll_rms_rad": rms(dynamics.OUT_ROLL),
        "pitch_rms_rad": rms(dynamics.OUT_PITCH),
        "heave_acc_rms_mps2": rms(dynamics.OUT_HEAVE_ACC),
        "tyre_force_rms_n": rms(dynamics.OUT_TYRE_FORCE, 4),
        "isolated_corner": result.isolated_corner,
        "isolation_time_s": result.isolation_time_s,
        "false_alarms": false_alarms,
        "fault_estimate_rel_rms_error": estimate_error,
        "max_current_a": float(t[:, dynamics.OUT_CURRENT:dynamics.OUT_CURRENT + 4].max()),
        "compensation_not_deliverable_fraction": (
            float(np.mean(statuses[requested] == CompensationStatus.NOT_DISSIPATIVE.value)) if requested.any() else None),
        "compensation_saturated_fraction": (
            float(np.mean(statuses[requested] == CompensationStatus.SATURATED.value)) if requested.any() else None),
        "sim_s": sim.duration_s,
        "wall_s": result.wall_s,
    }
