"""One scenario run in process: the plant plus the five ECU step functions, no bus.

The corners (``ecu.corner_ecu``) and the supervisor (``ecu.supervisor_ecu``) are the step
functions the ECU processes run; here their inputs are what the bus would carry, in raw counts:
at cycle k the plant's sensors at DBC resolution, the setpoints of cycle k-1 and the
supervisor's command of cycle k-1 go to the corners; the sensors, the setpoints of k-1 and the
corners' outputs of cycle k go to the supervisor, whose command the corners apply at k+1. The
lockstep bus bench (``hil.bus_run``) reproduces this run frame for frame. The isolation
thresholds are derived from it (``hil.fdi_thresholds``).

Controllers: ``passive`` (0 A), ``lpv`` (nominal LPV, no FDI/FTC), ``ftc`` (LPV + FDI + compensation).
The FDI runs in integers on the raw CAN values (``ecu.fdi_fixed_point``) unless ``float_fdi``.

Two loops run the same kernels (``ecu.corner_ecu.corner_kernel``, ``ecu.supervisor_ecu.supervisor_kernel``,
``ecu.fdi_fixed_point.fdi_kernel``, the plant's ``sample_into`` / ``advance_into``): ``compiled_loop``
runs whole simulated seconds in one numba call (the default where every node runs its integer
run time), the stepwise loop calls the nodes' Python step functions once per cycle as the ECU
processes do (``compiled=False``; also with ``float_law``, ``float_fdi`` and for the per-stage
clock). Both give the same result bit for bit (tests/test_in_process_loops.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from ecu import corner_ecu, fdi_fixed_point, supervisor_ecu
from ecu import current_fixed_point as cfp
from ecu.calibration import CORNERS, Calibration
from ecu.current_allocation import CompensationStatus
from ecu.fault_isolation import IsolationSettings
from ecu.lpv_controller import load_controllers
from dbc.codec import sensor_counts_into, sensor_quantiser
from plant_sim import dynamics
from plant_sim.bench_process import vehicle_speed_raw
from plant_sim.simulation import PlantSimulation, advance_into, sample_into


@dataclass(frozen=True)
class ScenarioResult:
    table: np.ndarray  # plant truth per sample
    fault_estimates_n: np.ndarray  # (n+1, 4): each corner's own F_hat as its ECU_xx_OUT carries it
    compensation_forces_n: np.ndarray  # (n+1, 4) commanded (SUP_CMD of the previous cycle)
    compensation_status: np.ndarray  # (n+1, 4) CompensationStatus values as strings
    residuals: np.ndarray  # (n+1, 4) ResidualNorm as on the bus: sqrt(score / threshold)
    scores: np.ndarray  # (n+1, 4) GLR score per hypothesis (noise variances), the supervisor's
    isolated_corner: str | None
    isolation_time_s: float | None
    wall_s: float
    setpoints_raw: np.ndarray  # (n+1, 4) CurrentSetpoint counts per cycle


class StageClock:
    """Per-stage wall time of a run (``InProcessBench.run(stage_s=...)``): each call charges the
    time since the previous one to the named stage, in seconds."""

    def __init__(self, stage_s: dict[str, float]):
        self.stage_s = stage_s
        self.last = time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.stage_s[stage] = self.stage_s.get(stage, 0.0) + now - self.last
        self.last = now


def _no_clock(stage: str) -> None:
    pass


class InProcessBench:
    """The five ECU step functions of one run, wired as on the bus but called directly."""

    def __init__(self, calibration: Calibration, codec, settings: IsolationSettings, controller: str,
                 float_fdi: bool = False, allocation: str = "paper", float_law: bool = False, compiled: bool = True):
        # (controller and allocation are checked by the node configs below)
        self.controller, self.allocation = controller, allocation
        self.compiled = compiled and not float_law and not float_fdi
        controllers = load_controllers(calibration) if controller != "passive" else None
        self.corners = [corner_ecu.make_corner_config(c, calibration, codec, settings, controller, float_law,
                                                      controllers) for c in CORNERS]
        self.supervisor = supervisor_ecu.make_supervisor_config(calibration, codec, settings, controller,
                                                                allocation, float_fdi)
        self.codec = codec
        self.quantise = sensor_quantiser(codec)
        self.wire = self.supervisor.wire
        # (the compiled loop stacks the four laws: one state size for all, as the generated C has)
        self.compiled = self.compiled and len({c.kernel_law[0].shape for c in self.corners}) == 1

    def sensors_raw(self, sensors: np.ndarray) -> np.ndarray:
        """The plant's sensors as raw CAN counts (the codec's rounding and saturation)."""
        return self.quantise.counts(sensors)

    def run(self, sim: PlantSimulation, progress: Callable[[float], None] | None = None,
            stage_s: dict[str, float] | None = None) -> ScenarioResult:
        """The whole run; ``progress(simulated seconds)`` is called once per simulated second.
        ``stage_s``: filled with the seconds spent per stage (sensors, fdi, corners, supervisor,
        plant, bookkeeping), for ``benchmarks/in_process_speed.py`` (the stepwise loop)."""
        if self.compiled and stage_s is None:
            return self._run_compiled(sim, progress)
        started = time.perf_counter()
        lap = StageClock(stage_s) if stage_s is not None else _no_clock
        report_every = max(1, int(round(1.0 / sim.ecu_period_s)))
        n = sim.n_periods
        table = np.empty((n + 1, dynamics.N_OUTPUTS))
        estimates = np.zeros((n + 1, 4))
        forces_log = np.zeros((n + 1, 4))
        status_log = np.full((n + 1, 4), CompensationStatus.NONE.value, dtype=object)
        residual_log = np.zeros((n + 1, 4))
        score_log = np.zeros((n + 1, 4))
        setpoint_log = np.zeros((n + 1, 4), dtype=np.int64)
        state = sim.initial_state()
        sample = sim.sample(state)
        table[0] = sample.truth
        corner_states = [corner_ecu.initial_state(c) for c in self.corners]
        sup_state = supervisor_ecu.initial_state(self.supervisor)
        previous_setpoints = np.zeros(4, dtype=np.int64)
        held_q16 = np.zeros(4, dtype=np.int64)  # the dampers' currents as the ECUs model them (current lag)
        current_params = self.supervisor.currents.params()
        command = None  # SUP_CMD of the previous cycle (none before the first)
        speed_raw = vehicle_speed_raw(self.codec, sim)  # VEHICLE_SPEED, as the plant sends it before cycle 0's sensors
        wire = self.wire
        out = None
        for k in range(n):
            lap("bookkeeping")
            raw = self.sensors_raw(sample.sensors)
            setpoints = np.zeros(4, dtype=np.int64)
            reported = np.zeros(4, dtype=np.int64)
            lap("sensors")
            # the five nodes' integer FDI of this cycle has the same inputs: computed once here
            held_q16, held_raw = cfp.held_currents_q16(current_params, held_q16, previous_setpoints)
            shared = (fdi_fixed_point.fdi_step(self.supervisor.fdi, raw, held_raw)
                      if self.controller == "ftc" and not self.supervisor.float_fdi else None)
            lap("fdi")
            for i, config in enumerate(self.corners):
                corner_states[i], corner_out = corner_ecu.corner_step(config, corner_states[i], raw,
                                                                      previous_setpoints, command, shared)
                setpoints[i], reported[i] = corner_out.setpoint_raw, corner_out.fault_estimate_raw
                status_log[k, i] = corner_out.compensation_status
                residual_log[k, i] = corner_out.residual_norm_raw * wire.residual_lsb
            lap("corners")
            if command is not None:
                forces_log[k] = np.array(command.compensation_force_raw) * wire.force_lsb_n
            estimates[k] = reported * wire.estimate_lsb_n
            lap("bookkeeping")
            sup_state, out = supervisor_ecu.supervisor_step(self.supervisor, sup_state, raw, previous_setpoints,
                                                            sample.t_s, shared, speed_raw)
            lap("supervisor")
            score_log[k] = out.scores
            setpoint_log[k] = setpoints
            command, previous_setpoints = out.command, setpoints
            lap("bookkeeping")
            state, sample = sim.step(state, setpoints * wire.current_lsb_a)
            lap("plant")
            table[k + 1] = sample.truth
            if progress is not None and (k + 1) % report_every == 0:
                progress((k + 1) * sim.ecu_period_s)
        isolated = out.isolated_corner if out is not None else None
        isolated_at = out.isolated_at_s if out is not None else None
        return ScenarioResult(table, estimates, forces_log, status_log, residual_log, score_log,
                              isolated, isolated_at, time.perf_counter() - started, setpoint_log)


    def _run_compiled(self, sim: PlantSimulation, progress: Callable[[float], None] | None) -> ScenarioResult:
        """``run`` in ``compiled_loop``, one simulated second per call."""
        started = time.perf_counter()
        n, wire, sup = sim.n_periods, self.wire, self.supervisor
        corners = self.corners
        laws = np.stack([c.kernel_law[0] for c in corners])
        law_n = corners[0].kernel_law[1]
        nodes = (laws, np.stack([c.kernel_law[2] for c in corners]), np.stack([c.kernel_consts for c in corners]),
                 np.stack([c._current_params for c in corners]), np.stack([c._loss_params for c in corners]),
                 sup.kernel_consts, sup.kernel_tables, sup.fdi.kernel_args)
        quantise = (self.quantise.low, self.quantise.high, self.quantise.lsb)
        corner_states = np.stack([corner_ecu.state_vector(c, corner_ecu.initial_state(c)) for c in corners])
        sup_initial = supervisor_ecu.initial_state(sup)
        sup_state, sup_times = supervisor_ecu.state_vector(sup_initial)
        chassis = sup_initial.chassis.vector.copy() if sup_initial.chassis is not None else np.zeros(1, np.float32)
        state = sim.initial_state()
        # loop state: x, the dampers' currents, the sample (truth, sensors), the setpoints of k-1,
        # the held currents, SUP_CMD of k-1 (corner_ecu.M_*: not valid before the first)
        loop = (state.x.copy(), state.currents_a.copy(), np.empty(dynamics.N_OUTPUTS), np.empty(dynamics.N_SENSORS),
                np.zeros(4, dtype=np.int64), np.zeros(4, dtype=np.int64), np.zeros(corner_ecu.N_COMMAND, np.int64))
        sample_into(loop[0], loop[1], 0, sim.kernel_args, loop[2], loop[3])
        table = np.empty((n + 1, dynamics.N_OUTPUTS))
        table[0] = loop[2]
        logs = tuple(np.zeros((n + 1, 4), dtype=np.int64) for _ in range(6))  # setpoints, estimates, forces,
        # (statuses, residual norms, scores)
        speed_raw = vehicle_speed_raw(self.codec, sim)
        chunk = max(1, int(round(1.0 / sim.ecu_period_s)))
        for first in range(0, n, chunk):
            last = min(n, first + chunk)
            compiled_loop(first, last, sim.ecu_period_s, wire.current_lsb_a, float(sim.params.imax_a), speed_raw,
                          sim.kernel_args, quantise, nodes, law_n, corner_states, sup_state, sup_times, chassis,
                          loop, table, logs)
            if progress is not None and last % chunk == 0:
                progress(last * sim.ecu_period_s)
        setpoints, estimates_raw, forces_raw, statuses, residuals_raw, scores_q = logs
        status_names = np.array([cfp.status_of(code).value for code in range(len(cfp.STATUS_CODES))], dtype=object)
        isolated = None
        isolated_at = None
        if sup_state[supervisor_ecu.S_ISOLATED] >= 0:
            isolated = CORNERS[int(sup_state[supervisor_ecu.S_ISOLATED])]
            isolated_at = float(sup_times[supervisor_ecu.T_ISOLATED_AT])
        return ScenarioResult(table, estimates_raw * wire.estimate_lsb_n, forces_raw * wire.force_lsb_n,
                              status_names[statuses], residuals_raw * wire.residual_lsb,
                              scores_q / 2.0 ** (2 * fdi_fixed_point.QE), isolated, isolated_at,
                              time.perf_counter() - started, setpoints)


@numba.njit(cache=True)
def compiled_loop(first, last, period_s, current_lsb_a, imax_a, speed_raw, plant, quantise, nodes, law_n,
                  corner_states, sup_state, sup_times, chassis, loop, table, logs):
    """Cycles ``first`` .. ``last`` - 1 of ``InProcessBench.run`` (the module docstring), every
    state in the arrays passed (updated in place); ``nodes``: the corners' and the supervisor's
    kernel arguments; ``logs``: setpoints, FaultEstimate, CompForce, status codes, ResidualNorm
    counts and the GLR scores the isolation decided on (Q(2 QE)) per cycle."""
    laws, law_params, corner_consts, corner_cp, corner_lp, sup_consts, sup_tables, fdi = nodes
    low, high, lsb = quantise
    x, damper_currents, truth, sensors, previous_setpoints, held_q16, command = loop
    setpoint_log, estimate_log, force_log, status_log, residual_log, score_log = logs
    raw = np.empty(16, dtype=np.int64)
    e = np.zeros(fdi[0].shape[0], dtype=np.int64)
    scores, residuals, estimates = np.zeros(4, np.int64), np.zeros(4, np.int64), np.zeros(4, np.int64)
    corner_new = np.empty(corner_states.shape[1], dtype=np.int64)
    corner_out = np.empty(corner_ecu.N_CORNER_OUTPUTS, dtype=np.int64)
    sup_new = np.empty_like(sup_state)
    chassis_new = np.empty_like(chassis)
    sup_out = np.empty(supervisor_ecu.N_SUPERVISOR_OUTPUTS, dtype=np.int64)
    decision_scores = np.zeros(4, np.int64)
    setpoints = np.empty(4, dtype=np.int64)
    currents = np.empty(4)
    ftc = sup_consts[supervisor_ecu.G_CONTROLLER] == 2
    for k in range(first, last):
        sensor_counts_into(sensors, low, high, lsb, raw)  # the sensors as the codec carries them, in counts
        # the five nodes' integer FDI of this cycle has the same inputs: computed once here
        held, held_raw = cfp.held_currents_q16(sup_tables[0], held_q16, previous_setpoints)
        held_q16[:] = held
        if ftc:
            fdi_fixed_point.fdi_kernel(fdi, raw, held_raw, e, scores, residuals, estimates)
        for i in range(4):
            corner_ecu.corner_kernel((laws[i], law_n, law_params[i]), corner_consts[i], corner_cp[i], corner_lp[i],
                                     corner_states[i], corner_new, raw, previous_setpoints, command, scores, residuals,
                                     estimates, np.int64(-1), corner_out)
            corner_states[i] = corner_new
            setpoints[i] = corner_out[corner_ecu.R_SETPOINT]
            estimate_log[k, i] = corner_out[corner_ecu.R_ESTIMATE]
            status_log[k, i] = corner_out[corner_ecu.R_STATUS]
            residual_log[k, i] = corner_out[corner_ecu.R_RESIDUAL]
        if command[corner_ecu.M_VALID] != 0:
            force_log[k] = command[corner_ecu.M_FORCES:corner_ecu.M_FORCES + 4]
        supervisor_ecu.supervisor_kernel(sup_consts, sup_tables, sup_state, sup_new, sup_times, chassis, chassis_new,
                                         raw, previous_setpoints, speed_raw, k * period_s, scores, estimates, e,
                                         np.int64(supervisor_ecu.DECIDE_IN_KERNEL), sup_out, decision_scores)
        sup_state[:] = sup_new
        chassis[:] = chassis_new
        if ftc:
            score_log[k] = decision_scores
        setpoint_log[k] = setpoints
        command[corner_ecu.M_VALID] = 1
        command[corner_ecu.M_FTC_STATE] = sup_out[supervisor_ecu.O_FTC_STATE]
        command[corner_ecu.M_ISOLATED] = sup_out[supervisor_ecu.O_ISOLATED]
        command[corner_ecu.M_FORCES:corner_ecu.M_FORCES + 4] = sup_out[supervisor_ecu.O_FORCES:
                                                                       supervisor_ecu.O_FORCES + 4]
        previous_setpoints[:] = setpoints
        for j in range(4):  # the plant holds the setpoints, within 0..Imax (PlantSimulation.clip_currents)
            currents[j] = min(max(setpoints[j] * current_lsb_a, 0.0), imax_a)
        advance_into(x, damper_currents, currents, k, plant)
        sample_into(x, damper_currents, k + 1, plant, truth, sensors)
        table[k + 1] = truth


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
