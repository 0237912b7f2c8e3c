"""candump log lines of every kind, and bus load from the DBC schedule and from logs."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import can
import pytest

from dbc.codec import CanCodec
from hil.busload import (format_report, frame_bits, measured_load, measured_load_per_channel, run_window,
                         schedule_load)
from hil.bus_logger import BusLogger, mcap_complete, mcap_from_log, read_mcap_frames
from hil.candump_log import LogFormatError, format_line, parse_line, read_log
from hil.log_analysis import decode_log

CODEC = CanCodec()


@pytest.mark.parametrize("line, expected", [
    ("(1436509052.249713) vcan0 123#DEADBEEF", dict(can_id=0x123, data=bytes.fromhex("DEADBEEF"))),
    ("(1436509052.249713) can0  101#0011223344556677 R", dict(can_id=0x101, direction="R")),
    ("(1436509052.249713) can1 1F334455#1122 T", dict(can_id=0x1F334455, is_extended=True, direction="T")),
    ("(1436509052.249713123) vcan0 7A0#", dict(can_id=0x7A0, data=b"", timestamp_text="1436509052.249713123")),
    ("(0.000001) vcan0 123#R", dict(is_remote=True, dlc=0)),
    ("(0.000001) vcan0 123#R7", dict(is_remote=True, dlc=7)),
    ("(0.000001) vcan0 123##1112233", dict(is_fd=True, fd_flags=1, data=bytes.fromhex("112233"))),
    ("(0.000001) vcan0 20000080#0000000000000000", dict(is_error=True)),
    ("(0.000001) vcan0 123#1122334455667788_C", dict(dlc=12, data=bytes.fromhex("1122334455667788"))),
    ("(0.000001) vcan0 123#11.22.33", dict(data=bytes.fromhex("112233"))),
])
def test_log_lines_of_every_kind_parse(line, expected):
    frame = parse_line(line, 1)
    for key, value in expected.items():
        assert getattr(frame, key) == value, key


@pytest.mark.parametrize("line, reason", [
    ("(1436509052.2497) vcan0 123#00", "not '(SECONDS.MICROS)"),
    ("vcan0 123#00", "not '(SECONDS.MICROS)"),
    ("(1.000000) vcan0 123", "has no '#'"),
    ("(1.000000) vcan0 1234#00", "not 3 (standard) or 8"),
    ("(1.000000) vcan0 800#00", "above 0x7FF"),
    ("(1.000000) vcan0 123#0", "not whole hex bytes"),
    ("(1.000000) vcan0 123#GG", "not whole hex bytes"),
    ("(1.000000) vcan0 123#001122334455667788", "9 data bytes"),
    ("(1.000000) vcan0 123##", "flags nibble"),
    ("(1.000000) vcan0 123##0112233445566778899", "not a valid FD length"),
    ("(1.000000) vcan0 123#R9", "remote frame length"),
    ("(1.000000) vcan0 123#00_C", "needs 8 data bytes"),
    ("(1.000000) vcan0 123#00 X", "not '(SECONDS.MICROS)"),
])
def test_malformed_lines_are_reported_with_their_number(line, reason):
    with pytest.raises(LogFormatError, match=re.escape(reason)) as info:
        list(read_log(["", "# comment", "(0.000000) vcan0 123#00", line], source="x.log"))
    assert str(info.value).startswith("x.log line 4:")


def test_our_line_format_is_byte_exact_candump_l():
    assert format_line(12.5, "vcan0", 0x101, bytes([0x2E, 0xF0, 0xFF])) == "(0000000012.500000) vcan0 101#2EF0FF"
    assert format_line(1.0, "can0", 0x1ABCDEF, b"", is_extended=True) == "(0000000001.000000) can0 01ABCDEF#"
    assert format_line(1765883104.000001, "vcan0", 0x80, b"\x01") == "(1765883104.000001) vcan0 080#01"
    for line in ("(0000000012.500000) vcan0 101#2EF0FF", "(1436509052.249713) can0 01ABCDEF#"):
        frame = parse_line(line)
        assert format_line(frame.timestamp_s, frame.channel, frame.can_id, frame.data,
                           frame.is_extended) == line


def test_python_can_writer_output_is_read(tmp_path):
    path = tmp_path / "pc.log"
    with can.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for i in range(3):
            writer.on_message_received(can.Message(timestamp=1.0 + i, arbitration_id=0x101 + i,
                                                   is_extended_id=False, data=[i, 2 * i]))
    frames = list(read_log(path.read_text().splitlines()))
    assert [f.can_id for f in frames] == [0x101, 0x102, 0x103] and frames[2].data == bytes([2, 4])


def test_frame_bits_follow_canbusload():
    assert frame_bits(8) == (135, 111) and frame_bits(0) == (55, 47)
    assert frame_bits(8, extended=True) == (160, 131)


def test_schedule_load_from_the_dbc():
    report, events = schedule_load(CODEC, 500_000)
    assert events == []
    rows = {r.name: r for r in report.rows}
    assert rows["PLANT_SENSORS_FL"].frames_per_s == pytest.approx(200.0)
    assert report.percent(rows["PLANT_SENSORS_FL"].worst_bits_per_s) == pytest.approx(5.4)
    assert report.percent(rows["ECU_FL_OUT"].worst_bits_per_s) == pytest.approx(200 * 115 / 5000)
    # independent total: sum of 55 + 10*n bits at 1000/cycle frames/s over every message of the
    # ECUs' network (the DBC's Network attribute, read here with cantools, not the codec)
    def network(m):
        attribute = m.dbc.attributes.get("Network")
        return attribute.definition.choices[attribute.value] if attribute else "Ecu"

    expected = sum((55 + 10 * m.length) * 1000 / m.cycle_time for m in CODEC.database.messages
                   if network(m) == "Ecu")
    assert report.worst_percent == pytest.approx(100 * expected / 500_000)
    assert "TRUTH_BODY" not in rows and report.has_goal
    # the ECUs' bus meets the goal with everything on it; the truth frames ride on the bench's
    assert report.worst_percent <= 50.0
    bench, _ = schedule_load(CODEC, 500_000, "Bench")
    assert {r.name for r in bench.rows} == {"TRUTH_SYNC", "TRUTH_BODY", "TRUTH_FDELTA", "TRUTH_DAMPER_FORCE"}
    assert not bench.has_goal


def test_measured_load_of_a_log_following_the_schedule_matches_the_schedule():
    codec = CanCodec()
    lines = []
    for k in range(2000):  # 10 s of the schedule
        t = k * 0.005
        for info in codec.messages():
            period_cycles = round(info.cycle_time_s / 0.005)
            if k % period_cycles == 0:
                lines.append(format_line(t, "vcan0", info.frame_id, bytes(info.length)))
    report = measured_load(read_log(lines), codec)
    expected = sum(schedule_load(codec, network=n)[0].worst_percent for n in codec.networks())
    assert report.worst_percent == pytest.approx(expected, rel=0.01)


def test_a_bench_log_is_measured_over_its_run_without_the_start_up_before_the_first_sync():
    """As a lockstep log stamps them: a first run's 30 s wait for partners (heartbeats of six
    nodes every 100 ms of wall clock) at the first cycle's time, then 10 s of the schedule, then
    the closing heartbeats. Measured from the first frame it read 3.4 points over the schedule."""
    codec = CanCodec()
    heartbeats = [info for info in codec.messages() if info.name.startswith("HB_")]
    lines, t = [], 100.0
    for _ in range(300):
        for info in heartbeats:
            lines.append(format_line(t, "vcan0", info.frame_id, bytes(info.length)))
            t += 1e-6
    for k in range(2001):  # the sync of cycle 2000 ends the run
        for info in codec.messages():
            if info.network == "Ecu" and (k < 2000 or info.name == "PLANT_SYNC") \
                    and k % round(info.cycle_time_s / 0.005) == 0:
                t = max(100.0 + k * 0.005, t + 1e-6)
                lines.append(format_line(t, "vcan0", info.frame_id, bytes(info.length)))
    for info in heartbeats:
        t += 1e-6
        lines.append(format_line(t, "vcan0", info.frame_id, bytes(info.length)))
    frames = list(read_log(lines))
    schedule = schedule_load(codec)[0].worst_percent
    assert measured_load(frames, codec).worst_percent > schedule + 3
    window = run_window(frames, codec)
    assert window is not None and window[1] - window[0] == pytest.approx(10.0, abs=3e-3)
    (report,) = measured_load_per_channel(frames, codec)
    assert report.worst_percent == pytest.approx(schedule, abs=0.05)
    assert report.outside_run == 300 * len(heartbeats) + len(heartbeats) + 1  # (the closing sync too)
    assert "first to last PLANT_SYNC; 1807 frames outside it not counted" in format_report(report)
    assert run_window(frames[:1800], codec) is None  # no sync: measured from first frame to last


def test_another_cars_log_is_measured_with_its_own_dbc_that_has_no_plant_sync(tmp_path):
    dbc = tmp_path / "car.dbc"
    dbc.write_text('VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: ECM\n\nBO_ 256 ENGINE: 8 ECM\n'
                   ' SG_ Rpm : 0|16@1+ (1,0) [0|65535] "rpm" Vector__XXX\n')
    log = tmp_path / "car.log"
    log.write_text("".join(f"({k * 0.01:.6f}) can0 100#0011223344556677\n" for k in range(3)))
    result = hil("busload", "--dbc", str(dbc), str(log))
    assert result.returncode == 0, result.stderr
    assert "ENGINE" in result.stdout and "over 0.020 s:" in result.stdout and "4.05" in result.stdout


def test_measured_load_per_channel_reports_each_network_and_the_goal_on_the_ecus():
    codec = CanCodec()
    lines = []
    for k in range(2000):
        for info in codec.messages():
            if k % round(info.cycle_time_s / 0.005) == 0:
                channel = "vcan0" if info.network == "Ecu" else "vcan1"
                lines.append(format_line(k * 0.005, channel, info.frame_id, bytes(info.length)))
    ecu, bench = measured_load_per_channel(read_log(lines), codec)
    assert "vcan0" in ecu.source and "Ecu network" in ecu.source and ecu.has_goal
    assert "vcan1" in bench.source and "Bench network" in bench.source and not bench.has_goal
    assert ecu.worst_percent == pytest.approx(schedule_load(codec)[0].worst_percent, rel=0.01)
    assert "goal" in format_report(ecu) and "goal" not in format_report(bench)


def hil(*args):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True)


def test_busload_cli_prints_the_table_and_the_goal_verdict():
    result = hil("busload")
    assert result.returncode == 0
    assert "PLANT_SENSORS_FL" in result.stdout and "total" in result.stdout
    assert "goal <= 50 % worst case" in result.stdout


def test_busload_cli_measures_a_log(tmp_path):
    log = tmp_path / "c.log"
    log.write_text("(0.000000) vcan0 101#0011223344556677\n(0.005000) vcan0 101#0011223344556677\n"
                   "(0.010000) vcan0 7FF#00 R\n")
    result = hil("busload", "--bitrate", "250000", str(log))
    assert result.returncode == 0
    assert "unknown 0x7FF" in result.stdout and "over 0.010 s" in result.stdout


@pytest.mark.parametrize("args, content, message", [
    (["LOG"], "(0.000000) vcan0 101#00\ngarbage\n", "line 2:"),
    (["LOG"], "", "needs frames"),
    (["--bitrate", "0"], None, "--bitrate must be > 0"),
    (["--dbc", "DBC"], None, "malformed"),
    (["missing.log"], None, "no such file"),
])
def test_busload_cli_errors_are_one_line(tmp_path, args, content, message):
    log = tmp_path / "bad.log"
    if content is not None:
        log.write_text(content)
    bad_dbc = tmp_path / "bad.dbc"
    bad_dbc.write_text("nonsense")
    args = [str(log) if a == "LOG" else str(bad_dbc) if a == "DBC" else a for a in args]
    result = hil("busload", *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in result.stderr


def _bench_like_log(cycles: int) -> list[str]:
    """PLANT_SYNC and SUP_CMD frames of ``cycles`` cycles, E2E-protected as the nodes send them."""
    lines = []
    for k in range(cycles):
        for name, signals in (("PLANT_SYNC", {"RunState": 1, "TimingMode": 0}),
                              ("SUP_CMD", {"FtcState": 0, "IsolatedCorner": 0, "CompForceFL": 0, "CompForceFR": 0,
                                           "CompForceRL": 0, "CompForceRR": 0})):
            frame = CODEC.encode(name, signals, raw=True, cycle=k)
            lines.append(format_line(k * 0.005, "vcan0", frame.arbitration_id, bytes(frame.data)))
    return lines


def test_analyze_and_busload_take_a_runs_directory_and_busload_its_mcap(tmp_path):
    """`hil analyze hil_out` and `hil busload hil_out` read the run's candump.log (a directory was
    "no such log file"); busload reads run.mcap as analyze does (it was "not a text candump log")."""
    run = tmp_path / "hil_out"
    run.mkdir()
    (run / "candump.log").write_text("\n".join(_bench_like_log(400)) + "\n")
    mcap_from_log(run / "candump.log", run / "run.mcap", CODEC, {})
    analyzed = hil("analyze", str(run))
    assert analyzed.returncode == 0, analyzed.stderr
    assert analyzed.stdout.startswith(f"{run / 'candump.log'}: 800 frames")
    from_dir, from_mcap = hil("busload", str(run)), hil("busload", str(run / "run.mcap"))
    assert from_dir.returncode == 0 and from_mcap.returncode == 0, from_dir.stderr + from_mcap.stderr
    total = [line for line in from_dir.stdout.splitlines() if line.startswith("total")]
    assert total and total == [line for line in from_mcap.stdout.splitlines() if line.startswith("total")]
    (run / "candump.log").unlink()
    assert hil("analyze", str(run)).stdout.startswith(f"{run / 'run.mcap'}: 800 frames")
    (run / "run.mcap").unlink()
    empty = hil("analyze", str(run))
    assert empty.returncode == 2 and "is a directory without candump.log or run.mcap" in empty.stderr


def test_analyze_survives_a_foreign_frame_and_does_not_believe_it(tmp_path):
    """A SUP_CMD with foreign content (its IsolatedCorner field reads 6, no corner; its CRC is
    wrong): one line in a log never tracebacks, and is not taken as an isolation."""
    lines = _bench_like_log(40)
    lines.insert(41, "(0.100000) vcan0 120#0102030405060708")
    log = tmp_path / "candump.log"
    log.write_text("\n".join(lines) + "\n")
    result = hil("analyze", str(log), "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["isolated_corner"] is None and metrics["false_alarms"] == 0
    assert metrics["e2e_errors"] >= 1


@pytest.mark.parametrize("content", ["(0.000000) vcan0 7FF#00\n(0.005000) vcan0 7FE#0011\n", ""])
def test_analyze_of_a_log_without_a_frame_of_the_dbc_says_so_and_fails(tmp_path, content):
    log = tmp_path / "foreign.log"
    log.write_text(content)
    result = hil("analyze", str(log), "--out", str(tmp_path / "out"))
    assert result.returncode != 0
    assert "nothing to analyse" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_analyze_measures_the_load_at_the_given_bitrate(tmp_path):
    log = tmp_path / "candump.log"
    log.write_text("\n".join(_bench_like_log(40)) + "\n")
    loads = {}
    for bitrate in (500_000, 250_000):
        out = tmp_path / str(bitrate)
        assert hil("analyze", str(log), "--bitrate", str(bitrate), "--out", str(out)).returncode == 0
        loads[bitrate] = json.loads((out / "metrics.json").read_text())["bus_load_percent"]
    assert loads[250_000] == pytest.approx(2 * loads[500_000])
    bad = hil("analyze", str(log), "--bitrate", "-5")
    assert bad.returncode == 2 and "--bitrate must be > 0" in bad.stderr


def test_lockstep_logger_times_bench_frames_by_truth_sync_whichever_bus_is_read_first(tmp_path):
    """The two networks' frames may reach the logger in either order: a truth frame read before
    its cycle's PLANT_SYNC still gets that cycle's time, and the analysis puts it in that cycle."""
    codec = CanCodec()
    logger = BusLogger([(None, "vcan0"), (None, "vcan1")], codec, tmp_path, "sim", {})
    ecu, bench = CanCodec(), CanCodec()
    period = codec.info("PLANT_SYNC").cycle_time_s
    for k in range(4):
        sync = ecu.encode("PLANT_SYNC", {"RunState": 1, "TimingMode": 0}, cycle=k)
        truth = [bench.encode("TRUTH_SYNC", {"Cycle": k}),
                 bench.encode("TRUTH_BODY", {"Roll": 0.001 * k, "Pitch": 0, "HeaveAcc": 0, "Heave": 0})]
        order = ([(f, 1) for f in truth] + [(sync, 0)]) if k % 2 else ([(sync, 0)] + [(f, 1) for f in truth])
        for frame, network in order:
            logger.record(frame, network)
    logger.log.close()
    lines = (tmp_path / "candump.log").read_text().splitlines()
    times = [parse_line(line).timestamp_s - logger.origin_s for line in lines]
    assert times == sorted(times)
    body = codec.info("TRUTH_BODY").frame_id
    body_times = [t for t, line in zip(times, lines) if parse_line(line).can_id == body]
    assert body_times == pytest.approx([k * period for k in range(4)], abs=1e-5)
    assert {parse_line(line).channel for line in lines if parse_line(line).can_id == body} == {"vcan1"}
    decoded = decode_log(lines, codec)
    assert decoded.cycles("TRUTH_BODY").tolist() == [0, 1, 2, 3]
    assert decoded.values("TRUTH_BODY", "Roll") == pytest.approx([0.0, 0.001, 0.002, 0.003])


def _logged_cycles(logger, cycles):
    """Per cycle a PLANT_SYNC and four sensor frames, recorded by ``logger``."""
    plant = CanCodec()
    for k in range(cycles):
        logger.record(plant.encode("PLANT_SYNC", {"RunState": 1, "TimingMode": 0}, cycle=k), 0)
        for corner in ("FL", "FR", "RL", "RR"):
            logger.record(plant.encode(f"PLANT_SENSORS_{corner}", {"AccSprung": 0.01 * (k % 7), "AccUnsprung": 0.0,
                                                                   "SuspDeflection": 0.0, "SuspDeflectionRate": 0.0},
                                       cycle=k), 0)


def _follow(tmp_path, cycles):
    """A log of ``cycles`` cycles and the MCAP follower on it, its pipe still open (a running logger)."""
    logger = BusLogger([(None, "vcan0"), (None, "vcan1")], CanCodec(), tmp_path, "sim", {})
    _logged_cycles(logger, cycles)
    logger.log.close()
    follower = subprocess.Popen([sys.executable, "-m", "hil.mcap_follower", str(tmp_path / "candump.log"),
                                 str(tmp_path / "run.mcap")], stdin=subprocess.PIPE)
    return follower


def _grown(path, size, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < size):
        time.sleep(0.05)
    time.sleep(0.3)  # (the follower has read the whole log by now: it is written in chunks)
    return path.read_bytes()


def test_run_mcap_is_written_while_recording_and_a_killed_logger_leaves_it_readable(tmp_path):
    """Issue 14: the follower puts candump.log into run.mcap in chunks while the logger runs; a copy
    taken then (what a killed machine leaves) reads up to its last complete chunk; when the
    logger's pipe closes (it finished, or was killed) the follower finishes the file: every frame,
    as candump.log has them."""
    follower = _follow(tmp_path, 1200)
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(_grown(tmp_path / "run.mcap", 50_000))
    assert not mcap_complete(killed) and follower.poll() is None
    with open(killed, "rb") as handle:
        partial, complete = read_mcap_frames(handle, str(killed))
    assert not complete and 0 < len(partial) < 6000
    follower.stdin.close()
    assert follower.wait(timeout=60) == 0
    assert mcap_complete(tmp_path / "run.mcap")
    with open(tmp_path / "run.mcap", "rb") as handle:
        frames, complete = read_mcap_frames(handle)
    with open(tmp_path / "candump.log") as handle:
        logged = list(read_log(handle))
    assert complete and len(frames) == len(logged) == 6000
    assert [(f.timestamp_text, f.channel, f.can_id, f.data) for f in frames] == \
        [(f.timestamp_text, f.channel, f.can_id, f.data) for f in logged]
    assert [(f.can_id, f.data) for f in partial] == [(f.can_id, f.data) for f in frames[:len(partial)]]


def test_the_follower_is_idle_priority_while_the_logger_runs(tmp_path):
    """SCHED_IDLE where it can leave it again at the end (root, or RLIMIT_NICE >= 1), else nice 19."""
    from hil.mcap_follower import _can_leave_idle_policy
    follower = _follow(tmp_path, 200)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (tmp_path / "run.mcap").exists():
            time.sleep(0.05)
        expected = os.SCHED_IDLE if _can_leave_idle_policy() else os.SCHED_OTHER
        assert os.sched_getscheduler(follower.pid) == expected
        assert os.getpriority(os.PRIO_PROCESS, follower.pid) == 19
    finally:
        follower.stdin.close()
        assert follower.wait(timeout=60) == 0


def test_the_follower_returns_to_the_loggers_priority_for_the_backlog(tmp_path):
    """Once the logger has gone the follower leaves SCHED_IDLE and nice 19 for the logger's own nice
    value (where the kernel allows: root), so other work cannot starve the end of run.mcap."""
    if os.geteuid() != 0:
        pytest.skip("only root may lower a nice value again")
    follower = _follow(tmp_path, 3000)  # 15 000 frames: about a second of the follower's CPU
    seen = set()
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (tmp_path / "run.mcap").exists():
            time.sleep(0.01)
        seen.add((os.sched_getscheduler(follower.pid), os.getpriority(os.PRIO_PROCESS, follower.pid)))
        follower.stdin.close()
        while follower.poll() is None:
            try:
                seen.add((os.sched_getscheduler(follower.pid), os.getpriority(os.PRIO_PROCESS, follower.pid)))
            except OSError:  # (it has just ended)
                break
            time.sleep(0.005)
    finally:
        follower.stdin.close()
        assert follower.wait(timeout=60) == 0
    assert (os.SCHED_IDLE, 19) in seen and (os.SCHED_OTHER, os.getpriority(os.PRIO_PROCESS, 0)) in seen


def test_a_logger_takes_over_from_a_follower_that_gets_no_cpu(tmp_path):
    """Beside other busy work the follower (nice 19 where it cannot return to the logger's priority)
    could take minutes for run.mcap after the run, and ``hil run`` killed the logger waiting for it
    (exit -9, the run reported failed). The logger stops a follower that gets under a fifth of a core
    over 2 s and rebuilds run.mcap itself: complete, every frame of candump.log."""
    logger = BusLogger([(None, "vcan0"), (None, "vcan1")], CanCodec(), tmp_path, "sim", {})
    logger.start_follower()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (tmp_path / "run.mcap").exists():
        time.sleep(0.02)
    os.kill(logger.follower.pid, signal.SIGSTOP)  # a follower given no CPU
    _logged_cycles(logger, 600)
    logger.close_log()
    start = time.monotonic()
    assert logger.finish_mcap() is True
    assert time.monotonic() - start < 30 and logger.follower.returncode == -signal.SIGKILL
    with open(tmp_path / "run.mcap", "rb") as handle:
        frames, complete = read_mcap_frames(handle)
    with open(tmp_path / "candump.log") as handle:
        logged = list(read_log(handle))
    assert complete and len(frames) == len(logged) == 3000
    assert [(f.timestamp_text, f.can_id, f.data) for f in frames] == [(f.timestamp_text, f.can_id, f.data) for f in logged]


def test_a_logger_waits_for_a_follower_that_works(tmp_path):
    """A follower with CPU to work on a backlog is not stopped: it finishes run.mcap itself."""
    logger = BusLogger([(None, "vcan0"), (None, "vcan1")], CanCodec(), tmp_path, "sim", {})
    logger.start_follower()
    _logged_cycles(logger, 3000)
    logger.close_log()
    assert logger.finish_mcap() is False and logger.follower.returncode == 0
    with open(tmp_path / "run.mcap", "rb") as handle:
        frames, complete = read_mcap_frames(handle)
    assert complete and len(frames) == 15000


def test_the_follower_keeps_lines_written_just_before_the_logger_left(tmp_path):
    """The logger's last lines and its pipe closing can fall between the follower's empty read and
    its look at the pipe; the follower looks first, so an empty read after that is the end."""
    from hil.mcap_follower import follow
    logger = BusLogger([(None, "vcan0"), (None, "vcan1")], CanCodec(), tmp_path, "sim", {})
    _logged_cycles(logger, 10)
    logger.log.flush()
    calls, left = [], []

    def writer_gone():
        calls.append(1)
        if len(calls) == 3:  # the logger writes its last cycles and closes right now
            _logged_cycles(logger, 20)
            logger.log.flush()
            return True
        return len(calls) > 3

    frames = follow(tmp_path / "candump.log", tmp_path / "run.mcap", CanCodec(), {}, writer_gone,
                    lambda: left.append(1))
    logger.log.close()
    assert frames == 150 and left == [1]
    with open(tmp_path / "run.mcap", "rb") as handle:
        assert len(read_mcap_frames(handle)[0]) == 150


def test_analyze_reads_an_unfinished_mcap_and_says_so_and_refuses_a_broken_one(tmp_path):
    follower = _follow(tmp_path, 1200)
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(_grown(tmp_path / "run.mcap", 50_000))
    follower.stdin.close()
    follower.wait(timeout=60)
    result = hil("analyze", str(killed))
    assert result.returncode == 0, result.stderr
    assert "an unfinished MCAP file, read up to its last complete chunk" in result.stdout
    whole = hil("analyze", str(tmp_path / "run.mcap"))
    assert whole.returncode == 0 and "6000 frames on vcan0;" in whole.stdout and "unfinished" not in whole.stdout
    broken = tmp_path / "broken.mcap"
    broken.write_bytes((tmp_path / "run.mcap").read_bytes()[:40])
    result = hil("analyze", str(broken))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [f"hil: error: {broken} is not a readable MCAP file: it breaks "
                                                  "off before its first record"]


def _children(pid):
    with open(f"/proc/{pid}/task/{pid}/children") as handle:
        return [int(p) for p in handle.read().split()]


def test_a_logger_whose_mcap_follower_lags_writes_its_summary_first(tmp_path):
    """Issue 14: the follower runs at the lowest CPU priority; on a busy machine the logger, stopped,
    waited for it longer than ``hil run`` waits (then it was killed and its counts were lost). Now the
    summary is written as soon as candump.log is complete; the logger ends when the follower has
    finished run.mcap."""
    summary, ready = tmp_path / "summary.json", tmp_path / "ready"
    logger = subprocess.Popen([sys.executable, "-m", "hil.cli", "log", "--bus", "virtual:lagging-follower",
                               "--out", str(tmp_path / "out"), "--summary", str(summary), "--ready-file", str(ready)],
                              stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not ready.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        (follower,) = _children(logger.pid)
        os.kill(follower, signal.SIGSTOP)  # a follower given no CPU
        logger.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 60
        while not summary.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert json.loads(summary.read_text())["frames_logged"] == 0
        time.sleep(0.5)
        assert logger.poll() is None  # still waiting for run.mcap
        os.kill(follower, signal.SIGCONT)
        assert logger.wait(timeout=60) == 0, logger.stderr.read()
        assert mcap_complete(tmp_path / "out" / "run.mcap")
    finally:
        logger.kill()
        logger.wait()
