"""``hil log``: record every frame on the bus to a candump log and an MCAP file (the bench's candump).

* ``candump.log``: can-utils ``-L`` lines, in the order the frames arrive (the bus order seen by
  one receiver), written by ``hil.candump_log.format_line``;
* ``run.mcap``: one JSON channel per DBC message (``/can/<MESSAGE>``, physical signal values,
  jsonschema), one channel of raw frames (``/can/raw``: id, flags, dlc, base64 data), the DBC as
  an attachment, the run's settings as metadata. SIGINT/SIGTERM end the recording cleanly: the
  frames still queued are drained, then the MCAP file is written and finished.

While recording, a frame costs one receive and one log line; decoding and the MCAP are done at
the end from the frames kept in memory (≈ 100 bytes a frame), so the logger keeps up with the
bus in real time even where the machine is slow (on SocketCAN a reader that falls behind loses
frames when its socket buffer fills, as on a real bus; the buffer is also enlarged to 8 MiB).

Timestamps: ``wall`` = the Unix time of reception (as candump); ``sim`` = simulation time, for
lockstep runs: the logger's start, a whole Unix second (``time_origin_unix_s`` in the MCAP's
settings), plus the cycle index counted from PLANT_SYNC frames times Ts, plus 1 us per frame
within a cycle so the log stays strictly increasing. Epoch-based as candump's, so the can-utils
chain (log2asc, asc2log, canplayer) takes a lockstep log as it takes a recorded one.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import socket as socket_module
import sys
import time
from pathlib import Path

import can

from dbc.bus import open_bus, parse_bus_spec
from dbc.codec import CanCodec, CodecError
from hil.candump_log import format_line

RAW_SCHEMA = {"type": "object", "properties": {
    "id": {"type": "integer"}, "is_extended": {"type": "boolean"}, "is_remote": {"type": "boolean"},
    "is_error": {"type": "boolean"}, "dlc": {"type": "integer"},
    "data": {"type": "string", "contentEncoding": "base64"}}}
FRAME_STEP_S = 1e-6
DRAIN_S = 0.3


def _compression():
    import importlib.util

    from mcap.writer import CompressionType
    return CompressionType.ZSTD if importlib.util.find_spec("zstandard") else CompressionType.NONE


class McapRecorder:
    """One MCAP file: a JSON channel per DBC message and a raw channel."""

    def __init__(self, path: Path, codec: CanCodec, settings: dict):
        from mcap.writer import Writer

        self.handle = open(path, "wb")
        self.writer = Writer(self.handle, compression=_compression())
        self.writer.start(profile="", library="ftc-hil")
        self.codec = codec
        raw_schema = self.writer.register_schema("can_frame", "jsonschema", json.dumps(RAW_SCHEMA).encode())
        self.raw_channel = self.writer.register_channel("/can/raw", "json", raw_schema)
        self.channels: dict[str, int] = {}
        for info in codec.messages():
            props = {name: {"type": "number"} for name in self._signals(info.name)}
            schema = self.writer.register_schema(info.name, "jsonschema",
                                                 json.dumps({"type": "object", "properties": props}).encode())
            self.channels[info.name] = self.writer.register_channel(
                f"/can/{info.name}", "json", schema, {"frame_id": f"0x{info.frame_id:X}"})
        now = time.time_ns()
        self.writer.add_attachment(now, now, codec.dbc_path.name, "text/x-dbc", codec.dbc_path.read_bytes())
        self.writer.add_metadata("run_settings", {k: str(v) for k, v in settings.items()})
        self.sequence = 0

    def _signals(self, name: str) -> list[str]:
        message = self.codec.database.get_message_by_name(name)
        return [s.name for s in message.signals]

    def add(self, t_s: float, frame: can.Message) -> None:
        ns = int(round(t_s * 1e9))
        self.sequence += 1
        raw = {"id": frame.arbitration_id, "is_extended": frame.is_extended_id, "is_remote": frame.is_remote_frame,
               "is_error": frame.is_error_frame, "dlc": frame.dlc, "data": base64.b64encode(bytes(frame.data)).decode()}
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
        self.writer.add_message(self.channels[info.name], ns, json.dumps(signals).encode(), ns, self.sequence)

    def finish(self) -> None:
        self.writer.finish()
        self.handle.close()


class BusLogger:
    def __init__(self, bus, codec: CanCodec, out_dir: Path, channel_name: str, time_base: str, settings: dict):
        self.bus, self.codec = bus, codec
        self.channel_name = channel_name
        self.time_base = time_base
        self.period_s = codec.info("PLANT_SYNC").cycle_time_s
        self.sync_id = codec.info("PLANT_SYNC").frame_id
        self.log = open(out_dir / "candump.log", "w", buffering=1 << 16)
        self.origin_s = 0 if time_base == "wall" else int(time.time())  # sim time's Unix origin
        self.mcap_path = out_dir / "run.mcap"
        self.settings = settings if time_base == "wall" else {**settings, "time_origin_unix_s": self.origin_s}
        self.kept: list[tuple[float, can.Message]] = []
        self.frames = 0
        self.cycle = -1
        self.last_counter = None
        self.last_t = -FRAME_STEP_S
        self.stop_requested = False

    def _timestamp(self, frame: can.Message) -> float:
        if self.time_base == "wall":
            return time.time()
        if frame.arbitration_id == self.sync_id and not frame.is_extended_id:
            try:
                counter = int(self.codec.decode(frame.arbitration_id, frame.data, raw=True)[1]["Counter"])
            except CodecError:
                counter = None
        else:
            counter = None
        if counter is not None:
            step = 1 if self.last_counter is None else ((counter - self.last_counter) & 0xF or 16)
            self.cycle = counter if self.last_counter is None else self.cycle + step
            self.last_counter = counter
            t = max(self.cycle * self.period_s, self.last_t + FRAME_STEP_S)
        else:
            t = self.last_t + FRAME_STEP_S
        self.last_t = t
        return t

    def record(self, frame: can.Message) -> None:
        t = self.origin_s + self._timestamp(frame)
        self.log.write(format_line(t, self.channel_name, frame.arbitration_id, bytes(frame.data),
                                   frame.is_extended_id) + "\n")
        self.kept.append((t, frame))
        self.frames += 1

    def run(self, ready_file: str | None = None) -> int:
        if ready_file:
            Path(ready_file).write_text("ready\n")
        while not self.stop_requested:
            frame = self.bus.recv(0.1)
            if frame is not None:
                self.record(frame)
        deadline = time.monotonic() + DRAIN_S
        while time.monotonic() < deadline:
            frame = self.bus.recv(0.05)
            if frame is not None:
                self.record(frame)
                deadline = time.monotonic() + DRAIN_S
        return self.frames

    def close(self) -> None:
        self.log.close()
        recorder = McapRecorder(self.mcap_path, self.codec, self.settings)
        for t, frame in self.kept:
            recorder.add(t, frame)
        recorder.finish()


def _enlarge_receive_buffer(bus, size: int = 8 << 20) -> None:
    """A larger kernel receive buffer for a SocketCAN logger (bursts while the disk is busy)."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket_module.socket):
        return
    for option in (getattr(socket_module, "SO_RCVBUFFORCE", None), socket_module.SO_RCVBUF):
        if option is None:
            continue
        try:
            sock.setsockopt(socket_module.SOL_SOCKET, option, size)
            return
        except OSError:
            continue


def channel_name_for(spec) -> str:
    """The interface name written in the log: the SocketCAN interface, or ``emb0`` for the embedded bus."""
    if spec.interface == "socketcan" and spec.channel:
        return spec.channel
    return "emb0"


def main(args) -> int:
    """``hil log`` (arguments parsed by ``hil.cli``)."""

    out = Path(args.out)
    spec = parse_bus_spec(args.bus)
    settings = json.loads(args.settings) if args.settings else {}
    codec = CanCodec(args.dbc) if args.dbc else CanCodec()
    bus = open_bus(spec)
    _enlarge_receive_buffer(bus)
    logger = BusLogger(bus, codec, out, channel_name_for(spec), args.time, settings)

    def _stop(*_):
        logger.stop_requested = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        count = logger.run(args.ready_file)
    finally:
        logger.close()
        try:
            bus.shutdown()
        except (can.CanError, OSError):
            pass
    if args.summary:
        tmp = f"{args.summary}.tmp"
        Path(tmp).write_text(json.dumps({"frames_logged": count}) + "\n")
        os.replace(tmp, args.summary)
    print(f"hil log: {count} frames -> {out}/candump.log, {out}/run.mcap", file=sys.stderr)
    return 0
