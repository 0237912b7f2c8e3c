"""Derive the isolation thresholds from fault-free runs: ``python -m hil.fdi_thresholds``.

Runs the in-process bench (fixed-point LPV corners, integer FDI on DBC-quantised sensors, the
run time of the ECUs) over fault-free roads
(ISO 8608 A, B, C with two seeds each), with every supervisor law whose currents the FDI
sees without a fault (the LPV corners alone: ``paper`` and ``constrained`` only act once a leak is
isolated; ``chassis`` acts on every cycle, with currents up to Imax, which raises the fault-free
scores: the residual's noise is the quantised slope of tanh(v) times the current), and sets
    detect_threshold = SAFETY * the largest GLR score held for PERSISTENCE cycles (``persistent_score``),
    separation_ratio = sqrt(smallest noise-free true/best-wrong score ratio of the design),
    persistence = PERSISTENCE cycles,
written to ``ecu/fdi_calibration.json`` with the statistics they came from (the ECUs read it with
``ecu.fdi_calibration``). The statistic is the one the decision uses: the chassis law's largest
single-cycle scores are lone spikes (a damper at up to 6 A whose velocity passes near zero at the
sample, where the quantised rate moves tanh(v) most), measured over ISO A/B/C seeds 3, 4, 7, 9, 13:
up to 3 005 for one cycle but at most 416 held for 3 cycles (the LPV corners: 304 and 192), and an
extreme of lone spikes moves by x2 with any change of the law's arithmetic (ISO C seed 4: 1 376 ->
2 390 when the corners' currents became integer), while the held score does not.

    python -m hil.fdi_thresholds [OUT.json] [--scheduler tcp://HOST:PORT | --workers N]

runs the fault-free runs one after the other in this process, or, with ``--scheduler`` or
``--workers``, as tasks on a Dask cluster (``hil.sweep.dask_client``: the running one, or a local
one of N processes): the same scores, so the same thresholds.
"""

from __future__ import annotations

import argparse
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
from hil.sweep import SweepError, dask_client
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


def persistent_score(scores: np.ndarray, persistence: int = PERSISTENCE) -> float:
    """The largest score held for ``persistence`` consecutive cycles: max over k of the smallest,
    over cycles k .. k+persistence-1, of the cycle's largest hypothesis score. Isolation needs
    ``persistence`` such cycles above the threshold (and the same best corner, the separation and
    the gate: so this bounds what a fault-free run could isolate from above)."""
    best = np.asarray(scores).max(axis=1)
    if best.shape[0] < persistence:
        return 0.0
    return float(np.lib.stride_tricks.sliding_window_view(best, persistence).min(axis=1).max())


def fault_free_score(calibration, codec, allocation: str, road: str, duration: float, seed: int) -> float:
    """``persistent_score`` of one fault-free run with one supervisor law (nothing isolated)."""
    never = IsolationSettings(float("inf"), float("inf"), 1 << 30)
    bench = InProcessBench(calibration, codec, never, "ftc", allocation=allocation)
    sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, duration, seed), duration)
    return persistent_score(bench.run(sim).scores)


def _fault_free_score_task(calibration, allocation: str, road: str, duration: float, seed: int) -> float:
    """``fault_free_score`` on a Dask worker, with a codec of its own (the DBC's, as here)."""
    return fault_free_score(calibration, CanCodec(), allocation, road, duration, seed)


def fault_free_scores(calibration, codec, allocation: str, runs=FAULT_FREE_RUNS) -> dict:
    """``fault_free_score`` of each fault-free run with one supervisor law, in this process."""
    return {f"{allocation}: {road} seed {seed}": fault_free_score(calibration, codec, allocation, road, duration, seed)
            for road, duration, seed in runs}


def derive(calibration, codec, runs=FAULT_FREE_RUNS, client=None) -> dict:
    """The thresholds; the runs on a Dask ``client``'s cluster if one is given, else here."""
    if client is None:
        stats = {}
        for allocation in FAULT_FREE_LAWS:
            stats.update(fault_free_scores(calibration, codec, allocation, runs))
    else:
        jobs = [(allocation, *run) for allocation in FAULT_FREE_LAWS for run in runs]
        futures = [client.submit(_fault_free_score_task, calibration, *job, pure=False, retries=2) for job in jobs]
        stats = {f"{allocation}: {road} seed {seed}": score
                 for (allocation, road, _, seed), score in zip(jobs, client.gather(futures))}
    worst = max(stats.values())
    design = fdi.make_design(calibration, sensor_quantiser(codec).lsb)
    return {"detect_threshold": SAFETY * worst,
            "separation_ratio": float(np.sqrt(pure_fault_separation(design))),
            "persistence": PERSISTENCE,
            "derived_from": {"max_persistent_fault_free_score": stats, "safety_factor": SAFETY,
                             "pure_fault_separation": pure_fault_separation(design)},
            "generated_by": "python -m hil.fdi_thresholds"}


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise SweepError(message)


def main(argv=None) -> int:
    parser = _Parser(prog="python -m hil.fdi_thresholds", description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default=str(FDI_CALIBRATION_PATH), help="output JSON")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS", help="a running Dask scheduler")
    parser.add_argument("--workers", type=int, default=None, metavar="N", help="a local Dask cluster of N processes")
    try:
        args = parser.parse_args(argv)
        if args.scheduler or args.workers is not None:
            with dask_client(args.scheduler, 1 if args.workers is None else args.workers) as client:
                data = derive(load_calibration(), CanCodec(), client=client)
        else:
            data = derive(load_calibration(), CanCodec())
    except SweepError as exc:
        print(f"python -m hil.fdi_thresholds: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"detect_threshold {data['detect_threshold']:.1f}, separation_ratio "
          f"{data['separation_ratio']:.3f}, persistence {data['persistence']} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
