"""``hil``: the bench's command line.

    hil run --road ... [--bus SPEC] [--mode {lockstep,realtime}] --out DIR
                                                        one scenario on the bus: plant + five ECU processes
    hil run --in-process --road ... --controller {passive,lpv,ftc} --out DIR
                                                        one scenario, plant + ECU steps in one process
    hil log --bus SPEC --out DIR [--time {wall,sim}]    record the bus: candump.log + run.mcap
    hil analyze LOG [--dbc PATH] [--out DIR] [--bitrate B]  metrics and plots from a candump log or run.mcap
                                                        (or a run's directory: its candump.log, else run.mcap)
    hil paper --in-process [--out DIR]                  the paper's T1/T2 study, table and figures
    hil sweep SPEC --out DIR [--scheduler ADDR] [--workers N]  many scenarios in process on Dask
    hil busload [--dbc PATH] [--bitrate 500000] [LOG]   bus load from the DBC schedule or a log (as analyze's)
    hil bus serve [--port N]                            run an embedded bus in the foreground
    hil bus start | stop | status                       a background embedded bus for separately started nodes

Every bad input ends in one line on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import os
import signal
import shutil
import sys
import time

import json
from pathlib import Path

import numpy as np

from dbc.bus import BusError, open_bus, parse_bus_spec
from dbc.codec import CanCodec, CodecError
from dbc.injection import InjectionError, parse_injections
from dbc.node_runtime import NODES, add_timeout_scale_argument
from dbc.embedded_bus import (EmbeddedBusDown, EmbeddedBusProcess, default_state_file, health_check,
                              read_state, remove_state, serve)
from ecu.calibration import CalibrationError, load_calibration
from ecu.fdi_calibration import FdiCalibrationError, load_isolation_settings
from ecu.lpv_controller import ControllerFileError
from ecu.supervisor_ecu import ALLOCATIONS
from hil import busload
from hil.bus_logger import McapFormatError, main as log_main
from hil.bus_run import EXIT_USAGE, BenchError, bench_bus_for_run, run_bench
from hil.candump_log import LogFormatError
from hil.log_analysis import LogContentError, analyze_file, format_report, read_log_file, write_plots
from hil.paper import format_table, run_study, study_duration_s, write_study
from hil.progress import Progress
from hil.reference import in_process_run, passive_reference
from hil.sweep import SweepError, run_sweep
from plant_sim import dynamics
from plant_sim.cli import add_scenario_arguments, simulation_from_args
from plant_sim.leak_fault import FaultError
from plant_sim.roads import RoadError
from plant_sim.simulation import SimulationError
from plant_sim.trace_csv import write_trace_csv
from plant_sim.vehicle_parameters import ParameterError

PROG = "hil"


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _cmd_busload(args) -> int:
    if args.bitrate <= 0:
        raise UsageError(f"--bitrate must be > 0, got {args.bitrate}")
    codec = CanCodec(args.dbc)
    if args.log is None:
        print("\n\n".join(busload.format_report(*busload.schedule_load(codec, args.bitrate, network))
                           for network in codec.networks()))
        return 0
    path = _log_path(args.log)
    try:
        frames, _ = read_log_file(path)
        reports = busload.measured_load_per_channel(frames, codec, args.bitrate, source=str(path))
    except UnicodeDecodeError:
        raise UsageError(f"{path} is neither a text candump log nor an MCAP file") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print("\n\n".join(busload.format_report(report) for report in reports))
    return 0


def _output_dir(path: str) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {path} exists and is not a directory")
    if not out.parent.is_dir():
        raise UsageError(f"--out {path}: parent directory {out.parent} does not exist")
    out.mkdir(exist_ok=True)
    return out


def _write_json(path: Path, data) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _cmd_run(args) -> int:
    sim = simulation_from_args(args)
    try:
        parse_injections(args.inject, CanCodec(), NODES)
    except InjectionError as exc:
        raise UsageError(str(exc)) from None
    if args.inject and args.in_process:
        raise UsageError("--inject acts on the bus and its nodes: not with --in-process")
    if args.ecu_impl == "c" and (args.in_process or args.float_law):
        raise UsageError("--ecu-impl c runs the generated C corner ECUs on the bus: not with "
                         + ("--in-process" if args.in_process else "--float (the Python float reference)"))
    if args.ecu_impl == "c" and shutil.which("gcc") is None:
        raise UsageError("--ecu-impl c needs gcc to build the generated C (apt-get install gcc)")
    if not args.in_process:
        return _run_over_bus(args, sim)
    out = _output_dir(args.out)
    with Progress(sim.duration_s, "hil run (in process)") as progress:
        result, data = in_process_run(sim, args.controller, args.allocation, progress.update_to)
    names = dynamics.output_names()
    keep = ["heave_m", "roll_rad", "pitch_rad", "heave_acc_mps2"] + [
        f"{p}_{c}{u}" for p, u in (("current", "_a"), ("force", "_n"), ("fdelta", "_n"), ("tyre_force", "_n"))
        for c in ("fl", "fr", "rl", "rr")]
    columns = {n: result.table[:, names.index(n)] for n in keep}
    for i, c in enumerate(("fl", "fr", "rl", "rr")):
        columns[f"fault_estimate_{c}_n"] = result.fault_estimates_n[:, i]
        columns[f"compensation_force_{c}_n"] = result.compensation_forces_n[:, i]
        columns[f"residual_{c}"] = result.residuals[:, i]
    write_trace_csv(str(out / "trace.csv"), np.arange(sim.n_periods + 1) * sim.ecu_period_s, columns)
    _write_json(out / "metrics.json", data)
    iso = (f"{data['isolated_corner']} at {data['isolation_time_s']:.3f} s" if data["isolated_corner"] else "none")
    print(f"{args.controller} on {sim.road.name}, {sim.duration_s:g} s: {data['verdict']}; roll RMS "
          f"{data['roll_rms_rad']:.5g} rad, heave acc RMS {data['heave_acc_rms_mps2']:.4g} m/s^2, isolated {iso}, "
          f"{sim.duration_s / data['wall_s']:.3g}x real time -> {out}/metrics.json")
    return 0


def _run_over_bus(args, sim) -> int:
    if args.mode not in ("lockstep", "realtime"):
        raise UsageError(f"--mode must be lockstep or realtime, got {args.mode!r}")
    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0 s, got {args.timeout}")
    try:
        spec = parse_bus_spec(args.bus or "auto")
        if spec.interface != "embedded":  # (an embedded bus is started by the run if none is given)
            open_bus(spec).shutdown()
            bench_spec = args.bench_bus or bench_bus_for_run(str(spec) if spec.interface else "config")
            open_bus(bench_spec).shutdown()
    except BusError as exc:
        raise UsageError(str(exc)) from None
    out = _output_dir(args.out)
    settings = {"controller": args.controller, "allocation": args.allocation, "road": sim.road.name,
                "duration_s": sim.duration_s, "speed_kmh": args.speed, "fault_corner": sim.fault.corner,
                "alpha": sim.fault.alpha, "fault_time_s": sim.fault.onset_s, "seed": args.seed,
                "plant_param": " ".join(args.plant_param), "mode": args.mode, "float_law": args.float_law,
                "ecu_impl": args.ecu_impl}
    calibration, codec = load_calibration(), CanCodec()
    reference = passive_reference(sim, calibration, codec, load_isolation_settings())
    try:
        code, data = run_bench(args, out, settings, reference)
    except (BenchError, BusError) as exc:
        raise UsageError(str(exc)) from None
    iso = (f"{data['isolated_corner']} at {data['isolation_time_s']:.3f} s" if data["isolated_corner"] else "none")
    rtf = f"{data['rtf']:.2f}x real time" if data.get("rtf") else "rtf n/a"
    print(f"{args.controller} on {sim.road.name} over {data.get('bus', args.bus or 'auto')} ({args.mode}): "
          f"{data['verdict']}; roll RMS {data['roll_rms_rad']:.5g} rad, isolated {iso}, "
          f"{data['frames_logged']} frames logged ({data['frames_lost']} lost), E2E errors {data['e2e_errors']}, "
          f"bus load {data['bus_load_percent']:.1f} %, {rtf} -> {out}/")
    return code


def _cmd_log(args) -> int:
    if args.time not in ("sim", "wall"):
        raise UsageError(f"--time must be sim or wall, got {args.time!r}")
    out = _output_dir(args.out)
    args.out = str(out)
    try:
        return log_main(args)
    except BusError as exc:
        raise UsageError(str(exc)) from None


def _log_path(text: str) -> Path:
    """A log file, or a run's output directory (``hil run --out``, ``hil log --out``): its
    candump.log, else its run.mcap."""
    path = Path(text)
    if path.is_dir():
        for name in ("candump.log", "run.mcap"):
            if (path / name).is_file():
                return path / name
        raise UsageError(f"{text} is a directory without candump.log or run.mcap")
    if not path.is_file():
        raise UsageError(f"{text}: no such file")
    return path


def _cmd_analyze(args) -> int:
    codec = CanCodec(args.dbc) if args.dbc else CanCodec()
    path = _log_path(args.log)
    if args.bitrate <= 0:
        raise UsageError(f"--bitrate must be > 0, got {args.bitrate}")
    try:
        decoded, data = analyze_file(path, codec, args.bitrate)
    except UnicodeDecodeError:
        raise UsageError(f"{args.log} is not a text candump log") from None
    partial = (" (an unfinished MCAP file, read up to its last complete chunk)" if decoded.mcap_complete is False
               else "")
    print(f"{path}: {decoded.frames} frames on {', '.join(sorted(decoded.channels)) or '-'}{partial}; "
          f"{decoded.unknown_ids} with IDs not in the DBC, {decoded.skipped_other} FD/remote/error frames skipped")
    for key in ("roll_rms_rad", "pitch_rms_rad", "heave_acc_rms_mps2", "isolated_corner", "isolation_time_s",
                "false_alarms", "fault_estimate_rel_rms_error", "max_current_a", "e2e_errors", "bus_load_percent"):
        value = data[key]
        print(f"  {key:<32}{value:.6g}" if isinstance(value, float) else f"  {key:<32}{value}")
    if args.out:
        out = _output_dir(args.out)
        plots = write_plots(decoded, out, codec, data) if decoded.series else []
        _write_json(out / "metrics.json", data)
        (out / "report.md").write_text(format_report(data, {"log": str(path)}, plots))
        print(f"wrote {out}/metrics.json, report.md and {len(plots)} plots")
    return 0


def _cmd_paper(args) -> int:
    if not args.in_process:
        raise UsageError("hil paper over the bus is not available yet; add --in-process")
    out = _output_dir(args.out)
    with Progress(study_duration_s(), "hil paper (in process)") as progress:
        results, tables = run_study(load_calibration(), CanCodec(), load_isolation_settings(),
                                    progress=progress.update_to)
    print(format_table(results))
    for path in write_study(out, results, tables):
        print(f"wrote {path}")
    return 0


def _cmd_sweep(args) -> int:
    if args.scheduler and args.workers is not None:
        raise UsageError("--workers sizes the local cluster: not with --scheduler (the cluster has its own workers)")
    workers = args.workers if args.workers is not None else os.cpu_count() or 1
    return run_sweep(args.spec, Path(args.out), args.scheduler, workers)


def _cmd_bus_serve(args) -> int:
    return serve(args.port, None)


def _cmd_bus_start(args) -> int:
    state_file = default_state_file()
    state = read_state(state_file)
    if state is not None and health_check(state["url"]):
        print(f"embedded bus already running at {state['url']} (pid {state['pid']})")
        return 0
    server = EmbeddedBusProcess(args.port, state_file=state_file, detach=True)
    for stream in (server.process.stdout, server.process.stderr):
        stream.close()
    print(f"embedded bus running at {server.url} (pid {server.pid}); stop it with 'hil bus stop'")
    return 0


def _cmd_bus_stop(args) -> int:
    state_file = default_state_file()
    state = read_state(state_file)
    if state is None:
        print("no embedded bus is running")
        return 0
    os.kill(state["pid"], signal.SIGTERM)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and read_state(state_file) is not None:
        time.sleep(0.05)
    if read_state(state_file) is not None:
        os.kill(state["pid"], signal.SIGKILL)
        remove_state(state_file, state["pid"])
    print(f"embedded bus at {state['url']} stopped")
    return 0


def _cmd_bus_status(args) -> int:
    state = read_state(default_state_file())
    if state is None:
        print("no embedded bus is running")
        return 1
    healthy = health_check(state["url"])
    print(f"embedded bus at {state['url']} (pid {state['pid']}): "
          f"{'serving' if healthy else 'NOT answering'}")
    return 0 if healthy else 1


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="HIL bench of the fault-tolerant suspension")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run one scenario (plant + ECUs)")
    add_scenario_arguments(run)
    run.add_argument("--controller", choices=("passive", "lpv", "ftc"), default="ftc",
                     help="passive (0 A), lpv (no FTC) or ftc (LPV + FDI + compensation); default ftc")
    run.add_argument("--allocation", choices=ALLOCATIONS, default="paper",
                     help="compensation: eq. (25) on the healthy dampers (paper, default), bounded "
                          "least squares over all four (constrained), or the chassis law: body-motion "
                          "control + leak compensation over all four, every cycle (chassis)")
    run.add_argument("--in-process", action="store_true", help="step plant and ECUs in this process")
    run.add_argument("--bus", default=None,
                     help="over the bus: auto, embedded[:PORT], socketcan:vcan0, config (python-can's configuration), "
                          "...; default: config if it names an interface, else auto (a private embedded bus "
                          "where vcan0 is absent)")
    run.add_argument("--bench-bus", default=None,
                     help="over the bus: the bench network's bus (truth frames); default: derived from --bus "
                          "(vcan0 -> vcan1, embedded -> the same hub's /bench)")
    run.add_argument("--mode", default="lockstep", help="over the bus: lockstep (default) or realtime")
    run.add_argument("--float", dest="float_law", action="store_true", help="corners run the float LPV law")
    run.add_argument("--ecu-impl", choices=("python", "c"), default="python",
                     help="over the bus: the ECUs' steps in Python (default) or the generated C "
                          "(ecu-corner --impl c, ecu-supervisor --impl c)")
    run.add_argument("--timeout", type=float, default=900.0, metavar="S", help="give up after S of wall clock")
    add_timeout_scale_argument(run)  # over the bus: passed to every node
    run.add_argument("--inject", action="append", default=[], metavar="SPEC",
                     help="over the bus: a fault injected at simulation time T, KIND:ARGUMENTS@T[+DUR] "
                          "(crc, repeat, skip, dlc, range, drop, delay, masquerade, flood, kill, restart, stop; "
                          "see README); repeatable")
    run.add_argument("--out", required=True, metavar="DIR", help="output directory")
    run.set_defaults(handler=_cmd_run)
    log = sub.add_parser("log", help="record the bus to DIR/candump.log and DIR/run.mcap until Ctrl-C")
    log.add_argument("--bus", default=None, help="bus spec (default: python-can configuration)")
    log.add_argument("--bench-bus", default=None,
                     help="bus spec of the bench network (truth frames); default: derived from --bus")
    log.add_argument("--out", required=True, metavar="DIR")
    log.add_argument("--time", default="wall", help="timestamps: wall (default) or sim (lockstep cycles)")
    log.add_argument("--dbc", default=None, help="DBC for the MCAP channels (default: the project's)")
    log.add_argument("--settings", default=None, help="JSON object stored as the MCAP's run metadata")
    log.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)
    log.add_argument("--summary", default=None, help=argparse.SUPPRESS)
    log.set_defaults(handler=_cmd_log)
    sweep = sub.add_parser("sweep", help="many scenarios in process on Dask: a grid or random draws from a TOML SPEC")
    sweep.add_argument("spec", metavar="SPEC", help="TOML file: [grid] lists per hil run option, or [random] n, seed, "
                       "ranges/choices (README: Sweeps)")
    sweep.add_argument("--out", required=True, metavar="DIR", help="results.csv, summary.md and figures (resumed if there)")
    sweep.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="a running Dask scheduler, tcp://HOST:PORT (default: a local cluster on 127.0.0.1)")
    sweep.add_argument("--workers", type=int, default=None, metavar="N",
                       help="worker processes of the local cluster (default: one per CPU; not with --scheduler)")
    sweep.set_defaults(handler=_cmd_sweep)
    analyze = sub.add_parser("analyze", help="decode a candump log, recompute the run's metrics and plots")
    analyze.add_argument("log", help="candump -L / -l log (ours or can-utils'), or an MCAP file of hil log "
                         "(also one whose logger was killed: read up to its last complete chunk), or a run's "
                         "directory (its candump.log, else its run.mcap)")
    analyze.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    analyze.add_argument("--out", default=None, metavar="DIR", help="write metrics.json, report.md, plots here")
    analyze.add_argument("--bitrate", type=int, default=busload.DEFAULT_BITRATE,
                         help="bit/s of the bus, for the bus load (default 500000)")
    analyze.set_defaults(handler=_cmd_analyze)
    paper = sub.add_parser("paper", help="the paper's T1/T2 study: table, paper.json, figures")
    paper.add_argument("--in-process", action="store_true", help="step plant and ECUs in this process")
    paper.add_argument("--out", default="paper_out", metavar="DIR", help="output directory (default paper_out)")
    paper.set_defaults(handler=_cmd_paper)

    load = sub.add_parser("busload", help="bus load from the DBC schedule or a candump log")
    load.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    load.add_argument("--bitrate", type=int, default=busload.DEFAULT_BITRATE, help="bit/s (default 500000)")
    load.add_argument("log", nargs="?", default=None,
                      help="candump -L log, MCAP file of hil log, or a run's directory to measure")
    load.set_defaults(handler=_cmd_busload)

    bus = sub.add_parser("bus", help="the embedded bus (for kernels without vcan)")
    bus_sub = bus.add_subparsers(dest="bus_command", required=True, parser_class=_Parser)
    serve_p = bus_sub.add_parser("serve", help="serve in the foreground until Ctrl-C")
    serve_p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: free)")
    serve_p.set_defaults(handler=_cmd_bus_serve)
    start_p = bus_sub.add_parser("start", help="start in the background and record it")
    start_p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: free)")
    start_p.set_defaults(handler=_cmd_bus_start)
    bus_sub.add_parser("stop", help="stop the recorded background bus").set_defaults(handler=_cmd_bus_stop)
    bus_sub.add_parser("status", help="is the recorded bus serving?").set_defaults(handler=_cmd_bus_status)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM: unwinds like Ctrl-C, so that a bus run stops every process it started."""


def _on_sigterm(*_):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        args = build_parser().parse_args(argv)
        return args.handler(args)
    except (UsageError, CodecError, LogFormatError, EmbeddedBusDown, ParameterError, FaultError,
            RoadError, SimulationError, CalibrationError, ControllerFileError, FdiCalibrationError,
            LogContentError, McapFormatError, SweepError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # output piped into head & co.: not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except FileNotFoundError as exc:
        print(f"{PROG}: error: {exc.filename}: no such file", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"{PROG}: error: {exc.filename or ''}: {exc.strerror}", file=sys.stderr)
        return 1
    except Terminated:
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
