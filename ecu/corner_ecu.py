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

The cycle is one numba kernel, ``corner_kernel``, on int64 vectors (state C_*, command M_*,
outputs R_*); ``corner_step`` (the ECU process's call) packs its dataclass state into them, the
in-process compiled loop (``hil.scenario``) keeps the vectors. ``NUMBA_DISABLE_JIT=1`` runs the
same code as plain Python.

Safe outputs: ``passive_output`` (0 A, PASSIVE_FALLBACK) when the corner's sensors are stale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from dbc.codec import load_database, value_table, wire_layout
from ecu import current_fixed_point as cfp
from ecu import fdi, fdi_fixed_point, lpv_controller, lpv_fixed_point
from ecu.calibration import CORNERS, Calibration
from ecu.chassis_control import ChassisGains
from ecu.current_allocation import CompensationStatus, DamperModel
from ecu.fault_isolation import (IsolationSettings, LossRatioIntegers, loss_ratio_step, make_loss_ratio_integers,
                                 nominal_force_int_n, remaining_share_q15)
from ecu.q_format import ONE_Q15, TANH_Q15, TANH_RATIO_Q15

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
FTC_NO_COMMAND = _FTC_STATE["NO_COMMAND"]  # on the bus only: the shells' "no command for this cycle"


# corner_kernel's vectors. Constants (CornerConfig.kernel_consts): the corner's index, controller
# (CONTROLLERS index), the ResidualNorm and FaultEstimate arithmetic, the DBC's mode and state codes
(K_INDEX, K_CONTROLLER, K_THRESHOLD_Q, K_RESIDUAL_SCALE, K_RESIDUAL_MAX, K_ESTIMATE_MIN, K_ESTIMATE_MAX,
 K_ESTIMATE_Q20, K_MODE_NOMINAL, K_MODE_COMPENSATING, K_MODE_CHASSIS, K_FTC_CHASSIS, K_FTC_CONSTRAINED,
 N_CORNER_CONSTS) = range(14)
KERNEL_CODES = (MODE_NOMINAL, MODE_COMPENSATING, MODE_CHASSIS, FTC_CHASSIS, FTC_COMPENSATING_CONSTRAINED)  # K_MODE_..
# state: the LPV law's filter state w (Q20), eq. 29's compensation (counts Q8), the loss-ratio sums,
# the four held currents (counts Q16), the LPV law's states x
C_W, C_COMP_Q8, C_LOSS_NUM, C_LOSS_DEN, C_HELD = range(5)
C_X = C_HELD + 4
# SUP_CMD as the corner sees it: valid (0: missing or stale), FtcState, IsolatedCorner, CompForceFL..RR
M_VALID, M_FTC_STATE, M_ISOLATED, M_FORCES = range(4)
N_COMMAND = M_FORCES + 4
# outputs: ECU_xx_OUT's four signals, then diagnostics (status code, nominal counts, eq. 29's
# compensation counts Q8, F_hat in newtons, the eq. 15 residual Q(QE))
R_MODE, R_SETPOINT, R_ESTIMATE, R_RESIDUAL, R_STATUS, R_NOMINAL, R_COMP_Q8, R_ESTIMATE_N, R_RESIDUAL_Q, \
    N_CORNER_OUTPUTS = range(10)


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
        low, high = self.wire.estimate_raw_range
        consts = np.zeros(N_CORNER_CONSTS, dtype=np.int64)
        consts[:] = (self.index, CONTROLLERS.index(self.controller), self.detect_threshold_q, self.residual_scale,
                     self.wire.residual_raw_range[1], low, high, self.k_estimate_q20, *KERNEL_CODES)
        object.__setattr__(self, "kernel_consts", consts)
        law = self.fixed_law
        object.__setattr__(self, "kernel_law", (law.stacked, law.A.shape[1], law.kernel_params()) if law is not None
                           else (np.zeros((4, 1), dtype=np.int64), 0, np.zeros(16, dtype=np.int64)))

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


@numba.njit(cache=True)
def isqrt_int64(n):
    """floor(sqrt(n)) for 0 <= n < 2^63 (math.isqrt), bit by bit as the C's isqrt64."""
    x, r, bit = np.int64(n), np.int64(0), np.int64(1) << 62
    while bit > x:
        bit >>= 2
    while bit != 0:
        if x >= r + bit:
            x -= r + bit
            r = (r >> 1) + bit
        else:
            r >>= 1
        bit >>= 2
    return r


@numba.njit(cache=True)
def residual_norm_raw(k, score_q):
    """sqrt(score / threshold) in ResidualNorm counts, by integer square root (``k``: the corner's
    kernel constants)."""
    if k[K_THRESHOLD_Q] <= 0:
        return np.int64(0)
    scale = k[K_RESIDUAL_SCALE]
    return min(isqrt_int64((score_q * scale * scale) // k[K_THRESHOLD_Q]), k[K_RESIDUAL_MAX])


@numba.njit(cache=True)
def corner_kernel(law, k, cp, lp, s, new, sensors_raw, previous_setpoints_raw, command, fdi_scores_q,
                  fdi_residuals_q, fdi_estimates_n, nominal_given_raw, out):
    """One cycle of a corner (the module docstring; ``corner_step``) on int64 vectors: ``s`` the
    state (C_*), into ``new``; ``command`` SUP_CMD (M_*); the FDI's scores, residuals and estimates
    of these inputs (``fdi_fixed_point.fdi_kernel``; unused but with the ftc controller); ``out``
    (R_*). ``law``: ``CornerConfig.kernel_law`` (the integer LPV law, ``lpv_fixed_point``), or with
    ``nominal_given_raw`` >= 0 the nominal current of the float law, computed by the caller."""
    new[:] = s
    out[:] = 0
    if k[K_CONTROLLER] == 0:  # passive
        out[R_MODE] = k[K_MODE_NOMINAL]
        return
    i = k[K_INDEX]
    zdef_raw, rate_raw = np.int64(sensors_raw[8 + i]), np.int64(sensors_raw[12 + i])
    stacked, n, params = law
    nominal_raw = nominal_given_raw
    if nominal_raw < 0:
        x_new, w_new, nominal_raw = lpv_fixed_point.step_kernel(
            stacked, n, params, TANH_Q15, TANH_RATIO_Q15, s[C_X:C_X + n], s[C_W], zdef_raw, rate_raw,
            cfp.comp_in_mean_current_q15(cp, s[C_COMP_Q8]))
        new[C_X:C_X + n] = x_new
        new[C_W] = w_new
    force_raw = np.int64(0)
    isolated_here = False
    if command[M_VALID] != 0:
        force_raw = command[M_FORCES + i]
        isolated_here = command[M_ISOLATED] == i + 1
    held_q16, _ = cfp.held_currents_q16(cp, s[C_HELD:C_HELD + 4], previous_setpoints_raw)
    new[C_HELD:C_HELD + 4] = held_q16
    tanh_q15 = lpv_fixed_point.signed_tanh_q15(cfp.v_q20(cp, zdef_raw, rate_raw))
    estimate_n = np.int64(0)
    if k[K_CONTROLLER] == 2:  # ftc: this corner's FDI (stateless for s = 0)
        estimate_n = fdi_estimates_n[i]
        out[R_RESIDUAL_Q] = fdi_residuals_q[i]
        out[R_RESIDUAL] = residual_norm_raw(k, fdi_scores_q[i])
        if isolated_here:
            nominal_force = nominal_force_int_n(lp, zdef_raw, rate_raw, held_q16[i], tanh_q15)
            new[C_LOSS_NUM], new[C_LOSS_DEN] = loss_ratio_step(s[C_LOSS_NUM], s[C_LOSS_DEN], estimate_n, nominal_force)
    out[R_ESTIMATE_N] = estimate_n
    out[R_ESTIMATE] = min(max((estimate_n * k[K_ESTIMATE_Q20] + (1 << 19)) >> 20, k[K_ESTIMATE_MIN]),
                          k[K_ESTIMATE_MAX])
    out[R_NOMINAL] = nominal_raw
    if command[M_VALID] != 0 and command[M_FTC_STATE] == k[K_FTC_CHASSIS]:
        # the chassis law asks for the whole MR force (full authority); the LPV keeps its state
        # running as the fallback should the command go stale
        out[R_MODE] = k[K_MODE_CHASSIS]
        out[R_SETPOINT] = cfp.chassis_setpoint_raw(cp, force_raw, tanh_q15)
        new[C_COMP_Q8] = 0
        return
    authority_q15 = np.int64(ONE_Q15)
    if isolated_here and command[M_FTC_STATE] == k[K_FTC_CONSTRAINED]:
        authority_q15 = remaining_share_q15(lp, new[C_LOSS_NUM], new[C_LOSS_DEN])
    comp_q8, status = cfp.compensation_q8(cp, nominal_raw, force_raw, tanh_q15, authority_q15)
    out[R_SETPOINT] = cfp.total_setpoint_raw(cp, nominal_raw, comp_q8)
    out[R_MODE] = k[K_MODE_COMPENSATING] if status != cfp.STATUS_NONE else k[K_MODE_NOMINAL]
    out[R_STATUS] = status
    out[R_COMP_Q8] = comp_q8
    new[C_COMP_Q8] = comp_q8


def command_vector(command: SupervisorCommand | None) -> np.ndarray:
    """SUP_CMD as ``corner_kernel``'s command vector (M_*)."""
    vector = np.zeros(N_COMMAND, dtype=np.int64)
    if command is not None:
        vector[M_VALID], vector[M_FTC_STATE], vector[M_ISOLATED] = 1, command.ftc_state, command.isolated_corner
        vector[M_FORCES:M_FORCES + 4] = command.compensation_force_raw
    return vector


def state_vector(config: CornerConfig, state: CornerState) -> np.ndarray:
    """A ``CornerState`` as ``corner_kernel``'s state vector (C_*)."""
    n = config.kernel_law[1]
    vector = np.zeros(C_X + n, dtype=np.int64)
    vector[C_COMP_Q8], vector[C_LOSS_NUM], vector[C_LOSS_DEN] = state.compensation_q8, state.loss_num, state.loss_den
    vector[C_HELD:C_HELD + 4] = state.held_q16
    if config.fixed_law is not None:
        vector[C_W] = state.law.w_q20
        vector[C_X:] = state.law.x
    return vector


_NO_FDI = np.zeros(4, dtype=np.int64)


def corner_step(config: CornerConfig, state: CornerState, sensors_raw: np.ndarray,
                previous_setpoints_raw: np.ndarray, command: SupervisorCommand | None,
                fdi_out: fdi_fixed_point.FdiIntegers | None = None) -> tuple[CornerState, CornerOutput]:
    """One cycle of corner ``config.corner`` (see the module docstring), in integers on the raw
    counts (``corner_kernel``: ``ecu.current_fixed_point``, the loss ratio of ``ecu.fault_isolation``)
    but for the LPV law with ``float_law`` (the float reference).

    ``fdi_out``: ``fdi_fixed_point.fdi_step`` of these same inputs, if already computed (the
    in-process bench computes it once for the five nodes; an ECU computes its own)."""
    if config.controller == "passive":
        return state, CornerOutput(MODE_NOMINAL, 0, 0, 0)
    wire, i = config.wire, config.index
    sensors_raw = np.asarray(sensors_raw, dtype=np.int64)
    previous_setpoints_raw = np.asarray(previous_setpoints_raw, dtype=np.int64)
    nominal_given, law = -1, None
    if config.fixed_law is None:  # the float reference law, its state kept here
        comp_a = state.compensation_q8 * wire.current_lsb_a / 256.0
        law, nominal_a = lpv_controller.step(config.float_law_ctrl, state.law, sensors_raw[ZDEF.start + i] *
                                             wire.zdef_lsb_m, sensors_raw[ZDEFDOT.start + i] * wire.zdefdot_lsb_mps,
                                             comp_a)
        nominal_given = to_raw(nominal_a, wire.current_lsb_a, (0, wire.current_raw_max))
    if config.fdi is not None and fdi_out is None:
        _, held_raw = cfp.held_currents_q16(config._current_params, state.held_q16, previous_setpoints_raw)
        fdi_out = fdi_fixed_point.fdi_step(config.fdi, sensors_raw, held_raw)
    s = state_vector(config, state)
    new = np.empty_like(s)
    out = np.empty(N_CORNER_OUTPUTS, dtype=np.int64)
    scores, residuals, estimates = ((fdi_out.scores_q, fdi_out.residuals_q, fdi_out.estimates_n)
                                    if fdi_out is not None else (_NO_FDI, _NO_FDI, _NO_FDI))
    corner_kernel(config.kernel_law, config.kernel_consts, config._current_params, config._loss_params, s, new,
                  sensors_raw, previous_setpoints_raw, command_vector(command), scores, residuals, estimates,
                  np.int64(nominal_given), out)
    if config.fixed_law is not None:
        law = lpv_fixed_point.FixedPointState(x=new[C_X:], w_q20=int(new[C_W]))
    mode, setpoint_raw, nominal_raw = int(out[R_MODE]), int(out[R_SETPOINT]), int(out[R_NOMINAL])
    nominal = nominal_raw * wire.current_lsb_a
    compensation_a = (setpoint_raw * wire.current_lsb_a - nominal if mode == MODE_CHASSIS
                      else int(out[R_COMP_Q8]) * wire.current_lsb_a / 256.0)
    output = CornerOutput(mode, setpoint_raw, int(out[R_ESTIMATE]), int(out[R_RESIDUAL]), nominal, compensation_a,
                          cfp.status_of(int(out[R_STATUS])).value, float(out[R_ESTIMATE_N]),
                          float(out[R_RESIDUAL_Q]) / 2.0 ** fdi_fixed_point.QE)
    return (CornerState(law, int(new[C_COMP_Q8]), int(new[C_LOSS_NUM]), int(new[C_LOSS_DEN]), new[C_HELD:C_HELD + 4]),
            output)
