"""Choose the chassis law's weights on a training set that excludes the paper's T1 and T2.

    python benchmarks/chassis_tuning.py [--rounds N] [--out DIR]    search from ecu/calibration.toml's [chassis]
    python benchmarks/chassis_tuning.py --accommodation               search [chassis.accommodation] alone
    python benchmarks/chassis_tuning.py --level-road                  search [chassis.level_road] alone
    python benchmarks/chassis_tuning.py --rough-road                  search [chassis.rough_road] alone
    python benchmarks/chassis_tuning.py --evaluate                    only print the current gains' figures
    python benchmarks/chassis_tuning.py --tradeoff --out DIR          the trade-off figure (training and test sets)
    python benchmarks/chassis_tuning.py --ceiling [--lag-s 0.015]     the T2 ceiling (below), optionally with the MR lag

Training set (in process, the ECU step functions as on the bus; every figure / passive with the
same fault): ISO 8608 B and C roads (seeds 11..15, 30, 40 and 60 km/h), rough roads (ISO D at 30
and 50 km/h, ISO C at 90 km/h, seeds 8, 9, 16, 17: where the rough-road schedule acts besides the
bump sets), bump sets other than T2
(other heights, lengths, spacings, speeds and left/right dephasing), two chirps other than T1
(3 cm, 0.5-6 Hz, 45 km/h; 4 cm, 0.7-7 Hz, 35 km/h), fault-free and with leaks at every corner but
FL (alpha 0.2-0.5, onsets 0-1 s); two runs of 18-20 s, as long as the estimator's drift; every
run with one LSB of white accelerometer noise (TRAINING_NOISE), its own noise seed each
(``--noise-seeds N``: N realisations per run).

Each candidate runs with its own isolation threshold, derived as ``python -m hil.fdi_thresholds``
does (the law's currents set the FDI's fault-free noise). Written cost (roll first, heave acceleration and tyre force as constraints with a margin below the
goals 1.25x and 1.10x):

    J = mean(roll) + 4 * mean(max(0, heave - 1.10)) + 8 * mean(max(0, tyre - 1.05))

Search: coordinate search on the logarithm of each cost weight and filter time constant (x0.5 /
x2, then x0.7 / x1.4), keeping a change only when J falls. ``--accommodation``: the same search
over the cost weights used while a leak is isolated ([chassis.accommodation], started from its
table or the fault-free weights), J on the training set's leak runs (the fault-free runs, and
with them the isolation threshold, do not depend on it). ``--level-road``: the same over
[chassis.level_road] (the weights with a leak isolated on a road without roll, started from its
table or the accommodation's), on the leak runs (in the training set the two chirps, the same
road left and right, are where it acts). ``--rough-road``: the same over [chassis.rough_road]
(the weights on a road that rolls the car hard, with or without a leak, started from its table or
the fault-free weights), on the runs it acts on (ROUGH_RUNS: in the training set the bump sets and
the four rough random roads; every other run's road roll rate stays below the schedule's low end). The test set (T1, T2, fault-free T2) is printed beside, never
used by the search. ``--ceiling``: the one search that is not a tuning: the rough-road table and
the estimator's first five time constants searched ON T2 (with the FL leak and fault-free, J with
the goals 1.25x / 1.10x as the only constraints, steps x0.25/x4, x0.5/x2, x0.7/x1.4), then the
training and test sets under those gains, and bump sets around T2 (its geometry at other speeds
and shifts, held out: ``t2_neighbours``) under the calibration's and those gains: how far this law
family reaches on T2, and whether that reach holds off T2. ``--lag-s TAU``: the plant's MR
current time constant and the ECU calibration's alike (every mode; the isolation threshold's
fault-free runs, ``hil.fdi_thresholds``, keep the plant without it). Prints figures; asserts
nothing; writes nothing unless --out.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbc.codec import CanCodec  # noqa: E402
from ecu import chassis_control  # noqa: E402
from ecu.calibration import CalibrationError, load_calibration  # noqa: E402
from hil import fdi_thresholds  # noqa: E402
from ecu.fdi_calibration import load_isolation_settings  # noqa: E402
from hil.scenario import InProcessBench, metrics  # noqa: E402
from plant_sim.leak_fault import LeakFault  # noqa: E402
from plant_sim.roads import BumpsRoad, ChirpRoad, Iso8608Road, road_from_spec  # noqa: E402
from plant_sim.simulation import PlantSimulation, SensorNoise  # noqa: E402
from plant_sim.vehicle_parameters import VehicleParameters  # noqa: E402
from benchmark_args import parser_for  # noqa: E402

KMH = 1 / 3.6
WHEELBASE_M = 3.67
WEIGHTS = ("roll_weight", "roll_rate_weight", "pitch_rate_weight", "heave_rate_weight", "heave_acc_weight",
           "roll_acc_weight", "pitch_acc_weight", "tyre_force_weight", "force_weight")
# the goals' 1.25x and 1.10x less a margin for unseen roads (with 1.22 / 1.08 the unseen seed 7 of
# ISO C at 30 km/h reached 1.33 / 1.17; with the road preview and 1.15 it reached 1.29 / 1.10,
# with 1.10 1.21 / 1.05)
HEAVE_LIMIT, TYRE_LIMIT = 1.10, 1.05
# the weight tables of the modes: with a leak isolated ([chassis.accommodation], [chassis.level_road]),
# and on a rough road, with or without a leak ([chassis.rough_road])
MODE_TABLES = ("accommodation", "level_road", "rough_road")
# the training runs whose road roll rate reaches the rough-road schedule (measured with the
# calibration's law, sqrt of the mean square the schedule reads, 10th percentile to maximum: the
# bump sets 0.10-0.18 rad/s, ISO D at 30 and 50 km/h and ISO C at 90 km/h 0.08-0.15; every other run
# <= 0.092, ISO C at 60 km/h; the chirps <= 0.012)
ROUGH_RUNS = ("bumps", "isoD", "isoC 90")
ESTIMATOR = ("road_time_constant_s", "body_rate_highpass_s", "body_attitude_blend_s", "body_rate_anchor_s",
             "road_preview_s", "road_roll_rate_scale_radps", "road_roll_lowpass_s", "road_roll_window_s",
             "level_road_attitude_blend_s", "level_road_rate_anchor_s", "rough_road_roll_rate_low_radps",
             "rough_road_roll_rate_high_radps")


@dataclasses.dataclass(frozen=True)
class ShiftedBumps(BumpsRoad):
    """Bumps whose right track is shifted by ``shift_m`` (T2: half a wheelbase)."""

    shift_m: float = 1.0

    def heights_m(self, t_s):
        t = np.asarray(t_s, dtype=float)
        left, right = self._track(0.0), self._track(self.shift_m)
        delay = self.wheelbase_m / self.speed_mps
        return np.stack([left(t), right(t), left(t - delay), right(t - delay)], axis=1)


def iso(road_class, kmh, seed, duration):
    return Iso8608Road(road_class, kmh * KMH, WHEELBASE_M, kmh * KMH * duration + WHEELBASE_M + 10.0, seed)


def training_set(noise_seeds: int = 1):
    """(name, road, duration s, fault, noise, seed) - none of them T1 or T2; accelerometer noise on
    all, ``noise_seeds`` realisations of each run."""
    return noisy([
        ("isoC 30 seed11 ff", iso("C", 30, 11, 6.0), 6.0, LeakFault()),
        ("isoC 60 seed12 RL0.3@1", iso("C", 60, 12, 6.0), 6.0, LeakFault("RL", 0.3, 1.0)),
        ("isoB 60 seed13 ff", iso("B", 60, 13, 6.0), 6.0, LeakFault()),
        ("isoC 30 seed14 FR0.5@0", iso("C", 30, 14, 6.0), 6.0, LeakFault("FR", 0.5, 0.0)),
        ("bumps 4cm/1.5m/8m 40kmh shift1.0 FR0.3@1",
         ShiftedBumps(40 * KMH, WHEELBASE_M, 0.04, 1.5, 8.0, 3.0, 5, "bumpsA", 6.0, 1.0), 5.0,
         LeakFault("FR", 0.3, 1.0)),
        ("bumps 6cm/0.8m/5m 20kmh shift2.5 ff",
         ShiftedBumps(20 * KMH, WHEELBASE_M, 0.06, 0.8, 5.0, 2.0, 4, "bumpsB", 6.0, 2.5), 5.0, LeakFault()),
        ("bumps 5cm/1.2m/7m 25kmh shift1.5 RR0.2@0.5",
         ShiftedBumps(25 * KMH, WHEELBASE_M, 0.05, 1.2, 7.0, 2.0, 4, "bumpsC", 6.0, 1.5), 5.0,
         LeakFault("RR", 0.2, 0.5)),
        ("chirp 3cm 0.5-6Hz 45kmh RR0.4@0",
         ChirpRoad(45 * KMH, WHEELBASE_M, 0.03, 0.5, 6.0, 10.0, "chirpA", 10.0), 10.0, LeakFault("RR", 0.4, 0.0)),
        # runs as long as the estimator's drift: its integrators random-walk on the sensors'
        # quantisation (measured: body_rate_highpass_s 16 s instead of 8 s took this chirp's roll
        # from 0.46 to 0.81 while the short runs above moved by less than 0.05, bar chirpA's 0.13)
        ("chirp 4cm 0.7-7Hz 35kmh FR0.5@0 18s",
         ChirpRoad(35 * KMH, WHEELBASE_M, 0.04, 0.7, 7.0, 18.0, "chirpB", 18.0), 18.0, LeakFault("FR", 0.5, 0.0)),
        ("isoC 40 seed15 RR0.4@0 20s", iso("C", 40, 15, 20.0), 20.0, LeakFault("RR", 0.4, 0.0)),
        # rough random roads, whose road roll rate reaches the rough-road schedule as the bump sets'
        # does (0.10-0.12 rad/s): their comfort price is what holds its weights down
        ("isoD 30 seed16 ff", iso("D", 30, 16, 6.0), 6.0, LeakFault()),
        ("isoD 30 seed9 ff", iso("D", 30, 9, 6.0), 6.0, LeakFault()),
        ("isoD 50 seed8 FR0.3@1", iso("D", 50, 8, 6.0), 6.0, LeakFault("FR", 0.3, 1.0)),
        ("isoC 90 seed17 RL0.3@1", iso("C", 90, 17, 6.0), 6.0, LeakFault("RL", 0.3, 1.0)),
    ], seeds=noise_seeds)


# Accelerometer noise on every training run (white, Gaussian; m/s^2): one LSB of the DBC's
# resolution (0.016 / 0.08), the noise floor a sensor's resolution is matched to. The estimator
# integrates these sensors; without noise in the training set the search chose time constants
# (rate high-pass 16 s, attitude blend 22.4 s) under which T1 went from 0.29 to 1.11 with this
# noise, and from 0.25 to 0.81 with one QP pass instead of two.
TRAINING_NOISE = SensorNoise(acc_s=0.016, acc_us=0.08)


def noisy(scenarios, noise: SensorNoise = TRAINING_NOISE, seeds: int = 1):
    """The scenarios with sensor noise, each run with its own noise seed (``seeds`` realisations each)."""
    return [(name if seeds == 1 else f"{name} #{r}", road, duration, fault, noise, 101 + len(scenarios) * r + i)
            for r in range(seeds) for i, (name, road, duration, fault, *_) in enumerate(scenarios)]


def test_set():
    return [("T1 FL0.5@0", road_from_spec("T1", 30.0, WHEELBASE_M, None, 0), 20.0, LeakFault("FL", 0.5, 0.0)),
            ("T2 FL0.2@1.5", road_from_spec("T2", 30.0, WHEELBASE_M, None, 0), 6.0, LeakFault("FL", 0.2, 1.5)),
            ("T2 fault-free", road_from_spec("T2", 30.0, WHEELBASE_M, None, 0), 6.0, LeakFault())]


class Evaluator:
    """Runs scenarios with the chassis law for given gains; passive references cached.
    ``lag_s``: the MR current time constant of the plant (damper_tau_s) and of the ECU calibration
    (current_time_constant_s) alike; 0, the calibration's dampers."""

    def __init__(self, lag_s: float = 0.0):
        self.calibration = load_calibration()
        if lag_s:
            self.calibration = dataclasses.replace(
                self.calibration, damper=dict(self.calibration.damper, current_time_constant_s=lag_s))
        self.plant = VehicleParameters().with_overrides({"damper_tau_s": lag_s} if lag_s else {})
        self.codec = CanCodec()
        self.settings = settings = load_isolation_settings()
        self.bench = InProcessBench(self.calibration, self.codec, settings, "ftc", allocation="chassis")
        self.passive = InProcessBench(self.calibration, self.codec, settings, "passive")
        self._lpv_worst = max(fdi_thresholds.fault_free_scores(self.calibration, self.codec, "paper").values())
        self._passive_cache = {}
        # per fault-free gains: the leak tables do not change the threshold runs, nor does the rough
        # road's (ISO A-C at 30 km/h, seeds 3 and 4: road roll rate <= 0.062 rad/s, share 0 throughout)
        self._threshold_cache = {}

    def set_gains(self, gains: dict) -> None:
        """The candidate's law, and its isolation threshold derived as ``python -m hil.fdi_thresholds``
        does (SAFETY x the largest fault-free score, the LPV's and this law's): a law whose currents
        raise the FDI's noise pays for it in later isolation."""
        calibration = dataclasses.replace(self.calibration, chassis=dict(self.calibration.chassis, **gains))
        fault_free = tuple(sorted((k, v) for k, v in gains.items() if k not in MODE_TABLES))
        if fault_free not in self._threshold_cache:
            worst = max(max(fdi_thresholds.fault_free_scores(calibration, self.codec, "chassis").values()),
                        self._lpv_worst)
            self._threshold_cache[fault_free] = fdi_thresholds.SAFETY * worst
        settings = dataclasses.replace(self.settings, detect_threshold=self._threshold_cache[fault_free])
        self.bench.supervisor = dataclasses.replace(self.bench.supervisor, chassis=chassis_control.make_design(calibration),
                                                    settings=settings)

    def run(self, scenario) -> dict:
        """One (name, road, duration, fault[, noise, seed]) scenario: figures / passive."""
        name, road, duration, fault, *noise = scenario
        noise = dict(zip(("noise", "seed"), noise))
        key = (name, *noise.values())
        if key not in self._passive_cache:
            sim = PlantSimulation(road, duration, self.plant, fault=fault, **noise)
            self._passive_cache[key] = metrics(sim, self.passive.run(sim))
        sim = PlantSimulation(road, duration, self.plant, fault=fault, **noise)
        m = metrics(sim, self.bench.run(sim))
        p = self._passive_cache[key]
        return {"roll": m["roll_rms_rad"] / p["roll_rms_rad"], "heave": m["heave_acc_rms_mps2"] / p["heave_acc_rms_mps2"],
                "tyre": m["tyre_force_rms_n"] / p["tyre_force_rms_n"], "isolated": m["isolated_corner"],
                "fault": fault.corner, "false_alarm": m["false_alarms"]}


def cost(rows: list[dict], heave_limit: float = HEAVE_LIMIT, tyre_limit: float = TYRE_LIMIT) -> float:
    roll = np.mean([r["roll"] for r in rows])
    heave = np.mean([max(0.0, r["heave"] - heave_limit) for r in rows])
    tyre = np.mean([max(0.0, r["tyre"] - tyre_limit) for r in rows])
    return float(roll + 4.0 * heave + 8.0 * tyre)


def evaluate(ev: Evaluator, gains: dict, scenarios, limits: tuple[float, float] = (HEAVE_LIMIT, TYRE_LIMIT)
             ) -> tuple[float, list[dict]]:
    ev.set_gains(gains)
    rows = [ev.run(s) for s in scenarios]
    return cost(rows, *limits), rows


def print_rows(title, scenarios, rows):
    print(title)
    for (name, *_), r in zip(scenarios, rows):
        print(f"  {name:<44} roll {r['roll']:.3f}  heave {r['heave']:.3f}  tyre {r['tyre']:.3f}  "
              f"isolated {r['isolated'] or '-'} (leak {r['fault'] or '-'})")


def leak_runs(scenarios):
    """The runs with a leak: the only ones in which [chassis.accommodation] acts."""
    return [s for s in scenarios if s[3].corner]


def rough_runs(scenarios):
    """The runs on which [chassis.rough_road] acts (ROUGH_RUNS)."""
    return [s for s in scenarios if s[0].startswith(ROUGH_RUNS)]


def search(ev: Evaluator, gains: dict, rounds: int, noise_seeds: int = 1, mode: str | None = None) -> dict:
    """Coordinate search (module docstring); ``mode`` (a MODE_TABLES name): over gains[mode], on the
    runs it acts on (the leak runs; [chassis.rough_road]: ROUGH_RUNS)."""
    scenarios = training_set(noise_seeds)
    train = rough_runs(scenarios) if mode == "rough_road" else leak_runs(scenarios) if mode else scenarios
    keys = [(mode, key) for key in WEIGHTS] if mode else [(None, key) for key in WEIGHTS + ESTIMATOR]
    return coordinate_search(ev, gains, train, keys, [(0.5, 2.0)] * rounds + [(0.7, 1.4)] * rounds,
                             note=f" ({len(train)} runs it acts on)" if mode else "")


def coordinate_search(ev: Evaluator, gains: dict, scenarios, keys, factor_sets,
                      limits: tuple[float, float] = (HEAVE_LIMIT, TYRE_LIMIT), note: str = "") -> dict:
    """For each factor pair in turn, each (table, key) of ``keys`` (table None: the [chassis] table
    itself, else one of MODE_TABLES) times each factor, keeping the first that lowers J on
    ``scenarios``; a value 0 is tried at 0.1 going up."""
    best, _ = evaluate(ev, gains, scenarios, limits)
    print(f"start J = {best:.4f}{note}")
    for factors in factor_sets:
        for mode, key in keys:
            table = gains[mode] if mode else gains
            for factor in factors:
                value = table[key] * factor if table[key] > 0 else (0.1 if factor > 1 else 0.0)
                trial = dict(gains, **{mode: dict(table, **{key: value})}) if mode else dict(gains, **{key: value})
                try:
                    j, _ = evaluate(ev, trial, scenarios, limits)
                except CalibrationError:  # a step out of the calibration's rules (e.g. a schedule's ends crossed)
                    continue
                if j < best - 1e-4:
                    best, gains = j, trial
                    print(f"  {mode + '.' if mode else ''}{key} -> {value:.4g}: J = {j:.4f}", flush=True)
                    break
    return gains


# the T2 ceiling (--ceiling): what acts on T2 (the rough-road table; the estimator's time constants,
# which act on every road), searched on T2 itself with the goals as the only constraints
CEILING_KEYS = [("rough_road", key) for key in WEIGHTS] + [(None, key) for key in ESTIMATOR[:5]]
CEILING_FACTORS = [(0.25, 4.0), (0.5, 2.0), (0.7, 1.4)]
GOAL_LIMITS = (1.25, 1.10)  # the price: heave acceleration and tyre force / passive


def t2_neighbours():
    """Bump sets around T2, fault-free, no noise (held out of every search): T2's bumps (5 cm, 1.0 m,
    6 m apart, right side shifted half a wheelbase) at 20 and 40 km/h, with other shifts (1.0 m,
    2.5 m) at 30 km/h, and two other bump sets at T2's shift. What the ceiling's gains do off T2."""
    half = 0.5 * WHEELBASE_M
    rows = [(0.04, 1.2, 7.0, 25, half), (0.06, 0.8, 5.0, 40, half), (0.05, 1.0, 6.0, 30, 1.0),
            (0.05, 1.0, 6.0, 30, 2.5), (0.05, 1.0, 6.0, 20, half), (0.05, 1.0, 6.0, 40, half)]
    return [(f"bumps {100 * h:.0f}cm/{length}m/{spacing}m {kmh}kmh shift{shift:.3f} ff",
             ShiftedBumps(kmh * KMH, WHEELBASE_M, h, length, spacing, 4.0, 5, "T2 neighbour", 6.0, shift), 6.0,
             LeakFault()) for h, length, spacing, kmh, shift in rows]


def ceiling(ev: Evaluator, gains: dict) -> dict:
    """The T2 ceiling: CEILING_KEYS searched on the test set's two T2 runs (J with GOAL_LIMITS). It
    tunes on the case it reports: a measure of what this law family can reach there, not a result."""
    t2 = [s for s in test_set() if s[0].startswith("T2")]
    return coordinate_search(ev, gains, t2, CEILING_KEYS, CEILING_FACTORS, GOAL_LIMITS,
                             note=" (T2 with the FL leak and fault-free: tuned ON the test case)")


def tradeoff(ev: Evaluator, gains: dict, out: Path) -> None:
    """Roll vs heave acceleration vs tyre force as the comfort weights scale (figure)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scales = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
    sets = {"training": training_set(), "test (T1, T2, T2 fault-free)": test_set()}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    table = {}
    for (label, scenarios), marker in zip(sets.items(), ("o", "s")):
        points = []
        for s in scales:
            scaled = {key: gains[key] * s for key in ("heave_acc_weight", "tyre_force_weight")}
            trial = dict(gains, **scaled, **{mode: dict(gains[mode], **{key: gains[mode][key] * s for key in scaled})
                                             for mode in MODE_TABLES})
            _, rows = evaluate(ev, trial, scenarios)
            points.append([np.mean([r[k] for r in rows]) for k in ("roll", "heave", "tyre")])
        points = np.array(points)
        table[label] = {str(s): dict(zip(("roll", "heave", "tyre"), p.tolist())) for s, p in zip(scales, points)}
        axes[0].plot(points[:, 1], points[:, 0], marker=marker, label=label)
        axes[1].plot(points[:, 2], points[:, 0], marker=marker, label=label)
        for s, p in zip(scales, points):
            axes[0].annotate(f"x{s:g}", (p[1], p[0]), fontsize=7)
    axes[0].set_xlabel("heave acceleration RMS / passive")
    axes[1].set_xlabel("tyre force RMS / passive")
    for ax in axes:
        ax.set_ylabel("roll RMS / passive")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].axvline(1.25, color="grey", lw=0.8, ls="--")
    axes[1].axvline(1.10, color="grey", lw=0.8, ls="--")
    fig.suptitle("Chassis law: trade-off as the heave-acceleration and tyre-force weights scale (x1 = calibration)")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "chassis_tradeoff.png", dpi=110)
    (out / "chassis_tradeoff.json").write_text(json.dumps(table, indent=1))
    print(f"wrote {out / 'chassis_tradeoff.png'}")


def main(argv=None) -> int:
    parser = parser_for(__doc__)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--evaluate", action="store_true", help="only print the figures of the current gains")
    parser.add_argument("--tradeoff", action="store_true", help="write the trade-off figure to --out")
    parser.add_argument("--out", default=None, metavar="DIR")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="start from this [chassis] value (accommodation.KEY, level_road.KEY, "
                             "rough_road.KEY: [chassis.accommodation], [chassis.level_road], [chassis.rough_road]) "
                             "instead of the calibration's")
    parser.add_argument("--accommodation", action="store_true",
                        help="search only the weights used while a leak is isolated ([chassis.accommodation])")
    parser.add_argument("--level-road", action="store_true",
                        help="search only the weights used while a leak is isolated on a level road "
                             "([chassis.level_road])")
    parser.add_argument("--rough-road", action="store_true",
                        help="search only the weights used on a road that rolls the car hard ([chassis.rough_road])")
    parser.add_argument("--ceiling", action="store_true",
                        help="the T2 ceiling: the rough-road weights and the estimator's time constants searched "
                             "ON T2 (a measure of the law's reach, not a result), then every set under them")
    parser.add_argument("--lag-s", type=float, default=0.0, metavar="TAU",
                        help="the MR current time constant of the plant and of the ECU calibration (default 0)")
    parser.add_argument("--training-only", action="store_true", help="do not print the test set")
    parser.add_argument("--noise-seeds", type=int, default=1, metavar="N",
                        help="accelerometer-noise realisations per training run (default 1)")
    args = parser.parse_args(argv)
    if args.noise_seeds < 1:
        parser.error("--noise-seeds must be >= 1")
    if args.accommodation + args.level_road + args.rough_road + args.ceiling > 1:
        parser.error("--accommodation, --level-road, --rough-road and --ceiling search different tables: give one")
    if not 0.0 <= args.lag_s <= 0.1:
        parser.error(f"--lag-s must be in [0, 0.1] s, got {args.lag_s:g}")
    ev = Evaluator(args.lag_s)
    gains = {k: ev.calibration.chassis[k] for k in WEIGHTS + ESTIMATOR}
    gains["accommodation"] = {k: ev.calibration.chassis.get("accommodation", {}).get(k, gains[k]) for k in WEIGHTS}
    gains["level_road"] = {k: ev.calibration.chassis.get("level_road", {}).get(k, gains["accommodation"][k])
                           for k in WEIGHTS}
    gains["rough_road"] = {k: ev.calibration.chassis.get("rough_road", {}).get(k, gains[k]) for k in WEIGHTS}
    for item in args.set:
        key, _, value = item.partition("=")
        mode, _, name = key.partition(".")
        table, name = (gains[mode], name) if mode in MODE_TABLES else (gains, key)
        known = table if table is not gains else ev.calibration.chassis
        if name not in known or name in MODE_TABLES:
            parser.error(f"unknown [chassis] key {key!r}")
        try:
            table[name] = float(value)
        except ValueError:
            parser.error(f"--set {key}: {value!r} is not a number")
    if args.tradeoff:
        tradeoff(ev, gains, Path(args.out or "chassis_out"))
        return 0
    if args.ceiling:
        j, rows = evaluate(ev, gains, t2_neighbours(), GOAL_LIMITS)
        print_rows(f"T2's neighbours under the calibration's gains: J = {j:.4f} (goal limits)", t2_neighbours(), rows)
        gains = ceiling(ev, gains)
        print("the T2 ceiling's gains (tuned on T2):", json.dumps(gains))
        j, rows = evaluate(ev, gains, t2_neighbours(), GOAL_LIMITS)
        print_rows(f"T2's neighbours under the ceiling's gains: J = {j:.4f} (goal limits)", t2_neighbours(), rows)
    elif not args.evaluate:
        mode = ("accommodation" if args.accommodation else "level_road" if args.level_road
                else "rough_road" if args.rough_road else None)
        gains = search(ev, gains, args.rounds, args.noise_seeds, mode)
        print("chosen weights:", json.dumps(gains))
    sets = [("training set", training_set(args.noise_seeds))]
    if not args.training_only:
        sets.append(("test set (its T2 runs searched on: the ceiling)" if args.ceiling
                     else "test set (not used by the search)", test_set()))
        sets.append(("test set with the training's accelerometer noise", noisy(test_set(), seeds=1)))
    for title, scenarios in sets:
        j, rows = evaluate(ev, gains, scenarios)
        print_rows(f"{title}: J = {j:.4f}", scenarios, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
