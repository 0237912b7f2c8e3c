"""In-process closed loop speed: plant + four fixed-point LPV corners + integer FDI + supervisor.

    python benchmarks/in_process_speed.py      (T1 20 s, front-left leak, best of 3 per row)

Two loops of ``hil.scenario.InProcessBench`` (the same kernels, the same result bit for bit):
the compiled loop (the default: whole simulated seconds in one numba call), and the stepwise loop
(``compiled=False``: the nodes' Python step functions once per cycle, as the ECU processes call
them), the latter also with its per-stage clock. The compiled loop's stages are read from the
differences of its rows (passive: plant and sensors; lpv: + the corners' LPV laws; ftc: + the FDI,
isolation and allocation; chassis: + the chassis law).
"""

import time

from dbc.codec import CanCodec
from ecu.calibration import load_calibration
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
from benchmark_args import parser_for

DURATION_S, CYCLES = 20.0, 4000
ROWS = (("passive", "paper"), ("lpv", "paper"), ("ftc", "paper"), ("ftc", "constrained"), ("ftc", "chassis"))


def simulation() -> PlantSimulation:
    return PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), DURATION_S, fault=LeakFault("FL", 0.5, 0.0))


def best_us_per_cycle(bench: InProcessBench, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        sim = simulation()
        started = time.perf_counter()
        bench.run(sim)
        best = min(best, time.perf_counter() - started)
    return best / CYCLES * 1e6


def label(controller: str, allocation: str) -> str:
    return controller if controller != "ftc" else f"ftc ({allocation})"


def main():
    parser_for(__doc__).parse_args()  # --help; a bad flag is one line, exit 2
    calibration, codec, settings = load_calibration(), CanCodec(), load_isolation_settings()
    compiled_us, stepwise_us = {}, {}
    for compiled, figures in ((True, compiled_us), (False, stepwise_us)):
        print(f"T1 {DURATION_S:.0f} s, the {'compiled' if compiled else 'stepwise'} loop:")
        for controller, allocation in ROWS:
            bench = InProcessBench(calibration, codec, settings, controller, allocation=allocation, compiled=compiled)
            bench.run(simulation())  # compiles (or loads the cache) outside the timing
            us = figures[(controller, allocation)] = best_us_per_cycle(bench)
            print(f"  {label(controller, allocation):<17}: {CYCLES * 5e-3 / (us * CYCLES * 1e-6):7.1f}x real time "
                  f"({us:6.1f} us per 5 ms cycle)"
                  + ("   target >= 200x (<= 25 us per cycle)" if controller == "ftc" else ""))
            if not compiled:  # one more run with the stage clock (its own overhead included, about 1 us per cycle)
                stage_s: dict[str, float] = {}
                bench.run(simulation(), stage_s=stage_s)
                print("      per cycle: " + ", ".join(f"{stage} {seconds / CYCLES * 1e6:.1f} us" for stage, seconds
                                                       in sorted(stage_s.items(), key=lambda kv: -kv[1])))
        if compiled:
            c = compiled_us
            print(f"  per cycle (row differences): plant and sensors {c[('passive', 'paper')]:.1f} us, LPV corners "
                  f"{c[('lpv', 'paper')] - c[('passive', 'paper')]:.1f} us, FDI + isolation + eq. 25 "
                  f"{c[('ftc', 'paper')] - c[('lpv', 'paper')]:.1f} us, constrained allocation "
                  f"{c[('ftc', 'constrained')] - c[('ftc', 'paper')]:+.1f} us, chassis law "
                  f"{c[('ftc', 'chassis')] - c[('ftc', 'paper')]:+.1f} us (against eq. 25)")
    print("compiled / stepwise speed: " + ", ".join(
        f"{label(*row)} {stepwise_us[row] / compiled_us[row]:.1f}x" for row in ROWS))


if __name__ == "__main__":
    main()
