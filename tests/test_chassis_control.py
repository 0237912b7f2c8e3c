"""The chassis-level supervisor law (ecu/chassis_control.py) and its corner side."""

import dataclasses

import numpy as np
from scipy.linalg import solve_discrete_are
import pytest
from scipy.optimize import minimize

from dbc.codec import CanCodec
from ecu import chassis_control, chassis_float32, corner_ecu, supervisor_ecu
from ecu.calibration import CalibrationError, load_calibration
from ecu.current_allocation import DamperModel, chassis_current_a
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench, metrics
from plant_sim import dynamics
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import ChirpRoad, road_from_spec
from plant_sim.simulation import PlantSimulation, SensorNoise

CALIBRATION = load_calibration()
CODEC = CanCodec()
DESIGN = chassis_control.make_design(CALIBRATION)
DAMPER = DamperModel.from_calibration(CALIBRATION)


def test_box_qp_reaches_the_bounded_optimum():
    rng = np.random.default_rng(3)
    worst, n = 0.0, DESIGN.cost.H.shape[0]
    assert n == 4 * DESIGN.gains.horizon_steps
    for _ in range(100):
        u_free = rng.normal(0.0, 3.0, n)
        lo = np.minimum(0.0, rng.normal(0.0, 2.0, n))
        hi = lo + rng.uniform(0.0, 4.0, n)
        g = -DESIGN.cost.H @ u_free
        u = chassis_float32.box_qp(DESIGN.cost.H, g, lo, hi, u_free, DESIGN.gains.qp_sweeps)
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        cost = lambda x: 0.5 * x @ DESIGN.cost.H @ x + g @ x
        best = minimize(cost, np.clip(u_free, lo, hi), jac=lambda x: DESIGN.cost.H @ x + g, method="L-BFGS-B",
                        bounds=list(zip(lo, hi)), options={"ftol": 1e-15, "gtol": 1e-12}).fun
        scale = abs(cost(np.zeros(n)) - cost(u_free)) + 1e-12
        worst = max(worst, (cost(u) - best) / scale)
    assert worst < 0.01


def test_the_condensed_horizon_qp_is_the_simulated_cost():
    """_condense: 1/2 V'HV + g'V differs from the cost of simulating the horizon by a constant
    (independent of V), and the predicted motion rows are those of the simulated states. The road
    preview: innovations inside the horizon enter the simulated states, those after it the
    cost-to-go's linear term, q_i = Fc'(P E e_i + q_i+1) evaluated here by its recursion."""
    rng = np.random.default_rng(5)
    n, m, me, horizon, preview = 6, 2, 2, 4, 3
    F, G, D = rng.normal(0, 0.4, (n, n)), rng.normal(0, 1, (n, m)), rng.normal(0, 1, (n, m))
    E = rng.normal(0, 1, (n, me))
    A = rng.normal(0, 1, (n + m, n + m))
    W = A @ A.T + np.eye(n + m)
    Q, N, R = W[:n, :n], W[:n, n:], W[n:, n:]
    P = solve_discrete_are(F, G, Q, R, s=N)
    rows = rng.normal(0, 1, (m, n))
    H, g_state, g_lost, g_road, motion, _ = chassis_control._condense(F, G, D, E, Q, N, R, P, horizon, preview,
                                                                      rows, rows)
    s0, lost = rng.normal(0, 1, n), rng.normal(0, 1, m * horizon)
    road = rng.normal(0, 1, me * (horizon + preview))
    closed_t = (F - G @ np.linalg.solve(R + G.T @ P @ G, G.T @ P @ F + N.T)).T
    q = np.zeros(n)
    for j in reversed(range(horizon, horizon + preview)):
        q = closed_t @ (P @ E @ road[me * j:me * (j + 1)] + q)

    def simulated(V):
        s, cost, seen = s0, 0.0, []
        for i in range(horizon):
            v, d, e = V[m * i:m * (i + 1)], lost[m * i:m * (i + 1)], road[me * i:me * (i + 1)]
            cost += s @ Q @ s + 2 * s @ N @ v + v @ R @ v
            seen.append(rows @ s)
            s = F @ s + G @ v + D @ d + E @ e
        return cost + s @ P @ s + 2 * s @ q, np.concatenate(seen)

    g = g_state @ s0 + g_lost @ lost + g_road @ road
    offsets = []
    for _ in range(5):
        V = rng.normal(0, 1, m * horizon)
        cost, seen = simulated(V)
        offsets.append(cost - (0.5 * V @ H @ V + g @ V))
        assert np.allclose(seen, motion[0] @ s0 + motion[1] @ V + motion[2] @ lost + motion[3] @ road)
    assert np.ptp(offsets) < 1e-9 * max(1.0, abs(offsets[0]))


def _bang_bang_run(design, road, speed_mps, cycles=None, alpha=None, noise=None, duration_s=6.0):
    """Open loop on ``road``, currents switching between 0 and 6 A; per cycle the law's state,
    output, and the true augmented state (the plant's, and its road); ``alpha``: the dampers'
    remaining shares the law is told (1: no leak isolated); ``noise``: the sensors' (SensorNoise)."""
    alpha = np.ones(4) if alpha is None else alpha
    sim = PlantSimulation(road, duration_s, **({"noise": noise, "seed": 3} if noise is not None else {}))
    lsb = supervisor_ecu.WireScales.from_codec(CODEC).sensor_lsb
    rng = np.random.default_rng(0)
    state, chassis = sim.initial_state(), chassis_control.initial_state(design)
    sample, held, current = sim.sample(state), np.zeros(4), np.zeros(4)
    for k in range(cycles or sim.n_periods):
        sensors = np.rint(sample.sensors / lsb) * lsb
        if k % 4 == 0:
            current = rng.choice([0.0, 6.0], size=4)
        r1 = chassis_control.rho1(design, sensors[8:12], sensors[12:16])
        chassis = chassis.replace(command_n=DAMPER.fc_npa * r1 * current)
        chassis, out = chassis_control.chassis_step(design, chassis, sensors, held, alpha, np.zeros(4), speed_mps)
        yield chassis, out, np.concatenate([state.x, sim.road_at_period(k)])
        state, sample = sim.step(state, current)
        held = current


def test_the_estimator_tracks_body_rates_and_road_under_bang_bang_currents():
    """Open loop on ISO C with currents switching between 0 and 6 A: what the law is fed."""
    estimates, truth = [], []
    for _, out, true_x in _bang_bang_run(DESIGN, road_from_spec("iso8608:C", 30.0, 3.67, 6.0, 5), 0.0):
        estimates.append(out.x_estimate)
        truth.append(true_x)
    estimates, truth = np.array(estimates)[400:], np.array(truth)[400:]  # after the high-pass settles
    for index in (chassis_control.Z_SC_RATE, chassis_control.ROLL_RATE, chassis_control.PITCH_RATE):
        assert np.corrcoef(estimates[:, index], truth[:, index])[0, 1] > 0.95
    tyre_true = truth[:, 1:5] - truth[:, chassis_control.ROAD]
    tyre_est = estimates[:, 1:5] - estimates[:, chassis_control.ROAD]
    assert np.sqrt(np.mean((tyre_est - tyre_true) ** 2)) < 0.05 * np.sqrt(np.mean(tyre_true ** 2))


def test_the_estimator_sees_the_roll_a_rectified_damper_force_jacks_up():
    """Left dampers hard in compression only, on a road without roll: their mean force lifts the
    left side, a roll over the road that no accelerometer sees (its mean rate is zero). The
    complementary filter recovers it from z_def + F_t / k_t (measured: its mean within 3 % with the 1 s
    blend, 14 % with the earlier 22.4 s;
    leaking towards level with 11.2 s, as the estimator did before, 41 % off after 8 s)."""
    sim = PlantSimulation(ChirpRoad(40 / 3.6, 3.67, 0.03, 1.0, 5.0, 8.0, "chirp", 8.0), 8.0)
    lsb = supervisor_ecu.WireScales.from_codec(CODEC).sensor_lsb
    left = np.array([True, False, True, False])
    mean_error = {}
    towards_level = dataclasses.replace(DESIGN, attitude_from_corners=np.zeros_like(DESIGN.attitude_from_corners),
                                        attitude_blend=float(np.exp(-DESIGN.ts_s / 11.2)))  # the earlier estimator
    for name, design in (("calibration", DESIGN), ("blend towards level", towards_level)):
        state, chassis = sim.initial_state(), chassis_control.initial_state(DESIGN)
        sample, held = sim.sample(state), np.zeros(4)
        estimated, true = [], []
        for _ in range(sim.n_periods):
            sensors = np.rint(sample.sensors / lsb) * lsb
            current = np.where(left & (sensors[12:16] < 0), 6.0, 0.0)
            r1 = chassis_control.rho1(design, sensors[8:12], sensors[12:16])
            chassis = chassis.replace(command_n=DAMPER.fc_npa * r1 * current)
            chassis, out = chassis_control.chassis_step(design, chassis, sensors, held, np.ones(4), np.zeros(4))
            estimated.append(out.x_estimate[chassis_control.ROLL])
            true.append(state.x[chassis_control.ROLL])
            state, sample = sim.step(state, current)
            held = current
        estimated, true = np.array(estimated)[400:], np.array(true)[400:]
        assert abs(true.mean()) > 0.8 * np.sqrt(np.mean(true ** 2))  # the roll is mostly its mean
        mean_error[name] = abs(estimated.mean() - true.mean()) / abs(true.mean())
    assert mean_error["calibration"] < 0.2
    assert mean_error["blend towards level"] > 2 * mean_error["calibration"]


def test_the_attitude_over_the_road_needs_no_damper_model():
    """The tyres' loads on the body axes come from the inertial sensors: an error in the damper
    model (wrong held current, wrong F_hat) moves only the tyre forces' warp mode, never the
    estimated heave, roll and pitch (on T1 it once flipped the sign of the mean roll)."""
    rng = np.random.default_rng(5)
    sensors = np.concatenate([rng.normal(0, 2.0, 4), rng.normal(0, 20.0, 4), rng.normal(0, 0.02, 4),
                              rng.normal(0, 0.2, 4)])
    state = chassis_control.initial_state(DESIGN).replace(body_attitude=np.array([0.01, 0.002, -0.001]))
    r1 = chassis_control.rho1(DESIGN, sensors[chassis_control.ZDEF], sensors[chassis_control.ZDEFDOT])
    x_a, after_a, _ = chassis_control.estimate_state(DESIGN, state, sensors, np.zeros(4), np.zeros(4), r1)
    x_b, after_b, _ = chassis_control.estimate_state(DESIGN, state, sensors, np.array([6.0, 0.0, 3.0, 1.0]),
                                                     np.array([800.0, 0.0, 0.0, 0.0]), r1)
    attitude_a, attitude_b = after_a.body_attitude.astype(float), after_b.body_attitude.astype(float)
    # in float32: what is left of the body loads after the warp projection is rounding, 1e-4 of
    # the change of the road under the wheels or less
    road_change = (x_b[chassis_control.ROAD] - x_a[chassis_control.ROAD]).astype(float)
    assert np.abs(road_change).max() > 1e-4  # the model still sets the warp of the road under the wheels
    tolerance = 1e-4 * np.abs(road_change).max()
    assert attitude_b == pytest.approx(attitude_a, abs=tolerance)
    assert DESIGN.corner_map.T @ road_change == pytest.approx(np.zeros(3), abs=tolerance)


def test_the_rate_anchor_keeps_a_rate_drift_out_of_the_attitude():
    """A standing car whose sprung accelerometers read a constant roll bias: the momentum integral
    drifts, the leak holds it at bias x tau_hp, and the first-order attitude filter passes it on
    x tau_blend. The anchor (body_rate_anchor_s) feeds the attitude innovation back into the rates:
    steady errors 1/tau_hp / (1/tau_hp + tau_blend/tau_a^2) of the unanchored ones (0.33 at the
    calibration's 11.2, 1.4 s and an anchor of 2.8 s); measured in closed loop, it took the 18 s
    noisy training chirp's mean roll estimate error from -2.6 to -1.8 mrad."""
    gains = dataclasses.replace(DESIGN.gains, body_rate_anchor_s=2.8)
    sensors = np.zeros(16)
    sensors[chassis_control.ACC_S] = 0.01 * np.array([1.0, -1.0, 1.0, -1.0])  # left up, right down
    steady = {}
    for anchor in (gains.body_rate_anchor_s, 0.0):
        design = _design_with(body_rate_anchor_s=anchor, road_roll_rate_scale_radps=0.0)  # the inertial filter
        state = chassis_control.initial_state(design)
        r1 = chassis_control.rho1(design, sensors[chassis_control.ZDEF], sensors[chassis_control.ZDEFDOT])
        for _ in range(int(120 / design.ts_s)):
            _, state, _ = chassis_control.estimate_state(design, state, sensors, np.zeros(4), np.zeros(4), r1)
        steady[anchor] = (float(state.body_rate[1]), float(state.body_attitude[1]))
    hp, blend, tau = gains.body_rate_highpass_s, gains.body_attitude_blend_s, gains.body_rate_anchor_s
    expected = (1 / hp) / (1 / hp + blend / tau ** 2)
    with_anchor, without = steady[gains.body_rate_anchor_s], steady[0.0]
    assert abs(without[0]) > 1e-3  # the bias drives the unanchored rate
    assert with_anchor[0] / without[0] == pytest.approx(expected, rel=0.1)
    assert with_anchor[1] / without[1] == pytest.approx(expected, rel=0.1)


def _estimates(design, road, noise=None):
    """Open loop (``_bang_bang_run``, 8 s): estimated and true augmented states, the level-road share."""
    rows = [(out.x_estimate, true_x, out.level_road_share)
            for _, out, true_x in _bang_bang_run(design, road, 0.0, noise=noise, duration_s=8.0)]
    return tuple(np.array(column) for column in zip(*rows))


def test_on_a_road_without_roll_the_level_road_filter_takes_the_roll_over_the_road_plane():
    """The level-road schedule (road_roll_rate_scale_radps): on T1 (the same chirp left and right)
    with one LSB of accelerometer noise the share goes to 1 and the roll estimate, now the roll
    over the road plane, is within a quarter of the inertial filter's error (measured 0.09 against
    1.40 mrad RMS: the momentum integral random-walks on the noise); on ISO C, whose tracks differ,
    the share stays 0 and the estimates are the inertial filter's, value for value."""
    noise = SensorNoise(acc_s=0.016, acc_us=0.08)
    scale = CALIBRATION.chassis["road_roll_rate_scale_radps"]
    assert scale > 0
    level, inertial = _design_with(), _design_with(road_roll_rate_scale_radps=0.0)
    t1 = road_from_spec("T1", 30.0, 3.67, 8.0, 0)
    est, true_x, share = _estimates(level, t1, noise)
    est_inertial, _, share_inertial = _estimates(inertial, t1, noise)
    assert np.all(share_inertial == 0.0)
    assert share[400:].mean() > 0.95  # after 2 s
    error = lambda e: np.sqrt(np.mean((e[400:, chassis_control.ROLL] - true_x[400:, chassis_control.ROLL]) ** 2))
    assert np.sqrt(np.mean(true_x[400:, chassis_control.ROLL] ** 2)) > 5e-3  # the currents do roll the car
    assert error(est) < 0.25 * error(est_inertial)
    iso = road_from_spec("iso8608:C", 30.0, 3.67, 8.0, 5)
    est, _, share = _estimates(level, iso, noise)
    est_inertial, _, _ = _estimates(inertial, iso, noise)
    assert np.all(share == 0.0)
    assert np.array_equal(est, est_inertial)


def _preview_design(seconds: float):
    return chassis_control.make_design(
        dataclasses.replace(CALIBRATION, chassis=dict(CALIBRATION.chassis, road_preview_s=seconds)))


def test_the_rear_road_preview_is_the_front_road_a_wheelbase_later():
    """On T2 (left and right bumps dephased) the rear road the law expects 20 periods ahead, from
    the front wheels' road estimates one wheelbase / speed earlier, is the road the rear wheels
    then meet: its rise over those 100 ms within 10 % RMS (measured 4 %)."""
    design = _preview_design(0.1)
    road = road_from_spec("T2", 30.0, 3.67, 6.0, 0)
    ahead, predicted, rear = 20, [], []
    for chassis, out, true_x in _bang_bang_run(design, road, road.speed_mps):
        now, innovations = chassis_control.rear_road_preview(design, chassis.front_road_m, chassis.front_road_count,
                                                             out.x_estimate[chassis_control.ROAD][2:], road.speed_mps)
        levels = [out.x_estimate[chassis_control.ROAD][2:]]
        for e in [now, *innovations.reshape(-1, 2)[:ahead - 1]]:
            levels.append(design.road_decay * levels[-1] + e)
        predicted.append(levels[-1] - levels[0])
        rear.append(true_x[chassis_control.ROAD][2:])
    predicted, rear = np.array(predicted)[300:-ahead], np.array(rear)
    true_rise = rear[300 + ahead:] - rear[300:-ahead]
    assert np.sqrt(np.mean(true_rise ** 2)) > 5e-3  # the road does rise and fall over 100 ms
    assert np.sqrt(np.mean((predicted - true_rise) ** 2)) < 0.1 * np.sqrt(np.mean(true_rise ** 2))


def test_without_a_speed_the_preview_law_is_the_law_without_one():
    """VehicleSpeed 0 (unknown, a road file): no preview, the commands of road_preview_s = 0;
    with the speed they differ."""
    road = road_from_spec("T2", 30.0, 3.67, 6.0, 0)
    runs = {name: [out.command_n for _, out, _ in _bang_bang_run(design, road, speed, 400)]
            for name, design, speed in (("none", _preview_design(0.0), road.speed_mps),
                                        ("unknown", _preview_design(0.1), 0.0),
                                        ("preview", _preview_design(0.1), road.speed_mps))}
    assert np.array_equal(runs["none"], runs["unknown"])
    assert not np.allclose(runs["none"], runs["preview"])


def _design_with(**chassis):
    """The design of the calibration's [chassis] without its accommodation, level-road and
    rough-road tables, with these changes."""
    table = {k: v for k, v in CALIBRATION.chassis.items() if k not in ("accommodation", "level_road", "rough_road")}
    return chassis_control.make_design(dataclasses.replace(CALIBRATION, chassis=dict(table, **chassis)))


def test_the_accommodation_weights_act_only_while_a_leak_is_isolated():
    """[chassis.accommodation]: with every damper healthy the law of the fault-free weights,
    command for command; with a leak isolated (alpha < 1) the law whose weights are the
    accommodation's, and not the fault-free one."""
    changed = {"roll_weight": 4.0 * CALIBRATION.chassis["roll_weight"], "tyre_force_weight": 0.0}
    road = road_from_spec("T2", 30.0, 3.67, 6.0, 0)
    leak = np.array([0.5, 1.0, 1.0, 1.0])
    designs = {"fault-free weights": _design_with(), "accommodating": _design_with(accommodation=changed),
               "accommodation's weights": _design_with(**changed)}
    runs = {(name, tuple(alpha)): np.array([out.command_n for _, out, _ in _bang_bang_run(design, road, 0.0, 300,
                                                                                           alpha)])
            for name, design in designs.items() for alpha in (np.ones(4), leak)}
    healthy, leaking = tuple(np.ones(4)), tuple(leak)
    assert np.array_equal(runs["accommodating", healthy], runs["fault-free weights", healthy])
    assert np.array_equal(runs["accommodating", leaking], runs["accommodation's weights", leaking])
    assert not np.allclose(runs["accommodating", leaking], runs["fault-free weights", leaking])


@pytest.mark.parametrize("table, message", [({"roll_weight": -1.0}, r"\[chassis.accommodation\] roll_weight must be"),
                                            ({"qp_sweeps": 3}, "qp_sweeps: only cost weights"),
                                            ({"roll_weight": "x"}, "must be a number"),
                                            (0.5, "must be a table")])
def test_a_bad_accommodation_table_is_one_clear_error(table, message):
    with pytest.raises(CalibrationError, match=message):
        _design_with(accommodation=table)
    for mode in ("level_road", "rough_road"):
        with pytest.raises(CalibrationError, match=message.replace("accommodation", mode)):
            _design_with(**{mode: table})


def test_the_level_road_weights_act_only_with_a_leak_isolated_on_a_road_without_roll():
    """[chassis.level_road]: on ISO C (share 0) with a leak isolated the accommodation's law,
    command for command; on T1 (share 1 after the start) it is another law; with every damper
    healthy the table changes nothing."""
    changed = {"roll_weight": 16.0 * CALIBRATION.chassis["roll_weight"]}
    leak = np.array([0.5, 1.0, 1.0, 1.0])
    designs = {"without": _design_with(), "with": _design_with(level_road=changed)}
    for name in ("iso8608:C", "T1"):
        road = road_from_spec(name, 30.0, 3.67, 6.0, 5)
        runs = {(key, tuple(alpha)): np.array([out.command_n for _, out, _ in _bang_bang_run(
            design, road, 0.0, int(4.0 / design.ts_s), alpha)])  # 4 s: the share is 1 from about 1.6 s
            for key, design in designs.items() for alpha in (np.ones(4), leak)}
        assert np.array_equal(runs["with", (1.0,) * 4], runs["without", (1.0,) * 4])
        same = np.array_equal(runs["with", tuple(leak)], runs["without", tuple(leak)])
        assert same == (name == "iso8608:C")


def test_the_rough_road_share_is_linear_in_the_mean_square_between_its_ends():
    gains = dataclasses.replace(DESIGN.gains, rough_road_roll_rate_low_radps=0.1, rough_road_roll_rate_high_radps=0.2)
    share = lambda rms_radps: chassis_control.rough_road_share(gains, rms_radps ** 2)
    assert share(0.0) == share(0.1) == 0.0
    assert share(0.2) == share(0.5) == 1.0
    assert share(np.sqrt(0.025)) == pytest.approx(0.5)  # mean square half way from 0.01 to 0.04
    off = dataclasses.replace(gains, rough_road_roll_rate_high_radps=0.0)
    assert chassis_control.rough_road_share(off, 1.0) == 0.0


def test_the_rough_road_weights_act_only_on_a_road_that_rolls_the_car_hard():
    """[chassis.rough_road]: on ISO C at 30 km/h (road roll rate about 0.05 rad/s, under the
    calibration's low end) the law without the table, command for command, with and without a
    leak isolated; on T2 (about 0.15 rad/s) the share reaches 1 and the law is another one, with
    and without a leak."""
    low, high = (CALIBRATION.chassis[f"rough_road_roll_rate_{end}_radps"] for end in ("low", "high"))
    assert 0 < low < high
    changed = {"roll_weight": 8.0 * CALIBRATION.chassis["roll_weight"]}
    leak = np.array([0.5, 1.0, 1.0, 1.0])
    designs = {"without": _design_with(), "with": _design_with(rough_road=changed)}
    for name in ("iso8608:C", "T2"):
        road = road_from_spec(name, 30.0, 3.67, 4.0, 5)
        runs = {(key, tuple(alpha)): [(out.command_n, out.rough_road_share) for _, out, _ in _bang_bang_run(
            design, road, 0.0, None, alpha, duration_s=4.0)]
            for key, design in designs.items() for alpha in (np.ones(4), leak)}
        for alpha in (np.ones(4), leak):
            commands = {key: np.array([c for c, _ in runs[key, tuple(alpha)]]) for key in designs}
            shares = np.array([q for _, q in runs["with", tuple(alpha)]])
            assert np.array_equal(commands["with"], commands["without"]) == (name == "iso8608:C")
            assert (shares.max() == 1.0) == (name == "T2")


@pytest.mark.parametrize("low, high", [(0.1, 0.1), (0.2, 0.1)])
def test_a_rough_road_schedule_without_width_is_one_clear_error(low, high):
    with pytest.raises(CalibrationError, match="rough_road_roll_rate_high_radps must be above"):
        _design_with(rough_road_roll_rate_low_radps=low, rough_road_roll_rate_high_radps=high)


def test_a_chassis_force_the_damper_cannot_make_gives_zero_current():
    zdef, rate = 0.0, 0.1  # extension: the MR force is positive
    per_amp = DAMPER.fc_npa * np.tanh(DAMPER.a1_spm * rate)
    assert chassis_current_a(DAMPER, 2.0 * per_amp, zdef, rate) == pytest.approx(2.0)
    assert chassis_current_a(DAMPER, -500.0, zdef, rate) == 0.0  # the wrong sign: 0 A, not negative
    assert chassis_current_a(DAMPER, 50 * per_amp, zdef, rate) == DAMPER.imax_a
    assert chassis_current_a(DAMPER, 300.0, 0.0, 0.0) == 0.0  # no motion: no MR force to be had


def test_a_corner_under_chassis_control_sets_the_whole_current():
    settings = load_isolation_settings()
    config = corner_ecu.make_corner_config("FR", CALIBRATION, CODEC, settings, "ftc")
    wire = config.wire
    sensors = np.zeros(16, dtype=np.int64)
    sensors[12 + 1] = round(0.1 / wire.zdefdot_lsb_mps)  # FR extending at 0.1 m/s
    per_amp = DAMPER.fc_npa * np.tanh(DAMPER.a1_spm * sensors[13] * wire.zdefdot_lsb_mps)
    force_raw = round(3.0 * per_amp / wire.force_lsb_n)
    command = corner_ecu.SupervisorCommand(corner_ecu.FTC_CHASSIS, 0, (0, force_raw, 0, 0))
    _, out = corner_ecu.corner_step(config, corner_ecu.initial_state(config), sensors, np.zeros(4, np.int64), command)
    assert out.mode == corner_ecu.MODE_CHASSIS
    assert out.setpoint_raw * wire.current_lsb_a == pytest.approx(3.0, abs=0.02)
    wrong_sign = corner_ecu.SupervisorCommand(corner_ecu.FTC_CHASSIS, 0, (0, -force_raw, 0, 0))
    _, out = corner_ecu.corner_step(config, corner_ecu.initial_state(config), sensors, np.zeros(4, np.int64),
                                    wrong_sign)
    assert out.setpoint_raw == 0


def test_sup_cmd_states_decode_by_their_dbc_names():
    for state, name in ((corner_ecu.FTC_CHASSIS, "CHASSIS_CONTROL"),
                        (corner_ecu.FTC_COMPENSATING_CONSTRAINED, "COMPENSATING_CONSTRAINED"),
                        (corner_ecu.FTC_COMPENSATING_EQ25, "COMPENSATING")):
        message = CODEC.database.get_message_by_name("SUP_CMD")
        data = message.encode({"CRC": 0, "Counter": 0, "FtcState": state, "IsolatedCorner": 1, "CompForceFL": 0,
                               "CompForceFR": 0, "CompForceRL": 0, "CompForceRR": 0})
        assert str(message.decode(data)["FtcState"]) == name


def test_the_supervisor_asks_only_for_forces_inside_the_semi_active_intervals():
    """Every chassis command, as the corner turns it into current, lies in 0..Imax (run on ISO C)."""
    sim = PlantSimulation(road_from_spec("iso8608:C", 60.0, 3.67, 3.0, 8), 3.0, fault=LeakFault("RR", 0.4, 1.0))
    result = InProcessBench(CALIBRATION, CODEC, load_isolation_settings(), "ftc", allocation="chassis").run(sim)
    currents = result.table[:, dynamics.OUT_CURRENT:dynamics.OUT_CURRENT + 4]
    assert currents.min() >= 0.0 and currents.max() <= DAMPER.imax_a
    assert (currents > 0.5).mean() > 0.05  # it does act
    assert result.isolated_corner == "RR"


@pytest.mark.parametrize("noise", [SensorNoise(), SensorNoise(acc_s=0.016, acc_us=0.08)], ids=["exact", "acc-noise"])
def test_chassis_law_reduces_roll_on_a_held_out_road_without_fault(noise):
    """ISO C 30 km/h, a seed in neither the training set nor the threshold runs; also with the
    training's accelerometer noise (one LSB). Bounds: the issue's goals (roll <= 0.90, heave <= 1.25)."""
    sim = PlantSimulation(road_from_spec("iso8608:C", 30.0, 3.67, 6.0, 21), 6.0, noise=noise, seed=3)
    codec, settings = CODEC, load_isolation_settings()
    chassis = metrics(sim, InProcessBench(CALIBRATION, codec, settings, "ftc", allocation="chassis").run(sim))
    passive = metrics(sim, InProcessBench(CALIBRATION, codec, settings, "passive").run(sim))
    assert chassis["roll_rms_rad"] < 0.9 * passive["roll_rms_rad"]  # measured 0.85 exact, 0.83 with noise
    assert chassis["heave_acc_rms_mps2"] < 1.25 * passive["heave_acc_rms_mps2"]  # measured 1.10 / 1.09
    assert chassis["isolated_corner"] is None


@pytest.mark.parametrize("key, value, message", [("roll_rate_weight", -1.0, "must be a number >= 0"),
                                                  ("qp_sweeps", 0, "qp_sweeps must be >= 1"),
                                                  ("horizon_steps", 2.5, "horizon_steps must be a whole number"),
                                                  ("qp_passes", 0, "qp_passes must be >= 1"),
                                                  ("body_rate_highpass_s", "abc", "must be a number"),
                                                  ("body_rate_anchor_s", -1.0, "must be a number >= 0"),
                                                  ("road_preview_s", -0.1, "road_preview_s must be a number >= 0")])
def test_bad_chassis_calibration_is_one_clear_error(key, value, message):
    bad = dataclasses.replace(CALIBRATION, chassis=dict(CALIBRATION.chassis, **{key: value}))
    with pytest.raises(CalibrationError, match=message):
        chassis_control.make_design(bad)
    missing = dataclasses.replace(CALIBRATION, chassis={k: v for k, v in CALIBRATION.chassis.items() if k != key})
    with pytest.raises(CalibrationError, match=f"lacks {key}"):
        chassis_control.make_design(missing)


@pytest.mark.parametrize("allocation", ["paper", "chassis"])
def test_a_known_current_lag_keeps_the_fdi_residuals_at_their_fault_free_level(allocation):
    """Plant with a 15 ms MR current lag, no leak: ECUs that model it (current_time_constant_s) keep
    the GLR scores held for the persistence (what the threshold bounds: hil.fdi_thresholds) below
    the detection threshold; taking the setpoints as the currents puts them far above it (measured:
    177 / 9 834 with the LPV, 155 / 90 829 with the chassis law, threshold 832)."""
    from ecu.fault_isolation import IsolationSettings
    from hil.fdi_thresholds import persistent_score
    from plant_sim.vehicle_parameters import VehicleParameters
    threshold = load_isolation_settings().detect_threshold
    never = IsolationSettings(float("inf"), float("inf"), 1 << 30)
    scores = {}
    for ecu_tau in (0.0, 0.015):
        calibration = dataclasses.replace(CALIBRATION, damper=dict(CALIBRATION.damper, current_time_constant_s=ecu_tau))
        sim = PlantSimulation(road_from_spec("iso8608:C", 30.0, 3.67, 6.0, 11), 6.0, VehicleParameters(damper_tau_s=0.015))
        scores[ecu_tau] = persistent_score(
            InProcessBench(calibration, CODEC, never, "ftc", allocation=allocation).run(sim).scores)
    assert scores[0.015] < 0.5 * threshold
    assert scores[0.0] > threshold


def test_held_currents_follow_the_lag_and_are_the_setpoints_without_one():
    from ecu.current_allocation import CurrentLag
    from ecu import current_fixed_point as cfp
    setpoints = np.array([0, 2000, 1000, 500], dtype=np.int64)
    start = np.full(4, 333 << cfp.Q_HELD, dtype=np.int64)
    for tau_s in (0.0, 0.015):
        damper = dataclasses.replace(DAMPER, lag=CurrentLag.from_time_constant(tau_s, 0.005))
        ints = cfp.make_current_integers(damper, 4e-5, 0.0016, 0.003, 2000, 10.0)
        held, raw = cfp.held_currents_q16(ints.params(), start, setpoints)
        expected = setpoints + (333 - setpoints) * damper.lag.decay  # counts
        np.testing.assert_allclose(held / 2.0 ** cfp.Q_HELD, expected, atol=1e-6)
        np.testing.assert_array_equal(raw, np.rint(expected))
        np.testing.assert_allclose(cfp.held_currents_a(ints, held), expected * 0.003, atol=1e-9)
        if tau_s == 0.0:
            np.testing.assert_array_equal(raw, setpoints)


KERNEL_SCRIPT = """
import sys
import numpy as np
from ecu import chassis_control
from ecu.calibration import load_calibration
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
design = chassis_control.make_design(load_calibration())
sim = PlantSimulation(road_from_spec("T2", 30.0, 3.67, 6.0, 0), 6.0)
rng = np.random.default_rng(0)
state, chassis = sim.initial_state(), chassis_control.initial_state(design)
alpha, lost = np.array([1.0, 0.75, 1.0, 1.0]), np.array([0.0, 350.0, 0.0, 0.0])
rows = []
for k in range(330):
    sample = sim.sample(state)
    current = rng.choice([0.0, 6.0], size=4)
    if k >= 300:  # on the bumps
        chassis, out = chassis_control.chassis_step(design, chassis, sample.sensors, current, alpha, lost,
                                                    8.3, current, (10.0, -3000, 3000))
        rows.append(np.concatenate([chassis.vector, out.command_n, out.x_estimate, np.float32(out.command_raw)]))
    state = sim.step(state, current)[0]
np.save(sys.argv[1], np.array(rows, dtype=np.float32))
"""


def test_the_float32_law_is_the_same_bits_compiled_and_interpreted(tmp_path):
    """The chassis law's float32 kernel (ecu.chassis_float32) run by numba and by the Python
    interpreter (NUMBA_DISABLE_JIT=1, numpy float32 scalars): every state, output and SUP_CMD
    count bit for bit, on T2's bumps with a leak isolated, the preview and the quantised command."""
    import os
    import subprocess
    import sys
    results = {}
    for mode in ("0", "1"):
        out = tmp_path / f"rows_{mode}.npy"
        subprocess.run([sys.executable, "-c", KERNEL_SCRIPT, str(out)], env=dict(os.environ, NUMBA_DISABLE_JIT=mode),
                       check=True)
        results[mode] = np.load(out)
    assert np.abs(results["0"]).max() > 100.0  # commands in newtons
    assert np.array_equal(results["0"].view(np.int32), results["1"].view(np.int32))


@pytest.mark.parametrize("spec, duration, fault", [("T1", 20.0, LeakFault("FL", 0.5, 0.0)),
                                                   ("T2", 6.0, LeakFault("FL", 0.2, 1.5))])
def test_the_float32_law_keeps_the_roll_of_its_float64_reference(spec, duration, fault):
    """The same kernel in double (ChassisDesign.float64_reference): closed-loop roll within 2 %
    (measured: T1 0.0895 against 0.0894 of passive, T2 the same to 4 digits, 0.5823)."""
    road = road_from_spec(spec, 30.0, 3.67, duration, 0)
    roll = {}
    for reference in (False, True):
        bench = InProcessBench(CALIBRATION, CODEC, load_isolation_settings(), "ftc", allocation="chassis")
        design = dataclasses.replace(bench.supervisor.chassis, float64_reference=reference)
        bench.supervisor = dataclasses.replace(bench.supervisor, chassis=design)
        sim = PlantSimulation(road, duration, fault=fault)
        roll[reference] = metrics(sim, bench.run(sim))["roll_rms_rad"]
        assert bench.supervisor.chassis.kernel_table[0].dtype == (np.float64 if reference else np.float32)
    assert roll[False] == pytest.approx(roll[True], rel=0.02)
