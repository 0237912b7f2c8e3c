"""The integer FDI against its float reference."""

import numpy as np
import pytest

from dbc.codec import CanCodec
from ecu import fdi, fdi_fixed_point as ff, parity_space
from ecu.calibration import load_calibration
from ecu.fdi_calibration import load_isolation_settings
from ecu.vehicle_model import continuous_vehicle, discretise
from dbc.codec import sensor_quantiser
from hil.scenario import InProcessBench, metrics
from plant_sim import dynamics as d
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

CALIBRATION = load_calibration()
CODEC = CanCodec()
QUANTISE = sensor_quantiser(CODEC)
CURRENT_LSB, _ = CODEC.signal_scale("ECU_FL_OUT", "CurrentSetpoint")
DESIGN = fdi.make_design(CALIBRATION, QUANTISE.lsb)
FIXED = ff.design_fixed_point(DESIGN, QUANTISE.lsb, CURRENT_LSB, CALIBRATION.damper["a1_spm"],
                              CALIBRATION.damper["a2_pm"])
SETTINGS = load_isolation_settings()


def scenario(road, duration, fault):
    return PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 0), duration, fault=fault)


def test_integer_fdi_follows_the_float_reference_on_recorded_inputs():
    recorded = InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc").run(scenario("T2", 6.0, LeakFault("RL", 0.2, 1.5)))
    currents = recorded.table[:, d.OUT_CURRENT:d.OUT_CURRENT + 4]
    sim = scenario("T2", 6.0, LeakFault("RL", 0.2, 1.5))
    state, sample = sim.initial_state(), None
    sample = sim.sample(state)
    parity = parity_space.initial_state(DESIGN, 16)
    a1, a2 = CALIBRATION.damper["a1_spm"], CALIBRATION.damper["a2_pm"]
    previous = np.zeros(4)
    for k in range(sim.n_periods):
        y = QUANTISE(sample.sensors)
        rho1 = np.tanh(a1 * y[12:16] + a2 * y[8:12])
        parity = parity_space.push(parity, y, rho1 * previous, rho1 * currents[k + 1])
        eps = parity_space.residual_vector(DESIGN, parity)
        out = ff.fdi_step(FIXED, np.rint(y / QUANTISE.lsb), np.rint(previous / CURRENT_LSB))
        scores = parity_space.glr_scores(DESIGN, eps)
        np.testing.assert_allclose(out.scores_q / 2 ** 16, scores, rtol=0.01, atol=0.5)
        np.testing.assert_allclose(out.residuals_q / 2 ** 8, parity_space.isolation_residuals(DESIGN, eps), atol=0.5)
        estimates = [parity_space.fault_estimate_n(DESIGN, eps, i) for i in range(4)]
        np.testing.assert_allclose(out.estimates_n, estimates, atol=2.0)
        previous = currents[k + 1]
        state, sample = sim.step(state, currents[k + 1])


@pytest.mark.parametrize("road, duration, fault", [("T1", 20.0, LeakFault("FL", 0.5, 0.0)),
                                                  ("T2", 6.0, LeakFault("RR", 0.2, 1.5))])
def test_integer_and_float_fdi_take_the_same_decision(road, duration, fault):
    runs = {}
    for label, float_fdi in (("int", False), ("float", True)):
        sim = scenario(road, duration, fault)
        runs[label] = metrics(sim, InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc", float_fdi=float_fdi).run(sim))
    assert runs["int"]["isolated_corner"] == runs["float"]["isolated_corner"] == fault.corner
    assert runs["int"]["isolation_time_s"] == runs["float"]["isolation_time_s"]
    assert runs["int"]["roll_rms_rad"] == pytest.approx(runs["float"]["roll_rms_rad"], rel=0.01)


def test_integer_fdi_is_only_made_for_s0():
    model = discretise(continuous_vehicle(CALIBRATION), CALIBRATION.ts_s)
    design_s1 = parity_space.design(model, 1, QUANTISE.lsb / np.sqrt(12))
    with pytest.raises(ValueError, match="s = 0"):
        ff.design_fixed_point(design_s1, QUANTISE.lsb, CURRENT_LSB, 37.8, 22.1)
