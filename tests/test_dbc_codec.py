"""The DBC and the one codec: layout rules, round trips at range ends, E2E fill and checks."""

import subprocess
import sys

import can
import crccheck
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc

from dbc.codec import (COUNTER_MODULO, TIMEOUT_PERIODS, CanCodec, CodecError, E2EState, E2EStatus, RxMonitor, counter_of,
                       latest_cycle_with, load_database, nearest_cycle, next_cycle, previous_counter, wire_layout)

CODEC = CanCodec()
CONTROL = [m for m in CODEC.messages() if not m.name.startswith("TRUTH_")]


def test_dbc_loads_strictly_and_dumps_cleanly():
    db = load_database()
    assert {n.name for n in db.nodes} == {"PLANT", "ECU_FL", "ECU_FR", "ECU_RL", "ECU_RR", "SUPERVISOR"}
    result = subprocess.run([sys.executable, "-m", "cantools", "dump", str(CODEC.dbc_path)],
                            capture_output=True, text=True)
    assert result.returncode == 0 and "PLANT_SENSORS_FL" in result.stdout and not result.stderr


def test_every_message_is_classic_11_bit_cyclic_with_one_sender_and_units():
    db = load_database()
    for message in db.messages:
        assert not message.is_extended_frame and message.frame_id <= 0x7FF
        assert 1 <= message.length <= 8 and not message.is_fd
        assert message.cycle_time in (5, 10, 50, 100), message.name
        assert len(message.senders) == 1
        for signal in message.signals:
            if signal.name not in ("CRC", "Counter", "ResidualNorm") and signal.scale != 1:
                assert signal.unit is not None, (message.name, signal.name)
            assert signal.minimum is not None and signal.maximum is not None


def test_priorities_put_sensors_and_setpoints_before_status_and_truth():
    ids = {m.name: m.frame_id for m in CODEC.messages()}
    control = [ids["PLANT_SYNC"], *(ids[f"PLANT_SENSORS_{c}"] for c in "FL FR RL RR".split()),
               *(ids[f"ECU_{c}_OUT"] for c in "FL FR RL RR".split()), ids["SUP_CMD"]]
    status = [v for k, v in ids.items() if k.startswith("HB_")]
    truth = [v for k, v in ids.items() if k.startswith("TRUTH_")]
    assert max(control) < min(status) and max(status) < min(truth)


def test_every_control_frame_is_e2e_protected_with_a_unique_data_id():
    data_ids = [m.e2e_data_id for m in CONTROL]
    assert None not in data_ids and len(set(data_ids)) == len(data_ids)
    assert all(m.e2e_data_id is None for m in CODEC.messages() if m.name.startswith("TRUTH_"))


def range_ends(codec, name, raw):
    message, _ = codec._entry(name)
    lows, highs, mids = {}, {}, {}
    for sig_name in codec.signal_names(name):
        sig = message.get_signal_by_name(sig_name)
        low, high = codec._limits(sig, raw)
        lows[sig_name], highs[sig_name] = low, high
        mids[sig_name] = (low + high) / 2 if not raw else (low + high) // 2
    return lows, highs, mids


@pytest.mark.parametrize("name", [m.name for m in CODEC.messages()])
@pytest.mark.parametrize("raw", [False, True])
def test_every_message_round_trips_at_its_range_ends(name, raw):
    codec = CanCodec()
    message, _ = codec._entry(name)
    for values in range_ends(codec, name, raw):
        frame = codec.encode(name, values, raw=raw)
        assert frame.arbitration_id == codec.info(name).frame_id and frame.dlc == len(frame.data)
        info, decoded = codec.decode(frame.arbitration_id, frame.data, raw=raw)
        assert info.name == name
        for sig_name, value in values.items():
            resolution = 1 if raw else message.get_signal_by_name(sig_name).scale
            assert decoded[sig_name] == pytest.approx(value, abs=resolution / 2 + 1e-9)


def test_out_of_range_encode_fails_with_a_clear_message():
    with pytest.raises(CodecError, match=r"ECU_FL_OUT.CurrentSetpoint = 6.5 A is outside \[0, 6\] A"):
        CODEC.encode("ECU_FL_OUT", {"CornerMode": 1, "CurrentSetpoint": 6.5, "FaultEstimate": 0,
                                    "ResidualNorm": 0})
    with pytest.raises(CodecError, match=r"\(raw\) is outside \[0, 2000\]"):
        CODEC.encode("ECU_FL_OUT", {"CornerMode": 1, "CurrentSetpoint": 2001, "FaultEstimate": 0,
                                    "ResidualNorm": 0}, raw=True)


@pytest.mark.parametrize("signals, message", [
    ({"AccSprung": 0, "AccUnsprung": 0, "SuspDeflection": 0}, "missing SuspDeflectionRate"),
    ({"AccSprung": 0, "AccUnsprung": 0, "SuspDeflection": 0, "SuspDeflectionRate": 0, "X": 1}, "unknown X"),
    ({"AccSprung": 0, "AccUnsprung": 0, "SuspDeflection": 0, "SuspDeflectionRate": 0, "Counter": 1},
     "filled by the codec"),
    ({"AccSprung": float("nan"), "AccUnsprung": 0, "SuspDeflection": 0, "SuspDeflectionRate": 0},
     "not a finite number"),
])
def test_bad_signal_sets_are_refused(signals, message):
    with pytest.raises(CodecError, match=message):
        CODEC.encode("PLANT_SENSORS_FL", signals)


def test_unknown_message_and_frame_id_are_refused():
    with pytest.raises(CodecError, match="no message 'NOPE'"):
        CODEC.encode("NOPE", {})
    with pytest.raises(CodecError, match="0x7FF is not in"):
        CODEC.decode(0x7FF, b"\0" * 8)
    with pytest.raises(CodecError, match="2 data bytes, the DBC defines 8"):
        CODEC.decode(0x101, b"\0\0")


def test_saturating_encode_clamps_like_a_sensor_and_says_which():
    codec = CanCodec()
    frame = codec.encode("PLANT_SENSORS_FL", {"AccSprung": 100.0, "AccUnsprung": -500.0,
                                              "SuspDeflection": 0.01, "SuspDeflectionRate": 0.0},
                         saturate=True)
    assert codec.last_saturated == ["AccSprung", "AccUnsprung"]
    _, values = codec.decode(frame.arbitration_id, frame.data)
    assert values["AccSprung"] == pytest.approx(65.52) and values["AccUnsprung"] == pytest.approx(-327.68)


def sensors(codec, value=0.0):
    return codec.encode("PLANT_SENSORS_FR", {"AccSprung": value, "AccUnsprung": 0.0,
                                             "SuspDeflection": 0.0, "SuspDeflectionRate": 0.0})


def test_counter_and_crc_are_filled_per_message_and_crc_is_autosar_profile_2():
    codec = CanCodec()
    frames = [sensors(codec, 0.1 * i) for i in range(18)]
    counters = [f.data[1] & 0xF for f in frames]
    assert counters == [i % 16 for i in range(18)]
    assert (codec.encode("SUP_CMD", {"FtcState": 0, "IsolatedCorner": 0, "CompForceFL": 0,
                                     "CompForceFR": 0, "CompForceRL": 0, "CompForceRR": 0}).data[1] & 0xF) == 0
    data_id = codec.info("PLANT_SENSORS_FR").e2e_data_id
    for frame in frames:
        expected = crccheck.crc.Crc8Autosar().calc(bytes(frame.data[1:]) + bytes([data_id]))
        assert frame.data[0] == expected


def monitor_with(frames, times):
    monitor = RxMonitor(CanCodec())
    return monitor, [monitor.receive(f, t) for f, t in zip(frames, times)]


def test_checker_accepts_a_clean_sequence_across_the_counter_wrap():
    codec = CanCodec()
    frames = [sensors(codec) for _ in range(40)]
    monitor, results = monitor_with(frames, np.arange(40) * 0.005)
    assert all(r.status is E2EStatus.OK for r in results)
    assert monitor.counts.ok == 40 and monitor.counts.errors == 0


def test_checker_catches_a_flipped_bit():
    codec = CanCodec()
    frames = [sensors(codec) for _ in range(3)]
    corrupted = bytearray(frames[1].data)
    corrupted[5] ^= 0x10
    frames[1].data = corrupted
    frames.append(sensors(codec))
    monitor, results = monitor_with(frames, [0.0, 0.005, 0.010, 0.015])
    # E2EMaxDeltaCounter 1: the frame after the damaged one is a wrong sequence (data not used),
    # the next one continues it and resynchronises
    assert [r.status for r in results] == [E2EStatus.OK, E2EStatus.CRC_ERROR, E2EStatus.WRONG_SEQUENCE,
                                           E2EStatus.OK_SOME_LOST]
    assert [r.valid for r in results] == [True, False, False, True]
    assert monitor.counts.crc_errors == 1 and monitor.counts.wrong_sequence == 1 and monitor.counts.resyncs == 1


def test_checker_catches_a_repeated_counter():
    codec = CanCodec()
    first, second = sensors(codec), sensors(codec)
    monitor, results = monitor_with([first, second, second], [0.0, 0.005, 0.010])
    assert results[2].status is E2EStatus.REPEATED and not results[2].valid
    assert monitor.counts.repeated == 1


def test_a_counter_jump_beyond_max_delta_is_not_used_until_the_new_sequence_holds():
    codec = CanCodec()
    frames = [sensors(codec) for _ in range(7)]
    monitor, results = monitor_with([frames[0], frames[1], frames[4], frames[5], frames[6]],
                                    [0, 0.005, 0.02, 0.025, 0.03])
    assert [r.status for r in results] == [E2EStatus.OK, E2EStatus.OK, E2EStatus.WRONG_SEQUENCE,
                                           E2EStatus.OK_SOME_LOST, E2EStatus.OK]
    assert not results[2].valid and results[3].valid  # a restarted sender is taken back after one more frame
    assert monitor.counts.wrong_sequence == 1 and monitor.counts.resyncs == 1
    assert monitor.per_message["PLANT_SENSORS_FR"].wrong_sequence == 1


def test_a_rogue_frame_with_a_valid_crc_neither_passes_nor_moves_the_sequence():
    """A second sender's frame, counter skipped ahead or one behind (valid CRC), mid-stream: rejected,
    and the genuine frames around it stay OK (the old check adopted its counter)."""
    genuine, rogue = CanCodec(), CanCodec()
    frames = [sensors(genuine) for _ in range(4)]
    ahead = [sensors(rogue, 9.0) for _ in range(4)][-1]  # counter 3 while the genuine stream is at 1
    behind = [sensors(CanCodec(), 9.0) for _ in range(1)][-1]  # counter 0, again
    stream = [frames[0], frames[1], ahead, frames[2], behind, frames[3]]
    monitor, results = monitor_with(stream, np.arange(6) * 0.005)
    assert [r.status for r in results] == [E2EStatus.OK, E2EStatus.OK, E2EStatus.WRONG_SEQUENCE, E2EStatus.OK,
                                           E2EStatus.WRONG_SEQUENCE, E2EStatus.OK]
    assert [r.signals["AccSprung"] for r in results if r.valid] == [0.0] * 4
    assert monitor.counts.errors == 2 and monitor.counts.resyncs == 0


def test_a_frame_of_the_wrong_length_is_a_length_error_not_an_unknown_id():
    codec = CanCodec()
    good = codec.encode("ECU_FL_OUT", {"CurrentSetpoint": 1.0, "FaultEstimate": 0.0, "ResidualNorm": 0.0,
                                       "CornerMode": 0})
    assert len(good.data) == 6
    long = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=bytes(good.data) + b"\0\0")
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=bytes(good.data[:4]))
    monitor, results = monitor_with([long, short, good], [0.0, 0.005, 0.010])
    assert [r.status for r in results] == [E2EStatus.LENGTH_ERROR, E2EStatus.LENGTH_ERROR, E2EStatus.OK]
    assert monitor.counts.length_errors == 2 and monitor.counts.unknown_ids == 0 and monitor.counts.errors == 2


def test_a_raw_value_outside_the_dbc_range_makes_the_frame_invalid():
    """A setpoint raw 2047 (6.141 A, above the DBC's 0..6 A) with a valid CRC and counter: rejected."""
    codec = CanCodec()
    info = codec.info("ECU_FL_OUT")
    message = codec.database.get_message_by_name("ECU_FL_OUT")
    low, high = codec.signal_raw_range("ECU_FL_OUT", "CurrentSetpoint")
    raw = {"CurrentSetpoint": high + 1, "FaultEstimate": 0, "ResidualNorm": 0, "CornerMode": 0, "Counter": 0, "CRC": 0}
    data = bytearray(message.encode(raw, scaling=False, strict=False))
    data[0] = compute_profile2_crc(bytes(data), info.e2e_data_id)
    bad = can.Message(arbitration_id=info.frame_id, is_extended_id=False, data=bytes(data))
    result = RxMonitor(codec).receive(bad, 0.0, raw=True)
    assert result.status is E2EStatus.RANGE_ERROR and not result.valid
    physical = RxMonitor(codec)
    assert physical.receive(bad, 0.0).status is E2EStatus.RANGE_ERROR and physical.counts.range_errors == 1
    in_range = dict(raw, CurrentSetpoint=high)
    data = bytearray(message.encode(in_range, scaling=False, strict=False))
    data[0] = compute_profile2_crc(bytes(data), info.e2e_data_id)
    assert RxMonitor(codec).receive(can.Message(arbitration_id=info.frame_id, is_extended_id=False, data=bytes(data)),
                                    0.0).status is E2EStatus.OK


def test_max_delta_counter_and_sync_frames_come_from_the_dbc(tmp_path):
    text = CODEC.dbc_path.read_text()
    fr = CODEC.info("PLANT_SENSORS_FR").frame_id
    text = text.replace('BA_ "E2EProfile" BO_ 128 1;', f'BA_ "E2EProfile" BO_ 128 1;\nBA_ "E2EMaxDeltaCounter" BO_ {fr} 3;\n'
                        f'BA_ "E2ESyncCounterInit" BO_ {fr} 0;')
    path = tmp_path / "tolerant.dbc"
    path.write_text(text)
    codec = CanCodec(path)
    assert (codec.info("PLANT_SENSORS_FR").max_delta_counter, codec.info("PLANT_SENSORS_FR").sync_counter_init) == (3, 0)
    assert codec.info("PLANT_SENSORS_FL").max_delta_counter == 1  # the DBC's default
    frames = [sensors(codec) for _ in range(12)]
    monitor = RxMonitor(codec)
    statuses = [monitor.receive(frames[k], 0.005 * k).status for k in (0, 3, 10)]
    # a step of 3 is within the message's tolerance; a step of 7 resynchronises at once (SyncCounterInit 0)
    assert statuses == [E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.OK_SOME_LOST]
    assert monitor.counts.lost_frames == 2 and monitor.counts.resyncs == 1


def test_stale_message_times_out_after_n_periods_and_resynchronises():
    codec = CanCodec()
    monitor = RxMonitor(CanCodec())
    assert monitor.timed_out("PLANT_SENSORS_FR", 0.0)  # never received
    monitor.receive(sensors(codec), 1.0)
    period = 0.005
    assert not monitor.timed_out("PLANT_SENSORS_FR", 1.0 + TIMEOUT_PERIODS * period)
    assert monitor.timed_out("PLANT_SENSORS_FR", 1.0 + (TIMEOUT_PERIODS + 1) * period)
    assert monitor.counts.timeouts == 1
    for _ in range(5):
        sensors(codec)  # frames lost while timed out
    result = monitor.receive(sensors(codec), 2.0)  # a restarted sender: its first frame starts afresh
    assert result.status is E2EStatus.OK_SOME_LOST and not monitor.timed_out("PLANT_SENSORS_FR", 2.0)
    assert monitor.counts.resyncs == 1


def test_after_a_timeout_the_sequence_resumes_where_it_stopped():
    """In lockstep a stalled bench resumes with the next counter: taken at once, no resynchronisation."""
    codec = CanCodec()
    monitor = RxMonitor(codec)
    monitor.receive(sensors(codec), 1.0)
    assert monitor.timed_out("PLANT_SENSORS_FR", 3.0)
    assert monitor.receive(sensors(codec), 3.0).status is E2EStatus.OK


def test_repeated_frames_do_not_keep_a_message_alive():
    codec = CanCodec()
    monitor = RxMonitor(CanCodec())
    frame = sensors(codec)
    monitor.receive(frame, 0.0)
    for k in range(1, 20):
        monitor.receive(frame, k * 0.005)
    assert monitor.timed_out("PLANT_SENSORS_FR", 19 * 0.005)


def damaged(frame):
    data = bytearray(frame.data)
    data[5] ^= 0x10
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=False, data=bytes(data))


def test_state_machine_errors_outnumbering_the_frames_make_the_message_invalid_until_it_is_clean_again():
    """DBC defaults: window 4; VALID tolerates 2 errors in it; INVALID -> VALID with 2 OK and at
    most 1 error in the window. After three damaged frames in a row the next intact frame that
    the profile check accepts is still not used; the one after it is."""
    codec = CanCodec()
    frames = [sensors(codec) for _ in range(10)]
    stream = [frames[0], frames[1], *(damaged(f) for f in frames[2:5]), *frames[5:]]
    monitor, results = monitor_with(stream, np.arange(10) * 0.005)
    assert [r.state for r in results] == [E2EState.VALID] * 4 + [E2EState.INVALID] * 3 + [E2EState.VALID] * 3
    assert [r.valid for r in results] == [True, True, False, False, False, False, False, True, True, True]
    assert results[5].status is E2EStatus.WRONG_SEQUENCE  # counter 5 after 1: the profile check's own verdict
    assert results[6].status is E2EStatus.OK_SOME_LOST  # intact (the new sequence held), not used
    counts = monitor.per_message["PLANT_SENSORS_FR"]
    assert counts.invalid_entries == 1 and counts.not_valid_state == 1 and counts.crc_errors == 3
    assert monitor.state("PLANT_SENSORS_FR") is E2EState.VALID


def test_state_machine_two_errors_in_the_window_keep_the_message_valid():
    codec = CanCodec()
    frames = [sensors(codec) for _ in range(7)]
    stream = [frames[0], damaged(frames[1]), damaged(frames[2]), *frames[3:]]
    monitor, results = monitor_with(stream, np.arange(7) * 0.005)
    assert all(r.state is E2EState.VALID for r in results)
    assert monitor.counts.invalid_entries == 0 and monitor.counts.not_valid_state == 0


def test_state_machine_a_flood_of_damaged_frames_keeps_the_message_invalid_while_it_lasts():
    """Two damaged frames per genuine one: the genuine frames pass the profile check, but the
    channel goes INVALID (their data unused) until the flood has ended and the window is clean."""
    codec = CanCodec()
    genuine = [sensors(codec) for _ in range(12)]
    stream, times = [], []
    for k, frame in enumerate(genuine):
        for j, f in enumerate(([damaged(frame)] * 2 if k < 6 else []) + [frame]):
            stream.append(f)
            times.append(0.005 * k + 0.001 * j)
    monitor, results = monitor_with(stream, times)
    assert [r.signals["Counter"] for r in results if r.valid] == [0, 1, 7, 8, 9, 10, 11]
    assert monitor.counts.invalid_entries == 1 and monitor.counts.not_valid_state == 5
    assert monitor.counts.crc_errors == 12


def test_state_machine_restarts_from_nodata_after_the_timeout():
    """No intact frame for the message's timeout: the machine starts again, and a restarted sender's
    first frame is used as at start."""
    codec = CanCodec()
    frames = [sensors(codec) for _ in range(3)]
    monitor = RxMonitor(codec)
    monitor.receive(frames[0], 0.0)
    for k in (1, 2):
        monitor.receive(damaged(frames[k]), 0.005 * k)
    assert monitor.receive(damaged(frames[2]), 0.015).state is E2EState.INVALID
    result = monitor.receive(sensors(codec), 0.015 + (TIMEOUT_PERIODS + 1) * 0.005)  # counter 3, after a gap
    assert result.state is E2EState.VALID and result.valid


def test_state_machine_parameters_come_from_the_dbc(tmp_path):
    text = CODEC.dbc_path.read_text()
    fr = CODEC.info("PLANT_SENSORS_FR").frame_id
    strict = text.replace('BA_ "E2EProfile" BO_ 128 1;', f'BA_ "E2EProfile" BO_ 128 1;\n'
                          f'BA_ "E2EMaxErrorStateValid" BO_ {fr} 0;\nBA_ "E2EMinOkStateInvalid" BO_ {fr} 3;')
    path = tmp_path / "strict.dbc"
    path.write_text(strict)
    codec = CanCodec(path)
    config = codec.info("PLANT_SENSORS_FR").state_machine
    assert (config.window_size, config.max_error_valid, config.min_ok_invalid) == (4, 0, 3)
    assert codec.info("PLANT_SENSORS_FL").state_machine.max_error_valid == 2  # the DBC's default
    frames = [sensors(codec) for _ in range(8)]
    monitor = RxMonitor(codec)
    results = [monitor.receive(f, 0.005 * k) for k, f in enumerate([frames[0], damaged(frames[1]), *frames[2:]])]
    # one error is already too many; back to VALID with 3 OK once the error left the window of 4
    assert [r.valid for r in results] == [True, False, False, False, False, True, True, True]
    broken = text.replace('BA_ "E2EProfile" BO_ 128 1;', f'BA_ "E2EProfile" BO_ 128 1;\nBA_ "E2EMinOkStateValid" BO_ {fr} 9;')
    path.write_text(broken)
    with pytest.raises(CodecError, match="PLANT_SENSORS_FR: E2EMinOkStateValid must be 0..E2EWindowSize"):
        CanCodec(path)


def test_unprotected_truth_frames_decode_without_e2e():
    codec = CanCodec()
    frame = codec.encode("TRUTH_BODY", {"Roll": 0.01, "Pitch": -0.02, "HeaveAcc": 1.5, "Heave": 0.003})
    result = RxMonitor(CanCodec()).receive(frame, 0.0)
    assert result.status is E2EStatus.UNPROTECTED and result.signals["Roll"] == pytest.approx(0.01)


@pytest.mark.parametrize("text, message", [
    ("VERSION \"\"\nBO_ 1 X: 8 A\n SG_ S : 0|70@1+ (1,0) [0|1] \"\" B\n", "malformed"),
    ("this is not a dbc", "malformed"),
])
def test_malformed_dbc_is_one_clear_error(tmp_path, text, message):
    path = tmp_path / "bad.dbc"
    path.write_text(text)
    with pytest.raises(CodecError, match=message) as info:
        CanCodec(path)
    assert "\n" not in str(info.value)


def test_missing_dbc_is_a_clear_error(tmp_path):
    with pytest.raises(CodecError, match="does not exist"):
        CanCodec(tmp_path / "none.dbc")


@pytest.mark.parametrize("road, duration, fault, current_a", [
    ("T1", 20.0, ("FL", 0.5, 0.0), 0.0), ("T1", 20.0, ("FL", 0.5, 0.0), 6.0),
    ("T2", 6.0, ("FL", 0.2, 1.5), 6.0), ("iso8608:E", 10.0, (None, 1.0, 0.0), 6.0),
])
def test_signal_ranges_cover_the_paper_scenarios(road, duration, fault, current_a):
    from plant_sim import dynamics
    from plant_sim.leak_fault import LeakFault
    from plant_sim.roads import road_from_spec
    from plant_sim.simulation import PlantSimulation, run_open_loop
    sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, duration, 0), duration, fault=LeakFault(*fault))
    truth, _ = run_open_loop(sim, current_a)
    checks = [("PLANT_SENSORS_FL", "AccSprung", dynamics.OUT_ACC_S),
              ("PLANT_SENSORS_FL", "AccUnsprung", dynamics.OUT_ACC_US),
              ("PLANT_SENSORS_FL", "SuspDeflection", dynamics.OUT_ZDEF),
              ("PLANT_SENSORS_FL", "SuspDeflectionRate", dynamics.OUT_ZDEFDOT),
              ("ECU_FL_OUT", "FaultEstimate", dynamics.OUT_FDELTA),
              ("TRUTH_FDELTA", "FDeltaFL", dynamics.OUT_FDELTA),
              ("TRUTH_DAMPER_FORCE", "DamperForceFL", dynamics.OUT_FORCE)]
    for message, signal, column in checks:
        low, high = CODEC.signal_range(message, signal)
        values = truth[:, column:column + 4]
        assert low <= values.min() and values.max() <= high, (message, signal)
    for signal, column in (("Roll", dynamics.OUT_ROLL), ("Pitch", dynamics.OUT_PITCH),
                           ("HeaveAcc", dynamics.OUT_HEAVE_ACC), ("Heave", dynamics.OUT_HEAVE)):
        low, high = CODEC.signal_range("TRUTH_BODY", signal)
        assert low <= truth[:, column].min() and truth[:, column].max() <= high, signal


def test_cycle_arithmetic_of_the_alive_counter_is_the_dbcs():
    bits = CanCodec().database.get_message_by_name("PLANT_SYNC").get_signal_by_name("Counter").length
    assert COUNTER_MODULO == 2 ** bits == 16
    assert counter_of(33) == 1 and previous_counter(0) == 15
    assert next_cycle(0, None, 5) == 5  # the first frame: its own counter
    assert next_cycle(17, 1, 2) == 18 and next_cycle(17, 1, 4) == 20  # one step; two frames lost
    assert next_cycle(17, 1, 1) == 33  # a repeated counter is a full turn later
    assert latest_cycle_with(15, 33) == 31 and latest_cycle_with(1, 33) == 33


def test_wire_layout_is_read_from_the_dbc():
    layout = wire_layout()
    assert layout.nodes == ("PLANT", "ECU_FL", "ECU_FR", "ECU_RL", "ECU_RR", "SUPERVISOR")
    assert layout.corners == ("FL", "FR", "RL", "RR")
    assert layout.sensor_signals == ("AccSprung", "AccUnsprung", "SuspDeflection", "SuspDeflectionRate")


def test_a_wrapped_cycle_count_is_placed_nearest_the_reference_cycle():
    assert nearest_cycle(3, 65536, 2) == 3 and nearest_cycle(3, 65536, 4) == 3  # just after or before
    assert nearest_cycle(65535, 65536, 65536 + 1) == 65535
    assert nearest_cycle(2, 65536, 65536 + 1) == 65536 + 2
    assert nearest_cycle(0, 65536, -1) == 0  # before the first sync


def test_a_frame_that_names_the_plant_cycle_is_used_only_for_the_current_cycle_or_the_one_before():
    """PlantCycle messages (E2ECounterSource): once a PLANT_SYNC is seen, a corner output counts by
    the cycle it names. A corner that fell behind while the plant ran on is taken back with its
    first frame of the current cycle (its counter jumped); a frame of a future cycle, or one older
    than the one already used, is not."""
    plant, corner = CanCodec(), CanCodec()
    monitor = RxMonitor(CanCodec())
    output = {"CurrentSetpoint": 1.0, "FaultEstimate": 0.0, "ResidualNorm": 0.0, "CornerMode": 1}
    t = 0.0

    def sync(k):
        nonlocal t
        t += 0.001  # a lockstep bench racing on: nothing times out
        return monitor.receive(plant.encode("PLANT_SYNC", {"RunState": 1, "TimingMode": 0}, cycle=k), t)

    def out(k):
        return monitor.receive(corner.encode("ECU_FL_OUT", output, cycle=k), t).status

    sync(5)
    assert out(5) is E2EStatus.OK
    for k in range(6, 13):
        sync(k)
    assert out(17) is E2EStatus.WRONG_SEQUENCE  # a future cycle's
    assert out(10) is E2EStatus.WRONG_SEQUENCE  # two cycles behind the current one
    assert out(12) is E2EStatus.OK_SOME_LOST and monitor.counts.lost_frames == 6  # taken back at once
    assert out(12) is E2EStatus.REPEATED
    sync(13)
    assert out(11) is E2EStatus.WRONG_SEQUENCE  # older than the one used
    assert out(13) is E2EStatus.OK


@pytest.mark.parametrize("timeout_scale", [1.0, 10.0])
def test_the_timeout_scale_stretches_the_windows_in_which_a_future_cycles_frame_is_rejected(timeout_scale):
    """On a host far slower than the target (User-Mode Linux) a partner's answer can come more
    than ``timeout_periods`` periods of wall clock after the sync: with the windows as they are,
    the plant cycle and the message have both expired by then and a forged frame of a future
    cycle is taken as a fresh start; with ``timeout_scale`` 10 the same 0.3 s is inside every
    window and the frame is still a wrong sequence."""
    plant, corner = CanCodec(), CanCodec()
    monitor = RxMonitor(CanCodec(), timeout_scale=timeout_scale)
    output = {"CurrentSetpoint": 1.0, "FaultEstimate": 0.0, "ResidualNorm": 0.0, "CornerMode": 1}
    monitor.receive(plant.encode("PLANT_SYNC", {"RunState": 1, "TimingMode": 0}, cycle=5), 0.0)
    assert monitor.receive(corner.encode("ECU_FL_OUT", output, cycle=5), 0.001).status is E2EStatus.OK
    late = monitor.receive(corner.encode("ECU_FL_OUT", output, cycle=17), 0.3).status  # 60 periods on
    if timeout_scale == 1.0:
        assert late is E2EStatus.OK_SOME_LOST  # taken back as a sender that fell behind
    else:
        assert late is E2EStatus.WRONG_SEQUENCE


def test_the_codecs_crc_is_cantools_profile2_crc_for_every_message_and_random_payloads():
    """The codec's table-driven CRC (fast path for every frame sent and received) is the profile 2
    CRC cantools computes, for every protected message's length and data ID and for every data ID."""
    from dbc.codec import profile2_crc
    rng = np.random.default_rng(3)
    protected = [info for info in CODEC.messages() if info.e2e_data_id is not None]
    assert protected
    cases = [(info.length, info.e2e_data_id) for info in protected] + [(8, data_id) for data_id in range(256)]
    for length, data_id in cases:
        for _ in range(20):
            payload = bytes(rng.integers(0, 256, length, dtype=np.uint8))
            assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id), (length, data_id)


def test_the_codecs_raw_bit_packing_is_cantools_for_every_message_and_random_values():
    """Raw frames are packed and unpacked by the codec's own bit plan (fast path: the nodes send and
    receive raw counts): the same bytes as cantools' encode and the same values as its decode, for
    every message, random payloads and random in-range values (signed signals' negative ones too);
    the receivers' ``decode_checked_raw`` gives the same values and ``out_of_range``'s verdict."""
    rng = np.random.default_rng(8)
    out_of_range_seen = set()
    for info in CODEC.messages():
        message = CODEC.database.get_message_by_name(info.name)
        for _ in range(200):
            payload = bytes(rng.integers(0, 256, info.length, dtype=np.uint8))
            _, ours = CODEC.decode(info.frame_id, payload, raw=True)
            theirs = message.decode(payload, scaling=False, decode_choices=False)
            assert ours == theirs and list(ours) == list(theirs), info.name
            # the receivers' one-pass form: the same values, and the range check of out_of_range
            checked, in_range = CODEC.decode_checked_raw(info, payload)
            assert checked == theirs and list(checked) == list(theirs), info.name
            assert in_range == (not CODEC.out_of_range(info, theirs, raw=True)), info.name
            if not in_range:
                out_of_range_seen.add(info.name)
            assert all(type(v) is int for v in ours.values())
            names = [n for n in CODEC.signal_names(info.name)]
            values = {n: int(rng.integers(CODEC.signal_raw_range(info.name, n)[0],
                                          CODEC.signal_raw_range(info.name, n)[1] + 1)) for n in names}
            frame = CODEC.encode(info.name, values, raw=True)
            reference = dict(values)
            if info.e2e_data_id is not None:
                reference.update(Counter=CODEC.decode(info.frame_id, frame.data, raw=True)[1]["Counter"], CRC=0)
            expected = bytearray(message.encode(reference, scaling=False, strict=False))
            if info.e2e_data_id is not None:
                expected[0] = compute_profile2_crc(bytes(expected), info.e2e_data_id)
            assert bytes(frame.data) == bytes(expected), info.name
    assert len(out_of_range_seen) >= 5  # random payloads do reach values past the DBC ranges


def test_the_sensor_counts_are_the_quantised_values_in_lsb_units():
    """``sensor_quantiser(...).counts`` (compiled, element by element: the plant's and the in-process
    benches') is numpy's rint(quantise(x) / lsb) on random values, values past the ranges, and exact
    half-LSB ties."""
    from dbc.codec import sensor_quantiser
    quantise = sensor_quantiser(CODEC)
    rng = np.random.default_rng(4)
    span = quantise.high - quantise.low
    cases = [quantise.low + rng.random((500, 16)) * span, quantise.low - span * rng.random((50, 16)),
             quantise.high + span * rng.random((50, 16)),
             (rng.integers(-2000, 2000, (200, 16)) + 0.5) * quantise.lsb]
    for sensors in np.concatenate(cases):
        expected = np.rint(quantise(sensors) / quantise.lsb).astype(np.int64)
        assert np.array_equal(quantise.counts(sensors), expected)
