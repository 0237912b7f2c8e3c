"""``hil sweep`` (issue 15): SPEC files, rows equal to ``hil run --in-process``, resume, a local
Dask cluster and a separately started one that loses a worker mid-sweep."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.cli import main
from hil.sweep import KEY_COLUMN, load_spec, run_scenario, scenario_key

ISSUE_SPEC = """[grid]
road = ["T2", "iso8608:B"]
fault_corner = ["FL", "RR"]
alpha = [0.2, 0.5]
duration = [3.0]
fault_time = [1.0]
controller = ["ftc"]
"""


def write(tmp_path, text, name="spec.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def read_rows(out):
    with open(Path(out) / "results.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def short_spec(corners, roads=("T2",)):
    return (f"[grid]\nroad = {json.dumps(list(roads))}\nduration = [1.0]\nfault_corner = {json.dumps(list(corners))}\n"
            "alpha = [0.3]\nfault_time = [0.5]\n")


def test_the_issues_spec_is_every_combination(tmp_path):
    scenarios = load_spec(write(tmp_path, ISSUE_SPEC))
    assert len(scenarios) == 8 and len({scenario_key(s) for s in scenarios}) == 8
    assert {(s["road"], s["fault_corner"], s["alpha"]) for s in scenarios} == {
        (r, c, a) for r in ("T2", "iso8608:B") for c in ("FL", "RR") for a in (0.2, 0.5)}


def test_random_draws_are_reproducible_and_within_their_ranges(tmp_path):
    spec = write(tmp_path, '[random]\nn = 20\nseed = 3\nroad = ["T2", "iso8608:C"]\nspeed = {min = 20, max = 60}\n'
                           'alpha = {min = 0.1, max = 0.9}\nfault_corner = "RL"\nduration = 2.0\n'
                           'run_seed = {min = 1, max = 5}\n')
    first, second = load_spec(spec), load_spec(spec)
    assert first == second and len(first) == 20
    assert all(20 <= s["speed"] <= 60 and isinstance(s["speed"], int) for s in first)
    assert all(0.1 <= s["alpha"] <= 0.9 and s["fault_corner"] == "RL" for s in first)
    assert {s["road"] for s in first} == {"T2", "iso8608:C"}
    assert {s["seed"] for s in first} <= {1, 2, 3, 4, 5} and len({s["seed"] for s in first}) > 1  # hil run --seed
    other = write(tmp_path, open(spec).read().replace("seed = 3", "seed = 4"), "other.toml")
    assert load_spec(other) != first


@pytest.mark.parametrize("text, message", [
    ('[grid]\nroad = ["T9"]\n', "unknown road"),
    ('[grid]\nroad = "T2"\n', "non-empty list"),
    ("[grid\n", "not valid TOML"),
    ('[grid]\nroad = ["T2"]\nfault_corner = ["FL"]\nalpha = [1.5]\n', "alpha must be in [0, 1]"),
    ('[grid]\nroad = ["T2"]\nspeeed = [30]\n', "unknown key(s) speeed"),
    ('[random]\nn = 3\nroad = ["T2"]\n', "seed must be an integer"),
    ('[random]\nn = 0\nseed = 1\nroad = ["T2"]\n', "n (the number of draws)"),
    ('[random]\nn = 2\nseed = 1\nroad = ["T2"]\nspeed = {min = 50, max = 20}\n', "a range is"),
    ('[grid]\nroad = ["T2"]\n[random]\nn = 1\nseed = 0\nroad = ["T2"]\n', "exactly one of"),
    ('[grid]\nroad = ["T2", "T2"]\n', "repeat another"),
    ('[grid]\nroad = ["T2"]\ncontroller = ["pid"]\n', "invalid choice"),
])
def test_a_bad_spec_is_one_line_and_exit_2_and_writes_nothing(tmp_path, capsys, text, message):
    out = tmp_path / "out"
    assert main(["sweep", write(tmp_path, text), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_a_bad_flag_is_one_line(tmp_path, capsys):
    spec = write(tmp_path, short_spec(["FL"]))
    assert main(["sweep", spec, "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert main(["sweep", spec, "--out", str(tmp_path / "no" / "such" / "dir")]) == 2
    assert main(["sweep", spec, "--out", str(tmp_path / "o"), "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and "--workers must be >= 1" in lines[0] and "parent directory" in lines[1]
    assert "not with --scheduler" in lines[2] and not (tmp_path / "o").exists()


def test_a_row_is_hil_run_in_process_of_the_same_scenario(tmp_path):
    scenario = {"road": "T2", "duration": 1.5, "fault_corner": "FL", "alpha": 0.2, "fault_time": 0.5,
                "allocation": "chassis", "plant_param": ["ms_kg=2235"]}
    assert main(["run", "--in-process", "--road", "T2", "--duration", "1.5", "--fault-corner", "FL", "--alpha", "0.2",
                 "--fault-time", "0.5", "--allocation", "chassis", "--plant-param", "ms_kg=2235",
                 "--out", str(tmp_path / "run")]) == 0
    expected = json.loads((tmp_path / "run" / "metrics.json").read_text())
    run_scenario({"road": "T1", "duration": 1.0, "allocation": "chassis", "fault_corner": "RR", "alpha": 0.5})
    row = run_scenario(scenario)  # (on the benches of the scenario before: a bench keeps nothing of a run)
    assert row[KEY_COLUMN] == scenario_key(scenario) and row["error"] == ""
    for key, value in expected.items():
        if key not in scenario and key != "wall_s":  # (wall_s: this machine's speed)
            assert row[key] == value, key
    assert row["isolated_corner"] == "FL"


def test_a_local_sweep_writes_its_rows_and_resumes(tmp_path, capsys):
    out = tmp_path / "out"
    spec = write(tmp_path, short_spec(["FL", "RR", "none"]))
    assert main(["sweep", spec, "--out", str(out), "--workers", "2"]) == 0
    rows = read_rows(out)
    assert len(rows) == 3 and len({r[KEY_COLUMN] for r in rows}) == 3
    by_corner = {r["fault_corner"]: r for r in rows}
    assert by_corner["FL"]["isolated_corner"] == "FL" and by_corner["none"]["isolated_corner"] == ""
    expected = run_scenario({"road": "T2", "duration": 1.0, "fault_corner": "RR", "alpha": 0.3, "fault_time": 0.5})
    assert by_corner["RR"]["roll_rms_rad"] == str(expected["roll_rms_rad"])
    summary = (out / "summary.md").read_text()
    assert "| RR | 0.3 | 1 | 1 | 1.00 |" in summary and "| T2 | 1 | 0 |" in summary
    assert all((out / f).stat().st_size > 0 for f in ("isolation.png", "false_alarms.png", "roll.png"))
    capsys.readouterr()
    assert main(["sweep", spec, "--out", str(out)]) == 0  # the same SPEC again: nothing to run
    assert "3 already in" in capsys.readouterr().err and read_rows(out) == rows
    spec = write(tmp_path, short_spec(["FL", "RR", "none", "RL"]))
    assert main(["sweep", spec, "--out", str(out), "--workers", "1"]) == 0  # one more corner: only it runs
    assert "3 already in" in capsys.readouterr().err
    again = read_rows(out)
    assert again[:3] == rows and len(again) == 4 and again[3]["fault_corner"] == "RL"


def test_a_row_cut_short_by_a_crash_is_run_again(tmp_path):
    out = tmp_path / "out"
    spec = write(tmp_path, short_spec(["FL", "RR"]))
    assert main(["sweep", spec, "--out", str(out), "--workers", "1"]) == 0
    rows = read_rows(out)
    text = (out / "results.csv").read_text()
    (out / "results.csv").write_text(text[:-20])  # the last row half written
    assert main(["sweep", spec, "--out", str(out), "--workers", "1"]) == 0
    again = read_rows(out)
    assert len(again) == 2 and {r[KEY_COLUMN] for r in again} == {r[KEY_COLUMN] for r in rows}


def _start(argv, log):
    return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def test_a_sweep_on_a_separate_cluster_survives_a_killed_worker(tmp_path):
    """A Dask scheduler and two workers started on their own (127.0.0.1), the sweep submitted to the
    scheduler; one worker killed (SIGKILL, with its nanny) once rows come in: every scenario has one
    row, none twice, each as in process."""
    dask = str(Path(sys.executable).with_name("dask"))
    scheduler_file = tmp_path / "scheduler.json"
    log = open(tmp_path / "cluster.log", "w")
    processes = [_start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                         "--scheduler-file", str(scheduler_file)], log)]
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists():
            assert time.monotonic() < deadline, (tmp_path / "cluster.log").read_text()
            time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        for _ in range(2):
            processes.append(_start([dask, "worker", "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                                     "--host", "127.0.0.1", "--no-dashboard"], log))
        out = tmp_path / "out"
        spec = write(tmp_path, short_spec(["FL", "FR", "RL", "RR"], roads=("T2", "iso8608:B")))
        sweep = subprocess.Popen([sys.executable, "-m", "hil.cli", "sweep", spec, "--out", str(out),
                                  "--scheduler", address], stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 300
        while not (out / "results.csv").exists() or len(read_rows(out)) < 1:
            assert sweep.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        killed_after = len(read_rows(out))
        os.killpg(processes[1].pid, signal.SIGKILL)
        _, err = sweep.communicate(timeout=300)
        assert sweep.returncode == 0, err
        rows = read_rows(out)
        assert killed_after < 8 and len(rows) == 8 and len({r[KEY_COLUMN] for r in rows}) == 8
        assert all(r["error"] == "" for r in rows)
        one = load_spec(spec)[-1]
        row = next(r for r in rows if r[KEY_COLUMN] == scenario_key(one))
        assert row["roll_rms_rad"] == str(run_scenario(one)["roll_rms_rad"])
    finally:
        for process in processes:
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            process.wait(30)
        log.close()


def test_the_fdi_thresholds_on_a_dask_cluster_are_the_ones_derived_here():
    from dbc.codec import CanCodec
    from ecu.calibration import load_calibration
    from hil.fdi_thresholds import derive
    from hil.sweep import dask_client
    runs = [("iso8608:B", 2.0, 3), ("iso8608:C", 2.0, 4)]
    here = derive(load_calibration(), CanCodec(), runs)
    with dask_client(None, 2) as client:
        there = derive(load_calibration(), CanCodec(), runs, client=client)
    assert there == here and len(here["derived_from"]["max_persistent_fault_free_score"]) == 4


def test_the_fdi_thresholds_bad_flag_is_one_line(tmp_path, capsys):
    from hil.fdi_thresholds import main as thresholds_main
    out = str(tmp_path / "thresholds.json")
    assert thresholds_main([out, "--workers", "0"]) == 2
    assert thresholds_main([out, "--scheduler", "tcp://127.0.0.1:1"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and "--workers must be >= 1" in lines[0] and "cannot reach the Dask scheduler" in lines[1]


def test_a_scenario_that_cannot_run_is_a_row_with_its_error_and_the_header_waits_for_metrics(tmp_path):
    from hil.sweep import ResultsFile
    failed = run_scenario({"road": "T9"})  # (load_spec refuses it; a worker can still meet such errors)
    assert "unknown road" in failed["error"]
    results = ResultsFile(tmp_path / "results.csv")
    results.append(failed, ["road"])
    results.append(run_scenario({"road": "T2", "duration": 0.5}), ["road", "duration"])
    rows = read_rows(tmp_path)
    assert [r["road"] for r in rows] == ["T9", "T2"] and "roll_rms_rad" in rows[0]
    assert "unknown road" in rows[0]["error"] and rows[0]["roll_rms_rad"] == "" and rows[1]["error"] == ""
