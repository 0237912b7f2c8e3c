"""Damper current of a corner: nominal LPV current plus the compensation current (eq. 29).

The compensation force F_c (N, positive in the damper-force sign convention: F_sa > 0 when it
pulls the body down, as in extension) is turned into a current by the inverse of eq. (4b),

    I(F_c) = F_c * coth(v) / fc,     v = a1*zdot_def + a2*z_def,

and limited so that the damper stays semi-active: a negative I(F_c) asks for a force against
the damper's MR force, which can only be had by lowering the current below the nominal one, at
most down to 0 A (the total MR force then stays dissipative); whatever a request needs beyond
that is non-dissipative and not delivered (reported NOT_DISSIPATIVE). Upwards the compensation
current saturates at Ic_max = 2*Ic0 + In0 with In0 + Ic0 = Imax/2, and at Imax for the total.
The delivered compensation force is what the change of current produces, never the request.
(Eq. 29 as printed adds no current for I(F_c) < 0; measured on T1 with the true lost force and a
constant 2 A nominal current, that leaves roll at 0.77 of passive where lowering the current
reaches 0.42, the figure of the independent check in the paper notes.)
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class CompensationStatus(enum.Enum):
    NONE = "none"  # no compensation requested
    DELIVERED = "delivered"
    SATURATED = "saturated"  # limited by Ic_max or by Imax
    NOT_DISSIPATIVE = "not_dissipative"  # would need a negative total current: limited at 0 A


@dataclass(frozen=True)
class CurrentLag:
    """First-order lag of an MR damper's current behind its setpoint (coil and driver), per ECU period.

    Over a period with setpoint S, starting from the actual current I0:
    I(t) = S + (I0 - S) exp(-t/tau); at the period's end S + (I0 - S) * decay, decay = exp(-Ts/tau);
    its mean over the period S + (I0 - S) * start_share, start_share = (tau/Ts)(1 - decay).
    tau = 0: no lag (decay = start_share = 0), the current is the setpoint.
    """

    decay: float = 0.0
    start_share: float = 0.0

    @classmethod
    def from_time_constant(cls, tau_s: float, ts_s: float) -> "CurrentLag":
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise ValueError(f"current time constant must be >= 0 s, got {tau_s}")
        if tau_s == 0.0:
            return cls()
        decay = math.exp(-ts_s / tau_s)
        return cls(decay, tau_s / ts_s * (1.0 - decay))

    def next_current(self, actual_a, setpoint_a):
        """The current at the end of a period held at ``setpoint_a`` (scalars or arrays)."""
        return setpoint_a + (actual_a - setpoint_a) * self.decay

    def mean_current(self, actual_a, setpoint_a):
        return setpoint_a + (actual_a - setpoint_a) * self.start_share



@dataclass(frozen=True)
class DamperModel:
    fc_npa: float
    a1_spm: float
    a2_pm: float
    imax_a: float
    nominal_mean_current_a: float  # In0
    lag: CurrentLag = CurrentLag()  # the current's lag behind its setpoint (none by default)

    @classmethod
    def from_calibration(cls, calibration) -> "DamperModel":
        """The MR damper of an ECU calibration (eq. 4b) with its mean nominal current In0 and current lag."""
        d = calibration.damper
        lag = CurrentLag.from_time_constant(float(d.get("current_time_constant_s", 0.0)), calibration.ts_s)
        return cls(d["fc_npa"], d["a1_spm"], d["a2_pm"], d["imax_a"], calibration.control["nominal_mean_current_a"],
                   lag)

    @property
    def compensation_max_a(self) -> float:
        """Ic_max = 2*Ic0 + In0 with Ic0 = Imax/2 - In0 (eq. 29)."""
        ic0 = self.imax_a / 2.0 - self.nominal_mean_current_a
        return 2.0 * ic0 + self.nominal_mean_current_a


@dataclass(frozen=True, slots=True)
class CurrentCommand:
    total_current_a: float
    compensation_current_a: float
    requested_current_a: float  # I(F_c) before limits (inf where tanh(v) = 0)
    delivered_force_n: float  # compensation force the compensation current produces
    status: CompensationStatus


def inverse_mr_current_a(damper: DamperModel, force_n: float, zdef_m: float, zdefdot_mps: float,
                         authority: float = 1.0) -> float:
    """I(F) = F*coth(v)/(authority*fc); +-inf when v = 0 (no force can be made there).

    ``authority`` is the share of the MR force the damper still delivers (alpha of a leaking one).
    """
    tanh_v = math.tanh(damper.a1_spm * zdefdot_mps + damper.a2_pm * zdef_m)
    if tanh_v == 0.0 or authority == 0.0:
        return math.copysign(math.inf, force_n) if force_n else 0.0
    return force_n / (authority * damper.fc_npa * tanh_v)


def allocate_current(damper: DamperModel, nominal_current_a: float, compensation_force_n: float,
                     zdef_m: float, zdefdot_mps: float, authority: float = 1.0) -> CurrentCommand:
    """Total current of the period from the nominal LPV current and the requested F_c."""
    nominal = min(max(nominal_current_a, 0.0), damper.imax_a)
    if compensation_force_n == 0.0:
        return CurrentCommand(nominal, 0.0, 0.0, 0.0, CompensationStatus.NONE)
    requested = inverse_mr_current_a(damper, compensation_force_n, zdef_m, zdefdot_mps, authority)
    upper = min(damper.compensation_max_a, damper.imax_a - nominal)
    lower = -nominal
    compensation = min(max(requested, lower), upper)
    if compensation == requested:
        status = CompensationStatus.DELIVERED
    elif requested < lower:
        status = CompensationStatus.NOT_DISSIPATIVE
    else:
        status = CompensationStatus.SATURATED
    tanh_v = math.tanh(damper.a1_spm * zdefdot_mps + damper.a2_pm * zdef_m)
    delivered = compensation * authority * damper.fc_npa * tanh_v
    return CurrentCommand(nominal + compensation, compensation, requested, delivered, status)


def chassis_current_a(damper: DamperModel, force_n: float, zdef_m: float, zdefdot_mps: float,
                      rho1_floor: float = 0.0) -> float:
    """The setpoint for a chassis-law MR force request (full authority): F*coth(v)/fc within 0..Imax.

    A request the damper cannot make this period (the wrong sign for its motion, or v = 0) gives
    0 A: the least force of that sign, never a negative current (semi-activeness). Near the MR
    knee (|tanh(v)| < ``rho1_floor``) the current is sized as if |tanh(v)| were the floor: there
    the velocity is about to cross zero and a current of up to Imax for a small force at the
    sample would make a large one a moment later (and the FDI's noise, which grows with the
    current times the quantised slope of tanh, with it). With a current lag the law plans the
    setpoints knowing it (``ecu.chassis_control``); the corner does not overdrive: with the lag's
    mean share (0.85 at tau = 15 ms) an overdrive amplifies every error of the predicted motion
    by 1/(1 - 0.85), and measured it doubled the training cost.
    """
    tanh_v = math.tanh(damper.a1_spm * zdefdot_mps + damper.a2_pm * zdef_m)
    if tanh_v == 0.0:
        return 0.0
    if abs(tanh_v) < rho1_floor:
        tanh_v = math.copysign(rho1_floor, tanh_v)
    current = force_n / (damper.fc_npa * tanh_v)
    if current <= 0.0:
        return 0.0
    return min(current, damper.imax_a)
