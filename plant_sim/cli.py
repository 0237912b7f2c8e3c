"""``plant-sim``: the plant simulator's command line.

``plant-sim simulate`` runs the plant alone, open loop, with one constant current on all dampers
(0 A = passive), and writes a CSV trace. Every bad input ends in one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import can
import numpy as np

from dbc.node_runtime import NodeError, add_timeout_scale_argument
from plant_sim import dynamics
from plant_sim.bench_process import MODES, PlantNode, write_summary
from plant_sim.leak_fault import FaultError, LeakFault
from plant_sim.roads import RoadError, road_from_spec
from plant_sim.simulation import (SENSOR_GROUPS, PlantSimulation, SensorNoise, SimulationError,
                                  run_open_loop)
from plant_sim.trace_csv import write_trace_csv
from plant_sim.vehicle_parameters import ParameterError, parameters_from_overrides

EXIT_USAGE = 2
PROG = "plant-sim"


class UsageError(Exception):
    """Bad command-line input; reported in one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(message)


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """Road, fault and plant flags, shared by every command that runs a scenario."""
    parser.add_argument("--road", required=True,
                        help="T1, T2, iso8608:A..E or csv:PATH (columns t,zr_fl,zr_fr,zr_rl,zr_rr)")
    parser.add_argument("--speed", type=float, default=30.0, metavar="KMH",
                        help="vehicle speed, km/h (default 30)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="run length, s (default: T1 20, T2 6, iso8608 10, csv: to its end)")
    parser.add_argument("--fault-corner", default="none", metavar="{FL,FR,RL,RR,none}",
                        help="leaking damper (default none)")
    parser.add_argument("--alpha", type=float, default=None, metavar="A",
                        help="force fraction the leaking damper still delivers, eq. (7), in [0, 1]")
    parser.add_argument("--fault-time", type=float, default=0.0, metavar="S",
                        help="fault onset, s (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed for random roads and sensor noise")
    parser.add_argument("--plant-param", action="append", default=[], metavar="NAME=VALUE",
                        help="override a true plant parameter (repeatable), e.g. ms_kg=2200")
    parser.add_argument("--sensor-noise", action="append", default=[], metavar="GROUP=STD",
                        help=f"Gaussian sensor noise, GROUP in {', '.join(SENSOR_GROUPS)} (SI units)")


def simulation_from_args(args: argparse.Namespace) -> PlantSimulation:
    """Build the plant of a scenario from parsed flags; raises a *Error with a one-line message."""
    params = parameters_from_overrides(args.plant_param)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise SimulationError(f"--duration must be > 0 s, got {args.duration}")
    corner = args.fault_corner.strip().upper()
    if corner != "NONE" and args.alpha is None:
        raise FaultError("--fault-corner needs --alpha")
    fault = LeakFault.from_cli(corner, 1.0 if args.alpha is None else args.alpha, args.fault_time)
    road = road_from_spec(args.road, args.speed, params.wheelbase_m, args.duration, args.seed)
    noise = {}
    for text in args.sensor_noise:
        group, sep, value = text.partition("=")
        if not sep or group not in SENSOR_GROUPS:
            raise SimulationError(f"--sensor-noise {text!r}: expected GROUP=STD, GROUP in "
                                  f"{', '.join(SENSOR_GROUPS)}")
        try:
            noise[group] = float(value)
        except ValueError:
            raise SimulationError(f"--sensor-noise {text!r}: {value!r} is not a number") from None
    duration = args.duration if args.duration is not None else road.default_duration_s
    return PlantSimulation(road, duration, params=params, fault=fault, noise=SensorNoise(**noise),
                           seed=args.seed)


def _cmd_simulate(args: argparse.Namespace) -> int:
    sim = simulation_from_args(args)
    if not (math.isfinite(args.current) and 0.0 <= args.current <= sim.params.imax_a):
        raise SimulationError(f"--current must be in [0, {sim.params.imax_a}] A, got {args.current}")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise SimulationError(f"output directory {out_dir} does not exist")
    dynamics.warm_up()
    started = time.perf_counter()
    table, sensors = run_open_loop(sim, args.current)
    wall_s = time.perf_counter() - started
    names = dynamics.output_names()
    columns = {name: table[:, i] for i, name in enumerate(names)}
    if sim.noise.enabled:
        # Measured values, as an ECU would see them.
        columns.update({f"meas_{n}": sensors[:, j] for j, n in enumerate(dynamics.sensor_names())})
    t = np.arange(sim.n_periods + 1) * sim.ecu_period_s
    write_trace_csv(args.out, t, columns)
    rms = {name: float(np.sqrt(np.mean(columns[name] ** 2)))
           for name in ("roll_rad", "pitch_rad", "heave_acc_mps2")}
    fault = sim.fault
    fault_text = ("no fault" if fault.corner is None
                  else f"{fault.corner} alpha={fault.alpha:g} from {fault.onset_s:g} s")
    print(f"{sim.road.name}, {sim.duration_s:g} s, {fault_text}, I={args.current:g} A: "
          f"roll RMS {rms['roll_rad']:.6g} rad, pitch RMS {rms['pitch_rad']:.6g} rad, "
          f"heave acc RMS {rms['heave_acc_mps2']:.6g} m/s^2 "
          f"({sim.duration_s / wall_s:.0f}x real time) -> {args.out}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    sim = simulation_from_args(args)
    if args.mode not in MODES:
        raise UsageError(f"--mode must be one of {', '.join(MODES)}, got {args.mode!r}")
    for flag, value in (("--stall-timeout", args.stall_timeout), ("--start-timeout", args.start_timeout)):
        if not (math.isfinite(value) and value >= 0):
            raise UsageError(f"{flag} must be >= 0 s, got {value}")
    if args.summary and not os.path.isdir(os.path.dirname(os.path.abspath(args.summary))):
        raise UsageError(f"--summary: directory of {args.summary} does not exist")
    try:
        node = PlantNode(sim, args.bus, args.mode, args.stall_timeout or 1.0, args.start_timeout, args.progress,
                         args.bench_bus, inject=args.inject, timeout_scale=args.timeout_scale)
    except NodeError as exc:
        raise UsageError(str(exc)) from None
    try:
        summary = node.run()
    except TimeoutError as exc:
        print(f"{PROG} run: {exc}", file=sys.stderr)
        return 4
    except can.CanError as exc:
        print(f"{PROG} run: bus error: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}",
              file=sys.stderr)
        return 3
    finally:
        node.shell.close()
    summary["frames_sent"] = node.shell.frames_sent  # with the closing heartbeat
    if args.summary:
        write_summary(args.summary, summary)
    if summary.get("interrupted"):
        return 130
    print(f"{PROG} run: {summary['cycles']} cycles ({summary['sim_s']:g} s) in {summary['wall_s']:.2f} s "
          f"({summary['rtf']:.2f}x real time), {summary['frames_sent']} frames sent, {summary['stalls']} stalls, "
          f"{summary['deadline_misses']} deadline misses", file=sys.stderr)
    return 0 if summary["completed"] else 130


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="7-DOF semi-active suspension plant (HIL plant model)")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    simulate = sub.add_parser("simulate", help="run the plant open loop, constant current, write a CSV trace")
    add_scenario_arguments(simulate)
    simulate.add_argument("--current", type=float, default=0.0, metavar="A",
                          help="constant damper current on all corners, A (default 0 = passive)")
    simulate.add_argument("--out", required=True, metavar="FILE.csv", help="trace to write")
    simulate.set_defaults(handler=_cmd_simulate)
    run = sub.add_parser("run", help="run the plant as the HIL bench's bus node (time master)")
    add_scenario_arguments(run)
    run.add_argument("--bus", default=None, help="bus spec: socketcan:vcan0, embedded[:PORT], auto")
    run.add_argument("--bench-bus", default=None,
                     help="bus spec of the bench network (truth frames); default: derived from --bus "
                          "(vcan0 -> vcan1, embedded -> the same hub's /bench)")
    run.add_argument("--mode", default="lockstep", help="lockstep (default) or realtime")
    run.add_argument("--stall-timeout", type=float, default=1.0, metavar="S",
                     help="lockstep: longest wall-clock wait for a corner's setpoint (default 1 s; x --timeout-scale)")
    run.add_argument("--start-timeout", type=float, default=0.0, metavar="S",
                     help="give up if the ECUs are not all heard within S (default 0: wait)")
    run.add_argument("--summary", default=None, metavar="FILE.json", help="write the run's counters here")
    run.add_argument("--inject", action="append", default=[], metavar="SPEC",
                     help="a fault injected into this node's own frames, KIND:MSG[:ARG]@T+DUR (dbc.injection; repeatable)")
    run.add_argument("--progress", action="store_true", help="print the simulated time every second")
    add_timeout_scale_argument(run)
    run.set_defaults(handler=_cmd_run)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return args.handler(args)
    except (UsageError, ParameterError, FaultError, RoadError, SimulationError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # output piped into head & co.: not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        if exc.strerror is None:  # bus errors (python-can) carry no errno text
            print(f"{PROG}: bus error: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}",
                  file=sys.stderr)
            return 3
        print(f"{PROG}: error: {exc.filename or ''}: {exc.strerror}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
