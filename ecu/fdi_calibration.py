"""The isolation thresholds the ECUs run with (``ecu/fdi_calibration.json``).

Written by ``python -m hil.fdi_thresholds`` (the bench derives them from fault-free runs); the
ECUs only read them. A missing or damaged file is one clear error (``FdiCalibrationError``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from ecu.fault_isolation import IsolationSettings

FDI_CALIBRATION_PATH = Path(__file__).with_name("fdi_calibration.json")


class FdiCalibrationError(ValueError):
    """An FDI calibration file that cannot be used; the message is one line for the user."""


def load_isolation_settings(path: Path | None = None) -> IsolationSettings:
    path = Path(path or FDI_CALIBRATION_PATH)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise FdiCalibrationError(f"cannot read {path}: {exc.strerror}; run python -m hil.fdi_thresholds") from None
    except json.JSONDecodeError as exc:
        raise FdiCalibrationError(f"{path} is not JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise FdiCalibrationError(f"{path} must hold a JSON object")
    values = []
    for key in ("detect_threshold", "separation_ratio", "persistence"):
        value = data.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise FdiCalibrationError(f"{path}: {key} must be a number > 0, got {value!r}")
        values.append(value)
    if not float(values[2]).is_integer():
        raise FdiCalibrationError(f"{path}: persistence must be a whole number of cycles, got {values[2]!r}")
    return IsolationSettings(float(values[0]), float(values[1]), int(values[2]))
