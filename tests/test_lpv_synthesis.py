"""The stored LPV/H-infinity corner controllers, checked independently of the solver."""

import dataclasses
import json

import numpy as np
import pytest

from ecu import lpv_controller
from ecu.calibration import CORNERS, load_calibration
from ecu.lpv_design_model import vertex_plants
from ecu.synthesis import (CONTROLLERS_PATH, VertexController, _scaled, bounded_real_lmi, closed_loop,
                           hinf_norm_discrete, lyapunov_from_lmi)

CALIBRATION = load_calibration()
STORED = json.loads(CONTROLLERS_PATH.read_text())


def stored_vertices(corner):
    record = STORED["corners"][corner]
    controllers = [VertexController(*(np.array(k[m]) for m in "ABCD")) for k in record["controllers"]]
    return record, controllers, vertex_plants(CALIBRATION, CALIBRATION.quarter_car(corner))


@pytest.mark.parametrize("corner", CORNERS)
def test_every_vertex_closed_loop_is_stable_inside_the_pole_disk(corner):
    _, controllers, plants = stored_vertices(corner)
    center = CALIBRATION.lpv_design["pole_disk_center"]
    radius = CALIBRATION.lpv_design["pole_disk_radius"]
    for plant, k in zip(plants, controllers):
        poles = np.linalg.eigvals(closed_loop(plant, k)[0])
        assert np.max(np.abs(poles)) < 1.0
        assert np.max(np.abs(poles - center)) < radius


@pytest.mark.parametrize("corner", CORNERS)
def test_every_vertex_hinf_norm_is_within_its_gamma(corner):
    record, controllers, plants = stored_vertices(corner)
    for plant, k, gamma in zip(plants, controllers, record["gamma"]):
        norm, _ = hinf_norm_discrete(*closed_loop(plant, k), plant.ts_s)
        assert norm <= gamma * (1 + 1e-3)


@pytest.mark.parametrize("corner", CORNERS)
def test_the_lmis_hold_for_the_returned_matrices(corner):
    record, controllers, plants = stored_vertices(corner)
    X, Y = np.array(record["X"]), np.array(record["Y"])
    scaling = np.array(record["lmi_scaling"])
    P = lyapunov_from_lmi(X, Y, controllers[0].A.shape[0])
    assert np.linalg.eigvalsh(P).min() > 0
    for plant, k, gamma in zip(plants, controllers, record["gamma"]):
        lmi = bounded_real_lmi(P, *closed_loop(_scaled(plant, scaling), k), gamma * (1 + 1e-3))
        assert np.linalg.eigvalsh(0.5 * (lmi + lmi.T)).min() > 0


def test_controller_file_matches_the_calibration_and_is_refused_otherwise(tmp_path):
    controllers = lpv_controller.load_controllers(CALIBRATION)
    assert set(controllers) == set(CORNERS)
    other = dataclasses.replace(CALIBRATION, vehicle=dict(CALIBRATION.vehicle, ms_kg=2100.0))
    with pytest.raises(lpv_controller.ControllerFileError, match="another calibration"):
        lpv_controller.load_controllers(other)
    with pytest.raises(lpv_controller.ControllerFileError, match="run python -m ecu.synthesis"):
        lpv_controller.load_controllers(CALIBRATION, tmp_path / "missing.json")


def test_lpv_step_keeps_the_nominal_current_in_its_band():
    controller = lpv_controller.load_controllers(CALIBRATION)["FL"]
    state = lpv_controller.initial_state(controller)
    rng = np.random.default_rng(1)
    i0 = controller.mean_current_a
    currents = []
    for k in range(2000):
        zdef = 0.03 * np.sin(2 * np.pi * 1.3 * k * 0.005) + 0.002 * rng.standard_normal()
        zdefdot = 0.03 * 2 * np.pi * 1.3 * np.cos(2 * np.pi * 1.3 * k * 0.005)
        state, current = lpv_controller.step(controller, state, zdef, zdefdot)
        currents.append(current)
    currents = np.array(currents)
    assert np.all((currents > 0.0) & (currents < 2 * i0))
    assert currents.std() > 0.01  # the controller acts
    assert np.all(np.isfinite(state.x))


def test_the_stored_file_equals_a_fresh_synthesis(tmp_path):
    """Step 1 (the optimal bounds) is reproduced exactly. Step 2 fixes the bounds at the first
    margin of 5 / 10 / 20 % at which the solver certifies the conditioning problem, else keeps
    step 1's solution, and there the solver's version decides (measured on the same calibration:
    the stored file keeps step 1 at FL and FR and has 5 % at RL and RR; cvxpy 1.9.3 + Clarabel
    0.11.1 certified 5 % at FL; cvxpy 1.8.1 + Clarabel 0.11.1 and cvxpy 1.9.3 + Clarabel 0.10.0 kept
    step 1 at RL and RR): a corner whose margin agrees must give the stored controllers."""
    pytest.importorskip("cvxpy")
    from ecu.synthesis import GAMMA_MARGIN, main
    out = tmp_path / "fresh.json"
    assert main(["--out", str(out)]) == 0
    fresh = json.loads(out.read_text())
    ladder = [1.0] + [1.0 + GAMMA_MARGIN * m for m in (1, 2, 4)]
    agreeing = 0
    for corner in CORNERS:
        a, b = STORED["corners"][corner], fresh["corners"][corner]
        assert a["fingerprint"] == b["fingerprint"]
        np.testing.assert_allclose(a["gamma_opt"], b["gamma_opt"], rtol=1e-3)
        margins = [np.array(c["gamma"]) / np.array(c["gamma_opt"]) for c in (a, b)]
        for m in margins:
            assert any(np.allclose(m, step, rtol=1e-6) for step in ladder)
        if not np.allclose(margins[0], margins[1], rtol=1e-6):
            continue
        agreeing += 1
        for ka, kb in zip(a["controllers"], b["controllers"]):  # compare I/O behaviour, not coordinates
            for f_hz in (0.3, 1.3, 5.0, 20.0, 80.0):
                z = np.exp(2j * np.pi * f_hz * CALIBRATION.ts_s)
                ga, gb = (np.array(k["C"]) @ np.linalg.solve(z * np.eye(len(k["A"])) - np.array(k["A"]),
                                                             np.array(k["B"])) + np.array(k["D"])
                          for k in (ka, kb))
                np.testing.assert_allclose(ga, gb, rtol=1e-2, atol=1e-3 * np.abs(ga).max())
    assert agreeing >= 2  # the solvers measured disagreed at two corners at most
