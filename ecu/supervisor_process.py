"""``ecu-supervisor``: the supervisor ECU on the bus (a thin shell around
``ecu.supervisor_ecu.supervisor_step``, or with ``--impl c`` its generated C: ``ecu.generated_c``,
the paper's and the constrained allocation).

Each plant cycle k: gather the four sensor frames (alive counter k mod 16) and the corners'
CurrentSetpoints of cycle k-1, step, send SUP_CMD with the cycle's counter; the corners apply it
at cycle k+1. In lockstep it waits (at most ``WAIT_S``) for the setpoints of k-1 of corners that
are present (an output frame within ``PRESENCE_S``); in real time it uses the latest it has. Both
windows are wall-clock time, x ``--timeout-scale`` on a slow host. A cycle whose sensor frames stay
incomplete because one of them was rejected (``ecu.bus_inputs``) is answered after ``SENSOR_WAIT_S``
(or at once when a later cycle's sensors come first) with SUP_CMD NO_COMMAND (CompForce 0, the
isolation so far; counted, ``cycles_without_command``): the FDI and the allocation do not step it,
and a corner that had that cycle's sensors does not wait for a command the supervisor cannot compute.
Started alone it sends nothing but its heartbeat (no command = no compensation at the corners).
"""

from __future__ import annotations

import sys
import time

from dbc.codec import CanCodec
from ecu import generated_c, supervisor_ecu
from ecu.bus_inputs import (SENSOR_MESSAGES, SENSOR_WAIT_S, OUTPUT_MESSAGES, CycleInputs, SensorCycleTracker,
                            previous)
from ecu.calibration import CORNERS, CalibrationError, load_calibration
from ecu.fdi_calibration import FdiCalibrationError, load_isolation_settings
from ecu.corner_ecu import CONTROLLERS, FTC_NO_COMMAND
from dbc.node_runtime import (LOCKSTEP, REALTIME, RUN_IDLE, STATE_DEGRADED, STATE_RUNNING, STATE_WAITING, NodeError,
                              NodeShell, OneLineParser, add_timeout_scale_argument, run_node)

PRESENCE_S = 0.5
WAIT_S = 0.02  # the corners' setpoints of k-1 precede the sensors of k (the plant waited for them)


def parse_args(argv):
    parser = OneLineParser(prog="ecu-supervisor", description=__doc__.splitlines()[0])
    parser.add_argument("--bus", default=None, help="bus spec (socketcan:vcan0, embedded[:PORT], auto)")
    parser.add_argument("--controller", default="ftc", help="passive, lpv or ftc (default ftc; only ftc compensates)")
    parser.add_argument("--allocation", default="paper", help="paper (eq. 25), constrained or chassis (body control + leak)")
    parser.add_argument("--float-fdi", action="store_true", help="float parity FDI (reference) instead of integers")
    parser.add_argument("--impl", default="python", choices=("python", "c"),
                        help="python: the step in Python (default); c: the generated C step (ecu.codegen, built with "
                             "gcc at start; the integer FDI, every allocation)")
    parser.add_argument("--calibration", default=None, help="ECU calibration TOML (default ecu/calibration.toml)")
    parser.add_argument("--summary", default=None, metavar="FILE.json", help="write the node's counters here at exit")
    parser.add_argument("--inject", action="append", default=[], metavar="SPEC",
                        help="a fault injected into this node's own frames, KIND:MSG[:ARG]@T+DUR (dbc.injection; repeatable)")
    add_timeout_scale_argument(parser)
    return parser.parse_args(argv)


class SupervisorNode:
    def __init__(self, args):
        if args.controller not in CONTROLLERS:
            raise NodeError(f"unknown controller {args.controller!r}; expected {', '.join(CONTROLLERS)}")
        if args.allocation not in supervisor_ecu.ALLOCATIONS:
            raise NodeError(f"unknown allocation {args.allocation!r}; expected "
                            f"{', '.join(supervisor_ecu.ALLOCATIONS)}")
        try:
            calibration = load_calibration(args.calibration)
        except CalibrationError as exc:
            raise NodeError(str(exc)) from None
        listen = ("PLANT_SYNC", "VEHICLE_SPEED", *SENSOR_MESSAGES, *OUTPUT_MESSAGES, "HB_PLANT",
                  *(f"HB_ECU_{c}" for c in CORNERS))
        codec = CanCodec()
        try:
            self.config = supervisor_ecu.make_supervisor_config(calibration, codec, load_isolation_settings(),
                                                                args.controller, args.allocation, args.float_fdi)
        except (CalibrationError, FdiCalibrationError) as exc:
            raise NodeError(str(exc)) from None
        self.state = supervisor_ecu.initial_state(self.config)
        self.summary_path = args.summary
        self.c_step = None
        if args.impl == "c":  # build and check the generated C before joining the bus
            try:
                self.c_step = generated_c.CSupervisorStep(self.config, args.calibration)
            except (generated_c.GeneratedCError, ValueError, OSError) as exc:
                raise NodeError(str(exc)) from None
        else:  # compile the integer FDI now, not in the first cycle (the corners would run without commands)
            supervisor_ecu.supervisor_step(self.config, self.state, [0] * 16, [0] * 4, 0.0)
        # join the bus last: frames queued while starting would be answered late
        self.shell = NodeShell("SUPERVISOR", args.bus, codec=codec, listen=listen, inject=args.inject,
                               timeout_scale=args.timeout_scale)
        scale = args.timeout_scale
        self.presence_s, self.wait_s, self.sensor_wait_s = PRESENCE_S * scale, WAIT_S * scale, SENSOR_WAIT_S * scale
        self.shell.extra_summary["impl"] = args.impl
        self.inputs = CycleInputs()
        self.period_s = self.shell.codec.info("PLANT_SYNC").cycle_time_s
        self.now_s = time.monotonic()  # the clock of the loop's pass (``NodeShell.clock_s``)
        self.cycles = 0  # cycles stepped since start (labels the isolation time if no sync is seen)
        self.previous_setpoints = None
        self.sensor_tracker = SensorCycleTracker(self.shell.monitor, self.sensor_wait_s)  # ready / incomplete cycles
        self.isolated_corner_raw = 0  # IsolatedCorner of the last command sent
        self.cycles_without_command = 0

    def _inputs_complete(self, counter: int) -> bool:
        got = self.inputs.setpoints.get(previous(counter), {})
        return all(i in got or not self.shell.message_recent(OUTPUT_MESSAGES[i], self.presence_s, self.now_s)
                   for i in range(4))

    def _step(self, counter: int) -> None:
        _, valid = self.inputs.setpoints_of(previous(counter))
        prev = self.inputs.held_setpoints(counter)
        cycle = self.inputs.sync_cycle if self.inputs.sync_cycle is not None else self.cycles
        t_s = cycle * self.period_s  # labels the isolation time
        if self.c_step is not None:
            c = self.c_step.step(self.inputs.sensor_vector(counter), prev, self.inputs.vehicle_speed_raw)
        else:
            self.state, out = supervisor_ecu.supervisor_step(self.config, self.state,
                                                             self.inputs.sensor_vector(counter), prev, t_s,
                                                             vehicle_speed_raw=self.inputs.vehicle_speed_raw)
            c = out.command
        signals = {"FtcState": c.ftc_state, "IsolatedCorner": c.isolated_corner}
        signals.update({f"CompForce{name}": c.compensation_force_raw[i] for i, name in enumerate(CORNERS)})
        self.shell.send("SUP_CMD", signals, cycle=counter)
        self.isolated_corner_raw = c.isolated_corner
        self.cycles += 1
        self.shell.state = STATE_RUNNING if valid.all() or self.cycles == 1 else STATE_DEGRADED

    def _answer_without_command(self, counter: int, cycle: int, count_rejections: bool = True) -> None:
        """The cycle's sensors will not be complete (one was rejected): SUP_CMD NO_COMMAND for it."""
        self.sensor_tracker.mark_answered(cycle, count_rejections)
        signals = {"FtcState": FTC_NO_COMMAND, "IsolatedCorner": self.isolated_corner_raw}
        signals.update({f"CompForce{name}": 0 for name in CORNERS})
        self.shell.send("SUP_CMD", signals, cycle=counter)
        self.cycles_without_command += 1
        self.shell.extra_summary["cycles_without_command"] = self.cycles_without_command
        self.shell.state = STATE_DEGRADED

    def loop(self) -> int:
        shell, tracker = self.shell, self.sensor_tracker
        try:
            while not shell.stop_requested:
                shell.heartbeat_if_due(self.now_s)
                result = shell.receive(0.002)
                self.now_s = now = shell.clock_s  # one clock reading per pass (a system call in UML)
                if result is not None:
                    name = result.info.name
                    counter = self.inputs.add(name, result.signals)
                    cycle = self.inputs.sensor_cycles  # of this frame (a sensor frame's counter wraps)
                    complete = counter is not None and self.inputs.sensors_complete(counter)
                    if complete and cycle != tracker.answered and tracker.ready is not None:
                        self._step(tracker.take_ready())  # every cycle gets its command, in order (corners wait for it)
                    if (tracker.frame(counter, cycle, complete, now) == "new" and tracker.superseded is not None
                            and self.cycles > 0 and tracker.rejected_since_answer()):
                        # the plant has gone on: it stays incomplete (the rejection may be of the new
                        # cycle's first frame already, so the count is not taken as answered)
                        self._answer_without_command(*tracker.superseded[::2], count_rejections=False)
                    if name == "PLANT_SYNC" and result.signals.get("RunState") == RUN_IDLE:
                        self.cycles = 0  # a new run (IDLE before the first cycle)
                if self.cycles > 0 and tracker.overdue(now):  # (none before the first cycle stepped)
                    self._answer_without_command(*tracker.partial[::2])
                if tracker.ready is not None:
                    realtime = (self.inputs.sync or {}).get("TimingMode", LOCKSTEP) == REALTIME
                    if realtime or self._inputs_complete(tracker.ready) or now - tracker.ready_since > self.wait_s:
                        if not realtime and self.cycles > 0 and not self._inputs_complete(tracker.ready):
                            shell.input_missing("ECU_OUT")  # (none before its first cycle)
                        self._step(tracker.take_ready())
                if tracker.ready is None and shell.partner_timed_out("PLANT", now):
                    shell.state = STATE_WAITING
        finally:
            shell.close(self.summary_path)
        return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    return run_node(lambda: SupervisorNode(parse_args(argv)).loop(), "ecu-supervisor")


if __name__ == "__main__":
    sys.exit(main())
