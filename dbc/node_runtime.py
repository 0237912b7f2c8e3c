"""The thin shell every bus node shares: receive + check, send, heartbeat, partner timeouts, stop.

A node process is: open the bus, then loop receive -> decode (``dbc.codec.RxMonitor``: E2E and
timeouts) -> step (a pure function of ``ecu.corner_ecu`` / ``ecu.supervisor_ecu`` /
``plant_sim.simulation``) -> encode -> send. This module holds the parts that are the same for
all of them; it knows no algorithm. SIGINT/SIGTERM set ``stop_requested``; the node finishes its
loop and closes the bus. (A node made in another thread, as the in-process node-loop tests do,
installs no signal handler: its owner sets ``stop_requested``.)
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import signal
import sys
import threading
import time

import can

import numpy as np

from dbc.codec import (SYNC_MESSAGE, TIMEOUT_PERIODS, CanCodec, CodecError, RxMonitor, RxResult, counter_of,
                       load_database, next_cycle, value_table, wire_layout)
from dbc.bus import BusError, kernel_drops, network_spec, open_bus, send_frames
from dbc.injection import SENDER_KINDS, InjectionError, TxFaults, parse_injections
from dbc.embedded_bus import EmbeddedBusDown

NODES = wire_layout().nodes  # BU_ order = the TimeoutMask bit order (the DBC's comment)
# the wire's enums, by name from the DBC's VAL_ tables (no value is written here)
_DATABASE = load_database()
_NODE_STATE = value_table(_DATABASE, "HB_PLANT", "NodeState")
STATE_INIT, STATE_WAITING, STATE_RUNNING, STATE_DEGRADED, STATE_STOPPING = (
    _NODE_STATE[name] for name in ("INIT", "WAITING", "RUNNING", "DEGRADED", "STOPPING"))
_RUN_STATE = value_table(_DATABASE, "PLANT_SYNC", "RunState")
RUN_IDLE, RUN_RUNNING, RUN_FINISHED = (_RUN_STATE[name] for name in ("IDLE", "RUNNING", "FINISHED"))
_TIMING_MODE = value_table(_DATABASE, "PLANT_SYNC", "TimingMode")
LOCKSTEP, REALTIME = _TIMING_MODE["LOCKSTEP"], _TIMING_MODE["REALTIME"]


def _partner_messages() -> dict[str, str]:
    """Each node's lead message, whose timeout means the node is gone: its highest-priority cyclic
    message on the ECUs' network (PLANT_SYNC, ECU_xx_OUT, SUP_CMD)."""
    codec = CanCodec()
    ecu_network = codec.networks()[0]
    lead = {}
    for info in sorted(codec.messages(ecu_network), key=lambda m: m.frame_id):
        for sender in info.senders:
            if info.cycle_time_s and sender not in lead:
                lead[sender] = info.name
    return lead


PARTNER_MESSAGE = _partner_messages()


SILENT_FOREVER = np.iinfo(np.int32).max  # periods_silent of a corner never heard


class AppliedSetpoints:
    """Which current setpoint the plant applies at each corner over a period: the one rule the
    plant and every node's FDI and estimator share, so that they agree on what the dampers got.

    Fed with every accepted CurrentSetpoint frame and called at each PLANT_SYNC (the plant: just
    before it sends one), it gives, per corner, the latest setpoint accepted in the last period
    (lockstep) or in the last ``TIMEOUT_PERIODS`` periods (real time, where a late frame is
    bridged by the one before), else 0: a corner whose ECU is away has its damper at 0 A (the
    passive damper). Every node sees the frames in the bus's one order, so every node gets the
    plant's values (a supervisor that assumed the last setpoint of a dead corner instead saw
    its passive damper as a leak). Counted in periods (syncs), not wall-clock time."""

    def __init__(self, n_corners: int):
        # plain lists: four values, once per frame and per sync on every node (numpy's per-call
        # overhead on 4-element arrays was 16 us a sync)
        self.latest = [0] * n_corners
        self.periods_silent = [SILENT_FOREVER] * n_corners
        self._heard = [False] * n_corners

    def setpoint(self, corner: int, raw: int) -> None:
        """An accepted setpoint frame of ``corner`` (raw value)."""
        self.latest[corner] = raw
        self._heard[corner] = True

    def at_sync(self, mode: int) -> np.ndarray:
        """The raw setpoints applied over the period this sync ends (``mode``: PLANT_SYNC.TimingMode)."""
        applied = self.peek(mode)
        silent, heard = self.periods_silent, self._heard
        for i in range(len(silent)):
            silent[i] = 0 if heard[i] else silent[i] + 1
            heard[i] = False
        return applied

    def peek(self, mode: int) -> np.ndarray:
        """What ``at_sync`` would give now, without ending the period."""
        hold = 0 if mode == LOCKSTEP else TIMEOUT_PERIODS - 1
        return np.array([value if (0 if heard else periods + 1) <= hold else 0
                         for value, periods, heard in zip(self.latest, self.periods_silent, self._heard)],
                        dtype=np.int64)


class NodeError(Exception):
    """A node that cannot run; the message is one line for the user."""


class OneLineParser(argparse.ArgumentParser):
    """Bad flags end in one line (NodeError), not a usage dump."""

    def error(self, message):
        raise NodeError(message)


RECEIVE_BATCH = 256  # frames per NodeShell.receive_all at most
# a frame's bus stamp older than this at its reading is taken for another clock's (NodeShell.arrival_s)
ARRIVAL_PLAUSIBLE_S = 60.0
HEARTBEAT_FRESH_SHARE = 0.8  # a heartbeat at least this often (of its receivers' timeout) while cycles run
TIMEOUT_SCALE_ENV = "HIL_TIMEOUT_SCALE"  # the default of every node's --timeout-scale


def timeout_scale(text: str) -> float:
    """``--timeout-scale`` (or $HIL_TIMEOUT_SCALE): a finite factor >= 1."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r} (the flag or ${TIMEOUT_SCALE_ENV})") from None
    if not (math.isfinite(value) and value >= 1.0):
        raise argparse.ArgumentTypeError(f"must be a finite factor >= 1, got {text!r} (the flag or ${TIMEOUT_SCALE_ENV})")
    return value


def add_timeout_scale_argument(parser: argparse.ArgumentParser) -> None:
    """``--timeout-scale F``: every wall-clock window of a node x F (lockstep waits for partners,
    presence windows, E2E and partner timeouts, the plant's stall timeout), for a host much slower
    than the target, where a partner's answer can take longer than the windows are meant for
    (User-Mode Linux: one system call ~90 us, a lockstep cycle 0.1-0.25 s of wall clock: the plant's
    1 s stall timeout and the E2E windows of 10 periods ran out, stalls and cycles stepped without
    an input). Default: $HIL_TIMEOUT_SCALE, else 1."""
    parser.add_argument("--timeout-scale", type=timeout_scale, default=os.environ.get(TIMEOUT_SCALE_ENV, "1"),
                        metavar="F", help=f"every wall-clock timeout x F on a slow host (default "
                                          f"${TIMEOUT_SCALE_ENV}, else 1)")


class NodeShell:
    """Bus, codec and receive bookkeeping of one node (``node`` is its DBC node name).

    The node joins the ECUs' network (``bus_spec``) and receives there; ``other_networks`` names
    further DBC networks it sends on (the plant's truth frames on the bench network): each gets
    the given spec, or None for the one derived from ``bus_spec`` (``dbc.bus.network_spec``).
    ``send`` puts each message on its own network's bus (the DBC's Network attribute)."""

    def __init__(self, node: str, bus_spec: str | None, codec: CanCodec | None = None,
                 listen: tuple[str, ...] | None = None, other_networks: dict[str, str | None] | None = None,
                 inject: list[str] | None = None, timeout_scale: float = 1.0, own_echo: str | None = None):
        if node not in NODES:
            raise NodeError(f"unknown node {node!r}")
        self.node = node
        self.codec = codec or CanCodec()
        try:  # the sender-side fault injections on this node's own messages (dbc.injection)
            injections = parse_injections(inject or [], self.codec, NODES)
        except InjectionError as exc:
            raise NodeError(str(exc)) from None
        foreign = [i.text for i in injections
                   if i.kind in SENDER_KINDS and self.node not in self.codec.info(i.target).senders]
        if foreign:
            raise NodeError(f"--inject {foreign[0]}: {self.node} does not send that message")
        self.tx_faults = TxFaults([i for i in injections if i.kind in SENDER_KINDS], self.codec,
                                  seed=NODES.index(node))
        self._delayed: list[tuple[float, can.BusABC, can.Message]] = []
        self._batch: list[tuple[can.BusABC, can.Message]] | None = None  # inside batch(): frames queued
        self.plant_cycle = -1  # the plant cycle last seen on the bus (PLANT_SYNC): the bench's clock
        self._plant_counter: int | None = None
        self.cycle_s = self.codec.info(SYNC_MESSAGE).cycle_time_s
        self.monitor = RxMonitor(self.codec, timeout_scale=timeout_scale)  # (add_timeout_scale_argument)
        self.partners = tuple(n for n in NODES if n != node)
        # own_echo: a message of this node's that comes back to it from the bus (receive_own_messages),
        # its place among the other nodes' frames being the one they all see (``receive``, ``echo``),
        # checked as its receivers check it, apart from this node's own receive counts
        self._echo_id = self.codec.info(own_echo).frame_id if own_echo else None
        self._sync_id = self.codec.info(SYNC_MESSAGE).frame_id
        self._echo_monitor = RxMonitor(self.codec, timeout_scale=timeout_scale)
        self.echo: RxResult | None = None  # the last frame of own_echo's ID received, checked
        filters = None
        if listen is not None:
            filters = [{"can_id": self.codec.info(name).frame_id, "can_mask": 0x7FF, "extended": False}
                       for name in (*listen, *([own_echo] if own_echo else []))]
        networks = self.codec.networks()
        self.buses: dict[str, can.BusABC] = {}
        try:
            self.bus = self.buses[networks[0]] = open_bus(bus_spec, can_filters=filters,
                                                          receive_own_messages=own_echo is not None)
            for network, spec in (other_networks or {}).items():
                if network not in networks[1:]:
                    raise NodeError(f"the DBC names no network {network!r} besides {networks[0]!r}")
                derived = spec if spec is not None else network_spec(bus_spec, networks.index(network), network)
                # a send-only join: it listens to nothing
                self.buses[network] = open_bus(derived, can_filters=[{"can_id": 0, "can_mask": 0x7FF,
                                                                       "extended": True}])
        except BusError as exc:
            self._shutdown_buses()
            raise NodeError(str(exc)) from None
        except NodeError:
            self._shutdown_buses()
            raise
        self.heartbeat_name = f"HB_{node}"
        self.heartbeat_period_s = self.codec.info(self.heartbeat_name).cycle_time_s or 0.1
        self.heartbeat_cycles = max(1, round(self.heartbeat_period_s / self.cycle_s))  # its period in plant cycles
        # (heartbeat_if_due) the plant's cycles count as running for a heartbeat period (x the scale);
        # meanwhile a heartbeat goes at least every HEARTBEAT_FRESH_SHARE of its receivers' timeout
        self._cycles_running_s = self.heartbeat_period_s * timeout_scale
        self._heartbeat_fresh_s = (HEARTBEAT_FRESH_SHARE * self.monitor.timeout_periods * self.heartbeat_period_s
                                   * timeout_scale)
        self._heartbeat_sent_s = -math.inf
        self._next_heartbeat_cycle = 0
        self._cycle_advanced_s: float | None = None  # when plant_cycle last moved on (heard, or sent)
        self.state = STATE_WAITING
        self.frames_sent = 0
        self.lockstep_inputs_missing: dict[str, int] = {}  # lockstep: input stepped without -> cycles
        self.extra_summary: dict = {}  # the node's own figures for its summary
        self.stop_requested = False
        self.last_heard_s: dict[str, float] = {}
        self.clock_s = time.monotonic()  # the clock as the last receive read it (``receive``)
        self._take_clock_offset()  # (``arrival_s``)
        self._cpu_at_join_s = time.thread_time()  # this node's thread: start-up (imports, kernels) excluded
        if threading.current_thread() is threading.main_thread():  # (a node in a thread is stopped by its owner)
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._on_signal)

    def _on_signal(self, *_):
        self.stop_requested = True

    # -- receive ----------------------------------------------------------------------------
    def receive(self, timeout_s: float, *, intact: bool = False, now_s: float | None = None) -> RxResult | None:
        """The next valid frame of a known message (None on timeout); bad frames are counted.
        With ``intact`` also the frames the profile check accepted but the message's E2E state
        machine holds back (``RxResult.intact``, not ``valid``: their data must not be used).

        ``now_s``: a poll (``timeout_s`` 0) right after another receive, with the clock it read:
        the frames already queued are taken as received then, without reading the clock again (a
        system call each in User-Mode Linux, about 95 us there). ``clock_s`` holds the last reading.

        A frame's E2E windows between frames (a message silent for its timeout, the plant cycle's
        freshness) are judged on its arrival on the bus (``arrival_s``), not on when this node read
        it, so that every receiver takes or rejects it alike: judged at reading, in User-Mode Linux
        at RTF 0.3 (each node descheduled for longer than a window at times; no receive buffer
        overflowing, ``dbc.bus.enlarge_receive_buffer``) the plant took 341 of RR's outputs as OK
        and the supervisor 338, and the supervisor isolated RR at 0.270 s and 1.395 s for an FL
        leak at 5 s (on arrival: 335 each, FL isolated). The node's questions in the present (``partner_timed_out``,
        ``message_recent``, ``heard_recently``) stay on its reading: asked between two reads with
        more frames perhaps queued, a node descheduled for a window would find every partner gone.

        A frame with the ID of the node's ``own_echo`` message (its own, come back, or a foreign one)
        is not returned: checked as the message's receivers check it (the plant cycle this node
        knows), it goes to ``echo`` and the call returns None at once, so that the caller sees
        where it fell among the other frames."""
        polling = now_s is not None
        now = time.monotonic() if now_s is None else now_s
        deadline = now + max(timeout_s, 0.0)
        while True:
            if self._delayed:
                self.flush_delayed()
                now = time.monotonic()
            remaining = deadline - now
            if self._delayed:  # wake up for the next held-back frame
                remaining = min(remaining, self._delayed[0][0] - now)
            frame = self.bus.recv(max(remaining, 0.0))
            if not polling or self._delayed:
                now = time.monotonic()
            self.clock_s = now
            if frame is None:
                if self._delayed and now < deadline:
                    continue
                return None
            arrived = self.arrival_s(frame, now)  # the E2E windows are judged on it, as at every receiver
            if frame.arbitration_id == self._echo_id and not frame.is_extended_id:
                echo_monitor, monitor = self._echo_monitor, self.monitor
                echo_monitor.cycle_counter, echo_monitor.cycle_seen_s = monitor.cycle_counter, monitor.cycle_seen_s
                echo_monitor.cycle_master = monitor.cycle_master
                self.echo = echo = echo_monitor.receive(frame, arrived, raw=True, read_s=now)
                if self._echo_id == self._sync_id and echo is not None and echo.intact:
                    self._own_cycle(int(echo.signals["Counter"]), arrived)
                return None
            try:
                result = self.monitor.receive(frame, arrived, raw=True, read_s=now)
            except CodecError:
                self.monitor.counts.unknown_ids += 1
                result = None
            if result is not None:
                valid = result.valid
                if valid:
                    senders = result.info.senders
                    if senders:
                        self.last_heard_s[senders[0]] = now
                    if result.info.name == SYNC_MESSAGE:
                        counter = int(result.signals["Counter"])
                        self.plant_cycle = next_cycle(max(self.plant_cycle, 0), self._plant_counter, counter)
                        self._plant_counter = counter
                        self._cycle_advanced_s = now
                    return result
                if intact and result.intact:
                    return result
            if now >= deadline:
                return None

    def arrival_s(self, frame: can.Message, read_s: float) -> float:
        """When ``frame`` arrived on the bus, on this node's monotonic clock: its bus's stamp (the
        SocketCAN kernel's, the embedded hub's, python-can's virtual bus's: Unix time, the same
        for every receiver of the frame) less the wall clock's offset, if that falls within
        ``ARRIVAL_PLAUSIBLE_S`` before ``read_s`` (the time it was read); else (no stamp, another
        clock's, a wall clock stepped since the offset was taken) ``read_s``."""
        arrived = frame.timestamp - self._wall_minus_monotonic_s
        return arrived if read_s - ARRIVAL_PLAUSIBLE_S <= arrived <= read_s else read_s

    def _take_clock_offset(self) -> None:
        """The wall clock less the monotonic one (``arrival_s``), taken again at every heartbeat: a
        wall clock stepped (NTP, by hand) misdates at most one heartbeat period of frames."""
        self._wall_minus_monotonic_s = time.time() - time.monotonic()

    def _own_cycle(self, counter: int, now_s: float) -> None:
        """The plant: the cycle of the sync it sent is the current one for its receive checks."""
        self.monitor.cycle_counter, self.monitor.cycle_seen_s = counter, now_s
        self.monitor.cycle_master = True

    def receive_all(self, timeout_s: float, limit: int = RECEIVE_BATCH) -> list[RxResult]:
        """The next valid frame (waiting up to ``timeout_s``) and every one already queued behind it,
        at most ``limit`` (a full batch: more is queued).

        A node that fell behind (busy, or just started) sees its whole backlog at once and can
        answer the latest cycle instead of stale ones."""
        first = self.receive(timeout_s)
        results = []
        while first is not None and len(results) < limit:
            results.append(first)
            first = self.receive(0.0, now_s=self.clock_s)
        return results

    def partner_timed_out(self, partner: str, now_s: float | None = None) -> bool:
        return self.monitor.timed_out(PARTNER_MESSAGE[partner], time.monotonic() if now_s is None else now_s)

    def message_recent(self, name: str, window_s: float, now_s: float | None = None) -> bool:
        """Whether a valid frame of message ``name`` arrived within ``window_s`` (of ``now_s``, or now)."""
        last = self.monitor.last_valid_s(name)
        return last is not None and (time.monotonic() if now_s is None else now_s) - last <= window_s

    def heard_recently(self, partner: str, window_s: float, now_s: float | None = None) -> bool:
        """Whether any valid frame of ``partner`` (heartbeat included) arrived within ``window_s``."""
        heard = self.last_heard_s.get(partner)
        return heard is not None and (time.monotonic() if now_s is None else now_s) - heard <= window_s

    def timeout_mask(self) -> int:
        now = time.monotonic()
        mask = 0
        for bit, partner in enumerate(NODES):
            if partner != self.node and self.partner_timed_out(partner, now):
                mask |= 1 << bit
        return mask

    # -- send -------------------------------------------------------------------------------
    def send(self, name: str, signals: dict, *, cycle: int | None = None, raw: bool = True) -> can.Message:
        network = self.codec.info(name).network
        bus = self.buses.get(network)
        if bus is None:
            raise NodeError(f"{name} travels on the {network} network, which {self.node} has not joined")
        frame = self.codec.encode(name, signals, raw=raw, saturate=True, cycle=cycle)
        if name == SYNC_MESSAGE and cycle is not None:  # the plant: its own sync is the cycle clock
            self.plant_cycle, self._cycle_advanced_s = cycle, self.clock_s
            if self._echo_id != self._sync_id:  # (else from the sync's echo: where the receivers' cycle moves)
                self._own_cycle(counter_of(cycle), time.monotonic())
        self.flush_delayed()
        if not self.tx_faults:
            self._transmit(bus, frame)
            return frame
        for delay_s, outgoing in self.tx_faults.apply(name, frame, max(self.plant_cycle, 0) * self.cycle_s):
            if delay_s > 0:
                self._delayed.append((time.monotonic() + delay_s, bus, outgoing))
            else:
                self._transmit(bus, outgoing)
        return frame

    @contextlib.contextmanager
    def batch(self):
        """Frames sent inside are queued and leave at the end, in their order, each bus's run of
        consecutive frames in one write where the bus can (``send_many``: the embedded bus), so a
        cycle's frames cost the hub and every receiver one wake-up instead of one per frame.
        Per-frame order and content are those of sending them one by one."""
        if self._batch is not None:  # nested: the outer batch sends
            yield
            return
        self._batch = []
        try:
            yield
        finally:
            queued, self._batch = self._batch, None
            for bus, run in itertools.groupby(queued, key=lambda entry: entry[0]):  # (buses compare by identity)
                send_frames(bus, [frame for _, frame in run])

    def _transmit(self, bus: can.BusABC, frame: can.Message) -> None:
        if self._batch is not None:
            self._batch.append((bus, frame))
        else:
            bus.send(frame)
        self.frames_sent += 1

    def flush_delayed(self) -> None:
        """Send the frames a ``delay`` injection held back whose time has come."""
        if not self._delayed:
            return
        now = time.monotonic()
        due = [entry for entry in self._delayed if entry[0] <= now]
        self._delayed = [entry for entry in self._delayed if entry[0] > now]
        for _, bus, frame in due:
            self._transmit(bus, frame)

    def heartbeat_if_due(self, now_s: float | None = None) -> None:
        """Send the heartbeat if it is due (at ``now_s``, or now), on the bench's clock: while the
        plant's cycles run (the plant cycle moved on within one heartbeat period, x the timeout
        scale), at the first cycle of every ``heartbeat_cycles`` (100 ms of plant time), or when
        none has gone out for ``HEARTBEAT_FRESH_SHARE`` of its receivers' timeout (cycles so slow
        that 20 of them would outlast it); otherwise (waiting for the partners, a stall, the
        plant gone) every heartbeat period of the wall clock.
        So a lockstep run carries the DBC's schedule at any speed: paced by the wall clock alone
        a 20 s run at 2.65x real time had 80 heartbeats a node, not 200, and a log of User-Mode
        Linux at 0.17x measured 54.9 % on the ECUs' bus against the schedule's 49.92 %."""
        now = time.monotonic() if now_s is None else now_s
        if self._cycle_advanced_s is not None and now - self._cycle_advanced_s <= self._cycles_running_s:
            if self.plant_cycle < self._next_heartbeat_cycle and now < self._heartbeat_sent_s + self._heartbeat_fresh_s:
                return
        elif now < self._heartbeat_sent_s + self.heartbeat_period_s:
            return
        self._send_heartbeat(now)

    def _send_heartbeat(self, now_s: float) -> None:
        self._heartbeat_sent_s = now_s
        self._take_clock_offset()
        cycles = self.heartbeat_cycles
        self._next_heartbeat_cycle = self.plant_cycle - self.plant_cycle % cycles + cycles
        self.send(self.heartbeat_name, {"NodeState": self.state, "TimeoutMask": self.timeout_mask(),
                                        "E2EErrors": min(self.monitor.counts.errors, 255)})

    def e2e_summary(self) -> dict:
        """The receive checks' counts: totals (``e2e_errors`` = frames rejected, ``e2e``: per kind)
        and, per message with anything but clean frames, its own counts."""
        counts = self.monitor.counts
        return {"e2e_errors": counts.errors, "e2e": counts.as_dict(),
                "e2e_by_message": {name: c.as_dict() for name, c in sorted(self.monitor.per_message.items())
                                   if c.as_dict()["errors"] or c.lost_frames or c.resyncs or c.timeouts}}

    def summary(self) -> dict:
        data = {"node": self.node, "frames_sent": self.frames_sent, **self.e2e_summary(),
                "cpu_on_bus_s": self.cpu_on_bus_s()}
        if self.tx_faults:
            data["frames_injected"] = self.tx_faults.applied
        if self.lockstep_inputs_missing:
            data["lockstep_inputs_missing"] = dict(sorted(self.lockstep_inputs_missing.items()))
        data.update(self.extra_summary)
        return data

    def cpu_on_bus_s(self) -> float:
        """CPU time (user + system) of this node's thread since it joined the bus: its work on the
        bench, without the start-up (imports, compiled kernels) before it (``start_up_done``)."""
        return round(time.thread_time() - self._cpu_at_join_s, 3)

    def start_up_done(self) -> None:
        """A node that loads its compiled kernels after joining the bus: ``cpu_on_bus_s`` from now."""
        self._cpu_at_join_s = time.thread_time()

    def input_missing(self, what: str) -> None:
        """Lockstep: the node steps a cycle without ``what`` of a partner that is present (lost, or
        waited for in vain), so the run may differ from the in-process bench's (counted in the
        summary; ``hil run`` reports it in metrics.json)."""
        self.lockstep_inputs_missing[what] = self.lockstep_inputs_missing.get(what, 0) + 1

    def close(self, summary_path: str | None = None) -> None:
        self.state = STATE_STOPPING
        try:
            self._send_heartbeat(time.monotonic())
        except (can.CanError, CodecError, OSError):
            pass
        dropped = kernel_drops(self.bus)  # (SocketCAN: frames lost at this node's full receive buffer)
        if dropped is not None:
            self.extra_summary["frames_dropped_by_kernel"] = dropped
        self._shutdown_buses()
        if summary_path:
            write_json_atomic(summary_path, self.summary())


    def _shutdown_buses(self) -> None:
        for bus in getattr(self, "buses", {}).values():
            try:
                bus.shutdown()
            except (can.CanError, OSError):
                pass


def write_json_atomic(path: str, data: dict) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as handle:
        json.dump(data, handle, indent=1)
    os.replace(tmp, path)


def run_node(main_loop, describe: str) -> int:
    """Run ``main_loop()`` with one-line errors: bad flags, bus loss and Ctrl-C never print tracebacks."""
    try:
        return int(main_loop() or 0)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except NodeError as exc:
        print(f"{describe}: {exc}", file=sys.stderr)
        return 2
    except EmbeddedBusDown as exc:
        print(f"{describe}: the embedded bus went away: {exc}", file=sys.stderr)
        return 3
    except (can.CanError, OSError) as exc:
        print(f"{describe}: bus error: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}",
              file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130
