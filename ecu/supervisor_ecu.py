"""The supervisor ECU's cycle as a pure step function on raw CAN integers (no bus, no clock).

Inputs of cycle k (decoded from the bus): the 16 sensors of cycle k and the four
CurrentSetpoints of cycle k-1 (held over the period that ended at t_k). Nothing of cycle k from
the corners is needed, so the supervisor computes in parallel with them and its command, applied
by the corners at cycle k+1, is on the bus before the plant's next sensors (two bus hops per
lockstep cycle, not three).

Per cycle:
* the GLR scores and estimates of the four single-leak hypotheses from the integer parity FDI
  (s = 0, eq. 14-18, ``ecu.fdi_fixed_point``; ``float_fdi``: the float reference ``ecu.fdi``), and
  the isolation decision (``ecu.fault_isolation``: threshold, separation, persistence, latch and
  the eq. 7 loss-ratio gate) on the residual with the body's mass and inertia errors, learnt online,
  taken out (``ecu.body_adaptation``); the corners send their own F_hat too (ECU_xx_OUT), for the record;
* once a corner is isolated, the compensation forces from its F_hat: eq. (25) on the healthy
  dampers (``ecu.reallocation``), or the constrained allocation over all four
  (``ecu.constrained_allocation``);
* SUP_CMD: FtcState, IsolatedCorner, CompForceFL..RR (10 N resolution).

The constrained allocation needs each corner's nominal (LPV) current and the leaking corner's own
compensation current, which the bus does not carry: the supervisor reconstructs those of cycle
k-1 from the setpoint each corner sent and the force it had asked of it, as the corner computed
it (``ecu.constrained_allocation.shadow_compensation_raw``, in integers like the allocation).

The cycle is one numba kernel, ``supervisor_kernel``, on vectors (state S_*, times T_*, outputs
O_*), the chassis law's float32 kernel inside; ``supervisor_step`` (the ECU process's call) packs
its dataclass state into them, the in-process compiled loop (``hil.scenario``) keeps the vectors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from dbc.codec import KMH_TO_MPS
from ecu import body_adaptation, chassis_control, constrained_allocation
from ecu import chassis_float32 as f32
from ecu import current_fixed_point as cfp
from ecu import fdi, fdi_fixed_point, lpv_fixed_point
from ecu.calibration import CORNERS, Calibration
from ecu.constrained_allocation import ConstrainedIntegers, make_constrained_integers
from ecu.corner_ecu import (CONTROLLERS, FTC_CHASSIS, FTC_COMPENSATING_CONSTRAINED, FTC_COMPENSATING_EQ25,
                            FTC_MONITORING, SupervisorCommand, WireScales, current_integers)
from ecu.current_allocation import DamperModel
from ecu.fault_isolation import (SCORE_SATURATION, IsolationIntegers, IsolationSettings, IsolationState,
                                 LossRatioIntegers, loss_ratio_step, make_loss_ratio_integers, nominal_force_int_n,
                                 remaining_share_q15)
from ecu.q_format import ONE_Q15
from ecu.reallocation import compensation_matrix_from

# eq. (25) on the healthy dampers / ecu.constrained_allocation / ecu.chassis_control (body control + leak)
ALLOCATIONS = ("paper", "constrained", "chassis")
A_PAPER, A_CONSTRAINED, A_CHASSIS = range(3)

# supervisor_kernel's vectors. Constants (SupervisorConfig.kernel_consts): controller (CONTROLLERS
# index), allocation (ALLOCATIONS index), the integer isolation decision (IsolationIntegers), the
# CompForce range, In0 in counts (the constrained allocation's unobservable nominal), the DBC's
# FtcState codes
(G_CONTROLLER, G_ALLOCATION, G_THRESHOLD_Q, G_SEPARATION_Q16, G_PERSISTENCE, G_MIN_NUM, G_MIN_DEN, G_MAX_NUM,
 G_MAX_DEN, G_FORCE_MIN, G_FORCE_MAX, G_NOMINAL_DEFAULT, G_FTC_MONITORING, G_FTC_EQ25, G_FTC_CONSTRAINED,
 G_FTC_CHASSIS, N_SUPERVISOR_CONSTS) = range(17)
FTC_CODES = (FTC_MONITORING, FTC_COMPENSATING_EQ25, FTC_COMPENSATING_CONSTRAINED, FTC_CHASSIS)  # G_FTC_..
# state (int64): held currents (counts Q16), loss-ratio sums, the isolation candidate and its run
# length (-1: none), the isolated corner (-1: none, latched), CompForce counts sent at k-1 and
# k-2, tanh(v) at k-1 (Q15), the isolated damper's remaining share (Q15), the body adaptation's sums
# (ecu.body_adaptation: numerators, then denominators, per body axis); the C's struct
S_HELD, S_LOSS_NUM, S_LOSS_DEN, S_CANDIDATE, S_RUN, S_ISOLATED, S_COMMAND = 0, 4, 5, 6, 7, 8, 9
S_COMMAND_BEFORE, S_TANH_BEFORE, S_REMAINING, S_BODY = 13, 17, 21, 22
N_SUPERVISOR_STATE = 28
# times (float64): the candidate's first cycle, the isolation's cycle (s)
T_RUN_START, T_ISOLATED_AT = range(2)
# outputs: SUP_CMD's FtcState, IsolatedCorner (0: none, 1..4), CompForceFL..RR (counts)
O_FTC_STATE, O_ISOLATED, O_FORCES = range(3)
N_SUPERVISOR_OUTPUTS = O_FORCES + 4
# no external isolation decision: the kernel makes the integer one
DECIDE_IN_KERNEL = -2


@dataclass(frozen=True)
class SupervisorConfig:
    controller: str
    allocation: str
    float_fdi: bool
    wire: WireScales
    settings: IsolationSettings
    damper: DamperModel
    damper_table: dict
    fdi: fdi_fixed_point.FixedPointFdi
    design: object  # float parity design (float_fdi)
    realloc: np.ndarray
    constrained: ConstrainedIntegers
    currents: cfp.CurrentIntegers  # the corners' current arithmetic (held currents, the chassis-law current)
    loss: LossRatioIntegers
    body: body_adaptation.BodyAdaptation  # the isolation's online body mass / inertia errors
    chassis: chassis_control.ChassisDesign | None = None

    def __post_init__(self):
        object.__setattr__(self, "_current_params", self.currents.params())
        object.__setattr__(self, "_loss_params", self.loss.params())
        object.__setattr__(self, "_constrained_params", self.constrained.params())
        # the integer decision, from the settings (also when dataclasses.replace swaps them)
        object.__setattr__(self, "isolation", IsolationIntegers.from_settings(self.settings, 2 * fdi_fixed_point.QE))
        # the chassis law's float32 LSBs of its integer inputs (supervisor_kernel)
        object.__setattr__(self, "_chassis_lsb", {
            "sensors": np.asarray(self.wire.sensor_lsb, dtype=np.float32),
            "held": np.float32(self.currents.current_lsb_a / float(1 << cfp.Q_HELD)), "alpha": np.float32(1.0 / ONE_Q15),
            "current": np.float32(self.wire.current_lsb_a), "speed": np.float32(self.wire.speed_lsb_kmh * KMH_TO_MPS),
            "force": np.float32(self.wire.force_lsb_n)})
        # eq. (25) in CompForce counts per newton of F_hat, Q20
        object.__setattr__(self, "realloc_q20", np.rint(self.realloc * (1 << 20) / self.wire.force_lsb_n
                                                         ).astype(np.int64))
        iso, (low, high) = self.isolation, self.wire.force_raw_range
        consts = np.zeros(N_SUPERVISOR_CONSTS, dtype=np.int64)
        consts[:] = (CONTROLLERS.index(self.controller), ALLOCATIONS.index(self.allocation), iso.threshold_q,
                     iso.separation_q16, iso.persistence, *iso.min_ratio, *iso.max_ratio, low, high,
                     self.constrained.nominal_default_raw, *FTC_CODES)
        object.__setattr__(self, "kernel_consts", consts)
        lsb = self._chassis_lsb
        table, offsets = (self.chassis.kernel_table if self.chassis is not None
                          else (np.zeros(1, dtype=np.float32), np.zeros(1, dtype=np.int64)))
        object.__setattr__(self, "kernel_tables", (
            self._current_params, self._loss_params, self.realloc_q20, self.constrained.a_q16,
            self.constrained.col_norm2_q32, self._constrained_params, table, offsets, self.fdi.kernel_args,
            self.body.kernel_args,
            np.concatenate([lsb["sensors"], np.array([lsb[k] for k in ("held", "alpha", "current", "speed", "force")],
                                                     dtype=np.float32)])))


@dataclass(frozen=True, slots=True)
class SupervisorState:
    isolation: IsolationState = IsolationState()
    float_fdi: object = None
    loss_num: int = 0  # the isolated damper's loss-ratio sums (N^2), as its corner runs them
    loss_den: int = 0
    command_before_raw: tuple[int, int, int, int] = (0, 0, 0, 0)  # CompForce counts of the command of k-2
    tanh_before_q15: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=np.int64))  # tanh(v) at k-1
    remaining: float = 1.0  # estimated remaining share of the isolated damper (a Q15 value)
    chassis: chassis_control.ChassisState | None = None
    # the dampers' currents at the last sample, modelled from the setpoints
    # (ecu.current_fixed_point.held_currents_q16: counts Q16)
    held_q16: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=np.int64))
    command_raw: tuple[int, int, int, int] = (0, 0, 0, 0)  # CompForce counts of the command of k-1
    body_sums: np.ndarray = field(default_factory=lambda: np.zeros(6, dtype=np.int64))  # ecu.body_adaptation


@dataclass(frozen=True, slots=True)
class SupervisorOutput:
    command: SupervisorCommand
    scores: np.ndarray  # GLR score per hypothesis (noise variances) the isolation decided on (adapted)
    estimates_n: np.ndarray  # the estimates the supervisor used
    isolated_corner: str | None
    isolated_at_s: float | None


def make_supervisor_config(calibration: Calibration, codec, settings: IsolationSettings,
                           controller: str = "ftc", allocation: str = "paper",
                           float_fdi: bool = False) -> SupervisorConfig:
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; expected {', '.join(CONTROLLERS)}")
    if allocation not in ALLOCATIONS:
        raise ValueError(f"unknown allocation {allocation!r}; expected {', '.join(ALLOCATIONS)}")
    wire = WireScales.from_codec(codec)
    d = calibration.damper
    damper = DamperModel.from_calibration(calibration)
    design = fdi.make_design(calibration, wire.sensor_lsb)
    fx = fdi_fixed_point.design_fixed_point(design, wire.sensor_lsb, wire.current_lsb_a, d["a1_spm"], d["a2_pm"])
    chassis = (chassis_control.make_design(calibration)
               if allocation == "chassis" and controller == "ftc" else None)
    floor = chassis_control.ChassisGains.from_table(calibration.chassis).rho1_floor if controller == "ftc" else 0.0
    return SupervisorConfig(controller, allocation, float_fdi, wire, settings, damper, dict(d), fx, design,
                            compensation_matrix_from(calibration),
                            make_constrained_integers(calibration.vehicle, damper, wire.current_lsb_a, wire.force_lsb_n),
                            current_integers(wire, damper, floor),
                            make_loss_ratio_integers(d, wire.zdef_lsb_m, wire.zdefdot_lsb_mps, wire.current_lsb_a),
                            body_adaptation.make_body_adaptation(design, calibration, wire.sensor_lsb), chassis)


def initial_state(config: SupervisorConfig) -> SupervisorState:
    return SupervisorState(float_fdi=fdi.initial_state(config.design) if config.float_fdi else None,
                           chassis=chassis_control.initial_state(config.chassis) if config.chassis is not None else None)


def idle_command() -> SupervisorCommand:
    """No compensation (the supervisor's safe output)."""
    return SupervisorCommand(FTC_MONITORING, 0, (0, 0, 0, 0))


@numba.njit(cache=True)
def supervisor_kernel(g, tables, s, new, times, chassis, chassis_new, sensors_raw, previous_setpoints_raw,
                      vehicle_speed_raw, t_s, scores_q, estimates_n, e_q, external_isolation, out, decision_scores):
    """One cycle of the supervisor (the module docstring; ``supervisor_step``) on vectors: ``g``
    ``SupervisorConfig.kernel_consts``, ``tables`` its ``kernel_tables``; the state ``s`` (S_*) into
    ``new``, ``times`` (T_*) in place, the chassis law's state ``chassis`` into ``chassis_new``; the
    FDI's scores, estimates and whitened residual ``e_q`` of these inputs; ``external_isolation``:
    DECIDE_IN_KERNEL (the integer decision here, on the residual with the body's learnt mass and
    inertia errors taken out: ``ecu.body_adaptation``), else the corner isolated by the caller's
    (float) decision (-1: none); SUP_CMD into ``out`` (O_*), the scores the decision took into
    ``decision_scores``. The C's supervisor_ecu_step, operation for operation."""
    cp, lp, realloc_q20, a_q16, col_norm2_q32, constrained_params, table, offsets, fdi_args, body_args, lsb = tables
    new[:] = s
    out[:] = 0
    decision_scores[:] = scores_q
    out[O_FTC_STATE] = g[G_FTC_MONITORING]
    if g[G_CONTROLLER] != 2:  # ftc only
        return
    held_q16, _ = cfp.held_currents_q16(cp, s[S_HELD:S_HELD + 4], previous_setpoints_raw)
    new[S_HELD:S_HELD + 4] = held_q16
    tanh_q15 = corner_tanh_q15(cp, sensors_raw)
    was_isolated = s[S_ISOLATED] >= 0
    gate_estimates = estimates_n
    if external_isolation == DECIDE_IN_KERNEL and body_args[1][2] != 0:  # the body's errors out of the residual
        e_adapted = np.empty_like(e_q)
        body_adaptation.adapted_residual(body_args, s[S_BODY:S_BODY + 6], sensors_raw, e_q, e_adapted,
                                         new[S_BODY:S_BODY + 6])
        gate_estimates = np.empty(4, dtype=np.int64)
        fdi_fixed_point.projections(fdi_args, e_adapted, decision_scores, np.empty(4, dtype=np.int64), gate_estimates)
    scores_q = decision_scores
    if external_isolation != DECIDE_IN_KERNEL:
        new[S_ISOLATED] = external_isolation
    elif not was_isolated:  # fault_isolation.isolation_step on the integer scores, the eq. 7 gate on the best
        best = 0
        for j in range(1, 4):
            if scores_q[j] >= scores_q[best]:
                best = j
        second = np.int64(-1)
        for j in range(4):
            if j != best and (second < 0 or scores_q[j] > second):
                second = scores_q[j]
        top, second = min(scores_q[best], SCORE_SATURATION), min(second, SCORE_SATURATION)
        strong = top > g[G_THRESHOLD_Q] and (top << 16) > g[G_SEPARATION_Q16] * max(second, 0)
        if strong:
            nominal = nominal_force_int_n(lp, sensors_raw[8 + best], sensors_raw[12 + best], held_q16[best],
                                          tanh_q15[best])
            estimate = gate_estimates[best]
            if nominal > 0:
                strong = (estimate * g[G_MIN_DEN] >= g[G_MIN_NUM] * nominal
                          and estimate * g[G_MAX_DEN] <= g[G_MAX_NUM] * nominal)
            elif nominal < 0:
                strong = (estimate * g[G_MIN_DEN] <= g[G_MIN_NUM] * nominal
                          and estimate * g[G_MAX_DEN] >= g[G_MAX_NUM] * nominal)
            else:
                strong = False
        if not strong:
            new[S_CANDIDATE], new[S_RUN] = -1, 0
        else:
            if s[S_CANDIDATE] == best:
                new[S_RUN] = s[S_RUN] + 1
            else:
                new[S_RUN] = 1
                times[T_RUN_START] = t_s
            new[S_CANDIDATE] = best
            if new[S_RUN] >= g[G_PERSISTENCE]:
                new[S_ISOLATED] = best
                times[T_ISOLATED_AT] = t_s
    c = new[S_ISOLATED]
    if c >= 0:  # an isolated leak: its loss ratio (as its corner runs it, from the cycle after), the allocation
        if was_isolated:
            nominal = nominal_force_int_n(lp, sensors_raw[8 + c], sensors_raw[12 + c], held_q16[c], tanh_q15[c])
            new[S_LOSS_NUM], new[S_LOSS_DEN] = loss_ratio_step(s[S_LOSS_NUM], s[S_LOSS_DEN], estimates_n[c], nominal)
        new[S_REMAINING] = remaining_share_q15(lp, new[S_LOSS_NUM], new[S_LOSS_DEN])
        out[O_ISOLATED] = c + 1
        if g[G_ALLOCATION] == A_PAPER:  # eq. 25: R[:, c] * F_hat_c (Q20, rounded half up), saturated
            out[O_FTC_STATE] = g[G_FTC_EQ25]
            for j in range(4):
                out[O_FORCES + j] = min(max((realloc_q20[j, c] * estimates_n[c] + (1 << 19)) >> 20, g[G_FORCE_MIN]),
                                        g[G_FORCE_MAX])
        elif g[G_ALLOCATION] == A_CONSTRAINED:
            # cycle k-1 as the corners computed it (setpoint = nominal + compensation for the command of
            # k-2, the leaking corner at its remaining share of k-1), then this cycle's forces
            shadow = np.empty(4, dtype=np.int64)
            nominal_raw = np.empty(4, dtype=np.int64)
            for j in range(4):
                shadow[j] = constrained_allocation.shadow_compensation_raw(
                    cp, g[G_NOMINAL_DEFAULT], previous_setpoints_raw[j], s[S_COMMAND_BEFORE + j],
                    s[S_TANH_BEFORE + j], s[S_REMAINING] if j == c else ONE_Q15)
                nominal_raw[j] = min(max(previous_setpoints_raw[j] - shadow[j], 0), cp[4])
            out[O_FTC_STATE] = g[G_FTC_CONSTRAINED]
            out[O_FORCES:O_FORCES + 4] = constrained_allocation.constrained_forces_raw(
                a_q16, col_norm2_q32, constrained_params, cp[4], g[G_FORCE_MIN], g[G_FORCE_MAX], c, estimates_n[c],
                new[S_REMAINING], tanh_q15, nominal_raw, shadow[c])
    if g[G_ALLOCATION] == A_CHASSIS:  # the chassis law every cycle, an isolated leak as its F_hat and alpha
        inputs = chassis_law_inputs(g, lsb, cp, s, new, sensors_raw, tanh_q15, estimates_n, vehicle_speed_raw)
        law_out = np.empty(f32.N_OUTPUTS, dtype=table.dtype)
        raw = np.zeros(4, dtype=np.int64)
        f32.chassis_cycle(table, offsets, chassis, chassis_new, inputs.astype(table.dtype), law_out, raw)
        out[O_FTC_STATE] = g[G_FTC_CHASSIS]
        out[O_FORCES:O_FORCES + 4] = raw
    else:  # tanh(v) of k-1: the constrained allocation's
        new[S_TANH_BEFORE:S_TANH_BEFORE + 4] = tanh_q15
    new[S_COMMAND_BEFORE:S_COMMAND_BEFORE + 4] = s[S_COMMAND:S_COMMAND + 4]
    new[S_COMMAND:S_COMMAND + 4] = out[O_FORCES:O_FORCES + 4]


@numba.njit(cache=True)
def corner_tanh_q15(cp, sensors_raw):
    """tanh(v) of every corner at these sensors, Q15 (``cp``: ``CurrentIntegers.params()``)."""
    tanh_q15 = np.empty(4, dtype=np.int64)
    for j in range(4):
        tanh_q15[j] = lpv_fixed_point.signed_tanh_q15(cfp.v_q20(cp, sensors_raw[8 + j], sensors_raw[12 + j]))
    return tanh_q15


@numba.njit(cache=True)
def chassis_law_inputs(g, lsb, cp, s, new, sensors_raw, tanh_q15, estimates_n, vehicle_speed_raw):
    """The chassis law's input vector (``ecu.chassis_float32.INPUTS``, float32) of the cycle from
    ``s`` to ``new`` (``supervisor_kernel``'s state vectors; ``tanh_q15``: ``corner_tanh_q15`` of
    the sensors): each a float32 product count x LSB (``lsb``: the last of
    ``SupervisorConfig.kernel_tables``), as the generated C computes it."""
    inputs = np.zeros(f32.N_INPUTS, dtype=np.float32)
    for i in range(16):
        inputs[f32.I_SENSORS + i] = np.float32(sensors_raw[i]) * lsb[i]
    c = new[S_ISOLATED]
    for j in range(4):
        isolated = c == j
        inputs[f32.I_HELD + j] = np.float32(new[S_HELD + j]) * lsb[16]
        inputs[f32.I_ALPHA + j] = np.float32(new[S_REMAINING] if isolated else ONE_Q15) * lsb[17]
        inputs[f32.I_LOST + j] = np.float32(estimates_n[j] if isolated else 0)
        # the setpoint each corner makes of the command of k-1 at these sensors
        inputs[f32.I_APPLIED + j] = np.float32(cfp.chassis_setpoint_raw(cp, s[S_COMMAND + j], tanh_q15[j])) * lsb[18]
    inputs[f32.I_SPEED] = np.float32(vehicle_speed_raw) * lsb[19]
    inputs[f32.I_FORCE_LSB] = lsb[20]
    inputs[f32.I_FORCE_MIN], inputs[f32.I_FORCE_MAX] = g[G_FORCE_MIN], g[G_FORCE_MAX]
    return inputs


def state_vector(state: SupervisorState) -> tuple[np.ndarray, np.ndarray]:
    """A ``SupervisorState`` as ``supervisor_kernel``'s (state, times) vectors."""
    iso = state.isolation
    s = np.zeros(N_SUPERVISOR_STATE, dtype=np.int64)
    s[S_HELD:S_HELD + 4] = state.held_q16
    s[S_LOSS_NUM], s[S_LOSS_DEN] = state.loss_num, state.loss_den
    s[S_CANDIDATE] = -1 if iso.candidate is None else iso.candidate
    s[S_RUN] = iso.run_length
    s[S_ISOLATED] = -1 if iso.isolated is None else CORNERS.index(iso.isolated)
    s[S_COMMAND:S_COMMAND + 4] = state.command_raw
    s[S_COMMAND_BEFORE:S_COMMAND_BEFORE + 4] = state.command_before_raw
    s[S_TANH_BEFORE:S_TANH_BEFORE + 4] = state.tanh_before_q15
    s[S_REMAINING] = round(state.remaining * ONE_Q15)
    s[S_BODY:S_BODY + 6] = state.body_sums
    times = np.array([np.nan if iso.run_start_s is None else iso.run_start_s,
                      np.nan if iso.isolated_at_s is None else iso.isolated_at_s])
    return s, times


def isolation_of(new: np.ndarray, times: np.ndarray) -> IsolationState:
    """The isolation decision's state from ``supervisor_kernel``'s vectors."""
    if new[S_ISOLATED] >= 0:
        return IsolationState(int(new[S_CANDIDATE]), int(new[S_RUN]), float(times[T_RUN_START]),
                              CORNERS[int(new[S_ISOLATED])], float(times[T_ISOLATED_AT]))
    if new[S_CANDIDATE] < 0:
        return IsolationState()
    return IsolationState(int(new[S_CANDIDATE]), int(new[S_RUN]), float(times[T_RUN_START]))


def supervisor_step(config: SupervisorConfig, state: SupervisorState, sensors_raw: np.ndarray,
                    previous_setpoints_raw: np.ndarray, t_s: float,
                    fdi_out: fdi_fixed_point.FdiIntegers | None = None,
                    vehicle_speed_raw: int = 0) -> tuple[SupervisorState, SupervisorOutput]:
    """One cycle (see the module docstring; ``supervisor_kernel``); ``t_s`` only labels the
    isolation time; ``fdi_out`` as in ``ecu.corner_ecu.corner_step``; ``vehicle_speed_raw``: the
    last VEHICLE_SPEED.VehicleSpeed (the chassis law's rear road preview; 0: unknown)."""
    if config.controller != "ftc":
        return state, SupervisorOutput(idle_command(), np.zeros(4), np.zeros(4), None, None)
    wire = config.wire
    sensors_raw = np.asarray(sensors_raw, dtype=np.int64)
    previous_setpoints_raw = np.asarray(previous_setpoints_raw, dtype=np.int64)
    float_state = state.float_fdi
    external = DECIDE_IN_KERNEL
    if config.float_fdi:  # s = 0: the current of cycle k does not enter the residual
        held_a = cfp.held_currents_a(config.currents, cfp.held_currents_q16(config._current_params, state.held_q16,
                                                                            previous_setpoints_raw)[0])
        float_state, out = fdi.fdi_step(config.design, config.settings, config.damper_table, float_state,
                                        sensors_raw * wire.sensor_lsb, held_a, held_a, t_s)
        scores, estimates = out.scores, out.estimates_n
        isolated = float_state.isolation.isolated
        external = -1 if isolated is None else CORNERS.index(isolated)
        scores_q, estimates_n = np.zeros(4, dtype=np.int64), np.trunc(estimates).astype(np.int64)
        e_q = np.zeros(config.fdi.ky.shape[0], dtype=np.int64)
    else:
        if fdi_out is None:
            _, held_raw = cfp.held_currents_q16(config._current_params, state.held_q16, previous_setpoints_raw)
            fdi_out = fdi_fixed_point.fdi_step(config.fdi, sensors_raw, held_raw)
        scores_q, estimates_n, e_q = fdi_out.scores_q, fdi_out.estimates_n, fdi_out.e_q
        estimates = estimates_n.astype(float)
    s, times = state_vector(state)
    new = np.empty_like(s)
    chassis = state.chassis.vector if state.chassis is not None else np.zeros(1, dtype=np.float32)
    chassis_new = np.empty_like(chassis)
    out = np.empty(N_SUPERVISOR_OUTPUTS, dtype=np.int64)
    decision_scores = np.empty(4, dtype=np.int64)
    supervisor_kernel(config.kernel_consts, config.kernel_tables, s, new, times, chassis, chassis_new, sensors_raw,
                      previous_setpoints_raw, np.int64(vehicle_speed_raw), float(t_s), scores_q, estimates_n, e_q,
                      np.int64(external), out, decision_scores)
    if not config.float_fdi:
        scores = decision_scores / 2.0 ** (2 * fdi_fixed_point.QE)
    isolation = float_state.isolation if config.float_fdi else isolation_of(new, times)
    chassis_state = (chassis_control.ChassisState(chassis_new, state.chassis.horizon_steps, state.chassis.history_steps)
                     if state.chassis is not None else None)
    forces_raw = tuple(int(f) for f in out[O_FORCES:O_FORCES + 4])
    new_state = SupervisorState(isolation, float_state, int(new[S_LOSS_NUM]), int(new[S_LOSS_DEN]),
                                tuple(int(f) for f in new[S_COMMAND_BEFORE:S_COMMAND_BEFORE + 4]),
                                new[S_TANH_BEFORE:S_TANH_BEFORE + 4], int(new[S_REMAINING]) / ONE_Q15, chassis_state,
                                new[S_HELD:S_HELD + 4], forces_raw, new[S_BODY:S_BODY + 6].copy())
    command = SupervisorCommand(int(out[O_FTC_STATE]), int(out[O_ISOLATED]), forces_raw)
    return new_state, SupervisorOutput(command, scores, estimates, isolation.isolated, isolation.isolated_at_s)
