"""Fault injection on the bus, as CANoe's interaction layer does it: the ``--inject SPEC`` grammar
and the manipulation of a node's own outgoing frames.

    KIND:ARGUMENTS@T[+DUR]        T, DUR in seconds of simulation time (the plant's cycles)

| kind | arguments | where | what happens in [T, T+DUR) |
| --- | --- | --- | --- |
| ``crc`` | MSG | the sender's node shell | its frames go out with a wrong CRC |
| ``repeat`` | MSG | the sender's node shell | it sends its previous frame again (same counter, same data) |
| ``skip`` | MSG:N | the sender's node shell | its alive counter runs N ahead (a jump at T, one back at T+DUR) |
| ``dlc`` | MSG:LEN | the sender's node shell | its frames go out LEN bytes long (cut or zero-padded) |
| ``range`` | MSG:SIGNAL=RAW | the sender's node shell | SIGNAL carries the raw value RAW (CRC valid) |
| ``drop`` | MSG:P | the sender's node shell | each frame is not sent with probability P |
| ``delay`` | MSG:MS | the sender's node shell | each frame goes out MS ms of wall-clock time later |
| ``masquerade`` | MSG:SIGNAL=VALUE | an injector node | frames of MSG with SIGNAL = VALUE (physical), a valid CRC and the next counter, each sent as soon as the genuine frame before it is seen |
| ``flood`` | ID:FPS | an injector node | FPS frames per second of ID (8 zero bytes) |
| ``kill`` | NODE | the bench | SIGKILL (no DUR) |
| ``restart`` | NODE | the bench | the node's process started again (no DUR) |
| ``stop`` | NODE | the bench | SIGSTOP, SIGCONT after DUR seconds of wall-clock time (a frozen node stops simulation time in lockstep) |

MSG is a DBC message name; NODE a DBC node (or LOGGER, the bench's recorder). A bad SPEC is an
InjectionError (one line). ``TxFaults`` applies the sender-side kinds in ``dbc.node_runtime.NodeShell.send``.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass

import can

from dbc.codec import COUNTER_SIGNAL, CanCodec, CodecError

SENDER_KINDS = ("crc", "repeat", "skip", "dlc", "range", "drop", "delay")
INJECTOR_KINDS = ("masquerade", "flood")
PROCESS_KINDS = ("kill", "restart", "stop")
KINDS = SENDER_KINDS + INJECTOR_KINDS + PROCESS_KINDS
LOGGER_NODE = "LOGGER"  # the bench's recorder, a process but not a DBC node
MAX_FLOOD_FPS = 20000
_SPEC = re.compile(r"^(?P<kind>[a-z]+):(?P<args>[^@]+)@(?P<start>[^+]+)(?:\+(?P<duration>.+))?$")


class InjectionError(ValueError):
    """A bad --inject SPEC; the message is one line for the user."""


@dataclass(frozen=True)
class Injection:
    """One parsed --inject SPEC."""

    text: str
    kind: str
    target: str  # message name, node name, or (flood) the frame ID as text
    start_s: float
    duration_s: float | None = None
    number: float | None = None  # N, LEN, P, MS or FPS
    signal: str | None = None
    value: float | None = None  # RAW (range) or VALUE (masquerade)
    frame_id: int | None = None  # flood

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + (self.duration_s or 0.0)

    @property
    def end_s(self) -> float:
        return self.start_s + (self.duration_s or 0.0)


def _number(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InjectionError(f"--inject {spec}: {what} must be a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise InjectionError(f"--inject {spec}: {what} must be finite, got {text!r}")
    return value


def parse_injection(text: str, codec: CanCodec, nodes: tuple[str, ...]) -> Injection:
    """Parse and check one SPEC against the DBC (messages, signals, ranges) and the bench's nodes."""
    match = _SPEC.match(text.strip())
    if not match:
        raise InjectionError(f"--inject {text!r}: expected KIND:ARGUMENTS@T[+DUR], e.g. crc:PLANT_SENSORS_FL@1.0+0.2")
    kind, args = match["kind"], match["args"].split(":")
    if kind not in KINDS:
        raise InjectionError(f"--inject {text}: unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    start = _number(match["start"], "T", text)
    duration = _number(match["duration"], "DUR", text) if match["duration"] is not None else None
    if start < 0:
        raise InjectionError(f"--inject {text}: T must be >= 0 s")
    if kind in ("kill", "restart"):
        if duration is not None:
            raise InjectionError(f"--inject {text}: {kind} takes no +DUR")
    elif duration is None or duration <= 0:
        raise InjectionError(f"--inject {text}: {kind} needs a duration +DUR > 0 s")
    wanted = {"crc": 1, "repeat": 1, "kill": 1, "restart": 1, "stop": 1}.get(kind, 2)
    if len(args) != wanted:
        form = {"skip": "MSG:N", "dlc": "MSG:LEN", "range": "MSG:SIGNAL=RAW", "drop": "MSG:P", "delay": "MSG:MS",
                "masquerade": "MSG:SIGNAL=VALUE", "flood": "ID:FPS"}.get(kind, "MSG" if kind in SENDER_KINDS
                                                                         else "NODE")
        raise InjectionError(f"--inject {text}: {kind} takes {form}")
    if kind in PROCESS_KINDS:
        node = args[0]
        if node not in (*nodes, LOGGER_NODE):
            raise InjectionError(f"--inject {text}: unknown node {node!r}; expected one of "
                                 f"{', '.join((*nodes, LOGGER_NODE))}")
        if kind == "restart" and node in ("PLANT", LOGGER_NODE):
            raise InjectionError(f"--inject {text}: the {'plant is the time master' if node == 'PLANT' else 'logger records the run'}"
                                 f": it cannot be restarted within a run")
        return Injection(text, kind, node, start, duration)
    if kind == "flood":
        try:
            frame_id = int(args[0], 0) if not args[0].lower().startswith("0x") else int(args[0], 16)
        except ValueError:
            raise InjectionError(f"--inject {text}: ID must be an integer (0x... for hex), got {args[0]!r}") from None
        fps = _number(args[1], "FPS", text)
        if not 0 <= frame_id <= 0x7FF:
            raise InjectionError(f"--inject {text}: ID must be an 11-bit identifier 0..0x7FF")
        if not 0 < fps <= MAX_FLOOD_FPS:
            raise InjectionError(f"--inject {text}: FPS must be in (0, {MAX_FLOOD_FPS}]")
        return Injection(text, kind, args[0], start, duration, number=fps, frame_id=frame_id)
    name = args[0]
    try:
        info = codec.info(name)
    except CodecError:
        raise InjectionError(f"--inject {text}: no message {name!r} in {codec.dbc_path.name}") from None
    if kind in ("crc", "repeat", "skip") and info.e2e_data_id is None:
        raise InjectionError(f"--inject {text}: {name} carries no E2E protection to damage")
    if kind == "crc" or kind == "repeat":
        return Injection(text, kind, name, start, duration)
    if kind in ("range", "masquerade"):
        signal, sep, value_text = args[1].partition("=")
        if not sep or signal not in {s.name for s in codec.signals(name)}:
            raise InjectionError(f"--inject {text}: expected SIGNAL=VALUE with a signal of {name}")
        if kind == "masquerade" and signal in ("CRC", COUNTER_SIGNAL):
            raise InjectionError(f"--inject {text}: a masquerade forges data, not {signal}")
        value = _number(value_text, "the value", text)
        if kind == "range":
            if value != int(value):
                raise InjectionError(f"--inject {text}: RAW must be an integer")
            low, high = codec.signal_raw_range(name, signal)
            width_low, width_high = codec.signal_width_range(name, signal)
            if not width_low <= value <= width_high:
                raise InjectionError(f"--inject {text}: raw {int(value)} does not fit {signal}'s bit field "
                                     f"({width_low}..{width_high})")
            if low <= value <= high:
                raise InjectionError(f"--inject {text}: raw {int(value)} lies inside {signal}'s range "
                                     f"{low}..{high}: nothing to inject")
        else:
            low, high = codec.signal_range(name, signal)
            if not low <= value <= high:
                raise InjectionError(f"--inject {text}: {value:g} is outside {signal}'s range {low:g}..{high:g} "
                                     f"(a masquerade sends valid frames; use range: for invalid ones)")
        return Injection(text, kind, name, start, duration, signal=signal, value=value)
    number = _number(args[1], {"skip": "N", "dlc": "LEN", "drop": "P", "delay": "MS"}[kind], text)
    limits = {"skip": (1, 15, True), "dlc": (0, 8, True), "drop": (0, 1, False), "delay": (0, 10000, False)}[kind]
    low, high, integral = limits
    if integral and number != int(number) or not (low <= number <= high) or (kind in ("drop", "delay") and number <= 0):
        raise InjectionError(f"--inject {text}: {kind} takes a {'whole ' if integral else ''}number in "
                             f"{'(' if not integral else '['}{low:g}, {high:g}]")
    if kind == "dlc" and int(number) == info.length:
        raise InjectionError(f"--inject {text}: {name} is {info.length} bytes long already")
    return Injection(text, kind, name, start, duration, number=number)


def parse_injections(texts, codec: CanCodec, nodes: tuple[str, ...]) -> list[Injection]:
    return [parse_injection(text, codec, nodes) for text in texts]


class TxFaults:
    """The sender-side kinds for one node's messages: ``apply`` turns one frame about to be sent
    at simulation time ``t_s`` into what actually goes out: (delay in wall-clock seconds, frame)
    pairs, none for a dropped frame."""

    def __init__(self, injections: list[Injection], codec: CanCodec, seed: int = 0):
        self.by_message: dict[str, list[Injection]] = {}
        for injection in injections:
            if injection.kind in SENDER_KINDS:
                self.by_message.setdefault(injection.target, []).append(injection)
        self.codec = codec
        self.random = random.Random(seed)
        self.previous: dict[str, can.Message] = {}
        self.applied = 0  # frames changed, dropped or delayed

    def __bool__(self) -> bool:
        return bool(self.by_message)

    def apply(self, name: str, frame: can.Message, t_s: float) -> list[tuple[float, can.Message]]:
        active = [i for i in self.by_message.get(name, ()) if i.active(t_s)]
        genuine = frame
        delay = 0.0
        for injection in active:
            kind = injection.kind
            if kind == "drop" and self.random.random() < injection.number:
                self.applied += 1
                self.previous[name] = genuine
                return []
            if kind == "delay":
                delay = injection.number / 1000.0
            elif kind == "crc":
                data = bytearray(frame.data)
                data[0] ^= 0xFF
                frame = _with_data(frame, bytes(data))
            elif kind == "repeat" and name in self.previous:
                frame = genuine = self.previous[name]  # stuck: the last frame before the window, again
            elif kind == "skip":
                raw = self.codec.decode(frame.arbitration_id, frame.data, is_extended=frame.is_extended_id,
                                        raw=True)[1]
                raw[COUNTER_SIGNAL] = int(raw[COUNTER_SIGNAL]) + int(injection.number)
                frame = self.codec.encode_raw_frame(name, raw)
            elif kind == "range":
                raw = self.codec.decode(frame.arbitration_id, frame.data, is_extended=frame.is_extended_id,
                                        raw=True)[1]
                raw[injection.signal] = int(injection.value)
                frame = self.codec.encode_raw_frame(name, raw)
            elif kind == "dlc":
                length = int(injection.number)
                frame = _with_data(frame, (bytes(frame.data) + bytes(8))[:length])
        if active:
            self.applied += 1
        self.previous[name] = genuine
        return [(delay, frame)]


def _with_data(frame: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id, data=data,
                       dlc=len(data), timestamp=frame.timestamp)
