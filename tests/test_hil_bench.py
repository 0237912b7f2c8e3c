"""HIL tests: the five ECU processes and the plant process over the bus (see hil/pytest_plugin.py).

They run on the embedded bus by default, or on the bus given by --hil-bus (socketcan:vcan0).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import can
import pytest

from dbc.codec import CanCodec
from ecu import corner_ecu, supervisor_ecu
from ecu.calibration import load_calibration
from ecu.fdi_calibration import load_isolation_settings
from hil.bus_run import Bench, frame_accounting
from hil.busload import measured_load, run_window, schedule_load
from hil.candump_log import read_log
from hil.log_analysis import DecodedLog
from hil.scenario import InProcessBench, metrics as in_process_metrics
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

pytestmark = pytest.mark.hil
CODEC = CanCodec()
DBC = Path(__file__).resolve().parents[1] / "dbc" / "suspension.dbc"


def in_process(road, duration, fault, controller="ftc"):
    sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, duration, 0), duration, fault=fault)
    bench = InProcessBench(load_calibration(), CODEC, load_isolation_settings(), controller)
    return in_process_metrics(sim, bench.run(sim))


def payloads_by_sender(lines, skip_prefix="HB_"):
    """Payload sequence of every message but the heartbeats (paced by the wall clock before the
    run, for as long as start-up takes)."""
    sequences = defaultdict(list)
    for frame in read_log(lines):
        info = CODEC.lookup(frame.can_id, frame.is_extended)
        if info is not None and not info.name.startswith(skip_prefix):
            sequences[info.name].append(frame.data)
    return sequences


@pytest.fixture(scope="module")
def t2_run(hil_bus, tmp_path_factory):
    from hil.pytest_plugin import HilBench
    return HilBench(hil_bus, tmp_path_factory).run("--road", "T2", "--fault-corner", "FL", "--alpha", "0.2",
                                                   "--fault-time", "1.5")


def test_t2_over_the_bus_reproduces_the_in_process_run(t2_run):
    assert t2_run.returncode == 0, t2_run.stderr
    bus = t2_run.metrics
    reference = in_process("T2", 6.0, LeakFault("FL", 0.2, 1.5))
    assert abs(bus["roll_rms_rad"] / reference["roll_rms_rad"] - 1) < 0.01
    assert bus["isolated_corner"] == reference["isolated_corner"] == "FL"
    assert bus["isolation_time_s"] == pytest.approx(reference["isolation_time_s"])
    assert abs(bus["fault_estimate_rel_rms_error"] - reference["fault_estimate_rel_rms_error"]) < 0.005
    assert bus["frames_lost"] == 0 and bus["frames_sent"] == bus["frames_logged"] > 10000
    assert bus["e2e_errors"] == 0 and bus["stalls"] == 0
    assert bus["sim_s"] == pytest.approx(6.0)
    for node in ("ECU_FL", "ECU_FR", "ECU_RL", "ECU_RR", "SUPERVISOR", "PLANT"):  # (benchmarks/hil_bench.py)
        cpu_s = json.loads((t2_run.out / "nodes" / f"{node}.json").read_text())["cpu_on_bus_s"]
        assert 0.05 < cpu_s < bus["wall_s"] + 10.0, (node, cpu_s)  # 1 200 cycles stepped; not its start-up
    passive = in_process("T2", 6.0, LeakFault("FL", 0.2, 1.5), "passive")
    assert bus["roll_rms_normalised"] == pytest.approx(bus["roll_rms_rad"] / passive["roll_rms_rad"])
    assert bus["tyre_force_rms_normalised"] is None  # (no tyre force on the bus)
    report = (t2_run.out / "report.md").read_text().splitlines()
    assert report[2] == f"**{bus['verdict']}**" and "worse than passive" in bus["verdict"]  # eq. (25) on T2


def test_t1_over_the_bus_reproduces_the_in_process_run(hil_bench):
    run = hil_bench.run("--road", "T1", "--fault-corner", "FL", "--alpha", "0.5", "--allocation", "constrained")
    assert run.returncode == 0, run.stderr
    reference = in_process("T1", 20.0, LeakFault("FL", 0.5, 0.0))
    bus = run.metrics
    sim = PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), 20.0, fault=LeakFault("FL", 0.5, 0.0))
    constrained_reference = in_process_metrics(sim, InProcessBench(load_calibration(), CODEC, load_isolation_settings(),
                                                                   "ftc", allocation="constrained").run(sim))
    assert abs(bus["roll_rms_rad"] / constrained_reference["roll_rms_rad"] - 1) < 0.01
    assert bus["roll_rms_rad"] < 0.7 * reference["roll_rms_rad"]  # constrained beats eq. (25), as in process
    assert bus["isolated_corner"] == "FL" and bus["false_alarms"] == 0
    assert bus["frames_lost"] == 0 and bus["e2e_errors"] == 0


def test_two_lockstep_runs_give_identical_payloads_per_sender(hil_bench, t2_run):
    again = hil_bench.run("--road", "T2", "--fault-corner", "FL", "--alpha", "0.2", "--fault-time", "1.5")
    assert again.returncode == 0, again.stderr
    first, second = payloads_by_sender(t2_run.log_lines), payloads_by_sender(again.log_lines)
    assert set(first) == set(second) and len(first["ECU_FL_OUT"]) >= 1200
    for name in first:
        assert first[name] == second[name], name


def test_a_lockstep_run_carries_the_heartbeats_of_the_schedule_and_measures_the_schedules_load(t2_run):
    """While the plant's cycles run, each node's heartbeat follows them (100 ms of plant time), not
    the wall clock: 60 per node in a 6 s run at any speed (paced by the wall clock alone, a 20 s
    run at 2.65x real time had 80, not 200), so the load measured over the run is the DBC
    schedule's. A cycle slower than a heartbeat period of wall clock (a stall) may add one by the
    wall clock."""
    frames = list(read_log(t2_run.log_lines))
    window = run_window(frames, CODEC)
    assert window is not None and window[1] - window[0] == pytest.approx(6.0, abs=1e-3)
    heartbeats = Counter(CODEC.lookup(f.can_id).name for f in frames
                         if window[0] <= f.timestamp_s < window[1] and CODEC.lookup(f.can_id).name.startswith("HB_"))
    assert set(heartbeats) == {f"HB_{node}" for node in ("PLANT", "ECU_FL", "ECU_FR", "ECU_RL", "ECU_RR",
                                                          "SUPERVISOR")}
    assert all(60 <= n <= 63 for n in heartbeats.values()), heartbeats
    ecu_frames = [f for f in frames if CODEC.lookup(f.can_id).network == "Ecu"]
    measured = measured_load(ecu_frames, CODEC, window=window)
    assert measured.worst_percent == pytest.approx(schedule_load(CODEC)[0].worst_percent, abs=0.05)
    assert measured.outside_run > 0  # (the heartbeats of the wait for partners, and the closing ones)


def test_the_in_process_run_is_the_bus_run_frame_for_frame(t2_run):
    """Setpoints and estimates of every corner over the bus equal the in-process bench's, cycle by cycle."""
    sim = PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), 6.0, fault=LeakFault("FL", 0.2, 1.5))
    result = InProcessBench(load_calibration(), CODEC, load_isolation_settings(), "ftc").run(sim)
    sequences = payloads_by_sender(t2_run.log_lines)
    for i, corner in enumerate(("FL", "FR", "RL", "RR")):
        frames = sequences[f"ECU_{corner}_OUT"][:sim.n_periods]
        decoded = [CODEC.decode(CODEC.info(f"ECU_{corner}_OUT").frame_id, data, raw=True)[1] for data in frames]
        assert [d["CurrentSetpoint"] for d in decoded] == result.setpoints_raw[:sim.n_periods, i].tolist()


@pytest.mark.parametrize("road, alpha, onset_s", [("T2", 0.2, 1.5), ("T1", 0.5, 0.0)])
def test_the_chassis_law_over_the_bus_is_the_in_process_run_frame_for_frame(hil_bench, road, alpha, onset_s):
    """--allocation chassis: every corner's setpoint and every SUP_CMD equal the in-process bench's.
    On T2 (a road with roll) the level-road schedule stays off and the rough-road schedule moves
    the cost during the bumps; on T1's first 6 s the level-road schedule takes over the roll filter
    and, with the leak isolated, the level-road weights (from about 1.6 s on)."""
    run = hil_bench.run("--road", road, "--duration", "6", "--fault-corner", "FL", "--alpha", str(alpha),
                        "--fault-time", str(onset_s), "--allocation", "chassis")
    assert run.returncode == 0, run.stderr
    assert run.metrics["lockstep_inputs_missing"] == {}, run.stderr
    sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 0), 6.0, fault=LeakFault("FL", alpha, onset_s))
    result = InProcessBench(load_calibration(), CODEC, load_isolation_settings(), "ftc", allocation="chassis").run(sim)
    sequences = payloads_by_sender(run.log_lines)
    for i, corner in enumerate(("FL", "FR", "RL", "RR")):
        frames = sequences[f"ECU_{corner}_OUT"][:sim.n_periods]
        decoded = [CODEC.decode(CODEC.info(f"ECU_{corner}_OUT").frame_id, data, raw=True)[1] for data in frames]
        assert [d["CurrentSetpoint"] for d in decoded] == result.setpoints_raw[:sim.n_periods, i].tolist(), \
            f"lockstep inputs missing: {run.metrics.get('lockstep_inputs_missing')}"
    message = CODEC.database.get_message_by_name("SUP_CMD")
    states = {str(message.decode(data)["FtcState"]) for data in sequences["SUP_CMD"]}
    assert states == {"CHASSIS_CONTROL"}
    assert run.metrics["isolated_corner"] == result.isolated_corner == "FL"
    assert run.metrics["frames_lost"] == 0 and run.metrics["e2e_errors"] == 0


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
@pytest.mark.parametrize("allocation", ["paper", "constrained", "chassis"])
def test_the_generated_c_ecus_over_the_bus_are_the_python_run_frame_for_frame(hil_bench, allocation):
    """--ecu-impl c (issue 16): the four corner ECUs and the supervisor step the generated C
    (ecu-corner --impl c, ecu-supervisor --impl c; the chassis law in float32); every ECU_xx_OUT
    field and every SUP_CMD of every cycle equal the in-process bench's Python steps, T2 with the FL
    leak (the corner's eq. 29 or chassis current, FDI, loss ratio; the supervisor's isolation and
    its allocation)."""
    run = hil_bench.run("--road", "T2", "--fault-corner", "FL", "--alpha", "0.2", "--fault-time", "1.5",
                        "--allocation", allocation, "--ecu-impl", "c")
    assert run.returncode == 0, run.stderr
    assert run.metrics["lockstep_inputs_missing"] == {}, run.stderr
    for node in ("ECU_FL", "ECU_FR", "ECU_RL", "ECU_RR", "SUPERVISOR"):  # which processes ran the C step
        assert json.loads((run.out / "nodes" / f"{node}.json").read_text())["impl"] == "c", node
    sim = PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), 6.0, fault=LeakFault("FL", 0.2, 1.5))
    bench = InProcessBench(load_calibration(), CODEC, load_isolation_settings(), "ftc", allocation=allocation,
                           compiled=False)  # the stepwise loop: its step functions are recorded
    expected = {corner: [] for corner in ("FL", "FR", "RL", "RR")}
    real_step = corner_ecu.corner_step

    def recording_step(config, *args):
        state, out = real_step(config, *args)
        expected[config.corner].append({"CornerMode": out.mode, "CurrentSetpoint": out.setpoint_raw,
                                        "FaultEstimate": out.fault_estimate_raw, "ResidualNorm": out.residual_norm_raw})
        return state, out

    supervisor_commands = []
    real_supervisor_step = supervisor_ecu.supervisor_step

    def recording_supervisor_step(*args, **kwargs):
        state, out = real_supervisor_step(*args, **kwargs)
        supervisor_commands.append(out.command)
        return state, out

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(corner_ecu, "corner_step", recording_step)
        patch.setattr(supervisor_ecu, "supervisor_step", recording_supervisor_step)
        result = bench.run(sim)
    sequences = payloads_by_sender(run.log_lines)
    for corner in ("FL", "FR", "RL", "RR"):
        frames = sequences[f"ECU_{corner}_OUT"][:sim.n_periods]
        decoded = [CODEC.decode(CODEC.info(f"ECU_{corner}_OUT").frame_id, data, raw=True)[1] for data in frames]
        fields = [{name: d[name] for name in expected[corner][0]} for d in decoded]
        assert fields == expected[corner][:sim.n_periods], corner
    commands = [CODEC.decode(CODEC.info("SUP_CMD").frame_id, data, raw=True)[1]
                for data in sequences["SUP_CMD"][:sim.n_periods - 1]]
    sent = [(c["FtcState"], c["IsolatedCorner"], tuple(c[f"CompForce{x}"] for x in ("FL", "FR", "RL", "RR")))
            for c in commands]
    assert sent == [(c.ftc_state, c.isolated_corner, tuple(c.compensation_force_raw))
                    for c in supervisor_commands[:sim.n_periods - 1]]
    assert run.metrics["isolated_corner"] == result.isolated_corner == "FL"
    assert run.metrics["frames_lost"] == 0 and run.metrics["e2e_errors"] == 0


@pytest.mark.parametrize("corner", ["FL", "FR", "RL", "RR"])
def test_isolation_picks_the_leaking_corner(hil_bench, corner):
    run = hil_bench.run("--road", "T2", "--duration", "3", "--fault-corner", corner, "--alpha", "0.2",
                        "--fault-time", "1.5")
    assert run.returncode == 0, run.stderr
    assert run.metrics["isolated_corner"] == corner
    assert 1.5 <= run.metrics["isolation_time_s"] < 1.6
    assert run.metrics["false_alarms"] == 0


def test_fault_free_run_raises_no_alarm(hil_bench):
    run = hil_bench.run("--road", "iso8608:C", "--duration", "4", "--seed", "11")
    assert run.returncode == 0, run.stderr
    assert run.metrics["isolated_corner"] is None and run.metrics["false_alarms"] == 0
    assert run.metrics["max_current_a"] > 0.5  # the LPV corners were running


def test_logs_decode_with_cantools_python_can_and_mcap(t2_run):
    log = t2_run.out / "candump.log"
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DBC)], stdin=open(log),
                             capture_output=True, text=True, timeout=300)
    assert decoded.returncode == 0, decoded.stderr
    assert "PLANT_SENSORS_FL(" in decoded.stdout and "SuspDeflection:" in decoded.stdout
    assert "SUP_CMD(" in decoded.stdout and "IsolatedCorner: FL" in decoded.stdout
    frames = list(can.CanutilsLogReader(str(log)))
    assert len(frames) == t2_run.metrics["frames_logged"]
    assert all(a.timestamp < b.timestamp for a, b in zip(frames, frames[1:]))
    from mcap.reader import make_reader
    with open(t2_run.out / "run.mcap", "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        topics = {c.topic: c.id for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        attachments = list(reader.iter_attachments())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert counts[topics["/can/raw"]] == t2_run.metrics["frames_logged"]
    assert counts[topics["/can/ECU_FL_OUT"]] == len(payloads_by_sender(t2_run.log_lines)["ECU_FL_OUT"])
    assert attachments[0].name == "suspension.dbc" and attachments[0].data == DBC.read_bytes()
    assert metadata["run_settings"]["road"] == "T2"


def test_mcap_schemas_carry_units_and_labels_and_events_mark_the_timeline(t2_run):
    from mcap.reader import make_reader
    with open(t2_run.out / "run.mcap", "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
        events = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=["/events"])]
        sup = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/can/SUP_CMD"])]
        origin_s = float({m.name: m.metadata for m in reader.iter_metadata()}["run_settings"]["time_origin_unix_s"])
    acc = schemas["PLANT_SENSORS_FL"]["properties"]["AccSprung"]
    assert acc["x-unit"] == "m/s^2" and "resolution 0.016" in acc["description"]
    ftc = schemas["SUP_CMD"]["properties"]["FtcStateName"]
    assert "COMPENSATING" in ftc["enum"] and "CHASSIS_CONTROL" in ftc["enum"]
    assert sup[-1]["IsolatedCornerName"] == "FL"
    texts = [e["text"] for _, e in events]
    assert "SUP_CMD.IsolatedCorner: NONE -> FL" in texts
    assert "leak onset (truth): FL" in texts
    times = {e["text"]: t / 1e9 - origin_s for t, e in events}
    assert times["leak onset (truth): FL"] == pytest.approx(1.5, abs=0.011)  # truth every 10 ms
    assert times["SUP_CMD.IsolatedCorner: NONE -> FL"] == pytest.approx(t2_run.metrics["isolation_time_s"], abs=0.006)


@pytest.mark.skipif(shutil.which("log2asc") is None or shutil.which("asc2log") is None,
                    reason="can-utils (log2asc, asc2log) not installed")
def test_can_utils_round_trip_a_lockstep_log(t2_run, tmp_path):
    """Lockstep timestamps are the run's Unix start + simulation time: log2asc writes one header and
    asc2log gives back every frame at the same time from the start (it dates the file itself)."""
    log = t2_run.out / "candump.log"
    channels = sorted({f.channel for f in read_log(log.read_text().splitlines())})  # the ECUs' and the bench's
    assert len(channels) == 2
    asc, back = tmp_path / "run.asc", tmp_path / "back.log"
    subprocess.run(["log2asc", "-I", str(log), "-O", str(asc), *channels], capture_output=True, text=True, check=True)
    assert sum(line.startswith("date ") for line in asc.read_text().splitlines()) == 1
    subprocess.run(["asc2log", "-I", str(asc), "-O", str(back)], capture_output=True, text=True, check=True)
    original, returned = list(read_log(log.read_text().splitlines())), list(read_log(back.read_text().splitlines()))
    assert [(f.can_id, f.data) for f in returned] == [(f.can_id, f.data) for f in original]
    start_a, start_b = original[0].timestamp_s, returned[0].timestamp_s
    assert max(abs((a.timestamp_s - start_a) - (b.timestamp_s - start_b)) for a, b in zip(original, returned)) < 2e-6


def test_hil_analyze_alone_reproduces_the_runs_metrics(t2_run, tmp_path):
    done = subprocess.run([sys.executable, "-m", "hil.cli", "analyze", str(t2_run.out / "candump.log"),
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    again = json.loads((tmp_path / "metrics.json").read_text())
    for key, value in again.items():
        if key in t2_run.metrics and key not in ("frames_in_log",):
            assert t2_run.metrics[key] == value, key
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["currents.png", "fault_estimates.png", "forces.png",
                                                              "residuals.png", "roll.png"]
    # the same from run.mcap (written while recording, finished at the end)
    done = subprocess.run([sys.executable, "-m", "hil.cli", "analyze", str(t2_run.out / "run.mcap"),
                           "--out", str(tmp_path / "mcap")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "unfinished" not in done.stdout, done.stderr
    assert json.loads((tmp_path / "mcap" / "metrics.json").read_text()) == again


def test_analysis_believes_only_frames_the_receivers_accept(t2_run, tmp_path):
    """Issue 14: rogue SUP_CMD frames naming FR isolated (one with a bad CRC, one with a valid CRC
    but a future cycle's counter), put into the log at 0.5 s, long before the FL leak: the analysis
    rejects them as every ECU did, so they never become an isolation or a false alarm."""
    from cantools.autosar.end_to_end import compute_profile2_crc
    from hil.candump_log import format_line

    lines = (t2_run.out / "candump.log").read_text().splitlines(keepends=True)
    info = CODEC.info("SUP_CMD")
    message = CODEC.database.get_message_by_name("SUP_CMD")
    fr = {v: k for k, v in CODEC.signals("SUP_CMD")[[s.name for s in CODEC.signals("SUP_CMD")].index(
        "IsolatedCorner")].choices.items()}["FR"]
    start = float(lines[0][1:18])
    at = next(i for i, line in enumerate(lines) if float(line[1:18]) >= start + 0.5)
    channel = lines[at].split()[1]
    rogue = []
    for counter, damage in ((0, True), (9, False)):
        raw = {sig.name: 0 for sig in message.signals}
        raw.update({"IsolatedCorner": fr, "FtcState": 1, "Counter": counter})
        data = bytearray(message.encode(raw, scaling=False, strict=False))
        data[0] = compute_profile2_crc(bytes(data), info.e2e_data_id) ^ (0xFF if damage else 0)
        rogue.append(format_line(float(lines[at][1:18]), channel, info.frame_id, bytes(data), False) + "\n")
    log = tmp_path / "candump.log"
    log.write_text("".join(lines[:at] + rogue + lines[at:]))
    done = subprocess.run([sys.executable, "-m", "hil.cli", "analyze", str(log), "--out", str(tmp_path / "a")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    again = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert again["isolated_corner"] == "FL" and again["false_alarms"] == 0
    assert again["isolation_time_s"] == t2_run.metrics["isolation_time_s"]
    assert again["crc_errors"] == 1 and again["wrong_sequence"] >= 1


def _frames_until(bus_spec, done, timeout_s=120.0):
    """Frames on the bus until ``done(frames)`` is true (or the timeout)."""
    from dbc.bus import open_bus
    bus = open_bus(bus_spec)
    frames = []
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline and not done(frames):
            frame = bus.recv(0.05)
            if frame is not None:
                frames.append(frame)
    finally:
        bus.shutdown()
    return frames


def _decoded(frames, name):
    frame_id = CODEC.info(name).frame_id
    return [CODEC.decode(frame_id, f.data, raw=True)[1] for f in frames if f.arbitration_id == frame_id]


def test_a_corner_started_alone_waits_and_reports_its_partners_missing(hil_bench):
    node = hil_bench.start_node("corner", "--corner", "RL")
    frames = _frames_until(hil_bench.bus, lambda f: len(_decoded(f, "HB_ECU_RL")) >= 12)  # 1.2 s of heartbeats
    heartbeats = _decoded(frames, "HB_ECU_RL")
    assert len(heartbeats) >= 12, "no heartbeats from the corner"
    assert heartbeats[-1]["NodeState"] == 1  # WAITING
    assert heartbeats[-1]["TimeoutMask"] == 0b111111 & ~(1 << 3)  # all partners but itself
    assert not _decoded(frames, "ECU_RL_OUT")  # no setpoint without sensors
    node.terminate()
    out, err = node.communicate(timeout=30)
    assert node.returncode == 0 and "Traceback" not in err


def test_supervisor_and_plant_started_alone_send_no_control_frames(hil_bench):
    supervisor = hil_bench.start_node("supervisor")
    plant = hil_bench.start_node("plant", "--road", "T2", "--start-timeout", "2")
    frames = _frames_until(hil_bench.bus, lambda f: plant.poll() is not None, timeout_s=300)
    assert supervisor.poll() is None  # still waiting
    assert _decoded(frames, "HB_SUPERVISOR") and _decoded(frames, "HB_PLANT")
    assert not _decoded(frames, "SUP_CMD") and not _decoded(frames, "PLANT_SENSORS_FL")
    assert _decoded(frames, "HB_PLANT")[-1]["TimeoutMask"] & 0b011110 == 0b011110  # no corner heard
    _, err = plant.communicate(timeout=30)
    assert plant.returncode == 4 and "partners missing" in err and "ECU_FL" in err
    assert len(err.strip().splitlines()[-1]) < 200 and "Traceback" not in err


def test_bad_flags_give_one_line_errors(hil_bench):
    for kind, flags, text in (("corner", ["--corner", "XX"], "unknown corner"),
                              ("supervisor", ["--allocation", "magic"], "unknown allocation"),
                              ("plant", ["--road", "T2", "--mode", "warp"], "--mode")):
        node = hil_bench.start_node(kind, *flags)
        _, err = node.communicate(timeout=180)
        assert node.returncode == 2 and text in err and len(err.strip().splitlines()) == 1, err


def test_a_corner_killed_and_restarted_mid_run_rejoins(hil_bench, tmp_path):
    bench = Bench(tmp_path)
    try:
        for corner in ("FL", "FR", "RL", "RR"):
            bench.start(corner, [sys.executable, "-m", "ecu.corner_process", "--corner", corner, "--bus", hil_bench.bus])
        bench.start("SUP", [sys.executable, "-m", "ecu.supervisor_process", "--bus", hil_bench.bus])
        summary = tmp_path / "nodes" / "PLANT.json"  # (the bench gives each node its --summary)
        plant = bench.start("PLANT", [sys.executable, "-m", "plant_sim.cli", "run", "--road", "iso8608:B", "--duration", "30",
                                      "--bus", hil_bench.bus, "--start-timeout", "60", "--stall-timeout", "0.5"])
        listener = _Listener(hil_bench.bus)
        deadline = time.monotonic() + 600
        while listener.count("ECU_RL_OUT") < 300 and time.monotonic() < deadline:
            listener.poll(0.1)
        bench.processes["RL"].kill()
        bench.processes["RL"].wait()
        killed_at = listener.count("ECU_RL_OUT")
        for _ in range(20):
            listener.poll(0.05)
        bench.start("RL", [sys.executable, "-m", "ecu.corner_process", "--corner", "RL", "--bus", hil_bench.bus])
        while plant.poll() is None and time.monotonic() < deadline and listener.count("ECU_RL_OUT") < killed_at + 400:
            listener.poll(0.1)
        rejoined_by = listener.count("ECU_FL_OUT")
        plant.wait(max(deadline - time.monotonic(), 60))
        listener.drain()
        assert plant.returncode == 0
        data = json.loads(summary.read_text())
        assert data["completed"] and data["stalls"] >= 1
        rl = listener.decoded("ECU_RL_OUT")
        assert len(rl) >= killed_at + 400 and rejoined_by < 6000  # it answers again after the restart
        # after rejoining, each of its frames answers the cycle whose sensors came last (same counter)
        sensors_id, out_id = CODEC.info("PLANT_SENSORS_RL").frame_id, CODEC.info("ECU_RL_OUT").frame_id
        last_sensor, answers, matching = None, 0, 0
        for frame in listener.frames:
            if frame.arbitration_id == sensors_id:
                last_sensor = CODEC.decode(sensors_id, frame.data, raw=True)[1]["Counter"]
            elif frame.arbitration_id == out_id:
                answers += 1
                if answers > killed_at + 50:
                    matching += CODEC.decode(out_id, frame.data, raw=True)[1]["Counter"] == last_sensor
        assert matching >= 0.99 * (answers - killed_at - 50)
    finally:
        bench.stop()


class _Listener:
    def __init__(self, spec):
        from dbc.bus import open_bus
        self.bus = open_bus(spec)
        self.frames = []

    def poll(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            frame = self.bus.recv(0.02)
            if frame is not None:
                self.frames.append(frame)

    def drain(self):
        self.poll(0.5)
        self.bus.shutdown()

    def count(self, name):
        frame_id = CODEC.info(name).frame_id
        return sum(1 for f in self.frames if f.arbitration_id == frame_id)

    def decoded(self, name):
        return _decoded(self.frames, name)


def test_realtime_mode_reports_deadline_misses_and_jitter(hil_bench):
    # (ISO C for 10 s, the leak at 5 s: the run in which User-Mode Linux raised its false alarms)
    run = hil_bench.run("--road", "iso8608:C", "--duration", "10", "--fault-corner", "RR", "--alpha", "0.2",
                        "--fault-time", "5", "--mode", "realtime")
    assert run.returncode == 0, run.stderr
    m = run.metrics
    setpoints = 4 * 2000
    assert m["mode"] == "realtime" and m["frames_lost"] == 0 and m["sim_s"] == pytest.approx(10.0)
    assert isinstance(m["deadline_misses"], int) and 0 <= m["deadline_misses"] <= setpoints
    assert 0.0 <= m["jitter_p50_ms"] <= m["jitter_p99_ms"]
    assert m["rtf"] <= 1.02  # paced by the wall clock, never ahead of it
    if m["deadline_misses"] < 0.05 * setpoints:  # a machine fast enough for 200 Hz
        assert m["rtf"] > 0.95 and m["isolated_corner"] == "RR"
    # at any speed no false alarm: every node takes the same frames (judged on their arrival, none
    # lost at a receiver), so the supervisor's FDI knows the currents the plant applied (in User-Mode
    # Linux at 0.3x real time, judged on reading or with SocketCAN's default receive buffers, it
    # isolated another corner than the leaking one, or before the leak, in each of 6 runs)
    assert m["false_alarms"] == 0 and m["isolated_corner"] in (None, "RR"), m


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def test_sigterm_to_hil_run_stops_every_process_it_started(hil_bench, tmp_path):
    out = tmp_path / "terminated"
    run = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--road", "T1", "--bus", hil_bench.bus,
                            "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline, plant_log = time.monotonic() + 300, out / "nodes" / "PLANT.log"
        while not (plant_log.exists() and "simulated" in plant_log.read_text(errors="replace")):  # running
            assert run.poll() is None and time.monotonic() < deadline, run.communicate()[1]
            time.sleep(0.2)
        assert len(_processes_mentioning(str(out))) >= 6  # logger, 4 corners, supervisor, plant
        run.terminate()
        _, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err
    assert _processes_mentioning(str(out)) == []


def test_a_dead_hub_is_named_as_the_hub_and_the_run_ends_cleanly(hil_bench, tmp_path):
    """The run's own embedded bus (``--bus embedded``-less auto, where vcan is absent) killed mid-run:
    exit 3, the hub named (not "ECU_RR exited with code 3"), the files still written."""
    if not hil_bench.bus.startswith("embedded"):
        pytest.skip("the run's own hub exists only on the embedded bus")
    out = tmp_path / "hub"
    run = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--road", "T2", "--duration", "4", "--bus", "auto",
                            "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline, plant_log = time.monotonic() + 300, out / "nodes" / "PLANT.log"
        while not (plant_log.exists() and "1." in plant_log.read_text(errors="replace")):  # >= 1 s simulated
            assert run.poll() is None and time.monotonic() < deadline, run.communicate()[1]
            time.sleep(0.1)
        hubs = [pid for pid in _processes_mentioning("dbc.embedded_bus --port 0")
                if Path(f"/proc/{pid}/stat").read_text().split()[3] == str(run.pid)]
        assert len(hubs) == 1
        os.kill(hubs[0], signal.SIGKILL)
        _, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 3, err
    assert "the embedded bus (hub) was killed by SIGKILL" in err and "Traceback" not in err
    failures = json.loads((out / "metrics.json").read_text())["node_failures"]
    assert failures[0]["node"] == "HUB"
    assert (out / "report.md").exists() and (out / "run.mcap").exists()
    assert _processes_mentioning(str(out)) == []


def test_a_run_into_a_used_directory_does_not_inherit_the_previous_runs_files(tmp_path):
    """A previous run's run.mcap (kept when this run's logger died, it passed for this run's) and
    its node summaries (a restarted node's ECU_RL.1.json was counted) are removed at the start."""
    (tmp_path / "nodes").mkdir()
    stale = [tmp_path / "run.mcap", tmp_path / "run.mcap.tmp", tmp_path / "nodes" / "ECU_RL.1.json",
             tmp_path / "nodes" / "ECU_RL.1.log"]
    for path in stale:
        path.write_text("old run")
    (tmp_path / "keep.txt").write_text("the user's")
    Bench(tmp_path)
    assert not any(path.exists() for path in stale) and (tmp_path / "keep.txt").exists()


def test_the_frames_each_node_lost_at_its_receive_buffer_are_in_the_accounting():
    """SocketCAN nodes report their kernel drops (``frames_dropped_by_kernel``); on a bus without
    that count (the embedded one) there is none to report."""
    decoded = DecodedLog()
    summaries = {"PLANT": {"frames_sent": 0, "frames_dropped_by_kernel": 0},
                 "SUPERVISOR": {"frames_sent": 0, "frames_dropped_by_kernel": 72}, "ECU_FL": {"frames_sent": 0}}
    accounting = frame_accounting(summaries, ["PLANT", "SUPERVISOR", "ECU_FL"], decoded, {})
    assert accounting["frames_dropped_at_nodes"] == {"PLANT": 0, "SUPERVISOR": 72}
    embedded = {n: {"frames_sent": 0} for n in summaries}
    assert frame_accounting(embedded, list(embedded), decoded, {})["frames_dropped_at_nodes"] is None
