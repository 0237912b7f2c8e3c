"""One corner ECU's cycle as a pure step function on raw CAN integers (no bus, no clock).

Inputs of cycle k (what the corner decodes from the bus, in raw counts): the 16 sensors of
cycle k (PLANT_SENSORS_xx), the four CurrentSetpoints of cycle k-1 (ECU_xx_OUT, its own
included: the currents held over the period that ended at t_k) and the supervisor's command of
cycle k-1 (SUP_CMD), or None when that command is missing or stale.

Per cycle, for corner i:
* nominal current from the LPV/H-inf law (section IV; fixed point ``ecu.lpv_fixed_point``, or the
  float reference ``ecu.lpv_controller`` with ``float_law``), the compensation current of the
  previous cycle scheduling rho2 (eq. 28);
* plus the compensation current for the force SUP_CMD asks of this corner (eq. 29 in integers,
  ``ecu.current_fixed_point``; float reference ``ecu.current_allocation``); a leaking corner (SUP_CMD names it) scales by its own estimated
  remaining share when the constrained allocation is in use;
* its own fault estimate F_hat_i and the GLR score of its hypothesis from the integer parity FDI
  (s = 0, eq. 14-18, ``ecu.fdi_fixed_point``) on the same bus data every node has;
* with the chassis law (SUP_CMD FtcState CHASSIS_CONTROL) the command is the whole MR force of
  this damper at full authority instead: the current is F*coth(v)/fc within 0..Imax
  (``ecu.current_fixed_point.chassis_setpoint_raw``), the LPV state runs on as the fallback;
* ECU_xx_OUT: CornerMode, CurrentSetpoint, FaultEstimate and ResidualNorm =
  sqrt(score_i / detection threshold) (>= 1: the hypothesis is above the threshold).

All of it is integer arithmetic on the raw counts but the LPV law with ``float_law``: C reproduces
it bit for bit (``ecu.codegen``'s corner_ecu.c, tests/test_codegen.py).

Safe outputs: ``passive_output`` (0 A, PASSIVE_FALLBACK) when the corner's sensors are stale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dbc.codec import load_database, value_table, wire_layout
from ecu import current_fixed_point as cfp
from ecu import fdi, fdi_fixed_point, lpv_controller, lpv_fixed_point
from ecu.calibration import CORNERS, Calibration
from ecu.chassis_control import ChassisGains
from ecu.current_allocation import CompensationStatus, DamperModel
from ecu.fault_isolation import (IsolationSettings, LossRatioIntegers, loss_ratio_step, make_loss_ratio_integers,
                                 nominal_force_int_n, remaining_share_q15)
from ecu.q_format import ONE_Q15

CONTROLLERS = ("passive", "lpv", "ftc")
ZDEF, ZDEFDOT = fdi.ZDEF, fdi.ZDEFDOT
SENSOR_SIGNALS = wire_layout().sensor_signals  # of a PLANT_SENSORS_<corner> frame, the DBC's order

# CornerMode and FtcState values: the DBC's VAL_ tables
_CORNER_MODE = value_table(load_database(), "ECU_FL_OUT", "CornerMode")
_FTC_STATE = value_table(load_database(), "SUP_CMD", "FtcState")
MODE_INIT, MODE_NOMINAL, MODE_COMPENSATING, MODE_PASSIVE_FALLBACK, MODE_CHASSIS = (
    _CORNER_MODE[n] for n in ("INIT", "NOMINAL", "COMPENSATING", "PASSIVE_FALLBACK", "CHASSIS_CONTROL"))
FTC_MONITORING, FTC_ISOLATED, FTC_COMPENSATING_EQ25, FTC_COMPENSATING_CONSTRAINED, FTC_CHASSIS = (
    _FTC_STATE[n] for n in ("MONITORING", "ISOLATED", "COMPENSATING", "COMPENSATING_CONSTRAINED", "CHASSIS_CONTROL"))


@dataclass(frozen=True, slots=True)
class SupervisorCommand:
    """SUP_CMD in raw counts."""

    ftc_state: int
    isolated_corner: int  # 0 none, 1..4 = FL..RR
    compensation_force_raw: tuple[int, int, int, int]


@dataclass(frozen=True)
class WireScales:
    """Factors and raw ranges of the signals the ECUs exchange, read from the DBC once."""

    sensor_lsb: np.ndarray  # (16,) per raw count, DBC sensor order
    current_lsb_a: float
    current_raw_max: int
    estimate_lsb_n: float
    estimate_raw_range: tuple[int, int]
    residual_lsb: float
    residual_raw_range: tuple[int, int]
    force_lsb_n: float
    force_raw_range: tuple[int, int]
    speed_lsb_kmh: float  # VEHICLE_SPEED.VehicleSpeed

    @property
    def zdef_lsb_m(self) -> float:
        return float(self.sensor_lsb[8])

    @property
    def zdefdot_lsb_mps(self) -> float:
        return float(self.sensor_lsb[12])

    @classmethod
    def from_codec(cls, codec) -> "WireScales":
        lsb = np.repeat([codec.signal_scale("PLANT_SENSORS_FL", s)[0] for s in SENSOR_SIGNALS], 4)
        return cls(lsb, codec.signal_scale("ECU_FL_OUT", "CurrentSetpoint")[0],
                   codec.signal_raw_range("ECU_FL_OUT", "CurrentSetpoint")[1],
                   codec.signal_scale("ECU_FL_OUT", "FaultEstimate")[0],
                   codec.signal_raw_range("ECU_FL_OUT", "FaultEstimate"),
                   codec.signal_scale("ECU_FL_OUT", "ResidualNorm")[0],
                   codec.signal_raw_range("ECU_FL_OUT", "ResidualNorm"),
                   codec.signal_scale("SUP_CMD", "CompForceFL")[0],
                   codec.signal_raw_range("SUP_CMD", "CompForceFL"),
                   codec.signal_scale("VEHICLE_SPEED", "VehicleSpeed")[0])


def to_raw(value: float, lsb: float, raw_range: tuple[int, int]) -> int:
    """A physical value as the codec would carry it: round half to even, saturated to the range."""
    return int(min(max(round(value / lsb), raw_range[0]), raw_range[1]))


@dataclass(frozen=True)
class CornerConfig:
    corner: str
    index: int
    controller: str
    float_law: bool
    wire: WireScales
    damper: DamperModel
    damper_table: dict
    fixed_law: lpv_fixed_point.FixedPointCorner | None
    float_law_ctrl: lpv_controller.LpvCornerController | None
    fdi: fdi_fixed_point.FixedPointFdi | None
    detect_threshold_q: int
    currents: cfp.CurrentIntegers  # eq. 29, the chassis-law current, the held currents in integers
    loss: LossRatioIntegers  # the loss ratio's eq. (4) in integers
    k_estimate_q20: int  # FaultEstimate counts per newton, Q20

    def __post_init__(self):
        object.__setattr__(self, "_current_params", self.currents.params())
        object.__setattr__(self, "_loss_params", self.loss.params())

    @property
    def residual_scale(self) -> int:
        """ResidualNorm counts per unit of sqrt(score / threshold)."""
        return round(1.0 / self.wire.residual_lsb)


@dataclass(frozen=True, slots=True)
class CornerState:
    law: object  # FixedPointState or LpvState
    compensation_q8: int = 0  # eq. 29's compensation current held over the period just ended, counts Q8
    loss_num: int = 0  # running loss-ratio sums (N^2) while this corner is isolated
    loss_den: int = 0
    # the four dampers' currents at the last sample, modelled from the setpoints on the bus
    # (ecu.current_fixed_point.held_currents_q16: with the calibration's current lag, not the setpoints)
    held_q16: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=np.int64))


@dataclass(frozen=True, slots=True)
class CornerOutput:
    mode: int
    setpoint_raw: int
    fault_estimate_raw: int
    residual_norm_raw: int
    # diagnostics, not on the wire
    nominal_current_a: float = 0.0
    compensation_current_a: float = 0.0
    compensation_status: str = CompensationStatus.NONE.value
    fault_estimate_n: float = 0.0
    residual: float = 0.0  # eq. (15) residual of this corner (noise std)


def make_corner_config(corner: str, calibration: Calibration, codec, settings: IsolationSettings,
                       controller: str = "ftc", float_law: bool = False, controllers=None) -> CornerConfig:
    if corner not in CORNERS:
        raise ValueError(f"unknown corner {corner!r}; expected one of {', '.join(CORNERS)}")
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; expected {', '.join(CONTROLLERS)}")
    wire = WireScales.from_codec(codec)
    d = calibration.damper
    damper = DamperModel.from_calibration(calibration)
    fixed = float_ctrl = None
    if controller != "passive":
        controllers = controllers if controllers is not None else lpv_controller.load_controllers(calibration)
        if float_law:
            float_ctrl = controllers[corner]
        else:
            fixed = lpv_fixed_point.fixed_point_corners({corner: controllers[corner]}, codec)[corner]
    fx = None
    if controller == "ftc":
        design = fdi.make_design(calibration, wire.sensor_lsb)
        fx = fdi_fixed_point.design_fixed_point(design, wire.sensor_lsb, wire.current_lsb_a,
                                                d["a1_spm"], d["a2_pm"])
    threshold = settings.detect_threshold
    threshold_q = fdi_fixed_point.score_threshold_q(threshold) if math.isfinite(threshold) else 0
    floor = ChassisGains.from_table(calibration.chassis).rho1_floor if controller == "ftc" else 0.0
    return CornerConfig(corner, CORNERS.index(corner), controller, float_law, wire, damper, dict(d),
                        fixed, float_ctrl, fx, threshold_q, current_integers(wire, damper, floor),
                        make_loss_ratio_integers(d, wire.zdef_lsb_m, wire.zdefdot_lsb_mps, wire.current_lsb_a),
                        round((1 << 20) / wire.estimate_lsb_n))


def current_integers(wire: WireScales, damper: DamperModel, rho1_floor: float = 0.0) -> cfp.CurrentIntegers:
    """The corner's current arithmetic (``ecu.current_fixed_point``) on this bus's signal scales."""
    ints = cfp.make_current_integers(damper, wire.zdef_lsb_m, wire.zdefdot_lsb_mps, wire.current_lsb_a,
                                     wire.current_raw_max, wire.force_lsb_n, rho1_floor)
    cfp.check_ranges(ints, max(abs(x) for x in wire.force_raw_range))
    return ints


def initial_state(config: CornerConfig) -> CornerState:
    if config.fixed_law is not None:
        return CornerState(lpv_fixed_point.initial_state(config.fixed_law))
    if config.float_law_ctrl is not None:
        return CornerState(lpv_controller.initial_state(config.float_law_ctrl))
    return CornerState(None)


def passive_output() -> CornerOutput:
    """The safe output with stale sensors: 0 A (the passive damper)."""
    return CornerOutput(MODE_PASSIVE_FALLBACK, 0, 0, 0)


def residual_norm_raw(config: CornerConfig, score_q: int) -> int:
    """sqrt(score / threshold) in ResidualNorm counts, by integer square root."""
    if config.detect_threshold_q <= 0:
        return 0
    scale = config.residual_scale
    value = math.isqrt((int(score_q) * scale * scale) // config.detect_threshold_q)
    return int(min(value, config.wire.residual_raw_range[1]))


def corner_step(config: CornerConfig, state: CornerState, sensors_raw: np.ndarray,
                previous_setpoints_raw: np.ndarray, command: SupervisorCommand | None,
                fdi_out: fdi_fixed_point.FdiIntegers | None = None) -> tuple[CornerState, CornerOutput]:
    """One cycle of corner ``config.corner`` (see the module docstring), in integers on the raw
    counts (``ecu.current_fixed_point``, the loss ratio of ``ecu.fault_isolation``) but for the LPV
    law with ``float_law`` (the float reference).

    ``fdi_out``: ``fdi_fixed_point.fdi_step`` of these same inputs, if already computed (the
    in-process bench computes it once for the five nodes; an ECU computes its own)."""
    if config.controller == "passive":
        return state, CornerOutput(MODE_NOMINAL, 0, 0, 0)
    wire, i = config.wire, config.index
    p = config._current_params
    zdef_raw, rate_raw = int(sensors_raw[ZDEF.start + i]), int(sensors_raw[ZDEFDOT.start + i])
    comp_q8 = state.compensation_q8
    if config.fixed_law is not None:
        law, nominal_raw = lpv_fixed_point.step(config.fixed_law, state.law, zdef_raw, rate_raw,
                                                cfp.comp_in_mean_current_q15(p, comp_q8))
    else:
        law, nominal_a = lpv_controller.step(config.float_law_ctrl, state.law, zdef_raw * wire.zdef_lsb_m,
                                             rate_raw * wire.zdefdot_lsb_mps, comp_q8 * wire.current_lsb_a / 256.0)
        nominal_raw = to_raw(nominal_a, wire.current_lsb_a, (0, wire.current_raw_max))
    force_raw = 0
    isolated_here = False
    if command is not None:
        force_raw = int(command.compensation_force_raw[i])
        isolated_here = command.isolated_corner == i + 1
    held_q16, held_raw = cfp.held_currents_q16(p, state.held_q16, np.asarray(previous_setpoints_raw, dtype=np.int64))
    tanh_q15 = int(lpv_fixed_point.signed_tanh_q15(cfp.v_q20(p, zdef_raw, rate_raw)))
    # FDI of this corner (stateless for s = 0)
    estimate_n = 0
    residual = 0.0
    residual_raw = 0
    loss_num, loss_den = state.loss_num, state.loss_den
    if config.fdi is not None:
        out = fdi_out if fdi_out is not None else fdi_fixed_point.fdi_step(config.fdi, sensors_raw, held_raw)
        estimate_n = int(out.estimates_n[i])
        residual = float(out.residuals_q[i]) / 2.0 ** fdi_fixed_point.QE
        residual_raw = residual_norm_raw(config, out.scores_q[i])
        if isolated_here:
            nominal_force = nominal_force_int_n(config._loss_params, zdef_raw, rate_raw, held_q16[i], tanh_q15)
            loss_num, loss_den = (int(x) for x in loss_ratio_step(loss_num, loss_den, estimate_n, nominal_force))
    estimate_raw = fault_estimate_raw(config, estimate_n)
    nominal = nominal_raw * wire.current_lsb_a
    if command is not None and command.ftc_state == FTC_CHASSIS:
        # the chassis law asks for the whole MR force (full authority); the LPV keeps its state
        # running as the fallback should the command go stale
        setpoint_raw = int(cfp.chassis_setpoint_raw(p, force_raw, tanh_q15))
        output = CornerOutput(MODE_CHASSIS, setpoint_raw, estimate_raw, residual_raw, nominal,
                              setpoint_raw * wire.current_lsb_a - nominal, CompensationStatus.NONE.value,
                              float(estimate_n), residual)
        return CornerState(law, 0, loss_num, loss_den, held_q16), output
    authority_q15 = ONE_Q15
    if isolated_here and command.ftc_state == FTC_COMPENSATING_CONSTRAINED:
        authority_q15 = int(remaining_share_q15(config._loss_params, loss_num, loss_den))
    comp_q8, status = cfp.compensation_q8(p, nominal_raw, force_raw, tanh_q15, authority_q15)
    comp_q8 = int(comp_q8)
    setpoint_raw = int(cfp.total_setpoint_raw(p, nominal_raw, comp_q8))
    mode = MODE_COMPENSATING if status != cfp.STATUS_NONE else MODE_NOMINAL
    output = CornerOutput(mode, setpoint_raw, estimate_raw, residual_raw, nominal, comp_q8 * wire.current_lsb_a / 256.0,
                          cfp.status_of(status).value, float(estimate_n), residual)
    return CornerState(law, comp_q8, loss_num, loss_den, held_q16), output


def fault_estimate_raw(config: CornerConfig, estimate_n: int) -> int:
    """F_hat (whole newtons) in FaultEstimate counts: times the Q20 reciprocal of its LSB, rounded
    half up, saturated to the signal's range."""
    low, high = config.wire.estimate_raw_range
    return min(max((estimate_n * config.k_estimate_q20 + (1 << 19)) >> 20, low), high)
