"""The lockstep bench's floor (prints, asserts nothing): ``python benchmarks/lockstep_floor.py``.

The bench's lockstep exchange over the embedded bus with nodes that do no work: six processes in
the plant's, the four corners' and the supervisor's places, each joining with that node's receive
filters (hearing its own sync or output back, as those nodes do), sending that node's frames of
each cycle (IDs, lengths, networks and periods from the DBC; the payload only the cycle's
number), and waiting for what that node waits for:

- the plant: cycle k's sync, four sensor frames (and the speed, the heartbeat, the truth frames on
  the bench network when due) in one write, then the four corners' outputs of k;
- a corner: cycle k's sync and four sensor frames, SUP_CMD and the four outputs of k-1; then its
  output of k;
- the supervisor: cycle k's sensor frames and the outputs of k-1; then SUP_CMD of k;
- with ``--logger``, a seventh process receiving every frame of both networks (as the bench's
  logger does, without writing).

No decoding, no E2E checks, no step: what is left is the sockets, the hub and the scheduling of
that many processes on this machine's cores. Its real-time factor is the most any node code can
reach over this bus with this many processes; ``hil_bench.py``'s lockstep run is the bench with
the work. Printed: RTF (5 ms a cycle over the wall time), frames/s, each process's CPU per cycle.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from benchmark_args import parser_for  # noqa: E402
from dbc.bus import BusError, network_spec, open_bus, send_frames  # noqa: E402
from dbc.codec import SYNC_MESSAGE, CanCodec  # noqa: E402
from dbc.embedded_bus import EmbeddedBusProcess  # noqa: E402
from hil.bus_logger import process_cpu_s  # noqa: E402

CORNERS = ("FL", "FR", "RL", "RR")
SENSORS = tuple(f"PLANT_SENSORS_{c}" for c in CORNERS)
OUTPUTS = tuple(f"ECU_{c}_OUT" for c in CORNERS)
HEARTBEATS = ("HB_PLANT", *(f"HB_ECU_{c}" for c in CORNERS), "HB_SUPERVISOR")
TRUTH = ("TRUTH_SYNC", "TRUTH_BODY", "TRUTH_FDELTA", "TRUTH_DAMPER_FORCE")
LOGGER_QUIET_S = 2.0  # the logger stops once neither network has had a frame for this long
ROLES = ("PLANT", *(f"ECU_{c}" for c in CORNERS), "SUPERVISOR")
# what each node listens to (as plant_sim.bench_process, ecu.corner_process, ecu.supervisor_process),
# and the message of its own it hears back from the bus as they do (NodeShell's own_echo)
LISTEN = {"PLANT": (*OUTPUTS, *HEARTBEATS[1:]),
          "SUPERVISOR": (SYNC_MESSAGE, "VEHICLE_SPEED", *SENSORS, *OUTPUTS, *HEARTBEATS[:5])}
for _c in CORNERS:
    LISTEN[f"ECU_{_c}"] = (SYNC_MESSAGE, *SENSORS, *OUTPUTS, "SUP_CMD", *HEARTBEATS)
OWN_ECHO = {"PLANT": SYNC_MESSAGE, **{f"ECU_{c}": f"ECU_{c}_OUT" for c in CORNERS}}
MAX_CYCLES = 65535  # the payload's cycle number in the 2-byte sync frame


class FloorError(RuntimeError):
    """The exchange did not run to its end (a process could not join, or died)."""


def cycle_count(text: str) -> int:
    value = int(text)
    if not 1 <= value <= MAX_CYCLES:
        raise argparse.ArgumentTypeError(f"must be 1..{MAX_CYCLES}, got {text}")
    return value


class Frames:
    """The frames of one node's cycle k, from the DBC (payload: k, then zeros)."""

    def __init__(self, codec: CanCodec):
        self.codec = codec
        self.period_s = codec.info(SYNC_MESSAGE).cycle_time_s

    def every(self, name: str) -> int:
        return max(1, round((self.codec.info(name).cycle_time_s or self.period_s) / self.period_s))

    def frame(self, name: str, k: int) -> can.Message:
        info = self.codec.info(name)
        data = (k & 0xFFFFFFFF).to_bytes(4, "little")[:info.length].ljust(info.length, b"\0")
        return can.Message(arbitration_id=info.frame_id, is_extended_id=info.is_extended, data=data)

    def ids(self, *names: str) -> set[int]:
        return {self.codec.info(n).frame_id for n in names}


def frame_cycle(msg: can.Message) -> int:
    """The cycle a frame of ``Frames.frame`` belongs to (a 2-byte sync holds it below 65 536)."""
    return int.from_bytes(bytes(msg.data[:4]), "little")


def run_role(spec: str, role: str, cycles: int, out: str) -> None:
    codec = CanCodec()
    f = Frames(codec)
    bench_network = codec.info("TRUTH_SYNC").network
    filters, echo = None, OWN_ECHO.get(role)
    if role != "LOGGER":
        filters = [{"can_id": codec.info(n).frame_id, "can_mask": 0x7FF, "extended": False}
                   for n in {*LISTEN[role], *([echo] if echo else [])}]
    try:
        bus = open_bus(spec, can_filters=filters, receive_own_messages=echo is not None)
        bench = open_bus(network_spec(spec, codec.networks().index(bench_network), bench_network),
                         can_filters=None if role == "LOGGER" else [{"can_id": 0, "can_mask": 0x7FF, "extended": True}])
    except BusError as exc:
        sys.exit(f"lockstep floor, {role}: {exc}")
    print("READY", flush=True)
    sys.stdin.readline()  # the start barrier
    cpu0, wall0 = time.process_time(), time.perf_counter()
    got = sent = 0
    sync_id, sup_id = codec.info(SYNC_MESSAGE).frame_id, codec.info("SUP_CMD").frame_id
    sensor_ids, output_ids = f.ids(*SENSORS), f.ids(*OUTPUTS)
    speed_every, truth_every = f.every("VEHICLE_SPEED"), f.every("TRUTH_BODY")
    heartbeat_every = f.every(f"HB_{role}") if role != "LOGGER" else 0
    heard: dict[int, set[int]] = {}  # cycle -> frame IDs of it heard

    def wait_for(k: int, ids: set[int]) -> bool:
        nonlocal got
        while not ids <= heard.get(k, set()):
            msg = bus.recv(2.0)
            if msg is None:
                return False
            got += 1
            heard.setdefault(frame_cycle(msg), set()).add(msg.arbitration_id)
        return True

    ok = True
    if role == "LOGGER":  # every frame of both networks, until both are quiet for LOGGER_QUIET_S
        quiet_since = time.perf_counter()
        while time.perf_counter() - quiet_since < LOGGER_QUIET_S:
            ready, _, _ = select.select([bus, bench], [], [], LOGGER_QUIET_S / 4)
            for ready_bus in ready:
                while ready_bus.recv(0.0) is not None:
                    got += 1
            if ready:
                quiet_since = time.perf_counter()
    else:
        for k in range(cycles):
            if role == "PLANT":
                frames = [f.frame(SYNC_MESSAGE, k), *(f.frame(n, k) for n in SENSORS)]
                if k % speed_every == 0:
                    frames.append(f.frame("VEHICLE_SPEED", k))
                if k % heartbeat_every == 0:
                    frames.append(f.frame("HB_PLANT", k))
                send_frames(bus, frames)
                sent += len(frames)
                if k % truth_every == 0:
                    send_frames(bench, [f.frame(n, k) for n in TRUTH])
                    sent += len(TRUTH)
                ok = wait_for(k, output_ids)
            elif role == "SUPERVISOR":
                ok = wait_for(k, sensor_ids) and (k == 0 or wait_for(k - 1, output_ids))
                frames = [f.frame("SUP_CMD", k)] + ([f.frame("HB_SUPERVISOR", k)] if k % heartbeat_every == 0 else [])
                send_frames(bus, frames)
                sent += len(frames)
            else:  # (its own output comes back too: the set of k-1 is all four)
                ok = wait_for(k, {sync_id} | sensor_ids) and (k == 0 or wait_for(k - 1, {sup_id} | output_ids))
                frames = [f.frame(f"{role}_OUT", k)] + ([f.frame(f"HB_{role}", k)] if k % heartbeat_every == 0 else [])
                send_frames(bus, frames)
                sent += len(frames)
            heard.pop(k - 2, None)
            if not ok:
                break
    Path(out).write_text(json.dumps({"wall_s": time.perf_counter() - wall0, "cpu_s": time.process_time() - cpu0,
                                     "received": got, "sent": sent, "ok": ok}))
    bus.shutdown()
    bench.shutdown()


def floor(spec: str, hub_pid: int | None, tmp: Path, cycles: int, logger: bool) -> dict:
    """Each process's wall and CPU seconds from the start barrier (``run_role``) on the bus
    ``spec``, and the embedded hub's CPU over the same exchange (``HUB``; with ``hub_pid`` None,
    e.g. on SocketCAN, none)."""
    roles = (*ROLES, *(("LOGGER",) if logger else ()))
    hub_cpu = []  # the hub's CPU seconds when the processes are released and when they have ended
    sample = (lambda: hub_cpu.append(process_cpu_s(hub_pid))) if hub_pid is not None else None
    late, codes = run_at_barrier({r: [sys.executable, __file__, "--role", spec, r, str(cycles), str(tmp / f"{r}.json")]
                                  for r in roles}, sample)
    if late:
        raise FloorError(f"lockstep floor: {', '.join(late)} could not join the bus")
    failed = [f"{r} (exit {code})" for r, code in codes.items() if code != 0]
    if failed:
        raise FloorError(f"lockstep floor: {', '.join(failed)} failed")
    res = {r: json.loads((tmp / f"{r}.json").read_text()) for r in roles}
    if sample is not None:
        sample()
        res["HUB"] = {"cpu_s": hub_cpu[1] - hub_cpu[0], "sent": 0, "ok": True}
    return res


def run_at_barrier(commands: dict, on_release=None, timeout_s: float = 600.0) -> tuple[list, dict]:
    """Start every command (a process that prints READY once it has joined the bus, then waits for
    a line on stdin); once all are ready, call ``on_release`` and release them together; wait for
    them to end. Returns the keys of those that never got ready ([] if none) and each one's exit
    code; a process still running then (the others wait for one that failed) is killed. (Six
    interpreters starting on two cores can miss a start time a few seconds ahead: a barrier.)"""
    procs = {k: subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for k, cmd in commands.items()}
    try:
        late = [k for k, p in procs.items() if p.stdout.readline().strip() != "READY"]
        if not late:
            if on_release is not None:
                on_release()
            for p in procs.values():
                p.stdin.write("GO\n")
                p.stdin.flush()
            for p in procs.values():
                p.stdin.close()
                p.wait(timeout_s)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    return late, {k: p.returncode for k, p in procs.items()}


def print_floor(res: dict, cycles: int, period_s: float, bus: str) -> tuple[float, float]:
    """Print the floor's figures; return its real-time factor and frames/s."""
    wall = res["PLANT"]["wall_s"]
    frames = sum(r["sent"] for r in res.values())
    rtf = cycles * period_s / wall
    processes = len(res) - ("HUB" in res)
    print(f"lockstep floor (nodes doing no work) on {bus}, {processes} processes{' and the hub' * ('HUB' in res)}, "
          f"{os.cpu_count()} cores, {cycles} cycles: RTF {rtf:.2f}x, {frames / wall:.0f} frames/s sent, all ok: "
          f"{all(r['ok'] for r in res.values())}")
    print("  CPU per cycle, ms: " + ", ".join(f"{k} {1e3 * r['cpu_s'] / cycles:.3f}" for k, r in res.items())
          + f"; together {1e3 * sum(r['cpu_s'] for r in res.values()) / cycles:.2f} ms of the "
          f"{os.cpu_count() * 1e3 * wall / cycles:.2f} ms {os.cpu_count()} cores have in a cycle")
    return rtf, frames / wall


def main(argv=None) -> int:
    parser = parser_for(__doc__)
    parser.add_argument("--cycles", type=cycle_count, default=4000, help="plant cycles (default 4000: 20 s)")
    parser.add_argument("--logger", action="store_true", help="a seventh process receiving every frame")
    parser.add_argument("--bus", default=None, metavar="SPEC",
                        help="this bus (e.g. socketcan:vcan0 inside hil/uml-run, its bench network vcan1) "
                             "instead of an embedded hub of its own")
    args = parser.parse_args(argv)
    period_s = CanCodec().info(SYNC_MESSAGE).cycle_time_s
    if args.bus:
        try:
            open_bus(args.bus).shutdown()
        except BusError as exc:
            parser.exit(2, f"{parser.prog}: error: {exc}\n")
    with tempfile.TemporaryDirectory() as tmp_dir, \
            (contextlib.nullcontext() if args.bus else EmbeddedBusProcess(0)) as server:
        try:
            res = floor(args.bus or f"embedded:{server.url}", None if args.bus else server.pid, Path(tmp_dir),
                        args.cycles, args.logger)
        except FloorError as exc:
            print(exc, file=sys.stderr)
            return 1
    print_floor(res, args.cycles, period_s, args.bus or "embedded bus")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--role":
        run_role(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
        sys.exit(0)
    sys.exit(main())
