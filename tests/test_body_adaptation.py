"""The supervisor's online body mass / inertia errors (ecu.body_adaptation) in its isolation decision."""

import dataclasses

import numpy as np
import pytest

from dbc.codec import CanCodec
from ecu import body_adaptation, fdi_fixed_point, supervisor_ecu
from ecu.calibration import load_calibration
from ecu.fdi_calibration import load_isolation_settings
from ecu.fault_isolation import IsolationSettings
from hil.fdi_thresholds import persistent_score
from hil.scenario import InProcessBench
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
from plant_sim.vehicle_parameters import VehicleParameters

CALIBRATION = load_calibration()
CODEC = CanCodec()
SETTINGS = load_isolation_settings()
NEVER = IsolationSettings(float("inf"), float("inf"), 1 << 30)
T2 = road_from_spec("T2", 30.0, 3.67, None, 0)
IXX_PLUS_10 = {"ixx_kgm2": 928.4}


def t2(plant=None, fault=LeakFault()):
    return PlantSimulation(T2, 6.0, VehicleParameters().with_overrides(plant or {}), fault)


def without_adaptation(calibration):
    return dataclasses.replace(calibration, fdi=dict(calibration.fdi, body_adaptation_prior=0.0))


def learnt_errors(plant) -> np.ndarray:
    """theta (heave, roll, pitch) the supervisor holds at the end of fault-free T2 on ``plant``."""
    config = supervisor_ecu.make_supervisor_config(CALIBRATION, CODEC, NEVER, "ftc", "chassis")
    bench = InProcessBench(CALIBRATION, CODEC, NEVER, "ftc", allocation="chassis")
    held = {}
    original = supervisor_ecu.supervisor_step

    def spy(config_, state_, *args, **kwargs):  # the stepwise loop's supervisor, its state kept
        new_state, out = original(config_, state_, *args, **kwargs)
        held["state"] = new_state
        return new_state, out

    supervisor_ecu.supervisor_step = spy
    try:
        bench.run(t2(plant), stage_s={})
    finally:
        supervisor_ecu.supervisor_step = original
    sums = held["state"].body_sums
    return (sums[:3] / 2.0 ** body_adaptation.THETA_Q * 2.0 ** body_adaptation.CORRECTION_SHIFT
            / (sums[3:] + config.body.prior))


@pytest.mark.parametrize("plant, expected", [({}, (0.0, 0.0, 0.0)), (IXX_PLUS_10, (0.0, 0.1, 0.0)),
                                             ({"iyy_kgm2": 3990.6}, (0.0, 0.0, -0.1))])
def test_the_supervisor_learns_the_body_inertia_error_on_a_rough_road(plant, expected):
    theta = learnt_errors(plant)
    assert np.all(np.abs(theta - np.array(expected)) < 0.01), theta


def test_an_inertia_error_no_longer_holds_fault_free_scores_above_the_threshold():
    adapted = InProcessBench(CALIBRATION, CODEC, NEVER, "ftc", allocation="chassis").run(t2(IXX_PLUS_10))
    plain = InProcessBench(without_adaptation(CALIBRATION), CODEC, NEVER, "ftc", allocation="chassis").run(
        t2(IXX_PLUS_10))
    assert persistent_score(plain.scores) > 10 * SETTINGS.detect_threshold  # measured 20 800 against 842
    assert persistent_score(adapted.scores) < SETTINGS.detect_threshold  # measured 586


@pytest.mark.parametrize("plant, corner", [(IXX_PLUS_10, "RR"), ({"iyy_kgm2": 4877.4}, "FL")])
def test_a_leak_with_the_inertia_off_the_calibration_is_isolated_at_its_own_corner(plant, corner):
    fault = LeakFault(corner, 0.2, 1.5)
    plain = InProcessBench(without_adaptation(CALIBRATION), CODEC, SETTINGS, "ftc", allocation="chassis").run(
        t2(plant, fault))
    adapted = InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc", allocation="chassis").run(t2(plant, fault))
    assert plain.isolated_corner == "RL"  # the model error decided the corner before
    assert adapted.isolated_corner == corner and adapted.isolation_time_s - 1.5 <= 0.03


def test_without_the_prior_the_decision_takes_the_fdi_scores_as_they_are():
    """Prior 0: the supervisor decides on the FDI's own scores, cycle for cycle; with the prior, on others."""
    rng = np.random.default_rng(1)
    differ = {}
    for name, calibration in (("off", without_adaptation(CALIBRATION)), ("on", CALIBRATION)):
        config = supervisor_ecu.make_supervisor_config(calibration, CODEC, SETTINGS, "ftc", "paper")
        assert config.body.enabled == (name == "on")
        state, differ[name] = supervisor_ecu.initial_state(config), 0
        for k in range(200):
            sensors, setpoints = rng.integers(-300, 301, 16), rng.integers(0, 2001, 4)
            fdi_scores = fdi_fixed_point.fdi_step(config.fdi, sensors, setpoints).scores_q  # (no current lag)
            state, out = supervisor_ecu.supervisor_step(config, state, sensors, setpoints, k * 0.005)
            differ[name] += not np.array_equal(out.scores, fdi_scores / 2.0 ** (2 * fdi_fixed_point.QE))
    assert differ["off"] == 0 and differ["on"] > 100


def test_a_negative_calibration_prior_is_one_clear_error(tmp_path):
    from ecu.calibration import CALIBRATION_PATH, CalibrationError
    text = CALIBRATION_PATH.read_text().replace("body_adaptation_prior = 1.0e5", "body_adaptation_prior = -1.0")
    path = tmp_path / "calibration.toml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=r"\[fdi\] body_adaptation_prior must be >= 0"):
        load_calibration(path)
