"""``plant-sim run``: the plant as a bus node, the HIL bench's time master.

Waits until the five ECUs are heard (heartbeats), then per cycle k: sample the plant, send
PLANT_SYNC, every VEHICLE_SPEED period the vehicle speed (the road's; 0 for a road file), and the
four PLANT_SENSORS frames (alive counter = k mod 16; sensors at DBC resolution, saturated to
their range) and, every TRUTH_BODY period, on the bench network (the
DBC's second bus), TRUTH_SYNC with the cycle index and the truth frames; then
* lockstep: wait for the four ECU_xx_OUT of cycle k (their counter) from the corners present,
  at most ``--stall-timeout`` (x ``--timeout-scale``) of wall clock; a corner that misses it is reported (a stall) and
  not waited for again until a setpoint frame of it is heard (a restarted corner's heartbeat comes
  first, but it has not seen the current cycle's sensors: waiting for it then was a second stall);
  while a corner is absent the plant runs no faster than real time (each cycle at least one
  period of wall clock, taking what arrives meanwhile): sprinting through cycles it waited for no
  one, it kept every corner's receive batches full, and a corner answers only once caught up
  (``ecu.corner_process``), so none was heard again for 14-200 cycles after the fault matrix's
  cycle-marker skip had stalled them all;
  a corner whose frame of cycle k came intact while its message's E2E state machine holds it
  back (INVALID after a burst of damaged frames, ``dbc.codec.RxMonitor``) is not waited for:
  0 A there, as at every other node, whose state machine saw the same frames;
* realtime: wait until the cycle's deadline k*Ts on the wall clock; a corner without a setpoint
  of cycle k is a deadline miss, its latest valid setpoint is used (0 A once timed out);
and advance the plant one period with those currents (``PlantSimulation.step``). A corner
whose frames stopped gets 0 A (the passive damper). Which setpoint is applied follows
``dbc.node_runtime.AppliedSetpoints``, the rule every ECU's FDI uses too (lockstep: the one
received in the period, else 0 A; real time: the latest of the last 10 periods, else 0 A). At the end: PLANT_SYNC with RunState
FINISHED, and ``--summary`` JSON (frames sent, stalls, deadline misses, jitter, wall time).

A real-time period (and a lockstep one for which a corner's setpoint has not come: absent, or
held back) ends with the next PLANT_SYNC sent alone, and the plant reads on until it hears that
sync back from the bus (it receives its own PLANT_SYNC): the setpoints before it there are the
ones every node counts for the period, a late one still in flight when the plant sent the sync
included; the rest of the next cycle's frames follow once the plant has advanced (stepped while
the sync is on its way, with the setpoints it has then, and again if the echo brought others).
In lockstep with every setpoint of the cycle in, nothing is in flight (the corners answer the
next cycle only once they have its sensors), and the sync goes with the next cycle's frames.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from dbc.codec import KMH_TO_MPS, CanCodec, counter_of, sensor_quantiser, wire_layout
from dbc.node_runtime import (LOCKSTEP, REALTIME, RUN_FINISHED, RUN_RUNNING, STATE_RUNNING, AppliedSetpoints,
                              NodeShell, write_json_atomic)
from plant_sim import dynamics
from plant_sim.simulation import PlantSimulation

_LAYOUT = wire_layout()
CORNERS, SENSOR_SIGNALS = _LAYOUT.corners, _LAYOUT.sensor_signals
ECU_NODES = tuple(n for n in _LAYOUT.nodes if n != "PLANT")
PRESENCE_S = 0.5
MODES = {"lockstep": LOCKSTEP, "realtime": REALTIME}
ECHO_TIMEOUT_PERIODS = 10  # how long a period's end waits at most for its PLANT_SYNC's echo (_end_period)


def vehicle_speed_raw(codec, sim: PlantSimulation) -> int:
    """VEHICLE_SPEED.VehicleSpeed of a run (raw): the road's speed, as the rest of the car reports it."""
    return codec.raw_value("VEHICLE_SPEED", "VehicleSpeed", sim.road.speed_mps / KMH_TO_MPS)


def truth_frames(truth: np.ndarray) -> dict[str, dict[str, float]]:
    """The truth frames' physical signals from one sample's truth row."""
    d = dynamics
    frames = {"TRUTH_BODY": {"Roll": truth[d.OUT_ROLL], "Pitch": truth[d.OUT_PITCH],
                             "HeaveAcc": truth[d.OUT_HEAVE_ACC], "Heave": truth[d.OUT_HEAVE]},
              "TRUTH_FDELTA": {f"FDelta{c}": truth[d.OUT_FDELTA + i] for i, c in enumerate(CORNERS)},
              "TRUTH_DAMPER_FORCE": {f"DamperForce{c}": truth[d.OUT_FORCE + i] for i, c in enumerate(CORNERS)}}
    return {name: {k: float(v) for k, v in signals.items()} for name, signals in frames.items()}


class PlantNode:
    def __init__(self, sim: PlantSimulation, bus_spec: str | None, mode: str, stall_timeout_s: float,
                 start_timeout_s: float, progress: bool = False, bench_bus_spec: str | None = None,
                 inject: list[str] | None = None, timeout_scale: float = 1.0):
        listen = (*(f"ECU_{c}_OUT" for c in CORNERS), *(f"HB_{n}" for n in ECU_NODES))
        codec = CanCodec()
        self.sim, self.mode = sim, MODES[mode]
        self.shell = NodeShell("PLANT", bus_spec, codec, listen=listen,
                               other_networks={codec.info("TRUTH_SYNC").network: bench_bus_spec}, inject=inject,
                               timeout_scale=timeout_scale, own_echo="PLANT_SYNC")
        self.period_s = codec.info("PLANT_SYNC").cycle_time_s
        if not math.isclose(self.period_s, sim.ecu_period_s):
            raise ValueError(f"the DBC cycle {self.period_s} s differs from the plant's period {sim.ecu_period_s} s")
        self.truth_every = max(1, int(round(codec.info("TRUTH_BODY").cycle_time_s / self.period_s)))
        self.quantise = sensor_quantiser(codec)
        self.truth_cycle_modulo = codec.signal_modulo("TRUTH_SYNC", "Cycle")
        self.current_lsb_a = codec.signal_scale("ECU_FL_OUT", "CurrentSetpoint")[0]
        self.speed_raw = vehicle_speed_raw(codec, sim)
        self.speed_every = max(1, int(round(codec.info("VEHICLE_SPEED").cycle_time_s / self.period_s)))
        self.stall_timeout_s, self.start_timeout_s = stall_timeout_s * timeout_scale, start_timeout_s
        self.presence_s = PRESENCE_S * timeout_scale
        self.progress = progress
        self.stalls = 0
        self.cycle = 0  # cycles done (read by whoever watches the run, e.g. the node-loop tests)
        self.deadline_misses = 0
        self.jitter_s: list[float] = []
        self.absent: set[int] = set()
        self.applied = AppliedSetpoints(len(CORNERS))
        self.setpoint_log = np.zeros((sim.n_periods, 4), dtype=np.int64)
        self.sync_echoes_missed = 0  # periods ended without the sync's echo (``_end_period``)
        self.synced, self.synced_state = -1, RUN_RUNNING  # the last PLANT_SYNC sent by _end_period
        self.sync_sent_s = 0.0
        self.echo_timeout_s = ECHO_TIMEOUT_PERIODS * self.period_s * timeout_scale

    def _sync(self, k: int, run_state: int) -> None:
        self.shell.send("PLANT_SYNC", {"RunState": run_state, "TimingMode": self.mode}, cycle=k)

    def _take_setpoint(self, result) -> int | None:
        """An accepted setpoint frame into the applied-setpoint rule; returns its corner (None: not one)."""
        if not result.info.name.startswith("ECU_") or not result.info.name.endswith("_OUT"):
            return None  # (a heartbeat alone does not end a corner's absence: see the module docstring)
        i = CORNERS.index(result.info.name[4:6])
        if result.valid:
            self.absent.discard(i)
            self.applied.setpoint(i, int(result.signals["CurrentSetpoint"]))
        return i

    def _end_period(self, k: int, run_state: int, state, at_s: float | None = None) -> tuple[np.ndarray, tuple | None]:
        """Send the PLANT_SYNC of cycle k, which ends the period (at ``at_s``, real time: its
        schedule), and take every setpoint until it comes back from the bus (its own echo);
        meanwhile the plant steps from ``state`` with the setpoints it has. Returns the setpoints
        and that (state, sample) after the period, or None where the echo brought other setpoints
        (stepped again by the caller). The nodes count the setpoints that precede the sync in the
        bus's order; the plant, reading its socket until it sent the sync, missed a late one still
        in flight (measured in real time: in 420 of 2 000 periods of a 10 s run beside three busy
        loops the plant applied other setpoints than every node's FDI assumed, and one such run
        isolated a leak 5 s before its onset). Without the echo within ``ECHO_TIMEOUT_PERIODS`` (a
        dropped or delayed sync) the period ends at that timeout.
        (In real time a hybrid that took this path only for a late setpoint, the sync going with the
        sensors otherwise, still parted from the nodes beside three busy loops: 5 periods of 2 000,
        a false alarm at 0.21 s; a corner's passive frame on its own clock can be in flight too.)"""
        shell = self.shell
        shell.echo = None
        if at_s is not None and (wait_s := at_s - time.monotonic()) > 0:
            time.sleep(wait_s)  # (what arrives meanwhile is read before the echo: it precedes the sync)
        self.sync_sent_s = time.monotonic()
        self._sync(k, run_state)
        self.synced, self.synced_state = k, run_state
        guess = self.applied.peek(self.mode)
        speculative = self.sim.step(state, guess * self.current_lsb_a) if state.period < self.sim.n_periods else None
        deadline = time.monotonic() + self.echo_timeout_s
        while not shell.stop_requested:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.sync_echoes_missed += 1
                break
            result = shell.receive(remaining, intact=True)
            if shell.echo is not None:  # (whatever its checks: a sync an injection damaged or moved on still
                break  # ends the period here; waiting on for the counter sent took later frames in)
            if result is not None:
                self._take_setpoint(result)
                shell.heartbeat_if_due(shell.clock_s)
        setpoints = self.applied.at_sync(self.mode)
        return setpoints, speculative if speculative is not None and (setpoints == guess).all() else None

    def _wait_for_partners(self) -> bool:
        shell = self.shell
        started = time.monotonic()
        reported = None
        while not shell.stop_requested:
            shell.heartbeat_if_due()
            shell.receive(0.01)
            missing = [n for n in ECU_NODES if not shell.heard_recently(n, self.presence_s)]
            if not missing:
                return True
            if missing != reported:
                print(f"plant-sim run: waiting for {', '.join(missing)}", file=sys.stderr, flush=True)
                reported = missing
            if self.start_timeout_s > 0 and time.monotonic() - started > self.start_timeout_s:
                raise TimeoutError(f"partners missing after {self.start_timeout_s:g} s: {', '.join(missing)}")
        return False

    def _collect(self, k: int, deadline_s: float, pace_until_s: float | None, state) -> tuple[np.ndarray, tuple | None]:
        """Setpoints (raw) of cycle k: received ones, else the latest valid one or 0. In lockstep
        with a corner absent, frames are taken until ``pace_until_s`` too (the cycle's real-time end)."""
        shell = self.shell
        counter = counter_of(k)
        got: dict[int, int] = {}
        unusable: set[int] = set()  # answered this cycle, but its message's E2E state is not VALID
        lockstep = self.mode == LOCKSTEP
        now = time.monotonic()  # then the clock each receive read (NodeShell.clock_s: a system call in UML)
        while True:
            waiting = [i for i in range(4) if i not in got and i not in unusable
                       and (not lockstep or i not in self.absent)]
            if shell.stop_requested:
                break
            remaining = deadline_s - now
            if not (waiting and remaining > 0):  # pacing while a corner is absent (class docstring)
                remaining = pace_until_s - now if lockstep and self.absent and pace_until_s is not None else 0.0
            # nothing (more) to wait for, or the deadline passed: still take what has arrived (a late
            # setpoint, a corner rejoining), so that "latest before the sync" is the same for every node
            if remaining > 0:
                result = shell.receive(min(remaining, 0.05), intact=True)
            else:
                result = shell.receive(0.0, intact=True, now_s=now)
            now = shell.clock_s
            if result is None and remaining <= 0:
                break
            shell.heartbeat_if_due(now)
            i = self._take_setpoint(result) if result is not None else None
            if i is None:
                continue
            if not result.valid:  # intact, its channel INVALID (E2E state machine): 0 A, no wait
                if int(result.signals["Counter"]) == counter:
                    unusable.add(i)
                continue
            if int(result.signals["Counter"]) == counter:
                got[i] = int(result.signals["CurrentSetpoint"])
        late = [i for i in range(4) if i not in got and i not in unusable]
        if late:
            if lockstep:
                stalled = [i for i in late if i not in self.absent]
                if stalled:
                    self.stalls += 1
                    names = ", ".join(f"ECU_{CORNERS[i]}" for i in stalled)
                    print(f"plant-sim run: stall at cycle {k}: no setpoint from {names} within "
                          f"{self.stall_timeout_s:g} s; 0 A there until it is heard again", file=sys.stderr, flush=True)
                    self.absent.update(stalled)
            else:
                self.deadline_misses += len(late)
        if lockstep and len(got) == len(CORNERS):  # every setpoint of the cycle in: nothing in flight
            return self.applied.at_sync(self.mode), None  # the rule every node's FDI shares
        return self._end_period(k + 1, RUN_RUNNING if k + 1 < self.sim.n_periods else RUN_FINISHED, state,
                                None if lockstep else deadline_s)

    def run(self) -> dict:
        shell, sim = self.shell, self.sim
        dynamics.warm_up()
        shell.start_up_done()  # (loading the kernels is start-up, not the bench's work)
        if not self._wait_for_partners():
            return {"interrupted": True}
        shell.state = STATE_RUNNING
        state = sim.initial_state()
        sample = sim.sample(state)
        started = time.monotonic()
        k = 0
        last_progress = started
        self.applied.at_sync(self.mode)  # PLANT_SYNC 0 ends the period before the run, as every node counts
        if self.progress:  # (the bench reads this line as "the run has started")
            print(f"plant-sim run: 0.0 / {sim.duration_s:g} s simulated", file=sys.stderr, flush=True)
        while k < sim.n_periods and not shell.stop_requested:
            if self.mode == REALTIME:
                scheduled = started + k * self.period_s
                if self.synced < k:
                    now = time.monotonic()
                    if now < scheduled:
                        time.sleep(scheduled - now)
                    self.jitter_s.append(time.monotonic() - scheduled)
                else:  # (its sync went out as period k - 1 ended: _end_period)
                    self.jitter_s.append(self.sync_sent_s - scheduled)
            raw = self.quantise.counts(sample.sensors)
            with shell.batch():  # the cycle's frames in one write per bus
                if self.synced < k:  # (else sent as period k - 1 ended: _end_period)
                    self._sync(k, RUN_RUNNING)
                if k % self.speed_every == 0:  # before the sensors: the supervisor has it at its first step
                    shell.send("VEHICLE_SPEED", {"VehicleSpeed": self.speed_raw})
                for i, corner in enumerate(CORNERS):
                    shell.send(f"PLANT_SENSORS_{corner}",
                               {s: int(raw[4 * g + i]) for g, s in enumerate(SENSOR_SIGNALS)}, cycle=k)
                if k % self.truth_every == 0:
                    shell.send("TRUTH_SYNC", {"Cycle": k % self.truth_cycle_modulo})
                    for name, signals in truth_frames(sample.truth).items():
                        shell.send(name, signals, raw=False)
                shell.heartbeat_if_due()
            if self.mode == REALTIME:
                deadline, pace_until = started + (k + 1) * self.period_s, None
            else:  # (the pace matters only while a corner is absent)
                sent_s = time.monotonic()
                deadline, pace_until = sent_s + self.stall_timeout_s, sent_s + self.period_s
            setpoints, stepped = self._collect(k, deadline, pace_until, state)
            self.setpoint_log[k] = setpoints
            if stepped is not None:  # (stepped while its sync was on the way: _end_period)
                state, sample = stepped
            else:
                state, sample = sim.step(state, setpoints * self.current_lsb_a)
            k += 1
            self.cycle = k
            if self.progress and shell.clock_s - last_progress > 1.0:
                last_progress = shell.clock_s
                print(f"plant-sim run: {k * self.period_s:.1f} / {sim.duration_s:g} s simulated", file=sys.stderr,
                      flush=True)
        wall_s = time.monotonic() - started
        if self.synced < k or self.synced_state != RUN_FINISHED:  # (or the last period's end sent it)
            self._sync(max(k, self.synced + 1), RUN_FINISHED)
        jitter = np.abs(np.array(self.jitter_s)) if self.jitter_s else None
        return {"cycles": k, "completed": k == sim.n_periods, "frames_sent": shell.frames_sent,
                "stalls": self.stalls, "deadline_misses": self.deadline_misses if self.mode == REALTIME else 0,
                "jitter_p50_ms": float(np.percentile(jitter, 50) * 1e3) if jitter is not None else None,
                "jitter_p99_ms": float(np.percentile(jitter, 99) * 1e3) if jitter is not None else None,
                "jitter_max_ms": float(jitter.max() * 1e3) if jitter is not None else None,
                "sync_echoes_missed": self.sync_echoes_missed, "wall_s": wall_s, "sim_s": k * self.period_s,
                "rtf": (k * self.period_s / wall_s) if wall_s > 0 else None,
                "cpu_on_bus_s": shell.cpu_on_bus_s(), **shell.e2e_summary()}


def write_summary(path: str, data: dict) -> None:
    write_json_atomic(path, data)
