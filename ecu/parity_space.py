"""Parity-space fault isolation and estimation (paper eq. 14-18), design and float step.

Over the horizon s the stacked outputs are (eq. 14)

    Y - G_u U - G_um U- = H x_(k-s) + G_r R + sum_i G_Fi F_i,

with U the held currents I~ (rho1 pulled into the input, eq. 13), U- the currents the
accelerometers feel at each sample, R the road samples and F_i the lost force of corner i.
N spans the left null space of [H G_r]: eps = N (Y - G_u U - G_um U-) does not depend on the
unknown state or the road.

Isolation (eq. 15): residual i is w_i^T eps, w_i maximising
    w^T (N G_Fi)(N G_Fi)^T w / w^T ((N G_F,others)(N G_F,others)^T + Sigma_eps) w,
a generalised eigenvalue (Rayleigh quotient) problem; Sigma_eps is the residual covariance of
the sensors' quantisation noise (LSB^2/12), so the ratio is fault signal against the other
faults and the noise that is actually there.
Decision: with s = 0 the four fault directions N G_Fi lie in the 3-D space of the body loads
(heave, roll, pitch; the fourth relation is the rigid-body kinematic one), so no residual can be
decoupled from all three other faults; the per-corner residuals of eq. (15) keep a cross-
sensitivity, and the corner is chosen by the generalised likelihood ratio of the four
single-fault hypotheses (``glr_scores``): the noise-whitened residual energy each hypothesis
explains.
Estimation (eq. 16-18): with corner i isolated, the window F_i = [F_i,(k-s) .. F_i,k] is the
regularised least-squares solution of eps = N G_Fi F_i + N G_h h and F_hat_k its last entry. This
is an FIR inverse of N G_Fi(z), stable whatever the zeros of W G_Fi(z) (eq. 18 needs a
minimum-phase polynomial; this does not). h is an unknown vertical force on the body's centre of
mass over the window, estimated with F_i and dropped: a sprung mass off the calibration (payload,
the body parameter a load changes most) puts its error into the residual as exactly such a force
(the body accelerates as the calibrated mass under the suspension forces plus h), so F_hat
carries none of it. The least squares is weighted by the residual's noise covariance (on the
whitened residual, the minimum-variance estimate with h free). Measured, in process, chassis law,
the plant's ms 10 % above the calibration (2235 kg; with kt 210 kN/m, which the s = 0 relations
do not contain): F_hat's RMS error on T1 with the FL leak 11.6 % -> 0.3 % (RR 8.0 % -> 0.2 %), on
T2 2.7 % -> 0.8 %. The price: more noise with the calibrated plant (eq. 25 on T1 0.35 % ->
0.66 %), and a roll or pitch inertia error, which the heave equation averaged out, shows more
(10 % off: Ixx, eq. 25 on T2, 4.8 % -> 8.2 %; Iyy, chassis law on T1, 12.4 % -> 17.6 %); README,
"Estimation", also for the variants measured and not kept (heave and pitch free: more false
alarms through the eq. 7 gate with Ixx - 10 %). The isolation's scores keep the body heave:
without it a leak at FL and one at RR move roll and pitch nearly in opposite directions (6
degrees apart), and the scores could not tell them apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ecu.vehicle_model import DiscreteVehicle


@dataclass(frozen=True)
class StackedModel:
    """Stacked matrices over the horizon; rows are [y_(k-s); ...; y_k]."""

    H: np.ndarray
    G_u: np.ndarray  # currents held over [t_j, t_j+1), j = k-s .. k-1
    G_um: np.ndarray  # currents felt by the accelerometers at t_j, j = k-s .. k
    G_r: np.ndarray  # road samples j = k-s .. k
    G_f: list[np.ndarray]  # per corner, fault samples j = k-s .. k
    G_h: np.ndarray  # body heave force samples j = k-s .. k
    horizon: int


def _window_outputs(model: DiscreteVehicle, s: int, x0, u, um, r, f, h) -> np.ndarray:
    x = x0.copy()
    ys = []
    for j in range(s + 1):
        ys.append(model.C @ x + model.Di @ um[j] + model.Dr @ r[j] + model.Df @ f[j] + model.Dh @ h[j])
        if j < s:
            x = (model.A @ x + model.Bi @ u[j] + model.Br0 @ r[j] + model.Br1 @ r[j + 1] + model.Bf @ f[j]
                 + model.Bh @ h[j])
    return np.concatenate(ys)


def stack(model: DiscreteVehicle, s: int) -> StackedModel:
    """Build the stacked matrices column by column from unit responses (superposition)."""
    n = model.A.shape[0]
    zero = dict(x0=np.zeros(n), u=np.zeros((max(s, 1), 4)), um=np.zeros((s + 1, 4)),
                r=np.zeros((s + 1, 4)), f=np.zeros((s + 1, 4)), h=np.zeros((s + 1, 1)))

    def columns(name, shape):
        cols = []
        for index in np.ndindex(*shape):
            args = {k: v.copy() for k, v in zero.items()}
            args[name][index] = 1.0
            cols.append(_window_outputs(model, s, **args))
        return np.array(cols).T

    H = columns("x0", (n,))
    G_u = columns("u", (s, 4)) if s > 0 else np.zeros((len(zero["um"]) * model.C.shape[0], 0))
    G_um = columns("um", (s + 1, 4))
    G_r = columns("r", (s + 1, 4))
    G_f_all = columns("f", (s + 1, 4))  # column order: (j, corner)
    G_f = [G_f_all[:, [j * 4 + i for j in range(s + 1)]] for i in range(4)]
    return StackedModel(H, G_u, G_um, G_r, G_f, columns("h", (s + 1, 1)), s)


@dataclass(frozen=True)
class ParityDesign:
    stacked: StackedModel
    N: np.ndarray  # left null space basis (rows) of [H G_r]
    whitening: np.ndarray  # L^-1 with Sigma_eps = L L^T
    hypothesis_bases: list[np.ndarray]  # per corner: orthonormal basis of L^-1 N G_Fi
    isolation: np.ndarray  # 4 x dim: w_i^T per corner, scaled to unit residual noise std
    estimators: list[np.ndarray]  # per corner, (s+1) x dim: eps -> fault window (body heave force free)
    noise_std_per_sensor: np.ndarray
    fault_gain: np.ndarray  # 4 x 4: |response of residual i to a unit F_j step held over the window|


def design(model: DiscreteVehicle, s: int, noise_std_per_sensor: np.ndarray,
           ridge: float = 1e-6) -> ParityDesign:
    stacked = stack(model, s)
    unknown = np.hstack([stacked.H, stacked.G_r])
    N = scipy.linalg.null_space(unknown.T).T  # rows: W [H G_r] = 0
    if N.shape[0] == 0:
        raise ValueError(f"horizon {s}: [H G_r] has no left null space with these sensors")
    sigma_y = np.diag(np.tile(noise_std_per_sensor ** 2, s + 1))
    sigma_eps = N @ sigma_y @ N.T
    gains = [N @ g for g in stacked.G_f]
    isolation = []
    for i in range(4):
        own = gains[i] @ gains[i].T
        others = sum(gains[j] @ gains[j].T for j in range(4) if j != i)
        denominator = others + sigma_eps + 1e-12 * np.trace(sigma_eps) * np.eye(N.shape[0])
        values, vectors = scipy.linalg.eigh(own, denominator)
        w = vectors[:, -1]
        w = w / np.sqrt(w @ sigma_eps @ w)  # unit noise std
        # sign: a positive constant lost force gives a positive residual
        if w @ gains[i].sum(axis=1) < 0:
            w = -w
        isolation.append(w)
    isolation = np.array(isolation)
    fault_gain = np.array([[abs(isolation[i] @ gains[j].sum(axis=1)) for j in range(4)] for i in range(4)])
    whitening = np.linalg.inv(np.linalg.cholesky(sigma_eps))
    heave = N @ stacked.G_h
    estimators = []
    for i in range(4):  # weighted least squares of eps = N G_Fi F_i + N G_h h, the F_i rows
        a = whitening @ np.hstack([gains[i], heave])
        scale = np.trace(a.T @ a) / a.shape[1]
        joint = np.linalg.solve(a.T @ a + ridge * scale * np.eye(a.shape[1]), a.T @ whitening)
        estimators.append(joint[:gains[i].shape[1]])
    bases = [scipy.linalg.orth(whitening @ g) for g in gains]
    return ParityDesign(stacked, N, whitening, bases, isolation, estimators, noise_std_per_sensor, fault_gain)


@dataclass(frozen=True)
class ParityState:
    """The last s+1 samples: outputs, felt currents, held currents (explicit, no I/O)."""

    y: np.ndarray  # (s+1, ny)
    um: np.ndarray  # (s+1, 4)
    u: np.ndarray  # (s+1, 4), u[j] held from sample j
    count: int


def initial_state(design: ParityDesign, n_outputs: int) -> ParityState:
    s = design.stacked.horizon
    return ParityState(np.zeros((s + 1, n_outputs)), np.zeros((s + 1, 4)), np.zeros((s + 1, 4)), 0)


def push(state: ParityState, y: np.ndarray, current_felt: np.ndarray, current_held: np.ndarray) -> ParityState:
    """Append sample k: its outputs, the I~ its accelerations felt, and the I~ held from it on."""
    return ParityState(np.vstack([state.y[1:], y]), np.vstack([state.um[1:], current_felt]),
                       np.vstack([state.u[1:], current_held]), state.count + 1)


def residual_vector(design: ParityDesign, state: ParityState) -> np.ndarray | None:
    """eps = N (Y - G_u U - G_um U-); None until the window is full."""
    s = design.stacked.horizon
    if state.count < s + 1:
        return None
    z = state.y.reshape(-1) - design.stacked.G_um @ state.um.reshape(-1)
    if s > 0:
        z = z - design.stacked.G_u @ state.u[:s].reshape(-1)
    return design.N @ z


def isolation_residuals(design: ParityDesign, eps: np.ndarray) -> np.ndarray:
    """One residual per corner, in units of its noise standard deviation."""
    return design.isolation @ eps


def fault_estimate_n(design: ParityDesign, eps: np.ndarray, corner_index: int) -> float:
    """F_hat at the newest sample for the isolated corner (eq. 18, least-squares FIR inverse)."""
    return float((design.estimators[corner_index] @ eps)[-1])


def glr_scores(design: ParityDesign, eps: np.ndarray) -> np.ndarray:
    """Residual energy (in noise variances) explained by a fault at each corner alone.

    Hypothesis i: eps = N G_Fi F_i + noise. The explained part of the whitened energy is
    |P_i e|^2 with e = L^-1 eps and P_i the projection on the whitened columns of N G_Fi.
    """
    e = design.whitening @ eps
    return np.array([float(np.sum((basis.T @ e) ** 2)) for basis in design.hypothesis_bases])
