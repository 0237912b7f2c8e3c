"""The node loops themselves (corner, supervisor, plant), in threads of this process on python-can's
``virtual`` bus: no subprocess, no hub. The HIL suite runs the same loops as processes."""

import itertools
import threading
import time

import can
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc

from dbc.codec import CanCodec, RxCounts, RxMonitor
from dbc.embedded_bus import EmbeddedBusClient, EmbeddedBusServer
from dbc.node_runtime import RECEIVE_BATCH, STATE_DEGRADED, AppliedSetpoints, NodeShell
from ecu import generated_c, corner_process, supervisor_process
from ecu.bus_inputs import SensorCycleTracker
from ecu.calibration import CORNERS, load_calibration
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench
from plant_sim.bench_process import PlantNode
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

_names = itertools.count()


class Nodes:
    """ECU nodes looping in threads on one virtual bus until ``stop()``."""

    def __init__(self, corners=CORNERS, supervisor=True, allocation="paper", timeout_scale=1.0):
        self.bus = f"virtual:node-loops-{next(_names)}"
        scale = ["--timeout-scale", str(timeout_scale)]
        self.corners = {c: corner_process.CornerNode(corner_process.parse_args(["--corner", c, "--bus", self.bus,
                                                                                *scale]))
                        for c in corners}
        self.supervisor = (supervisor_process.SupervisorNode(supervisor_process.parse_args(
            ["--bus", self.bus, "--allocation", allocation, *scale])) if supervisor else None)
        self.threads = []
        for node in [*self.corners.values(), *([self.supervisor] if self.supervisor else [])]:
            self.start(node)

    def start(self, node):
        thread = threading.Thread(target=node.loop, daemon=True)
        thread.start()
        self.threads.append((node, thread))

    def stop(self, node=None):
        for each, thread in self.threads:
            if node is None or each is node:
                each.shell.stop_requested = True
                thread.join(10.0)
                assert not thread.is_alive()


def simulation(duration_s=2.0, fault=LeakFault("FL", 0.2, 1.0)):
    return PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), duration_s, fault=fault)


def make_plant(nodes, sim, stall_timeout_s=1.0, timeout_scale=1.0):
    return PlantNode(sim, nodes.bus, "lockstep", stall_timeout_s=stall_timeout_s, start_timeout_s=30.0,
                     timeout_scale=timeout_scale)


def run_plant(nodes, sim, plant=None):
    plant = plant or make_plant(nodes, sim)
    try:
        summary = plant.run()
    finally:
        plant.shell.close()
    return plant, summary


def run_plant_meanwhile(nodes, sim, plant, action):
    """Run the plant while ``action`` (a disturbance watching ``plant.cycle``) runs in a thread;
    every node is stopped at the end."""
    helper = threading.Thread(target=action, daemon=True)
    helper.start()
    try:
        return run_plant(nodes, sim, plant)
    finally:
        helper.join(30.0)
        nodes.stop()


def wait_for(condition, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_lockstep_in_threads_is_the_in_process_bench_frame_for_frame():
    nodes = Nodes()
    try:
        plant, summary = run_plant(nodes, simulation())
    finally:
        nodes.stop()
    assert summary["completed"] and summary["stalls"] == 0
    reference = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc").run(simulation())
    expected = reference.setpoints_raw[:simulation().n_periods]
    differ = np.flatnonzero((plant.setpoint_log != expected).any(axis=1))
    # (failed once in session 22, not reproduced since in 40 runs beside a busy loop: the plant applied
    # 0 A at cycles 1-2 at every corner; what the nodes saw is in the message, for the next time)
    corners = nodes.corners.values()
    assert differ.size == 0, (
        f"cycles {differ[:8].tolist()} differ: on the bus {plant.setpoint_log[differ[:3]].tolist()}, in process "
        f"{expected[differ[:3]].tolist()}; plant E2E {summary['e2e_by_message']}, rtf {summary['rtf']:.2f}; corners' "
        f"missing inputs {[c.shell.lockstep_inputs_missing for c in corners]}, E2E counts other than ok "
        f"{[{k: v for k, v in c.shell.monitor.counts.as_dict().items() if v and k != 'ok'} for c in corners]}")
    assert reference.isolated_corner == "FL"


def supervisor_meddled_at(nodes, cycle, how, seconds=0.3):
    """The supervisor's step of its ``cycle``-th cycle is ``how``: "slow" (``seconds`` longer) or
    "lost" (its SUP_CMD is not sent)."""
    supervisor = nodes.supervisor
    step, send = supervisor._step, supervisor.shell.send

    def meddled_step(counter):
        if supervisor.cycles == cycle and how == "slow":
            time.sleep(seconds)
        step(counter)

    def meddled_send(name, signals, **kwargs):
        if not (name == "SUP_CMD" and supervisor.cycles == cycle and how == "lost"):
            send(name, signals, **kwargs)

    supervisor._step, supervisor.shell.send = meddled_step, meddled_send


def chassis_run_meddled(how, seconds=0.3, timeout_scale=1.0):
    """A 2 s chassis-law run with the supervisor's step of cycle 150 ``how`` (``supervisor_meddled_at``),
    every node's windows x ``timeout_scale``: (plant summary, each corner's lockstep_inputs_missing,
    whether it is the in-process run frame for frame)."""
    nodes = Nodes(allocation="chassis", timeout_scale=timeout_scale)  # (its commands move the dampers with no fault too)
    supervisor_meddled_at(nodes, 150, how, seconds)
    try:
        sim = simulation()
        plant, summary = run_plant(nodes, sim, make_plant(nodes, sim, timeout_scale=timeout_scale))
    finally:
        nodes.stop()
    reference = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc",
                               allocation="chassis").run(simulation())
    missing = [node.shell.lockstep_inputs_missing for node in nodes.corners.values()]
    return summary, missing, np.array_equal(plant.setpoint_log, reference.setpoints_raw[:simulation().n_periods])


def test_a_slow_supervisor_step_is_waited_for_and_changes_nothing():
    """A supervisor step that takes 0.3 s (a fixed 0.1 s wait at the corners ran out in User-Mode
    Linux): the corners wait for its command, the run is the in-process bench's frame for frame."""
    summary, missing, identical = chassis_run_meddled("slow")
    assert summary["completed"] and summary["stalls"] == 0
    assert identical and missing == [{}] * 4


@pytest.mark.parametrize("timeout_scale", [1.0, 4.0])
def test_a_supervisor_step_longer_than_the_command_wait_is_waited_for_only_with_the_windows_stretched(timeout_scale):
    """A 0.8 s supervisor step, beyond the corners' 0.5 s windows: at scale 1 they take the silent
    supervisor as gone and step without its commands (counted, the run differs: 23 cycles each when
    written); with --timeout-scale 4 (a slow host's setting: presence and command wait 2 s, the
    plant's stall guard 4 s) they wait for it and the run is the in-process one."""
    summary, missing, identical = chassis_run_meddled("slow", seconds=0.8, timeout_scale=timeout_scale)
    assert summary["completed"] and summary["stalls"] == 0
    if timeout_scale == 1.0:
        assert all(m.get("SUP_CMD", 0) >= 1 for m in missing) and not identical
    else:
        assert identical and missing == [{}] * 4


def test_the_timeout_scale_defaults_to_the_environment_and_a_bad_one_is_one_line(monkeypatch):
    monkeypatch.setenv("HIL_TIMEOUT_SCALE", "2.5")
    assert corner_process.parse_args(["--corner", "FL"]).timeout_scale == 2.5
    assert supervisor_process.parse_args(["--timeout-scale", "3"]).timeout_scale == 3.0
    for bad in ("fast", "0.5", "inf"):
        monkeypatch.setenv("HIL_TIMEOUT_SCALE", bad)
        with pytest.raises(corner_process.NodeError, match=r"--timeout-scale.*\$HIL_TIMEOUT_SCALE"):
            corner_process.parse_args(["--corner", "FL"])


def test_a_lost_command_is_counted_and_not_waited_out():
    """The supervisor's command of one cycle never sent: each corner steps that cycle without it as soon
    as the next command shows it lost (no timeout), counts it, and the plant does not stall."""
    summary, missing, identical = chassis_run_meddled("lost")
    assert summary["completed"] and summary["stalls"] == 0
    assert missing == [{"SUP_CMD": 1}] * 4 and not identical


def test_cycles_whose_sensors_only_the_supervisor_rejected_are_answered_no_command_and_not_waited_out():
    """Two FL sensor frames in a row damaged at the supervisor alone (receivers may judge one frame
    differently: the E2E state machine's timeout is wall clock; on the fault matrix's bad-CRC flood
    every corner waited out its 0.5 s command window in 2 of 17 runs): the supervisor answers those
    cycles with SUP_CMD NO_COMMAND, the corners, who had the sensors, step them and the next one
    without a command and without waiting it out, and the leak after them is isolated."""
    nodes = Nodes()
    supervisor = nodes.supervisor
    fl_id = supervisor.shell.codec.info("PLANT_SENSORS_FL").frame_id
    recv, seen = supervisor.shell.bus.recv, []

    def damaging_recv(timeout=None):
        frame = recv(timeout)
        if frame is not None and frame.arbitration_id == fl_id:
            seen.append(frame)
            if len(seen) in (150, 151):  # before the leak (cycle 200)
                frame = can.Message(arbitration_id=fl_id, is_extended_id=False,
                                    data=bytes([frame.data[0] ^ 0xFF, *frame.data[1:]]))
        return frame

    supervisor.shell.bus.recv = damaging_recv
    try:
        plant, summary = run_plant(nodes, simulation())
    finally:
        nodes.stop()
    assert summary["completed"] and summary["stalls"] == 0
    assert supervisor.cycles_without_command == 2
    assert supervisor.shell.monitor.per_message["PLANT_SENSORS_FL"].crc_errors == 2
    for corner in nodes.corners.values():
        assert corner.shell.monitor.per_message["PLANT_SENSORS_FL"].crc_errors == 0
        assert corner.shell.lockstep_inputs_missing == {}  # NO_COMMAND is the cycle's command: none
    assert CORNERS[supervisor.isolated_corner_raw - 1] == "FL"  # (IsolatedCorner 1..4 = FL..RR)


def test_the_sensor_cycle_tracker_answers_an_incomplete_cycle_only_after_a_rejection_and_its_wait():
    """The one copy of the corner's and the supervisor's bookkeeping (``SensorCycleTracker``): a
    cycle is overdue only with a sensor frame rejected since the last answer and ``wait_s`` passed;
    an answered cycle's late frames are ignored; a cycle begun replaces (and reports) the one before."""
    monitor = RxMonitor(CanCodec())
    tracker = SensorCycleTracker(monitor, wait_s=0.05)

    def reject_one():
        monitor.per_message.setdefault("PLANT_SENSORS_RR", RxCounts()).crc_errors += 1

    assert tracker.frame(None, 0, False, 0.0) is None  # not a sensor frame
    assert tracker.frame(3, 1, False, 0.0) == "new" and tracker.superseded is None
    assert tracker.frame(3, 1, False, 0.001) is None  # the same cycle's second frame
    assert not tracker.overdue(1.0)  # incomplete, but nothing rejected: the rest may yet come
    reject_one()
    assert not tracker.overdue(0.04) and tracker.overdue(0.051)
    tracker.mark_answered(tracker.partial[2])
    assert tracker.partial is None and not tracker.rejected_since_answer()
    assert tracker.frame(3, 1, True, 0.06) is None  # its late last frame: the cycle was answered
    assert tracker.ready is None
    assert tracker.frame(4, 2, True, 0.07) == "ready" and (tracker.ready, tracker.ready_since) == (4, 0.07)
    assert tracker.frame(5, 3, False, 0.08) == "new"  # the next cycle begins while 4 waits for its inputs
    assert tracker.take_ready() == 4 and tracker.answered == 2 and tracker.partial[:2] == (5, 0.08)
    reject_one()
    assert tracker.frame(6, 4, False, 0.09) == "new" and tracker.superseded == (5, 0.08, 3)
    tracker.mark_answered(3, count_rejections=False)  # (the rejection may be of cycle 4's frame)
    assert tracker.partial == (6, 0.09, 4) and tracker.rejected_since_answer()


def test_a_corner_that_has_not_heard_the_supervisor_yet_waits_for_its_command(monkeypatch):
    """Each corner joins the bus just after a supervisor heartbeat, and the plant starts as soon as
    it has heard the last one: at cycle 1 that corner had not heard the supervisor yet (its next
    heartbeat is 0.1 s away), whose command of cycle 0 comes 50 ms late. Unknown is not absent: it
    waits for it, and the chassis-law run is the in-process one frame for frame (taken as absent, it
    had differed at cycle 1: 4 of 4 runs of this test, and the chassis frame-for-frame test once on
    a loaded host and once in UML)."""
    nodes = Nodes(corners=(), allocation="chassis")
    supervisor_meddled_at(nodes, 0, "slow", seconds=0.05)
    heartbeat = threading.Event()
    send = nodes.supervisor.shell.send

    def watched_send(name, signals, **kwargs):
        send(name, signals, **kwargs)
        if name == "HB_SUPERVISOR":
            heartbeat.set()

    nodes.supervisor.shell.send = watched_send
    shell = corner_process.NodeShell

    def joining_after_a_heartbeat(*args, **kwargs):
        heartbeat.clear()
        assert heartbeat.wait(10.0)
        return shell(*args, **kwargs)

    monkeypatch.setattr(corner_process, "NodeShell", joining_after_a_heartbeat)
    sim = simulation(0.5, LeakFault())
    plant = make_plant(nodes, sim)
    try:
        for corner in CORNERS:
            node = corner_process.CornerNode(corner_process.parse_args(["--corner", corner, "--bus", nodes.bus]))
            nodes.corners[corner] = node
            nodes.start(node)
        plant, summary = run_plant(nodes, sim, plant)
    finally:
        nodes.stop()
    reference = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc",
                               allocation="chassis").run(simulation(0.5, LeakFault()))
    assert summary["completed"] and np.array_equal(plant.setpoint_log, reference.setpoints_raw[:sim.n_periods])


def test_a_corner_takes_the_supervisor_as_present_until_it_has_had_time_to_hear_it():
    node = corner_process.CornerNode(corner_process.parse_args(["--corner", "FL", "--bus", "virtual:presence"]))
    try:
        assert node._supervisor_present()  # just joined, nothing heard: unknown, so waited for
        # two heartbeat periods (and a millisecond: exactly at the boundary the float subtraction
        # rounds either way, by the clock's value) without one: absent
        node.joined_s -= node.supervisor_unknown_s + 1e-3
        assert not node._supervisor_present()
        node.shell.last_heard_s["SUPERVISOR"] = time.monotonic()
        assert node._supervisor_present()
    finally:
        node.shell.close()


def test_when_the_supervisor_stops_the_corners_run_degraded_and_the_run_completes():
    nodes = Nodes()
    sim = simulation(3.0, LeakFault())
    plant = make_plant(nodes, sim)
    states = {}

    def stop_supervisor():
        wait_for(lambda: plant.cycle >= 100)
        nodes.stop(nodes.supervisor)
        stopped_at = plant.cycle
        wait_for(lambda: plant.cycle >= stopped_at + 40)
        states.update({c: n.shell.state for c, n in nodes.corners.items()})

    plant, summary = run_plant_meanwhile(nodes, sim, plant, stop_supervisor)
    assert summary["completed"] and summary["stalls"] == 0  # the plant never waits for the supervisor
    assert set(states.values()) == {STATE_DEGRADED}
    assert plant.setpoint_log[-1].any()  # the corners' own law still runs


def test_a_corner_that_stops_is_a_stall_then_passive_and_a_restarted_one_is_heard_again():
    """Stop RR once the run is going; restart it 40 cycles after its stall (counted in cycles, not
    seconds, so that a slow machine changes nothing). No false isolation (issue 14)."""
    nodes = Nodes()
    sim = simulation(3.0, LeakFault())
    plant = make_plant(nodes, sim, stall_timeout_s=0.2)
    marks = {}

    def stop_then_restart():
        wait_for(lambda: plant.cycle >= 100)
        nodes.stop(nodes.corners["RR"])
        wait_for(lambda: plant.stalls >= 1)
        marks["stall"] = plant.cycle
        wait_for(lambda: plant.cycle >= marks["stall"] + 40)
        marks["restart"] = plant.cycle
        nodes.start(corner_process.CornerNode(corner_process.parse_args(["--corner", "RR", "--bus", nodes.bus])))

    plant, summary = run_plant_meanwhile(nodes, sim, plant, stop_then_restart)
    assert "restart" in marks and summary["completed"] and summary["stalls"] == 1
    rr = plant.setpoint_log[:, CORNERS.index("RR")]
    assert not rr[marks["stall"] + 1:marks["restart"]].any()  # 0 A (passive) while it was away
    assert plant.setpoint_log[marks["stall"] + 1:marks["restart"], :3].any(axis=1).all()  # the others ran on
    assert rr[marks["restart"]:].any()  # and its setpoints again after the restart
    # no leak: the supervisor's FDI took RR's damper at 0 A while it was away, as the plant did
    # (assuming its last setpoint instead isolated it within 25 ms of the stall)
    assert nodes.supervisor.state.isolation.isolated is None


def test_while_a_corner_is_absent_the_lockstep_plant_runs_no_faster_than_real_time():
    """Every corner stopped at cycle 100 of 300: a stall, then the plant takes at least a period
    of wall clock per cycle (sprinting, it kept every corner's receive batches full: after the fault
    matrix's cycle-marker skip none was heard again for 14-200 cycles; 11, the skip's own, since)."""
    nodes = Nodes()
    sim = simulation(1.5, LeakFault())
    plant = make_plant(nodes, sim, stall_timeout_s=0.2)
    marks = {}

    def stop_every_corner():
        wait_for(lambda: plant.cycle >= 100)
        for corner in CORNERS:
            nodes.corners[corner].shell.stop_requested = True
        wait_for(lambda: plant.absent == set(range(4)))  # (after one stall or two: they stop a cycle apart)
        marks["stall"], marks["stall_s"] = plant.cycle, time.monotonic()

    plant, summary = run_plant_meanwhile(nodes, sim, plant, stop_every_corner)
    assert summary["completed"] and 1 <= summary["stalls"] <= 2 and plant.absent == set(range(4))
    after_s = time.monotonic() - marks["stall_s"]
    assert after_s >= (sim.n_periods - marks["stall"] - 1) * plant.period_s
    assert not plant.setpoint_log[marks["stall"] + 1:].any()  # 0 A (passive) there


def _rogue_frames(codec, cycle):
    """Frames a second client puts on the bus at plant cycle ``cycle``: each has a valid CRC, but a
    counter out of sequence, the wrong length or a value outside the DBC's range."""
    sensors = {"AccSprung": 9.0, "AccUnsprung": -9.0, "SuspDeflection": 0.05, "SuspDeflectionRate": 1.0}
    output = {"CurrentSetpoint": 6.0, "FaultEstimate": 1000.0, "ResidualNorm": 7.0, "CornerMode": 0}
    ahead = codec.encode("PLANT_SENSORS_FL", sensors, cycle=cycle + 5)
    behind = codec.encode("PLANT_SENSORS_FL", sensors, cycle=cycle - 2)
    corner_ahead = codec.encode("ECU_FL_OUT", output, cycle=cycle + 5)
    too_long = codec.encode("ECU_FL_OUT", output, cycle=cycle)
    too_long.data, too_long.dlc = bytes(too_long.data) + bytes(2), 8
    info = codec.info("ECU_FL_OUT")
    raw = {**codec.decode(info.frame_id, too_long.data, raw=True)[1],
           "CurrentSetpoint": codec.signal_raw_range("ECU_FL_OUT", "CurrentSetpoint")[1] + 1}
    data = bytearray(codec.database.get_message_by_name("ECU_FL_OUT").encode(raw, scaling=False, strict=False))
    data[0] = compute_profile2_crc(bytes(data), info.e2e_data_id)
    out_of_range = can.Message(arbitration_id=info.frame_id, is_extended_id=False, data=bytes(data))
    return [ahead, behind, corner_ahead, too_long, out_of_range]


def test_rogue_frames_with_valid_crcs_are_rejected_counted_and_change_nothing():
    """Issue 14: a counter skipped ahead (it isolated FR before the leak), one cycle behind with new
    data, an 8-byte ECU_FL_OUT (the DBC says 6), a setpoint raw value above the DBC's range. The
    run stays the clean in-process run frame for frame, and each receiver counts what it rejected."""
    nodes = Nodes()
    sim = simulation()
    plant = make_plant(nodes, sim)
    injected = []

    def inject():
        rogue_bus = can.Bus(interface="virtual", channel=nodes.bus.split(":", 1)[1])
        codec = CanCodec()
        try:
            for at in (60, 120, 200, 260):
                wait_for(lambda: plant.cycle >= at)
                for frame in _rogue_frames(codec, plant.cycle):
                    rogue_bus.send(frame)
                injected.append(at)
        finally:
            rogue_bus.shutdown()

    plant, summary = run_plant_meanwhile(nodes, sim, plant, inject)
    assert injected == [60, 120, 200, 260] and summary["completed"] and summary["stalls"] == 0
    reference = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc").run(simulation())
    assert np.array_equal(plant.setpoint_log, reference.setpoints_raw[:sim.n_periods])
    assert reference.isolated_corner == "FL"  # the real leak at 1 s, nothing earlier
    supervisor = nodes.supervisor.shell.monitor.per_message
    assert supervisor["PLANT_SENSORS_FL"].wrong_sequence >= 2 * len(injected)
    assert supervisor["ECU_FL_OUT"].length_errors == len(injected)
    assert supervisor["ECU_FL_OUT"].range_errors == len(injected)
    assert plant.shell.monitor.per_message["ECU_FL_OUT"].length_errors == len(injected)
    assert nodes.corners["FL"].shell.monitor.per_message["PLANT_SENSORS_FL"].wrong_sequence >= 2 * len(injected)


def test_a_masquerade_during_a_long_cycle_is_rejected_by_the_plant_and_does_not_stall_it():
    """A rogue client forges ECU_FL_OUT of cycle k+1 (valid CRC, the next counter) as soon as it hears
    FL's frame of k, while FL answers 60 ms and RR 120 ms after the sync (as in User-Mode Linux):
    the plant, whose own cycle is k however long it waits, rejects the forgery as a future cycle's
    and takes FL's genuine frame of k+1 (in CI once a forgery the rogue sent late, in the cycle it
    named, was taken instead, and the genuine frame was a repetition: no stall either). (Its cycle had expired after 10 periods of wall clock: it
    took the forgery, rejected the genuine frame as repeated and stalled, 9 cycles of 10.)"""
    nodes = Nodes()
    sim = simulation(0.8, LeakFault())
    plant = make_plant(nodes, sim, stall_timeout_s=0.3)
    for corner, seconds in (("FL", 0.06), ("RR", 0.12)):
        node = nodes.corners[corner]

        def slow_step(counter, step=node._step, seconds=seconds):
            if 100 <= plant.cycle < 110:
                time.sleep(seconds)
            step(counter)

        node._step = slow_step
    forged = []

    def masquerade():
        rogue_bus = can.Bus(interface="virtual", channel=nodes.bus.split(":", 1)[1])
        codec = CanCodec()
        info = codec.info("ECU_FL_OUT")
        try:
            while plant.cycle < 110:
                frame = rogue_bus.recv(0.05)
                if frame is None or frame.arbitration_id != info.frame_id or plant.cycle < 100:
                    continue
                raw = codec.decode(frame.arbitration_id, frame.data, raw=True)[1]
                raw["Counter"] = (int(raw["Counter"]) + 1) % 16
                rogue_bus.send(codec.encode_raw_frame(info.name, raw))
                forged.append(plant.cycle)
        finally:
            rogue_bus.shutdown()

    plant, summary = run_plant_meanwhile(nodes, sim, plant, masquerade)
    counts = plant.shell.monitor.per_message["ECU_FL_OUT"]
    assert len(forged) >= 9 and summary["completed"] and summary["stalls"] == 0
    # each forgery rejected as a future cycle's, or (one the rogue sent late, in the cycle it names)
    # taken ahead of the genuine frame, which is then a repetition
    assert counts.wrong_sequence >= 9 and counts.wrong_sequence + counts.repeated == len(forged)


@pytest.mark.parametrize("argv, message", [(["--corner", "XX", "--bus", "virtual:x"], "unknown corner"),
                                           (["--corner", "FL", "--controller", "pid", "--bus", "virtual:x"],
                                            "unknown controller"),
                                           (["--corner", "FL", "--impl", "java", "--bus", "virtual:x"],
                                            "invalid choice"),
                                           (["--corner", "FL", "--impl", "c", "--float", "--bus", "virtual:x"],
                                            "--float is the Python float reference")])
def test_a_bad_corner_flag_is_one_line(argv, message):
    with pytest.raises(corner_process.NodeError, match=message):
        corner_process.CornerNode(corner_process.parse_args(argv))


def test_the_supervisor_c_step_with_the_float_fdi_is_one_line():
    """Its generated C is the integer FDI (every allocation); --float-fdi is the Python reference."""
    with pytest.raises(supervisor_process.NodeError, match="not --float-fdi"):
        supervisor_process.SupervisorNode(supervisor_process.parse_args(
            ["--impl", "c", "--float-fdi", "--allocation", "chassis", "--bus", "virtual:x"]))


def _scripted_corner(batches):
    """A corner node whose receive_all returns ``batches`` (lists of frames) one by one, then stops
    it; returns the node and the list the counters of the cycles it steps are appended to."""
    node = corner_process.CornerNode(corner_process.parse_args(["--corner", "RR", "--bus",
                                                                 f"virtual:node-loops-{next(_names)}"]))
    answered = []

    def receive_all(timeout_s, limit=RECEIVE_BATCH):
        if not batches:
            node.shell.stop_requested = True
            return []
        return batches.pop(0)

    def step(counter):
        answered.append(counter)
        node.has_run = True

    node.shell.receive_all, node._step = receive_all, step
    node.joined_s -= 1.0  # long enough on the bus to know there is no supervisor (none waited for)
    return node, answered


def _cycle_frames(k):
    """PLANT_SYNC and the four sensor frames of plant cycle k, as NodeShell.receive_all gives them."""
    frame = lambda name, signals: type("Rx", (), {"info": type("Info", (), {"name": name}), "signals": signals})
    counter = k % 16
    yield frame("PLANT_SYNC", {"Counter": counter, "RunState": 1, "TimingMode": 0})
    for name in corner_process.SENSOR_MESSAGES:
        yield frame(name, {"Counter": counter, **{s: 0 for s in corner_process.corner_ecu.SENSOR_SIGNALS}})


def _run_scripted(node):
    try:
        node.loop()
    finally:
        node.shell.close()


def test_a_corner_behind_by_a_multiple_of_16_cycles_answers_the_latest_one():
    """A backlog arriving in batches: if the newest cycle has the counter of the cycle the corner
    answered from the previous batch (16 cycles on, the alive counter wraps), the corner must
    answer it, not take it for the cycle it already answered (it did, and the plant waited out
    its stall guard)."""
    node, answered = _scripted_corner([[f for k in range(0, 21) for f in _cycle_frames(k)],  # cycle 20: counter 4
                                       [f for k in range(21, 37) for f in _cycle_frames(k)]])  # 36: counter 4 again
    _run_scripted(node)
    assert answered == [20 % 16, 36 % 16]


def test_a_corner_with_a_full_batch_behind_it_answers_only_once_caught_up():
    """A full receive batch means more is queued (the corner was frozen or fell behind): it answers
    nothing from it, only the newest cycle once a batch is not full. Answering a stale cycle from
    the middle of a backlog made the plant, when that stale answer's counter matched its current
    cycle, wait for a corner still reading its backlog: a second stall after a 1.5 s freeze in one
    of five host runs of the fault matrix."""
    full = [f for k in range(0, 60) for f in _cycle_frames(k)]
    assert len(full) >= RECEIVE_BATCH
    node, answered = _scripted_corner([full, [f for k in range(60, 62) for f in _cycle_frames(k)]])
    _run_scripted(node)
    assert answered == [61 % 16]


def test_impl_c_without_gcc_is_one_line(monkeypatch):
    monkeypatch.setattr(generated_c.shutil, "which", lambda name: None)
    with pytest.raises(corner_process.NodeError, match="needs gcc"):
        corner_process.CornerNode(corner_process.parse_args(["--corner", "FL", "--impl", "c", "--bus", "virtual:x"]))


def test_impl_c_refuses_a_c_step_that_differs_from_the_python_run_time(monkeypatch):
    """The start-up self-check: a build of another calibration (here: its FDI threshold) is refused."""
    from dbc.codec import CanCodec
    from ecu import corner_ecu
    from ecu.calibration import load_calibration
    from ecu.fdi_calibration import load_isolation_settings
    config = corner_ecu.make_corner_config("FL", load_calibration(), CanCodec(), load_isolation_settings())
    library = generated_c.build_library(None)
    generated_c.CCornerStep(config, library=library)  # the process's own: accepted
    real_structs = generated_c.c_structs

    def skewed(n_states):  # the C sees another threshold than the Python config holds
        state, config_type, inputs, outputs = real_structs(n_states)
        original = config_type.__init__

        def init(self, *fields):
            fields = list(fields)
            fields[6] = fields[6] * 2  # detect_threshold_q
            original(self, *fields)
        return state, type("Skewed", (config_type,), {"__init__": init}), inputs, outputs

    monkeypatch.setattr(generated_c, "c_structs", skewed)
    with pytest.raises(generated_c.GeneratedCError, match="differs from the Python run time"):
        generated_c.CCornerStep(config, library=library)


def test_in_real_time_the_plant_applies_what_every_node_counts_even_for_a_setpoint_racing_its_sync():
    """The plant ends a real-time period with its PLANT_SYNC and applies the setpoints before it on
    the bus, as every node's FDI counts them (``dbc.node_runtime.AppliedSetpoints``). Reading its
    socket until it sent the sync, it missed a setpoint still in flight then (one that precedes
    the sync on the bus): under load its currents and every node's model of them parted (420 of
    2 000 periods in a 10 s run beside three busy loops; a leak isolated 5 s before its onset).
    Here scripted corners answer each cycle around the next sync (a real hub orders the frames)
    and a listener applies the nodes' rule to what it hears: the plant's setpoints are the same in
    every period, and some answers did straddle the syncs."""
    server = EmbeddedBusServer()
    hub = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    hub.start()
    url = f"embedded:{server.url}"
    codec = CanCodec()
    period_s = codec.info("PLANT_SYNC").cycle_time_s
    listener = EmbeddedBusClient(server.url)
    ecus = {name: NodeShell(name, url) for name in ("ECU_FL", "ECU_FR", "ECU_RL", "ECU_RR", "SUPERVISOR")}
    stop = threading.Event()
    rng = np.random.default_rng(5)

    def corners():  # the corners answer cycle k one period after its sync, -2..+0.5 ms: about the next sync
        due: list[tuple[float, int]] = []
        shell = ecus["ECU_FL"]
        while not stop.is_set():
            for each in ecus.values():
                each.heartbeat_if_due()
            result = shell.receive(0.0005)
            if result is not None and result.info.name == "PLANT_SYNC":
                due.append((shell.clock_s + period_s + rng.uniform(-2.0e-3, 0.5e-3), int(result.signals["Counter"])))
            while due and time.monotonic() >= due[0][0]:
                _, counter = due.pop(0)
                for i, corner in enumerate(CORNERS):
                    ecus[f"ECU_{corner}"].send(f"ECU_{corner}_OUT", {
                        "CornerMode": 1, "CurrentSetpoint": 300 + 50 * i + counter, "FaultEstimate": 0,
                        "ResidualNorm": 0}, cycle=counter)

    responder = threading.Thread(target=corners, daemon=True)
    responder.start()
    plant = PlantNode(simulation(0.6, LeakFault()), url, "realtime", stall_timeout_s=1.0, start_timeout_s=30.0)
    try:
        summary = plant.run()
    finally:
        plant.shell.close()
        stop.set()
        responder.join(10.0)
    monitor, applied, heard = RxMonitor(codec), AppliedSetpoints(4), []
    while (frame := listener.recv(0.2)) is not None:
        result = monitor.receive(frame, frame.timestamp, raw=True)  # (as it came: the sender's time)
        if result is None or not result.valid:
            continue
        if result.info.name == "PLANT_SYNC":
            heard.append(applied.at_sync(int(result.signals["TimingMode"])))
        elif result.info.name.endswith("_OUT"):
            applied.setpoint(CORNERS.index(result.info.name[4:6]), int(result.signals["CurrentSetpoint"]))
    listener.shutdown()
    for shell in ecus.values():
        shell.close()
    server.shutdown()
    server.server_close()
    assert summary["completed"] and summary["sync_echoes_missed"] == 0
    periods = np.array(heard[1:1 + summary["cycles"]])  # (PLANT_SYNC 0 ends the period before the run)
    assert periods.shape == plant.setpoint_log.shape
    assert 0 < summary["deadline_misses"] < 4 * summary["cycles"]  # answers on both sides of the syncs
    bad = np.argwhere(periods != plant.setpoint_log)[:, 0]
    assert not len(bad), (bad[:6], periods[bad[0] - 2:bad[0] + 3].tolist(), plant.setpoint_log[bad[0] - 2:bad[0] + 3].tolist(), summary["deadline_misses"])


def _heartbeat_times(cycle_times_s, end_s, step_s=0.002):
    """Times at which a corner's shell sends its heartbeat, on a clock driven by the test: the
    plant's syncs (python-can's virtual bus) at ``cycle_times_s``, the corner's loop every ``step_s``."""
    plant, corner = NodeShell("PLANT", "virtual:hb-pacing"), NodeShell("ECU_FL", "virtual:hb-pacing")
    sent, cycles, k, t = [], list(cycle_times_s), 0, 0.0
    try:
        while t <= end_s:
            while cycles and cycles[0] <= t:
                plant.send("PLANT_SYNC", {"RunState": 1, "TimingMode": 0}, cycle=k)
                cycles.pop(0)
                k += 1
            while corner.receive(0.0, now_s=t) is not None:
                pass
            before = corner.frames_sent
            corner.heartbeat_if_due(t)
            if corner.frames_sent > before:
                sent.append(t)
            t = round(t + step_s, 9)
    finally:
        plant.close()
        corner.close()
    return np.array(sent)


@pytest.mark.parametrize("cycle_wall_s", [0.001, 0.03])  # lockstep at 5x and at 0.17x real time (UML)
def test_while_the_plant_cycles_run_a_heartbeat_goes_every_twenty_cycles_whatever_their_wall_clock(cycle_wall_s):
    """100 ms of plant time, the DBC's period, at any speed of a lockstep run (paced by the wall
    clock, 200 cycles gave 2 heartbeats at 5x and 60 at 0.17x, and a slow run's log measured 54.9 %
    on the ECUs' bus against the schedule's 49.92 %); before the first cycle, and once the cycles
    stop for longer than a heartbeat period, every 100 ms of wall clock."""
    start_s, n = 0.5, 200
    times = _heartbeat_times([start_s + k * cycle_wall_s for k in range(n)], start_s + n * cycle_wall_s + 0.5,
                             step_s=min(0.002, cycle_wall_s))
    waiting = times[times < start_s]
    running = times[(times >= start_s) & (times < start_s + n * cycle_wall_s)]
    stopped = times[times >= start_s + n * cycle_wall_s]
    assert len(waiting) == 5 and np.allclose(np.diff(waiting), 0.1, atol=0.003)
    assert len(running) == n // 20  # cycles 0, 20, ..., 180
    assert np.allclose(np.diff(running), 20 * cycle_wall_s, atol=0.003)
    assert 3 <= len(stopped) <= 5 and np.allclose(np.diff(stopped), 0.1, atol=0.003)


def test_cycles_too_slow_for_twenty_within_the_receive_timeout_still_keep_the_heartbeat_fresh():
    """Cycles of 80 ms of wall clock (20 take 1.6 s, more than the heartbeat's 1 s receive timeout):
    no gap between two heartbeats longer than 0.8 s of that timeout and a step of the loop."""
    times = _heartbeat_times([0.3 + k * 0.08 for k in range(40)], 0.3 + 40 * 0.08)
    gaps = np.diff(times[times >= 0.3])
    assert len(gaps) >= 3 and gaps.max() <= 0.8 + 0.003


def _receive_checks(reader_pauses_s: dict[int, float]):
    """Two receivers of one scripted stream (PLANT_SYNC and ECU_FL_OUT every 5 ms, FL silent in
    cycle 10 as a corner behind answers only the latest cycle): one reads every frame as it comes,
    the other pauses for ``reader_pauses_s[k]`` after reading sync k (a node descheduled with the
    cycle's output queued). Each receiver's (message, counter, status) of every intact frame and
    its counts per message."""
    channel = f"arrival-{next(_names)}"
    codec = CanCodec()
    sender = can.Bus(interface="virtual", channel=channel)
    # (windows x2, 100 ms: a sender stalled by a loaded machine for 50 ms is not a timeout for either)
    prompt, paused = (NodeShell(node, f"virtual:{channel}", timeout_scale=2.0) for node in ("SUPERVISOR", "ECU_RR"))
    seen = {prompt.node: [], paused.node: []}

    def read(shell, pause_after_sync=None):
        while (result := shell.receive(0.0, intact=True)) is not None:
            seen[shell.node].append((result.info.name, int(result.signals["Counter"]), result.status.name))
            if result.info.name == "PLANT_SYNC" and pause_after_sync is not None:
                time.sleep(pause_after_sync.get(sum(name == "PLANT_SYNC" for name, *_ in seen[shell.node]) - 1, 0.0))

    try:
        for k in range(30):
            sender.send(codec.encode("PLANT_SYNC", {"RunState": 1, "TimingMode": 0}, cycle=k))
            if k != 10:
                sender.send(codec.encode("ECU_FL_OUT", {"CornerMode": 1, "CurrentSetpoint": 300 + k,
                                                        "FaultEstimate": 0, "ResidualNorm": 0}, raw=True, cycle=k))
            read(prompt)
            time.sleep(0.005)
        deadline = time.monotonic() + 5.0
        while len(seen[paused.node]) < len(seen[prompt.node]) and time.monotonic() < deadline:
            read(paused, reader_pauses_s)
    finally:
        sender.shutdown()
        prompt.close()
        paused.close()
    # (less the timeouts: those count the node's own questions in the present, ``partner_timed_out``)
    counts = [{name: {kind: n for kind, n in c.as_dict().items() if kind != "timeouts"}
               for name, c in sorted(shell.monitor.per_message.items()) if name in ("PLANT_SYNC", "ECU_FL_OUT")}
              for shell in (prompt, paused)]
    return seen[prompt.node], seen[paused.node], counts


def test_a_receiver_reading_late_judges_every_frame_as_a_prompt_one_on_its_arrival_on_the_bus():
    """The E2E windows between frames (a message silent for 10 periods, the plant cycle's freshness)
    are judged on when a frame arrived on the bus, as every receiver sees it, not on when this
    node read it: judged at reading, a node paused 300 ms (more than the 100 ms windows) after
    reading sync 11 took FL's next output after a timeout (a resync) where the prompt one counted
    one frame lost; in User-Mode Linux the plant took 341 of RR's outputs as OK and the supervisor
    338, which isolated RR for a leak at FL."""
    prompt, paused, counts = _receive_checks({9: 0.3, 11: 0.3, 20: 0.3})  # (after the cycles' syncs)
    assert len(prompt) == 59 and paused == prompt
    assert counts[0] == counts[1]
    assert counts[0]["ECU_FL_OUT"]["lost_frames"] == 1 and counts[0]["ECU_FL_OUT"]["resyncs"] == 0


def test_a_frame_without_a_plausible_bus_stamp_is_taken_as_arrived_when_read():
    """No stamp (0), another clock's (a device's seconds since boot), one in the future: the read time."""
    shell = NodeShell("ECU_FL", f"virtual:arrival-{next(_names)}")
    try:
        read_s = time.monotonic()
        wall_s = time.time()
        for stamp in (0.0, 1234.5, wall_s + 5.0, wall_s - 3600.0):
            assert shell.arrival_s(can.Message(timestamp=stamp), read_s) == read_s
        assert shell.arrival_s(can.Message(timestamp=wall_s - 0.2), read_s) == pytest.approx(read_s - 0.2, abs=0.01)
    finally:
        shell.close()
