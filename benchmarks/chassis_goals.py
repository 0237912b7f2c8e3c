"""The chassis law against the goals of its issue, in process (the bus run is frame-identical, a test).

    python benchmarks/chassis_goals.py [--allocation chassis] [--json FILE]

Every figure is RMS / the passive suspension (0 A) on the same road with the same fault (also
the plant changes: the passive reference runs with the same --plant-param set):
* the test set: T1 (FL alpha 0.5 from 0 s), T2 (FL alpha 0.2 from 1.5 s), T2 fault-free;
* ISO 8608 C at 30 and 60 km/h (seed 7: neither in the training set nor in the threshold runs),
  fault-free and with an FL leak;
* each with white accelerometer noise of one LSB (0.016 / 0.08 m/s^2, the tuning's training noise),
  with the MR current lag (plant damper_tau_s = 0.015, the ECU calibration's
  current_time_constant_s = 0.015), the test set also with ECUs unaware of the lag, and with the
  calibration off the truth (plant ms_kg = 2235, kt_npm = 210000; the ECUs keep Table I);
* the test set and T2 with the leak at each corner with the body's roll or pitch inertia 10 % above
  the calibration (plant ixx_kgm2 = 928.4, iyy_kgm2 = 4877.4: beyond the issue's goals, the FDI's
  known weakness);
* T1 and T2 with the leak at each corner;
and the isolation (corner, delay after onset, false alarms) and the F_hat error.
Prints a table; asserts nothing.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbc.codec import CanCodec  # noqa: E402
from ecu.calibration import load_calibration  # noqa: E402
from ecu.fdi_calibration import load_isolation_settings  # noqa: E402
from hil.scenario import InProcessBench, metrics  # noqa: E402
from plant_sim.leak_fault import LeakFault  # noqa: E402
from plant_sim.roads import road_from_spec  # noqa: E402
from plant_sim.simulation import PlantSimulation, SensorNoise  # noqa: E402
from plant_sim.vehicle_parameters import VehicleParameters  # noqa: E402
from benchmark_args import parser_for  # noqa: E402

# plant overrides, the ECU calibration's [damper] overrides, the sensors' noise
ISO_SEED = 7
ACC_NOISE = SensorNoise(acc_s=0.016, acc_us=0.08)  # one LSB of the DBC's resolution (the tuning's training noise)
PLANTS = {"nominal": ({}, {}, SensorNoise()),
          "acc. noise 1 LSB": ({}, {}, ACC_NOISE),
          "tau 15 ms": ({"damper_tau_s": 0.015}, {"current_time_constant_s": 0.015}, SensorNoise()),
          "tau 15 ms, ECUs unaware": ({"damper_tau_s": 0.015}, {}, SensorNoise()),
          "ms 2235, kt 210k": ({"ms_kg": 2235.0, "kt_npm": 210000.0}, {}, SensorNoise()),
          "Ixx +10 %": ({"ixx_kgm2": 928.4}, {}, SensorNoise()),
          "Iyy +10 %": ({"iyy_kgm2": 4877.4}, {}, SensorNoise())}
INERTIA_PLANTS = ("Ixx +10 %", "Iyy +10 %")  # the test set and the T2 leak at each corner only


def scenarios():
    rows = [("T1 FL0.5", "T1", 30.0, 20.0, LeakFault("FL", 0.5, 0.0)),
            ("T2 FL0.2@1.5", "T2", 30.0, 6.0, LeakFault("FL", 0.2, 1.5)),
            ("T2 fault-free", "T2", 30.0, 6.0, LeakFault())]
    for kmh in (30.0, 60.0):
        rows.append((f"ISO C {kmh:g} km/h fault-free", "iso8608:C", kmh, 8.0, LeakFault()))
        rows.append((f"ISO C {kmh:g} km/h FL0.3@2", "iso8608:C", kmh, 8.0, LeakFault("FL", 0.3, 2.0)))
    return rows


def corner_scenarios():
    return ([(f"T1 {c}0.5", "T1", 30.0, 20.0, LeakFault(c, 0.5, 0.0)) for c in ("FR", "RL", "RR")]
            + [(f"T2 {c}0.2@1.5", "T2", 30.0, 6.0, LeakFault(c, 0.2, 1.5)) for c in ("FR", "RL", "RR")])


def run(bench, passive, spec, kmh, duration, fault, plant, noise):
    road = road_from_spec(spec, kmh, 3.67, duration, ISO_SEED)
    params = VehicleParameters().with_overrides(plant)
    law = metrics(sim := PlantSimulation(road, duration, params, fault, noise=noise), bench.run(sim))
    ref = metrics(sim := PlantSimulation(road, duration, params, fault), passive.run(sim))
    delay = None
    if law["isolated_corner"] is not None and fault.corner is not None:
        delay = law["isolation_time_s"] - fault.onset_s
    return {"roll": law["roll_rms_rad"] / ref["roll_rms_rad"],
            "heave": law["heave_acc_rms_mps2"] / ref["heave_acc_rms_mps2"],
            "tyre": law["tyre_force_rms_n"] / ref["tyre_force_rms_n"],
            "isolated": law["isolated_corner"], "delay_s": delay, "false_alarms": law["false_alarms"],
            "estimate_error": law["fault_estimate_rel_rms_error"], "max_current_a": law["max_current_a"]}


def main(argv=None) -> int:
    parser = parser_for(__doc__)
    parser.add_argument("--allocation", default="chassis")
    parser.add_argument("--json", default=None, metavar="FILE")
    args = parser.parse_args(argv)
    calibration, codec, settings = load_calibration(), CanCodec(), load_isolation_settings()
    passive = InProcessBench(calibration, codec, settings, "passive")
    table = {}
    print(f"allocation {args.allocation}: RMS / passive with the same fault and plant")
    width = max(len(name) for name in PLANTS) + 2  # the plant column
    print(f"{'plant':<{width}}{'scenario':<28}{'roll':>7}{'heave':>7}{'tyre':>7}   isolation (delay)   F_hat err")
    for plant_name, (plant, ecu_damper, noise) in PLANTS.items():
        ecu = dataclasses.replace(calibration, damper=dict(calibration.damper, **ecu_damper))
        bench = InProcessBench(ecu, codec, settings, "ftc", allocation=args.allocation)
        rows = scenarios() + (corner_scenarios() if plant_name == "nominal" else [])
        if "unaware" in plant_name:
            rows = rows[:3]
        if plant_name in INERTIA_PLANTS:
            rows = rows[:3] + [row for row in corner_scenarios() if row[1] == "T2"]
        for name, *scenario in rows:
            r = run(bench, passive, *scenario, plant, noise)
            table[f"{plant_name} | {name}"] = r
            iso = f"{r['isolated']} (+{r['delay_s']:.3f} s)" if r["delay_s"] is not None else (r["isolated"] or "-")
            if r["false_alarms"]:
                iso += " FALSE ALARM"
            err = f"{r['estimate_error']:.1%}" if r["estimate_error"] is not None else "-"
            print(f"{plant_name:<{width}}{name:<28}{r['roll']:>7.3f}{r['heave']:>7.3f}{r['tyre']:>7.3f}   {iso:<19} {err}",
                  flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
