"""The plant's step API, shared by the bench process and by in-process studies.

One ``PlantSimulation`` holds the truth of a run (parameters, fault, road, sensor noise); the
state is explicit and passed in and out of ``step``. Timing (section "Timing" of the README):

* the ECU period is Ts (default 5 ms); ``step`` holds the given currents (zero-order hold,
  clipped to 0..Imax) over one period and integrates with ``substeps`` classic RK4 steps
  (default 10, i.e. 0.5 ms: the MR knee tanh(a1*zdot_def) is steep, see the accuracy test;
  more where the parameters make a mode too fast for that step, ``stable_substeps``);
* a sample at t_k = k*Ts is computed from x(t_k), the road at t_k and the currents held over the
  period that ends at t_k: the sensors are read before the ECUs' new setpoint takes effect;
* the fault switches on at the first internal step that starts at or after the onset time;
* with ``damper_tau_s`` > 0 each damper's current follows its setpoint as a first-order lag (MR
  coil and driver), continuous across periods; 0 (default) = the current is the setpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from plant_sim import dynamics
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import Road, RoadError
from plant_sim.vehicle_parameters import VehicleParameters

SENSOR_GROUPS = ("acc_s", "acc_us", "zdef", "zdefdot")


class SimulationError(ValueError):
    """A run that cannot be set up (bad duration, road too short, bad noise spec, a plant that
    cannot be integrated)."""


DEFAULT_SUBSTEPS = 10  # RK4 steps per ECU period: 0.5 ms at Ts = 5 ms
MAX_SUBSTEPS = 1000  # beyond this a parameter set is refused (a mode of about 10^6 1/s at Ts = 5 ms)


def stable_substeps(packed: np.ndarray, period_s: float, substeps: int | None = None) -> int:
    """RK4 steps per period that keep the plant's every mode bounded: ``substeps`` if given (an
    error if too few), else the least from ``DEFAULT_SUBSTEPS`` on. The modes are those at rest
    with the dampers at 0 A and at Imax (``dynamics.modes_at_rest``: the MR knee is steepest
    there). With Table I the fastest mode is 2 015 1/s at 6 A, |h lambda| = 1.0 at 0.5 ms; an
    unsprung mass of 20 kg makes it 7 244 1/s (15 steps), and a tyre of 1e15 N/m (3.5e6 1/s),
    or a sprung mass of 1e-9 kg, made the run's numbers overflow: the compiled in-process loop
    segfaulted on them. A plant with a mode that grows at rest (a spring weaker than the MR
    term's negative stiffness b2) is refused too."""
    modes = dynamics.modes_at_rest(packed)
    growth_per_s = dynamics.growing_mode(modes)
    if growth_per_s is not None:
        raise SimulationError(f"the plant is unstable at rest (a mode grows at {growth_per_s:.3g} 1/s: a "
                              "spring does not hold the body against the dampers' b2); check the plant parameters")
    fastest_per_s = float(np.abs(modes).max())
    if substeps is not None:
        if not dynamics.rk4_stable(modes, period_s / substeps):
            raise SimulationError(f"{substeps} RK4 steps per period cannot integrate this plant (a mode of "
                                  f"{fastest_per_s:.3g} 1/s, |h lambda| = {period_s / substeps * fastest_per_s:.3g})")
        return substeps
    n = DEFAULT_SUBSTEPS
    while not dynamics.rk4_stable(modes, period_s / n):
        n = max(n + 1, math.ceil(n * 1.1))
        if n > MAX_SUBSTEPS:
            raise SimulationError(f"the plant has a mode too fast to integrate ({fastest_per_s:.3g} 1/s would need "
                                  f"more than {MAX_SUBSTEPS} RK4 steps per period); check the plant parameters")
    return n


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviation of white Gaussian noise per sensor group (m/s^2, m, m/s)."""

    acc_s: float = 0.0
    acc_us: float = 0.0
    zdef: float = 0.0
    zdefdot: float = 0.0

    def __post_init__(self) -> None:
        for name in SENSOR_GROUPS:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise SimulationError(f"sensor noise {name} must be >= 0, got {value}")

    def per_sensor(self) -> np.ndarray:
        """Standard deviation for each of the 16 sensors, in sensor order."""
        return np.repeat([self.acc_s, self.acc_us, self.zdef, self.zdefdot], 4)

    @property
    def enabled(self) -> bool:
        return bool(self.per_sensor().any())


@dataclass(frozen=True)
class PlantState:
    """Explicit plant state between two ECU periods."""

    x: np.ndarray  # the 14 states of eq. (11)
    period: int  # k: the state is x(k*Ts)
    # each damper's actual current at this time: the setpoint held over the last period, or with an
    # MR time constant (damper_tau_s > 0) where its first-order lag towards it has got to
    currents_a: np.ndarray = field(default_factory=lambda: np.zeros(4))


@dataclass(frozen=True)
class PlantSample:
    """What the plant shows at t_k: sensor values (noisy if configured) and noise-free truth."""

    t_s: float
    sensors: np.ndarray  # 16 values, order of dynamics.sensor_names()
    truth: np.ndarray  # N_OUTPUTS values, order of dynamics.output_names()


class PlantSimulation:
    """Plant truth of one run and the step function that advances it by one ECU period."""

    def __init__(self, road: Road, duration_s: float, params: VehicleParameters | None = None,
                 fault: LeakFault | None = None, ecu_period_s: float = 0.005, substeps: int | None = None,
                 noise: SensorNoise | None = None, seed: int = 0):
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise SimulationError(f"duration must be > 0 s, got {duration_s}")
        if not (ecu_period_s > 0.0 and (substeps is None or substeps >= 1)):
            raise SimulationError("ECU period must be > 0 and substeps >= 1")
        if duration_s > road.end_time_s + 1e-9:
            raise RoadError(f"road {road.name} ends at {road.end_time_s} s, before the run's "
                            f"{duration_s} s")
        self.road = road
        self.params = params or VehicleParameters()
        self.fault = fault or LeakFault()
        self.noise = noise or SensorNoise()
        self.ecu_period_s = ecu_period_s
        self._packed = dynamics.pack_parameters(self.params)
        self.substeps = substeps = stable_substeps(self._packed, ecu_period_s, substeps)
        self.internal_step_s = ecu_period_s / substeps
        self.n_periods = int(round(duration_s / ecu_period_s))
        if self.n_periods < 1:
            raise SimulationError(f"duration {duration_s} s is shorter than one ECU period")
        n_internal = self.n_periods * substeps
        t_half = np.arange(2 * n_internal + 1) * (0.5 * self.internal_step_s)
        self._road_half_m = np.ascontiguousarray(road.heights_m(t_half))
        self._alpha_after = self.fault.alpha_per_corner()
        self._onset_step = int(math.ceil(self.fault.onset_s / self.internal_step_s - 1e-9))
        rng = np.random.default_rng(seed)
        sigma = self.noise.per_sensor()
        self._noise = (rng.standard_normal((self.n_periods + 1, dynamics.N_SENSORS)) * sigma
                       if self.noise.enabled else None)
        # the run's truth for sample_into and advance_into (also compiled loops): packed parameters,
        # the road at every half internal step, alpha after the onset, the onset's internal step,
        # substeps, the internal step (s), the sensor noise per sample (none: 0 rows)
        self.kernel_args = (self._packed, self._road_half_m, self._alpha_after, self._onset_step, substeps,
                            self.internal_step_s, self._noise if self._noise is not None
                            else np.zeros((0, dynamics.N_SENSORS)))

    @property
    def duration_s(self) -> float:
        return self.n_periods * self.ecu_period_s

    def road_at_period(self, period: int) -> np.ndarray:
        return self._road_half_m[2 * period * self.substeps]

    def initial_state(self) -> PlantState:
        return PlantState(x=np.zeros(dynamics.N_STATES), period=0, currents_a=np.zeros(4))

    def clip_currents(self, currents_a) -> np.ndarray:
        currents = np.asarray(currents_a, dtype=float).reshape(4)
        currents = np.where(np.isfinite(currents), currents, 0.0)
        return np.clip(currents, 0.0, self.params.imax_a)

    def sample(self, state: PlantState) -> PlantSample:
        """Sensors and truth at the state's time (see module docstring for timing)."""
        truth = np.empty(dynamics.N_OUTPUTS)
        sensors = np.empty(dynamics.N_SENSORS)
        sample_into(state.x, state.currents_a, state.period, self.kernel_args, truth, sensors)
        return PlantSample(t_s=state.period * self.ecu_period_s, sensors=sensors, truth=truth)

    def step(self, state: PlantState, currents_a) -> tuple[PlantState, PlantSample]:
        """Hold ``currents_a`` (A, FL..RR, clipped to 0..Imax) for one ECU period; sample at its end."""
        if state.period >= self.n_periods:
            raise SimulationError(f"the run ends at period {self.n_periods}")
        currents = self.clip_currents(currents_a)
        x = state.x.copy()
        damper_currents = np.array(state.currents_a, dtype=float)
        advance_into(x, damper_currents, currents, state.period, self.kernel_args)
        new_state = PlantState(x=x, period=state.period + 1, currents_a=damper_currents)
        return new_state, self.sample(new_state)


@numba.njit(cache=True)
def sample_into(x, damper_currents_a, period, plant, truth, sensors):
    """The sample at t_k = ``period`` * Ts into ``truth`` and ``sensors`` (``PlantSimulation.sample``);
    ``plant``: ``PlantSimulation.kernel_args``."""
    packed, road_half_m, alpha_after, onset_step, substeps, _, noise = plant
    alpha = alpha_after if period * substeps >= onset_step else np.ones(4)
    dynamics.evaluate_outputs(x, damper_currents_a, alpha, road_half_m[2 * period * substeps], packed, truth)
    sensors[:] = truth[dynamics.OUT_SENSORS:dynamics.OUT_SENSORS + dynamics.N_SENSORS]
    if noise.shape[0] > 0:
        sensors += noise[period]


@numba.njit(cache=True)
def advance_into(x, damper_currents_a, currents_a, period, plant):
    """Hold ``currents_a`` (already within 0..Imax) over period ``period``: x and the dampers'
    currents in place (``PlantSimulation.step``)."""
    packed, road_half_m, alpha_after, onset_step, substeps, internal_step_s, _ = plant
    dynamics.rk4_advance(x, currents_a, alpha_after, onset_step, road_half_m, period * substeps, substeps,
                         internal_step_s, packed, damper_currents_a)


def run_open_loop(sim: PlantSimulation, current_a: float) -> tuple[np.ndarray, np.ndarray]:
    """Run the whole scenario with one constant current on all dampers.

    Returns (truth, sensors): shapes (n_periods + 1, N_OUTPUTS) and (n_periods + 1, N_SENSORS),
    row k at t = k*Ts; sensors carry the configured noise.
    """
    truth = np.empty((sim.n_periods + 1, dynamics.N_OUTPUTS))
    sensors = np.empty((sim.n_periods + 1, dynamics.N_SENSORS))
    currents = sim.clip_currents([current_a] * 4)
    state = PlantState(x=np.zeros(dynamics.N_STATES), period=0, currents_a=currents)
    sample = sim.sample(state)
    truth[0], sensors[0] = sample.truth, sample.sensors
    for k in range(sim.n_periods):
        state, sample = sim.step(state, currents)
        truth[k + 1], sensors[k + 1] = sample.truth, sample.sensors
    return truth, sensors
