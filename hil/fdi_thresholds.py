"""Derive the isolation thresholds from fault-free runs: ``python -m hil.fdi_thresholds``.

Runs the in-process bench (fixed-point LPV corners, integer FDI on DBC-quantised sensors, the
run time of the ECUs) over fault-free roads
(ISO 8608 A, B, C with two seeds each), with every supervisor law whose currents the FDI
sees without a fault (the LPV corners alone: ``paper`` and ``constrained`` only act once a leak is
isolated; ``chassis`` acts on every cycle, with currents up to Imax, which raises the fault-free
scores: the residual's noise is the quantised slope of tanh(v) times the current), and sets
    detect_threshold = SAFETY * the largest GLR score seen,
    separation_ratio = sqrt(smallest noise-free true/best-wrong score ratio of the design),
    persistence = PERSISTENCE cycles,
written to ``ecu/fdi_calibration.json`` with the statistics they came from (the ECUs read it with
``ecu.fdi_calibration``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dbc.codec import CanCodec, sensor_quantiser
from ecu import fdi
from ecu.calibration import load_calibration
from ecu.fault_isolation import IsolationSettings
from ecu.fdi_calibration import FDI_CALIBRATION_PATH
from hil.scenario import InProcessBench
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

SAFETY = 2.0
PERSISTENCE = 3
# T1 and T2 are the test set of the chassis law's tuning, which derives its candidates' thresholds
# the same way: they are not among these runs (with T1 and T2 fault-free added, the LPV's largest
# score was T1's 295, below the chassis law's on ISO C)
FAULT_FREE_RUNS = [("iso8608:A", 10.0, 3), ("iso8608:A", 10.0, 4), ("iso8608:B", 10.0, 3),
                   ("iso8608:B", 10.0, 4), ("iso8608:C", 10.0, 3), ("iso8608:C", 10.0, 4)]
FAULT_FREE_LAWS = ("paper", "chassis")  # LPV corners alone (paper, constrained), and the chassis law


def pure_fault_separation(design) -> float:
    """Smallest, over faulty corners, of (true score / best wrong score) without noise."""
    g = [design.whitening @ (design.N @ gf).sum(axis=1) for gf in design.stacked.G_f]
    ratios = []
    for i in range(4):
        cos2 = max((g[j] @ g[i]) ** 2 / ((g[j] @ g[j]) * (g[i] @ g[i])) for j in range(4) if j != i)
        ratios.append(1.0 / cos2)
    return float(min(ratios))


def fault_free_scores(calibration, codec, allocation: str) -> dict:
    """Largest GLR score of each fault-free run with one supervisor law (nothing isolated)."""
    never = IsolationSettings(float("inf"), float("inf"), 1 << 30)
    bench = InProcessBench(calibration, codec, never, "ftc", allocation=allocation)
    stats = {}
    for road, duration, seed in FAULT_FREE_RUNS:
        sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, duration, seed), duration)
        stats[f"{allocation}: {road} seed {seed}"] = float(bench.run(sim).scores.max())
    return stats


def derive(calibration, codec) -> dict:
    stats = {}
    for allocation in FAULT_FREE_LAWS:
        stats.update(fault_free_scores(calibration, codec, allocation))
    worst = max(stats.values())
    design = fdi.make_design(calibration, sensor_quantiser(codec).lsb)
    return {"detect_threshold": SAFETY * worst,
            "separation_ratio": float(np.sqrt(pure_fault_separation(design))),
            "persistence": PERSISTENCE,
            "derived_from": {"max_fault_free_score": stats, "safety_factor": SAFETY,
                             "pure_fault_separation": pure_fault_separation(design)},
            "generated_by": "python -m hil.fdi_thresholds"}


def main(argv=None) -> int:
    out = Path(argv[0]) if argv else FDI_CALIBRATION_PATH
    data = derive(load_calibration(), CanCodec())
    out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"detect_threshold {data['detect_threshold']:.1f}, separation_ratio "
          f"{data['separation_ratio']:.3f}, persistence {data['persistence']} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
