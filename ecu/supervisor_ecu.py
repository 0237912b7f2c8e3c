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
  the eq. 7 loss-ratio gate); the corners send their own F_hat too (ECU_xx_OUT), for the record;
* once a corner is isolated, the compensation forces from its F_hat: eq. (25) on the healthy
  dampers (``ecu.reallocation``), or the constrained allocation over all four
  (``ecu.constrained_allocation``);
* SUP_CMD: FtcState, IsolatedCorner, CompForceFL..RR (10 N resolution).

The constrained allocation needs each corner's nominal (LPV) current and the leaking corner's own
compensation current, which the bus does not carry: the supervisor reconstructs those of cycle
k-1 from the setpoint each corner sent and the force it had asked of it, as the corner computed
it (``ecu.constrained_allocation.shadow_compensation_raw``, in integers like the allocation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbc.codec import KMH_TO_MPS
from ecu import chassis_control, constrained_allocation
from ecu import chassis_float32 as f32
from ecu import current_fixed_point as cfp
from ecu import fdi, fdi_fixed_point, lpv_fixed_point
from ecu.calibration import CORNERS, Calibration
from ecu.constrained_allocation import ConstrainedIntegers, make_constrained_integers
from ecu.corner_ecu import (CONTROLLERS, FTC_CHASSIS, FTC_COMPENSATING_CONSTRAINED, FTC_COMPENSATING_EQ25,
                            FTC_MONITORING, ZDEF, ZDEFDOT, SupervisorCommand, WireScales, current_integers)
from ecu.current_allocation import DamperModel
from ecu.fault_isolation import (IsolationIntegers, IsolationSettings, IsolationState, LossRatioIntegers,
                                 admissible_int, isolation_step_int, loss_ratio_step, make_loss_ratio_integers,
                                 nominal_force_int_n, remaining_share_q15)
from ecu.q_format import ONE_Q15
from ecu.reallocation import compensation_matrix_from

# eq. (25) on the healthy dampers / ecu.constrained_allocation / ecu.chassis_control (body control + leak)
ALLOCATIONS = ("paper", "constrained", "chassis")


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
    chassis: chassis_control.ChassisDesign | None = None

    def __post_init__(self):
        object.__setattr__(self, "_current_params", self.currents.params())
        object.__setattr__(self, "_loss_params", self.loss.params())
        object.__setattr__(self, "_constrained_params", self.constrained.params())
        # the integer decision, from the settings (also when dataclasses.replace swaps them)
        object.__setattr__(self, "isolation", IsolationIntegers.from_settings(self.settings, 2 * fdi_fixed_point.QE))
        # the chassis law's float32 LSBs of its integer inputs (supervisor_ecu.chassis_inputs)
        object.__setattr__(self, "_chassis_lsb", {
            "sensors": np.asarray(self.wire.sensor_lsb, dtype=np.float32),
            "held": np.float32(self.currents.current_lsb_a / float(1 << cfp.Q_HELD)), "alpha": np.float32(1.0 / ONE_Q15),
            "current": np.float32(self.wire.current_lsb_a), "speed": np.float32(self.wire.speed_lsb_kmh * KMH_TO_MPS),
            "force": np.float32(self.wire.force_lsb_n)})
        # eq. (25) in CompForce counts per newton of F_hat, Q20
        object.__setattr__(self, "realloc_q20", np.rint(self.realloc * (1 << 20) / self.wire.force_lsb_n
                                                         ).astype(np.int64))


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


@dataclass(frozen=True, slots=True)
class SupervisorOutput:
    command: SupervisorCommand
    scores: np.ndarray  # GLR score per hypothesis (noise variances)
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
                            chassis)


def initial_state(config: SupervisorConfig) -> SupervisorState:
    return SupervisorState(float_fdi=fdi.initial_state(config.design) if config.float_fdi else None,
                           chassis=chassis_control.initial_state(config.chassis) if config.chassis is not None else None)


def idle_command() -> SupervisorCommand:
    """No compensation (the supervisor's safe output)."""
    return SupervisorCommand(FTC_MONITORING, 0, (0, 0, 0, 0))


def supervisor_step(config: SupervisorConfig, state: SupervisorState, sensors_raw: np.ndarray,
                    previous_setpoints_raw: np.ndarray, t_s: float,
                    fdi_out: fdi_fixed_point.FdiIntegers | None = None,
                    vehicle_speed_raw: int = 0) -> tuple[SupervisorState, SupervisorOutput]:
    """One cycle (see the module docstring); ``t_s`` only labels the isolation time; ``fdi_out``
    as in ``ecu.corner_ecu.corner_step``; ``vehicle_speed_raw``: the last VEHICLE_SPEED.VehicleSpeed
    (the chassis law's rear road preview; 0: unknown)."""
    if config.controller != "ftc":
        return state, SupervisorOutput(idle_command(), np.zeros(4), np.zeros(4), None, None)
    wire = config.wire
    sensors_raw = np.asarray(sensors_raw, dtype=np.int64)
    previous_setpoints_raw = np.asarray(previous_setpoints_raw, dtype=np.int64)
    held_q16, held_raw = cfp.held_currents_q16(config._current_params, state.held_q16, previous_setpoints_raw)
    held_a = cfp.held_currents_a(config.currents, held_q16)
    float_state = state.float_fdi
    if config.float_fdi:  # s = 0: the current of cycle k does not enter the residual
        float_state, out = fdi.fdi_step(config.design, config.settings, config.damper_table, float_state,
                                        sensors_raw * wire.sensor_lsb, held_a, held_a, t_s)
        scores, estimates, isolation = out.scores, out.estimates_n, float_state.isolation
    else:
        out = fdi_out if fdi_out is not None else fdi_fixed_point.fdi_step(config.fdi, sensors_raw, held_raw)
        scores = out.scores_q / 2.0 ** (2 * fdi_fixed_point.QE)
        estimates = out.estimates_n.astype(float)
        admissible = None  # the gate only matters for a score above the threshold
        if state.isolation.isolated is None and int(out.scores_q.max()) > config.isolation.threshold_q:
            admissible = admissible_int(config.isolation, out.estimates_n, nominal_forces_int_n(config, sensors_raw,
                                                                                                held_q16))
        isolation = isolation_step_int(config.isolation, state.isolation, out.scores_q, t_s, admissible)
    if config.chassis is not None:
        return _chassis_cycle(config, state, isolation, float_state, sensors_raw, held_q16, scores, estimates,
                              vehicle_speed_raw)
    # tanh(v) of every corner: the constrained allocation's, this cycle and (kept) the next
    tanh_q15 = state.tanh_before_q15
    if config.allocation == "constrained":
        p = config._current_params
        tanh_q15 = np.array([lpv_fixed_point.signed_tanh_q15(cfp.v_q20(p, int(sensors_raw[ZDEF.start + j]),
                                                                        int(sensors_raw[ZDEFDOT.start + j])))
                             for j in range(4)], dtype=np.int64)
    if isolation.isolated is None:  # monitoring: no command to compute
        return (SupervisorState(isolation, float_state, state.loss_num, state.loss_den, state.command_raw, tanh_q15,
                                state.remaining, held_q16=held_q16),
                SupervisorOutput(idle_command(), scores, estimates, None, None))
    c = CORNERS.index(isolation.isolated)
    # an isolated leak: its loss ratio, then the compensation of the allocation
    loss_num, loss_den, remaining = _loss_ratio_update(config, state, c, estimates[c], sensors_raw, held_q16)
    if config.allocation == "paper":
        ftc_state = FTC_COMPENSATING_EQ25
        forces_raw = eq25_forces_raw(config, c, int(estimates[c]))
    else:
        ftc_state = FTC_COMPENSATING_CONSTRAINED
        forces_raw = constrained_forces_raw(config, state, c, int(estimates[c]), remaining, tanh_q15,
                                            previous_setpoints_raw)
    command = SupervisorCommand(ftc_state, c + 1, forces_raw)
    new_state = SupervisorState(isolation, float_state, loss_num, loss_den, state.command_raw, tanh_q15, remaining,
                                held_q16=held_q16, command_raw=forces_raw)
    return new_state, SupervisorOutput(command, scores, estimates, isolation.isolated, isolation.isolated_at_s)


def constrained_forces_raw(config: SupervisorConfig, state: SupervisorState, c: int, estimate_n: int,
                           remaining: float, tanh_q15: np.ndarray, previous_setpoints_raw: np.ndarray
                           ) -> tuple[int, int, int, int]:
    """The constrained allocation (``ecu.constrained_allocation``, in integers) for the leak at corner
    ``c``: cycle k-1 as the corners computed it (setpoint = nominal + compensation for the command
    of k-2, the leaking corner at its remaining share of k-1), then this cycle's forces."""
    p, k = config._current_params, config.constrained
    authority = [ONE_Q15] * 4
    authority[c] = int(state.remaining * ONE_Q15)
    shadow = np.array([constrained_allocation.shadow_compensation_raw(
        p, k.nominal_default_raw, int(previous_setpoints_raw[j]), int(state.command_before_raw[j]),
        int(state.tanh_before_q15[j]), authority[j]) for j in range(4)], dtype=np.int64)
    imax_raw = config.currents.current_raw_max
    nominal = np.clip(previous_setpoints_raw - shadow, 0, imax_raw)
    low, high = config.wire.force_raw_range
    forces = constrained_allocation.constrained_forces_raw(
        k.a_q16, k.col_norm2_q32, config._constrained_params, imax_raw, low, high, c, estimate_n,
        int(remaining * ONE_Q15), tanh_q15, nominal, int(shadow[c]))
    return tuple(int(f) for f in forces)


def nominal_forces_int_n(config: SupervisorConfig, sensors_raw: np.ndarray, held_q16: np.ndarray) -> np.ndarray:
    """Eq. (4) with the calibration at every corner, in whole newtons (the gate's, in integers)."""
    p = config._current_params
    out = np.zeros(4, dtype=np.int64)
    for j in range(4):
        zdef_raw, rate_raw = int(sensors_raw[ZDEF.start + j]), int(sensors_raw[ZDEFDOT.start + j])
        tanh_q15 = lpv_fixed_point.signed_tanh_q15(cfp.v_q20(p, zdef_raw, rate_raw))
        out[j] = nominal_force_int_n(config._loss_params, zdef_raw, rate_raw, held_q16[j], tanh_q15)
    return out


def eq25_forces_raw(config: SupervisorConfig, corner_index: int, estimate_n: int) -> tuple[int, int, int, int]:
    """Eq. (25) in CompForce counts: R[:, i] * F_hat_i (Q20 coefficients, rounded half up), saturated."""
    low, high = config.wire.force_raw_range
    return tuple(min(max((int(r) * estimate_n + (1 << 19)) >> 20, low), high)
                 for r in config.realloc_q20[:, corner_index])


def _loss_ratio_update(config: SupervisorConfig, state: SupervisorState, c: int, estimate_n: float,
                       sensors_raw: np.ndarray, held_q16: np.ndarray) -> tuple[int, int, float]:
    """The isolated damper's loss ratio as its corner runs it (``fault_isolation.loss_ratio_step``,
    in integers, from the cycle after the isolation, when SUP_CMD names it): (num, den, remaining
    share alpha)."""
    loss_num, loss_den = state.loss_num, state.loss_den
    if state.isolation.isolated is not None:  # isolated before this cycle: the corner knows it now
        zdef_raw, rate_raw = int(sensors_raw[ZDEF.start + c]), int(sensors_raw[ZDEFDOT.start + c])
        tanh_q15 = lpv_fixed_point.signed_tanh_q15(cfp.v_q20(config._current_params, zdef_raw, rate_raw))
        nominal_force = nominal_force_int_n(config._loss_params, zdef_raw, rate_raw, held_q16[c], tanh_q15)
        loss_num, loss_den = (int(x) for x in loss_ratio_step(loss_num, loss_den, int(estimate_n), nominal_force))
    share = remaining_share_q15(config._loss_params, loss_num, loss_den) / float(1 << 15)
    return loss_num, loss_den, share


def chassis_inputs(config: SupervisorConfig, sensors_raw, held_q16, alpha_q15, lost_n, applied_raw,
                   speed_raw: int) -> np.ndarray:
    """The chassis law's input vector (``ecu.chassis_float32.INPUTS``) from the integers of a cycle,
    each a float32 product count x LSB (as the generated C computes it)."""
    wire, lsb = config.wire, config._chassis_lsb
    inp = np.zeros(f32.N_INPUTS, dtype=np.float32)
    inp[f32.I_SENSORS:f32.I_SENSORS + 16] = np.asarray(sensors_raw).astype(np.float32) * lsb["sensors"]
    inp[f32.I_HELD:f32.I_HELD + 4] = np.asarray(held_q16).astype(np.float32) * lsb["held"]
    inp[f32.I_ALPHA:f32.I_ALPHA + 4] = np.asarray(alpha_q15).astype(np.float32) * lsb["alpha"]
    inp[f32.I_LOST:f32.I_LOST + 4] = np.asarray(lost_n).astype(np.float32)
    inp[f32.I_APPLIED:f32.I_APPLIED + 4] = np.asarray(applied_raw).astype(np.float32) * lsb["current"]
    inp[f32.I_SPEED] = np.float32(speed_raw) * lsb["speed"]
    inp[f32.I_FORCE_LSB] = lsb["force"]
    inp[f32.I_FORCE_MIN], inp[f32.I_FORCE_MAX] = wire.force_raw_range
    return inp


def corner_chassis_setpoints_raw(config: SupervisorConfig, command_raw, sensors_raw: np.ndarray) -> list[int]:
    """The CurrentSetpoint counts the corners set for a chassis-law command at these sensors
    (``ecu.current_fixed_point.chassis_setpoint_raw``, as each corner computes it)."""
    p = config._current_params
    return [int(cfp.chassis_setpoint_raw(p, int(command_raw[j]), lpv_fixed_point.signed_tanh_q15(
        cfp.v_q20(p, int(sensors_raw[ZDEF.start + j]), int(sensors_raw[ZDEFDOT.start + j]))))) for j in range(4)]


def _chassis_cycle(config: SupervisorConfig, state: SupervisorState, isolation, float_state, sensors_raw, held_q16,
                   scores, estimates, speed_raw) -> tuple[SupervisorState, SupervisorOutput]:
    """The chassis law (``ecu.chassis_control``) every cycle; an isolated leak enters as its F_hat and alpha."""
    alpha_q15, lost = [ONE_Q15] * 4, [0] * 4
    loss_num, loss_den, remaining = state.loss_num, state.loss_den, state.remaining
    isolated_code = 0
    if isolation.isolated is not None:
        c = CORNERS.index(isolation.isolated)
        loss_num, loss_den, remaining = _loss_ratio_update(config, state, c, estimates[c], sensors_raw, held_q16)
        alpha_q15[c], lost[c] = int(remaining * ONE_Q15), int(estimates[c])
        isolated_code = c + 1
    applied = corner_chassis_setpoints_raw(config, state.command_raw, sensors_raw)
    inputs = chassis_inputs(config, sensors_raw, held_q16, alpha_q15, lost, applied, speed_raw)
    chassis_state, out = chassis_control.cycle(config.chassis, state.chassis, inputs)
    forces_raw = out.command_raw
    new_state = SupervisorState(isolation, float_state, loss_num, loss_den, state.command_raw,
                                state.tanh_before_q15, remaining, chassis_state, held_q16, forces_raw)
    return new_state, SupervisorOutput(SupervisorCommand(FTC_CHASSIS, isolated_code, forces_raw), scores, estimates,
                                       isolation.isolated, isolation.isolated_at_s)
