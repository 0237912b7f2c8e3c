"""``hil run --in-process`` and ``hil paper --in-process`` as a user runs them."""

import json
import subprocess
import sys

import pytest

REQUIRED_KEYS = {"roll_rms_rad", "pitch_rms_rad", "heave_acc_rms_mps2", "isolated_corner", "isolation_time_s",
                 "false_alarms", "fault_estimate_rel_rms_error", "max_current_a", "sim_s", "wall_s"}


def hil(*args):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True)


def test_run_writes_metrics_and_isolates_the_leak(tmp_path):
    result = hil("run", "--in-process", "--road", "T2", "--fault-corner", "RR", "--alpha", "0.2",
                 "--fault-time", "1.5", "--controller", "ftc", "--out", str(tmp_path / "r"))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert REQUIRED_KEYS <= set(metrics)
    assert metrics["isolated_corner"] == "RR" and metrics["false_alarms"] == 0
    assert 1.5 <= metrics["isolation_time_s"] <= 1.6
    assert metrics["fault_estimate_rel_rms_error"] < 0.10
    assert (tmp_path / "r" / "trace.csv").read_text().startswith("t,heave_m,roll_rad")
    # against the passive run of the same scenario (measured: roll 0.875, heave acceleration 1.25)
    assert 0.5 < metrics["roll_rms_normalised"] < 0.98 and metrics["heave_acc_rms_normalised"] > 1.0
    assert metrics["verdict"].startswith(f"roll {metrics['roll_rms_normalised']:.2f}x passive: better than passive")
    assert metrics["verdict"] in result.stdout


def test_passive_run_draws_no_current(tmp_path):
    result = hil("run", "--in-process", "--road", "T2", "--controller", "passive", "--out", str(tmp_path / "p"))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "p" / "metrics.json").read_text())
    assert metrics["max_current_a"] == 0.0 and metrics["isolated_corner"] is None
    assert metrics["roll_rms_normalised"] == 1.0 and "as passive" in metrics["verdict"]


def test_a_run_too_short_for_the_road_to_reach_the_car_gives_no_ratio(tmp_path):
    """T2's first bump reaches the front wheels at about 0.5 s: the passive roll RMS is 1.3e-6 rad, a
    tenth of the bus's resolution, so there is nothing to compare (it read 'roll 3.3x passive')."""
    result = hil("run", "--in-process", "--road", "T2", "--duration", "0.5", "--out", str(tmp_path / "s"))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "s" / "metrics.json").read_text())
    assert metrics["roll_rms_normalised"] is None and metrics["verdict"].startswith("no roll figure")


@pytest.mark.parametrize("args, message", [
    (["--road", "T2", "--mode", "warp"], "--mode must be lockstep or realtime"),
    (["--road", "T2", "--bus", "nonsense"], "is not INTERFACE:CHANNEL"),
    (["--road", "T2", "--bus", "socketcan:vcan9"], "vcan9"),
    (["--in-process", "--road", "T9"], "unknown road"),
    (["--in-process", "--road", "T2", "--controller", "pid"], "invalid choice"),
    (["--in-process", "--road", "T2", "--fault-corner", "XL", "--alpha", "0.5"], "unknown corner"),
    (["--in-process", "--road", "T2", "--fault-corner", "FL", "--alpha", "-1"], "alpha must be in [0, 1]"),
    (["--in-process", "--road", "T2", "--ecu-impl", "c"], "not with --in-process"),
    (["--road", "T2", "--ecu-impl", "c", "--float"], "not with --float"),
    (["--road", "T2", "--ecu-impl", "rust"], "invalid choice"),
    # (the compiled in-process loop segfaulted on these, exit -11)
    (["--in-process", "--road", "T2", "--plant-param", "kt_npm=1e15"], "mode too fast to integrate"),
    (["--in-process", "--road", "T2", "--plant-param", "ms_kg=1e-9"], "mode too fast to integrate"),
    (["--road", "T2", "--plant-param", "kt_npm=1e15"], "mode too fast to integrate"),  # (before any process)
])
def test_bad_run_input_is_one_line_exit_2(tmp_path, args, message):
    result = hil("run", *args, "--out", str(tmp_path / "x"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in result.stderr
    assert not (tmp_path / "x").exists()


def test_run_refuses_an_output_path_that_is_a_file(tmp_path):
    target = tmp_path / "file"
    target.write_text("keep")
    result = hil("run", "--in-process", "--road", "T2", "--out", str(target))
    assert result.returncode == 2 and "not a directory" in result.stderr
    assert target.read_text() == "keep"


def test_paper_study_writes_the_table_json_and_figures(tmp_path):
    result = hil("paper", "--in-process", "--out", str(tmp_path / "paper"))
    assert result.returncode == 0, result.stderr
    assert "RMS normalised by the passive suspension" in result.stdout
    data = json.loads((tmp_path / "paper" / "paper.json").read_text())
    t1 = data["results"]["T1"]
    assert t1["passive"]["roll_rms_normalised"] == 1.0
    assert t1["ftc"]["roll_rms_normalised"] < t1["lpv"]["roll_rms_normalised"] < 1.0  # FTC helps on T1
    assert t1["ftc"]["isolated_corner"] == "FL"
    assert t1["ftc_constrained"]["roll_rms_normalised"] < t1["ftc"]["roll_rms_normalised"]
    assert data["results"]["T2"]["lpv_fault_free"]["isolated_corner"] is None
    for test in ("T1", "T2"):  # the chassis law beats the LPV alone, at a lower heave price than eq. (25)
        by_config = data["results"][test]
        assert by_config["ftc_chassis"]["roll_rms_normalised"] < by_config["lpv"]["roll_rms_normalised"]
        assert by_config["ftc_chassis"]["heave_acc_rms_normalised"] < by_config["ftc"]["heave_acc_rms_normalised"]
        assert by_config["ftc_chassis"]["isolated_corner"] == "FL"
        assert by_config["chassis_fault_free"]["isolated_corner"] is None
    t2 = data["results"]["T2"]  # on T2, where the road rolls the car, it alone beats passive by far
    # (on T1 it lands on either side of eq. 25's 0.45: README, "T1 is fragile")
    assert t2["ftc_chassis"]["roll_rms_normalised"] < t2["ftc"]["roll_rms_normalised"]
    assert t2["ftc_chassis"]["roll_rms_normalised"] < 0.8 * t2["ftc_constrained"]["roll_rms_normalised"]
    for name in ("fig3_fault_estimation_T1.png", "fig4_roll_T1.png", "fig5_front_right_T1.png", "fig6_roll_T2.png"):
        assert (tmp_path / "paper" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
