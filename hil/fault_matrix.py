"""The fault matrix: every ``--inject`` kind on the bench, each with the reaction it must give.

    python -m hil.fault_matrix [--bus SPEC] [--out DIR] [--run NAME ...]

Runs ``hil run`` (lockstep, T2 at 30 km/h) once per ``MatrixRun``, each with a few injections at
separate times, and checks every case against its expectation; prints the README's table
(case, expectation, what the run showed) and exits 1 if any case failed. ``tests/test_fault_matrix.py``
runs the same cases under pytest (marker ``hil``; the runs marked ``uml`` also on vcan0 in UML).
Everything a check reads is in the run's directory: metrics.json (its ``injections`` list,
``hil.injection_report``), nodes/<node>.json (receive counts per message), candump.log, run.mcap.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from hil.bus_run import EXIT_NODE_FAILED



@dataclass
class RunResult:
    returncode: int
    out: Path
    stderr: str

    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())

    def injection(self, spec: str) -> dict:
        return next(e for e in self.metrics()["injections"] if e["spec"] == spec)

    def counts(self, node: str, message: str, kind: str) -> int:
        """How many frames of ``message`` node ``node`` rejected as ``kind`` (its nodes/*.json)."""
        total = 0
        for path in sorted(self.out.glob(f"nodes/{node}*.json")):
            if path.name.startswith(f"{node}.") or path.name == f"{node}.json":
                data = json.loads(path.read_text())
                total += (data.get("e2e_by_message") or {}).get(message, {}).get(kind, 0)
        return total


Check = Callable[[RunResult, str], list[str]]  # (run, the case's spec) -> what went wrong


def rejected(message: str, kind: str, nodes: tuple[str, ...]) -> Check:
    return counted(message, (kind,), nodes)


def counted(message: str, kinds: tuple[str, ...], nodes: tuple[str, ...]) -> Check:
    """Each node counted at least one of ``kinds`` on ``message``."""
    def check(run: RunResult, spec: str) -> list[str]:
        return [f"{node} counted no {' or '.join(kinds)} on {message}" for node in nodes
                if not any(run.counts(node, message, kind) for kind in kinds)]
    return check


def no_false_alarm(leak: str | None = None) -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        entry = run.injection(spec)
        wrong = [c for c in entry["isolated"] if c != leak]
        problems = [f"isolated {', '.join(wrong)}"] if wrong else []
        if not entry["within_bounds"]:
            problems.append("control left its bounds")
        return problems
    return check


def stalls_at_most(n: int) -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        stalls = run.metrics().get("stalls")
        return [] if stalls is not None and stalls <= n else [f"{stalls} stalls (at most {n} expected)"]
    return check


def no_command_waited_out() -> Check:
    """No corner waited out its command window (``ecu.corner_process.COMMAND_WAIT_S``, half the plant's
    stall timeout): every cycle it stepped had the supervisor's command, or its NO_COMMAND, in time."""
    def check(run: RunResult, spec: str) -> list[str]:
        problems = []
        for path in sorted(run.out.glob("nodes/ECU_*.json")):
            waited = (json.loads(path.read_text()).get("lockstep_inputs_missing") or {}).get("SUP_CMD_wait_timed_out")
            if waited:
                problems.append(f"{path.stem} waited out the supervisor's command {waited} time(s)")
        return problems
    return check


def completed() -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        summary = run.out / "nodes" / "PLANT.json"
        data = json.loads(summary.read_text()) if summary.exists() else {}
        return [] if data.get("completed") else ["the plant did not complete the run"]
    return check


def reaction(text: str) -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        return [] if any(text in r for r in run.injection(spec)["reactions"]) else [f"no reaction {text!r}"]
    return check


def detected(*nodes: str, what: str = "") -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        found = run.injection(spec)["detected_by"]
        return [f"{n} did not detect it{' (' + what + ')' if what else ''}" for n in nodes
                if n not in found or what not in found[n]]
    return check


def failure_recorded(node: str) -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        nodes = [f["node"] for f in run.metrics()["node_failures"]]
        return [] if node in nodes else [f"no death of {node} in node_failures ({nodes})"]
    return check


def heard_again() -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        entry = run.injection(spec)
        return [] if entry.get("heard_again_s") is not None else ["not heard again"]
    return check


def isolated(corner: str) -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        got = run.metrics()["isolated_corner"]
        return [] if got == corner else [f"isolated {got}, not {corner}"]
    return check


def files_readable(last_frame_after_s: float | None = None) -> Check:
    def check(run: RunResult, spec: str) -> list[str]:
        from mcap.reader import make_reader

        from hil.candump_log import read_log

        problems = []
        for name in ("metrics.json", "report.md", "candump.log", "run.mcap"):
            if not (run.out / name).is_file():
                problems.append(f"no {name}")
        if problems:
            return problems
        with open(run.out / "candump.log") as handle:
            frames = list(read_log(handle, "candump.log"))
        with open(run.out / "run.mcap", "rb") as handle:
            raw = sum(1 for _, channel, _ in make_reader(handle).iter_messages() if channel.topic == "/can/raw")
        if raw != len(frames):
            problems.append(f"run.mcap holds {raw} raw frames, candump.log {len(frames)}")
        if last_frame_after_s is not None and frames:
            span = frames[-1].timestamp_s - frames[0].timestamp_s
            if span < last_frame_after_s:
                problems.append(f"candump.log ends {span:.2f} s into the run (expected after {last_frame_after_s:g} s)")
        return problems
    return check


@dataclass(frozen=True)
class Case:
    spec: str
    expect: str
    checks: tuple[Check, ...]


@dataclass(frozen=True)
class MatrixRun:
    name: str
    scenario: tuple[str, ...]
    cases: tuple[Case, ...]
    exit_code: int = 0
    # also run on vcan0 inside User-Mode Linux by CI (a representative subset, CI's time in mind: the
    # receive checks, a process death with the files after it, and a corner restarted before a leak)
    uml: bool = False
    run_checks: tuple[Check, ...] = ()


CORNERS_AND_SUPERVISOR = ("ECU_FL", "ECU_FR", "ECU_RL", "ECU_RR", "SUPERVISOR")
FAULT_FREE = ("--road", "T2", "--fault-corner", "none")


def matrix() -> list[MatrixRun]:
    ok = no_false_alarm()
    return [
        MatrixRun("sender-e2e", (*FAULT_FREE, "--duration", "3.5"), (
            Case("crc:ECU_FR_OUT@0.5+0.05", "rejected and counted by the plant and the supervisor; the plant "
                 "stalls once on FR and runs its damper at 0 A until FR is heard again; no false alarm",
                 (rejected("ECU_FR_OUT", "crc_errors", ("PLANT", "SUPERVISOR")), ok)),
            Case("dlc:ECU_RR_OUT:8@1.0+0.05", "an 8-byte frame (the DBC says 6): a length error at every "
                 "receiver, not an unknown ID; no false alarm",
                 (rejected("ECU_RR_OUT", "length_errors", ("PLANT", "SUPERVISOR", "ECU_FL")), ok)),
            Case("range:ECU_RL_OUT:CurrentSetpoint=2047@1.5+0.05", "6.141 A, above the DBC's 6 A: a range "
                 "error at every receiver, never applied (max current stays <= 6 A)",
                 (rejected("ECU_RL_OUT", "range_errors", ("PLANT", "SUPERVISOR")), ok)),
            Case("skip:SUP_CMD:5@2.0+0.1", "a command naming a future cycle: wrong sequence at every corner, "
                 "not used; the corners run nominal without it",
                 (rejected("SUP_CMD", "wrong_sequence", ("ECU_FL", "ECU_RR")), ok)),
            Case("repeat:SUP_CMD@2.5+0.1", "a stuck command (the same frame again): repeated at every corner, "
                 "not used", (rejected("SUP_CMD", "repeated", ("ECU_FL", "ECU_FR")), ok)),
            Case("crc:HB_ECU_FL@3.0+0.3", "damaged heartbeats: counted by the partners; nothing else changes",
                 (rejected("HB_ECU_FL", "crc_errors", ("PLANT", "SUPERVISOR")), ok)),
        ), uml=True, run_checks=(completed(), stalls_at_most(4))),
        MatrixRun("sender-timing", (*FAULT_FREE, "--duration", "3"), (
            Case("drop:SUP_CMD:0.5@0.5+0.3", "half the commands never sent: the corners run those cycles "
                 "without one; the plant never stalls (it does not wait for the supervisor)", (ok,)),
            Case("delay:SUP_CMD:20@1.2+0.3", "commands 20 ms late: the corners wait for them (lockstep), the "
                 "run goes on", (ok,)),
            Case("drop:HB_ECU_RR:1@2.0+0.4", "heartbeats missing: the next one is a wrong sequence at the "
                 "partners, then taken back (or, if the gap outlasted the 1 s timeout on a slow run, taken back "
                 "at once as a resynchronisation)",
                 (counted("HB_ECU_RR", ("wrong_sequence", "resyncs"), ("SUPERVISOR",)), ok)),
        ), run_checks=(completed(), stalls_at_most(0))),
        MatrixRun("injector", (*FAULT_FREE, "--duration", "3"), (
            Case("flood:0x000:2000@0.5+0.5", "2 000 frames/s of the highest-priority ID: foreign frames, the "
                 "lockstep bench does not stall", (ok,)),
            Case("masquerade:ECU_FL_OUT:CurrentSetpoint=6@1.5+0.3", "forged setpoints with a valid CRC and the "
                 "next counter, each ahead of the genuine frame: every receiver takes them and rejects the "
                 "genuine ones as repeated. Out of reach without secure onboard communication (SecOC)",
                 (rejected("ECU_FL_OUT", "repeated", ("PLANT", "SUPERVISOR")),)),
            Case("flood:0x111:500@2.2+0.3", "500 frames/s on ECU_FL_OUT's ID, 8 zero bytes: length errors at "
                 "the receivers; while they outnumber the genuine frames, ECU_FL_OUT's E2E state is INVALID at "
                 "the plant and the supervisor (its intact frames not used): FL at 0 A at every node, the plant "
                 "does not wait for it (no stall), no false alarm",
                 (rejected("ECU_FL_OUT", "length_errors", ("PLANT", "SUPERVISOR")),
                  counted("ECU_FL_OUT", ("invalid_entries",), ("PLANT", "SUPERVISOR")), ok)),
        ), run_checks=(completed(), stalls_at_most(0))),
        # 8 s: a restarted corner is heard again once its process has started (about 2 s of wall
        # time on this machine, during which the plant runs on without it; 4 s was too short on a
        # loaded machine)
        MatrixRun("corner-death", (*FAULT_FREE, "--duration", "8"), (
            Case("kill:ECU_RL@1.0", "recorded in node_failures; the plant stalls once, runs RL at 0 A; every "
                 "partner reports RL timed out; no false alarm (every FDI takes RL at 0 A)",
                 (failure_recorded("ECU_RL"), detected("PLANT", "SUPERVISOR", what="timed out"), ok)),
            Case("restart:ECU_RL@1.2", "RL joins again and is heard again; no false alarm", (heard_again(), ok)),
            Case("stop:ECU_FR@7.0+0.3", "frozen 0.3 s (< the plant's 1 s stall timeout): transparent",
                 (ok,)),
        ), exit_code=EXIT_NODE_FAILED, run_checks=(completed(), stalls_at_most(1))),
        MatrixRun("supervisor-death", (*FAULT_FREE, "--duration", "3"), (
            Case("kill:SUPERVISOR@1.0", "the corners go DEGRADED and run their nominal law; the run completes",
                 (failure_recorded("SUPERVISOR"), reaction("NodeState RUNNING -> DEGRADED"), ok)),
        ), exit_code=EXIT_NODE_FAILED, run_checks=(completed(), stalls_at_most(0))),
        MatrixRun("freeze", (*FAULT_FREE, "--duration", "4"), (
            Case("stop:ECU_RR@1.0+1.5", "frozen 1.5 s: one stall, RR at 0 A, heard again after SIGCONT",
                 (heard_again(), ok)),
            Case("stop:SUPERVISOR@3.0+0.4", "the supervisor frozen 0.4 s: the run goes on", (ok,)),
        ), run_checks=(completed(), stalls_at_most(1))),
        MatrixRun("logger-death", (*FAULT_FREE, "--duration", "3"), (
            Case("kill:LOGGER@1.5", "recorded; the run completes; candump.log, written through, ends at the "
                 "kill; run.mcap rebuilt from it; metrics and report written",
                 (failure_recorded("LOGGER"), files_readable(last_frame_after_s=1.0))),
        ), exit_code=EXIT_NODE_FAILED, uml=True, run_checks=(completed(),)),
        MatrixRun("plant-death", (*FAULT_FREE, "--duration", "3"), (
            Case("kill:PLANT@1.0", "the run ends cleanly: metrics, report, log, MCAP written; the corners "
                 "fall back to PASSIVE_FALLBACK (0 A) and say so in their heartbeats (DEGRADED)",
                 (failure_recorded("PLANT"), files_readable(), reaction("HB_ECU_FL.NodeState RUNNING -> DEGRADED"))),
        ), exit_code=EXIT_NODE_FAILED),
        MatrixRun("leak-and-restart", ("--road", "T2", "--fault-corner", "FL", "--alpha", "0.2",
                                       "--fault-time", "1.5", "--duration", "8"), (
            Case("kill:ECU_RR@0.5", "an RR restart before the FL leak: no false alarm", (no_false_alarm("FL"),)),
            Case("restart:ECU_RR@0.7", "RR heard again", (heard_again(), no_false_alarm("FL"))),
            # counted by the nodes that are surely up: the restarted RR's start-up is wall-clock
            # time (heard again between 2.65 and 3.5 s simulated in four host runs, the later the
            # faster the run; a window at 2.6 s once closed 0.01 s before it was back; in UML at
            # 3.77 s, hence the 8 s run)
            Case("crc:PLANT_SENSORS_RR@2.6+0.05", "damaged sensor frames after the isolation: rejected by the "
                 "nodes that ran through, the isolation stays FL",
                 (rejected("PLANT_SENSORS_RR", "crc_errors", ("ECU_FL", "ECU_FR", "ECU_RL", "SUPERVISOR")),
                  no_false_alarm("FL"))),
        ), exit_code=EXIT_NODE_FAILED, uml=True, run_checks=(isolated("FL"), completed())),
        MatrixRun("sensor-frames", (*FAULT_FREE, "--duration", "3.5"), (
            Case("crc:PLANT_SENSORS_FL@0.5+0.05", "damaged sensor frames: rejected by every receiver; no corner "
                 "can compute those cycles (each needs all four), so each answers them with 0 A "
                 "(PASSIVE_FALLBACK, the cycle's counter) and the supervisor with SUP_CMD NO_COMMAND; the plant "
                 "does not stall",
                 (rejected("PLANT_SENSORS_FL", "crc_errors", CORNERS_AND_SUPERVISOR),
                  reaction("CornerMode NOMINAL -> PASSIVE_FALLBACK"), reaction("FtcState MONITORING -> NO_COMMAND"),
                  ok)),
            Case("flood:0x101:1000@1.2+0.3", "1 000 bad-CRC frames/s on PLANT_SENSORS_FL's ID (the issue's flood, "
                 "which had stalled the bench 11 times and isolated RL): rejected and counted; while the damaged "
                 "frames outnumber the genuine ones PLANT_SENSORS_FL's E2E state is INVALID at every receiver "
                 "(intact frames not used, counted), so the corners answer those cycles with 0 A and the "
                 "supervisor with NO_COMMAND, no stall; a receiver that has had no intact frame for the E2E "
                 "timeout takes the next one as at start (it may differ from the others: no corner waits out "
                 "its command window then); VALID again after the flood; no false alarm",
                 (rejected("PLANT_SENSORS_FL", "crc_errors", CORNERS_AND_SUPERVISOR),
                  counted("PLANT_SENSORS_FL", ("invalid_entries",), CORNERS_AND_SUPERVISOR), ok)),
            Case("skip:PLANT_SYNC:3@2.2+0.05", "a cycle marker 3 ahead: wrong sequence at every node, not "
                 "believed; the bench recovers (after one stall the plant runs the corners at 0 A until it hears them "
                 "again: 11 cycles on this machine; the last case of its run)",
                 (rejected("PLANT_SYNC", "wrong_sequence", ("ECU_FL", "SUPERVISOR")), ok)),
        ), run_checks=(completed(), stalls_at_most(1), no_command_waited_out())),  # (the markers' skip may stall once)
    ]


def run_case_set(run: MatrixRun, bus: str | None, out: Path, timeout_s: float = 900.0) -> RunResult:
    command = [sys.executable, "-m", "hil.cli", "run", *run.scenario, *(f"--inject={c.spec}" for c in run.cases),
               "--out", str(out), *(["--bus", bus] if bus else [])]
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
    return RunResult(done.returncode, out, done.stderr)


def judge(run: MatrixRun, result: RunResult) -> dict[str, list[str]]:
    """Per case (and ``run`` for the run's own checks), what went wrong; empty lists = as expected."""
    problems = {"run": []}
    if result.returncode != run.exit_code:
        problems["run"].append(f"exit {result.returncode}, expected {run.exit_code}: "
                               f"{result.stderr.strip().splitlines()[-1] if result.stderr.strip() else ''}")
    if not (result.out / "metrics.json").exists():
        problems["run"].append("no metrics.json")
        return problems
    for check in run.run_checks:
        problems["run"] += check(result, "")
    for case in run.cases:
        try:
            problems[case.spec] = [p for check in case.checks for p in check(result, case.spec)]
        except (KeyError, StopIteration, ValueError) as exc:
            problems[case.spec] = [f"cannot check: {exc!r}"]
    return problems


def shown(result: RunResult, spec: str) -> str:
    """What the run showed for one case, in a few words (README table)."""
    entry = result.injection(spec)
    parts = []
    if entry["detected_by"]:
        parts.append("detected by " + ", ".join(sorted(entry["detected_by"])))
    if entry.get("heard_again_s") is not None:
        parts.append(f"heard again at {entry['heard_again_s']:g} s")
    if entry["isolated"]:
        parts.append("isolated " + ", ".join(entry["isolated"]))
    states = [r for r in entry["reactions"] if "CornerMode" in r or "FtcState" in r or "DEGRADED" in r]
    if states:
        parts.append(states[0])
    return "; ".join(parts) or "no reaction on the bus"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bus", default=None)
    parser.add_argument("--out", default=None, metavar="DIR")
    parser.add_argument("--run", action="append", default=[], metavar="NAME")
    args = parser.parse_args(argv)
    runs = [r for r in matrix() if not args.run or r.name in args.run]
    unknown = set(args.run) - {r.name for r in matrix()}
    if unknown:
        parser.error(f"unknown run {sorted(unknown)[0]!r}; expected one of {', '.join(r.name for r in matrix())}")
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fault-matrix-"))
    base.mkdir(parents=True, exist_ok=True)
    failed = 0
    print("| run | injection | expected | shown | as expected |\n| --- | --- | --- | --- | --- |")
    for run in runs:
        result = run_case_set(run, args.bus, base / run.name)
        problems = judge(run, result)
        stats = (f"exit {result.returncode}, {result.metrics().get('stalls')} stalls"
                 if (result.out / "metrics.json").exists() else f"exit {result.returncode}")
        for case in run.cases:
            bad = problems.get(case.spec, []) + problems["run"]
            failed += bool(bad)
            try:
                seen = shown(result, case.spec)
            except (OSError, KeyError, StopIteration, ValueError):
                seen = "-"
            print(f"| {run.name} ({stats}) | `{case.spec}` | {case.expect} | {seen} | "
                  f"{'yes' if not bad else 'NO: ' + '; '.join(bad)} |", flush=True)
    print(f"\n{sum(len(r.cases) for r in runs)} cases, {failed} not as expected; runs in {base}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
