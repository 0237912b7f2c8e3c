"""``hil sweep`` throughput: scenarios per second on a local Dask cluster of 1 and of 2 workers.

    python benchmarks/sweep_speed.py [--scenarios N] [--duration S]

The same random SPEC (ISO 8608 B/C roads, leaks at any corner or none, FTC) into a fresh DIR
each time; wall time from submission to the last row (each worker's start-up and first numba
cache load included, as a user sees it; the summary and its plots after the last row, about a
second, not: they do not depend on the workers). Prints scenarios/s, simulated s per wall s and the
2-worker/1-worker ratio (the issue asks >= 1.7 on 2 cores). With ``--cluster`` the same SPEC also
goes to a scheduler and two workers started as separate processes on 127.0.0.1 (``dask scheduler``,
``dask worker``), and the rows are compared with the local cluster's (every column but wall_s).
"""

import csv
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.sweep import run_sweep
from benchmark_args import parser_for

SPEC = """[random]
n = {n}
seed = 11
road = ["iso8608:B", "iso8608:C"]
speed = {{min = 30, max = 60}}
fault_corner = ["FL", "FR", "RL", "RR", "none"]
alpha = {{min = 0.2, max = 0.6}}
fault_time = 1.0
duration = {duration}
run_seed = {{min = 1, max = 1000}}
"""


def main():
    parser = parser_for(__doc__)
    parser.add_argument("--scenarios", type=int, default=24)
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--cluster", action="store_true", help="also on a separately started scheduler + 2 workers")
    args = parser.parse_args()
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "spec.toml"
        spec.write_text(SPEC.format(n=args.scenarios, duration=args.duration))
        for workers in (1, 2):
            timings: dict = {}
            code = run_sweep(str(spec), Path(tmp) / f"out{workers}", workers=workers, stream=io.StringIO(),
                             timings=timings)
            wall_s = timings["rows_s"]
            rates[workers] = args.scenarios / wall_s
            print(f"{workers} worker(s): {args.scenarios} scenarios of {args.duration:g} s in {wall_s:.1f} s: "
                  f"{rates[workers]:.2f} scenarios/s, {args.scenarios * args.duration / wall_s:.1f} simulated s "
                  f"per wall s (exit {code})")
        print(f"2 workers / 1 worker: {rates[2] / rates[1]:.2f}x   target >= 1.7x on 2 cores")
        if args.cluster:
            separate_cluster(spec, Path(tmp), args)


def rows_of(out: Path) -> dict:
    with open(out / "results.csv", newline="") as handle:
        return {row["scenario"]: {k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(handle)}


def separate_cluster(spec: Path, tmp: Path, args) -> None:
    dask = str(Path(sys.executable).with_name("dask"))
    scheduler_file = tmp / "scheduler.json"
    log = open(tmp / "cluster.log", "w")
    processes = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                   "--scheduler-file", str(scheduler_file)], stdout=log, stderr=log)]
    try:
        while not scheduler_file.exists():
            time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        processes += [subprocess.Popen([dask, "worker", "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                                        "--host", "127.0.0.1", "--no-dashboard"], stdout=log, stderr=log)
                      for _ in range(2)]
        started = time.perf_counter()
        code = run_sweep(str(spec), tmp / "cluster", scheduler=address, stream=io.StringIO())
        wall_s = time.perf_counter() - started
        same = rows_of(tmp / "cluster") == rows_of(tmp / "out2")
        print(f"separate cluster (scheduler + 2 workers at {address}): {args.scenarios} scenarios in {wall_s:.1f} s "
              f"(exit {code}); rows identical to the local cluster's (all but wall_s): {'yes' if same else 'NO'}")
    finally:
        for process in processes:
            process.kill()
            process.wait()
        log.close()


if __name__ == "__main__":
    main()
