"""``ecu-corner --corner {FL,FR,RL,RR}``: one corner ECU on the bus (a thin shell around
``ecu.corner_ecu.corner_step``, or with ``--impl c`` the generated C of it: ``ecu.generated_c``).

Each plant cycle: gather the four sensor frames of the cycle (alive counter k mod 16), the other
corners' setpoints and the supervisor's command of cycle k-1, step, send ECU_xx_OUT with the cycle's
counter. In lockstep (PLANT_SYNC.TimingMode) it waits for the inputs of cycle k-1 from partners that
are present: at most ``WAIT_S`` for the other corners' setpoints (on the bus before the plant's
sensors of k already, since the plant waited for them) and, for the supervisor's command (the one
input the plant does not wait for, computed while the corners compute theirs), as long as the
supervisor is present, until the command of k has come instead (k-1's was lost) or a SUP_CMD frame
was rejected since cycle k-1 was answered, or ``COMMAND_WAIT_S`` has passed; after such a timeout it
does not wait for commands again until one is heard (a supervisor that keeps its heartbeat but sends
none). A cycle stepped without an input of a present partner is counted
(``NodeShell.input_missing``): it may differ from the in-process bench's. (A fixed 0.1 s wait ran
out in User-Mode Linux, where a supervisor step can take that long: a chassis-law run differed from
the in-process one at one cycle.) In real time it uses the latest it has. With a backlog (busy, just
started, or frozen) it reads on until it has caught up (a batch of ``NodeShell.receive_all`` that is
not full) and answers the latest cycle only: a stale cycle's answer whose counter happened to match
the plant's current cycle made the plant wait for a corner still working through its backlog (a
second stall after a 1.5 s freeze, in one of five host runs).
Without the supervisor's command it runs the nominal law without compensation; with stale
sensors (after having run) it sends the passive output (0 A, PASSIVE_FALLBACK) every period on
its own clock. A cycle whose sensor frames stay incomplete because one of them was rejected
(damaged, or its message's E2E state not VALID: ``dbc.codec.RxMonitor``) is answered with the
passive output after ``SENSOR_WAIT_S``, its counter the cycle's: the plant applies 0 A there as
it would after a stall, every node's FDI sees the same 0 A, and the plant need not wait out its
stall guard (the corner's law and FDI do not step that cycle, as when it was skipped). The supervisor
answers such a cycle of its own with SUP_CMD NO_COMMAND (``ecu.bus_inputs``): a corner that had the
sensors takes it as the cycle's command, none, and does not wait for another.
Heartbeats report missing partners. Every such window (and the E2E timeouts) is wall-clock time, x
``--timeout-scale`` on a slow host.
"""

from __future__ import annotations

import sys
import time

from dbc.codec import CanCodec
from ecu import generated_c, corner_ecu
from ecu.bus_inputs import OUTPUT_MESSAGES, SENSOR_MESSAGES, SENSOR_WAIT_S, CycleInputs, SensorCycleTracker, previous
from ecu.calibration import CORNERS, CalibrationError, load_calibration
from ecu.fdi_calibration import load_isolation_settings
from dbc.node_runtime import (LOCKSTEP, RECEIVE_BATCH, REALTIME, RUN_FINISHED, STATE_DEGRADED, STATE_RUNNING,
                              STATE_WAITING, NodeError, NodeShell, OneLineParser, add_timeout_scale_argument,
                              run_node)

PRESENCE_S = 0.5  # a partner counts as present if a control frame of it arrived this recently
WAIT_S = 0.02  # lockstep: longest wait for another corner's setpoint of k-1 (causally there already)
COMMAND_WAIT_S = 0.5  # lockstep: longest wait for the supervisor's command of k-1 (half the plant's 1 s stall timeout)
IMPLEMENTATIONS = ("python", "c")


def parse_args(argv):
    parser = OneLineParser(prog="ecu-corner", description=__doc__.splitlines()[0])
    parser.add_argument("--corner", required=True, help="FL, FR, RL or RR")
    parser.add_argument("--bus", default=None, help="bus spec (socketcan:vcan0, embedded[:PORT], auto)")
    parser.add_argument("--float", dest="float_law", action="store_true",
                        help="run the float reference LPV law instead of the fixed-point one")
    parser.add_argument("--impl", default="python", choices=IMPLEMENTATIONS,
                        help="python: the step in Python (default); c: the generated C step (ecu.codegen, built "
                             "with gcc at start)")
    parser.add_argument("--controller", default="ftc", help="passive, lpv or ftc (default ftc)")
    parser.add_argument("--calibration", default=None, help="ECU calibration TOML (default ecu/calibration.toml)")
    parser.add_argument("--summary", default=None, metavar="FILE.json", help="write the node's counters here at exit")
    parser.add_argument("--inject", action="append", default=[], metavar="SPEC",
                        help="a fault injected into this node's own frames, KIND:MSG[:ARG]@T+DUR (dbc.injection; repeatable)")
    add_timeout_scale_argument(parser)
    return parser.parse_args(argv)


class CornerNode:
    def __init__(self, args):
        corner = args.corner.strip().upper()
        if corner not in CORNERS:
            raise NodeError(f"unknown corner {args.corner!r}; expected one of {', '.join(CORNERS)}")
        if args.controller not in corner_ecu.CONTROLLERS:
            raise NodeError(f"unknown controller {args.controller!r}; expected {', '.join(corner_ecu.CONTROLLERS)}")
        try:
            calibration = load_calibration(args.calibration)
        except CalibrationError as exc:
            raise NodeError(str(exc)) from None
        self.index = CORNERS.index(corner)
        self.out_name = f"ECU_{corner}_OUT"
        listen = ("PLANT_SYNC", *SENSOR_MESSAGES, *OUTPUT_MESSAGES, "SUP_CMD", "HB_PLANT", "HB_SUPERVISOR",
                  *(f"HB_ECU_{c}" for c in CORNERS))
        codec = CanCodec()
        try:
            self.config = corner_ecu.make_corner_config(corner, calibration, codec, load_isolation_settings(),
                                                        args.controller, args.float_law)
        except ValueError as exc:  # e.g. controllers made from another calibration
            raise NodeError(str(exc)) from None
        self.state = corner_ecu.initial_state(self.config)
        self.summary_path = args.summary
        self.c_step = None
        if args.impl == "c":  # build and check the generated C before joining the bus
            try:
                self.c_step = generated_c.CCornerStep(self.config, args.calibration)
            except (generated_c.GeneratedCError, ValueError, OSError) as exc:
                raise NodeError(str(exc)) from None
        else:  # compile the integer law now, not in the first cycle (lockstep stall guard)
            corner_ecu.corner_step(self.config, self.state, [0] * 16, [0] * 4, None)
        # join the bus last: frames queued while starting would be answered late
        self.shell = NodeShell(f"ECU_{corner}", args.bus, codec=codec, listen=listen, inject=args.inject,
                               timeout_scale=args.timeout_scale, own_echo=self.out_name)
        scale = args.timeout_scale  # the module's windows, stretched on a slow host (--timeout-scale)
        self.presence_s, self.wait_s = PRESENCE_S * scale, WAIT_S * scale
        self.command_wait_s, self.sensor_wait_s = COMMAND_WAIT_S * scale, SENSOR_WAIT_S * scale
        self.shell.extra_summary["impl"] = args.impl
        self.joined_s = self.now_s = time.monotonic()  # now_s: the clock of the loop's pass
        # a supervisor not heard since joining counts as present for two of its heartbeat periods
        self.supervisor_unknown_s = 2 * codec.info("HB_SUPERVISOR").cycle_time_s * scale
        self.inputs = CycleInputs()
        self.sensor_tracker = SensorCycleTracker(self.shell.monitor, self.sensor_wait_s)  # ready / incomplete cycles
        self.commands_rejected_at_answer = 0  # SUP_CMD frames rejected when the last cycle was answered
        self.commands_waited_out = False  # a command wait timed out; no more waiting until a SUP_CMD is heard
        self.longest_wait_s = 0.0  # lockstep: the longest wait for inputs of k-1 once the sensors of k were in
        self.has_run = False
        self.next_fallback_s = 0.0
        self.period_s = self.shell.codec.info("PLANT_SYNC").cycle_time_s

    def _plant_gone(self) -> bool:
        """Sensors stale: in real time after 10 periods without them; in lockstep (where the plant may
        pause between cycles) only once the plant itself, heartbeats included, is silent."""
        realtime = (self.inputs.sync or {}).get("TimingMode", LOCKSTEP) == REALTIME
        if realtime:
            return self.shell.partner_timed_out("PLANT", self.now_s)
        return not self.shell.heard_recently("PLANT", self.presence_s, self.now_s)

    def _run_finished(self) -> bool:
        return (self.inputs.sync or {}).get("RunState") == RUN_FINISHED

    def _recent_message(self, message: str) -> bool:
        return self.shell.message_recent(message, self.presence_s, self.now_s)

    def _corner_setpoints_missing(self, counter: int) -> bool:
        """Another present corner's setpoint of k-1 has not come (none before the first cycle computed)."""
        prev = previous(counter)
        got = self.inputs.setpoints.get(prev, {})
        return self.has_run and any(i != self.index and self._recent_message(name) and i not in got
                                    for i, name in enumerate(OUTPUT_MESSAGES))

    def _supervisor_present(self) -> bool:
        """Heard within ``PRESENCE_S``; or not heard since this corner joined the bus less than two of
        its heartbeat periods ago: unknown yet, so waited for (the plant starts once it has heard all
        five ECUs, and a corner that joined after the supervisor's last heartbeat had not: it ran cycle
        1 without the command of cycle 0, a chassis-law run differing from the in-process one there)."""
        if self._recent_message("SUP_CMD") or self.shell.heard_recently("SUPERVISOR", self.presence_s, self.now_s):
            return True
        never_heard = "SUPERVISOR" not in self.shell.last_heard_s
        return never_heard and self.now_s - self.joined_s < self.supervisor_unknown_s

    def _inputs_complete(self, counter: int, corners_waited_out: bool = False) -> bool:
        if not corners_waited_out and self._corner_setpoints_missing(counter):
            return False
        return not self._waiting_for_command(counter)

    def _waiting_for_command(self, counter: int) -> bool:
        """Lockstep: the supervisor's command of k-1 is still to come (see the module docstring)."""
        if not self.has_run or self.commands_waited_out:  # (the first cycle computed has none to wait for)
            return False
        commands = self.inputs.commands  # (an entry for k is k's: a stale one went with k's first sensor frame)
        if previous(counter) in commands or counter in commands:
            return False
        if self._command_rejections() > self.commands_rejected_at_answer:
            return False
        return self._supervisor_present()

    def _count_missing_inputs(self, counter: int) -> None:
        """Lockstep, about to step cycle ``counter``: count what it steps without (``NodeShell.input_missing``)."""
        if self.has_run and previous(counter) not in self.inputs.commands and self._supervisor_present():
            self.shell.input_missing("SUP_CMD")
            if self._waiting_for_command(counter):
                self.shell.input_missing("SUP_CMD_wait_timed_out")
                self.commands_waited_out = True
        if self._corner_setpoints_missing(counter):
            self.shell.input_missing("ECU_OUT")

    def _step(self, counter: int) -> None:
        prev = previous(counter)
        setpoints = self.inputs.held_setpoints(counter)
        realtime = (self.inputs.sync or {}).get("TimingMode", LOCKSTEP) == REALTIME
        command = self.inputs.commands.get(prev)
        if command is None and realtime and not self.shell.partner_timed_out("SUPERVISOR"):
            command = self.inputs.latest_command
        sensors = self.inputs.sensor_vector(counter)
        if self.c_step is not None:
            out = self.c_step.step(sensors, setpoints, command)
        else:
            self.state, out = corner_ecu.corner_step(self.config, self.state, sensors, setpoints, command)
        self._send(out, counter)
        self.inputs.sent_setpoint(self.index, out.setpoint_raw)
        self.has_run = True
        self.shell.state = STATE_RUNNING if command is not None or self.config.controller != "ftc" else STATE_DEGRADED

    def _command_rejections(self) -> int:
        counts = self.shell.monitor.per_message.get("SUP_CMD")
        return 0 if counts is None else counts.errors + counts.not_valid_state

    def _answer_passive(self, counter: int, cycle: int) -> None:
        """The cycle's sensors will not be complete (one was rejected): 0 A for it, on the bus."""
        self.sensor_tracker.mark_answered(cycle)
        self.commands_rejected_at_answer = self._command_rejections()
        self._send(corner_ecu.passive_output(), counter)
        self.inputs.sent_setpoint(self.index, 0)
        self.shell.state = STATE_DEGRADED

    def _send(self, out, counter: int | None):
        self.shell.send(self.out_name, {"CornerMode": out.mode, "CurrentSetpoint": out.setpoint_raw,
                                        "FaultEstimate": out.fault_estimate_raw,
                                        "ResidualNorm": out.residual_norm_raw}, cycle=counter)

    def loop(self) -> int:
        shell, tracker = self.shell, self.sensor_tracker
        try:
            while not shell.stop_requested:
                shell.heartbeat_if_due(self.now_s)
                batch = shell.receive_all(0.002)
                self.now_s = now = shell.clock_s  # one clock reading per pass (a system call in UML)
                for result in batch:
                    if result.info.name == "SUP_CMD":
                        self.commands_waited_out = False
                    counter = self.inputs.add(result.info.name, result.signals)
                    # (a sensor frame's counter wraps: sensor_cycles tells its cycle; a stale ready one is dropped)
                    tracker.frame(counter, self.inputs.sensor_cycles,
                                  counter is not None and self.inputs.sensors_complete(counter), now)
                echo, shell.echo = shell.echo, None  # (a batch ends where the own setpoint came back)
                if echo is not None and echo.valid:
                    self.inputs.own_setpoint(self.index, int(echo.signals["CurrentSetpoint"]))
                if len(batch) >= RECEIVE_BATCH:
                    continue  # more is queued (frozen, or fallen behind): answer once caught up, not stale cycles
                if self.has_run and tracker.overdue(now):
                    self._answer_passive(tracker.partial[0], tracker.partial[2])
                if tracker.ready is not None:
                    realtime = (self.inputs.sync or {}).get("TimingMode", LOCKSTEP) == REALTIME
                    waited = now - tracker.ready_since
                    if realtime or self._inputs_complete(tracker.ready, waited > self.wait_s) or waited > self.command_wait_s:
                        if not realtime:
                            self._count_missing_inputs(tracker.ready)
                            if self.has_run and waited > self.longest_wait_s:
                                self.longest_wait_s = waited
                                shell.extra_summary["longest_lockstep_wait_s"] = round(waited, 4)
                        counter = tracker.take_ready()
                        self.commands_rejected_at_answer = self._command_rejections()
                        self._step(counter)
                elif self.has_run and self._plant_gone() and not self._run_finished():
                    if now >= self.next_fallback_s:
                        self.next_fallback_s = now + self.period_s
                        self._send(corner_ecu.passive_output(), None)  # own counter sequence: no cycle
                        shell.state = STATE_DEGRADED
                elif not self.has_run:
                    shell.state = STATE_WAITING
        finally:
            shell.close(self.summary_path)
        return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    return run_node(lambda: CornerNode(parse_args(argv)).loop(), "ecu-corner")


if __name__ == "__main__":
    sys.exit(main())
