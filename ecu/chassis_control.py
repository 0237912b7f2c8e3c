"""Chassis-level supervisor law: body-motion control and leak compensation over four semi-active dampers.

Beyond the paper (its eq. 25 only restores a leaking damper's lost loads): the supervisor chooses
every damper's MR force each cycle so that the whole car's motion is best controlled, the leak
included, within what each semi-active damper can deliver. Three pure pieces:

* **Estimator** (``estimate_state``), from the 16 sensors the supervisor already receives:
  - the tyre forces: their loads on the body axes (heave force, roll and pitch moments) from the
    inertial sensors (below), and only their warp mode, which loads no body axis, from each
    wheel's force balance (eq. 1d-4: F_t = k_s z_def + F_sa - m_us zdd_us, with the held current
    and, once isolated, the leak's F_hat taken off), hence the road height under each wheel;
  - body heave, roll and pitch rates by momentum: the suspension's impulse on the body over a
    period is the tyres' impulse plus the wheels' momentum change, and the tyre loads are smooth
    and, at the samples, measured (sprung and unsprung accelerometers, no damper model), so the
    trapezoid rule holds where integrating the sprung accelerometers does not (the MR force
    swings by up to +-3.6 kN inside a period when a damper at 6 A crosses its knee);
    the rate integrator leaky (first-order high-pass, ``body_rate_highpass_s``): the sensors'
    quantisation makes the integral a random walk (measured open loop on T1 with 0/6 A currents:
    roll-rate error 1e-4 rad/s mean with exact sensors, up to 7e-4 with the DBC's resolution);
    optionally anchored to the attitude filter's innovation (below, gain Ts / tau^2, tau =
    ``body_rate_anchor_s``; 0, the calibration's: off), a second-order complementary filter that
    shrinks the steady errors a rate drift leaves (first order: the rate's drift x the blend time
    constant in the attitude; anchored: 1/tau_hp / (1/tau_hp + tau_blend/tau^2) of that; measured in
    closed loop on an 18 s chirp with one LSB of accelerometer noise: roll estimate 2.6 mrad off on
    average against 1.5-2 mrad RMS of roll, while the attitude over the road plane was within 0.03;
    its closed-loop effect, measured and not adopted: README, the chassis law);
  - heave, roll and pitch by a complementary filter (time constant ``body_attitude_blend_s``):
    above 1/tau the trapezoid integral of the rates, below it the body's attitude over the road
    plane, z_s - z_r = z_def + F_t / k_t at each corner by least squares over eq. 5's arms. Nothing
    on the car measures an absolute level; the level over the road is what a semi-active damper
    changes at low frequency (its rectified force jacks a corner up or down: on T1 with the FL
    leak the earlier estimator, leaking the attitude towards level, was 1.8 mrad off on average
    against a roll of 2.6 mrad RMS);
  - unsprung positions and rates from the body corners and the measured z_def, zdot_def.
  - the **level-road schedule** of the roll channel: the road's roll rate is the body's inertial
    roll rate (the momentum integral: over a period it does not drift) less its roll rate over the
    road plane, low-passed (``road_roll_lowpass_s``: the difference's noise rises with frequency,
    the road's roll rate does not); its mean square over ``road_roll_window_s`` against
    ``road_roll_rate_scale_radps`` sets a share s (mean square up to scale^2: 1, from twice that:
    0, linear between; it starts at 0, a road with roll). With s the roll channel's blend and
    anchor move to ``level_road_attitude_blend_s`` / ``level_road_rate_anchor_s``: on a road
    without roll (the same profile left and right, as a chirp on both tracks) the roll over the
    road plane is the absolute roll, measured by the deflections without drift, where the inertial
    filter random-walks on accelerometer noise (open loop on T1 with 0/6 A currents and one LSB
    of noise: roll error 0.09 mrad RMS against 1.40). Measured in
    closed loop, low-passed at 0.02 s: road roll rate RMS 0.0007 on T1, 0.0018-0.0033 rad/s on the
    noisy chirps, 0.012-0.022 on ISO A (20-90 km/h), 0.031 on ISO B at 30 km/h (without the
    low-pass 0.003-0.008 against 0.017-0.055: ISO A at 20 km/h overlapped a scale that took the
    chirps), so the calibration's scale leaves every road with roll at s = 0, the inertial
    filter value for value. With a leak isolated the law's QP moves the same way, from the
    accommodation's towards the ``[chassis.level_road]`` weights (H and g interpolated: the
    cost (1 - s) J_accommodation + s J_level_road): strong roll feedback, affordable only where
    the roll estimate does not drift.
  - the **rough-road schedule** of the cost (``rough_road_share``): the same mean square, from
    ``rough_road_roll_rate_low_radps``^2 (share q = 0) to ``rough_road_roll_rate_high_radps``^2
    (q = 1), linear between, moves the QP, with or without a leak isolated, towards the
    ``[chassis.rough_road]`` weights (the cost (1 - q) J + q J_rough_road, J the cost the leak and
    level-road schedules chose): more roll feedback on a road whose left and right tracks differ
    enough to roll the car hard (bump sets dephased left/right: 0.10-0.18 rad/s), where the ISO
    C roads at 30-60 km/h (at most 0.103: q > 0 only for moments at 60 km/h) keep the fault-free
    compromise between roll and comfort.
  A model-based Kalman filter was tried first and dropped: at 0..6 A bang-bang currents the MR
  force inside a period is far from its sample-time value, and its roll-rate estimate correlated
  0.84-0.91 with the truth in closed loop (this estimator: 0.998, open loop on ISO C with 0/6 A).
* **Cost** (``ChassisDesign``): discrete LQR on the 7-DOF model (eq. 11-13, ``ecu.vehicle_model``)
  augmented with the road as a leaky random walk (ISO 8608 waviness 2 is white road velocity);
  stage cost on body rates, body accelerations, tyre forces (road holding) and the MR forces, on
  the scales of COST_SCALES; P from the discrete algebraic Riccati equation (cross term:
  accelerations depend on the force).
* **Law** (``chassis_step``): a constrained MPC over ``horizon_steps`` periods. The command of
  cycle k reaches the dampers at k+1 (the bus's one cycle of latency), so the supervisor first
  predicts x(k+1) with the forces it knows the corners apply over [t_k, t_k+1) (its own previous
  command, turned into currents exactly as the corners do), then minimises the stage costs over
  the horizon + x(k+1+N)' P x(k+1+N) over the four MR forces of each of its N periods, each inside
  its semi-active interval (current 0..Imax times alpha_j*fc*tanh(v_j) at the motion predicted
  for that period; the leaking damper at its estimated remaining share alpha_j, its lost passive
  force a known disturbance). Condensed into one box QP in 4N variables (``_condense``), solved
  by a fixed number of coordinate-descent sweeps from last cycle's plan shifted by a period, in a
  fixed number of passes that re-predict the intervals along the previous pass's plan: bounded
  time, no branch on convergence. Only the first period's forces are sent (receding horizon).
  While a leak is isolated (some alpha_j < 1) the QP is that of the ``[chassis.accommodation]``
  weights (``HorizonCost``; the estimator, model and horizon unchanged): the fault-accommodation
  schedule, as the paper's LPV corners change law with the fault, here on the chassis law's cost.
  With N = 1 it is the one-step law of the earlier sessions; the horizon lets the law see that a
  semi-active force it cannot reverse later costs more than the unconstrained cost-to-go P
  assumes (measured with the true state and the earlier, noise-free gains: T1 0.268 at N = 1,
  0.162 at N = 5; README, the chassis law).

* **Rear road preview** (``rear_road_preview``): the rear wheels roll over the front wheels' road
  one wheelbase / speed later (VEHICLE_SPEED on the bus; 88 periods at 30 km/h), so the road
  under the rear wheels is known that far ahead from the front road estimates the supervisor has
  made (their increments; measured on T2 open loop: the rise over 100 ms within 4 % RMS). The
  law's road model becomes r+ = lam r + e with e the known innovations: inside the horizon they
  move the predicted states, after it they enter the cost-to-go as its linear term (the LQ
  preview recursion q_i = Fc'(P E e_i + q_i+1), ``road_preview_s`` of it); without a speed, or
  with road_preview_s = 0, e = 0 and the law is the one without preview.

The command carries, per corner, the MR force of the chosen setpoint at full authority
(``F / alpha``): the corner divides by fc*tanh(v) of its own fresh measurement and clips the
current to 0..Imax (``ecu.current_allocation.chassis_current_a``), so a force whose sign the
damper cannot make this period becomes 0 A, never a negative current. With an MR current lag
in the calibration (``current_time_constant_s``) the law's model carries each damper's current
as a state (the mean force over a period mixes the current reached and the new setpoint), the
dampers' currents are modelled from the setpoints on the bus (``current_fixed_point.held_currents_q16``)
for the estimator and the FDI alike. Weights and filter
constants are calibration data (``[chassis]`` in ``ecu/calibration.toml``), chosen on a training
set that excludes T1 and T2 (``benchmarks/chassis_tuning.py``).

The design computes in double once; every cycle computes in float32 with a fixed operation order
(``ecu.chassis_float32``: the run time the generated C reproduces bit for bit, issue 16); the
functions here are its entry points on the design and state objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.linalg import solve_discrete_are

from ecu import chassis_float32 as f32
from ecu.calibration import Calibration, CalibrationError
from ecu.current_allocation import DamperModel, chassis_current_a
from ecu.vehicle_model import continuous_vehicle, discretise

N_X = 14  # vehicle states (eq. 11)
N_AUG = N_X + 4  # + road height per wheel
# state indices (eq. 11 order)
Z_SC, Z_US, ROLL, PITCH = 0, slice(1, 5), 5, 6
Z_SC_RATE, Z_US_RATE, ROLL_RATE, PITCH_RATE = 7, slice(8, 12), 12, 13
ROAD = slice(N_X, N_AUG)
BODY = [Z_SC, ROLL, PITCH]  # heave, roll, pitch
BODY_RATE = [Z_SC_RATE, ROLL_RATE, PITCH_RATE]
# sensor vector layout (the DBC's order): acc_s x4, acc_us x4, z_def x4, zdot_def x4
ACC_S, ACC_US, ZDEF, ZDEFDOT = slice(0, 4), slice(4, 8), slice(8, 12), slice(12, 16)
# normalising scales of the cost outputs (a weight of 1 costs one scale unit squared)
COST_SCALES = {"roll": 0.005, "roll_rate": 0.05, "pitch_rate": 0.05, "heave_rate": 0.05, "heave_acc": 1.0,
               "roll_acc": 1.0, "pitch_acc": 1.0, "tyre": 1000.0, "force": 1000.0}
WEIGHT_KEYS = ("roll_weight", "roll_rate_weight", "pitch_rate_weight", "heave_rate_weight", "heave_acc_weight",
               "roll_acc_weight", "pitch_acc_weight", "tyre_force_weight", "force_weight")
GAIN_KEYS = WEIGHT_KEYS + ("road_time_constant_s", "body_rate_highpass_s", "body_attitude_blend_s",
                           "body_rate_anchor_s", "rho1_floor",
                           "horizon_steps", "qp_passes", "qp_sweeps", "road_preview_s",
                           "road_roll_rate_scale_radps", "road_roll_lowpass_s", "road_roll_window_s",
                           "level_road_attitude_blend_s", "level_road_rate_anchor_s",
                           "rough_road_roll_rate_low_radps", "rough_road_roll_rate_high_radps")
# the front road estimates kept for the rear axle's preview: the rear wheels see them one
# wheelbase / speed later, so this history bounds the lowest speed with a preview
# (3.67 m wheelbase: 1.5 s holds down to 8.8 km/h)
PREVIEW_HISTORY_S = 1.5
INTEGER_KEYS = ("horizon_steps", "qp_passes", "qp_sweeps")
# the level-road schedule starts on a road with roll: the road roll rate's mean square at
# ROAD_ROLL_START x its scale^2 (share 0), which a level road takes ln(10 / 2) windows to decay
# to the first share above 0
ROAD_ROLL_START = 10.0
# the weight of each cost output (``_output_map``'s names)
OUTPUT_WEIGHT = {"roll": "roll_weight", "roll_rate": "roll_rate_weight", "pitch_rate": "pitch_rate_weight",
                 "heave_rate": "heave_rate_weight", "heave_acc": "heave_acc_weight", "roll_acc": "roll_acc_weight",
                 "pitch_acc": "pitch_acc_weight", "tyre": "tyre_force_weight", "force": "force_weight"}


@dataclass(frozen=True)
class ChassisGains:
    """The ``[chassis]`` calibration table: cost weights (dimensionless, on COST_SCALES) and filter constants."""

    roll_weight: float
    roll_rate_weight: float
    pitch_rate_weight: float
    heave_rate_weight: float
    heave_acc_weight: float
    roll_acc_weight: float
    pitch_acc_weight: float
    tyre_force_weight: float
    force_weight: float
    road_time_constant_s: float
    body_rate_highpass_s: float
    body_attitude_blend_s: float
    body_rate_anchor_s: float  # the rates' anchor to the attitude over the road plane (0: none; estimate_state)
    rho1_floor: float  # the corners size currents with |tanh(v)| >= this (current_allocation.chassis_current_a)
    horizon_steps: int  # the MPC's horizon in periods (1: one-step)
    qp_passes: int  # box QPs per cycle, each with the intervals re-predicted along the previous pass's plan
    qp_sweeps: int  # coordinate-descent sweeps per QP
    road_preview_s: float  # how far past the horizon the rear road preview enters the cost-to-go (0: no preview)
    # the level-road schedule (estimate_state): the road's roll rate, measured as the inertial roll
    # rate less the rate over the road plane (mean square over road_roll_window_s), against this
    # scale sets the share s (1 up to scale^2, 0 from 2 scale^2, linear between) of the level-road
    # roll filter and, with a leak isolated, of the [chassis.level_road] weights (0: off, s = 0)
    road_roll_rate_scale_radps: float
    road_roll_lowpass_s: float  # first-order low-pass of the road roll rate before its mean square
    road_roll_window_s: float
    level_road_attitude_blend_s: float  # the roll channel's attitude blend on a level road (s = 1)
    level_road_rate_anchor_s: float  # and its rate anchor (0: none)
    # the rough-road schedule (rough_road_share): the same mean square between low^2 (share 0) and
    # high^2 (share 1) moves the cost, with or without a leak, towards [chassis.rough_road] (high 0: off)
    rough_road_roll_rate_low_radps: float
    rough_road_roll_rate_high_radps: float
    # [chassis.accommodation]: cost weights that replace the above while a leak is isolated (the
    # fault-accommodation schedule: the paper's LPV accommodation, here on the chassis law's cost)
    accommodation: tuple[tuple[str, float], ...] = ()
    # [chassis.level_road]: cost weights that replace the accommodation's while a leak is isolated
    # on a road without roll (share s of the level-road schedule)
    level_road: tuple[tuple[str, float], ...] = ()
    # [chassis.rough_road]: cost weights that replace the fault-free ones on a road that rolls the
    # car hard (share q of the rough-road schedule), with or without a leak isolated
    rough_road: tuple[tuple[str, float], ...] = ()

    def weights(self, accommodating: bool, level_road: bool = False, rough_road: bool = False) -> dict[str, float]:
        """The cost weights by name: the fault-free ones, or with a leak isolated the accommodation's,
        on a level road (``level_road``) with [chassis.level_road]'s in their place; on a rough
        road (``rough_road``) the fault-free ones with [chassis.rough_road]'s in their place."""
        weights = {key: getattr(self, key) for key in WEIGHT_KEYS}
        if rough_road:
            return dict(weights, **dict(self.rough_road))
        if not accommodating:
            return weights
        weights.update(self.accommodation)
        return dict(weights, **dict(self.level_road)) if level_road else weights

    @classmethod
    def from_table(cls, table: dict | None) -> "ChassisGains":
        if not isinstance(table, dict):
            raise CalibrationError("calibration lacks section [chassis]")
        missing = [k for k in GAIN_KEYS if k not in table]
        if missing:
            raise CalibrationError(f"calibration [chassis] lacks {', '.join(missing)}")
        values = {}
        for key in GAIN_KEYS:
            value = table[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise CalibrationError(f"calibration [chassis] {key} must be a number >= 0, got {value!r}")
            if key in INTEGER_KEYS and value != int(value):
                raise CalibrationError(f"calibration [chassis] {key} must be a whole number, got {value!r}")
            values[key] = int(value) if key in INTEGER_KEYS else float(value)
        for key in ("road_time_constant_s", "body_rate_highpass_s", "body_attitude_blend_s", "road_roll_lowpass_s",
                    "road_roll_window_s", "level_road_attitude_blend_s"):
            if values[key] <= 0:
                raise CalibrationError(f"calibration [chassis] {key} must be > 0")
        if values["rho1_floor"] >= 1.0:
            raise CalibrationError("calibration [chassis] rho1_floor must be < 1")
        for key in INTEGER_KEYS:
            if values[key] < 1:
                raise CalibrationError(f"calibration [chassis] {key} must be >= 1")
        if 0 < values["rough_road_roll_rate_high_radps"] <= values["rough_road_roll_rate_low_radps"]:
            raise CalibrationError("calibration [chassis] rough_road_roll_rate_high_radps must be above "
                                   "rough_road_roll_rate_low_radps (or 0: no rough-road schedule)")
        tables = {name: _weight_overrides(table, name) for name in ("accommodation", "level_road", "rough_road")}
        return cls(**values, **tables)


def _weight_overrides(table: dict, name: str) -> tuple[tuple[str, float], ...]:
    """[chassis.NAME]: cost weights that replace others in a mode (checked: names and values)."""
    overrides = table.get(name, {})
    if not isinstance(overrides, dict):
        raise CalibrationError(f"calibration [chassis] {name} must be a table ([chassis.{name}])")
    unknown = sorted(set(overrides) - set(WEIGHT_KEYS))
    if unknown:
        raise CalibrationError(f"calibration [chassis.{name}] {', '.join(unknown)}: only cost weights "
                               f"({', '.join(WEIGHT_KEYS)}) can change with the mode")
    for key, value in overrides.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
            raise CalibrationError(f"calibration [chassis.{name}] {key} must be a number >= 0, got {value!r}")
    return tuple((key, float(overrides[key])) for key in WEIGHT_KEYS if key in overrides)


@dataclass(frozen=True)
class HorizonCost:
    """The horizon's condensed QP for one set of cost weights, over V = [v_0; ...; v_N-1] (v_i: the
    four MR forces / fc over [t_k+1+i, t_k+2+i)), the law's model with the current lag:
    1/2 V'HV + g'V, g = g_state [x; w](t_k+1) + g_lost D + g_road E, D the leak's lost passive
    forces over the same periods, E the rear road's innovations (ChassisDesign)."""

    H: np.ndarray  # 4N x 4N
    g_state: np.ndarray  # 4N x 22
    g_lost: np.ndarray  # 4N x 4N
    g_road: np.ndarray  # 4N x 2(N+M)


@dataclass(frozen=True)
class ChassisDesign:
    """Matrices of the estimator and the law, built once from the ECU calibration."""

    gains: ChassisGains
    damper: DamperModel
    ts_s: float
    b1_nspm: float
    b2_npm: float
    ks_npm: np.ndarray  # per corner
    kt_npm: float
    mus_kg: np.ndarray  # per corner
    corner_map: np.ndarray  # 4x3: corner sprung position per [heave, roll, pitch] (eq. 5)
    body_loads: np.ndarray  # 3x4: heave force, roll and pitch moments per N of suspension force (eq. 1a-1c)
    inertia_from_corners: np.ndarray  # 3x4: J times the least-squares body accelerations from the corners'
    attitude_from_corners: np.ndarray  # 3x4: least-squares heave, roll, pitch from the four corners' heights
    tyre_from_body_loads: np.ndarray  # 4x3: the least-norm tyre forces of given body loads, -M (M'M)^-1
    tyre_warp: np.ndarray  # 4x4: projector on the warp mode (tyre forces with no body load), I - M (M'M)^-1 M'
    momentum_inverse: np.ndarray  # 3x3: (J - body_loads diag(m_us) corner_map)^-1
    rate_leak: float  # per-period factor of the body-rate integrator
    attitude_blend: float
    rate_anchor: float  # per-period gain from the attitude filter's innovation to the rates, Ts / tau^2
    level_road_blend: float  # the roll channel's attitude_blend on a level road
    level_road_anchor: float  # and its rate_anchor
    road_roll_lowpass: float  # per-period factor of the road roll rate's low-pass
    road_roll_decay: float  # per-period factor of the road roll rate's mean square
    F: np.ndarray  # 18x18 augmented transition (road: leaky random walk)
    G: np.ndarray  # 18x4 per A of rho1*I (MR force / fc)
    Gf: np.ndarray  # 18x4 per N of lost force
    zdef_rows: np.ndarray  # 4x18: z_def per corner
    zdefdot_rows: np.ndarray  # 4x18
    cost: HorizonCost  # the fault-free weights'
    accommodation_cost: HorizonCost  # while a leak is isolated ([chassis.accommodation]; else ``cost``)
    level_road_cost: HorizonCost  # the same on a level road ([chassis.level_road]; else ``accommodation_cost``)
    rough_road_cost: HorizonCost | None  # on a rough road, with or without a leak ([chassis.rough_road]; else none)
    # predicted z_def and zdot_def at t_k+1+i, i = 0..N-1: M_state [x; w] + M_input V + M_lost D
    zdef_plan: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    zdefdot_plan: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    # the rear axle's road preview: the rear road's innovations e_i = r(i+1) - lam r(i) (RL, RR)
    # over the horizon and the preview after it, E = [e_0; ...; e_N+M-1] (HorizonCost's g_road),
    # and x(t_k+1) += road_input e_-1
    wheelbase_m: float
    preview_steps: int  # M, periods of preview after the horizon
    history_steps: int  # front road estimates kept (PREVIEW_HISTORY_S)
    road_decay: float  # lam, the road model's per-period factor
    road_input: np.ndarray  # 18x2: the state's response to a rear road innovation
    # the per-cycle arithmetic in double: the float reference of the float32 run time (ecu.chassis_float32)
    float64_reference: bool = False

    @cached_property
    def kernel_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, o): every constant of a cycle rounded once to float32 in ``ecu.chassis_float32``'s layout
        (with ``float64_reference``: in double)."""
        g, d = self.gains, self.damper
        low2, width2 = _rough_road_squares(g)
        scalars = {"a1": d.a1_spm, "a2": d.a2_pm, "fc": d.fc_npa, "imax": d.imax_a, "b1": self.b1_nspm,
                   "b2": self.b2_npm, "kt": self.kt_npm, "ts": self.ts_s, "half_ts": 0.5 * self.ts_s,
                   "rate_leak": self.rate_leak, "attitude_blend": self.attitude_blend, "rate_anchor": self.rate_anchor,
                   "level_road_blend": self.level_road_blend, "level_road_anchor": self.level_road_anchor,
                   "road_roll_lowpass": self.road_roll_lowpass, "road_roll_decay": self.road_roll_decay,
                   "road_roll_scale2": g.road_roll_rate_scale_radps ** 2, "rough_low2": low2,
                   "rough_width2": width2, "lag_decay": d.lag.decay,
                   "lag_start_share": d.lag.start_share, "wheelbase": self.wheelbase_m, "road_decay": self.road_decay}
        arrays = {name: getattr(self, name) for name in f32.ARRAYS[2:15]}
        arrays.update(ks=self.ks_npm, mus=self.mus_kg)
        rough = self.rough_road_cost if self.rough_road_cost is not None else self.cost
        for name, cost in zip(f32.COSTS, (self.cost, self.accommodation_cost, self.level_road_cost, rough)):
            arrays.update({f"H_{name}": cost.H, f"g_state_{name}": cost.g_state, f"g_lost_{name}": cost.g_lost,
                           f"g_road_{name}": cost.g_road})
        for rows, plan in (("zdef_plan", self.zdef_plan), ("zdefdot_plan", self.zdefdot_plan)):
            arrays.update({f"{rows}_{part}": m for part, m in zip(("state", "input", "lost", "road"), plan)})
        dimensions = {"horizon": g.horizon_steps, "preview": self.preview_steps, "history": self.history_steps,
                      "passes": g.qp_passes, "sweeps": g.qp_sweeps, "preview_on": int(g.road_preview_s > 0),
                      "rough_cost": int(self.rough_road_cost is not None)}
        return f32.pack_table(scalars, arrays, dimensions, np.float64 if self.float64_reference else np.float32)


@dataclass(frozen=True, slots=True)
class ChassisState:
    """The law's state between cycles: one float32 vector in ``ecu.chassis_float32``'s layout (the
    generated C's struct), read by field."""

    vector: np.ndarray  # float32 (float64 by a float64_reference design), chassis_float32.state_size(horizon, history)
    horizon_steps: int
    history_steps: int

    def _slices(self) -> dict[str, slice]:
        fields = {name: slice(at, at + size) for (name, size), at in
                  zip(f32.STATE_FIELDS, np.cumsum([0] + [size for _, size in f32.STATE_FIELDS]).tolist())}
        plan_end = f32.S_PLAN + 4 * self.horizon_steps
        return dict(fields, plan=slice(f32.S_PLAN, plan_end), front_road_m=slice(plan_end, None))

    @property
    def body_rate(self) -> np.ndarray:  # heave (m/s), roll, pitch (rad/s) at t_k-1
        return self.vector[f32.S_RATE:f32.S_RATE + 3]

    @property
    def body_attitude(self) -> np.ndarray:  # heave (m), roll, pitch (rad) at t_k-1
        return self.vector[f32.S_ATTITUDE:f32.S_ATTITUDE + 3]

    @property
    def tyre_loads(self) -> np.ndarray:  # the tyre forces' heave force, roll and pitch moments at t_k-1
        return self.vector[f32.S_LOADS:f32.S_LOADS + 3]

    @property
    def command_n(self) -> np.ndarray:  # full-authority MR force commanded last cycle (applied over [t_k, t_k+1))
        return self.vector[f32.S_COMMAND:f32.S_COMMAND + 4]

    @property
    def plan(self) -> np.ndarray:  # last cycle's V (4N), the warm start of this cycle's QP once shifted by a period
        return self.vector[f32.S_PLAN:f32.S_PLAN + 4 * self.horizon_steps]

    @property
    def front_road_m(self) -> np.ndarray:  # history_steps x 2: the estimated road under FL, FR, newest last
        return self.vector[f32.S_PLAN + 4 * self.horizon_steps:].reshape(self.history_steps, 2)

    @property
    def front_road_count(self) -> int:  # how many of those are estimates (the rest: before the first cycle)
        return int(self.vector[f32.S_FRONT_COUNT])

    def replace(self, **fields) -> "ChassisState":
        """A copy with these fields (STATE_FIELDS' names, plan, front_road_m) set, rounded to the vector's type."""
        vector, slices = self.vector.copy(), self._slices()
        for name, value in fields.items():
            if name not in slices:
                raise KeyError(f"ChassisState has no field {name!r}")
            vector[slices[name]] = np.asarray(value, dtype=vector.dtype).ravel()
        return ChassisState(vector, self.horizon_steps, self.history_steps)


@dataclass(frozen=True, slots=True)
class ChassisOutput:
    command_n: np.ndarray  # per corner: MR force at full authority for cycle k+1 (SUP_CMD)
    x_estimate: np.ndarray  # augmented state at t_k
    level_road_share: float  # s of the level-road schedule at t_k (0: a road with roll, 1: level)
    rough_road_share: float  # q of the rough-road schedule at t_k (0: the other costs, 1: [chassis.rough_road]'s)
    command_raw: tuple[int, int, int, int] | None = None  # the SUP_CMD counts, if chassis_step had the force LSB


def _output_map(cal: Calibration, model) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Cost outputs z = Cz X + Dz u (continuous-time accelerations, u in A of rho1*I)."""
    kt = cal.vehicle["kt_npm"]
    rows_c, rows_d, names = [], [], []

    def add(name, c_row, d_row):
        rows_c.append(c_row / COST_SCALES[name])
        rows_d.append(d_row / COST_SCALES[name])
        names.append(name)

    zero_d = np.zeros(4)
    for name, index in (("roll", ROLL), ("roll_rate", ROLL_RATE), ("pitch_rate", PITCH_RATE),
                        ("heave_rate", Z_SC_RATE)):
        row = np.zeros(N_AUG)
        row[index] = 1.0
        add(name, row, zero_d)
    for name, index in (("heave_acc", Z_SC_RATE), ("roll_acc", ROLL_RATE), ("pitch_acc", PITCH_RATE)):
        row = np.zeros(N_AUG)
        row[:N_X] = model.A[index]
        row[ROAD] = model.B_road[index]
        add(name, row, model.B_current[index])
    for i in range(4):
        row = np.zeros(N_AUG)
        row[1 + i], row[N_X + i] = kt, -kt  # tyre force kt*(z_us - z_r)
        add("tyre", row, zero_d)
    for i in range(4):
        d_row = np.zeros(4)
        d_row[i] = cal.damper["fc_npa"]
        add("force", np.zeros(N_AUG), d_row)
    return np.array(rows_c), np.array(rows_d), names


def make_design(calibration: Calibration) -> ChassisDesign:
    """Estimator constants and the LQR cost-to-go from the ECU calibration and its ``[chassis]`` table."""
    gains = ChassisGains.from_table(calibration.chassis)
    ts = calibration.ts_s
    v, d = calibration.vehicle, calibration.damper
    model = continuous_vehicle(calibration)
    dv = discretise(model, ts)
    lam = float(np.exp(-ts / gains.road_time_constant_s))
    F = np.zeros((N_AUG, N_AUG))
    F[:N_X, :N_X] = dv.A
    F[:N_X, ROAD] = dv.Br0 + lam * dv.Br1
    F[ROAD, ROAD] = lam * np.eye(4)
    G = np.vstack([dv.Bi, np.zeros((4, 4))])
    Gf = np.vstack([dv.Bf, np.zeros((4, 4))])
    cz, dz, names = _output_map(calibration, model)
    # the law's model also carries the MR current lag (ECU calibration): per corner the mean force
    # over a period is s*w + (1 - s)*v, w the force-equivalent current at the period's start,
    # v the setpoint's, and w+ = e*w + (1 - e)*v (ecu.current_allocation.CurrentLag; rho1 taken
    # constant over the lag); without a lag s = e = 0 and the w states drop out
    damper = DamperModel.from_calibration(calibration)
    share, decay = damper.lag.start_share, damper.lag.decay
    n = N_AUG + 4
    F_lag = np.zeros((n, n))
    F_lag[:N_AUG, :N_AUG] = F
    F_lag[:N_AUG, N_AUG:] = share * G
    F_lag[N_AUG:, N_AUG:] = decay * np.eye(4)
    G_lag = np.vstack([(1.0 - share) * G, (1.0 - decay) * np.eye(4)])
    cz, dz = np.hstack([cz, share * dz]), (1.0 - share) * dz
    D_lag = np.vstack([Gf, np.zeros((4, 4))])
    # a rear road innovation e (r+ = lam r + e, RL and RR): the road state and, through the road
    # at the period's end, the vehicle (x+ = A x + Br0 r + Br1 r+)
    road_input = np.zeros((N_AUG, 2))
    road_input[:N_X] = dv.Br1[:, 2:]
    road_input[N_X + 2:, :] = np.eye(2)
    E_lag = np.vstack([road_input, np.zeros((4, 2))])
    zdef_rows = np.hstack([dv.C[ZDEF], np.zeros((4, 4))])
    zdefdot_rows = np.hstack([dv.C[ZDEFDOT], np.zeros((4, 4))])
    no_lag = np.zeros((4, 4))
    preview_steps = int(round(gains.road_preview_s / ts))

    def horizon_cost(weights: dict[str, float]):
        """Stage cost z'Wz on the outputs (W on COST_SCALES), P from the Riccati equation, condensed."""
        wz = np.diag([weights[OUTPUT_WEIGHT[name]] for name in names])
        Q, N, R = cz.T @ wz @ cz, cz.T @ wz @ dz, dz.T @ wz @ dz + 1e-9 * np.eye(4)
        P = solve_discrete_are(F_lag, G_lag, Q + 1e-12 * np.eye(n), R, s=N)
        H, g_state, g_lost, g_road, zdef_plan, zdefdot_plan = _condense(
            F_lag, G_lag, D_lag, E_lag, Q, N, R, P, gains.horizon_steps, preview_steps,
            np.hstack([zdef_rows, no_lag]), np.hstack([zdefdot_rows, no_lag]))
        return HorizonCost(H, g_state, g_lost, g_road), zdef_plan, zdefdot_plan

    cost, zdef_plan, zdefdot_plan = horizon_cost(gains.weights(accommodating=False))
    accommodation_cost = horizon_cost(gains.weights(accommodating=True))[0] if gains.accommodation else cost
    level_road_cost = (horizon_cost(gains.weights(accommodating=True, level_road=True))[0] if gains.level_road
                       else accommodation_cost)
    rough_road_cost = horizon_cost(gains.weights(False, rough_road=True))[0] if gains.rough_road else None
    corner_map = np.column_stack([np.ones(4), [-v["tf_m"], v["tf_m"], -v["tr_m"], v["tr_m"]],
                                  [v["lf_m"], v["lf_m"], -v["lr_m"], -v["lr_m"]]])
    corner_pinv = np.linalg.pinv(corner_map)
    least_norm = corner_map @ np.linalg.inv(corner_map.T @ corner_map)
    mus = np.array([v["mus_front_kg"]] * 2 + [v["mus_rear_kg"]] * 2)
    inertia = np.diag([v["ms_kg"], v["ixx_kgm2"], v["iyy_kgm2"]])
    return ChassisDesign(
        gains, damper, ts, d["b1_nspm"], d["b2_npm"],
        np.array([v["ks_front_npm"]] * 2 + [v["ks_rear_npm"]] * 2), v["kt_npm"], mus, corner_map, -corner_map.T,
        inertia @ corner_pinv, corner_pinv, -least_norm, np.eye(4) - least_norm @ corner_map.T, np.linalg.inv(inertia + corner_map.T @ np.diag(mus) @ corner_map),
        float(np.exp(-ts / gains.body_rate_highpass_s)),
        float(np.exp(-ts / gains.body_attitude_blend_s)),
        ts / gains.body_rate_anchor_s ** 2 if gains.body_rate_anchor_s > 0 else 0.0,
        float(np.exp(-ts / gains.level_road_attitude_blend_s)),
        ts / gains.level_road_rate_anchor_s ** 2 if gains.level_road_rate_anchor_s > 0 else 0.0,
        float(np.exp(-ts / gains.road_roll_lowpass_s)), float(np.exp(-ts / gains.road_roll_window_s)), F, G, Gf,
        zdef_rows, zdefdot_rows, cost, accommodation_cost, level_road_cost, rough_road_cost, zdef_plan, zdefdot_plan,
        v["lf_m"] + v["lr_m"], preview_steps, int(round(PREVIEW_HISTORY_S / ts)), lam, road_input)


def _condense(F, G, D, E, Q, N, R, P, horizon, preview, zdef_rows, zdefdot_rows):
    """The horizon's cost as a QP in the stacked inputs (condensing).

    States s_0 = [x; w](t_k+1), s_i+1 = F s_i + G v_i + D d_i + E e_i; cost sum_i (s_i'Q s_i +
    2 s_i'N v_i + v_i'R v_i) + s_N'P s_N + 2 s_N'q_N (P the unconstrained cost-to-go beyond the
    horizon). With S = Phi s_0 + Gam V + Gam_d D + Gam_e E: Hessian 2 (Gam'Qb Gam + Gam'Nb + Nb'Gam
    + Rb), gradient 2 (Gam'Qb + Nb') (Phi s_0 + Gam_d D + Gam_e E) + 2 Gam_N' q_N.

    The road preview after the horizon (``preview`` periods of known innovations e_N..e_N+M-1)
    enters the cost-to-go as its linear term: with the LQR gain K = (R + G'PG)^-1 (G'PF + N') and
    Fc = F - GK, the cost-to-go of a known disturbance sequence is s'Ps + 2 s'q with
    q_i = Fc'(P E e_i + q_i+1) (the standard LQ preview recursion), so q_N = sum_j Fc'^(j+1) P E e_N+j.
    """
    n, m, me = F.shape[0], G.shape[1], E.shape[1]
    phi = np.zeros(((horizon + 1) * n, n))
    gam = np.zeros(((horizon + 1) * n, m * horizon))
    gam_d = np.zeros(((horizon + 1) * n, m * horizon))
    gam_e = np.zeros(((horizon + 1) * n, me * (horizon + preview)))
    phi[:n] = np.eye(n)
    for i in range(1, horizon + 1):
        rows, prev = slice(i * n, (i + 1) * n), slice((i - 1) * n, i * n)
        phi[rows] = F @ phi[prev]
        gam[rows] = F @ gam[prev]
        gam_d[rows] = F @ gam_d[prev]
        gam_e[rows] = F @ gam_e[prev]
        gam[rows, m * (i - 1):m * i] = G
        gam_d[rows, m * (i - 1):m * i] = D
        gam_e[rows, me * (i - 1):me * i] = E
    qb = np.zeros(((horizon + 1) * n, (horizon + 1) * n))
    nb = np.zeros(((horizon + 1) * n, m * horizon))
    rb = np.zeros((m * horizon, m * horizon))
    for i in range(horizon):
        qb[i * n:(i + 1) * n, i * n:(i + 1) * n] = Q
        nb[i * n:(i + 1) * n, m * i:m * (i + 1)] = N
        rb[m * i:m * (i + 1), m * i:m * (i + 1)] = R
    qb[horizon * n:, horizon * n:] = P
    cross = gam.T @ nb
    H = 2.0 * (gam.T @ qb @ gam + cross + cross.T + rb)
    to_gradient = 2.0 * (gam.T @ qb + nb.T)
    gain = np.linalg.solve(R + G.T @ P @ G, G.T @ P @ F + N.T)
    closed_t = (F - G @ gain).T
    tail = np.zeros((n, me * (horizon + preview)))  # q_N per innovation
    power = closed_t.copy()
    for j in range(preview):
        tail[:, me * (horizon + j):me * (horizon + j + 1)] = power @ P @ E
        power = closed_t @ power
    g_road = to_gradient @ gam_e + 2.0 * gam[horizon * n:].T @ tail

    def motion(rows):
        select = np.zeros((m * horizon, (horizon + 1) * n))
        for i in range(horizon):
            select[m * i:m * (i + 1), i * n:(i + 1) * n] = rows
        return select @ phi, select @ gam, select @ gam_d, select @ gam_e

    return (0.5 * (H + H.T), to_gradient @ phi, to_gradient @ gam_d, g_road,
            motion(zdef_rows), motion(zdefdot_rows))


def initial_state(design: ChassisDesign) -> ChassisState:
    horizon, history = design.gains.horizon_steps, design.history_steps
    vector = np.zeros(f32.state_size(horizon, history), dtype=design.kernel_table[0].dtype)
    vector[f32.S_ROAD_ROLL_MS] = ROAD_ROLL_START * design.gains.road_roll_rate_scale_radps ** 2
    return ChassisState(vector, horizon, history)


def rear_road_preview(design: ChassisDesign, front_road_m: np.ndarray, front_road_count: int, rear_road_m: np.ndarray,
                      speed_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """The rear road's innovations e = r(m+1) - lam r(m) ahead of t_k: (e over [t_k, t_k+1), E).

    The rear wheels roll over the front wheels' road one wheelbase / speed later (a rigid car on
    a straight road), so from t_k the rear road is known up to that delay: r_rear(k+m) =
    r_rear(k) + r_front(k+m-delay) - r_front(k-delay), the front road estimates interpolated
    between periods. Increments, not levels, are taken from the front: each wheel's road estimate
    is over the estimator's attitude, whose low frequencies follow the road plane. Past the
    delay, and without a speed or the history it needs, e = 0: the law's own road model.
    (In float32: ``ecu.chassis_float32.road_innovations``.)
    """
    t, o = design.kernel_table
    total = design.gains.horizon_steps + design.preview_steps
    innovations = np.empty(2 * (total + 1), dtype=t.dtype)
    f32.road_innovations(t, o, np.ascontiguousarray(front_road_m, dtype=t.dtype).ravel(), int(front_road_count),
                         np.asarray(rear_road_m, dtype=t.dtype), t.dtype.type(speed_mps), innovations)
    return innovations[:2], innovations[2:]


def rho1(design: ChassisDesign, zdef_m, zdefdot_mps) -> np.ndarray:
    """tanh(a1*zdot_def + a2*z_def) per corner (eq. 4b), in float32 as the law computes it."""
    t = design.kernel_table[0]
    v = t[f32.T_A1] * np.asarray(zdefdot_mps, dtype=np.float32) + t[f32.T_A2] * np.asarray(zdef_m, dtype=np.float32)
    return np.array([f32.tanh_f32(x) for x in v], dtype=np.float32)


def estimate_state(design: ChassisDesign, state: ChassisState, sensors: np.ndarray, held_currents_a: np.ndarray,
                   lost_force_n: np.ndarray, r1: np.ndarray) -> tuple[np.ndarray, ChassisState, float]:
    """Augmented state at t_k, the state with the new body rates, attitude, tyre loads, attitude
    over the road plane, the road's roll rate (low-passed) and its mean square, and the level-road
    share s (module docstring; in float32: ``ecu.chassis_float32.estimate``).

    Body rates by momentum: over [t_k-1, t_k] the suspension's impulse on the body is the tyres'
    impulse plus the wheels' momentum change (eq. 1a-1d), J dv = B (int F_t dt + m_us d zdot_us),
    zdot_us = C v - zdot_def. At a sample B F_t = J a_body - B (m_us zdd_us), all measured (the
    sprung accelerometers by least squares over eq. 5's arms, the unsprung ones): no damper model,
    so neither a calibration error nor a leak not yet isolated enters the integral. The tyre loads
    are smooth (no MR knee in them), so the trapezoid rule is accurate where integrating the body
    accelerations is not (measured on ISO C with 0/6 A currents: per-period roll-rate increment
    error 4.7e-5 rad/s against 1.5e-3 by the accelerometers' trapezoid; the MR force swings inside
    the period, and the wheels' momentum term carries that swing exactly).

    Each tyre's force: its body loads (heave force, roll and pitch moments) are measured by the
    inertial sensors above (no damper model); only the warp mode, which loads no body axis, needs
    the damper model (eq. 1d-4: F_t = k_s z_def + F_sa - m_us zdd_us), whose mean error over a
    bang-bang period (MR model, F_hat of a leak) otherwise enters the body's level over the road
    (measured on T1 with the FL leak: mean roll estimated -2.4 mrad against +3.6 mrad true).
    The complementary filter: the rates' integral above 1/tau, below it the body's attitude over
    the road plane, z_s - z_r = z_def + F_t / k_t at each corner (the mean level an MR damper's
    rectified force sets, which no inertial sensor sees); its innovation anchors the rates
    (second-order complementary filter: a drift of the momentum integral, which random-walks on
    accelerometer noise, would otherwise enter the attitude as drift x blend time constant).
    The level-road schedule: the road's roll rate is the body's (momentum, no drift over a
    period) less its rate over the road plane, low-passed first (the noise of the difference
    rises with frequency, the road's roll rate does not); its mean square against the scale sets
    how far the roll channel trusts the attitude over the road plane, which on a road without
    roll is the absolute roll (no drift; with roll it is not, and the inertial filter stays).
    """
    t, o = design.kernel_table
    vector = state.vector.astype(t.dtype)
    new = vector.copy()
    x = np.empty(N_AUG, dtype=t.dtype)
    share = f32.estimate(t, o, vector, new, np.asarray(sensors, dtype=t.dtype), np.asarray(held_currents_a, dtype=t.dtype),
                         np.asarray(lost_force_n, dtype=t.dtype), np.asarray(r1, dtype=t.dtype), x)
    return x, ChassisState(new, state.horizon_steps, state.history_steps), float(share)


def rough_road_share(gains: ChassisGains, road_roll_ms: float) -> float:
    """q of the rough-road schedule: the road roll rate's mean square (``estimate_state``) from
    low^2 (0) to high^2 (1), linear between; 0 without the schedule (high = 0); in float32
    (``ecu.chassis_float32.rough_road_share_f32``)."""
    low2, width2 = _rough_road_squares(gains)
    return float(f32.rough_road_share_f32(np.float32(road_roll_ms), np.float32(low2), np.float32(width2)))


def _rough_road_squares(gains: ChassisGains) -> tuple[float, float]:
    """(low^2, high^2 - low^2) of the rough-road schedule; the width 0 without it (high = 0)."""
    high, low = gains.rough_road_roll_rate_high_radps, gains.rough_road_roll_rate_low_radps
    return low * low, (high * high - low * low if high > 0 else 0.0)


def chassis_step(design: ChassisDesign, state: ChassisState, sensors: np.ndarray, held_currents_a: np.ndarray,
                 alpha: np.ndarray, lost_force_n: np.ndarray, speed_mps: float = 0.0,
                 applied_setpoints_a: np.ndarray | None = None,
                 force_wire: tuple[float, int, int] | None = None) -> tuple[ChassisState, ChassisOutput]:
    """One supervisor cycle k (module docstring; in float32: ``ecu.chassis_float32.chassis_cycle``).

    ``sensors``: the 16 sensors of cycle k (physical units); ``held_currents_a``: the dampers'
    currents at t_k (the setpoints of k-1, or with a current lag ``current_fixed_point.held_currents_q16``);
    ``alpha``: estimated remaining share of each damper (1 = healthy); ``lost_force_n``: F_hat of an
    isolated leak at t_k (0 elsewhere); ``speed_mps``: the vehicle speed (the rear road preview;
    0: none); ``applied_setpoints_a``: the setpoints the corners make of the previous command at
    these sensors, if known (the supervisor computes them as the corners do, in integers:
    ``ecu.supervisor_ecu.supervisor_kernel``; else the float reference
    ``current_allocation.chassis_current_a``); ``force_wire``: SUP_CMD's force LSB (N) and count
    range, with which the command is quantised (``ChassisOutput.command_raw``) and the state keeps
    the force the corners receive (else the command itself).

    The decision for [t_k+1, t_k+1+N): each damper's setpoint inside its semi-active interval (0..Imax
    times alpha*fc*tanh(v) at the predicted motion); with a lag the mean force also carries the
    current reached at t_k+1. The intervals and the leak's lost passive force along the horizon
    follow from the motion predicted with the previous pass's plan (the first pass: last cycle's
    plan shifted by a period), a fixed number of passes. With a leak isolated the cost is the
    accommodation's, on a level road towards level_road_cost's (share s); on a rough road towards
    rough_road_cost's (share q): (1 - s) J + s J_other, H and g interpolated.
    """
    t, o = design.kernel_table
    d = design.damper
    inp = np.zeros(f32.N_INPUTS, dtype=t.dtype)
    inp[f32.I_SENSORS:f32.I_SENSORS + 16] = sensors
    inp[f32.I_HELD:f32.I_HELD + 4] = held_currents_a
    inp[f32.I_ALPHA:f32.I_ALPHA + 4] = alpha
    inp[f32.I_LOST:f32.I_LOST + 4] = lost_force_n
    if applied_setpoints_a is None:
        zdef, zdefdot = sensors[ZDEF], sensors[ZDEFDOT]
        floor = design.gains.rho1_floor
        applied_setpoints_a = [chassis_current_a(d, float(state.command_n[j]), zdef[j], zdefdot[j], floor)
                               for j in range(4)]
    inp[f32.I_APPLIED:f32.I_APPLIED + 4] = applied_setpoints_a
    inp[f32.I_SPEED] = speed_mps
    if force_wire is not None:
        inp[f32.I_FORCE_LSB], inp[f32.I_FORCE_MIN], inp[f32.I_FORCE_MAX] = force_wire
    return cycle(design, state, inp)


def cycle(design: ChassisDesign, state: ChassisState, inputs: np.ndarray) -> tuple[ChassisState, ChassisOutput]:
    """``chassis_step`` on the kernel's input vector (``ecu.chassis_float32.INPUTS``, float32)."""
    t, o = design.kernel_table
    vector = state.vector.astype(t.dtype, copy=False)
    new = np.empty_like(vector)
    out = np.empty(f32.N_OUTPUTS, dtype=t.dtype)
    raw = np.zeros(4, dtype=np.int64)
    f32.chassis_cycle(t, o, vector, new, inputs.astype(t.dtype, copy=False), out, raw)
    command_raw = tuple(int(r) for r in raw) if inputs[f32.I_FORCE_LSB] > 0 else None
    return (ChassisState(new, state.horizon_steps, state.history_steps),
            ChassisOutput(out[f32.R_COMMAND:f32.R_COMMAND + 4], out[f32.R_X:f32.R_X + N_AUG],
                          float(out[f32.R_LEVEL_SHARE]), float(out[f32.R_ROUGH_SHARE]), command_raw))
