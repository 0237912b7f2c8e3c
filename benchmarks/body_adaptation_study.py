"""Study: the supervisor's isolation with the body's mass and inertia errors learnt online (float, replay).

    python benchmarks/body_adaptation_study.py [--set training|test|all]

The integer FDI's whitened residual e (``ecu.fdi_fixed_point``) of a plant whose sprung mass or
roll / pitch inertia is off the calibration carries that error as body loads: with J_true =
(1 + theta) J_cal the body needs the extra load -theta J_cal a, so e = e_0 - sum_l theta_l d_l
J_cal,l a_l (d_l: the whitened residual per unit load on body axis l, a_l the body's acceleration
on it from the four sprung accelerometers). A running least squares of e on those regressors
learns theta; the isolation's scores are taken on the a-priori residual e - Phi theta_(k-1).
A leak confounds it (on a level road its own roll is the roll): variant ``joint`` also regresses
on each corner's lost-force direction times its nominal force (eq. 7: F_delta = (1 - alpha) F_sa),
so a leak is explained by its loss ratio, not by theta; only the inertia part is taken out.

Variant ``inertia`` solves the three axes jointly, ``diag`` each alone (one division per axis:
what the supervisor runs, in integers, ``ecu.body_adaptation``), ``joint`` adds the four loss
ratios; each with a ridge ``--priors`` on theta and with or without forgetting (4 000 cycles).

Each run is recorded once (chassis law, nothing isolated: the threshold infinite; the FDI's raw
residual) and replayed through the float decision (``ecu.fault_isolation``'s rule: threshold,
separation, eq. 7 gate, persistence) with each variant. Prints per run the largest persistent
score (fault-free) or the corner isolated and its delay. The training set: the threshold runs
(ISO A-C at 30 km/h, seeds 3 and 4, fault-free) and the tuning's leak runs
(``chassis_tuning.training_set``), on the calibrated plant and with the mass, roll or pitch
inertia 10 % off; the test set: T1, T2 fault-free and T2 with the leak at each corner. Asserts
nothing; the design study behind ``[fdi] body_adaptation_prior``, not the ECUs' code.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbc.codec import CanCodec  # noqa: E402
from ecu import body_adaptation, fdi_fixed_point  # noqa: E402
from ecu.calibration import CORNERS, load_calibration  # noqa: E402
from ecu.fault_isolation import (MAX_LOSS_RATIO, MIN_LOSS_RATIO, IsolationSettings,  # noqa: E402
                                 nominal_damper_force_n)
from ecu.fdi_calibration import load_isolation_settings  # noqa: E402
from hil.fdi_thresholds import persistent_score  # noqa: E402
from hil.scenario import InProcessBench  # noqa: E402
from plant_sim.leak_fault import LeakFault  # noqa: E402
from plant_sim.roads import road_from_spec  # noqa: E402
from plant_sim.simulation import PlantSimulation, SensorNoise  # noqa: E402
from plant_sim.vehicle_parameters import VehicleParameters  # noqa: E402

from benchmark_args import parser_for  # noqa: E402
from chassis_tuning import training_set  # noqa: E402

PLANTS = {"nominal": {}, "ms +10 %": {"ms_kg": 2235.0}, "Ixx +10 %": {"ixx_kgm2": 928.4},
          "Ixx -10 %": {"ixx_kgm2": 759.6}, "Iyy +10 %": {"iyy_kgm2": 4877.4}, "Iyy -10 %": {"iyy_kgm2": 3990.6}}


def record(bench: InProcessBench, sim: PlantSimulation) -> dict:
    """One run's FDI inputs and whitened residual per cycle (the stepwise loop, fdi_step wrapped)."""
    rows = {"raw": [], "held": [], "e": []}
    original = fdi_fixed_point.fdi_step

    def wrapped(fx, sensors_raw, held_raw):
        out = original(fx, sensors_raw, held_raw)
        rows["raw"].append(np.array(sensors_raw)), rows["held"].append(np.array(held_raw)), rows["e"].append(out.e_q)
        return out

    fdi_fixed_point.fdi_step = wrapped
    try:
        bench.run(sim, stage_s={})
    finally:
        fdi_fixed_point.fdi_step = original
    return {k: np.array(v) for k, v in rows.items()} | {"dt": sim.ecu_period_s}


class Model:
    """The regressors' directions and the float decision's tables, from the supervisor's design."""

    def __init__(self, bench: InProcessBench, calibration):
        sup = bench.supervisor
        design, wire = sup.design, sup.wire
        self.lsb = np.asarray(wire.sensor_lsb, dtype=float)
        self.current_lsb = wire.current_lsb_a
        whiten_n = design.whitening @ design.N
        # f_l per raw accelerometer count, the supervisor's own table before quantisation
        self.k = body_adaptation.load_directions(design, calibration, wire.sensor_lsb)  # (3, m, 4)
        self.d_leak = np.column_stack([whiten_n @ g[:, -1] for g in design.stacked.G_f])  # (m, 4) per N lost
        self.bases = np.array([b[:, 0] for b in design.hypothesis_bases])  # (4, m)
        l = np.linalg.inv(design.whitening)
        self.estimate_rows = np.array([est[-1] @ l for est in design.estimators])  # (4, m): e -> F_hat
        self.damper = calibration.damper

    def regressors(self, run: dict) -> tuple[np.ndarray, np.ndarray]:
        """(inertia regressors (n, m, 3), nominal forces (n, 4))."""
        phi_j = np.einsum("lrj,nj->nrl", self.k, run["raw"][:, 0:4].astype(float))
        zdef, zdot = run["raw"][:, 8:12] * self.lsb[8:12], run["raw"][:, 12:16] * self.lsb[12:16]
        nominal = nominal_damper_force_n(self.damper, zdef, zdot, run["held"] * self.current_lsb)
        return phi_j, nominal


def replay(model: Model, run: dict, variant: str, prior: float, forget_cycles: float | None,
           settings: IsolationSettings):
    """Scores per cycle and the isolation (corner index, time) of one variant; ``prior``: ridge on
    theta (in units of the regressors' squared sum, per parameter), ``forget_cycles``: the sums'
    time constant (None: no forgetting)."""
    e_all = run["e"] / float(1 << fdi_fixed_point.QE)
    phi_j, nominal = model.regressors(run)
    n = e_all.shape[0]
    k_j = 3
    k = k_j + (4 if variant == "joint" else 0)
    a = np.zeros((k, k))
    b = np.zeros(k)
    ridge = np.zeros(k)
    ridge[:k_j] = prior
    ridge[k_j:] = 1e-6 * prior + 1e-9
    theta = np.zeros(k)
    lam = 1.0 if forget_cycles is None else 1.0 - 1.0 / forget_cycles
    scores = np.zeros((n, 4))
    candidate, run_len, isolated = -1, 0, None
    thetas = np.zeros((n, k_j))
    for t in range(n):
        e = e_all[t]
        phi = phi_j[t]
        if variant == "joint":
            phi = np.hstack([phi, model.d_leak * nominal[t][None, :]])
        if variant != "none":
            e_adapt = e - phi[:, :k_j] @ theta[:k_j]
        else:
            e_adapt = e
        s = (model.bases @ e_adapt) ** 2
        scores[t] = s
        if isolated is None:
            best = int(np.argmax(s))
            second = np.max(np.delete(s, best))
            strong = s[best] > settings.detect_threshold and s[best] > settings.separation_ratio * max(second, 1e-12)
            if strong:
                ratio = (model.estimate_rows[best] @ e_adapt) / nominal[t, best] if nominal[t, best] != 0 else np.nan
                strong = MIN_LOSS_RATIO <= ratio <= MAX_LOSS_RATIO
            if not strong:
                candidate, run_len = -1, 0
            else:
                run_len = run_len + 1 if candidate == best else 1
                candidate = best
                if run_len >= settings.persistence:
                    isolated = (best, t * run["dt"])
        if variant != "none":
            a = lam * a + phi.T @ phi
            b = lam * b + phi.T @ e
            if variant == "diag":  # each axis alone: no cross terms (one division per axis)
                theta = b / (np.diag(a) + ridge)
            else:
                theta = np.linalg.solve(a + np.diag(ridge), b)
        thetas[t] = theta[:k_j]
    return scores, isolated, thetas


def test_runs():
    t1 = road_from_spec("T1", 30.0, 3.67, None, 0)
    t2 = road_from_spec("T2", 30.0, 3.67, None, 0)
    rows = [("T1 FL0.5@0", t1, 20.0, LeakFault("FL", 0.5, 0.0)), ("T2 fault-free", t2, 6.0, LeakFault())]
    rows += [(f"T2 {c}0.2@1.5", t2, 6.0, LeakFault(c, 0.2, 1.5)) for c in CORNERS]
    return [(name, road, duration, fault, SensorNoise(), 0) for name, road, duration, fault in rows]


def threshold_runs():
    return [(f"iso{c} 30 seed{s} ff", road_from_spec(f"iso8608:{c}", 30.0, 3.67, 8.0, s), 8.0, LeakFault(),
             SensorNoise(), 0) for c in "ABC" for s in (3, 4)]


def main(argv=None) -> int:
    parser = parser_for(__doc__)
    parser.add_argument("--set", choices=("training", "test", "all"), default="training")
    parser.add_argument("--plants", nargs="*", choices=list(PLANTS), default=list(PLANTS))
    parser.add_argument("--variants", nargs="*", choices=("inertia", "diag", "joint"), default=["inertia", "diag", "joint"])
    parser.add_argument("--priors", nargs="*", type=float, default=[1e3, 1e4, 1e5, 1e6])
    args = parser.parse_args(argv)
    calibration, codec, settings = load_calibration(), CanCodec(), load_isolation_settings()
    never = IsolationSettings(float("inf"), float("inf"), 1 << 30)
    bench = InProcessBench(calibration, codec, never, "ftc", allocation="chassis")
    model = Model(bench, calibration)
    runs = []
    if args.set in ("training", "all"):
        runs += threshold_runs() + [r for r in training_set() if r[3].corner is not None]
    if args.set in ("test", "all"):
        runs += test_runs()
    variants = [("none", None, None)] + [(v, p, f) for v in args.variants for p in args.priors
                                         for f in (None, 4000.0)]
    print("variant, prior, forgetting: per plant and run, the largest persistent score (fault-free) or the "
          "corner isolated (delay s); theta at the end")
    for plant_name in args.plants:
        params = VehicleParameters().with_overrides(PLANTS[plant_name])
        for name, road, duration, fault, noise, seed in runs:
            sim = PlantSimulation(road, duration, params, fault, noise=noise, seed=seed)
            run = record(bench, sim)
            cells = []
            for variant, prior, forget in variants:
                scores, isolated, thetas = replay(model, run, variant, prior or 0.0, forget, settings)
                if fault.corner is None:
                    cell = f"{persistent_score(scores):8.0f}" + (f" {CORNERS[isolated[0]]}!" if isolated else "    ")
                elif isolated is None:
                    cell = "    none    "
                else:
                    mark = "" if CORNERS[isolated[0]] == fault.corner else "!"
                    cell = f"{CORNERS[isolated[0]]}{mark}{isolated[1] - fault.onset_s:+.3f}".rjust(12)
                cells.append(cell)
            print(f"{plant_name:10} {name:42} " + " ".join(cells) + f"  theta {np.round(thetas[-1], 3)}", flush=True)
    print("columns:", ", ".join(f"{v}/{p:g}/{f}" if p else v for v, p, f in variants))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
