"""``hil sweep`` throughput: scenarios per second on a local Dask cluster of 1 and of 2 workers.

    python benchmarks/sweep_speed.py [--scenarios N] [--duration S]

The same random SPEC (ISO 8608 B/C roads, leaks at any corner or none, FTC) into a fresh DIR
each time; wall time from submission to the last row (each worker's start-up and first numba
cache load included, as a user sees it). Prints scenarios/s, simulated s per wall s and the
2-worker/1-worker ratio (the issue asks >= 1.7 on 2 cores).
"""

import argparse
import io
import tempfile
import time
from pathlib import Path

from hil.sweep import run_sweep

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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=24)
    parser.add_argument("--duration", type=float, default=4.0)
    args = parser.parse_args()
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "spec.toml"
        spec.write_text(SPEC.format(n=args.scenarios, duration=args.duration))
        for workers in (1, 2):
            started = time.perf_counter()
            code = run_sweep(str(spec), Path(tmp) / f"out{workers}", workers=workers, stream=io.StringIO())
            wall_s = time.perf_counter() - started
            rates[workers] = args.scenarios / wall_s
            print(f"{workers} worker(s): {args.scenarios} scenarios of {args.duration:g} s in {wall_s:.1f} s: "
                  f"{rates[workers]:.2f} scenarios/s, {args.scenarios * args.duration / wall_s:.1f} simulated s "
                  f"per wall s (exit {code})")
    print(f"2 workers / 1 worker: {rates[2] / rates[1]:.2f}x   target >= 1.7x on 2 cores")


if __name__ == "__main__":
    main()
