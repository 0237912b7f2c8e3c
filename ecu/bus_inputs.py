"""Per-cycle input buffers of a bus node: frames of one plant cycle, matched by their alive counter.

Every control frame of cycle k carries the counter k mod 16 (``dbc.codec.CanCodec.encode(cycle=)``),
so a node gathers the four sensor frames, the four corner outputs and the supervisor command of a
cycle by counter, not by arrival order (two senders may interleave differently at two receivers).

A cycle whose sensor frames stay incomplete because one of them was rejected (damaged, or its
message's E2E state not VALID at this receiver: ``dbc.codec.RxMonitor``) is answered after
``SENSOR_WAIT_S`` all the same, by the corners with 0 A and by the supervisor with SUP_CMD
NO_COMMAND: receivers may judge one frame differently (an E2E state machine's timeout is wall
clock), and a corner that had the cycle's sensors waited for a command of it that the supervisor,
without them, never sent (measured on the fault matrix's bad-CRC flood: every corner waited out
its 0.5 s command window in 2 of 17 host runs).
"""

from __future__ import annotations

import numpy as np

from dbc.codec import next_cycle, previous_counter
from dbc.node_runtime import LOCKSTEP, AppliedSetpoints
from ecu.calibration import CORNERS
from ecu.corner_ecu import FTC_NO_COMMAND, SENSOR_SIGNALS, SupervisorCommand

SENSOR_MESSAGES = tuple(f"PLANT_SENSORS_{c}" for c in CORNERS)
OUTPUT_MESSAGES = tuple(f"ECU_{c}_OUT" for c in CORNERS)
previous = previous_counter  # the counter of the cycle before
SENSOR_WAIT_S = 0.05  # lockstep: the rest of a cycle's sensor frames after one of them was rejected
_SENSOR_INDEX = {name: i for i, name in enumerate(SENSOR_MESSAGES)}
_OUTPUT_INDEX = {name: i for i, name in enumerate(OUTPUT_MESSAGES)}


def sensor_rejections(monitor) -> int:
    """Sensor frames ``monitor`` (a node's ``dbc.codec.RxMonitor``) has rejected or held back so far."""
    counts = monitor.per_message
    return sum(counts[m].errors + counts[m].not_valid_state for m in SENSOR_MESSAGES if m in counts)


class SensorCycleTracker:
    """Which plant cycle's sensor frames a node (corner or supervisor) is gathering: complete
    (``ready``, to be stepped) or incomplete (``partial``), the last cycle answered, and whether an
    incomplete one is overdue, i.e. to be answered without its sensors (module docstring): a sensor
    frame rejected since the last cycle answered, and ``wait_s`` passed since the cycle's first frame.

    Cycles are told apart by ``CycleInputs.sensor_cycles`` (the counter wraps every 16 cycles).
    One copy of the bookkeeping for both shells; what each answers (0 A, NO_COMMAND) stays theirs."""

    def __init__(self, monitor, wait_s: float):
        self.monitor, self.wait_s = monitor, wait_s
        self.ready: int | None = None  # counter of a cycle whose sensors are complete, not yet stepped
        self.ready_cycle = 0  # its sensor_cycles
        self.ready_since = 0.0  # when it became complete
        self.partial: tuple[int, float, int] | None = None  # (counter, since, cycle) of incomplete sensors
        self.answered: int | None = None  # sensor_cycles of the last cycle answered (stepped or not)
        self.rejected_at_answer = 0  # sensor frames rejected when the last cycle was answered
        self.superseded: tuple[int, float, int] | None = None  # the partial cycle the last "new" frame replaced

    def frame(self, counter: int | None, cycle: int, complete: bool, now_s: float) -> str | None:
        """A received frame (``CycleInputs.add``'s counter, None if not a sensor frame; ``cycle``
        its sensor_cycles; ``complete``: its cycle's four sensor frames are in): "ready" if it
        completed its cycle (now ``ready``), "new" if it began an incomplete one (``partial``; the
        one before, if any, returned by ``superseded``), else None (not a sensor frame, or of a
        cycle answered or already partial)."""
        self.superseded = None
        if counter is None or cycle == self.answered:
            return None
        if complete:
            self.ready, self.ready_cycle, self.ready_since, self.partial = counter, cycle, now_s, None
            return "ready"
        if self.partial is None or self.partial[2] != cycle:
            self.superseded, self.partial = self.partial, (counter, now_s, cycle)
            return "new"
        return None

    def rejected_since_answer(self) -> bool:
        """A sensor frame rejected or held back since the last cycle was answered."""
        return sensor_rejections(self.monitor) > self.rejected_at_answer

    def overdue(self, now_s: float) -> bool:
        """No cycle ready, and the partial one's sensors will not come: rejected, waited ``wait_s``."""
        return (self.ready is None and self.partial is not None and now_s - self.partial[1] > self.wait_s
                and self.rejected_since_answer())

    def take_ready(self) -> int:
        """The ready cycle's counter, now answered (the rejections so far counted as before it)."""
        counter, self.ready = self.ready, None
        self.mark_answered(self.ready_cycle)
        return counter

    def mark_answered(self, cycle: int, count_rejections: bool = True) -> None:
        """Cycle ``cycle`` answered (stepped, or without its sensors); ``count_rejections`` False
        leaves the rejection count where it was (a rejection may be of the next cycle's frame)."""
        if self.partial is not None and self.partial[2] == cycle:
            self.partial = None
        self.answered = cycle
        if count_rejections:
            self.rejected_at_answer = sensor_rejections(self.monitor)


class CycleInputs:
    """What a node has received, per counter value (the last 16 cycles)."""

    def __init__(self):
        self.sensors: dict[int, dict[int, tuple[int, int, int, int]]] = {}
        self.setpoints: dict[int, dict[int, int]] = {}  # counter -> corner index -> CurrentSetpoint raw
        self.estimates: dict[int, dict[int, int]] = {}  # counter -> corner index -> FaultEstimate raw
        self.commands: dict[int, SupervisorCommand | None] = {}  # None: SUP_CMD NO_COMMAND (none for that cycle)
        self.latest_setpoint: dict[int, int] = {}  # corner index -> last CurrentSetpoint raw
        self.latest_command: SupervisorCommand | None = None
        self.last_sensor_counter: int | None = None
        self.sensor_cycles = 0  # sensor cycles begun, in arrival order: tells a cycle from the one 16 before
        self.sync: dict[str, int] | None = None  # the last PLANT_SYNC's signals
        self.sync_cycle: int | None = None  # cycle number of the last PLANT_SYNC (its counter unwrapped)
        self.applied = AppliedSetpoints(len(CORNERS))  # what the plant applies (its rule, from the same frames)
        self.held_at_sync: dict[int, np.ndarray] = {}  # counter -> the setpoints held over the period its sync ends
        self.vehicle_speed_raw = 0  # the last VEHICLE_SPEED.VehicleSpeed (0: unknown, none yet)

    def add(self, name: str, signals: dict) -> int | None:
        """Store one decoded frame (raw signals); returns the counter of a sensor frame, else None."""
        counter = int(signals.get("Counter", -1))
        i = _SENSOR_INDEX.get(name)
        if i is not None:
            if self.last_sensor_counter != counter:
                self.sensors.pop(counter, None)  # a stale entry 16 cycles old
                self.setpoints.pop(counter, None)
                self.estimates.pop(counter, None)
                self.commands.pop(counter, None)
                self.last_sensor_counter = counter
                self.sensor_cycles += 1
            self.sensors.setdefault(counter, {})[i] = tuple([int(signals[s]) for s in SENSOR_SIGNALS])
            return counter
        i = _OUTPUT_INDEX.get(name)
        if i is not None:
            self.setpoints.setdefault(counter, {})[i] = int(signals["CurrentSetpoint"])
            self.estimates.setdefault(counter, {})[i] = int(signals["FaultEstimate"])
            self.latest_setpoint[i] = int(signals["CurrentSetpoint"])
            self.applied.setpoint(i, int(signals["CurrentSetpoint"]))
        elif name == "SUP_CMD":
            state = int(signals["FtcState"])
            command = None if state == FTC_NO_COMMAND else SupervisorCommand(
                state, int(signals["IsolatedCorner"]), tuple(int(signals[f"CompForce{c}"]) for c in CORNERS))
            self.commands[counter] = command
            self.latest_command = command
        elif name == "VEHICLE_SPEED":
            self.vehicle_speed_raw = int(signals["VehicleSpeed"])
        elif name == "PLANT_SYNC":
            known = self.sync is not None and self.sync_cycle is not None
            self.sync_cycle = next_cycle(self.sync_cycle if known else 0, self.sync["Counter"] if known else None,
                                         counter)
            self.sync = {k: int(v) for k, v in signals.items()}
            self.held_at_sync[counter] = self.applied.at_sync(int(signals.get("TimingMode", LOCKSTEP)))
        return None

    def sent_setpoint(self, corner: int, raw: int) -> None:
        """The node's own setpoint frame, just sent: its latest setpoint (the fallback of a cycle
        without one). It counts for the plant's rule where it comes back from the bus (``own_setpoint``)."""
        self.latest_setpoint[corner] = raw

    def own_setpoint(self, corner: int, raw: int) -> None:
        """The node's own setpoint frame, heard back from the bus (``NodeShell.echo``): the applied
        setpoints count it there, before or after a PLANT_SYNC, as every other node counts it
        (counted when sent, it preceded a sync still in flight at the corner that the frame
        followed on the bus: measured in real time beside three busy loops, three of the four
        corners' models of their own damper's current were off the plant's in 1 of 2 000 periods)."""
        self.applied.setpoint(corner, raw)

    def sensors_complete(self, counter: int) -> bool:
        return len(self.sensors.get(counter, {})) == 4

    def sensor_vector(self, counter: int) -> np.ndarray:
        """The 16 raw sensors of a cycle in DBC order (acc_s x4, acc_us x4, z_def x4, zdot_def x4)."""
        per_corner = self.sensors[counter]
        vector = np.zeros(16, dtype=np.int64)
        for i, values in per_corner.items():
            for g, value in enumerate(values):
                vector[4 * g + i] = value
        return vector

    def setpoints_of(self, counter: int, fallback: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(raw setpoints, which were received for that cycle); missing ones from the latest known."""
        got = self.setpoints.get(counter, {})
        values = np.zeros(4, dtype=np.int64)
        valid = np.zeros(4, dtype=bool)
        for i in range(4):
            if i in got:
                values[i], valid[i] = got[i], True
            elif fallback:
                values[i] = self.latest_setpoint.get(i, 0)
        return values, valid

    def held_setpoints(self, counter: int) -> np.ndarray:
        """The currents the plant held over the period before cycle ``counter``, by the plant's own
        rule (``dbc.node_runtime.AppliedSetpoints``) on the setpoints received before that cycle's
        PLANT_SYNC (the plant takes those that reached it by its deadline, then sends the sync; all
        nodes see the bus in one order): in lockstep the setpoints of cycle k-1, 0 A for a corner
        that sent none (the plant stalled on it and runs its damper passive); in real time a late
        one is bridged by the one before, for up to 10 periods. Without that sync (none seen yet):
        the setpoints of k-1 as received."""
        held = self.held_at_sync.get(counter)
        if held is None:
            return self.setpoints_of(previous(counter))[0]
        return held.copy()

    def estimates_of(self, counter: int) -> np.ndarray:
        got = self.estimates.get(counter, {})
        return np.array([got.get(i, 0) for i in range(4)], dtype=np.int64)
