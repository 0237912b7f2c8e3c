"""Closed-loop evidence of the LPV corners (no fault, no FTC) against passive and constant current.

    python benchmarks/lpv_closed_loop.py

Prints, per road, RMS ratios to passive (I = 0): roll, pitch, heave acceleration (comfort),
tyre force variation (road holding), plus current statistics and speed.
"""

import time

import numpy as np

from dbc.codec import CanCodec
from ecu.calibration import load_calibration
from ecu.lpv_controller import load_controllers
from ecu.lpv_fixed_point import fixed_point_corners
from hil.in_process import lpv_corners, lpv_fixed_point_corners, rms, run_closed_loop
from plant_sim import dynamics as d
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
from benchmark_args import parser_for

ROADS = [("T2", 6.0), ("iso8608:B", 10.0), ("iso8608:C", 10.0), ("T1", 20.0)]


def metrics(table):
    return np.array([rms(table, d.OUT_ROLL), rms(table, d.OUT_PITCH), rms(table, d.OUT_HEAVE_ACC),
                     rms(table, d.OUT_TYRE_FORCE, 4)])


def main():
    parser_for(__doc__).parse_args()  # --help; a bad flag is one line, exit 2
    calibration = load_calibration()
    controllers = load_controllers(calibration)
    codec = CanCodec()
    fixed = fixed_point_corners(controllers, codec)
    print("RMS / passive (I = 0):        roll   pitch  heave_acc  tyre_force   I mean / max (A)")
    for road_name, duration in ROADS:
        road = road_from_spec(road_name, 30.0, 3.67, duration, 1)
        passive = metrics(run_closed_loop(PlantSimulation(road, duration), lambda s: np.zeros(4)))
        for label, law in (("constant 1 A", lambda s: np.ones(4)), ("LPV float", lpv_corners(controllers)),
                           ("LPV fixed", lpv_fixed_point_corners(fixed, codec))):
            started = time.perf_counter()
            table = run_closed_loop(PlantSimulation(road, duration), law)
            wall = time.perf_counter() - started
            ratio = np.divide(metrics(table), passive, out=np.full(4, np.nan), where=passive > 0)
            cur = table[:, d.OUT_CURRENT:d.OUT_CURRENT + 4]
            cells = [f"{r:.3f}" if np.isfinite(r) else "-" for r in ratio]
            print(f"{road_name:<10} {label:<14} {cells[0]:>6} {cells[1]:>6} {cells[2]:>9} {cells[3]:>11}"
                  f"   {cur.mean():.2f} / {cur.max():.2f}   ({duration / wall:.0f}x real time)")


    print("\nFixed point against float, closed loop with the paper's faults:")
    for road_name, duration, fault in (("T1", 20.0, LeakFault("FL", 0.5, 0.0)), ("T2", 6.0, LeakFault("FL", 0.2, 1.5))):
        road = road_from_spec(road_name, 30.0, 3.67, duration, 0)
        runs = {label: run_closed_loop(PlantSimulation(road, duration, fault=fault), law)
                for label, law in (("float", lpv_corners(controllers)),
                                   ("fixed", lpv_fixed_point_corners(fixed, codec)))}
        roll = {k: rms(t, d.OUT_ROLL) for k, t in runs.items()}
        diff = runs["fixed"][:, d.OUT_CURRENT:d.OUT_CURRENT + 4] - runs["float"][:, d.OUT_CURRENT:d.OUT_CURRENT + 4]
        print(f"  {road_name}: roll RMS fixed/float - 1 = {roll['fixed'] / roll['float'] - 1:+.4%}, "
              f"current RMS difference {np.sqrt(np.mean(diff ** 2)) / 6.0:.4%} of Imax "
              f"(goals: 2 %, 1 %)")


if __name__ == "__main__":
    main()
