"""The integer corner controller against its float reference."""

import numpy as np
import pytest

from dbc.codec import CanCodec
from ecu import lpv_controller, lpv_fixed_point as fp, q_format
from ecu.calibration import load_calibration
from hil.in_process import lpv_corners, lpv_fixed_point_corners, rms, run_closed_loop
from plant_sim import dynamics as d
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

CODEC = CanCodec()
CONTROLLERS = lpv_controller.load_controllers(load_calibration())
FIXED = fp.fixed_point_corners(CONTROLLERS, CODEC)
ZDEF_LSB, _ = CODEC.signal_scale("PLANT_SENSORS_FL", "SuspDeflection")
RATE_LSB, _ = CODEC.signal_scale("PLANT_SENSORS_FL", "SuspDeflectionRate")
CURRENT_LSB, _ = CODEC.signal_scale("ECU_FL_OUT", "CurrentSetpoint")
IMAX_A = 6.0


def test_rounding_is_half_up_with_an_arithmetic_shift():
    assert [q_format.shift_round(v, 1) for v in (3, 1, -1, -3, -4)] == [2, 1, 0, -1, -2]
    assert q_format.shift_round(5, -2) == 20


def test_tanh_tables_are_accurate_to_one_q15_step():
    for v in np.linspace(-20, 20, 4001):
        v_q20 = np.int64(round(v * 2**20))
        assert abs(fp._lookup(q_format.TANH_Q15, v_q20, False) / 2**15 - np.tanh(abs(v))) < 2 / 2**15
        expected = np.tanh(v) / v if v else 1.0
        assert abs(fp._lookup(q_format.TANH_RATIO_Q15, v_q20, True) / 2**15 - expected) < 2 / 2**15
    signed = fp.signed_tanh_q15_array(np.array([-3 << 20, 0, 3 << 20], dtype=np.int64))
    assert signed[0] == -signed[2] and signed[1] == 0


def test_polytope_weights_are_a_partition_of_unity():
    fx = FIXED["FL"]
    for rho1 in range(-1000, 40000, 3331):
        for rho2 in range(-500, 200000, 17011):
            xi = fp.polytope_weights_q15(fx, rho1, rho2)
            assert xi.sum() == 2**15 and np.all(xi >= 0)


def recorded_inputs():
    """Raw deflection signals of a float closed loop on T1 with the front-left leak."""
    sim = PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), 20.0, fault=LeakFault("FL", 0.5, 0.0))
    table = run_closed_loop(sim, lpv_corners(CONTROLLERS))
    return (np.rint(table[:, d.OUT_ZDEF] / ZDEF_LSB).astype(int),
            np.rint(table[:, d.OUT_ZDEFDOT] / RATE_LSB).astype(int))


@pytest.mark.parametrize("corner", ["FL", "RL"])
def test_fixed_point_follows_the_float_reference_on_recorded_inputs(corner):
    zdef_raw, rate_raw = recorded_inputs()
    float_state = lpv_controller.initial_state(CONTROLLERS[corner])
    fixed_state = fp.initial_state(FIXED[corner])
    errors = []
    for z, r in zip(zdef_raw, rate_raw):
        float_state, current_float = lpv_controller.step(CONTROLLERS[corner], float_state, z * ZDEF_LSB, r * RATE_LSB)
        fixed_state, current_raw = fp.step(FIXED[corner], fixed_state, z, r)
        errors.append(current_raw * CURRENT_LSB - current_float)
    errors = np.abs(np.array(errors))
    assert errors.max() <= 2 * CURRENT_LSB  # per step: within two output LSBs
    half = len(errors) // 2
    assert errors[half:].mean() <= errors[:half].mean() * 1.5 + 1e-4  # no drift


def test_full_scale_inputs_do_not_overflow():
    fx = FIXED["FL"]
    state = fp.initial_state(fx)
    lo_z, hi_z = CODEC.signal_raw_range("PLANT_SENSORS_FL", "SuspDeflection")
    lo_r, hi_r = CODEC.signal_raw_range("PLANT_SENSORS_FL", "SuspDeflectionRate")
    for k in range(4000):  # full-scale square wave near the body mode
        high = (k // 40) % 2 == 0
        state, current = fp.step(fx, state, hi_z if high else lo_z, hi_r if high else lo_r)
        assert 0 <= current <= round(2 * CONTROLLERS["FL"].mean_current_a / CURRENT_LSB) + 1
        assert np.all(np.abs(state.x) < 2**31 - 1)  # the l1 bound keeps them off saturation


@pytest.mark.parametrize("road, duration, fault", [("T1", 20.0, LeakFault("FL", 0.5, 0.0)),
                                                  ("T2", 6.0, LeakFault("FL", 0.2, 1.5))])
def test_closed_loop_fixed_point_matches_float(road, duration, fault):
    runs = {}
    for label, law in (("float", lpv_corners(CONTROLLERS)), ("fixed", lpv_fixed_point_corners(FIXED, CODEC))):
        sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 0), duration, fault=fault)
        runs[label] = run_closed_loop(sim, law)
    roll = {k: rms(t, d.OUT_ROLL) for k, t in runs.items()}
    assert abs(roll["fixed"] - roll["float"]) <= 0.02 * roll["float"]
    current_diff = runs["fixed"][:, d.OUT_CURRENT:d.OUT_CURRENT + 4] - runs["float"][:, d.OUT_CURRENT:d.OUT_CURRENT + 4]
    assert np.sqrt(np.mean(current_diff ** 2)) <= 0.01 * IMAX_A
