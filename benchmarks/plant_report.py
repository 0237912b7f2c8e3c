"""Figures of the plant issue, rerunnable: modal frequencies, RK4 vs solve_ivp error, passive roll
RMS on T1/T2 with and without the front-left fault, and plant-only speed (x real time).

    python benchmarks/plant_report.py [--skip-accuracy]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from plant_sim import dynamics  # noqa: E402
from plant_sim.leak_fault import LeakFault  # noqa: E402
from plant_sim.roads import road_from_spec  # noqa: E402
from plant_sim.simulation import PlantSimulation, run_open_loop  # noqa: E402
from plant_sim.vehicle_parameters import VehicleParameters  # noqa: E402
from benchmark_args import parser_for  # noqa: E402

PARAMS = VehicleParameters()


def jacobian(current_a: float) -> np.ndarray:
    packed = dynamics.pack_parameters(PARAMS)
    cur, alpha, zr = np.full(4, current_a), np.ones(4), np.zeros(4)
    jac = np.empty((14, 14))
    for j in range(14):
        e = np.zeros(14)
        e[j] = 1e-7
        jac[:, j] = (dynamics.continuous_derivative(e, cur, alpha, zr, packed)
                     - dynamics.continuous_derivative(-e, cur, alpha, zr, packed)) / 2e-7
    return jac


def modes(current_a: float) -> None:
    jac = jacobian(current_a)
    eig = np.linalg.eigvals(jac)
    eig = eig[eig.imag > 0]
    wn = np.abs(eig)
    order = np.argsort(wn)
    print(f"  I = {current_a:g} A: oscillatory modes, damped frequency Hz (natural Hz, damping ratio):",
          ", ".join(f"{eig[i].imag / 2 / np.pi:.2f} ({wn[i] / 2 / np.pi:.2f}, {-eig[i].real / wn[i]:.2f})"
                    for i in order))
    stiff = -jac[7:, :7]  # undamped: M^-1 K
    f_undamped = np.sort(np.sqrt(np.linalg.eigvals(stiff).real)) / 2 / np.pi
    print(f"           undamped natural frequencies Hz: {', '.join(f'{f:.2f}' for f in f_undamped)}")


def rms(table, name):
    return float(np.sqrt(np.mean(table[:, dynamics.output_names().index(name)] ** 2)))


def main() -> None:
    parser = parser_for(__doc__)
    parser.add_argument("--skip-accuracy", action="store_true")
    args = parser.parse_args()
    dynamics.warm_up()
    print("Linearised modes at zero deflection (passive part + linearised MR term):")
    for current in (0.0, 1.0):
        modes(current)

    scenarios = {"T1": (20.0, LeakFault("FL", 0.5, 0.0)), "T2": (6.0, LeakFault("FL", 0.2, 1.5))}
    print("\nPassive (I = 0 A) RMS, 30 km/h:")
    for name, (duration, fault) in scenarios.items():
        road = road_from_spec(name, 30.0, PARAMS.wheelbase_m, None, 0)
        healthy, _ = run_open_loop(PlantSimulation(road, duration), 0.0)
        faulty, _ = run_open_loop(PlantSimulation(road, duration, fault=fault), 0.0)
        print(f"  {name}: roll RMS healthy {rms(healthy, 'roll_rad'):.5g} rad, with FL alpha="
              f"{fault.alpha:g} from {fault.onset_s:g} s {rms(faulty, 'roll_rad'):.5g} rad; "
              f"heave acc RMS {rms(healthy, 'heave_acc_mps2'):.4g} / {rms(faulty, 'heave_acc_mps2'):.4g} m/s^2")

    if not args.skip_accuracy:
        from test_plant_integration_accuracy import reference_trajectory
        print("\nRK4 (10 x 0.5 ms per 5 ms period) vs solve_ivp DOP853 rtol 1e-10, max error / peak:")
        for name, (duration, fault) in scenarios.items():
            for current in (0.0, 2.0, 6.0):
                road = road_from_spec(name, 30.0, PARAMS.wheelbase_m, None, 0)
                for substeps in (5, 10):
                    sim = PlantSimulation(road, duration, fault=fault, substeps=substeps)
                    truth, _ = run_open_loop(sim, current)
                    ref = reference_trajectory(sim, current)
                    errs = []
                    for col, idx in ((dynamics.OUT_HEAVE, 0), (dynamics.OUT_ROLL, 5), (dynamics.OUT_PITCH, 6)):
                        errs.append(np.max(np.abs(truth[:, col] - ref[:, idx])) / np.max(np.abs(ref[:, idx])))
                    print(f"  {name} I={current:g} A step {5 / substeps:g} ms: heave {errs[0]:.2e}, "
                          f"roll {errs[1]:.2e}, pitch {errs[2]:.2e}")

    print("\nPlant-only speed, T1 (20 s), step API, best of 5:")
    road = road_from_spec("T1", 30.0, PARAMS.wheelbase_m, None, 0)
    for substeps in (5, 10):
        sim = PlantSimulation(road, 20.0, fault=LeakFault("FL", 0.5, 0.0), substeps=substeps)
        best = min(_timed(sim) for _ in range(5))
        print(f"  internal step {5 / substeps:g} ms: {20.0 / best:.0f}x real time "
              f"({best / sim.n_periods * 1e6:.1f} us per 5 ms period); target >= 200x")


def _timed(sim) -> float:
    started = time.perf_counter()
    run_open_loop(sim, 1.0)
    return time.perf_counter() - started


if __name__ == "__main__":
    main()
