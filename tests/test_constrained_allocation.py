"""Constrained compensation over all four dampers (issue: beyond eq. 25)."""

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from dbc.codec import CanCodec
from ecu import corner_ecu, supervisor_ecu
from ecu import current_fixed_point as cfp
from ecu.calibration import load_calibration
from ecu.constrained_allocation import (LOAD_WEIGHTS, RIDGE, SWEEPS, achievable_intervals, allocate_forces,
                                        constrained_forces_raw, shadow_compensation_raw)
from ecu.fdi_calibration import load_isolation_settings
from ecu.reallocation import body_load_matrix
from hil.scenario import InProcessBench, metrics
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

CALIBRATION = load_calibration()
A = LOAD_WEIGHTS[:, None] * body_load_matrix(1.56, 2.11, 0.85, 0.85)
CONFIG = supervisor_ecu.make_supervisor_config(CALIBRATION, CanCodec(), load_isolation_settings(), "ftc",
                                               "constrained")
VEHICLE = CALIBRATION.vehicle
A_CAL = LOAD_WEIGHTS[:, None] * body_load_matrix(VEHICLE["lf_m"], VEHICLE["lr_m"], VEHICLE["tf_m"], VEHICLE["tr_m"])


def integer_forces(c, estimate_n, remaining_q15, tanh_q15, nominal_raw, own_raw):
    """The run time's allocation (CompForce counts) for the calibration's vehicle."""
    k, wire = CONFIG.constrained, CONFIG.wire
    return constrained_forces_raw(k.a_q16, k.col_norm2_q32, k.params(), wire.current_raw_max, *wire.force_raw_range,
                                  c, estimate_n, remaining_q15, np.asarray(tanh_q15, dtype=np.int64),
                                  np.asarray(nominal_raw, dtype=np.int64), own_raw)


def test_fixed_sweeps_reach_the_bounded_least_squares_optimum():
    rng = np.random.default_rng(0)
    mu = RIDGE * float(np.einsum("ij,ij->j", A, A).mean())
    augmented = np.vstack([A, np.sqrt(mu) * np.eye(4)])
    for _ in range(300):
        lo, hi = -rng.uniform(0, 2000, 4), rng.uniform(0, 2000, 4)
        one_sided = rng.random(4) < 0.5
        lo[one_sided] = 0.0
        target = A[:, rng.integers(4)] * rng.uniform(-3000, 3000)
        x = allocate_forces(A, target, lo, hi, SWEEPS)
        assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)
        reference = lsq_linear(augmented, np.concatenate([target, np.zeros(4)]), bounds=(lo, hi)).x
        cost = lambda v: np.sum((A @ v - target) ** 2) + mu * np.sum(v ** 2)
        assert cost(x) <= cost(reference) + 0.005 * max(np.sum(target ** 2), 1.0)  # measured worst 0.17 %


def test_with_room_to_spare_the_lost_loads_are_restored():
    target = A[:, 0] * 500.0
    x = allocate_forces(A, target, np.full(4, -1e5), np.full(4, 1e5))
    np.testing.assert_allclose(A @ x, target, rtol=0.05)


def test_intervals_follow_motion_current_range_and_leak():
    tanh_v = np.array([0.5, -1.0, 0.0, 1.0])
    lo, hi = achievable_intervals(tanh_v, np.array([0.5, 1, 1, 1]), 600.0, np.array([1.0, 2.0, 1.0, 0.0]), 6.0)
    np.testing.assert_allclose(lo, [-150.0, -2400.0, 0.0, 0.0])
    np.testing.assert_allclose(hi, [750.0, 1200.0, 0.0, 3600.0])


def test_allocator_includes_the_leaking_damper():
    in0 = CONFIG.constrained.nominal_default_raw
    forces = integer_forces(0, 800, 1 << 14, [6000] * 4, [in0] * 4, 0)  # all extending, alpha 0.5
    assert forces[0] > 0  # the leaking corner is asked for part of its own loss


def test_the_integer_allocation_is_its_float_reference_to_a_count():
    """2 000 random cycles (any corner, F_hat, alpha, motion, nominal currents, own compensation):
    the run time's CompForce counts against the float functions' forces rounded to counts
    (measured: 99.7 % the same count, the rest +-1)."""
    rng = np.random.default_rng(1)
    wire, damper = CONFIG.wire, CONFIG.damper
    same = 0
    for _ in range(2000):
        c, estimate, remaining = int(rng.integers(4)), int(rng.integers(-3000, 3000)), int(rng.integers(8000, 32769))
        tanh, nominal, own = rng.integers(-32768, 32769, 4), rng.integers(0, 2001, 4), int(rng.integers(-300, 300))
        alpha = np.where(np.arange(4) == c, remaining / 32768.0, 1.0)
        lo, hi = achievable_intervals(tanh / 32768.0, alpha, damper.fc_npa, nominal * wire.current_lsb_a, damper.imax_a)
        loss = estimate - (1 - remaining / 32768.0) * damper.fc_npa * tanh[c] / 32768.0 * own * wire.current_lsb_a
        reference = np.clip(np.rint(allocate_forces(A_CAL, A_CAL[:, c] * loss, lo, hi) / wire.force_lsb_n),
                            *wire.force_raw_range)
        counts = integer_forces(c, estimate, remaining, tanh, nominal, own)
        assert np.abs(counts - reference).max() <= 1
        same += int(np.all(counts == reference))
    assert same >= 0.97 * 2000


def test_the_shadow_is_the_compensation_the_corner_added():
    """The supervisor's reconstruction of a corner's cycle (eq. 29 inverted) on 5 000 random cases:
    where the corner's request was delivered, setpoint - shadow is exactly its nominal current."""
    p, in0 = CONFIG._current_params, CONFIG.constrained.nominal_default_raw
    imax = CONFIG.wire.current_raw_max
    rng = np.random.default_rng(2)
    delivered = 0
    for _ in range(5000):
        nominal, force = int(rng.integers(0, imax + 1)), int(rng.integers(-200, 201))
        tanh, authority = int(rng.integers(-32768, 32769)), int(rng.integers(4000, 32769))
        comp_q8, status = cfp.compensation_q8(p, nominal, force, tanh, authority)
        setpoint = int(cfp.total_setpoint_raw(p, nominal, int(comp_q8)))
        shadow = int(shadow_compensation_raw(p, in0, setpoint, force, tanh, authority))
        if status == cfp.STATUS_DELIVERED and 0 < setpoint < imax:
            assert setpoint - shadow == nominal
            delivered += 1
        elif status == cfp.STATUS_NONE:
            assert shadow == 0
    assert delivered > 1000


def run(allocation, road="T1", duration=20.0, fault=LeakFault("FL", 0.5, 0.0)):
    sim = PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 0), duration, fault=fault)
    bench = InProcessBench(CALIBRATION, CanCodec(), load_isolation_settings(), "ftc", allocation=allocation)
    return metrics(sim, bench.run(sim))


def test_constrained_allocation_beats_eq_25_on_t1_and_asks_for_what_can_be_delivered():
    paper, constrained = run("paper"), run("constrained")
    assert constrained["isolated_corner"] == paper["isolated_corner"] == "FL"
    assert constrained["roll_rms_rad"] < 0.7 * paper["roll_rms_rad"]
    assert constrained["compensation_not_deliverable_fraction"] < 0.5 * paper["compensation_not_deliverable_fraction"]
    assert constrained["max_current_a"] <= 6.0


def test_unknown_allocation_is_refused():
    with pytest.raises(ValueError, match="unknown allocation"):
        InProcessBench(CALIBRATION, CanCodec(), load_isolation_settings(), "ftc", allocation="magic")


@pytest.mark.parametrize("allocation", ["constrained", "chassis"])
def test_corner_and_supervisor_estimate_the_loss_ratio_sample_for_sample(allocation):
    """One estimator (fault_isolation.loss_ratio_step), one start: the cycle SUP_CMD first names the
    isolated corner. The corner's and the supervisor's running sums agree on every cycle."""
    bench = InProcessBench(CALIBRATION, CanCodec(), load_isolation_settings(), "ftc", allocation=allocation)
    sim = PlantSimulation(road_from_spec("T1", 30.0, 3.67, 3.0, 0), 3.0, fault=LeakFault("FL", 0.5, 0.0))
    corners = [corner_ecu.initial_state(c) for c in bench.corners]
    sup = supervisor_ecu.initial_state(bench.supervisor)
    state = sim.initial_state()
    sample = sim.sample(state)
    previous, command, compared = np.zeros(4, dtype=np.int64), None, 0
    for _ in range(sim.n_periods):
        raw = bench.sensors_raw(sample.sensors)
        setpoints = np.zeros(4, dtype=np.int64)
        for i, config in enumerate(bench.corners):
            corners[i], out = corner_ecu.corner_step(config, corners[i], raw, previous, command)
            setpoints[i] = out.setpoint_raw
        sup, sup_out = supervisor_ecu.supervisor_step(bench.supervisor, sup, raw, previous, sample.t_s)
        assert (corners[0].loss_num, corners[0].loss_den) == (sup.loss_num, sup.loss_den)
        compared += sup.loss_den > 0
        command, previous = sup_out.command, setpoints
        state, sample = sim.step(state, setpoints * bench.wire.current_lsb_a)
    assert sup_out.isolated_corner == "FL" and compared > 500
