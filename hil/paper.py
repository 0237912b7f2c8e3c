"""The paper's study (section V) in process: T1 and T2, four configurations, figures like Fig. 3-6.

Configurations: passive with the fault, LPV without FTC with the fault, LPV + FTC with the fault
(eq. 25, the paper's scheme), LPV + FTC with the constrained allocation over all four dampers
(ecu/constrained_allocation.py), the chassis law (ecu/chassis_control.py) with the fault, LPV
without fault, the chassis law without fault. Roll RMS is normalised by the passive run with the
same fault (the fault-free rows too, as the paper's Fig. 6 compares them).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ecu.calibration import CORNERS
from hil.reference import normalised
from hil.scenario import InProcessBench, metrics
from plant_sim import dynamics
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

TESTS = {"T1": (20.0, LeakFault("FL", 0.5, 0.0)), "T2": (6.0, LeakFault("FL", 0.2, 1.5))}
CONFIGS = ("passive", "lpv", "ftc", "ftc_constrained", "ftc_chassis", "lpv_fault_free", "chassis_fault_free")
FAULT_FREE = {"lpv_fault_free": "lpv", "chassis_fault_free": "ftc_chassis"}  # config -> bench, without the leak
PAPER_NORMALISED_ROLL = {"T1": {"lpv": 0.78, "ftc": 0.18}, "T2": {"lpv": 0.75, "ftc": 0.57, "lpv_fault_free": 0.80}}


def study_duration_s() -> float:
    """Simulated seconds of the whole study (its progress bar's total)."""
    return sum(duration for duration, _ in TESTS.values()) * len(CONFIGS)


def run_study(calibration, codec, settings, speed_kmh: float = 30.0, progress=None):
    """Every test under every configuration; ``progress(simulated seconds done)`` as it goes."""
    benches = {c: InProcessBench(calibration, codec, settings, c) for c in ("passive", "lpv", "ftc")}
    benches["ftc_constrained"] = InProcessBench(calibration, codec, settings, "ftc", allocation="constrained")
    benches["ftc_chassis"] = InProcessBench(calibration, codec, settings, "ftc", allocation="chassis")
    results, tables = {}, {}
    done_s = 0.0
    for test, (duration, fault) in TESTS.items():
        results[test], tables[test] = {}, {}
        for config in CONFIGS:
            bench = FAULT_FREE.get(config, config)
            run_fault = LeakFault() if config in FAULT_FREE else fault
            road = road_from_spec(test, speed_kmh, 3.67, None, 0)
            sim = PlantSimulation(road, duration, fault=run_fault)
            result = benches[bench].run(sim, None if progress is None else
                                        (lambda t, base=done_s: progress(base + t)))
            done_s += duration
            results[test][config] = metrics(sim, result)
            tables[test][config] = result
        passive = results[test]["passive"]
        for config in CONFIGS:
            results[test][config].update(normalised(results[test][config], passive))
    return results, tables


def format_table(results) -> str:
    lines = ["RMS normalised by the passive suspension with the same fault (= 1)",
             f"{'test':<5}{'config':<20}{'roll':>7}{'paper':>7}{'heave':>7}{'tyre':>7}   isolation        F_hat error"]
    for test, by_config in results.items():
        for config, m in by_config.items():
            paper = PAPER_NORMALISED_ROLL.get(test, {}).get(config)
            iso = (f"{m['isolated_corner']} at {m['isolation_time_s']:.3f} s" if m["isolated_corner"] else "-")
            err = f"{m['fault_estimate_rel_rms_error']:.3%}" if m["fault_estimate_rel_rms_error"] is not None else "-"
            lines.append(f"{test:<5}{config:<20}{m['roll_rms_normalised']:>7.3f}"
                         f"{(f'{paper:.2f}' if paper is not None else '-'):>7}{m['heave_acc_rms_normalised']:>7.3f}"
                         f"{m['tyre_force_rms_normalised']:>7.3f}   {iso:<16} {err}")
    return "\n".join(lines)


def write_study(out_dir: Path, results, tables) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = {"results": results, "paper_normalised_roll": PAPER_NORMALISED_ROLL}
    path = out_dir / "paper.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, path)
    return [path, *write_figures(out_dir, results, tables)]


def write_figures(out_dir: Path, results, tables) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fl, fr = CORNERS.index("FL"), CORNERS.index("FR")
    t1 = tables["T1"]
    time_s = np.arange(t1["ftc"].table.shape[0]) * 0.005

    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax[0].plot(time_s, t1["ftc"].table[:, dynamics.OUT_FORCE + fl] + t1["ftc"].table[:, dynamics.OUT_FDELTA + fl],
               label="nominal F_sa1", lw=0.8)
    ax[0].plot(time_s, t1["ftc"].table[:, dynamics.OUT_FORCE + fl], label="faulty F_sa1 (alpha = 0.5)", lw=0.8)
    ax[0].set_ylabel("N")
    ax[0].legend(loc="upper left")
    ax[1].plot(time_s, t1["ftc"].table[:, dynamics.OUT_FDELTA + fl], label="F_delta1 (true)", lw=0.8)
    ax[1].plot(time_s, t1["ftc"].fault_estimates_n[:, fl], "--", label="F_delta1 estimate", lw=0.8)
    ax[1].set_xlabel("t (s)")
    ax[1].set_ylabel("N")
    ax[1].legend(loc="upper left")
    fig.suptitle("Fig. 3: damper force and fault estimation, T1")
    written.append(_save(fig, out_dir / "fig3_fault_estimation_T1.png"))

    for test, fig_no in (("T1", 4), ("T2", 6)):
        fig, (ax_t, ax_b) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 1]})
        tt = np.arange(tables[test]["passive"].table.shape[0]) * 0.005
        for config in CONFIGS:
            ax_t.plot(tt, tables[test][config].table[:, dynamics.OUT_ROLL], lw=0.8, label=config)
        ax_t.set_xlabel("t (s)")
        ax_t.set_ylabel("roll (rad)")
        ax_t.legend(loc="upper right", fontsize=8)
        values = [results[test][c]["roll_rms_normalised"] for c in CONFIGS]
        ax_b.bar(range(len(CONFIGS)), values)
        ax_b.set_xticks(range(len(CONFIGS)), CONFIGS, rotation=30, fontsize=8)
        ax_b.set_ylabel("roll RMS / passive")
        fig.suptitle(f"Fig. {fig_no}: roll, {test}")
        fig.tight_layout()
        written.append(_save(fig, out_dir / f"fig{fig_no}_roll_{test}.png"))

    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for config in ("lpv", "ftc", "ftc_constrained", "ftc_chassis"):
        ax[0].plot(time_s, t1[config].table[:, dynamics.OUT_FORCE + fr], lw=0.8, label=config)
        ax[1].plot(time_s, t1[config].table[:, dynamics.OUT_CURRENT + fr], lw=0.8, label=config)
    ax[0].set_ylabel("F_sa2 (N)")
    ax[1].set_ylabel("I2 (A)")
    ax[1].set_xlabel("t (s)")
    ax[0].legend(loc="upper left")
    fig.suptitle("Fig. 5: front-right damper force and current with/without compensation, T1")
    written.append(_save(fig, out_dir / "fig5_front_right_T1.png"))
    return written


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
