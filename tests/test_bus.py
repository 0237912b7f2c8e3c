"""Bus selection and the embedded bus: nodes in separate processes see each other like on CAN."""

import fcntl
import json
import os
import pty
import select
import signal
import socket
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import can
import pytest

from dbc import embedded_bus as hub_module
from dbc.bus import (RECEIVE_BUFFER_BYTES, BusError, BusSpec, enlarge_receive_buffer, interface_is_up, network_spec,
                     open_bus, parse_bus_spec)
from dbc.embedded_bus import EmbeddedBusClient, EmbeddedBusProcess, EmbeddedBusServer
from dbc.node_runtime import NodeError, NodeShell
from hil.bus_run import Bench, bus_for_run

NODE = str(Path(__file__).with_name("bus_node.py"))
ROOT = Path(__file__).resolve().parents[1]
VCAN_UP = str(ROOT / "hil" / "vcan-up")


@pytest.fixture
def embedded_server():
    with EmbeddedBusProcess() as server:
        yield server


def test_six_processes_each_receive_every_other_frame_in_sender_order(embedded_server, tmp_path):
    n_nodes, n_frames = 6, 300
    procs = [subprocess.Popen([sys.executable, NODE, "exchange", f"embedded:{embedded_server.url}",
                               str(i), str(n_nodes), str(n_frames), str(tmp_path / f"node{i}.json")],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for i in range(n_nodes)]
    try:
        for proc in procs:  # a barrier, not a start time: six interpreters starting on two cores took > 2 s
            assert proc.stdout.readline().strip() == "READY"
        for proc in procs:
            proc.stdin.write("GO\n")
            proc.stdin.close()
        for proc in procs:
            assert proc.wait(60) == 0
    finally:  # (a node that failed to join leaves the others waiting at the barrier)
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for i in range(n_nodes):
        received = json.loads((tmp_path / f"node{i}.json").read_text())
        assert set(received) == {str(j) for j in range(n_nodes) if j != i}
        for sender, seqs in received.items():
            assert seqs == list(range(n_frames)), f"node {i} from {sender}"


def test_client_fails_within_a_second_when_the_server_is_killed(embedded_server):
    client = subprocess.Popen([sys.executable, NODE, "block", f"embedded:{embedded_server.url}"],
                              stdout=subprocess.PIPE, text=True)
    assert client.stdout.readline().strip() == "READY"
    killed_at = time.monotonic()
    embedded_server.process.kill()
    assert client.wait(5) == 3
    elapsed = time.monotonic() - killed_at
    out = client.stdout.read()
    assert out.startswith("DOWN") and "went away" in out
    assert elapsed < 1.0


def _hub():
    server = EmbeddedBusServer()
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    return server


def _wait_for(condition, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not condition():
        time.sleep(0.02)
    return condition()


def test_a_killed_client_is_dropped_and_its_queue_freed():
    """SIGKILL clients while the bus is flooded: the hub drops them and keeps serving the rest."""
    server = _hub()
    sender = EmbeddedBusClient(server.url)
    receiver = EmbeddedBusClient(server.url)
    flooding = threading.Event()
    flooding.set()

    def flood():
        while flooding.is_set():
            sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01" * 8))

    try:
        victims = [subprocess.Popen([sys.executable, NODE, "block", f"embedded:{server.url}"],
                                    stdout=subprocess.PIPE, text=True) for _ in range(3)]
        for victim in victims:
            assert victim.stdout.readline().strip() == "READY"
        assert _wait_for(lambda: len(server.clients) == 5)
        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        time.sleep(0.3)
        for victim in victims:
            victim.send_signal(signal.SIGKILL)
            victim.wait()
        assert _wait_for(lambda: len(server.clients) == 2)
        flooding.clear()
        flooder.join()
        sender.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"end"))
        last = None
        while (msg := receiver.recv(1.0)) is not None:
            last = msg
        assert last is not None and last.arbitration_id == 0x7FF  # the survivor got everything, in order
    finally:
        flooding.clear()
        sender.shutdown()
        receiver.shutdown()
        server.shutdown()
        server.server_close()


def test_a_client_that_stops_reading_is_dropped_not_waited_for():
    """A frozen node must not stall the bus: past MAX_QUEUE_BYTES of backlog the hub drops it."""
    import dbc.embedded_bus as hub
    server = _hub()
    old_limit, hub.MAX_QUEUE_BYTES = hub.MAX_QUEUE_BYTES, 64 << 10
    frozen = EmbeddedBusClient(server.url)  # never reads
    sender = EmbeddedBusClient(server.url)
    try:
        assert _wait_for(lambda: len(server.clients) == 2)
        for _ in range(200_000):
            sender.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x00" * 8))
            if len(server.clients) == 1:
                break
        assert _wait_for(lambda: len(server.clients) == 1)
        sender.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=b"\x00"))  # still served
    finally:
        hub.MAX_QUEUE_BYTES = old_limit
        frozen.shutdown()
        sender.shutdown()
        server.shutdown()
        server.server_close()


def test_frames_keep_their_fields_across_the_hub(embedded_server):
    sender = open_bus(f"embedded:{embedded_server.url}")
    receivers = [open_bus(f"embedded:{embedded_server.url}") for _ in range(2)]
    time.sleep(0.1)
    sent = [can.Message(arbitration_id=0x1ABCDE0, is_extended_id=True, data=b"\x01\x02", timestamp=12.5),
            can.Message(arbitration_id=0x7A0, is_extended_id=False, is_remote_frame=True, dlc=3),
            can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True,
                        data=bytes(range(12)))]
    before_s = time.time()
    for msg in sent:
        sender.send(msg)
    got = [[receiver.recv(1.0) for _ in sent] for receiver in receivers]
    after_s = time.time()
    for a, b in zip(sent, got[0]):
        assert b is not None and a.equals(b, timestamp_delta=None), (a, b)
    # stamped by the hub at its arrival there (a sender's old time, e.g. a log's replayed, replaced),
    # the same stamp for every receiver, as SocketCAN's kernel stamps a frame
    assert all(before_s <= frame.timestamp <= after_s for frame in got[0])
    assert [f.timestamp for f in got[0]] == [f.timestamp for f in got[1]]
    sender.shutdown()
    for receiver in receivers:
        receiver.shutdown()


def test_send_many_is_one_write_and_arrives_as_the_frames_one_by_one(embedded_server, monkeypatch):
    sender = open_bus(f"embedded:{embedded_server.url}")
    receiver = open_bus(f"embedded:{embedded_server.url}")
    time.sleep(0.1)
    sent = [can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i] * (i % 9)), timestamp=i)
            for i in range(20)]
    writes = []
    real_write = sender._write
    monkeypatch.setattr(sender, "_write", lambda records: (writes.append(len(records)), real_write(records)))
    sender.send_many(sent)
    got = [receiver.recv(1.0) for _ in sent]
    assert len(writes) == 1
    for a, b in zip(sent, got):
        assert b is not None and a.equals(b, timestamp_delta=None), (a, b)
    assert receiver.recv(0.1) is None
    sender.shutdown()
    receiver.shutdown()


class _RecordingBus:
    def __init__(self, batching: bool):
        self.calls = []
        if batching:
            self.send_many = lambda frames: self.calls.append(("many", [f.arbitration_id for f in frames]))

    def send(self, frame):
        self.calls.append(("one", frame.arbitration_id))


def test_a_node_batch_sends_each_buses_run_of_frames_together_in_order(embedded_server):
    shell = NodeShell("PLANT", f"embedded:{embedded_server.url}")
    ecu, bench, plain = _RecordingBus(True), _RecordingBus(True), _RecordingBus(False)
    info = shell.codec.info
    with shell.batch():
        for bus, name in ((ecu, "PLANT_SYNC"), (ecu, "HB_PLANT"), (bench, "TRUTH_SYNC"), (ecu, "HB_PLANT"),
                          (plain, "PLANT_SYNC"), (plain, "HB_PLANT")):
            shell._transmit(bus, can.Message(arbitration_id=info(name).frame_id, is_extended_id=False))
        assert ecu.calls == bench.calls == plain.calls == []  # nothing leaves before the batch ends
    sync, hb, truth = (info(n).frame_id for n in ("PLANT_SYNC", "HB_PLANT", "TRUTH_SYNC"))
    assert ecu.calls == [("many", [sync, hb]), ("one", hb)]
    assert bench.calls == [("one", truth)]
    assert plain.calls == [("one", sync), ("one", hb)]  # a bus without send_many: frame by frame
    assert shell.frames_sent == 6
    shell.close()


def test_a_hello_with_a_malformed_filter_is_dropped_and_the_hub_serves_on(embedded_server):
    import socket
    host, port, _ = hub_module.parse_url(embedded_server.url)
    rogue = socket.create_connection((host, port), timeout=2.0)
    rogue.sendall(json.dumps({"version": 1, "filters": [{"can_mask": 0x7FF}]}).encode() + b"\n")
    assert rogue.recv(16) == b""  # closed by the hub, no OK
    rogue.close()
    sender = open_bus(f"embedded:{embedded_server.url}")
    receiver = EmbeddedBusClient(embedded_server.url, can_filters=[{"can_id": 0x123, "can_mask": 0x7FF,
                                                                    "extended": False}])
    time.sleep(0.1)
    for can_id in (0x124, 0x123):
        sender.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=b"\x01"))
    got = receiver.recv(1.0)
    assert got is not None and got.arbitration_id == 0x123 and receiver.recv(0.1) is None
    sender.shutdown()
    receiver.shutdown()


def test_filters_given_at_construction_take_effect(embedded_server):
    receiver = open_bus(f"embedded:{embedded_server.url}",
                        can_filters=[{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}])
    sender = open_bus(f"embedded:{embedded_server.url}")
    time.sleep(0.1)
    for can_id in (0x100, 0x101, 0x102, 0x101):
        sender.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=b"\x00"))
    got = []
    while (msg := receiver.recv(0.5)) is not None:
        got.append(msg.arbitration_id)
    assert got == [0x101, 0x101]
    receiver.shutdown()
    sender.shutdown()


def test_shutdown_is_bounded_when_the_server_is_frozen(embedded_server):
    client = open_bus(f"embedded:{embedded_server.url}")
    os.kill(embedded_server.pid, signal.SIGSTOP)
    try:
        started = time.monotonic()
        client.shutdown()
        assert time.monotonic() - started < 2.0
    finally:
        os.kill(embedded_server.pid, signal.SIGCONT)


def test_joining_a_missing_server_is_a_clear_error():
    with pytest.raises(BusError, match="connection refused"):
        open_bus("embedded:1")


def test_embedded_without_a_running_server_says_how_to_start_one(monkeypatch, tmp_path):
    monkeypatch.delenv("FTC_EMBEDDED_BUS", raising=False)
    monkeypatch.setattr(hub_module, "default_state_file", lambda: tmp_path / "none.json")
    with pytest.raises(BusError, match="hil bus start"):
        open_bus("embedded")


def test_embedded_follows_the_environment_variable(embedded_server, monkeypatch):
    monkeypatch.setenv("FTC_EMBEDDED_BUS", embedded_server.url)
    bus = open_bus("embedded")
    assert isinstance(bus, EmbeddedBusClient) and bus.url == embedded_server.url
    bus.shutdown()


@pytest.mark.skipif(interface_is_up("vcan0"), reason="vcan0 is up on this machine")
def test_auto_picks_the_embedded_bus_where_vcan0_is_absent():
    assert parse_bus_spec("auto") == BusSpec("embedded", None)


@pytest.mark.skipif(os.path.exists("/sys/class/net/vcan0"), reason="vcan0 exists here")
def test_socketcan_vcan0_fails_clearly_where_it_does_not_exist():
    with pytest.raises(BusError) as info:
        open_bus("socketcan:vcan0")
    text = str(info.value)
    assert "socketcan:vcan0" in text and ("no network interface" in text or "no SocketCAN" in text)
    assert "embedded" in text


@pytest.mark.parametrize("spec, message", [("nonsense", "not INTERFACE:CHANNEL"),
                                           ("bogus:can0", "unknown python-can interface")])
def test_bad_bus_specs_are_refused(spec, message):
    with pytest.raises(BusError, match=message):
        parse_bus_spec(spec)


def test_no_spec_honours_python_can_configuration(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    bus = open_bus(None)
    assert bus.channel_info == "Virtual bus channel from-env"
    bus.shutdown()


def test_python_can_opens_the_embedded_bus_as_its_interface_embedded(embedded_server):
    """The pyproject entry point (group can.interface): can.Bus knows the embedded bus."""
    bus = can.Bus(interface="embedded", channel=embedded_server.url)
    sender = open_bus(f"embedded:{embedded_server.url}")
    time.sleep(0.1)
    sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x05\x06"))
    got = bus.recv(2.0)
    assert isinstance(bus, EmbeddedBusClient)
    assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x05\x06"
    bus.shutdown()
    sender.shutdown()


def test_can_logger_joins_and_records_a_running_bus(embedded_server, tmp_path):
    log = tmp_path / "recorded.log"
    # SIGINT at its default in the child: a pytest started in the background (bash without job
    # control, nohup) has it ignored, the child inherits that, and can.logger never stopped
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "embedded", "-c", embedded_server.url,
                               "-f", str(log)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        lines = []
        while not any(line.startswith("Can Logger") for line in lines):  # printed once the bus is open
            line = logger.stdout.readline()
            assert line, f"can.logger ended: {''.join(lines)}"
            lines.append(line)
        sender = open_bus(f"embedded:{embedded_server.url}")
        sent = [can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i, 0xAA])) for i in range(5)]
        for msg in sent:
            sender.send(msg)
        sender.shutdown()
        time.sleep(0.5)
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(10)
        except subprocess.TimeoutExpired:
            logger.kill()
            pytest.fail(f"can.logger did not stop within 10 s of SIGINT: {logger.stdout.read()[-2000:]}")
    recorded = [m for m in can.LogReader(str(log))]
    assert [(m.arbitration_id, bytes(m.data)) for m in recorded] == [(m.arbitration_id, bytes(m.data)) for m in sent]


def test_hil_run_without_a_bus_honours_python_can_configuration(monkeypatch, tmp_path):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench")
    assert parse_bus_spec(bus_for_run(None, Bench(tmp_path))) == BusSpec(None, None)


@pytest.mark.skipif(interface_is_up("vcan0"), reason="vcan0 is up on this machine")
def test_hil_run_auto_never_joins_a_hub_it_did_not_start(embedded_server, monkeypatch, tmp_path):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.setenv("FTC_EMBEDDED_BUS", embedded_server.url)  # another run's hub
    bench = Bench(tmp_path)
    try:
        spec = bus_for_run(None, bench)
        assert bench.server is not None and spec == f"embedded:{bench.server.url}"
        assert bench.server.url != embedded_server.url
        assert bus_for_run("embedded", Bench(tmp_path)) == f"embedded:{embedded_server.url}"  # named: joined
    finally:
        bench.stop()


def run_vcan_up(*args, as_user=None):
    if as_user is None:
        return subprocess.run([VCAN_UP, *args], capture_output=True, text=True)
    # As another user, bash reads the script from stdin (opened by us), so the test does not
    # depend on that user being able to reach the checkout.
    cmd = ["setpriv", f"--reuid={as_user}", f"--regid={as_user}", "--clear-groups",
           "bash", "-s", "--", *args]
    with open(VCAN_UP) as script:
        return subprocess.run(cmd, stdin=script, capture_output=True, text=True, cwd="/")


def test_vcan_up_help_documents_the_exit_codes():
    result = run_vcan_up("--help")
    assert result.returncode == 0
    for code in ("0 ", "1 ", "2 ", "3 ", "4 "):
        assert f"\n  {code}" in result.stdout


def test_vcan_up_refuses_bad_usage():
    assert run_vcan_up("--bogus").returncode == 1
    assert run_vcan_up("bad name!").returncode == 1


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop privileges")
def test_vcan_up_without_root_says_so():
    result = run_vcan_up(as_user=65534)
    assert result.returncode == 2 and "root" in result.stderr


def _kernel_has_vcan():
    return os.path.exists("/sys/module/vcan") or os.path.exists("/sys/class/net/vcan0")


@pytest.mark.skipif(os.geteuid() != 0 or _kernel_has_vcan(), reason="needs root and a kernel without vcan")
def test_vcan_up_on_a_kernel_without_vcan_points_to_the_embedded_bus():
    result = run_vcan_up("vcan7")
    assert result.returncode == 3
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no vcan support" in lines[0] and "embedded" in lines[0]


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root")
def test_vcan_up_down_of_an_absent_interface_is_fine():
    result = run_vcan_up("--down", "vcan7")
    assert result.returncode == 0 and "already absent" in result.stdout


# -- the DBC's two networks: the ECUs' bus and the bench's ------------------------------------------
def test_one_hub_carries_separate_networks():
    server = _hub()
    try:
        ecu_a, ecu_b = EmbeddedBusClient(server.url), EmbeddedBusClient(server.url)
        bench_a, bench_b = (EmbeddedBusClient(f"{server.url}/bench"), EmbeddedBusClient(f"{server.url}/bench"))
        ecu_a.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=b"\x01"))
        bench_a.send(can.Message(arbitration_id=0x7A0, is_extended_id=False, data=b"\x02"))
        got_ecu, got_bench = ecu_b.recv(2.0), bench_b.recv(2.0)
        assert (got_ecu.arbitration_id, bytes(got_ecu.data)) == (0x101, b"\x01")
        assert (got_bench.arbitration_id, bytes(got_bench.data)) == (0x7A0, b"\x02")
        # nothing crosses from one network to the other
        assert ecu_b.recv(0.3) is None and bench_b.recv(0.3) is None
        assert bench_a.recv(0.1) is None and ecu_a.recv(0.1) is None
        for bus in (ecu_a, ecu_b, bench_a, bench_b):
            bus.shutdown()
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize("ecu, bench", [("socketcan:vcan0", "socketcan:vcan1"), ("socketcan:can3", "socketcan:can4"),
                                        ("virtual:bench", "virtual:bench-bench"),
                                        ("embedded:4455", "embedded:tcp://127.0.0.1:4455/bench")])
def test_the_bench_network_bus_is_derived_from_the_ecus(ecu, bench):
    spec = network_spec(ecu, 1, "Bench")
    assert (f"embedded:{spec.channel}" if spec.interface == "embedded" else str(spec)) == bench
    assert network_spec(ecu, 0, "Ecu") == parse_bus_spec(ecu)


def test_a_node_sends_each_message_on_its_own_networks_bus():
    ecu_listener = can.Bus(interface="virtual", channel="net-ecu")
    bench_listener = can.Bus(interface="virtual", channel="net-bench")
    shell = NodeShell("PLANT", "virtual:net-ecu", other_networks={"Bench": "virtual:net-bench"})
    try:
        shell.send("TRUTH_SYNC", {"Cycle": 7})
        shell.send("PLANT_SYNC", {"RunState": 0, "TimingMode": 0}, cycle=0)
        truth, sync = bench_listener.recv(1.0), ecu_listener.recv(1.0)
        assert shell.codec.lookup(truth.arbitration_id).name == "TRUTH_SYNC"
        assert shell.codec.lookup(sync.arbitration_id).name == "PLANT_SYNC"
        assert bench_listener.recv(0.1) is None and ecu_listener.recv(0.1) is None
    finally:
        shell.close()
        ecu_listener.shutdown()
        bench_listener.shutdown()
    alone = NodeShell("ECU_FL", "virtual:net-ecu-2")
    try:
        with pytest.raises(NodeError, match="Bench network"):
            alone.send("TRUTH_BODY", {"Roll": 0, "Pitch": 0, "HeaveAcc": 0, "Heave": 0})
    finally:
        alone.close()


def test_can_viewer_joins_a_running_bus_and_shows_its_frames(embedded_server):
    """python-can's curses viewer, in a pseudo-terminal of 40 x 120, on the embedded bus."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    viewer = subprocess.Popen([sys.executable, "-m", "can.viewer", "-i", "embedded", "-c", embedded_server.url],
                              stdin=slave, stdout=slave, stderr=slave, env=dict(os.environ, TERM="xterm"))
    os.close(slave)
    screen = bytearray()

    def read_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if select.select([master], [], [], 0.05)[0]:
                try:
                    screen.extend(os.read(master, 65536))
                except OSError:
                    return

    try:
        read_for(3.0)  # python start-up, curses, joining the bus
        sender = open_bus(f"embedded:{embedded_server.url}")
        for i in range(20):
            sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes([0xDE, 0xAD, i])))
            read_for(0.05)
        sender.shutdown()
        read_for(1.0)
        os.write(master, b"q")
        read_for(1.0)
        assert viewer.wait(10) == 0
    finally:
        if viewer.poll() is None:
            viewer.kill()
        os.close(master)
    text = screen.decode(errors="replace")
    assert "0x123" in text and "DE AD" in text


def test_a_socketcan_socket_gets_a_wide_receive_buffer():
    """(On any socket: this kernel has no SocketCAN; the vcan case is in test_socketcan_vcan.)
    Beyond net.core.rmem_max where the process may (root, as in User-Mode Linux), else up to it."""
    class FakeSocketcanBus:
        socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus = FakeSocketcanBus()
    try:
        size = enlarge_receive_buffer(bus)
        rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
        wanted = RECEIVE_BUFFER_BYTES if os.geteuid() == 0 else min(RECEIVE_BUFFER_BYTES, rmem_max)
        assert size == bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 2 * wanted  # (the kernel doubles it)
    finally:
        bus.socket.close()
    virtual = can.Bus(interface="virtual", channel="no-socket")
    assert enlarge_receive_buffer(virtual) is None
    virtual.shutdown()
