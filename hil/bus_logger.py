"""``hil log``: record every frame on the bench's buses to a candump log and an MCAP file (its candump).

The DBC names two networks: the ECUs' bus (``--bus``) and the bench's instrumentation bus with
the truth frames (``--bench-bus``, default derived from ``--bus``: ``dbc.bus.network_spec``).
Both go into one log, each line under its own interface name, as ``candump -L vcan0 vcan1``
writes them (``emb0`` / ``emb1`` for the embedded bus's two networks).

* ``candump.log``: can-utils ``-L`` lines, in the order the frames arrive (the bus order seen by
  one receiver; the ECUs' bus is read first when both have frames waiting), written by
  ``hil.candump_log.format_line``;
* ``run.mcap``: one JSON channel per DBC message (``/can/<MESSAGE>``, physical signal values,
  jsonschema), one channel of raw frames (``/can/raw``: id, flags, dlc, base64 data, interface),
  the DBC as an attachment, the run's settings as metadata. Written while recording, in chunks
  (``CHUNK_BYTES``, zstd where available), by a process of its own at the lowest CPU priority
  that follows candump.log (``hil.mcap_follower``): a reader sees a file readable up to its last
  complete chunk (``read_mcap_frames``; ``hil analyze`` reads it). When the logger ends
  (SIGINT/SIGTERM: the frames still queued are drained first) or is killed, the follower reads
  the log to its last whole line and finishes the file (summary, footer). candump.log is written
  through once per cycle (at each PLANT_SYNC), so a logger killed outright loses at most the
  cycle it was in; ``mcap_from_log`` rebuilds a complete run.mcap from it (``hil run`` does if
  run.mcap is unfinished after its logger died, and the logger itself if other work on the machine
  starves the follower after the run: ``BusLogger.finish_mcap``).

While recording, a frame costs the logger one receive and one log line; the MCAP encoding
(≈ 40 us a frame here) is the follower's, on the CPU the bench leaves idle, so the logger keeps
up with the bus in real time even where the machine is slow (on SocketCAN a reader that falls
behind loses frames when its socket buffer fills, as on a real bus: the buffer is enlarged to
8 MiB where the kernel allows it, and the frames the kernel still dropped are counted, from
SO_MEMINFO, in the summary as ``frames_dropped_by_kernel``).

Timestamps: ``wall`` = the Unix time of reception (as candump); ``sim`` = simulation time, for
lockstep runs: the logger's start, a whole Unix second (``time_origin_unix_s`` in the MCAP's
settings), plus the cycle index counted from PLANT_SYNC frames times Ts (on the bench network:
the cycle TRUTH_SYNC carries, since the two buses' frames may reach the logger in either order),
plus 1 us per frame within a cycle so the log stays strictly increasing. Epoch-based as candump's, so the can-utils
chain (log2asc, asc2log, canplayer) takes a lockstep log as it takes a recorded one.
"""

from __future__ import annotations

import base64
import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message
from mcap.stream_reader import StreamReader

from dbc.bus import BusSpec, kernel_drops, network_spec, open_bus, parse_bus_spec, receive_buffer_bytes
from dbc.codec import CanCodec, CodecError, nearest_cycle, next_cycle
from hil.candump_log import LogFrame, format_line, read_log

RAW_SCHEMA = {"type": "object", "properties": {
    "id": {"type": "integer"}, "is_extended": {"type": "boolean"}, "is_remote": {"type": "boolean"},
    "is_error": {"type": "boolean"}, "dlc": {"type": "integer"},
    "data": {"type": "string", "contentEncoding": "base64"},
    "channel": {"type": "string", "description": "the interface it was logged on, as in candump.log"}}}
MCAP_MAGIC = b"\x89MCAP0\r\n"  # begins and ends a complete MCAP file
CHUNK_BYTES = 256 << 10  # an MCAP chunk before compression: ~1 000 frames, 0.1 s of a full bus
EVENT_SCHEMA = {"type": "object", "properties": {
    "kind": {"type": "string", "description": "state (a value-table signal changed) or fault (leak onset, truth)"},
    "source": {"type": "string", "description": "the DBC message it was seen in"},
    "text": {"type": "string"}}}
FRAME_STEP_S = 1e-6
DRAIN_S = 0.3
# the logger stops a follower that gets less than this share of a core over this window after the
# run (other work starves it: it runs at nice 19 where it cannot return to the logger's priority)
# and rebuilds run.mcap itself; on an idle machine the follower gets a whole core
FOLLOWER_STARVED_SHARE = 0.2
FOLLOWER_STARVED_WINDOW_S = 2.0


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a running process, from /proc (None where there is none)."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def message_schema(comment: str, signals) -> dict:
    """A message's JSON schema from the DBC (``dbc.codec.SignalInfo``): units, ranges, comments, labels."""
    props = {}
    for sig in signals:
        described = [sig.comment] if sig.comment else []
        if sig.minimum is not None and sig.maximum is not None:
            described.append(f"range {sig.minimum:g}..{sig.maximum:g}" + (f" {sig.unit}" if sig.unit else ""))
        prop = {"type": "number", "description": "; ".join(described) or sig.name}
        if sig.unit:
            prop["x-unit"] = sig.unit
        if sig.choices:
            labels = ", ".join(f"{raw} = {label}" for raw, label in sorted(sig.choices.items()))
            prop["description"] += f"; values: {labels}"
            props[f"{sig.name}Name"] = {"type": "string", "enum": list(sig.choices.values()),
                                        "description": f"the name of {sig.name}'s value (DBC value table)"}
        props[sig.name] = prop
    schema = {"type": "object", "properties": props}
    if comment:
        schema["description"] = comment
    return schema


def _compression():
    import importlib.util

    from mcap.writer import CompressionType
    return CompressionType.ZSTD if importlib.util.find_spec("zstandard") else CompressionType.NONE


class McapRecorder:
    """One MCAP file: a JSON channel per DBC message, a raw channel and an events channel.

    Each message's JSON schema carries, from the DBC, the message's comment and per signal its
    unit, range and comment (``description``, and the unit as ``x-unit``); a signal with a value
    table also gets a string field ``<signal>Name`` holding the value's name. ``/events``: one
    message per change of any value-table signal (node states, FTC state, isolated corner, corner
    modes, run state) and per leak onset seen in the truth (TRUTH_FDELTA turning non-zero), so a
    timeline (Foxglove's event panel, or any MCAP reader) shows what happened when."""

    def __init__(self, path: Path, codec: CanCodec, settings: dict):
        from mcap.writer import Writer

        self.handle = open(path, "wb")
        self.writer = Writer(self.handle, compression=_compression(), chunk_size=CHUNK_BYTES)
        self.writer.start(profile="", library="ftc-hil")
        self.codec = codec
        raw_schema = self.writer.register_schema("can_frame", "jsonschema", json.dumps(RAW_SCHEMA).encode())
        self.raw_channel = self.writer.register_channel("/can/raw", "json", raw_schema)
        events_schema = self.writer.register_schema("bench_event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        self.events_channel = self.writer.register_channel("/events", "json", events_schema)
        self.channels: dict[str, int] = {}
        self.choices: dict[str, dict[str, dict[int, str]]] = {}
        for info in codec.messages():
            signals = codec.signals(info.name)
            self.choices[info.name] = {sig.name: sig.choices for sig in signals if sig.choices}
            schema = self.writer.register_schema(info.name, "jsonschema", json.dumps(message_schema(
                codec.message_comment(info.name), signals)).encode())
            self.channels[info.name] = self.writer.register_channel(
                f"/can/{info.name}", "json", schema, {"frame_id": f"0x{info.frame_id:X}", "network": info.network})
        now = time.time_ns()
        self.writer.add_attachment(now, now, codec.dbc_path.name, "text/x-dbc", codec.dbc_path.read_bytes())
        self.writer.add_metadata("run_settings", {k: str(v) for k, v in settings.items()})
        self.sequence = 0
        self.last_choice: dict[tuple[str, str], str] = {}
        self.leaking: set[str] = set()
        self.events = 0

    def _event(self, ns: int, kind: str, source: str, text: str) -> None:
        self.sequence += 1
        self.events += 1
        body = {"kind": kind, "source": source, "text": text}
        self.writer.add_message(self.events_channel, ns, json.dumps(body).encode(), ns, self.sequence)

    def add(self, t_s: float, frame: can.Message, channel: str | None = None) -> None:
        ns = int(round(t_s * 1e9))
        self.sequence += 1
        raw = {"id": frame.arbitration_id, "is_extended": frame.is_extended_id, "is_remote": frame.is_remote_frame,
               "is_error": frame.is_error_frame, "dlc": frame.dlc, "data": base64.b64encode(bytes(frame.data)).decode()}
        if channel is not None:
            raw["channel"] = channel
        self.writer.add_message(self.raw_channel, ns, json.dumps(raw).encode(), ns, self.sequence)
        if frame.is_error_frame or frame.is_remote_frame:
            return
        info = self.codec.lookup(frame.arbitration_id, frame.is_extended_id)
        if info is None:
            return
        try:
            _, signals = self.codec.decode(frame.arbitration_id, frame.data, is_extended=frame.is_extended_id)
        except CodecError:
            return
        if not self.codec.crc_ok(info, frame.data):  # a frame the receivers reject is no event
            self.writer.add_message(self.channels[info.name], ns, json.dumps(signals).encode(), ns, self.sequence)
            return
        for name, table in self.choices[info.name].items():
            label = table.get(int(signals[name]), f"undefined {int(signals[name])}")
            signals[f"{name}Name"] = label
            previous = self.last_choice.get((info.name, name))
            if label != previous:
                self.last_choice[(info.name, name)] = label
                text = f"{info.name}.{name}: {previous} -> {label}" if previous else f"{info.name}.{name}: {label}"
                self._event(ns, "state", info.name, text)
        if info.name == "TRUTH_FDELTA":
            for name, value in signals.items():
                if value != 0 and name not in self.leaking:
                    self.leaking.add(name)
                    self._event(ns, "fault", info.name, f"leak onset (truth): {name.removeprefix('FDelta')}")
        self.writer.add_message(self.channels[info.name], ns, json.dumps(signals).encode(), ns, self.sequence)

    def add_logged(self, frame: LogFrame) -> None:
        """A frame as a candump log holds it (its time, interface and bytes)."""
        self.add(frame.timestamp_s, can.Message(arbitration_id=frame.can_id, is_extended_id=frame.is_extended,
                                                is_remote_frame=frame.is_remote, is_error_frame=frame.is_error,
                                                data=frame.data, dlc=len(frame.data)), frame.channel)

    def flush(self) -> None:
        """Hand the chunks written so far to the operating system (a killed logger keeps them)."""
        self.handle.flush()

    def finish(self) -> None:
        self.writer.finish()
        self.handle.close()


class BusLogger:
    """``buses``: (bus, interface name in the log) per DBC network, the ECUs' first."""

    def __init__(self, buses: list[tuple[can.BusABC, str]], codec: CanCodec, out_dir: Path, time_base: str,
                 settings: dict):
        self.buses, self.codec = buses, codec
        self.time_base = time_base
        self.period_s = codec.info("PLANT_SYNC").cycle_time_s
        self.sync_id = codec.info("PLANT_SYNC").frame_id
        self.truth_sync_id = codec.info("TRUTH_SYNC").frame_id
        self.truth_cycle_modulo = codec.signal_modulo("TRUTH_SYNC", "Cycle")
        self.out_dir = out_dir
        self.log = open(out_dir / "candump.log", "w", buffering=1 << 16)
        self.origin_s = 0 if time_base == "wall" else int(time.time())  # sim time's Unix origin
        self.mcap_path = out_dir / "run.mcap"
        self.settings = settings if time_base == "wall" else {**settings, "time_origin_unix_s": self.origin_s}
        self.follower: subprocess.Popen | None = None  # writes run.mcap from candump.log (run())
        self.frames = 0
        self.cycle = -1
        self.bench_cycle = -1
        self.last_counter = None
        self.last_t = -FRAME_STEP_S
        self.stop_requested = False

    def _counter(self, frame: can.Message, signal: str) -> int | None:
        try:
            return int(self.codec.decode(frame.arbitration_id, frame.data, raw=True)[1][signal])
        except (CodecError, KeyError):
            return None

    def _timestamp(self, frame: can.Message, network: int) -> float:
        if self.time_base == "wall":
            return time.time()
        cycle_t = None
        if network == 0 and frame.arbitration_id == self.sync_id and not frame.is_extended_id:
            counter = self._counter(frame, "Counter")
            if counter is not None:
                self.cycle = next_cycle(self.cycle, self.last_counter, counter)
                self.last_counter = counter
                cycle_t = self.cycle * self.period_s
        elif network > 0 and frame.arbitration_id == self.truth_sync_id and not frame.is_extended_id:
            value = self._counter(frame, "Cycle")
            if value is not None:  # the cycle nearest the ECU bus's, modulo the signal's range
                self.bench_cycle = nearest_cycle(value, self.truth_cycle_modulo, self.cycle)
        if network > 0 and self.bench_cycle >= 0:
            cycle_t = self.bench_cycle * self.period_s
        t = max(cycle_t, self.last_t + FRAME_STEP_S) if cycle_t is not None else self.last_t + FRAME_STEP_S
        self.last_t = t
        return t

    def _next(self, timeout_s: float) -> tuple[can.Message, int] | None:
        """The next frame of any network (the ECUs' bus first) and its network's index."""
        for index, (bus, _) in enumerate(self.buses):
            frame = bus.recv(0.0)
            if frame is not None:
                return frame, index
        try:
            select.select([bus for bus, _ in self.buses], [], [], timeout_s)
        except (OSError, ValueError, NotImplementedError):  # a bus without a file descriptor
            frame = self.buses[0][0].recv(timeout_s / len(self.buses))
            return (frame, 0) if frame is not None else None
        for index, (bus, _) in enumerate(self.buses):
            frame = bus.recv(0.0)
            if frame is not None:
                return frame, index
        return None

    def record(self, frame: can.Message, network: int = 0) -> None:
        t = self.origin_s + self._timestamp(frame, network)
        self.log.write(format_line(t, self.buses[network][1], frame.arbitration_id, bytes(frame.data),
                                   frame.is_extended_id) + "\n")
        self.frames += 1
        if network == 0 and frame.arbitration_id == self.sync_id:  # written through once per cycle
            self.log.flush()

    def start_follower(self) -> None:
        """The MCAP follower on candump.log (``hil.mcap_follower``), its pipe from this process open."""
        self.follower = subprocess.Popen(
            [sys.executable, "-m", "hil.mcap_follower", str(self.out_dir / "candump.log"), str(self.mcap_path),
             "--dbc", str(self.codec.dbc_path), "--settings", json.dumps(self.settings)], stdin=subprocess.PIPE)

    def run(self, ready_file: str | None = None) -> int:
        self.start_follower()
        if ready_file:
            Path(ready_file).write_text("ready\n")
        while not self.stop_requested:
            received = self._next(0.1)
            if received is not None:
                self.record(*received)
        deadline = time.monotonic() + DRAIN_S
        while time.monotonic() < deadline:
            received = self._next(0.05)
            if received is not None:
                self.record(*received)
                deadline = time.monotonic() + DRAIN_S
        return self.frames

    def close_log(self) -> None:
        """candump.log complete (the frames counted, the summary can be written)."""
        self.log.close()

    def finish_mcap(self) -> bool:
        """run.mcap finished by the follower (or, without one, from the log): after the summary,
        since the follower runs at the lowest CPU priority and may take a while on a busy machine.
        A follower that other work starves (under ``FOLLOWER_STARVED_SHARE`` of a core over
        ``FOLLOWER_STARVED_WINDOW_S``, by its CPU time in /proc) is stopped and run.mcap rebuilt
        from candump.log here, at the logger's priority; returns whether that happened."""
        if self.follower is None:
            mcap_from_log(self.out_dir / "candump.log", self.mcap_path, self.codec, self.settings)
            return False
        self.follower.stdin.close()  # the follower reads the log to its end and finishes the file
        # the run is over: the follower at this process's priority where the kernel allows it (root;
        # a follower at SCHED_IDLE beside busy work may not get the CPU to leave it by itself)
        try:
            os.sched_setscheduler(self.follower.pid, os.SCHED_OTHER, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, self.follower.pid, os.getpriority(os.PRIO_PROCESS, 0))
        except (AttributeError, OSError):
            pass
        while True:
            before = process_cpu_s(self.follower.pid)
            try:
                self.follower.wait(FOLLOWER_STARVED_WINDOW_S)
                return False
            except subprocess.TimeoutExpired:
                pass
            after = process_cpu_s(self.follower.pid)
            if before is not None and after is not None \
                    and after - before < FOLLOWER_STARVED_SHARE * FOLLOWER_STARVED_WINDOW_S:
                break
        self.follower.kill()
        self.follower.wait()
        mcap_from_log(self.out_dir / "candump.log", self.mcap_path, self.codec, self.settings)
        return True


class McapFormatError(ValueError):
    """A file that is not a readable MCAP file of ``hil log`` (one line for the user)."""


def mcap_complete(path: Path) -> bool:
    """Whether an MCAP file was finished (it ends with the magic after its footer)."""
    try:
        with open(path, "rb") as handle:
            handle.seek(0, os.SEEK_END)
            if handle.tell() < 2 * len(MCAP_MAGIC):
                return False
            handle.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return handle.read() == MCAP_MAGIC
    except OSError:
        return False


def read_mcap_frames(handle, source: str = "run.mcap") -> tuple[list[LogFrame], bool]:
    """The raw frames (``/can/raw``) of an MCAP file in order, and whether the file is complete.
    A file whose writer was killed is read up to its last complete chunk. Raises McapFormatError
    (one line) for a file that is not MCAP or whose raw records are damaged."""
    frames: list[LogFrame] = []
    topics: dict[int, str] = {}
    try:
        for record in StreamReader(handle).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message) and topics.get(record.channel_id) == "/can/raw":
                body = json.loads(record.data)
                seconds, micros = divmod(round(record.log_time / 1000), 1_000_000)  # as candump.log
                data = base64.b64decode(body["data"])
                frames.append(LogFrame(seconds + micros * 1e-6, f"{seconds:010d}.{micros:06d}",
                                       str(body.get("channel", "mcap")), int(body["id"]), bool(body["is_extended"]),
                                       data, bool(body.get("is_remote")), bool(body.get("is_error")),
                                       dlc=int(body["dlc"]) if int(body["dlc"]) != len(data) else None))
            elif isinstance(record, Footer):
                return frames, True
    except (McapError, EOFError, struct.error):
        if not frames and not topics:
            raise McapFormatError(f"{source} is not a readable MCAP file: it breaks off before its first record") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise McapFormatError(f"{source}: a damaged /can/raw record after {len(frames)} frames ({exc!r})") from None
    return frames, False


def mcap_from_log(log_path: Path, mcap_path: Path, codec: CanCodec, settings: dict) -> int:
    """Rebuild run.mcap from a candump log (its logger died, or none ran), written to a temporary
    file and renamed when complete; returns the frames."""
    tmp = mcap_path.with_name(mcap_path.name + ".tmp")
    recorder = McapRecorder(tmp, codec, {**settings, "rebuilt_from": log_path.name})
    count = 0
    with open(log_path) as handle:
        for frame in read_log(handle, str(log_path)):
            recorder.add_logged(frame)
            count += 1
    recorder.finish()
    os.replace(tmp, mcap_path)
    return count


def channel_name_for(spec: BusSpec, index: int = 0) -> str:
    """The interface name written in the log: the SocketCAN interface, or ``emb0``, ``emb1``, ...
    for the embedded bus's networks."""
    if spec.interface == "socketcan" and spec.channel:
        return spec.channel
    return f"emb{index}"


def main(args) -> int:
    """``hil log`` (arguments parsed by ``hil.cli``)."""

    out = Path(args.out)
    spec = parse_bus_spec(args.bus)
    settings = json.loads(args.settings) if args.settings else {}
    codec = CanCodec(args.dbc) if args.dbc else CanCodec()
    specs = [spec]
    for index, network in enumerate(codec.networks()[1:], start=1):
        specs.append(parse_bus_spec(args.bench_bus) if args.bench_bus else network_spec(spec, index, network))
    buses: list[tuple[can.BusABC, str]] = []
    buffers: list[int | None] = []
    try:
        for index, bus_spec in enumerate(specs):
            bus = open_bus(bus_spec)
            buffers.append(receive_buffer_bytes(bus))  # (open_bus enlarged it)
            buses.append((bus, channel_name_for(bus_spec, index)))
    except Exception:
        _shutdown(buses)
        raise
    logger = BusLogger(buses, codec, out, args.time, settings)

    def _stop(*_):
        logger.stop_requested = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        try:
            count = logger.run(args.ready_file)
            drops = [kernel_drops(bus) for bus, _ in buses]
        finally:
            logger.close_log()
            _shutdown(buses)
        known = [d for d in drops if d is not None]
        if args.summary:  # before run.mcap is finished: a logger killed while it waits keeps its counts
            tmp = f"{args.summary}.tmp"
            Path(tmp).write_text(json.dumps({
                "frames_logged": count, "receive_buffer_bytes": buffers,
                "frames_dropped_by_kernel": sum(known) if known else None}) + "\n")
            os.replace(tmp, args.summary)
    finally:
        rebuilt = logger.finish_mcap()
    if rebuilt:
        print(f"hil log: the MCAP writer got no CPU beside the machine's other work: {out}/run.mcap "
              "rebuilt from candump.log", file=sys.stderr)
    names = " + ".join(name for _, name in buses)
    print(f"hil log: {count} frames ({names}) -> {out}/candump.log, {out}/run.mcap", file=sys.stderr)
    return 0


def _shutdown(buses) -> None:
    for bus, _ in buses:
        try:
            bus.shutdown()
        except (can.CanError, OSError):
            pass
