"""The fixed-step RK4 plant against scipy's solve_ivp at tight tolerance, on T1 and T2."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_sim import dynamics
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation, run_open_loop
from plant_sim.vehicle_parameters import VehicleParameters


def reference_trajectory(sim, current_a):
    """solve_ivp (DOP853, rtol 1e-10) of the same ODE, split at the fault onset, sampled at t_k."""
    packed = dynamics.pack_parameters(sim.params)
    alpha_fault = sim.fault.alpha_per_corner()
    currents = np.full(4, current_a)
    onset = sim.fault.onset_s

    def rhs(t, x):
        alpha = alpha_fault if t >= onset else np.ones(4)
        return dynamics.continuous_derivative(x, currents, alpha, sim.road.heights_m(np.array([t]))[0],
                                              packed)

    t_eval = np.arange(sim.n_periods + 1) * sim.ecu_period_s
    bounds = [0.0, onset, sim.duration_s] if 0.0 < onset < sim.duration_s else [0.0, sim.duration_s]
    x = np.zeros(dynamics.N_STATES)
    pieces = []
    for start, stop in zip(bounds[:-1], bounds[1:]):
        inside = t_eval[(t_eval >= start - 1e-12) & (t_eval <= stop + 1e-12)]
        if pieces:
            inside = inside[1:]
        sol = solve_ivp(rhs, (start, stop), x, method="DOP853", rtol=1e-10, atol=1e-12,
                        t_eval=inside, max_step=2e-3)
        assert sol.success
        pieces.append(sol.y.T)
        x = sol.y[:, -1]
    return np.vstack(pieces)


@pytest.mark.parametrize("road, fault, current_a", [
    ("T1", LeakFault("FL", 0.5, 0.0), 0.0),
    ("T1", LeakFault("FL", 0.5, 0.0), 2.0),
    ("T2", LeakFault("FL", 0.2, 1.5), 6.0),
])
def test_rk4_matches_solve_ivp(road, fault, current_a):
    params = VehicleParameters()
    sim = PlantSimulation(road_from_spec(road, 30.0, params.wheelbase_m, None, 0),
                          {"T1": 20.0, "T2": 6.0}[road], fault=fault)
    truth, _ = run_open_loop(sim, current_a)
    ref = reference_trajectory(sim, current_a)
    pitch_arm, roll_arm = params.corner_lever_arms_m()
    ref_zdef = ref[:, [0]] + pitch_arm * ref[:, [6]] + roll_arm * ref[:, [5]] - ref[:, 1:5]
    pairs = [(truth[:, dynamics.OUT_HEAVE], ref[:, 0]), (truth[:, dynamics.OUT_ROLL], ref[:, 5]),
             (truth[:, dynamics.OUT_PITCH], ref[:, 6]),
             (truth[:, dynamics.OUT_ZDEF:dynamics.OUT_ZDEF + 4], ref_zdef)]
    # Passive (linear) runs agree to solver precision; with current the MR knee costs accuracy.
    tolerance = 1e-5 if current_a == 0.0 else 1e-3
    for ours, theirs in pairs:
        rel_error = np.max(np.abs(ours - theirs)) / np.max(np.abs(theirs))
        assert rel_error < tolerance


TRAJECTORY_SCRIPT = """
import sys, numpy as np
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
sim = PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), 2.0, fault=LeakFault("FR", 0.3, 1.0))
state = sim.initial_state()
for k in range(sim.n_periods):
    state, _ = sim.step(state, [0.5 + 0.001 * k, 2.0, 4.0, 6.0])
np.save(sys.argv[1], state.x)
"""


def test_compiled_kernels_match_pure_python(tmp_path):
    """The same kernels run by numba and by the Python interpreter (NUMBA_DISABLE_JIT=1)."""
    import os
    import subprocess
    import sys
    results = {}
    for mode in ("0", "1"):
        out = tmp_path / f"x_{mode}.npy"
        env = dict(os.environ, NUMBA_DISABLE_JIT=mode)
        subprocess.run([sys.executable, "-c", TRAJECTORY_SCRIPT, str(out)], env=env, check=True)
        results[mode] = np.load(out)
    assert np.max(np.abs(results["0"])) > 1e-3
    np.testing.assert_allclose(results["0"], results["1"], rtol=1e-9, atol=1e-12)
