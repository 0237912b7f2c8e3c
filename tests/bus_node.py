"""A test node on a bus (run as a subprocess by the bus tests).

    python tests/bus_node.py exchange SPEC NODE_INDEX N_NODES N_FRAMES OUT.json
        (prints READY once on the bus, sends after a line on stdin: the test's start barrier)
    python tests/bus_node.py block SPEC      (blocks in recv; reports how it ended)
"""

import json
import sys
import time

import can

from dbc.bus import BusError, open_bus
from dbc.embedded_bus import EmbeddedBusDown

BASE_ID = 0x600


def exchange(spec, index, n_nodes, n_frames, out_path):
    bus = open_bus(spec)  # returns once the hub has this node's hello: every later frame reaches it
    received = {str(i): [] for i in range(n_nodes) if i != index}
    print("READY", flush=True)
    sys.stdin.readline()  # every node is on the bus before any sends (a start time could come first)
    expected = (n_nodes - 1) * n_frames
    sent = 0
    count = 0
    deadline = time.time() + 30.0
    while (sent < n_frames or count < expected) and time.time() < deadline:
        if sent < n_frames:
            bus.send(can.Message(arbitration_id=BASE_ID + index, is_extended_id=False,
                                 data=sent.to_bytes(2, "little")))
            sent += 1
        msg = bus.recv(0.0 if sent < n_frames else 0.2)
        while msg is not None:
            sender = msg.arbitration_id - BASE_ID
            received[str(sender)].append(int.from_bytes(msg.data[:2], "little"))
            count += 1
            msg = bus.recv(0.0)
        if sent < n_frames:
            time.sleep(0.0005)
    bus.shutdown()
    with open(out_path, "w") as handle:
        json.dump(received, handle)


def block(spec):
    bus = open_bus(spec)
    print("READY", flush=True)
    started = time.monotonic()
    try:
        bus.recv()
    except EmbeddedBusDown as exc:
        print(f"DOWN {time.monotonic() - started:.3f} {exc}", flush=True)
        sys.exit(3)
    sys.exit(0)


if __name__ == "__main__":
    try:
        if sys.argv[1] == "exchange":
            exchange(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6])
        else:
            block(sys.argv[2])
    except BusError as exc:
        print(f"BUSERROR {exc}", file=sys.stderr)
        sys.exit(2)
