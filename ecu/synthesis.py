"""Offline LPV/H-infinity synthesis of the corner controllers (section IV.C).

Polytopic output feedback in discrete time (Ts from the calibration), one common pair of
Lyapunov matrices X, Y for the four vertices, solved with cvxpy + Clarabel (``pip install
.[synthesis]``). For each vertex, with P Pi1 = Pi2, Pi1 = [[X, I], [M^T, 0]], the bounded-real
lemma after the linearising change of variables (Gahinet & Apkarian; Scherer et al. 1997) is

    [[XX, AA, BB, 0], [AA^T, XX, 0, CC^T], [BB^T, 0, g I, DD^T], [0, CC, DD, g I]] > 0,
    XX = [[X, I], [I, Y]],  AA = [[A X + B2 Ch, A + B2 Dh C2], [Ah, Y A + Bh C2]],
    BB = [[B1 + B2 Dh D21], [Y B1 + Bh D21]],  CC = [C1 X + D12 Ch, C1 + D12 Dh C2],
    DD = D11 + D12 Dh D21,

and the closed-loop poles are kept in the disk |z - c| < r by [[r XX, AA - c XX], [*, r XX]] > 0.
Each vertex i has its own bound g_i (the common X, Y still tie them): step 1 minimises
sum g_i / g_i,open-loop, so every vertex's improvement counts alike and a vertex whose peak no
controller can lower does not leave the others unoptimised; step 2
fixes g_i at (1 + margin) * g_i,opt and maximises t with
[[X, t I], [t I, Y]] >= 0 (I - XY far from singular, so the controller is well conditioned).
The vertex controllers are rebuilt with M N^T = I - X Y from an SVD.

``python -m ecu.synthesis`` regenerates ``ecu/lpv_controllers.json`` for every corner.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg

from ecu.calibration import CORNERS, Calibration, load_calibration
from ecu.lpv_design_model import Y_SCALE, GeneralizedPlant, SchedulingBox, vertex_plants

CONTROLLERS_PATH = Path(__file__).with_name("lpv_controllers.json")
FORMAT_VERSION = 1
GAMMA_MARGIN = 0.05
LMI_EPS = 1e-7
LYAPUNOV_BOUND = 1e3
CONDITIONING_TARGET = 10.0  # t: X Y >= t^2 I keeps I - X Y (hence M, N) far from singular
# Clarabel's defaults (1e-8) are tighter than these LMIs need and end in NumericalError near
# the optimum; results are verified independently afterwards (closed loop, H-inf norm, LMIs).
SOLVER_OPTIONS = {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-7, "tol_ktratio": 1e-5,
                  "max_iter": 400}


class SynthesisError(RuntimeError):
    """The LMI problem could not be solved."""


@dataclass(frozen=True)
class VertexController:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray


@dataclass(frozen=True)
class SynthesisResult:
    gamma: np.ndarray  # per vertex: the bound the returned controllers are certified for
    gamma_opt: np.ndarray  # per vertex, step 1 (minimum of the sum)
    X: np.ndarray
    Y: np.ndarray
    controllers: list[VertexController]
    scaling: np.ndarray  # plant state scaling used in the LMIs (x = diag(scaling) x_lmi)
    solve_s: float


def _state_scaling(plants: list[GeneralizedPlant]) -> np.ndarray:
    """Diagonal Gramian balancing: x = diag(t) x_lmi, t_i = (Wc_ii / Wo_ii)^(1/4), Gramians averaged
    over the vertices (the mean vertex has rho1 = 0, where the filter state is unobservable).

    X in the LMIs behaves like a controllability and Y like an observability Gramian; making the
    two comparable per state keeps the solver's variables O(1) (row/column balancing of A did
    not: Y reached 1e5 where X was 1e-5).
    """
    wc = np.zeros_like(plants[0].A)
    wo = np.zeros_like(plants[0].A)
    for p in plants:
        b = np.hstack([p.B1, p.B2])
        c = np.vstack([p.C1, p.C2])
        wc += scipy.linalg.solve_discrete_lyapunov(p.A, b @ b.T)
        wo += scipy.linalg.solve_discrete_lyapunov(p.A.T, c.T @ c)
    return (np.diag(wc) / np.diag(wo)) ** 0.25


def _scaled(p: GeneralizedPlant, s: np.ndarray) -> GeneralizedPlant:
    t, ti = np.diag(s), np.diag(1.0 / s)
    return GeneralizedPlant(ti @ p.A @ t, ti @ p.B1, ti @ p.B2, p.C1 @ t, p.D11, p.D12, p.C2 @ t,
                            p.D21, p.rho, p.ts_s)


def synthesize(plants: list[GeneralizedPlant], disk_center: float, disk_radius: float,
               gamma_margin: float = GAMMA_MARGIN) -> SynthesisResult:
    import cvxpy as cp

    started = time.perf_counter()
    scaling = _state_scaling(plants)
    sp = [_scaled(p, scaling) for p in plants]
    n = sp[0].A.shape[0]
    nw, nu = sp[0].B1.shape[1], sp[0].B2.shape[1]
    nz, ny = sp[0].C1.shape[0], sp[0].C2.shape[0]
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((n, n), symmetric=True)
    Ah = [cp.Variable((n, n)) for _ in sp]
    Bh = [cp.Variable((n, ny)) for _ in sp]
    Ch = [cp.Variable((nu, n)) for _ in sp]
    Dh = [cp.Variable((nu, ny)) for _ in sp]
    gammas = cp.Variable(len(sp))
    eye = np.eye(n)
    XX = cp.bmat([[X, eye], [eye, Y]])

    def vertex_blocks(i, p):
        AA = cp.bmat([[p.A @ X + p.B2 @ Ch[i], p.A + p.B2 @ Dh[i] @ p.C2],
                      [Ah[i], Y @ p.A + Bh[i] @ p.C2]])
        BB = cp.vstack([p.B1 + p.B2 @ Dh[i] @ p.D21, Y @ p.B1 + Bh[i] @ p.D21])
        CC = cp.hstack([p.C1 @ X + p.D12 @ Ch[i], p.C1 + p.D12 @ Dh[i] @ p.C2])
        DD = p.D11 + p.D12 @ Dh[i] @ p.D21
        return AA, BB, CC, DD

    def hinf_lmi(i, p, g):
        AA, BB, CC, DD = vertex_blocks(i, p)
        z_nw = np.zeros((2 * n, nz))
        lmi = cp.bmat([[XX, AA, BB, z_nw],
                       [AA.T, XX, np.zeros((2 * n, nw)), CC.T],
                       [BB.T, np.zeros((nw, 2 * n)), g * np.eye(nw), DD.T],
                       [z_nw.T, CC, DD, g * np.eye(nz)]])
        return 0.5 * (lmi + lmi.T)

    def disk_lmi(i, p):
        AA, _, _, _ = vertex_blocks(i, p)
        lmi = cp.bmat([[disk_radius * XX, AA - disk_center * XX],
                       [(AA - disk_center * XX).T, disk_radius * XX]])
        return 0.5 * (lmi + lmi.T)

    size_h = 4 * n + nw + nz
    # Bounding X and Y keeps the optimum finite (near it they otherwise grow without bound).
    base = [0.5 * (XX + XX.T) >> LMI_EPS * np.eye(2 * n), X << LYAPUNOV_BOUND * eye,
            Y << LYAPUNOV_BOUND * eye]
    base += [disk_lmi(i, p) >> LMI_EPS * np.eye(4 * n) for i, p in enumerate(sp)]
    # Each vertex counts relative to its open-loop norm: otherwise the harsh high-rho2 vertices
    # (open loop ~12x the nominal one) set the objective and nominal comfort is traded away.
    open_loop = np.array([hinf_norm_discrete(p.A, p.B1, p.C1, p.D11, p.ts_s)[0] for p in sp])
    problem = cp.Problem(cp.Minimize(cp.sum(cp.multiply(1.0 / open_loop, gammas))),
                         base + [hinf_lmi(i, p, gammas[i]) >> LMI_EPS * np.eye(size_h)
                                 for i, p in enumerate(sp)])
    try:
        problem.solve(solver=cp.CLARABEL, **SOLVER_OPTIONS)
    except cp.error.SolverError as exc:
        raise SynthesisError(f"H-infinity LMIs: {exc}") from None
    if problem.status not in ("optimal", "optimal_inaccurate") or gammas.value is None:
        raise SynthesisError(f"H-infinity LMIs: solver status {problem.status}")
    gamma_opt = np.array(gammas.value, dtype=float)
    step1 = (X.value, Y.value, [v.value for v in Ah], [v.value for v in Bh], [v.value for v in Ch],
             [v.value for v in Dh])
    t = cp.Variable()
    conditioning = [cp.bmat([[X, t * eye], [t * eye, Y]]) >> 0, t <= CONDITIONING_TARGET]
    gamma_fixed = gamma_opt
    for margin in (gamma_margin, 2 * gamma_margin, 4 * gamma_margin):
        problem2 = cp.Problem(cp.Maximize(t), base + conditioning
                              + [hinf_lmi(i, p, gamma_opt[i] * (1.0 + margin)) >> LMI_EPS * np.eye(size_h)
                                 for i, p in enumerate(sp)])
        try:
            problem2.solve(solver=cp.CLARABEL, **SOLVER_OPTIONS)
        except cp.error.SolverError:
            continue
        if problem2.status in ("optimal", "optimal_inaccurate"):
            gamma_fixed = gamma_opt * (1.0 + margin)
            step1 = None
            break
    if step1 is not None:  # keep the step-1 solution; the independent checks decide if it is usable
        X.value, Y.value = step1[0], step1[1]
        for var, val in zip(Ah + Bh + Ch + Dh, step1[2] + step1[3] + step1[4] + step1[5]):
            var.value = val
    Xv, Yv = X.value, Y.value
    controllers = [_rebuild(p, Xv, Yv, Ah[i].value, Bh[i].value, Ch[i].value, Dh[i].value)
                   for i, p in enumerate(sp)]
    # The controller maps y -> u; plant state scaling does not change it.
    return SynthesisResult(gamma_fixed, gamma_opt, Xv, Yv, controllers, scaling,
                           time.perf_counter() - started)


def _rebuild(p: GeneralizedPlant, X, Y, Ah, Bh, Ch, Dh) -> VertexController:
    n = X.shape[0]
    U, S, Vt = np.linalg.svd(np.eye(n) - X @ Y)
    root = np.sqrt(S)
    M = U * root
    N = Vt.T * root  # M N^T = I - X Y
    Mti = np.linalg.inv(M.T)
    Ni = np.linalg.inv(N)
    D = Dh
    C = (Ch - D @ p.C2 @ X) @ Mti
    B = Ni @ (Bh - Y @ p.B2 @ D)
    A = Ni @ (Ah - Y @ p.A @ X - Y @ p.B2 @ D @ p.C2 @ X - N @ B @ p.C2 @ X
              - Y @ p.B2 @ C @ M.T) @ Mti
    return VertexController(A, B, C, D)


# --------------------------------------------------------------------- independent checks ----
def closed_loop(p: GeneralizedPlant, k: VertexController):
    """Closed loop of a vertex plant with a vertex controller (w -> z)."""
    n, nk = p.A.shape[0], k.A.shape[0]
    A = np.block([[p.A + p.B2 @ k.D @ p.C2, p.B2 @ k.C], [k.B @ p.C2, k.A]])
    B = np.vstack([p.B1 + p.B2 @ k.D @ p.D21, k.B @ p.D21])
    C = np.hstack([p.C1 + p.D12 @ k.D @ p.C2, p.D12 @ k.C])
    D = p.D11 + p.D12 @ k.D @ p.D21
    assert A.shape == (n + nk, n + nk)
    return A, B, C, D


def hinf_norm_discrete(A, B, C, D, ts: float, n_grid: int = 3000) -> tuple[float, float]:
    """(peak gain, frequency in Hz) of a stable discrete system, by a dense frequency sweep
    refined around the peak (independent of the LMIs)."""
    nyquist = np.pi / ts
    w = np.concatenate([[0.0], np.logspace(-2, np.log10(nyquist), n_grid)])
    eye = np.eye(A.shape[0])

    def gain(omega):
        z = np.exp(1j * omega * ts)
        return np.linalg.norm(C @ np.linalg.solve(z * eye - A, B) + D, 2)

    gains = np.array([gain(x) for x in w])
    i = int(np.argmax(gains))
    lo, hi = w[max(i - 1, 0)], w[min(i + 1, len(w) - 1)]
    for _ in range(60):  # golden-section refinement
        m1, m2 = lo + 0.382 * (hi - lo), lo + 0.618 * (hi - lo)
        if gain(m1) > gain(m2):
            hi = m2
        else:
            lo = m1
    best = max(gains[i], gain(0.5 * (lo + hi)))
    peak_w = 0.5 * (lo + hi) if gain(0.5 * (lo + hi)) >= gains[i] else w[i]
    return float(best), float(peak_w / (2 * np.pi))


def lyapunov_from_lmi(X, Y, n_controller: int) -> np.ndarray:
    """The closed-loop P = Pi2 Pi1^-1 implied by X, Y and the SVD split used in _rebuild."""
    n = X.shape[0]
    U, S, Vt = np.linalg.svd(np.eye(n) - X @ Y)
    root = np.sqrt(S)
    M, N = U * root, Vt.T * root
    pi1 = np.block([[X, np.eye(n)], [M.T, np.zeros((n, n))]])
    pi2 = np.block([[np.eye(n), Y], [np.zeros((n, n)), N.T]])
    P = pi2 @ np.linalg.inv(pi1)
    return 0.5 * (P + P.T)


def bounded_real_lmi(P, A, B, C, D, gamma) -> np.ndarray:
    """The discrete bounded-real matrix [[P, P A, P B, 0], ...]; positive definite iff it holds."""
    n, nw, nz = A.shape[0], B.shape[1], C.shape[0]
    return np.block([[P, P @ A, P @ B, np.zeros((n, nz))],
                     [A.T @ P, P, np.zeros((n, nw)), C.T],
                     [B.T @ P, np.zeros((nw, n)), gamma * np.eye(nw), D.T],
                     [np.zeros((nz, n)), C, D, gamma * np.eye(nz)]])


# ------------------------------------------------------------------------------ storage ----
def design_fingerprint(calibration: Calibration, corner: str) -> str:
    car = calibration.quarter_car(corner)
    payload = json.dumps({"car": car.__dict__, "control": calibration.control,
                          "lpv_design": calibration.lpv_design}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _unscaled_plants(calibration, corner):
    return vertex_plants(calibration, calibration.quarter_car(corner))


def synthesize_corner(calibration: Calibration, corner: str) -> tuple[SynthesisResult, list[GeneralizedPlant]]:
    plants = _unscaled_plants(calibration, corner)
    design = calibration.lpv_design
    result = synthesize(plants, design["pole_disk_center"], design["pole_disk_radius"])
    return result, plants


def corner_record(calibration, corner, result: SynthesisResult, plants) -> dict:
    closed = [closed_loop(_scaled(p, result.scaling), k) for p, k in zip(plants, result.controllers)]
    return {
        "fingerprint": design_fingerprint(calibration, corner),
        "gamma": result.gamma.tolist(),
        "gamma_opt": result.gamma_opt.tolist(),
        "solve_s": round(result.solve_s, 3),
        "vertices_rho": SchedulingBox.from_calibration(calibration).vertices(),
        "y_scale": Y_SCALE.tolist(),
        "lmi_scaling": result.scaling.tolist(),
        "X": result.X.tolist(),
        "Y": result.Y.tolist(),
        "closed_loop_spectral_radius": [float(max(abs(np.linalg.eigvals(c[0])))) for c in closed],
        "controllers": [{"A": k.A.tolist(), "B": k.B.tolist(), "C": k.C.tolist(), "D": k.D.tolist()}
                        for k in result.controllers],
    }


def write_controllers(path: Path, records: dict, calibration: Calibration) -> None:
    data = {"format_version": FORMAT_VERSION,
            "generated_by": "python -m ecu.synthesis",
            "ts_s": calibration.ts_s,
            "input_filter_hz": calibration.lpv_design["input_filter_hz"],
            "nominal_mean_current_a": calibration.control["nominal_mean_current_a"],
            "scheduling_box": SchedulingBox.from_calibration(calibration).__dict__,
            "corners": records}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ecu.synthesis",
                                     description="Synthesise the LPV/H-infinity corner controllers.")
    parser.add_argument("--calibration", default=None, help="calibration TOML (default: ecu/calibration.toml)")
    parser.add_argument("--out", default=str(CONTROLLERS_PATH), help="controller file to write")
    args = parser.parse_args(argv)
    if importlib.util.find_spec("cvxpy") is None:
        print("ecu.synthesis: error: cvxpy is missing; install with pip install '.[synthesis]'",
              file=sys.stderr)
        return 2
    calibration = load_calibration(args.calibration)
    records = {}
    cache = {}
    for corner in CORNERS:
        car = calibration.quarter_car(corner)
        key = tuple(sorted(car.__dict__.items()))
        if key not in cache:  # left and right corners of an axle share one design
            try:
                cache[key] = synthesize_corner(calibration, corner)
            except SynthesisError as exc:
                print(f"ecu.synthesis: error: {corner}: {exc}", file=sys.stderr)
                return 1
        result, plants = cache[key]
        records[corner] = corner_record(calibration, corner, result, plants)
        print(f"{corner}: gamma per vertex {np.round(result.gamma, 3).tolist()}, "
              f"controller order {result.controllers[0].A.shape[0]}, solved in {result.solve_s:.2f} s")
    write_controllers(Path(args.out), records, calibration)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
