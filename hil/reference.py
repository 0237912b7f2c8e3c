"""The passive reference of a run, and the run's figures normalised to it.

A suspension engineer's first question of any run is "better or worse than no control?": the
same scenario (road, duration, fault, plant parameters, sensor noise) runs in process with 0 A on
every damper (well under a second), and each RMS of the run is divided by the passive one, as in
the paper's normalised figures and ``hil paper``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbc.codec import CanCodec
from ecu.calibration import load_calibration
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench, ScenarioResult, metrics
from plant_sim import dynamics
from plant_sim.simulation import PlantSimulation

# metric -> (normalised key, what a reader calls it)
NORMALISED = {"roll_rms_rad": ("roll_rms_normalised", "roll"),
              "pitch_rms_rad": ("pitch_rms_normalised", "pitch"),
              "heave_acc_rms_mps2": ("heave_acc_rms_normalised", "heave acceleration"),
              "tyre_force_rms_n": ("tyre_force_rms_normalised", "tyre force")}


@dataclass(frozen=True)
class PassiveReference:
    metrics: dict  # the in-process metrics (``hil.scenario.metrics``)
    t_s: np.ndarray  # sample times
    roll_rad: np.ndarray  # roll at each sample (the overlay of roll.png)


def passive_reference(sim: PlantSimulation, calibration, codec, settings, bench=None) -> PassiveReference:
    """The same scenario in process with the passive dampers (0 A): its metrics and roll trace
    (``bench``: a passive ``InProcessBench`` of these data, to run on instead of a new one)."""
    bench = bench or InProcessBench(calibration, codec, settings, "passive")
    result = bench.run(sim)
    t = np.arange(result.table.shape[0]) * sim.ecu_period_s
    return PassiveReference(metrics(sim, result), t, result.table[:, dynamics.OUT_ROLL].copy())


# the truth signal each figure is read from on the bus (its DBC resolution bounds what a ratio means)
TRUTH_SIGNALS = {"roll_rms_rad": ("TRUTH_BODY", "Roll"), "pitch_rms_rad": ("TRUTH_BODY", "Pitch"),
                 "heave_acc_rms_mps2": ("TRUTH_BODY", "HeaveAcc")}
MEANINGFUL_LSB = 10  # a reference RMS below this many bus resolutions gives no ratio


def meaningful_floors(codec) -> dict:
    """Per metric, the smallest reference RMS a ratio is computed against: ``MEANINGFUL_LSB`` times
    the DBC resolution of the truth signal it is read from on the bus (a run whose road has not
    reached the car yet would otherwise read "roll 0.00x passive")."""
    return {key: MEANINGFUL_LSB * codec.signal_scale(*signal)[0] for key, signal in TRUTH_SIGNALS.items()}


def normalised(run: dict, reference: dict, floors: dict | None = None) -> dict:
    """Each RMS of ``run`` over the reference's (None where either is missing, or the reference is
    0 or below its floor, ``meaningful_floors``)."""
    out = {}
    for key, (name, _) in NORMALISED.items():
        value, ref = run.get(key), reference.get(key)
        floor = (floors or {}).get(key, 0.0)
        out[name] = value / ref if value is not None and ref and ref > floor else None
    return out


def verdict(ratios: dict) -> str:
    """One line: roll against passive first (the paper's figure of merit), then its price."""
    roll = ratios.get("roll_rms_normalised")
    if roll is None:
        return ("no roll figure: nothing to compare with passive (no truth, or the passive run barely rolls: "
                "the road has not reached the car?)")
    judgement = "better than passive" if roll < 0.98 else "worse than passive" if roll > 1.02 else "as passive"
    prices = [f"{label} {ratios[name]:.2f}x" for key, (name, label) in NORMALISED.items()
              if key != "roll_rms_rad" and ratios.get(name) is not None]
    return f"roll {roll:.2f}x passive: {judgement}" + (f" ({', '.join(prices)})" if prices else "")


def in_process_run(sim: PlantSimulation, controller: str, allocation: str, progress=None,
                   benches: dict | None = None) -> tuple[ScenarioResult, dict]:
    """One scenario in process with the stored ECU data, and its metrics.json as ``hil run
    --in-process`` writes it (``hil sweep`` rows too): the run's metrics, each RMS over the passive
    run's (``normalised``), the verdict and the scenario's names. ``benches``, (controller,
    allocation) -> ``InProcessBench``, keeps the benches built for one scenario for the next (a
    bench is its nodes' configuration only: 0.4 s of a 4 s scenario's 0.95 s went to building
    two, the fixed-point designs' state bounds mostly)."""
    benches = {} if benches is None else benches
    calibration, codec, settings = load_calibration(), CanCodec(), load_isolation_settings()
    for key in ((controller, allocation), ("passive", "paper")):
        if key not in benches:
            benches[key] = InProcessBench(calibration, codec, settings, key[0], allocation=key[1])
    result = benches[controller, allocation].run(sim, progress)
    data = metrics(sim, result)
    reference = passive_reference(sim, calibration, codec, settings, benches["passive", "paper"])
    data.update(normalised(data, reference.metrics, meaningful_floors(codec)))
    data.update(verdict=verdict(data), controller=controller, allocation=allocation, road=sim.road.name,
                fault_corner=sim.fault.corner, alpha=sim.fault.alpha, fault_time_s=sim.fault.onset_s,
                mode="in-process")
    return result, data
