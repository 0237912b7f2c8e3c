"""``hil sweep SPEC --out DIR [--scheduler ADDRESS] [--workers N]``: many in-process scenarios on Dask.

SPEC is a TOML file whose keys are ``hil run``'s scenario options with underscores (``SPEC_KEYS``):
``[grid]`` gives each key a list of values and the sweep runs every combination; ``[random]``
gives ``n`` and ``seed`` (of the draws) and, per key, a list (one value drawn from it), a table
``{min, max}`` (uniform; integers if both bounds are) or a single value, and the sweep runs ``n``
draws; there hil run's own ``--seed`` (road and sensor noise) is the key ``run_seed``. Each
scenario runs in process exactly as ``hil run --in-process`` does (``hil.reference.in_process_run``:
the ECUs' step functions, the same metrics.json), on a Dask worker: a local cluster of
``--workers`` processes on 127.0.0.1 by default, or the running cluster at ``--scheduler``.

DIR/results.csv gets one row per scenario as it finishes (columns: ``scenario``, a hash of the
scenario's SPEC values that is the row's key, then the SPEC's keys, then the metrics.json keys
that are not SPEC keys, then ``error``), so a sweep that is stopped keeps every finished row, and
rerunning the same SPEC into the same DIR runs only the scenarios without one (resume). A worker
that dies mid-task costs nothing: Dask runs its task again elsewhere, and a scenario's row is
written once, when its result comes back. At the end: DIR/summary.md and its figures
(``isolation.png``, ``false_alarms.png``, ``roll.png``). A bad SPEC is one line and exit 2.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import logging
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from ecu.corner_ecu import CONTROLLERS
from ecu.supervisor_ecu import ALLOCATIONS
from hil.progress import Progress
from hil.reference import in_process_run
from plant_sim.cli import add_scenario_arguments, simulation_from_args
from plant_sim.leak_fault import FaultError
from plant_sim.roads import RoadError
from plant_sim.simulation import SimulationError
from plant_sim.vehicle_parameters import ParameterError

# hil run's scenario options (underscored), in the order results.csv gives them
SPEC_KEYS = ("road", "speed", "duration", "fault_corner", "alpha", "fault_time", "seed", "plant_param",
             "sensor_noise", "controller", "allocation")
LIST_KEYS = ("plant_param", "sensor_noise")  # repeatable flags: a value is a string or a list of strings
RESULT_FILE, SUMMARY_FILE = "results.csv", "summary.md"
KEY_COLUMN, ERROR_COLUMN = "scenario", "error"
SCENARIO_ERRORS = (RoadError, FaultError, SimulationError, ParameterError)


class SweepError(Exception):
    """A bad SPEC or sweep flag: one line for the user."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise SweepError(message)


def _scenario_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hil sweep scenario", add_help=False)
    add_scenario_arguments(parser)
    parser.add_argument("--controller", choices=CONTROLLERS, default="ftc")
    parser.add_argument("--allocation", choices=ALLOCATIONS, default="paper")
    return parser


def scenario_argv(scenario: dict) -> list[str]:
    """The ``hil run`` flags of a scenario (``hil run --in-process --out DIR`` + these runs it alone)."""
    argv = []
    for key in SPEC_KEYS:
        value = scenario.get(key)
        if value is None:
            continue
        flag = "--" + key.replace("_", "-")
        if key in LIST_KEYS:
            argv += [f"{flag}={item}" for item in ([value] if isinstance(value, str) else value) if item != ""]
        else:
            argv += [f"{flag}={value}"]
    return argv


def scenario_args(scenario: dict) -> argparse.Namespace:
    return _scenario_parser().parse_args(scenario_argv(scenario))


def scenario_key(scenario: dict) -> str:
    """The scenario's hash (its row's key): of its SPEC values, canonical JSON."""
    text = json.dumps({k: scenario[k] for k in sorted(scenario)}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _check_value(key: str, value, where: str):
    if key in LIST_KEYS:
        items = [value] if isinstance(value, str) else value
        if not isinstance(items, list) or not all(isinstance(item, str) for item in items):
            raise SweepError(f"{where}: {key} values are strings NAME=VALUE or lists of them, got {value!r}")
        return value
    if isinstance(value, (dict, list)) or isinstance(value, bool):
        raise SweepError(f"{where}: {key} = {value!r} is not a single value")
    return value


def load_spec(path: str) -> list[dict]:
    """The scenarios of a SPEC file, each checked as ``hil run`` checks its flags (SweepError if not)."""
    try:
        with open(path, "rb") as handle:
            spec = tomllib.load(handle)
    except FileNotFoundError:
        raise SweepError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise SweepError(f"{path}: {exc.strerror}") from None
    tables = [t for t in ("grid", "random") if t in spec]
    unknown = sorted(set(spec) - {"grid", "random"})
    if unknown:
        raise SweepError(f"{path}: unknown table(s) {', '.join(unknown)}; expected [grid] or [random]")
    if len(tables) != 1 or not isinstance(spec[tables[0]], dict):
        raise SweepError(f"{path}: needs exactly one of [grid] (every combination) or [random] (n draws)")
    where = f"{path} [{tables[0]}]"
    table = dict(spec[tables[0]])
    scenarios = _grid(table, where) if tables[0] == "grid" else _random(table, where)
    seen = set()
    for scenario in scenarios:
        try:
            simulation_from_args(scenario_args(scenario))
        except (SweepError, *SCENARIO_ERRORS) as exc:
            raise SweepError(f"{where}: scenario {json.dumps(scenario)}: {exc}") from None
        seen.add(scenario_key(scenario))
    if len(seen) != len(scenarios):
        raise SweepError(f"{where}: {len(scenarios) - len(seen)} scenario(s) repeat another (same values)")
    return scenarios


def _keys_known(table: dict, where: str, extra=()) -> None:
    unknown = sorted(set(table) - set(SPEC_KEYS) - set(extra))
    if unknown:
        raise SweepError(f"{where}: unknown key(s) {', '.join(unknown)}; expected some of {', '.join(SPEC_KEYS)}")
    if "road" not in table:
        raise SweepError(f"{where}: needs road (hil run --road)")


def _grid(table: dict, where: str) -> list[dict]:
    _keys_known(table, where)
    axes = []
    for key in SPEC_KEYS:
        if key not in table:
            continue
        values = table[key]
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where}: {key} needs a non-empty list of values, got {values!r}")
        axes.append([(key, _check_value(key, v, where)) for v in values])
    return [dict(combination) for combination in itertools.product(*axes)]


def _random(table: dict, where: str) -> list[dict]:
    _keys_known(table, where, extra=("n", "run_seed"))
    n, seed = table.pop("n", None), table.pop("seed", None)
    if "run_seed" in table:  # ("seed" is the draws')
        table["seed"] = table.pop("run_seed")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise SweepError(f"{where}: n (the number of draws) must be an integer >= 1, got {n!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise SweepError(f"{where}: seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng(seed)
    draws = {}
    for key in SPEC_KEYS:  # one key after the other, n draws each: a key added later changes no other
        if key not in table:
            continue
        choice = table[key]
        if isinstance(choice, list):
            if not choice:
                raise SweepError(f"{where}: {key} = [] has nothing to draw from")
            for v in choice:
                _check_value(key, v, where)
            draws[key] = [choice[i] for i in rng.integers(0, len(choice), size=n)]
        elif isinstance(choice, dict):
            low, high = choice.get("min"), choice.get("max")
            numbers = all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in (low, high))
            if set(choice) != {"min", "max"} or not numbers or not (math.isfinite(low) and math.isfinite(high)) \
                    or low > high:
                raise SweepError(f"{where}: {key} = {choice!r}: a range is {{min = A, max = B}} with A <= B")
            if isinstance(low, int) and isinstance(high, int):
                draws[key] = [int(v) for v in rng.integers(low, high + 1, size=n)]
            else:
                draws[key] = [round(float(v), 6) for v in rng.uniform(low, high, size=n)]
        else:
            draws[key] = [_check_value(key, choice, where)] * n
    return [{key: values[i] for key, values in draws.items()} for i in range(n)]


_BENCHES: dict = {}  # a worker process's in-process benches, built once (hil.reference.in_process_run)


def run_scenario(scenario: dict) -> dict:
    """One scenario's row (a Dask task): its key, SPEC values and ``hil run --in-process`` metrics;
    ``error`` says why a scenario could not run."""
    row = {KEY_COLUMN: scenario_key(scenario), **scenario}
    try:
        sim = simulation_from_args(scenario_args(scenario))
        _, data = in_process_run(sim, scenario.get("controller", "ftc"), scenario.get("allocation", "paper"),
                                 benches=_BENCHES)
    except (SweepError, *SCENARIO_ERRORS) as exc:
        return {**row, ERROR_COLUMN: str(exc)}
    return {**row, **{k: v for k, v in data.items() if k not in scenario and k != KEY_COLUMN}, ERROR_COLUMN: ""}


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, list):
        return " ".join(str(v) for v in value)
    return str(value)


class ResultsFile:
    """DIR/results.csv, appended row by row (flushed and synced), read back for a resume."""

    def __init__(self, path: Path):
        self.path = path
        self.columns: list[str] | None = None
        self.rows: list[dict] = []
        self.pending: list[dict] = []  # error rows that came before the first row with metrics
        if path.exists():
            self._read()

    def _read(self) -> None:
        text = self.path.read_text()
        if text and not text.endswith("\n"):  # a row cut short by a crash: dropped, its scenario runs again
            text = text[:text.rfind("\n") + 1]
            self.path.write_text(text)
        reader = csv.DictReader(text.splitlines())
        if reader.fieldnames is None:
            return
        if KEY_COLUMN not in reader.fieldnames:
            raise SweepError(f"{self.path}: not a hil sweep results file (no {KEY_COLUMN} column); "
                             f"choose another --out")
        self.columns = list(reader.fieldnames)
        self.rows = list(reader)

    def done(self) -> set[str]:
        """Keys with a row (an error row too: a scenario that failed is not run again by itself)."""
        return {row[KEY_COLUMN] for row in self.rows}

    def append(self, row: dict, spec_keys: list[str]) -> None:
        """Write one row. The header comes from the first row with metrics (an error row before it
        waits for it, or for ``finish``)."""
        if self.columns is None and row.get(ERROR_COLUMN):
            self.pending.append(row)
            return
        if self.columns is None:
            metrics_keys = [k for k in row if k not in (KEY_COLUMN, ERROR_COLUMN, *spec_keys)]
            self._start([KEY_COLUMN, *spec_keys, *metrics_keys, ERROR_COLUMN])
        cells = {k: _cell(v) for k, v in row.items()}
        if not row.get(ERROR_COLUMN):
            unknown = set(cells) - set(self.columns)
            if unknown:
                raise SweepError(f"{self.path}: its columns are another sweep's or version's (no column "
                                 f"{sorted(unknown)[0]}); choose another --out")
        with open(self.path, "a", newline="") as handle:
            csv.DictWriter(handle, self.columns, extrasaction="ignore").writerow(cells)
            handle.flush()
            os.fsync(handle.fileno())
        self.rows.append({c: cells.get(c, "") for c in self.columns})

    def _start(self, columns: list[str]) -> None:
        self.columns = columns
        with open(self.path, "w", newline="") as handle:
            csv.writer(handle).writerow(self.columns)
        pending, self.pending = self.pending, []
        for row in pending:
            self.append(row, [])

    def finish(self, spec_keys: list[str]) -> None:
        """Only error rows came: written under the SPEC's columns."""
        if self.columns is None and self.pending:
            self._start([KEY_COLUMN, *spec_keys, ERROR_COLUMN])


def _number(text) -> float | None:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _fault_corner(row: dict) -> str | None:
    corner = (row.get("fault_corner") or "").strip().upper()
    return None if corner in ("", "NONE") else corner


def _alpha_label(row: dict) -> str:
    value = _number(row.get("alpha"))
    return "?" if value is None else f"{value:g}"


def summarise(rows: list[dict]) -> dict:
    """The sweep's tables: isolation per corner x alpha, false alarms per road, roll per controller."""
    ok = [r for r in rows if not r.get(ERROR_COLUMN)]
    isolation: dict[tuple[str, str], dict] = {}
    for r in ok:
        corner = _fault_corner(r)
        if corner is None:
            continue
        cell = isolation.setdefault((corner, _alpha_label(r)), {"runs": 0, "isolated": 0, "delays_s": []})
        cell["runs"] += 1
        if r.get("isolated_corner") == corner and _number(r.get("false_alarms")) == 0:
            cell["isolated"] += 1
            delay = (_number(r.get("isolation_time_s")) or 0.0) - (_number(r.get("fault_time_s")) or 0.0)
            cell["delays_s"].append(delay)
    alarms: dict[str, dict] = {}
    for r in ok:
        if _fault_corner(r) is None:
            cell = alarms.setdefault(r.get("road", "?"), {"runs": 0, "false_alarms": 0})
            cell["runs"] += 1
            cell["false_alarms"] += int(bool(r.get("isolated_corner")))
    roll: dict[str, list[float]] = {}
    for r in ok:
        value = _number(r.get("roll_rms_normalised"))
        if value is not None:
            roll.setdefault(f"{r.get('controller', 'ftc')}/{r.get('allocation', 'paper')}", []).append(value)
    return {"isolation": isolation, "false_alarms": alarms, "roll": roll,
            "errors": [(r[KEY_COLUMN], r[ERROR_COLUMN]) for r in rows if r.get(ERROR_COLUMN)]}


def write_summary(out: Path, rows: list[dict], header: list[str]) -> list[str]:
    """DIR/summary.md and its figures; returns the figure files written."""
    tables = summarise(rows)
    lines = ["# hil sweep", "", *header, ""]
    if tables["isolation"]:
        lines += ["## Isolation (leak runs): right corner isolated, no false alarm; delay after onset", "",
                  "| corner | alpha | runs | isolated | rate | mean delay s | max delay s |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for (corner, alpha), c in sorted(tables["isolation"].items()):
            delays = c["delays_s"]
            lines.append(f"| {corner} | {alpha} | {c['runs']} | {c['isolated']} | {c['isolated'] / c['runs']:.2f} | "
                         + (f"{np.mean(delays):.3f} | {max(delays):.3f} |" if delays else "– | – |"))
        lines.append("")
    if tables["false_alarms"]:
        lines += ["## False alarms (fault-free runs)", "", "| road | runs | runs with an isolation |",
                  "| --- | --- | --- |"]
        lines += [f"| {road} | {c['runs']} | {c['false_alarms']} |"
                  for road, c in sorted(tables["false_alarms"].items())]
        lines.append("")
    if tables["roll"]:
        lines += ["## Roll RMS / passive (same scenario, 0 A)", "",
                  "| controller/allocation | runs | median | p10 | p90 |", "| --- | --- | --- | --- | --- |"]
        for name, values in sorted(tables["roll"].items()):
            p10, p50, p90 = np.percentile(values, [10, 50, 90])
            lines.append(f"| {name} | {len(values)} | {p50:.3f} | {p10:.3f} | {p90:.3f} |")
        lines.append("")
    if tables["errors"]:
        lines += ["## Scenarios that could not run", ""] + [f"- `{key}`: {why}" for key, why in tables["errors"]] + [""]
    figures = _plots(out, tables)
    lines += [f"![{name}]({name})" for name in figures]
    tmp = out / (SUMMARY_FILE + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out / SUMMARY_FILE)
    return figures


def _save(plt, fig, path: Path, written: list[str]) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path.name)


def _plots(out: Path, tables: dict) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    written = []
    if tables["isolation"]:
        corners = sorted({c for c, _ in tables["isolation"]})
        alphas = sorted({a for _, a in tables["isolation"]}, key=lambda a: _number(a) or 0.0)
        rate = np.full((len(corners), len(alphas)), np.nan)
        delay = np.full_like(rate, np.nan)
        for (corner, alpha), c in tables["isolation"].items():
            i, j = corners.index(corner), alphas.index(alpha)
            rate[i, j] = c["isolated"] / c["runs"]
            if c["delays_s"]:
                delay[i, j] = np.mean(c["delays_s"])
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
        panels = ((axes[0], rate, "isolation rate", ""), (axes[1], delay, "mean isolation delay", " s"))
        for ax, values, title, unit in panels:
            image = ax.imshow(values, cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(alphas)), alphas)
            ax.set_yticks(range(len(corners)), corners)
            ax.set_xlabel("alpha")
            ax.set_ylabel("leaking corner")
            ax.set_title(title)
            for (i, j), v in np.ndenumerate(values):
                ax.text(j, i, "–" if np.isnan(v) else f"{v:.2f}{unit}", ha="center", va="center", color="w")
            fig.colorbar(image, ax=ax)
        _save(plt, fig, out / "isolation.png", written)
    if tables["false_alarms"]:
        roads = sorted(tables["false_alarms"])
        fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(roads)), 3.5))
        ax.bar(roads, [tables["false_alarms"][r]["false_alarms"] / tables["false_alarms"][r]["runs"] for r in roads])
        ax.set_ylabel("fault-free runs with an isolation")
        ax.set_ylim(0, 1)
        ax.set_title("false alarms per road")
        _save(plt, fig, out / "false_alarms.png", written)
    if tables["roll"]:
        names = sorted(tables["roll"])
        fig, ax = plt.subplots(figsize=(max(4, 1.5 * len(names)), 3.5))
        ax.boxplot([tables["roll"][n] for n in names])
        ax.set_xticks(range(1, len(names) + 1), names)
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_ylabel("roll RMS / passive")
        ax.set_title("roll per controller")
        _save(plt, fig, out / "roll.png", written)
    return written


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int):
    """A Dask client of the running cluster at ``scheduler``, else of a local cluster of ``workers``
    processes (one thread each) on 127.0.0.1 without a dashboard, closed at the end.
    dask.distributed is imported here, not with the module: it takes about a second, which every
    other ``hil`` command (each run's logger too) would pay."""
    from dask.distributed import Client, LocalCluster
    if scheduler:
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise SweepError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        with client:
            yield client
        return
    if workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def run_sweep(spec_path: str, out: Path, scheduler: str | None = None, workers: int = 2, stream=None,
              timings: dict | None = None) -> int:
    """The sweep (module docstring); returns the exit code (0, or 1 if a scenario could not run).
    ``timings``, if given, gets ``rows_s``: seconds from the start to the last row (cluster start
    included, summary and plots not)."""
    stream = stream if stream is not None else sys.stderr
    if workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} exists and is not a directory")
    if not out.parent.is_dir():
        raise SweepError(f"--out {out}: parent directory {out.parent} does not exist")
    scenarios = load_spec(spec_path)
    spec_keys = [k for k in SPEC_KEYS if any(k in s for s in scenarios)]
    out.mkdir(parents=True, exist_ok=True)
    results = ResultsFile(out / RESULT_FILE)
    done = results.done()
    todo = [s for s in scenarios if scenario_key(s) not in done]
    where = scheduler or f"a local cluster of {workers} worker process(es)"
    print(f"hil sweep: {len(scenarios)} scenarios, {len(scenarios) - len(todo)} already in {out / RESULT_FILE}, "
          f"{len(todo)} to run on {where}", file=stream, flush=True)
    started = time.monotonic()
    simulated_s = 0.0
    if todo:
        from dask.distributed import as_completed  # (see dask_client)
        try:
            with dask_client(scheduler, workers) as client:
                futures = {client.submit(run_scenario, s, key=f"hil-sweep-{scenario_key(s)}", pure=False,
                                         retries=2): s for s in todo}
                with Progress(len(todo), "hil sweep", unit="scenarios", stream=stream, decimals=0) as progress:
                    for count, future in enumerate(as_completed(futures), start=1):
                        try:
                            row = future.result()
                        except Exception as exc:  # (a task Dask gave up on, e.g. its workers kept dying)
                            scenario = futures[future]
                            row = {KEY_COLUMN: scenario_key(scenario), **scenario,
                                   ERROR_COLUMN: f"{type(exc).__name__}: {exc}".splitlines()[0]}
                        results.append(row, spec_keys)
                        simulated_s += _number(row.get("sim_s")) or 0.0
                        progress.update_to(count)
                results.finish(spec_keys)
        except KeyboardInterrupt:
            print(f"hil sweep: interrupted; {len(results.rows)} rows in {out / RESULT_FILE} (rerun to resume)",
                  file=stream)
            raise
    wall_s = time.monotonic() - started
    if timings is not None:
        timings["rows_s"] = wall_s
    keys = {scenario_key(s) for s in scenarios}
    rows = [r for r in results.rows if r[KEY_COLUMN] in keys]
    errors = sum(1 for r in rows if r.get(ERROR_COLUMN))
    header = [f"SPEC `{spec_path}`: {len(scenarios)} scenarios; {len(rows)} rows, {errors} of them errors.",
              f"This invocation: {len(todo)} run on {where} in {wall_s:.1f} s"
              + (f" ({len(todo) / wall_s:.2f} scenarios/s, {simulated_s / wall_s:.1f} simulated s per wall s)."
                 if todo and wall_s > 0 else ".")]
    figures = write_summary(out, rows, header)
    print(f"hil sweep: {len(rows)} rows ({errors} errors) -> {out / RESULT_FILE}, {out / SUMMARY_FILE}"
          + (f", {', '.join(figures)}" if figures else ""), file=stream)
    return 1 if errors else 0
