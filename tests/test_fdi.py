"""Parity-space isolation and estimation (eq. 14-18) on the plant, with DBC-quantised sensors."""

import json

import numpy as np
import pytest

from dbc.codec import CanCodec
from ecu import fdi, parity_space
from ecu.calibration import CORNERS, load_calibration
from ecu.fault_isolation import IsolationSettings, IsolationState, isolation_step
from ecu.fdi_calibration import FDI_CALIBRATION_PATH, FdiCalibrationError, load_isolation_settings
from hil.fdi_thresholds import derive
from ecu.vehicle_model import continuous_vehicle, discretise
from dbc.codec import sensor_quantiser
from hil.scenario import InProcessBench, metrics
from plant_sim import dynamics as d
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
from plant_sim.vehicle_parameters import VehicleParameters

CALIBRATION = load_calibration()
CODEC = CanCodec()
DESIGN = fdi.make_design(CALIBRATION, sensor_quantiser(CODEC).lsb)
SETTINGS = load_isolation_settings()


BENCH = InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc")


def run(road, duration, fault, seed=0):
    """The in-process bench (fixed-point LPV, integer FDI, compensation): its result."""
    sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, duration, seed), duration, fault=fault)
    return BENCH.run(sim)


def test_residual_space_is_blind_to_state_and_road():
    stacked = DESIGN.stacked
    assert DESIGN.N.shape[0] == 4  # s = 0 with accelerometers, z_def and zdot_def
    scale = np.abs(stacked.H).max()
    assert np.abs(DESIGN.N @ stacked.H).max() < 1e-9 * scale
    assert np.abs(DESIGN.N @ stacked.G_r).max() < 1e-9 * max(np.abs(stacked.G_r).max(), 1.0)
    for g in stacked.G_f:
        assert np.linalg.norm(DESIGN.N @ g) > 1e-6  # every fault shows


def test_accelerometers_alone_at_s0_see_no_fault():
    """The notes' check: with accelerometers only, s = 1 leaves only the rigid-body relation."""
    model = discretise(continuous_vehicle(CALIBRATION), CALIBRATION.ts_s, ("acc_s", "acc_us"))
    design = parity_space.design(model, 1, np.full(8, 0.01))
    assert max(np.linalg.norm(design.N @ g) for g in design.stacked.G_f) < 1e-9


def test_fault_free_relations_are_exact_without_quantisation():
    sim = PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), 6.0)
    state, sample = sim.initial_state(), None
    sample = sim.sample(state)
    fdi_state = fdi.initial_state(DESIGN)
    previous = np.zeros(4)
    worst = 0.0
    for k in range(sim.n_periods):
        currents = np.full(4, 1.0 + 0.5 * np.sin(k / 7.0))
        fdi_state, out = fdi.fdi_step(DESIGN, SETTINGS, CALIBRATION.damper, fdi_state, sample.sensors, previous,
                                      currents, sample.t_s)
        worst = max(worst, out.scores.max())
        previous = currents
        state, sample = sim.step(state, currents)
    assert worst < 1e-6


@pytest.mark.parametrize("corner", CORNERS)
def test_a_leak_at_each_corner_is_isolated_within_a_tenth_of_a_second(corner):
    result = run("T2", 6.0, LeakFault(corner, 0.2, 1.5))
    assert result.isolated_corner == corner
    assert 1.5 <= result.isolation_time_s <= 1.6


def test_t1_front_left_isolated_and_estimated_within_ten_percent():
    result = run("T1", 20.0, LeakFault("FL", 0.5, 0.0))
    assert result.isolated_corner == "FL" and result.isolation_time_s <= 0.1
    k0 = int(round(result.isolation_time_s / 0.005))
    true = result.table[k0:-1, d.OUT_FDELTA]
    estimate = result.fault_estimates_n[k0:-1, 0]
    assert np.sqrt(np.mean((estimate - true) ** 2)) <= 0.10 * np.sqrt(np.mean(true ** 2))


def test_every_estimate_is_blind_to_a_body_heave_force_and_unbiased_for_its_own_leak():
    heave = DESIGN.N @ DESIGN.stacked.G_h
    for i, estimator in enumerate(DESIGN.estimators):
        own = DESIGN.N @ DESIGN.stacked.G_f[i]
        assert (estimator @ own).item() == pytest.approx(1.0, abs=1e-5)
        assert abs((estimator @ heave).item()) < 1e-5 * np.linalg.norm(estimator) * np.linalg.norm(heave)


@pytest.mark.parametrize("ms_kg, corner", [(2235.0, "FL"), (1829.0, "FL"), (2235.0, "RR")])
def test_a_sprung_mass_off_the_calibration_does_not_bias_the_estimate(ms_kg, corner):
    """The plant 10 % heavier or lighter than the ECUs' ms (payload): F_hat on T1 stays within 5 %
    (measured 0.7 %, 0.7 %, 4.2 %; without the heave force in its least squares 16.4 %, 19.7 %, 9.1 %)."""
    params = VehicleParameters().with_overrides({"ms_kg": ms_kg})
    sim = PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), 20.0, params=params,
                          fault=LeakFault(corner, 0.5, 0.0))
    result = BENCH.run(sim)
    assert result.isolated_corner == corner
    i = CORNERS.index(corner)
    k0 = int(round(result.isolation_time_s / 0.005))
    true = result.table[k0:-1, d.OUT_FDELTA + i]
    estimate = result.fault_estimates_n[k0:-1, i]
    assert np.sqrt(np.mean((estimate - true) ** 2)) <= 0.05 * np.sqrt(np.mean(true ** 2))


@pytest.mark.parametrize("road, duration, seed", [("T1", 20.0, 7), ("T2", 6.0, 7), ("iso8608:A", 10.0, 7),
                                                  ("iso8608:B", 10.0, 7), ("iso8608:C", 10.0, 7)])
def test_no_false_alarm_on_fault_free_roads(road, duration, seed):
    result = run(road, duration, LeakFault(), seed)
    assert result.isolated_corner is None
    assert result.scores.max() < SETTINGS.detect_threshold


def test_stored_thresholds_are_reproduced():
    stored = json.loads(FDI_CALIBRATION_PATH.read_text())
    fresh = derive(CALIBRATION, CODEC)
    assert fresh["detect_threshold"] == pytest.approx(stored["detect_threshold"], rel=1e-6)
    assert fresh["separation_ratio"] == pytest.approx(stored["separation_ratio"], rel=1e-9)


def test_isolation_needs_persistence_and_separation_then_latches():
    settings = IsolationSettings(detect_threshold=100.0, separation_ratio=2.0, persistence=3)
    state = IsolationState()
    fl = np.array([500.0, 100.0, 50.0, 10.0])
    ambiguous = np.array([500.0, 400.0, 0.0, 0.0])
    for k, scores in enumerate([fl, fl, ambiguous, fl, fl]):
        state = isolation_step(settings, state, scores, k * 0.005)
        assert state.isolated is None
    state = isolation_step(settings, state, fl, 0.025)
    assert state.isolated == "FL" and state.isolated_at_s == pytest.approx(0.025)
    state = isolation_step(settings, state, np.array([0.0, 900.0, 0.0, 0.0]), 0.03)
    assert state.isolated == "FL"  # latched


@pytest.mark.parametrize("override", [{"b1_nspm": 3113.0}, {"b1_nspm": 2547.0}, {"fc_npa": 570.9},
                                      {"ms_kg": 2133.6}])
def test_calibration_mismatch_raises_no_alarm_and_the_leak_is_still_found(override):
    """The plant's dampers or mass a few percent off the ECUs' calibration (eq. 7 gate)."""
    params = VehicleParameters().with_overrides(override)
    bench = InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc")
    road = road_from_spec("T2", 30.0, 3.67, None, 0)
    fault_free = metrics(sim := PlantSimulation(road, 6.0, params=params), bench.run(sim))
    assert fault_free["isolated_corner"] is None
    leaking = PlantSimulation(road, 6.0, params=params, fault=LeakFault("FL", 0.2, 1.5))
    m = metrics(leaking, bench.run(leaking))
    assert m["isolated_corner"] == "FL" and m["isolation_time_s"] <= 1.6


@pytest.mark.parametrize("content, message", [
    (None, "cannot read"),
    ("{", "is not JSON"),
    ("[1, 2]", "must hold a JSON object"),
    ('{"detect_threshold": NaN, "separation_ratio": 1.7, "persistence": 3}', "detect_threshold must be a number > 0"),
    ('{"detect_threshold": 10, "persistence": 3}', "separation_ratio must be a number > 0"),
    ('{"detect_threshold": 10, "separation_ratio": 1.7, "persistence": 2.5}', "whole number of cycles"),
])
def test_a_damaged_fdi_calibration_is_one_clear_error(tmp_path, content, message):
    path = tmp_path / "fdi_calibration.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(FdiCalibrationError, match=message):
        load_isolation_settings(path)
