"""Generalized plant of the per-corner LPV/H-infinity design (section IV.B, eq. 26-31).

Quarter-car with MR damper, x = [z_s, zdot_s, z_us, zdot_us]. The damper current is
I = I0 + dI with the mean I0 = In0 (calibration) and the LPV deviation dI; eq. (4b) splits as

    I*fc*tanh(v) = fc*rho2*(a1*zdot_def + a2*z_def) + fc*rho1*u_f,    v = a1*zdot_def + a2*z_def,
    rho2 = I0*tanh(v)/v   (eq. 28),
    rho1 = |tanh(v)|*tanh(u_f/I0)/(u_f/I0)   (eq. 26 without the sign of tanh(v)),
    dI = sign(v)*I0*tanh(u_f/I0),

so A depends affinely on (rho1, rho2). Deviation from the paper, measured: with rho1 in [-1, 1]
the input's sign flips between vertices through the filter state, the two closed loops differ
by the sign of that state, and one common quadratic Lyapunov function cannot serve both: a
two-vertex design (rho1 = +-1) returned K = 0 with gamma equal to the open loop, where one
vertex alone reached 1.08 against 2.14. Taking sign(v) into the (memoryless) output map keeps
rho1 in [rho1_min, 1]. The rho2 range is a calibration choice (see calibration.toml). The controller output u passes the input filter
W_filter = wf/(s + wf) (eq. 30) whose output u_f drives the damper, which makes the control input
matrix parameter independent.

Generalized plant (discrete time, Ts):
    exogenous w = [road / W_zr, n_zdef, n_zdefdot], control u (A);
    performance z = [W_zs * zddot_s (comfort), W_zus * (z_us - z_r) (road holding), W_u * u];
    measurements y = [z_def + W_n1*n1, zdot_def + W_n2*n2] scaled by Y_SCALE.
W_zs = k*wh^2*s/((s + wl)(s + wh)^2): flat gain k between wl and wh, second-order roll-off above
wh, so the weighted peak is at the body modes, which the damper can change, and not at wheel hop,
where a force between the two masses cannot change the body acceleration (the quarter-car's
invariant point: a first-order roll-off left the peak there and made K = 0 optimal).
W_zus = k*w/(s + w).
The quarter-car with its weights is ZOH-discretised with u_f as input and the filter appended
in discrete time, so B2, C2, D12, D21 are the same at every vertex (required by the polytopic
synthesis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from ecu.calibration import Calibration, QuarterCar

Y_SCALE = np.array([100.0, 10.0])  # y_scaled = Y_SCALE * [z_def (m), zdot_def (m/s)]
N_QUARTER_STATES = 4


@dataclass(frozen=True)
class GeneralizedPlant:
    """Discrete generalized plant of one polytope vertex: x+ = A x + B1 w + B2 u, etc."""

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    D11: np.ndarray
    D12: np.ndarray
    C2: np.ndarray
    D21: np.ndarray
    rho: tuple[float, float]
    ts_s: float


@dataclass(frozen=True)
class SchedulingBox:
    """The polytope: rho1 in [rho1_min, rho1_max], rho2 in [rho2_min, rho2_max]."""

    rho1_min: float
    rho1_max: float
    rho2_min: float
    rho2_max: float

    @classmethod
    def from_calibration(cls, calibration: Calibration) -> "SchedulingBox":
        c = calibration.control
        return cls(float(c["rho1_min"]), 1.0, float(c["rho2_min_a"]), float(c["rho2_max_a"]))

    def vertices(self) -> list[tuple[float, float]]:
        """The four (rho1, rho2) vertices, in the order ``weights`` uses."""
        return [(self.rho1_min, self.rho2_min), (self.rho1_max, self.rho2_min),
                (self.rho1_min, self.rho2_max), (self.rho1_max, self.rho2_max)]

    def weights(self, rho1: float, rho2: float) -> np.ndarray:
        """Convex coordinates of (rho1, rho2) on the vertices (bilinear; clipped to the box)."""
        a = min(max((rho1 - self.rho1_min) / (self.rho1_max - self.rho1_min), 0.0), 1.0)
        b = min(max((rho2 - self.rho2_min) / (self.rho2_max - self.rho2_min), 0.0), 1.0)
        return np.array([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b])


def continuous_quarter_car(car: QuarterCar, rho1: float, rho2: float, weights: dict):
    """Continuous quarter-car + weights: states [x(4), q_comfort(3), q_road(1)], inputs [w_r, u_f]."""
    k_def = car.ks_npm + car.b2_npm + car.fc_npa * rho2 * car.a2_pm
    c_def = car.b1_nspm + car.fc_npa * rho2 * car.a1_spm
    f_row = np.array([k_def, c_def, -k_def, -c_def])  # F = f_row @ x + fc*rho1*u_f
    f_u = car.fc_npa * rho1
    zr_scale = weights["road_amplitude_m"]
    wl = 2 * math.pi * weights["comfort_low_hz"]
    wh = 2 * math.pi * weights["comfort_high_hz"]
    wr = 2 * math.pi * weights["road_holding_hz"]
    n = 8
    a = np.zeros((n, n))
    b = np.zeros((n, 2))  # columns: road (normalised), u_f
    a[0, 1] = 1.0
    a[1, :4] = -f_row / car.ms_kg
    b[1, 1] = -f_u / car.ms_kg
    a[2, 3] = 1.0
    a[3, :4] = f_row / car.mus_kg
    a[3, 2] -= car.kt_npm / car.mus_kg
    b[3, 0] = car.kt_npm * zr_scale / car.mus_kg
    b[3, 1] = f_u / car.mus_kg
    # comfort weight on zddot_s = a[1] x + b[1] u: s/((s + wl)(s + wh)^2) in controllable form,
    # denominator s^3 + d2 s^2 + d1 s + d0; output k*wh^2*q2 (see C1)
    d2, d1, d0 = wl + 2 * wh, 2 * wl * wh + wh * wh, wl * wh * wh
    a[4, 5] = 1.0
    a[5, 6] = 1.0
    a[6, 4:7] = [-d0, -d1, -d2]
    a[6, :4] += a[1, :4]
    b[6, 1] = b[1, 1]
    # road-holding weight on the tyre deflection z_us - z_r
    a[7, 7] = -wr
    a[7, 2] = wr
    b[7, 0] = -wr * zr_scale
    return a, b


def zoh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a * ts
    block[:n, n:] = b * ts
    phi = expm(block)
    return phi[:n, :n], phi[:n, n:]


def generalized_plant(calibration: Calibration, car: QuarterCar, rho1: float, rho2: float) -> GeneralizedPlant:
    """The discrete generalized plant at one (rho1, rho2)."""
    weights = calibration.lpv_design
    ts = calibration.ts_s
    ac, bc = continuous_quarter_car(car, rho1, rho2, weights)
    ad, bd = zoh(ac, bc, ts)
    af = math.exp(-2 * math.pi * weights["input_filter_hz"] * ts)
    n = ad.shape[0] + 1
    A = np.zeros((n, n))
    A[:-1, :-1] = ad
    A[:-1, -1] = bd[:, 1]
    A[-1, -1] = af
    B1 = np.zeros((n, 3))
    B1[:-1, 0] = bd[:, 0]
    B2 = np.zeros((n, 1))
    B2[-1, 0] = 1.0 - af
    wh = 2 * math.pi * weights["comfort_high_hz"]
    C1 = np.zeros((3, n))
    C1[0, 5] = weights["comfort_gain"] * wh * wh  # s/(...) * k*wh^2: the q2 (= dq1/dt) state
    C1[1, 7] = weights["road_holding_gain"]
    D11 = np.zeros((3, 3))
    D12 = np.array([[0.0], [0.0], [weights["control_gain"]]])
    C2 = np.zeros((2, n))
    C2[0, 0], C2[0, 2] = Y_SCALE[0], -Y_SCALE[0]
    C2[1, 1], C2[1, 3] = Y_SCALE[1], -Y_SCALE[1]
    D21 = np.zeros((2, 3))
    D21[0, 1] = Y_SCALE[0] * weights["noise_zdef_m"]
    D21[1, 2] = Y_SCALE[1] * weights["noise_zdefdot_mps"]
    return GeneralizedPlant(A, B1, B2, C1, D11, D12, C2, D21, (rho1, rho2), ts)


def vertex_plants(calibration: Calibration, car: QuarterCar) -> list[GeneralizedPlant]:
    box = SchedulingBox.from_calibration(calibration)
    return [generalized_plant(calibration, car, r1, r2) for r1, r2 in box.vertices()]
