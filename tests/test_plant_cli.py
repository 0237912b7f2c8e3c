"""``plant-sim simulate`` as a user runs it: outputs, summary, and one-line errors with exit 2."""

import os
import subprocess
import sys

import numpy as np
import pytest

from plant_sim.trace_csv import read_trace_csv

REQUIRED_COLUMNS = (
    "t,heave_m,roll_rad,pitch_rad,zdef_fl_m,zdef_fr_m,zdef_rl_m,zdef_rr_m,acc_s_fl,acc_s_fr,acc_s_rl,"
    "acc_s_rr,acc_us_fl,acc_us_fr,acc_us_rl,acc_us_rr,force_fl_n,force_fr_n,force_rl_n,force_rr_n"
).split(",")


def plant_sim(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "plant_sim.cli", *args], capture_output=True,
                          text=True, cwd=cwd)


def test_simulate_writes_the_trace_and_prints_a_summary(tmp_path):
    out = tmp_path / "t2.csv"
    result = plant_sim("simulate", "--road", "T2", "--fault-corner", "fl", "--alpha", "0.2",
                       "--fault-time", "1.5", "--current", "1", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "roll RMS" in result.stdout and "heave acc RMS" in result.stdout
    trace = read_trace_csv(str(out))
    for name in REQUIRED_COLUMNS:
        assert name in trace
    assert trace["t"][-1] == pytest.approx(6.0)
    assert np.diff(trace["t"]) == pytest.approx(0.005)
    roll_rms = np.sqrt(np.mean(trace["roll_rad"] ** 2))
    assert f"roll RMS {roll_rms:.6g} rad" in result.stdout
    assert np.all(trace["fdelta_fl_n"][trace["t"] < 1.5] == 0.0)
    assert np.any(trace["fdelta_fl_n"] != 0.0)


def test_plant_param_override_changes_the_run(tmp_path):
    runs = {}
    for label, extra in (("base", []), ("heavy", ["--plant-param", "ms_kg=2500",
                                                  "--plant-param", "ixx_kgm2=1000"])):
        out = tmp_path / f"{label}.csv"
        assert plant_sim("simulate", "--road", "T2", "--duration", "2", *extra, "--out",
                         str(out)).returncode == 0
        runs[label] = read_trace_csv(str(out))["heave_m"]
    assert np.max(np.abs(runs["base"] - runs["heavy"])) > 1e-4


def test_sensor_noise_adds_measured_columns(tmp_path):
    out = tmp_path / "noisy.csv"
    result = plant_sim("simulate", "--road", "T2", "--duration", "2", "--sensor-noise", "acc_us=0.2",
                       "--seed", "4", "--out", str(out))
    assert result.returncode == 0, result.stderr
    trace = read_trace_csv(str(out))
    noise = trace["meas_acc_us_fl"] - trace["acc_us_fl"]
    assert np.std(noise) == pytest.approx(0.2, rel=0.15)
    np.testing.assert_array_equal(trace["meas_zdef_fl_m"], trace["zdef_fl_m"])


BAD_INPUTS = [
    (["--road", "T3"], "unknown road"),
    (["--road", "T1", "--fault-corner", "XY", "--alpha", "0.5"], "unknown corner"),
    (["--road", "T1", "--fault-corner", "FL", "--alpha", "1.5"], "alpha must be in [0, 1]"),
    (["--road", "T1", "--fault-corner", "FL"], "needs --alpha"),
    (["--road", "T1", "--duration", "-2"], "--duration must be > 0"),
    (["--road", "T1", "--speed", "0"], "speed must be > 0"),
    (["--road", "T1", "--speed", "700"], "speed must be <= 655.35 km/h (what VEHICLE_SPEED carries"),
    (["--road", "T1", "--current", "7"], "--current must be in [0, 6.0]"),
    (["--road", "T1", "--plant-param", "bogus=1"], "unknown plant parameter"),
    (["--road", "T1", "--plant-param", "ms_kg=-5"], "ms_kg must be > 0"),
    (["--road", "T1", "--plant-param", "kt_npm=1e15"], "mode too fast to integrate"),  # (a segfault before)
    (["--road", "T1", "--plant-param", "ks_front_npm=1"], "unstable at rest"),
    (["--road", "T1", "--sensor-noise", "acc=1"], "--sensor-noise"),
    (["--road", "T1", "--alpha", "x"], "invalid float value"),
    (["--road", "iso8608:Z"], "class must be one of A..E"),
    (["--road", "T1", "--no-such-flag"], "unrecognized arguments"),
]


@pytest.mark.parametrize("args, message", BAD_INPUTS)
def test_bad_input_is_one_line_exit_2_and_no_file_touched(tmp_path, args, message):
    out = tmp_path / "keep.csv"
    out.write_text("precious\n")
    result = plant_sim("simulate", *args, "--out", str(out))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("plant-sim: error:")
    assert message in lines[0]
    assert out.read_text() == "precious\n"


@pytest.mark.parametrize("content, message", [
    ("t,zr_fl,zr_fr\n0,0,0\n", "lacks column(s) zr_rl, zr_rr"),
    ("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n0.5,0,0,0,0\n0.4,0,0,0,0\n", "t is not increasing"),
    ("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n1,0,NaN,0,0\n", "NaN"),
])
def test_bad_csv_road_on_the_command_line(tmp_path, content, message):
    road = tmp_path / "road.csv"
    road.write_text(content)
    result = plant_sim("simulate", "--road", f"csv:{road}", "--out", str(tmp_path / "o.csv"))
    assert result.returncode == 2
    assert message in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "o.csv").exists()


def test_missing_output_directory_is_reported(tmp_path):
    result = plant_sim("simulate", "--road", "T2", "--out", str(tmp_path / "no" / "x.csv"))
    assert result.returncode == 2 and "does not exist" in result.stderr


def test_no_temporary_files_are_left_behind(tmp_path):
    assert plant_sim("simulate", "--road", "T2", "--duration", "1", "--out",
                     str(tmp_path / "a.csv")).returncode == 0
    assert sorted(os.listdir(tmp_path)) == ["a.csv"]
