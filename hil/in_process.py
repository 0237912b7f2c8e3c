"""In-process closed loop: the plant's step API and the ECU step functions in one process.

The same algorithm code the ECU processes run; no bus. Sensors of sample k feed the corner
controllers, whose currents are held over period k (the plant's timing, plant_sim.simulation).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from dbc.codec import sensor_quantiser
from ecu import lpv_controller, lpv_fixed_point
from ecu.calibration import CORNERS
from plant_sim import dynamics
from plant_sim.simulation import PlantSimulation

# sensor vector layout of the plant (acc_s x4, acc_us x4, z_def x4, zdot_def x4)
ZDEF = slice(dynamics.OUT_ZDEF - dynamics.OUT_SENSORS, dynamics.OUT_ZDEF - dynamics.OUT_SENSORS + 4)
ZDEFDOT = slice(dynamics.OUT_ZDEFDOT - dynamics.OUT_SENSORS, dynamics.OUT_ZDEFDOT - dynamics.OUT_SENSORS + 4)


def run_closed_loop(sim: PlantSimulation, currents_of: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Truth table (n_periods + 1, N_OUTPUTS) with ``currents_of(sensors)`` applied each period."""
    state = sim.initial_state()
    sample = sim.sample(state)
    table = np.empty((sim.n_periods + 1, dynamics.N_OUTPUTS))
    table[0] = sample.truth
    for k in range(sim.n_periods):
        state, sample = sim.step(state, currents_of(sample.sensors))
        table[k + 1] = sample.truth
    return table


def lpv_corners(controllers: dict) -> Callable[[np.ndarray], np.ndarray]:
    """Four LPV corner controllers (FL, FR, RL, RR) as a sensors -> currents function."""
    order = CORNERS
    states = {c: lpv_controller.initial_state(controllers[c]) for c in order}
    currents = np.zeros(4)

    def step(sensors: np.ndarray) -> np.ndarray:
        zdef, zdefdot = sensors[ZDEF], sensors[ZDEFDOT]
        for i, corner in enumerate(order):
            states[corner], currents[i] = lpv_controller.step(controllers[corner], states[corner],
                                                              zdef[i], zdefdot[i])
        return currents

    return step


def rms(table: np.ndarray, first: int, count: int = 1) -> float:
    return float(np.sqrt(np.mean(table[:, first:first + count] ** 2)))


def lpv_fixed_point_corners(fixed: dict, codec) -> Callable[[np.ndarray], np.ndarray]:
    """The integer corner controllers as a sensors -> currents function.

    Sensor values are quantised to the raw CAN integers as the codec would (DBC factor,
    round half to even, saturated to the signal's range); the raw current is scaled back.
    """
    order = CORNERS
    quantise = sensor_quantiser(codec)
    current_factor, _ = codec.signal_scale("ECU_FL_OUT", "CurrentSetpoint")
    states = {c: lpv_fixed_point.initial_state(fixed[c]) for c in order}
    currents = np.zeros(4)

    def step(sensors: np.ndarray) -> np.ndarray:
        raw = quantise.counts(sensors)
        zdef_raw, rate_raw = raw[ZDEF], raw[ZDEFDOT]
        for i, corner in enumerate(order):
            states[corner], setpoint = lpv_fixed_point.step(fixed[corner], states[corner],
                                                            zdef_raw[i], rate_raw[i])
            currents[i] = setpoint * current_factor
        return currents

    return step
