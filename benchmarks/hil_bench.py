"""HIL bench figures (prints, asserts nothing): ``python benchmarks/hil_bench.py [--quick]``.

1. Lockstep on the embedded bus, T1 with the FL leak (20 s): real-time factor and frames/s, and
   each node's CPU per cycle on the bus (its thread's user + system time from joining the bus to
   leaving it, start-up excluded: ``cpu_on_bus_s`` in its summary).
2. The same hub's raw rate: six processes each sending as fast as they can and receiving every
   other's frames (frames on the bus per second), measured right after run 1; the ratio of the
   bench's frame rate to that raw rate.
   And the lockstep floor (``lockstep_floor.py``): the same exchange of frames by six processes
   (and a logger) that do no work, whose real-time factor is the most node code can reach on this
   bus with this many processes; the ratio of the bench's RTF to it.
3. Real time at 200 Hz for 60 s (ISO 8608 C, FL leak from 10 s): deadline misses, cycle jitter
   p50/p99, and the bus load measured from its log.
Goals (issue 6): RTF >= 2, ratio >= 0.5, bus load <= 50 % at 500 kbit/s.
``--quick``: shorter runs (T1 6 s, real time 10 s). ``--bus SPEC`` (e.g. socketcan:vcan0 inside
hil/uml-run): runs 1 and 3 on that bus, no raw-rate measurement (it is the embedded hub's).
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from benchmark_args import parser_for  # noqa: E402
from lockstep_floor import FloorError, floor, print_floor, run_at_barrier  # noqa: E402
from dbc.bus import open_bus  # noqa: E402
from dbc.codec import SYNC_MESSAGE, CanCodec  # noqa: E402
from dbc.embedded_bus import EmbeddedBusProcess  # noqa: E402

N_NODES, N_FRAMES = 6, 4000


def node(url: str, index: int, out: str) -> None:
    bus = open_bus(f"embedded:{url}")  # returns once the hub has the hello: every later frame reaches it
    expected = (N_NODES - 1) * N_FRAMES
    got = sent = 0
    print("READY", flush=True)
    sys.stdin.readline()  # the start barrier (raw_rate)
    started = time.perf_counter()
    while sent < N_FRAMES or got < expected:
        if sent < N_FRAMES:
            bus.send(can.Message(arbitration_id=0x600 + index, is_extended_id=False, data=sent.to_bytes(8, "little")))
            sent += 1
        # (never wait once everything is in: a node that had all the others' frames before its own
        # last send waited the 1 s timeout here, and the raw rate read 18 000-19 800 frames/s
        # instead of about 90 000 in every measurement before session 20)
        lost = False
        while got < expected:
            if bus.recv(0.0 if sent < N_FRAMES else 1.0) is None:
                lost = sent >= N_FRAMES  # 1 s without a frame after sending everything: the rest is lost
                break
            got += 1
        if lost:
            break
    Path(out).write_text(json.dumps({"seconds": time.perf_counter() - started, "received": got}))
    bus.shutdown()


def raw_rate(url: str, tmp: Path) -> float:
    """Frames/s on the hub with N_NODES processes sending N_FRAMES each and receiving all others'.
    They start together once all have joined (a start time 2 s ahead, as before, was too short for
    six interpreters starting on two cores: a late node missed the first frames)."""
    late, _ = run_at_barrier({i: [sys.executable, __file__, "--node", url, str(i), str(tmp / f"n{i}.json")]
                              for i in range(N_NODES)}, timeout_s=300)
    if late:
        print(f"  raw exchange: {len(late)} of {N_NODES} processes could not join the bus")
        return float("nan")
    results = [json.loads((tmp / f"n{i}.json").read_text()) for i in range(N_NODES)]
    seconds = max(r["seconds"] for r in results)
    lost = sum((N_NODES - 1) * N_FRAMES - r["received"] for r in results)
    if lost:
        print(f"  raw exchange: {lost} frames not received")
    return N_NODES * N_FRAMES / seconds


def hil_run(bus: str, out: Path, *flags: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "hil.cli", "run", *flags, "--bus", bus, "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        print(f"  hil run failed (exit {done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    return json.loads((out / "metrics.json").read_text())


def print_node_cpu(nodes_dir: Path, sim_s: float, period_s: float, rtf: float) -> None:
    """Each node's CPU per plant cycle on the bus, and their sum against what two cores give a cycle."""
    cycles = sim_s / period_s
    per_cycle_ms = {}
    for path in sorted(nodes_dir.glob("*.json")):
        cpu_s = json.loads(path.read_text()).get("cpu_on_bus_s")
        if cpu_s is not None:
            per_cycle_ms[path.stem] = 1e3 * cpu_s / cycles
    if per_cycle_ms:
        wall_ms = 1e3 * sim_s / cycles / rtf
        print("  CPU per cycle on the bus, ms: " + ", ".join(f"{k} {v:.3f}" for k, v in per_cycle_ms.items())
              + f"; the {len(per_cycle_ms)} nodes {sum(per_cycle_ms.values()):.2f} ms of the {2 * wall_ms:.2f} ms "
              f"two cores have in a {wall_ms:.2f} ms cycle (the rest: the hub, the logger, the MCAP follower)")


def main(argv=None) -> int:
    parser = parser_for(__doc__)
    parser.add_argument("--quick", action="store_true", help="shorter runs (T1 6 s, real time 10 s)")
    parser.add_argument("--bus", default=None, metavar="SPEC",
                        help="runs 1 and 3 on this bus (e.g. socketcan:vcan0), no raw-rate measurement")
    args = parser.parse_args(argv)
    quick, bus = args.quick, args.bus
    t1_s, rt_s = ("6", "10") if quick else ("20", "60")
    period_s = CanCodec().info(SYNC_MESSAGE).cycle_time_s  # the plant's cycle
    with tempfile.TemporaryDirectory() as tmp_dir, \
            (contextlib.nullcontext() if bus else EmbeddedBusProcess(0)) as server:
        tmp = Path(tmp_dir)
        spec = bus or f"embedded:{server.url}"
        m = hil_run(spec, tmp / "t1", "--road", "T1", "--duration", t1_s, "--fault-corner", "FL", "--alpha", "0.5")
        bench_rate = m["frames_logged"] / m["wall_s"]
        print(f"lockstep, {spec}, T1 {t1_s} s: RTF {m['rtf']:.2f}x (goal >= 2), {m['frames_logged']} frames, "
              f"{bench_rate:.0f} frames/s on the bus, stalls {m['stalls']}, lost {m['frames_lost']}, "
              f"E2E errors {m['e2e_errors']}")
        print_node_cpu(tmp / "t1" / "nodes", float(t1_s), period_s, m["rtf"])
        if not bus:
            raw = raw_rate(server.url, tmp)
            print(f"embedded bus raw rate, {N_NODES} processes: {raw:.0f} frames/s; bench/raw ratio "
                  f"{bench_rate / raw:.2f} (goal >= 0.5)")
            floor_cycles = round(float(t1_s) / period_s)
            try:
                floor_rtf, floor_rate = print_floor(floor(spec, server.pid, tmp, floor_cycles, logger=True),
                                                    floor_cycles, period_s, spec)
                print(f"  bench/floor RTF ratio {m['rtf'] / floor_rtf:.2f}; floor/raw frame-rate ratio "
                      f"{floor_rate / raw:.2f} (the most any node code reaches against the raw rate)")
            except FloorError as exc:
                print(f"  {exc}")
        r = hil_run(spec, tmp / "rt", "--road", "iso8608:C", "--duration", rt_s, "--fault-corner", "FL",
                    "--alpha", "0.2", "--fault-time", "10" if not quick else "5", "--mode", "realtime")
        cycles = round(float(rt_s) / period_s)
        print(f"real time, {spec}, {1 / period_s:.0f} Hz, {rt_s} s: deadline misses {r['deadline_misses']} of "
              f"{4 * cycles} corner setpoints, jitter p50 {r['jitter_p50_ms']:.3f} ms, "
              f"p99 {r['jitter_p99_ms']:.3f} ms, RTF {r['rtf']:.3f}, isolated {r['isolated_corner']} at "
              f"{r['isolation_time_s']}")
        print(f"measured bus load (real-time log): {r['bus_load_percent']:.2f} % worst case, "
              f"{r['bus_load_unstuffed_percent']:.2f} % unstuffed (goal <= 50 %); lockstep log: "
              f"{m['bus_load_percent']:.2f} %")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--node":
        node(sys.argv[2], int(sys.argv[3]), sys.argv[4])
        sys.exit(0)
    sys.exit(main())
