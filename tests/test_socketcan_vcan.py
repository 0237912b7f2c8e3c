"""Real SocketCAN on vcan0 (the ECUs' bus) and vcan1 (the bench's) with can-utils (run inside
User-Mode Linux by CI: hil/uml-run).

Skipped where vcan0 and vcan1 are not up (this kernel has no CAN); ``hil/uml-run`` brings them up.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import can
import pytest

from dbc.codec import CanCodec
from dbc.node_runtime import NodeShell
from dbc.bus import RECEIVE_BUFFER_BYTES, enlarge_receive_buffer, interface_is_up, kernel_drops, open_bus, receive_buffer_bytes
from hil.candump_log import read_log

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "suspension.dbc"
CODEC = CanCodec()
pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not (interface_is_up("vcan0") and interface_is_up("vcan1")),
                                 reason="vcan0 and vcan1 are not up (see hil/uml-run)"),
              pytest.mark.skipif(shutil.which("candump") is None, reason="can-utils not installed")]


def run(*command, timeout=900, **kwargs):
    return subprocess.run(list(command), capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kwargs)


def test_vcan_up_succeeds_and_is_idempotent():
    if os.geteuid() != 0:
        pytest.skip("needs root (as in UML)")
    first = run(str(ROOT / "hil" / "vcan-up"), "vcan0")
    second = run(str(ROOT / "hil" / "vcan-up"), "vcan0")
    assert first.returncode == 0 and second.returncode == 0, (first.stderr, second.stderr)
    assert interface_is_up("vcan0")
    extra = run(str(ROOT / "hil" / "vcan-up"), "vcan7")
    assert extra.returncode == 0 and interface_is_up("vcan7")
    down = run(str(ROOT / "hil" / "vcan-up"), "--down", "vcan7")
    assert down.returncode == 0 and not interface_is_up("vcan7")


def test_every_socketcan_bus_gets_a_large_buffer_and_a_small_ones_drops_are_counted():
    """Every bus open_bus gives (each node's, the logger's) rides out 3000 frames unread; a reader
    with a small buffer (64 KiB) loses some, and the count the nodes and the logger report
    (SO_MEMINFO) is exactly the frames it did not receive."""
    small = open_bus("socketcan:vcan0")
    large = open_bus("socketcan:vcan0")
    sender = open_bus("socketcan:vcan0")
    try:
        if os.geteuid() == 0:  # SO_RCVBUFFORCE passes net.core.rmem_max
            assert receive_buffer_bytes(large) >= RECEIVE_BUFFER_BYTES
        enlarge_receive_buffer(small, 1 << 15)  # (the kernel doubles it)
        assert receive_buffer_bytes(small) < 1 << 17
        assert kernel_drops(small) == 0
        sent = 3000
        for k in range(sent):
            sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=k.to_bytes(2, "big")))
        received = 0
        while small.recv(0.2) is not None:
            received += 1
        assert 0 < received < sent
        assert kernel_drops(small) == sent - received
        if os.geteuid() == 0:
            assert kernel_drops(large) == 0
            assert sum(1 for _ in iter(lambda: large.recv(0.2), None)) == sent
    finally:
        for bus in (small, large, sender):
            bus.shutdown()


def test_a_node_that_lost_frames_at_its_receive_buffer_says_so_in_its_summary(tmp_path):
    """A node's summary carries the kernel's drops at its socket (metrics.json lists them by node,
    ``frames_dropped_at_nodes``, and ``hil run`` warns)."""
    shell = NodeShell("ECU_FL", "socketcan:vcan0")
    sender = open_bus("socketcan:vcan0")
    try:
        enlarge_receive_buffer(shell.bus, 1 << 15)  # a node that does not read with a small buffer
        for k in range(3000):
            sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=k.to_bytes(2, "big")))
    finally:
        sender.shutdown()
        shell.close(str(tmp_path / "ECU_FL.json"))
    assert json.loads((tmp_path / "ECU_FL.json").read_text())["frames_dropped_by_kernel"] > 0


def test_kernel_receive_filters_take_effect():
    receiver = open_bus("socketcan:vcan0", can_filters=[{"can_id": 0x111, "can_mask": 0x7FF, "extended": False}])
    sender = open_bus("socketcan:vcan0")
    try:
        for can_id in (0x110, 0x111, 0x112, 0x111, 0x7A0):
            sender.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=b"\x01"))
        got = []
        while (msg := receiver.recv(0.5)) is not None:
            got.append(msg.arbitration_id)
        assert got == [0x111, 0x111]
        assert receiver._is_filtered  # python-can left the filtering to the kernel (CAN_RAW_FILTER)
    finally:
        receiver.shutdown()
        sender.shutdown()


@pytest.fixture(scope="module")
def captured_run(tmp_path_factory):
    """A hil run on vcan0 + vcan1 recorded by the real candump -L alongside our logger."""
    out = tmp_path_factory.mktemp("vcan_run")
    capture = out / "candump_real.log"
    with open(capture, "w") as handle:
        candump = subprocess.Popen(["candump", "-L", "vcan0", "vcan1"], stdout=handle, stderr=subprocess.PIPE)
        time.sleep(0.5)
        done = run(sys.executable, "-m", "hil.cli", "run", "--road", "T2", "--duration", "3", "--fault-corner",
                   "FR", "--alpha", "0.2", "--fault-time", "1.5", "--bus", "socketcan:vcan0", "--out", str(out / "run"))
        time.sleep(0.5)
        candump.send_signal(signal.SIGINT)
        candump.wait(10)
    assert done.returncode == 0, done.stderr
    return out


def test_hil_analyze_reproduces_the_metrics_from_a_real_candump_capture(captured_run, tmp_path):
    ours = json.loads((captured_run / "run" / "metrics.json").read_text())
    done = run(sys.executable, "-m", "hil.cli", "analyze", str(captured_run / "candump_real.log"), "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr
    theirs = json.loads((tmp_path / "metrics.json").read_text())
    assert theirs["isolated_corner"] == ours["isolated_corner"] == "FR"
    for key in ("roll_rms_rad", "pitch_rms_rad", "heave_acc_rms_mps2", "isolation_time_s", "fault_estimate_rel_rms_error",
                "max_current_a", "e2e_errors", "sim_s"):
        assert theirs[key] == pytest.approx(ours[key], rel=1e-9), key
    assert theirs["frames_in_log"] >= ours["frames_logged"]  # candump started first, stopped last
    # the truth frames came over vcan1 only; the ECUs' bus alone meets the load goal
    real = (captured_run / "candump_real.log").read_text().splitlines()
    truth_ids = {CODEC.info(m.name).frame_id for m in CODEC.messages("Bench")}
    assert {f.channel for f in read_log(real) if f.can_id in truth_ids} == {"vcan1"}
    assert {f.channel for f in read_log(real) if f.can_id not in truth_ids} == {"vcan0"}
    assert ours["bench_bus_load_percent"] > 0


def _payloads(lines):
    sequences = defaultdict(list)
    for frame in read_log(lines):
        sequences[frame.can_id].append(frame.data)
    return sequences


def test_canplayer_replays_our_log_and_the_stream_matches(captured_run, tmp_path):
    ours = (captured_run / "run" / "candump.log").read_text().splitlines()
    replay = tmp_path / "replayed.log"
    with open(replay, "w") as handle:
        candump = subprocess.Popen(["candump", "-L", "vcan0", "vcan1"], stdout=handle)
        time.sleep(0.5)
        done = run("canplayer", "-I", str(captured_run / "run" / "candump.log"), timeout=600)
        time.sleep(0.5)
        candump.send_signal(signal.SIGINT)
        candump.wait(10)
    assert done.returncode == 0, done.stderr
    assert _payloads(replay.read_text().splitlines()) == _payloads(ours)


def test_candump_piped_into_cantools_decode_shows_our_signals(captured_run):
    # only three IDs, so that a slow machine's cantools keeps up (candump drops what it cannot pass on)
    shell = (f"(candump vcan0,101:7FF,120:7FF,112:7FF | {sys.executable} -m cantools decode {DBC} "
             f"> {captured_run}/decoded.txt) & "
             f"sleep 1; canplayer -I {captured_run}/run/candump.log; sleep 0.5; pkill -INT -x candump; wait")
    done = run("bash", "-c", shell)
    assert done.returncode == 0, done.stderr
    decoded = (captured_run / "decoded.txt").read_text()
    assert "PLANT_SENSORS_FL(" in decoded and "SuspDeflectionRate:" in decoded
    assert "ECU_FR_OUT(" in decoded and "CurrentSetpoint:" in decoded
    assert "IsolatedCorner: FR" in decoded
