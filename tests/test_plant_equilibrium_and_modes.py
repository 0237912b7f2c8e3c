"""Static equilibrium and linearised modes against an independent linear model."""

import numpy as np
import pytest

from plant_sim import dynamics
from plant_sim.simulation import PlantSimulation, PlantState, run_open_loop
from plant_sim.vehicle_parameters import VehicleParameters

# Independent 7-DOF model in generalised coordinates q = [z_sc, theta, phi, z_us1..4], written from
# the paper's eq. (1)-(5) directly (not from plant_sim.dynamics).
TABLE_I = dict(ms=2032.0, ixx=844.0, iyy=4434.0, ks=(43500.0, 43500.0, 39300.0, 39300.0),
               kt=230000.0, lf=1.56, lr=2.11, tf=0.85, tr=0.85, mus=(81.5, 81.5, 140.0, 140.0),
               b1=2830.0, b2=-7897.0, fc=600.9, a1=37.8, a2=22.1)


def linear_model(current_a):
    p = TABLE_I
    # eq. (5): z_s,i = z_sc + lever_i . [theta, phi]
    geometry = np.array([[1.0, -p["tf"], p["lf"]],
                         [1.0, p["tf"], p["lf"]],
                         [1.0, -p["tr"], -p["lr"]],
                         [1.0, p["tr"], -p["lr"]]])
    deflection = np.hstack([geometry, -np.eye(4)])  # z_def = D q
    # Linearised eq. (4) at zero deflection: tanh(u) ~ u.
    k_susp = np.array(p["ks"]) + p["b2"] + current_a * p["fc"] * p["a2"]
    c_susp = np.full(4, p["b1"] + current_a * p["fc"] * p["a1"])
    stiffness = deflection.T @ np.diag(k_susp) @ deflection
    stiffness[3:, 3:] += np.eye(4) * p["kt"]
    damping = deflection.T @ np.diag(c_susp) @ deflection
    mass = np.diag([p["ms"], p["ixx"], p["iyy"], *p["mus"]])
    return mass, damping, stiffness


def plant_jacobian(current_a):
    packed = dynamics.pack_parameters(VehicleParameters())
    cur, alpha, zr = np.full(4, current_a), np.ones(4), np.zeros(4)
    eps = 1e-7
    jac = np.empty((14, 14))
    for j in range(14):
        e = np.zeros(14)
        e[j] = eps
        jac[:, j] = (dynamics.continuous_derivative(e, cur, alpha, zr, packed)
                     - dynamics.continuous_derivative(-e, cur, alpha, zr, packed)) / (2 * eps)
    return jac


def test_table_i_is_the_plant_default():
    p = VehicleParameters()
    assert (p.ms_kg, p.ixx_kgm2, p.iyy_kgm2, p.kt_npm) == (2032.0, 844.0, 4434.0, 230000.0)
    assert (p.ks_front_npm, p.ks_rear_npm, p.mus_front_kg, p.mus_rear_kg) == (43500.0, 39300.0, 81.5, 140.0)
    assert (p.b1_nspm, p.b2_npm, p.fc_npa, p.a1_spm, p.a2_pm) == (2830.0, -7897.0, 600.9, 37.8, 22.1)
    assert (p.lf_m, p.lr_m, p.tf_m, p.tr_m) == (1.56, 2.11, 0.85, 0.85)


@pytest.mark.parametrize("current_a", [0.0, 2.0, 6.0])
def test_zero_road_keeps_static_equilibrium(flat_road, current_a):
    sim = PlantSimulation(flat_road, 2.0)
    truth, _ = run_open_loop(sim, current_a)
    motion = np.delete(truth, np.s_[dynamics.OUT_CURRENT:dynamics.OUT_CURRENT + 4], axis=1)
    assert np.all(motion == 0.0)
    assert np.all(truth[:, dynamics.OUT_CURRENT:dynamics.OUT_CURRENT + 4] == current_a)


def test_perturbed_body_returns_to_equilibrium(flat_road):
    sim = PlantSimulation(flat_road, 8.0)
    x0 = np.zeros(14)
    x0[0], x0[5], x0[6] = 0.03, 0.01, -0.01
    state = PlantState(x=x0, period=0)
    for _ in range(sim.n_periods):
        state, _ = sim.step(state, np.zeros(4))
    assert np.max(np.abs(state.x)) < 1e-4 * 0.03


@pytest.mark.parametrize("current_a", [0.0, 1.0, 3.0])
def test_linearised_modes_match_independent_model(current_a):
    mass, damping, stiffness = linear_model(current_a)
    minv = np.linalg.inv(mass)
    a_indep = np.block([[np.zeros((7, 7)), np.eye(7)], [-minv @ stiffness, -minv @ damping]])
    # plant state order: [z_sc, z_us1..4, theta, phi] (+ rates); independent order [z_sc, theta, phi, z_us1..4]
    order = [0, 5, 6, 1, 2, 3, 4]
    perm = order + [i + 7 for i in order]
    a_plant = plant_jacobian(current_a)[np.ix_(perm, perm)]
    np.testing.assert_allclose(a_plant, a_indep, rtol=1e-6, atol=1e-6 * np.abs(a_indep).max())
    eig_plant = np.sort_complex(np.linalg.eigvals(a_plant))
    eig_indep = np.sort_complex(np.linalg.eigvals(a_indep))
    np.testing.assert_allclose(eig_plant, eig_indep, rtol=1e-6)


def test_undamped_modes_in_the_expected_bands():
    mass, _, stiffness = linear_model(0.0)
    freqs_hz = np.sort(np.sqrt(np.linalg.eigvals(np.linalg.solve(mass, stiffness)).real) / (2 * np.pi))
    body, wheel = freqs_hz[:3], freqs_hz[3:]
    assert np.all((body > 0.9) & (body < 1.8)), body
    assert np.all((wheel > 6.0) & (wheel < 9.5)), wheel
