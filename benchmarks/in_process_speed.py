"""In-process closed loop speed: plant + four fixed-point LPV corners + integer FDI + supervisor.

    python benchmarks/in_process_speed.py      (T1, FTC, front-left leak; best of 3, then the
                                                per-stage time of one more run)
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


def main():
    parser_for(__doc__).parse_args()  # --help; a bad flag is one line, exit 2
    calibration, codec, settings = load_calibration(), CanCodec(), load_isolation_settings()
    for controller, allocation in (("passive", "paper"), ("lpv", "paper"), ("ftc", "paper"), ("ftc", "chassis")):
        bench = InProcessBench(calibration, codec, settings, controller, allocation=allocation)
        best = float("inf")
        for _ in range(3):
            sim = PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), 20.0, fault=LeakFault("FL", 0.5, 0.0))
            started = time.perf_counter()
            bench.run(sim)
            best = min(best, time.perf_counter() - started)
        label = controller if controller != "ftc" else f"ftc ({allocation})"
        print(f"T1 20 s, {label:<14}: {20.0 / best:6.1f}x real time ({best / 4000 * 1e6:.0f} us per 5 ms cycle)"
              + ("   target >= 200x (<= 25 us per cycle)" if controller == "ftc" else ""))
        # one more run with the stage clock (its own overhead included, about 1 us per cycle)
        stage_s: dict[str, float] = {}
        sim = PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), 20.0, fault=LeakFault("FL", 0.5, 0.0))
        bench.run(sim, stage_s=stage_s)
        print("    per cycle: " + ", ".join(f"{stage} {seconds / 4000 * 1e6:.1f} us"
                                          for stage, seconds in sorted(stage_s.items(), key=lambda kv: -kv[1])))


if __name__ == "__main__":
    main()
