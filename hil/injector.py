"""The bench's injector node: the ``--inject`` kinds no ECU does to itself (``dbc.injection``).

A bus client like any node (it joins the ECUs' network and hears every frame), in a thread of
``hil run``. Its clock is the plant's: the cycle of the last PLANT_SYNC it heard, so that T is
simulation time in lockstep as in real time.

* ``masquerade:MSG:SIGNAL=VALUE``: each time it hears a genuine frame of MSG it sends the next
  one first, counter + 1, CRC valid, SIGNAL = VALUE, the other signals as the genuine frame's:
  the receivers take the forgery and reject the genuine frame that follows as repeated. What a
  rogue node with the DBC and the E2E parameters can do; only secure onboard communication
  (a MAC per frame, AUTOSAR SecOC) keeps it out.
* ``flood:ID:FPS``: FPS frames a second of ID, 8 zero bytes, sent in bursts: a second of
  simulation time in lockstep (FPS x Ts frames per cycle, whatever the machine's speed: paced
  by the wall clock, a slow machine's stalls stretched a flood, measured in UML at 0.02x real time
  75 000 frames for a 0.3 s flood of 1 000 frames/s, and the flood slowed it further), of the
  wall clock in real time.
* ``kill`` / ``restart`` / ``stop`` of a node's process, through the bench's callbacks
  (``ProcessActions``); a stopped node gets SIGCONT after DUR seconds of wall-clock time (a
  frozen corner stops the plant's clock in lockstep) and at the latest when the injector stops.

Every action it takes is kept in ``events`` (simulation time, wall time, what).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import can

from dbc.bus import open_bus
from dbc.codec import COUNTER_SIGNAL, CanCodec, next_cycle
from dbc.injection import INJECTOR_KINDS, PROCESS_KINDS, Injection
from dbc.node_runtime import LOCKSTEP

FLOOD_BURST = 64  # frames sent per wake-up at most, per flood


@dataclass
class ProcessActions:
    """The bench's hands on its processes, by DBC node name (or LOGGER)."""

    kill: Callable[[str], None]
    restart: Callable[[str], None]
    pause: Callable[[str], None]
    resume: Callable[[str], None]


@dataclass
class InjectorEvent:
    injection: str
    sim_s: float
    wall_s: float
    what: str


@dataclass
class _Flood:
    injection: Injection
    started_wall: float | None = None
    started_sim: float = 0.0
    sent: int = 0


@dataclass
class Injector:
    bus_spec: str
    injections: list[Injection]
    actions: ProcessActions
    codec: CanCodec = field(default_factory=CanCodec)
    events: list[InjectorEvent] = field(default_factory=list)
    frames_sent: int = 0

    def __post_init__(self):
        self.mine = [i for i in self.injections if i.kind in INJECTOR_KINDS + PROCESS_KINDS]
        self.bus = open_bus(self.bus_spec)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="injector", daemon=True)
        self.cycle = -1
        self._counter = None
        self.lockstep = True  # the last PLANT_SYNC's TimingMode
        self.period_s = self.codec.info("PLANT_SYNC").cycle_time_s
        self.sync_id = self.codec.info("PLANT_SYNC").frame_id
        self._fired: set[str] = set()
        self._paused: dict[str, tuple[float, str]] = {}  # node -> (SIGCONT due, wall clock), injection
        self._floods = [_Flood(i) for i in self.mine if i.kind == "flood"]
        self._masquerades = {}
        for injection in self.mine:
            if injection.kind == "masquerade":
                self._masquerades.setdefault(self.codec.info(injection.target).frame_id, []).append(injection)
        self._started = time.monotonic()
        self.error: str | None = None

    @property
    def sim_s(self) -> float:
        return max(self.cycle, 0) * self.period_s

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10.0)
        for node, (_, text) in list(self._paused.items()):
            self._resume(node, text)
        try:
            self.bus.shutdown()
        except (can.CanError, OSError):
            pass

    def _event(self, injection: str, what: str) -> None:
        self.events.append(InjectorEvent(injection, round(self.sim_s, 6), round(time.monotonic() - self._started, 3),
                                         what))

    def _resume(self, node: str, text: str) -> None:
        self._paused.pop(node, None)
        self.actions.resume(node)
        self._event(text, f"SIGCONT to {node}")

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                busy = any(f.injection.active(self.sim_s) for f in self._floods)
                frame = self.bus.recv(0.001 if busy else 0.01)
                if frame is not None:
                    self._heard(frame)
                self._process_actions()
                self._flood()
        except (can.CanError, OSError) as exc:  # the bus went away: the run ends anyway
            self.error = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__

    def _heard(self, frame: can.Message) -> None:
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return
        info = self.codec.lookup(frame.arbitration_id)
        if info is None or len(frame.data) != info.length or not self.codec.crc_ok(info, frame.data):
            return
        if frame.arbitration_id == self.sync_id:
            sync = self.codec.decode(frame.arbitration_id, frame.data, raw=True)[1]
            counter = int(sync[COUNTER_SIGNAL])
            self.lockstep = int(sync.get("TimingMode", LOCKSTEP)) == LOCKSTEP
            self.cycle = next_cycle(max(self.cycle, 0), self._counter, counter)
            self._counter = counter
        for injection in self._masquerades.get(frame.arbitration_id, ()):
            if injection.active(self.sim_s):
                raw = self.codec.decode(frame.arbitration_id, frame.data, raw=True)[1]
                factor, offset = self.codec.signal_scale(info.name, injection.signal)
                raw[injection.signal] = round((injection.value - offset) / factor)
                raw[COUNTER_SIGNAL] = int(raw[COUNTER_SIGNAL]) + 1
                self.bus.send(self.codec.encode_raw_frame(info.name, raw))
                self.frames_sent += 1
                if injection.text not in self._fired:
                    self._fired.add(injection.text)
                    self._event(injection.text, f"first forged {info.name}")

    def _process_actions(self) -> None:
        now = time.monotonic()
        for node, (due, text) in list(self._paused.items()):
            if now >= due:
                self._resume(node, text)
        for injection in self.mine:
            if injection.kind not in PROCESS_KINDS or injection.text in self._fired or self.sim_s < injection.start_s:
                continue
            self._fired.add(injection.text)
            node = injection.target
            if injection.kind == "kill":
                self.actions.kill(node)
                self._event(injection.text, f"SIGKILL to {node}")
            elif injection.kind == "restart":
                self.actions.restart(node)
                self._event(injection.text, f"{node} started again")
            else:
                self.actions.pause(node)
                self._paused[node] = (now + injection.duration_s, injection.text)
                self._event(injection.text, f"SIGSTOP to {node}")

    def _flood(self) -> None:
        now = time.monotonic()
        for flood in self._floods:
            injection = flood.injection
            if not injection.active(self.sim_s):
                if flood.started_wall is not None and flood.sent and injection.text not in self._fired:
                    self._fired.add(injection.text)
                    self._event(injection.text, f"flood ended: {flood.sent} frames of 0x{injection.frame_id:X}")
                continue
            if flood.started_wall is None:
                flood.started_wall, flood.started_sim = now, self.sim_s
                self._event(injection.text, f"flood of 0x{injection.frame_id:X} at {injection.number:g} frames/s")
            elapsed = self.sim_s - flood.started_sim if self.lockstep else now - flood.started_wall
            due = int(round(elapsed * injection.number)) - flood.sent
            for _ in range(min(due, FLOOD_BURST)):
                self.bus.send(can.Message(arbitration_id=injection.frame_id, is_extended_id=False, data=bytes(8)))
                flood.sent += 1
                self.frames_sent += 1
