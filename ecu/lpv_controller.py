"""Per-corner LPV/H-infinity controller at run time (float reference), a pure step function.

Each period, from the measured z_def (m) and zdot_def (m/s):
    v = a1*zdot_def + a2*z_def,
    rho2 = I_mean*tanh(v)/v, I_mean = In0 + Ic (eq. 28),
    rho1 = |tanh(v)|*tanh(u_f/In0)/(u_f/In0) (eq. 26, sign taken out: see lpv_design_model),
    K(rho) = sum_i xi_i(rho) K_i over the 4 vertices (bilinear, clipped to the scheduling box),
    u = C(xi) x_K + D(xi) y,   x_K+ = A(xi) x_K + B(xi) y,   y = Y_SCALE*[z_def, zdot_def],
    input filter u_f+ = af*u_f + (1 - af)*u (eq. 30),
    nominal current In = In0 + sign(v)*In0*tanh(u_f/In0).
The current of the period is taken from u_f before the update (the design model's timing), so
In spans (0, 2*In0). Anti-windup: u_f is held within +-FILTER_LIMIT*In0, where tanh(u_f/In0) is
flat to 1e-4 and the saturated current no longer changes, so the filter cannot wind up. The controller data comes from ``ecu/lpv_controllers.json``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ecu.calibration import Calibration, QuarterCar
from ecu.lpv_design_model import SchedulingBox
from ecu.synthesis import design_fingerprint

CONTROLLERS_PATH = Path(__file__).with_name("lpv_controllers.json")
FILTER_LIMIT = 5.0  # |u_f| <= 5*In0: tanh(5) = 1 - 9e-5


class ControllerFileError(ValueError):
    """The controller file is missing, malformed, or does not match the calibration."""


@dataclass(frozen=True)
class LpvCornerController:
    """The four vertex controllers of one corner and what the step needs around them."""

    A: np.ndarray  # (4, n, n)
    B: np.ndarray  # (4, n, 2)
    C: np.ndarray  # (4, 1, n)
    D: np.ndarray  # (4, 1, 2)
    y_scale: np.ndarray
    filter_pole: float
    mean_current_a: float
    box: SchedulingBox
    a1_spm: float
    a2_pm: float
    fingerprint: str

    @property
    def order(self) -> int:
        return self.A.shape[1]


@dataclass(frozen=True)
class LpvState:
    x: np.ndarray  # controller state
    u_filtered_a: float  # input-filter state u_f


def load_controllers(calibration: Calibration, path: str | Path | None = None) -> dict[str, LpvCornerController]:
    """The stored controllers of every corner, checked against the calibration they were made from."""
    path = Path(path) if path is not None else CONTROLLERS_PATH
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ControllerFileError(f"cannot read {path}: {exc.strerror}; run python -m ecu.synthesis") from None
    except ValueError:
        raise ControllerFileError(f"{path} is not valid JSON") from None
    controllers = {}
    ts = calibration.ts_s
    if not isinstance(data, dict) or not isinstance(data.get("corners"), dict):
        raise ControllerFileError(f"{path}: no corners table; rerun python -m ecu.synthesis")
    for corner, record in data["corners"].items():
        try:
            fingerprint = record["fingerprint"]
        except (KeyError, TypeError):
            raise ControllerFileError(f"{path}: corner {corner} has no fingerprint") from None
        if fingerprint != design_fingerprint(calibration, corner):
            raise ControllerFileError(f"{path}: the {corner} controller was made from another "
                                      "calibration; rerun python -m ecu.synthesis")
        car: QuarterCar = calibration.quarter_car(corner)
        try:
            ks = record["controllers"]
            matrices = {name: np.array([k[name] for k in ks], dtype=float) for name in ("A", "B", "C", "D")}
            y_scale = np.array(record["y_scale"], dtype=float)
            filter_hz, mean_a = float(data["input_filter_hz"]), float(data["nominal_mean_current_a"])
            box = SchedulingBox(**data["scheduling_box"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ControllerFileError(f"{path}: corner {corner}: missing or malformed entry "
                                      f"({type(exc).__name__}: {exc})") from None
        n = matrices["A"].shape[1] if matrices["A"].ndim == 3 else -1
        shapes = {"A": (4, n, n), "B": (4, n, 2), "C": (4, 1, n), "D": (4, 1, 2)}
        for name, shape in shapes.items():
            if matrices[name].shape != shape:
                raise ControllerFileError(f"{path}: corner {corner}: {name} has shape {matrices[name].shape}, "
                                          f"expected {shape} (4 vertices)")
            if not np.isfinite(matrices[name]).all():
                raise ControllerFileError(f"{path}: corner {corner}: {name} holds a value that is not finite")
        if y_scale.shape != (2,) or not np.isfinite(y_scale).all() or not (math.isfinite(filter_hz)
                                                                           and math.isfinite(mean_a)):
            raise ControllerFileError(f"{path}: corner {corner}: y_scale (2 finite numbers), input_filter_hz "
                                      f"or nominal_mean_current_a malformed")
        controllers[corner] = LpvCornerController(
            A=matrices["A"], B=matrices["B"], C=matrices["C"], D=matrices["D"], y_scale=y_scale,
            filter_pole=math.exp(-2 * math.pi * filter_hz * ts), mean_current_a=mean_a,
            box=box, a1_spm=car.a1_spm, a2_pm=car.a2_pm, fingerprint=fingerprint)
    return controllers


def initial_state(controller: LpvCornerController) -> LpvState:
    return LpvState(x=np.zeros(controller.order), u_filtered_a=0.0)


def _tanh_ratio(x: float) -> float:
    """tanh(x)/x, 1 at 0."""
    return 1.0 - x * x / 3.0 if abs(x) < 1e-4 else math.tanh(x) / x


def scheduling(controller: LpvCornerController, zdef_m: float, zdefdot_mps: float,
               u_filtered_a: float, compensation_current_a: float = 0.0) -> tuple[float, float, float]:
    """(rho1*, rho2*, sign of v): eq. (26) without the sign, eq. (28)."""
    v = controller.a1_spm * zdefdot_mps + controller.a2_pm * zdef_m
    i0 = controller.mean_current_a
    rho2 = (i0 + compensation_current_a) * _tanh_ratio(v)
    rho1 = abs(math.tanh(v)) * _tanh_ratio(u_filtered_a / i0)
    return rho1, rho2, (1.0 if v >= 0.0 else -1.0)


def nominal_current_a(controller: LpvCornerController, u_filtered_a: float, sign_v: float) -> float:
    """In = In0 + sign(v)*In0*tanh(u_f/In0), in (0, 2*In0)."""
    i0 = controller.mean_current_a
    return i0 + sign_v * i0 * math.tanh(u_filtered_a / i0)


def step(controller: LpvCornerController, state: LpvState, zdef_m: float, zdefdot_mps: float,
         compensation_current_a: float = 0.0) -> tuple[LpvState, float]:
    """One period: (next state, nominal current In for this period, A)."""
    rho1, rho2, sign_v = scheduling(controller, zdef_m, zdefdot_mps, state.u_filtered_a,
                                    compensation_current_a)
    xi = controller.box.weights(rho1, rho2)
    a = np.tensordot(xi, controller.A, axes=1)
    b = np.tensordot(xi, controller.B, axes=1)
    c = np.tensordot(xi, controller.C, axes=1)
    d = np.tensordot(xi, controller.D, axes=1)
    y = controller.y_scale * np.array([zdef_m, zdefdot_mps])
    u = float(c[0] @ state.x + d[0] @ y)
    current = nominal_current_a(controller, state.u_filtered_a, sign_v)
    pole = controller.filter_pole
    limit = FILTER_LIMIT * controller.mean_current_a
    u_filtered = min(max(pole * state.u_filtered_a + (1 - pole) * u, -limit), limit)
    return LpvState(x=a @ state.x + b @ y, u_filtered_a=u_filtered), current
