"""Evidence for the parity-space sensor set and horizon (ecu/fdi.py uses all 16 sensors, s = 0).

    python benchmarks/parity_study.py

For each sensor set and horizon s: the dimension of the left null space of [H G_r], the
smallest fault sensitivity |N G_Fi| over the corners, and for the sets that see faults the
fault-free residual on T1 with exact (unquantised) sensors and the LPV corners (what model
mismatch, e.g. the variation of rho1 within a sample, leaves), in noise std of the DBC
quantisation.
"""

import numpy as np

from dbc.codec import CanCodec
from ecu import parity_space
from ecu.calibration import load_calibration
from ecu.lpv_controller import load_controllers
from ecu.vehicle_model import continuous_vehicle, discretise
from dbc.codec import sensor_quantiser  # noqa: E402
from hil.in_process import lpv_corners
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
from benchmark_args import parser_for

SETS = {"accelerometers": ("acc_s", "acc_us"), "acc + z_def": ("acc_s", "acc_us", "zdef"),
        "acc + z_def + zdot_def": ("acc_s", "acc_us", "zdef", "zdefdot")}
GROUP_INDEX = {"acc_s": slice(0, 4), "acc_us": slice(4, 8), "zdef": slice(8, 12), "zdefdot": slice(12, 16)}


def fault_free_residual(design, groups, calibration):
    controllers = load_controllers(calibration)
    law = lpv_corners(controllers)
    sim = PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), 20.0)
    a1, a2 = calibration.damper["a1_spm"], calibration.damper["a2_pm"]
    state, sample = sim.initial_state(), None
    sample = sim.sample(state)
    rows = np.concatenate([np.arange(16)[GROUP_INDEX[g]] for g in groups])
    pstate = parity_space.initial_state(design, len(rows))
    previous = np.zeros(4)
    worst = 0.0
    for _ in range(sim.n_periods):
        y = sample.sensors
        currents = np.clip(law(y), 0, 6)
        rho1 = np.tanh(a1 * y[12:16] + a2 * y[8:12])
        pstate = parity_space.push(pstate, y[rows], rho1 * previous, rho1 * currents)
        eps = parity_space.residual_vector(design, pstate)
        if eps is not None:
            worst = max(worst, float(np.abs(design.whitening @ eps).max()))
        previous = currents
        state, sample = sim.step(state, currents)
    return worst


def main():
    calibration = load_calibration()
    lsb_all = sensor_quantiser(CanCodec()).lsb
    print(f"{'sensor set':<24}{'s':>3}{'null dim':>10}{'min |N G_Fi|':>14}{'fault-free max |e| (sigma)':>30}")
    for name, groups in SETS.items():
        model = discretise(continuous_vehicle(calibration), calibration.ts_s, groups)
        lsb = np.concatenate([lsb_all[GROUP_INDEX[g]] for g in groups])
        for s in (0, 1, 2, 3):
            try:
                design = parity_space.design(model, s, lsb / np.sqrt(12))
            except ValueError:
                print(f"{name:<24}{s:>3}{0:>10}{'-':>14}{'-':>30}")
                continue
            sensitivity = min(np.linalg.norm(design.N @ g) for g in design.stacked.G_f)
            residual = fault_free_residual(design, groups, calibration) if sensitivity > 1e-9 else float("nan")
            print(f"{name:<24}{s:>3}{design.N.shape[0]:>10}{sensitivity:>14.3g}{residual:>30.3g}")


def chosen_design_sensitivities():
    """Sensitivity of the chosen design's residuals (all 16 sensors, s = 0) to faults and road."""
    from ecu import fdi
    calibration = load_calibration()
    design = fdi.make_design(calibration, sensor_quantiser(CanCodec()).lsb)
    print("\nChosen design (16 sensors, s = 0): eq. (15) residual i per 1 kN of F_delta,j, in noise std")
    print("          " + "".join(f"{'F_' + c:>10}" for c in ("FL", "FR", "RL", "RR")) + f"{'road (per m)':>16}")
    for i, corner in enumerate(("FL", "FR", "RL", "RR")):
        w = design.isolation[i]
        faults = [abs(w @ (design.N @ g).sum(axis=1)) * 1000 for g in design.stacked.G_f]
        road = np.abs(w @ design.N @ design.stacked.G_r).max()
        print(f"  r_{corner:<6}" + "".join(f"{x:>10.1f}" for x in faults) + f"{road:>16.2e}")


if __name__ == "__main__":
    parser_for(__doc__).parse_args()  # --help; a bad flag is one line, exit 2
    chosen_design_sensitivities()
    main()
