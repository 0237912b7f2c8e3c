"""Sign conventions, energy, faults, current clipping and sensor noise of the plant."""

import numpy as np
import pytest

from conftest import FunctionRoad, column
from plant_sim import dynamics
from plant_sim.leak_fault import FaultError, LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation, PlantState, SensorNoise, SimulationError, run_open_loop
from plant_sim.vehicle_parameters import VehicleParameters

PARAMS = VehicleParameters()


def bump_under(corner_index, height_m=0.02, start_s=0.1, length_s=0.1):
    def heights(t):
        u = np.clip((t - start_s) / length_s, 0.0, 1.0)
        z = np.zeros((t.size, 4))
        z[:, corner_index] = 0.5 * height_m * (1 - np.cos(2 * np.pi * u))
        return z
    return FunctionRoad(heights, "bump")


def test_bump_under_front_left_lifts_front_left_first():
    truth, _ = run_open_loop(PlantSimulation(bump_under(0), 1.0), 0.0)
    zus = truth[:, dynamics.OUT_ZUS:dynamics.OUT_ZUS + 4]
    first = np.argmax(np.abs(zus) > 1e-4, axis=0)
    assert first[0] < first[1] and first[0] < first[2] and first[0] < first[3]
    early = truth[: int(0.15 / 0.005)]  # wheel moving up under the bump
    assert column(early, "zdef_fl_m").min() < 0.0  # the front-left suspension is compressed
    assert column(early, "force_fl_n").min() < 0.0  # and its damper resists compression
    window = truth[: int(0.3 / 0.005)]
    assert column(window, "heave_m").max() > 0.0
    assert column(window, "roll_rad").min() < 0.0  # left side up: theta < 0 (z_s1 = z_sc - tf*theta)
    assert column(window, "pitch_rad").max() > 0.0  # front up: phi > 0 (z_s1 = z_sc + lf*phi)
    assert abs(column(window, "roll_rad").min()) > abs(column(window, "roll_rad").max())


def test_bump_under_front_right_rolls_the_other_way():
    left, _ = run_open_loop(PlantSimulation(bump_under(0), 1.0), 0.0)
    right, _ = run_open_loop(PlantSimulation(bump_under(1), 1.0), 0.0)
    np.testing.assert_allclose(column(right, "roll_rad"), -column(left, "roll_rad"), atol=1e-12)
    np.testing.assert_allclose(column(right, "heave_m"), column(left, "heave_m"), atol=1e-12)


def mechanical_energy_j(truth, x_states):
    """Kinetic + spring + tyre energy; the passive damper's b2 term is a (negative) spring."""
    zdef = truth[:, dynamics.OUT_ZDEF:dynamics.OUT_ZDEF + 4]
    tyre = x_states[:, 1:5]
    kinetic = 0.5 * (PARAMS.ms_kg * x_states[:, 7] ** 2 + PARAMS.ixx_kgm2 * x_states[:, 12] ** 2
                     + PARAMS.iyy_kgm2 * x_states[:, 13] ** 2
                     + (PARAMS.mus_kg() * x_states[:, 8:12] ** 2).sum(axis=1))
    spring = 0.5 * ((PARAMS.ks_npm() + PARAMS.b2_npm) * zdef ** 2).sum(axis=1)
    return kinetic + spring + 0.5 * PARAMS.kt_npm * (tyre ** 2).sum(axis=1)


@pytest.mark.parametrize("fault", [LeakFault(), LeakFault("RL", 0.3, 0.0)])
def test_passive_damper_dissipates_energy(flat_road, fault):
    sim = PlantSimulation(flat_road, 3.0, fault=fault)
    x0 = np.zeros(14)
    x0[[0, 5, 6, 9]] = [0.04, 0.02, -0.01, 0.5]  # heave, roll, pitch, a wheel velocity
    state = PlantState(x=x0, period=0)
    truths, states = [sim.sample(state).truth], [x0]
    for _ in range(sim.n_periods):
        state, sample = sim.step(state, np.zeros(4))
        truths.append(sample.truth)
        states.append(state.x)
    energy = mechanical_energy_j(np.array(truths), np.array(states))
    assert energy[0] > 10.0
    assert np.all(np.diff(energy) <= 1e-9 * energy[0])
    assert energy[-1] < 0.01 * energy[0]


def test_alpha_one_equals_no_fault():
    road = road_from_spec("T2", 30.0, PARAMS.wheelbase_m, None, 0)
    healthy, _ = run_open_loop(PlantSimulation(road, 6.0), 1.0)
    alpha_one, _ = run_open_loop(PlantSimulation(road, 6.0, fault=LeakFault("FL", 1.0, 0.0)), 1.0)
    np.testing.assert_array_equal(healthy, alpha_one)


def test_t1_without_fault_has_zero_roll_and_with_fault_some():
    road = road_from_spec("T1", 30.0, PARAMS.wheelbase_m, None, 0)
    healthy, _ = run_open_loop(PlantSimulation(road, 20.0), 0.0)
    assert np.max(np.abs(column(healthy, "roll_rad"))) < 1e-15
    faulty, _ = run_open_loop(PlantSimulation(road, 20.0, fault=LeakFault("FL", 0.5, 0.0)), 0.0)
    assert np.sqrt(np.mean(column(faulty, "roll_rad") ** 2)) > 1e-3


def test_fault_starts_at_onset_and_loses_the_stated_share():
    road = road_from_spec("T2", 30.0, PARAMS.wheelbase_m, None, 0)
    healthy, _ = run_open_loop(PlantSimulation(road, 6.0), 2.0)
    faulty, _ = run_open_loop(PlantSimulation(road, 6.0, fault=LeakFault("FL", 0.2, 1.5)), 2.0)
    onset = int(round(1.5 / 0.005))
    np.testing.assert_array_equal(healthy[:onset], faulty[:onset])
    assert np.max(np.abs(faulty[onset + 1:] - healthy[onset + 1:])) > 0
    after = faulty[onset:]
    # F_delta = (1 - alpha) * F_sa,nominal and the delivered force is alpha * F_sa,nominal (eq. 7).
    np.testing.assert_allclose(column(after, "fdelta_fl_n"), 4.0 * column(after, "force_fl_n"),
                               rtol=1e-12, atol=1e-9)
    assert np.all(column(faulty, "fdelta_fr_n") == 0.0)
    assert np.all(column(faulty[:onset], "fdelta_fl_n") == 0.0)


def test_currents_are_clipped_to_the_damper_range():
    road = road_from_spec("T2", 30.0, PARAMS.wheelbase_m, None, 0)
    sim = PlantSimulation(road, 2.0)
    s_over, s_max = sim.initial_state(), sim.initial_state()
    for _ in range(sim.n_periods):
        s_over, sample_over = sim.step(s_over, [10.0, -1.0, np.nan, 6.0])
        s_max, sample_max = sim.step(s_max, [6.0, 0.0, 0.0, 6.0])
    np.testing.assert_array_equal(s_over.x, s_max.x)
    np.testing.assert_array_equal(sample_over.truth[dynamics.OUT_CURRENT:dynamics.OUT_CURRENT + 4],
                                  [6.0, 0.0, 0.0, 6.0])


def test_sensor_noise_is_seeded_and_has_the_requested_spread():
    road = road_from_spec("T2", 30.0, PARAMS.wheelbase_m, None, 0)
    noise = SensorNoise(acc_s=0.1, zdef=1e-4)
    runs = [run_open_loop(PlantSimulation(road, 6.0, noise=noise, seed=s), 0.0) for s in (7, 7, 8)]
    (truth_a, meas_a), (_, meas_b), (_, meas_c) = runs
    np.testing.assert_array_equal(meas_a, meas_b)
    assert np.any(meas_a != meas_c)
    error = meas_a - truth_a[:, dynamics.OUT_SENSORS:dynamics.OUT_SENSORS + dynamics.N_SENSORS]
    std = error.std(axis=0)
    np.testing.assert_allclose(std[0:4], 0.1, rtol=0.1)
    np.testing.assert_array_equal(std[4:8], 0.0)
    np.testing.assert_allclose(std[8:12], 1e-4, rtol=0.1)


def test_sensors_are_the_truth_without_noise():
    road = road_from_spec("T2", 30.0, PARAMS.wheelbase_m, None, 0)
    truth, meas = run_open_loop(PlantSimulation(road, 6.0), 1.0)
    np.testing.assert_array_equal(meas, truth[:, dynamics.OUT_SENSORS:dynamics.OUT_SENSORS + 16])
    # corner sprung acceleration follows eq. (5) twice differentiated
    expected = (column(truth, "heave_acc_mps2") + PARAMS.lf_m * column(truth, "pitch_acc_radps2")
                - PARAMS.tf_m * column(truth, "roll_acc_radps2"))
    np.testing.assert_allclose(column(truth, "acc_s_fl"), expected, atol=1e-9)


@pytest.mark.parametrize("corner, alpha, onset", [("XX", 0.5, 0.0), ("FL", 1.5, 0.0),
                                                  ("FL", -0.1, 0.0), ("FL", 0.5, -1.0)])
def test_bad_fault_definitions_are_refused(corner, alpha, onset):
    with pytest.raises(FaultError):
        LeakFault(corner, alpha, onset)


def test_mr_current_lags_its_setpoint_with_the_damper_time_constant(flat_road):
    """damper_tau_s: first-order lag of each damper's current; 0 (default) = the setpoint at once."""
    tau = 0.015
    lagged = PlantSimulation(flat_road, 0.1, VehicleParameters(damper_tau_s=tau))
    state = lagged.initial_state()
    currents = []
    for _ in range(4):
        state, sample = lagged.step(state, [6.0, 0.0, 3.0, 6.0])
        currents.append(sample.truth[dynamics.OUT_CURRENT:dynamics.OUT_CURRENT + 4].copy())
    for k, measured in enumerate(currents, start=1):
        expected = np.array([6.0, 0.0, 3.0, 6.0]) * (1.0 - np.exp(-k * 0.005 / tau))
        np.testing.assert_allclose(measured, expected, rtol=1e-12)
    state, sample = lagged.step(state, [0.0] * 4)  # and back down, continuous across periods
    np.testing.assert_allclose(sample.truth[dynamics.OUT_CURRENT], currents[-1][0] * np.exp(-0.005 / tau))
    immediate = PlantSimulation(flat_road, 0.1)
    state, sample = immediate.step(immediate.initial_state(), [6.0, 0.0, 3.0, 6.0])
    np.testing.assert_array_equal(sample.truth[dynamics.OUT_CURRENT:dynamics.OUT_CURRENT + 4], [6.0, 0.0, 3.0, 6.0])



def _roll_and_wheel(sim):
    state, roll, wheel = sim.initial_state(), [], []
    for _ in range(sim.n_periods):
        state, sample = sim.step(state, np.full(4, 6.0))  # 6 A: the MR knee at its steepest
        roll.append(sample.truth[dynamics.OUT_ROLL])
        wheel.append(sample.truth[dynamics.OUT_ZUS])
    return np.array(roll), np.array(wheel)


def test_the_integration_step_follows_the_plants_fastest_mode():
    """Table I keeps 10 RK4 steps a period (its fastest mode, 2 015 1/s at 6 A, is |h lambda| =
    1.0 at 0.5 ms); a 20 kg unsprung mass needs 15, and with them matches 60 steps; a plant no
    step can hold, or one that falls at rest, is refused with the reason."""
    road = road_from_spec("T2", 30.0, PARAMS.wheelbase_m, 2.0, 0)
    assert PlantSimulation(road, 2.0).substeps == 10
    assert PlantSimulation(road, 2.0, substeps=5).substeps == 5  # (the accuracy benchmark's 1 ms: stable)
    light = VehicleParameters(mus_front_kg=20.0)
    auto = PlantSimulation(road, 2.0, params=light)
    assert auto.substeps == 15
    with pytest.raises(SimulationError, match="10 RK4 steps per period cannot integrate"):
        PlantSimulation(road, 2.0, params=light, substeps=10)
    fine = PlantSimulation(road, 2.0, params=light, substeps=60)
    for got, reference in zip(_roll_and_wheel(auto), _roll_and_wheel(fine)):
        assert np.abs(got - reference).max() < 1e-3 * np.abs(reference).max()
    with pytest.raises(SimulationError, match="mode too fast to integrate"):
        PlantSimulation(road, 2.0, params=VehicleParameters(kt_npm=1e15))
    with pytest.raises(SimulationError, match="unstable at rest"):
        PlantSimulation(road, 2.0, params=VehicleParameters(ks_front_npm=1.0))
