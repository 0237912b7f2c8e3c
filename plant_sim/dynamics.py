"""Nonlinear 7-DOF vertical full-vehicle dynamics with MR dampers and leakage (paper eq. 1-7).

State vector, in the order of eq. (11):
    x = [z_sc, z_us1..4, theta, phi, zdot_sc, zdot_us1..4, thetadot, phidot]   (m, rad, m/s, rad/s)
theta is roll (I_xx), phi is pitch (I_yy); z_s,i = z_sc + pitch_arm_i*phi + roll_arm_i*theta (eq. 5),
so theta > 0 lowers the left side and phi > 0 raises the front. All states are deviations from
static equilibrium (gravity and static spring preload cancel), so x = 0 is the equilibrium at zero road.

Per corner (eq. 2-4, 7):
    z_def = z_s - z_us,  F_sa = alpha*(b1*zdot_def + b2*z_def + I*fc*tanh(a1*zdot_def + a2*z_def)),
    F_s = ks*z_def + F_sa,   F_t = kt*(z_us - z_r).
alpha = 1 is a healthy damper; the lost force is F_delta = (1 - alpha)*F_sa,nominal.

The kernels are compiled with numba; each keeps its pure-Python body as ``.py_func`` (same code,
used by the tests as an independent check of the compiled path).
"""

from __future__ import annotations

import numba
import numpy as np

from plant_sim.vehicle_parameters import VehicleParameters

N_STATES = 14

# Layout of the packed parameter vector handed to the kernels.
P_MS, P_IXX, P_IYY, P_B1, P_B2, P_FC, P_A1, P_A2, P_IMAX = range(9)
P_KS = 9  # 4 entries each from here on
P_KT = 13
P_MUS = 17
P_PITCH_ARM = 21
P_ROLL_ARM = 25
P_TAU = 29  # MR current time constant (s), 0 = the current follows its setpoint at once
N_PACKED = 30

# Layout of the output vector produced once per sample by ``evaluate_outputs``.
# The 16 entries from OUT_SENSORS are the sensor set: 8 accelerometers (the paper's y_f), then
# z_def and zdot_def per corner.
OUT_HEAVE, OUT_ROLL, OUT_PITCH = 0, 1, 2
OUT_HEAVE_RATE, OUT_ROLL_RATE, OUT_PITCH_RATE = 3, 4, 5
OUT_HEAVE_ACC, OUT_ROLL_ACC, OUT_PITCH_ACC = 6, 7, 8
OUT_ACC_S = 9
OUT_ACC_US = 13
OUT_ZDEF = 17
OUT_ZDEFDOT = 21
OUT_FORCE = 25  # damper force after the fault, alpha*F_sa
OUT_FDELTA = 29  # lost damper force (1 - alpha)*F_sa
OUT_TYRE_FORCE = 33  # dynamic tyre force kt*(z_us - z_r), compression negative
OUT_ZR = 37
OUT_CURRENT = 41  # current applied over the period that ended at this sample (clipped)
OUT_ZUS = 45
N_OUTPUTS = 49
OUT_SENSORS = OUT_ACC_S
N_SENSORS = 16


def output_names() -> tuple[str, ...]:
    """Column names of the output vector, SI units (accelerations in m/s^2)."""
    corner = ("fl", "fr", "rl", "rr")
    names = ["heave_m", "roll_rad", "pitch_rad",
             "heave_rate_mps", "roll_rate_radps", "pitch_rate_radps",
             "heave_acc_mps2", "roll_acc_radps2", "pitch_acc_radps2"]
    for prefix, suffix in (("acc_s", ""), ("acc_us", ""), ("zdef", "_m"), ("zdefdot", "_mps"),
                           ("force", "_n"), ("fdelta", "_n"), ("tyre_force", "_n"), ("zr", "_m"),
                           ("current", "_a"), ("zus", "_m")):
        names += [f"{prefix}_{c}{suffix}" for c in corner]
    assert len(names) == N_OUTPUTS
    return tuple(names)


def sensor_names() -> tuple[str, ...]:
    return output_names()[OUT_SENSORS:OUT_SENSORS + N_SENSORS]


def pack_parameters(params: VehicleParameters) -> np.ndarray:
    """Flatten the parameters into the float64 vector the kernels read."""
    packed = np.zeros(N_PACKED)
    packed[P_MS] = params.ms_kg
    packed[P_IXX] = params.ixx_kgm2
    packed[P_IYY] = params.iyy_kgm2
    packed[P_B1] = params.b1_nspm
    packed[P_B2] = params.b2_npm
    packed[P_FC] = params.fc_npa
    packed[P_A1] = params.a1_spm
    packed[P_A2] = params.a2_pm
    packed[P_IMAX] = params.imax_a
    packed[P_KS:P_KS + 4] = params.ks_npm()
    packed[P_KT:P_KT + 4] = params.kt_npm
    packed[P_MUS:P_MUS + 4] = params.mus_kg()
    pitch_arm, roll_arm = params.corner_lever_arms_m()
    packed[P_PITCH_ARM:P_PITCH_ARM + 4] = pitch_arm
    packed[P_ROLL_ARM:P_ROLL_ARM + 4] = roll_arm
    packed[P_TAU] = params.damper_tau_s
    return packed


@numba.njit(cache=True)
def derivative_into(x, currents_a, alpha, zr_m, p, dx, force_nominal_n):
    """dx = f(x, I, alpha, z_r) for eq. (1)-(7); also writes each corner's nominal F_sa (before leakage)."""
    zsc = x[0]
    theta = x[5]
    phi = x[6]
    vzsc = x[7]
    vtheta = x[12]
    vphi = x[13]
    b1 = p[P_B1]
    b2 = p[P_B2]
    fc = p[P_FC]
    a1 = p[P_A1]
    a2 = p[P_A2]
    force_sum = 0.0
    roll_moment = 0.0
    pitch_moment = 0.0
    for i in range(4):
        pitch_arm = p[P_PITCH_ARM + i]
        roll_arm = p[P_ROLL_ARM + i]
        zdef = zsc + pitch_arm * phi + roll_arm * theta - x[1 + i]
        vdef = vzsc + pitch_arm * vphi + roll_arm * vtheta - x[8 + i]
        fsa = b1 * vdef + b2 * zdef + currents_a[i] * fc * np.tanh(a1 * vdef + a2 * zdef)
        force_nominal_n[i] = fsa
        fs = p[P_KS + i] * zdef + alpha[i] * fsa
        ft = p[P_KT + i] * (x[1 + i] - zr_m[i])
        force_sum += fs
        # eq. (1b), (1c): generalised moments are -arm*F_s (F_s pulls the body corner down).
        roll_moment -= roll_arm * fs
        pitch_moment -= pitch_arm * fs
        dx[1 + i] = x[8 + i]
        dx[8 + i] = (fs - ft) / p[P_MUS + i]
    dx[0] = vzsc
    dx[5] = vtheta
    dx[6] = vphi
    dx[7] = -force_sum / p[P_MS]
    dx[12] = roll_moment / p[P_IXX]
    dx[13] = pitch_moment / p[P_IYY]


@numba.njit(cache=True)
def continuous_derivative(x, currents_a, alpha, zr_m, p):
    """Allocating form of ``derivative_into`` for ODE solvers and analysis."""
    dx = np.empty(N_STATES)
    force = np.empty(4)
    derivative_into(x, currents_a, alpha, zr_m, p, dx, force)
    return dx


@numba.njit(cache=True)
def rk4_advance(x, currents_a, alpha_after_onset, onset_step, road_half_m, first_step, n_steps,
                step_s, p, damper_currents_a):
    """Advance x in place by ``n_steps`` classic RK4 steps of ``step_s`` with the setpoints held (ZOH).

    ``road_half_m`` holds the road height per corner on a grid of step_s/2 for the whole run: row
    2*k is the start of global internal step k, row 2*k + 1 its midpoint. Internal steps with a
    global index >= ``onset_step`` use ``alpha_after_onset``; earlier ones are healthy (alpha = 1).
    ``damper_currents_a`` (in/out): each damper's actual current; with p[P_TAU] = tau > 0 it
    follows the setpoint as a first-order lag, I(t) = I_set + (I_0 - I_set) exp(-t/tau), evaluated
    exactly at each RK4 stage; with tau = 0 it is the setpoint.
    """
    k1 = np.empty(N_STATES)
    k2 = np.empty(N_STATES)
    k3 = np.empty(N_STATES)
    k4 = np.empty(N_STATES)
    tmp = np.empty(N_STATES)
    force = np.empty(4)
    healthy = np.ones(4)
    half = 0.5 * step_s
    tau = p[P_TAU]
    c0 = np.empty(4)
    c_mid = np.empty(4)
    c1 = np.empty(4)
    decay_half = np.exp(-half / tau) if tau > 0.0 else 0.0
    for i in range(4):
        c0[i] = damper_currents_a[i] if tau > 0.0 else currents_a[i]
    for s in range(n_steps):
        k = first_step + s
        alpha = alpha_after_onset if k >= onset_step else healthy
        zr0 = road_half_m[2 * k]
        zr_mid = road_half_m[2 * k + 1]
        zr1 = road_half_m[2 * k + 2]
        for i in range(4):
            c_mid[i] = currents_a[i] + (c0[i] - currents_a[i]) * decay_half
            c1[i] = currents_a[i] + (c_mid[i] - currents_a[i]) * decay_half
        derivative_into(x, c0, alpha, zr0, p, k1, force)
        for j in range(N_STATES):
            tmp[j] = x[j] + half * k1[j]
        derivative_into(tmp, c_mid, alpha, zr_mid, p, k2, force)
        for j in range(N_STATES):
            tmp[j] = x[j] + half * k2[j]
        derivative_into(tmp, c_mid, alpha, zr_mid, p, k3, force)
        for j in range(N_STATES):
            tmp[j] = x[j] + step_s * k3[j]
        derivative_into(tmp, c1, alpha, zr1, p, k4, force)
        for j in range(N_STATES):
            x[j] += step_s / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        for i in range(4):
            c0[i] = c1[i]
    for i in range(4):
        damper_currents_a[i] = c0[i]


@numba.njit(cache=True)
def evaluate_outputs(x, currents_a, alpha, zr_m, p, out):
    """Fill the output vector (layout OUT_*) at state x, with the given held currents and road."""
    dx = np.empty(N_STATES)
    force_nominal = np.empty(4)
    derivative_into(x, currents_a, alpha, zr_m, p, dx, force_nominal)
    out[OUT_HEAVE] = x[0]
    out[OUT_ROLL] = x[5]
    out[OUT_PITCH] = x[6]
    out[OUT_HEAVE_RATE] = x[7]
    out[OUT_ROLL_RATE] = x[12]
    out[OUT_PITCH_RATE] = x[13]
    out[OUT_HEAVE_ACC] = dx[7]
    out[OUT_ROLL_ACC] = dx[12]
    out[OUT_PITCH_ACC] = dx[13]
    for i in range(4):
        pitch_arm = p[P_PITCH_ARM + i]
        roll_arm = p[P_ROLL_ARM + i]
        out[OUT_ACC_S + i] = dx[7] + pitch_arm * dx[13] + roll_arm * dx[12]
        out[OUT_ACC_US + i] = dx[8 + i]
        out[OUT_ZDEF + i] = x[0] + pitch_arm * x[6] + roll_arm * x[5] - x[1 + i]
        out[OUT_ZDEFDOT + i] = x[7] + pitch_arm * x[13] + roll_arm * x[12] - x[8 + i]
        out[OUT_FORCE + i] = alpha[i] * force_nominal[i]
        out[OUT_FDELTA + i] = (1.0 - alpha[i]) * force_nominal[i]
        out[OUT_TYRE_FORCE + i] = p[P_KT + i] * (x[1 + i] - zr_m[i])
        out[OUT_ZR + i] = zr_m[i]
        out[OUT_CURRENT + i] = currents_a[i]
        out[OUT_ZUS + i] = x[1 + i]


def linearised(p, currents_a) -> np.ndarray:
    """Jacobian of eq. (1)-(7) at rest (x = 0, zero road, healthy dampers) with the currents held:
    the MR force's slope is steepest there (tanh' = 1), so these are the plant's fastest modes."""
    jacobian = np.empty((N_STATES, N_STATES))
    ones, road = np.ones(4), np.zeros(4)
    step = 1e-7
    for j in range(N_STATES):
        dx = np.zeros(N_STATES)
        dx[j] = step
        jacobian[:, j] = (continuous_derivative(dx, currents_a, ones, road, p)
                          - continuous_derivative(-dx, currents_a, ones, road, p)) / (2 * step)
    return jacobian


def rk4_growth(h_lambda: np.ndarray) -> np.ndarray:
    """|R(h lambda)| of one classic RK4 step on y' = lambda y (stable: <= 1)."""
    z = h_lambda
    return np.abs(1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24)


def modes_at_rest(p) -> np.ndarray:
    """Eigenvalues (1/s) of ``linearised`` with every damper at 0 A and at Imax, in one array."""
    return np.concatenate([np.linalg.eigvals(linearised(p, np.full(4, current))) for current in (0.0, p[P_IMAX])])


def growing_mode(modes: np.ndarray) -> float | None:
    """The growth rate (1/s) of the fastest-growing mode, if one grows: the springs do not hold
    the body (the MR term's negative stiffness b2 outweighs a spring); else None."""
    growing = modes.real[modes.real > 1e-6 * max(1.0, float(np.abs(modes).max()))]
    return float(growing.max()) if growing.size else None


def rk4_stable(modes: np.ndarray, step_s: float) -> bool:
    """Whether RK4 steps of ``step_s`` keep every mode bounded (|R(h lambda)| <= 1)."""
    return bool(rk4_growth(step_s * modes).max() <= 1.0 + 1e-9)


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel, so that timing excludes it."""
    packed = pack_parameters(VehicleParameters())
    x = np.zeros(N_STATES)
    road = np.zeros((3, 4))
    ones = np.ones(4)
    rk4_advance(x, ones, ones, 0, road, 0, 1, 1e-3, packed, ones.copy())
    evaluate_outputs(x, ones, ones, road[0], packed, np.empty(N_OUTPUTS))
    continuous_derivative(x, ones, ones, road[0], packed)
