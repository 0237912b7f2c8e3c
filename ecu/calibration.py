"""The ECUs' calibration data (``ecu/calibration.toml``): their own belief about the car.

The quarter-car of a corner (section IV.B) carries the sprung mass that rests on that corner
in the static load distribution: m_s,front = ms*lr/(2*(lf+lr)), m_s,rear = ms*lf/(2*(lf+lr)).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from dbc.codec import wire_layout

CALIBRATION_PATH = Path(__file__).with_name("calibration.toml")
CORNERS: tuple[str, ...] = wire_layout().corners  # FL, FR, RL, RR: the DBC's corner ECUs


class CalibrationError(ValueError):
    """A calibration file that cannot be used."""


@dataclass(frozen=True)
class QuarterCar:
    """One corner as the LPV design sees it (eq. 1d-4 for a single corner)."""

    ms_kg: float
    mus_kg: float
    ks_npm: float
    kt_npm: float
    b1_nspm: float
    b2_npm: float
    fc_npa: float
    a1_spm: float
    a2_pm: float


@dataclass(frozen=True)
class Calibration:
    vehicle: dict
    damper: dict
    control: dict
    lpv_design: dict
    source: str
    chassis: dict | None = None  # [chassis]: the chassis-level supervisor law (ecu.chassis_control)
    fdi: dict | None = None  # [fdi]: the supervisor's isolation beyond the thresholds (ecu.body_adaptation)

    @property
    def ts_s(self) -> float:
        return float(self.control["ts_s"])

    @property
    def imax_a(self) -> float:
        return float(self.damper["imax_a"])

    def quarter_car(self, corner: str) -> QuarterCar:
        if corner not in CORNERS:
            raise CalibrationError(f"unknown corner {corner!r}; expected one of {', '.join(CORNERS)}")
        v, d = self.vehicle, self.damper
        front = corner in ("FL", "FR")
        wheelbase = v["lf_m"] + v["lr_m"]
        share = (v["lr_m"] if front else v["lf_m"]) / wheelbase / 2.0
        return QuarterCar(
            ms_kg=v["ms_kg"] * share,
            mus_kg=v["mus_front_kg"] if front else v["mus_rear_kg"],
            ks_npm=v["ks_front_npm"] if front else v["ks_rear_npm"],
            kt_npm=v["kt_npm"], b1_nspm=d["b1_nspm"], b2_npm=d["b2_npm"], fc_npa=d["fc_npa"],
            a1_spm=d["a1_spm"], a2_pm=d["a2_pm"])


# every key a section must hold, and what its value must be: "+" > 0, "0+" >= 0, "" any finite number
REQUIRED_KEYS = {
    "vehicle": {k: "+" for k in ("ms_kg", "ixx_kgm2", "iyy_kgm2", "lf_m", "lr_m", "tf_m", "tr_m", "ks_front_npm",
                                 "ks_rear_npm", "kt_npm", "mus_front_kg", "mus_rear_kg")},
    "damper": {"b1_nspm": "", "b2_npm": "", "fc_npa": "+", "a1_spm": "+", "a2_pm": "", "imax_a": "+",
               "current_time_constant_s": "0+"},
    "control": {"ts_s": "+", "nominal_mean_current_a": "+", "rho1_min": "+", "rho2_min_a": "0+", "rho2_max_a": "+"},
    "lpv_design": {k: "+" for k in ("road_amplitude_m", "comfort_gain", "comfort_low_hz", "comfort_high_hz",
                                    "road_holding_gain", "road_holding_hz", "control_gain", "noise_zdef_m",
                                    "noise_zdefdot_mps", "input_filter_hz", "pole_disk_radius")}
    | {"pole_disk_center": ""},
    "fdi": {"body_adaptation_prior": "0+"},
}


def _check_section(path: Path, name: str, table) -> None:
    if not isinstance(table, dict):
        raise CalibrationError(f"calibration {path}: [{name}] must be a table")
    for key, rule in REQUIRED_KEYS[name].items():
        if key not in table:
            raise CalibrationError(f"calibration {path}: [{name}] lacks {key}")
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise CalibrationError(f"calibration {path}: [{name}] {key} must be a finite number, got {value!r}")
        if rule == "+" and value <= 0 or rule == "0+" and value < 0:
            raise CalibrationError(f"calibration {path}: [{name}] {key} must be {'> 0' if rule == '+' else '>= 0'}, "
                                   f"got {value!r}")


def load_calibration(path: str | Path | None = None) -> Calibration:
    """The calibration, every value checked (type, presence, finite, sign): a bad file is one
    CalibrationError line naming the file, the key and what is wrong."""
    path = Path(path) if path is not None else CALIBRATION_PATH
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise CalibrationError(f"cannot read calibration {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"calibration {path} is malformed: {exc}") from None
    for name in (*REQUIRED_KEYS, "chassis"):
        if name not in data:
            raise CalibrationError(f"calibration {path} lacks section [{name}]")
    for name, table in data.items():
        if name in REQUIRED_KEYS:
            _check_section(path, name, table)
    if not data["control"]["rho1_min"] < 1 or not data["control"]["rho2_min_a"] < data["control"]["rho2_max_a"]:
        raise CalibrationError(f"calibration {path}: [control] needs rho1_min < 1 and rho2_min_a < rho2_max_a")
    return Calibration(data["vehicle"], data["damper"], data["control"], data["lpv_design"], str(path),
                       data["chassis"], data["fdi"])
