"""ECU data files are validated on load (issue 14 item 7): a bad value is one line naming the file,
the key and what is wrong; a node started on it exits 2 without a traceback."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from ecu.calibration import CALIBRATION_PATH, CalibrationError, load_calibration
from ecu.lpv_controller import CONTROLLERS_PATH, ControllerFileError, load_controllers

ROOT = Path(__file__).resolve().parents[1]


def calibration_with(tmp_path, old: str, new: str) -> Path:
    text = CALIBRATION_PATH.read_text()
    assert old in text
    path = tmp_path / "calibration.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old, new, message", [
    ("ms_kg = 2032.0", 'ms_kg = "abc"', "[vehicle] ms_kg must be a finite number, got 'abc'"),
    ("ms_kg = 2032.0", "ms_kg = nan", "[vehicle] ms_kg must be a finite number, got nan"),
    ("ms_kg = 2032.0", "", "[vehicle] lacks ms_kg"),
    ("kt_npm = 230000.0", "kt_npm = true", "[vehicle] kt_npm must be a finite number, got True"),
    ("imax_a = 6.0", "imax_a = -6.0", "[damper] imax_a must be > 0"),
    ("ts_s = 0.005", "ts_s = inf", "[control] ts_s must be a finite number"),
    ("[lpv_design]", "[lpv_designs]", "lacks section [lpv_design]"),
])
def test_a_bad_calibration_value_is_one_line_naming_the_key(tmp_path, old, new, message):
    path = calibration_with(tmp_path, old, new)
    with pytest.raises(CalibrationError) as error:
        load_calibration(path)
    assert message in str(error.value) and str(path) in str(error.value)


def test_a_corner_on_a_bad_calibration_exits_2_in_one_line(tmp_path):
    path = calibration_with(tmp_path, "ms_kg = 2032.0", 'ms_kg = "abc"')
    done = subprocess.run([sys.executable, "-m", "ecu.corner_process", "--corner", "FL", "--bus", "virtual:x",
                           "--calibration", str(path)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [f"ecu-corner: calibration {path}: [vehicle] ms_kg must be a "
                                                f"finite number, got 'abc'"]


def controllers_with(tmp_path, change) -> Path:
    data = json.loads(CONTROLLERS_PATH.read_text())
    change(data["corners"]["FR"])
    path = tmp_path / "lpv_controllers.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("change, message", [
    (lambda fr: [k["A"].pop() for k in fr["controllers"]], "corner FR: A has shape"),
    (lambda fr: fr["controllers"][2]["A"].pop(), "corner FR: missing or malformed entry"),
    (lambda fr: fr["controllers"][0]["B"][0].__setitem__(0, math.nan), "corner FR: B holds a value that is not finite"),
    (lambda fr: fr.pop("y_scale"), "corner FR: missing or malformed entry"),
    (lambda fr: fr["controllers"][1]["C"][0].__setitem__(0, "x"), "corner FR: missing or malformed entry"),
])
def test_a_malformed_controller_file_is_one_line_naming_the_corner(tmp_path, change, message):
    path = controllers_with(tmp_path, change)
    with pytest.raises(ControllerFileError, match=message):
        load_controllers(load_calibration(), path)


def test_the_stored_files_load():
    controllers = load_controllers(load_calibration())
    assert set(controllers) == {"FL", "FR", "RL", "RR"}
