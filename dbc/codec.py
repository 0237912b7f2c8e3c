"""The one CAN codec: every frame of the project is encoded and decoded here, from the DBC.

* Frames are addressed by message name; IDs, lengths, scales and layouts come from
  ``suspension.dbc`` only.
* E2E protection (AUTOSAR profile 2: ``profile2_crc``, table-driven, the same values as
  ``cantools.autosar.end_to_end.compute_profile2_crc``, a test compares them): for every
  message whose DBC attribute ``E2EProfile`` is ``P02`` the codec fills the 4-bit ``Counter``
  (per message, per codec instance) and the ``CRC`` (CRC8H2F over bytes 1.. plus the message's
  ``E2EDataID``; the same data ID for all 16 counter values). Callers never pass them.
* ``RxMonitor`` checks every received frame with AUTOSAR E2E profile 2 semantics (its docstring):
  LENGTH_ERROR, CRC_ERROR, RANGE_ERROR, then the alive counter against the last accepted one:
  OK, OK_SOME_LOST (data usable), REPEATED, WRONG_SEQUENCE (data not used; resynchronised only
  by a run of frames continuing the new sequence, never by adopting a rejected frame's counter),
  and flags a message as timed out after ``TIMEOUT_PERIODS`` cycle periods without a valid frame
  (the opendbc convention); over the checks, per message, the profile's state machine (NODATA,
  INIT, VALID, INVALID over a window of the last checks): data is used only while VALID.
  Per-message parameters are DBC attributes (``E2EMaxDeltaCounter``, ``E2ESyncCounterInit``, the
  state machine's ``E2EWindowSize``, ``E2EMinOkState*``, ``E2EMaxErrorState*``). Time is passed in
  explicitly.

Rounding: physical values are converted to raw integers by cantools (round half to even).
"""

from __future__ import annotations

import collections
import enum
import functools
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable

import can
import numba
import cantools
import numpy as np

DEFAULT_DBC_PATH = Path(__file__).with_name("suspension.dbc")
E2E_SIGNALS = ("CRC", "Counter")
COUNTER_SIGNAL = "Counter"
KMH_TO_MPS = 1.0 / 3.6  # speeds travel in km/h (VEHICLE_SPEED), the nodes compute in m/s
SYNC_MESSAGE = "PLANT_SYNC"  # the plant's cycle marker: its counter is every node's cycle clock
NETWORK_ATTRIBUTE = "Network"  # message attribute: the bus a message travels on (ENUM, first = the ECUs')
MAX_DELTA_ATTRIBUTE = "E2EMaxDeltaCounter"  # counter steps a receiver accepts (1: no frame may be missing)
SYNC_ATTRIBUTE = "E2ESyncCounterInit"  # frames continuing a new sequence before its data is used again
COUNTER_SOURCE_ATTRIBUTE = "E2ECounterSource"  # Sequence (the sender's own) or PlantCycle (the cycle mod 16)
# the E2E state machine's parameters (AUTOSAR E2E_SMConfigType), message attributes with DBC defaults
STATE_MACHINE_ATTRIBUTES = {"window_size": "E2EWindowSize", "min_ok_init": "E2EMinOkStateInit",
                            "max_error_init": "E2EMaxErrorStateInit", "min_ok_valid": "E2EMinOkStateValid",
                            "max_error_valid": "E2EMaxErrorStateValid", "min_ok_invalid": "E2EMinOkStateInvalid",
                            "max_error_invalid": "E2EMaxErrorStateInvalid"}
TIMEOUT_PERIODS = 10


class CodecError(ValueError):
    """A frame that cannot be encoded or decoded, or a DBC that cannot be used."""


def load_database(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load a DBC strictly (overlapping signals, bad lengths and syntax errors are refused); the
    project's own DBC (no path) is parsed once per process and shared (nothing modifies it)."""
    if path is None:
        return _project_database()
    return _parse_database(Path(path))


@functools.lru_cache(maxsize=1)
def _project_database() -> cantools.database.can.Database:
    return _parse_database(DEFAULT_DBC_PATH)


def _parse_database(path: Path) -> cantools.database.can.Database:
    try:
        database = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except FileNotFoundError:
        raise CodecError(f"DBC file {path} does not exist") from None
    except OSError as exc:
        raise CodecError(f"cannot read DBC file {path}: {exc.strerror}") from None
    except Exception as exc:  # cantools raises several parser error types
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CodecError(f"DBC file {path} is malformed: {first_line}") from None
    if not database.messages:
        raise CodecError(f"DBC file {path} defines no messages")
    return database


def value_table(database, message: str, signal: str) -> dict[str, int]:
    """A signal's VAL_ table as {name: raw value}, so that no enum value is written in Python."""
    try:
        choices = database.get_message_by_name(message).get_signal_by_name(signal).choices
    except KeyError:
        raise CodecError(f"DBC has no signal {message}.{signal}") from None
    if not choices:
        raise CodecError(f"DBC signal {message}.{signal} has no value table")
    return {str(name): int(raw) for raw, name in choices.items()}


def _attribute(message, name: str):
    """A DBC message attribute's value (ENUM attributes as their text), or None."""
    dbc = message.dbc
    if dbc is None or name not in dbc.attributes:
        return None
    attr = dbc.attributes[name]
    if attr.definition.type_name == "ENUM":
        return attr.definition.choices[attr.value]
    return attr.value


def _int_attribute(database, message, name: str, fallback: int) -> int:
    """An INT message attribute: the message's value, else the DBC's default, else ``fallback``."""
    value = _attribute(message, name)
    if value is None:
        definitions = database.dbc.attribute_definitions if database.dbc is not None else {}
        definition = definitions.get(name)
        value = definition.default_value if definition is not None else None
    try:
        return int(value) if value is not None else fallback
    except (TypeError, ValueError):
        raise CodecError(f"DBC attribute {name} of {message.name} must be an integer, got {value!r}") from None


def _networks(database) -> tuple[str, ...]:
    """The Network attribute's values in definition order (the default first); one unnamed bus
    (``("Ecu",)``) for a DBC without the attribute."""
    definitions = database.dbc.attribute_definitions if database.dbc is not None else {}
    definition = definitions.get(NETWORK_ATTRIBUTE)
    if definition is None:
        return ("Ecu",)
    if definition.type_name != "ENUM" or not definition.choices:
        raise CodecError(f"DBC attribute {NETWORK_ATTRIBUTE} must be an ENUM of network names")
    names = tuple(str(c) for c in definition.choices)
    default = definition.default_value
    if default in names and default != names[0]:
        names = (default, *(n for n in names if n != default))
    return names


@dataclass(frozen=True)
class StateMachineConfig:
    """The E2E state machine of one message (AUTOSAR E2E_SMConfigType; ``RxMonitor``): over the
    last ``window_size`` checks, OK = frames the profile check accepted, errors = CRC, length and
    range errors (repeated and wrong-sequence frames are neither)."""

    window_size: int = 1
    min_ok_init: int = 1  # INIT -> VALID with at least this many OK ...
    max_error_init: int = 0  # ... and at most this many errors (more: INVALID)
    min_ok_valid: int = 1  # VALID stays VALID with at least this many OK ...
    max_error_valid: int = 0  # ... and at most this many errors, else INVALID
    min_ok_invalid: int = 1  # INVALID -> VALID with at least this many OK ...
    max_error_invalid: int = 0  # ... and at most this many errors

    def problem(self) -> str | None:
        """What makes the parameters unusable (None: they are fine)."""
        n = self.window_size
        if not 1 <= n <= 16:
            return "E2EWindowSize must be 1..16"
        for name, value in ((a, getattr(self, a)) for a in STATE_MACHINE_ATTRIBUTES if a != "window_size"):
            if not 0 <= value <= n:
                return f"{STATE_MACHINE_ATTRIBUTES[name]} must be 0..E2EWindowSize ({n})"
        if min(self.min_ok_init, self.min_ok_valid, self.min_ok_invalid) < 1:
            return "E2EMinOkState* must be at least 1 (else data would be used without any OK frame)"
        return None


@dataclass(frozen=True)
class MessageInfo:
    """What the rest of the code may know about a message, all read from the DBC."""

    name: str
    frame_id: int
    is_extended: bool
    length: int
    cycle_time_s: float | None
    senders: tuple[str, ...]
    e2e_data_id: int | None  # None: not E2E protected
    network: str  # the DBC's Network attribute: the bus it travels on (CanCodec.networks())
    max_delta_counter: int = 1  # E2EMaxDeltaCounter: accepted counter step (RxMonitor)
    sync_counter_init: int = 1  # E2ESyncCounterInit: frames to resynchronise after a wrong sequence
    counter_is_cycle: bool = False  # E2ECounterSource PlantCycle: the counter names the plant cycle
    state_machine: StateMachineConfig = StateMachineConfig()


@dataclass(frozen=True)
class SignalInfo:
    """A signal's description for tools (MCAP schemas, reports), read from the DBC."""

    name: str
    unit: str
    comment: str
    minimum: float | None
    maximum: float | None
    choices: dict[int, str]  # VAL_ table, raw value -> name (empty: none)


class E2EStatus(enum.Enum):
    """A received frame's check result (AUTOSAR E2E profile 2 status names, plus length and range)."""

    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"  # 1 < counter step <= E2EMaxDeltaCounter, or a completed resynchronisation
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"  # counter step > E2EMaxDeltaCounter: data not used
    CRC_ERROR = "crc_error"
    LENGTH_ERROR = "length_error"  # DLC is not the DBC's length
    RANGE_ERROR = "range_error"  # a signal's raw value outside its DBC [min, max]
    UNPROTECTED = "unprotected"


class E2EState(enum.Enum):
    """A message's E2E state machine state at a receiver (AUTOSAR E2E_SMStateType)."""

    NODATA = "nodata"  # nothing received yet, or nothing intact for the message's timeout
    INIT = "init"
    VALID = "valid"  # data usable
    INVALID = "invalid"


def _crc8h2f_table() -> bytes:
    """CRC8H2F (AUTOSAR: polynomial 0x2F, MSB first) of every byte value."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return bytes(table)


_CRC8H2F = _crc8h2f_table()


def profile2_crc(data: bytes | bytearray, data_id: int) -> int:
    """AUTOSAR E2E profile 2 CRC of a frame: CRC8H2F (start 0xFF, final XOR 0xFF) over bytes 1..
    of ``data`` and then the message's data ID (byte 0 holds the CRC itself)."""
    crc, table = 0xFF, _CRC8H2F
    for byte in data[1:]:
        crc = table[crc ^ byte]
    return table[crc ^ (data_id & 0xFF)] ^ 0xFF


class CanCodec:
    """Encode/decode by message name with E2E fill. One instance per node (it owns tx counters)."""

    def __init__(self, dbc_path: str | Path | None = None):
        self.database = load_database(dbc_path)
        self.dbc_path = Path(dbc_path) if dbc_path is not None else DEFAULT_DBC_PATH
        self._by_name = {}
        self._by_id = {}
        # per message: (signal, raw low, raw high, physical low, physical high, tolerance)
        self._range_limits: dict[str, list[tuple[str, float, float, float, float, float]]] = {}
        # per message, the signals a caller gives: (name, raw limits, physical limits, unit)
        self._tx_plan: dict[str, tuple[tuple[str, tuple, tuple, str | None], ...]] = {}
        # per message whose signals are all little-endian integers (no multiplexing): each signal's
        # (name, start bit, mask, sign bit or 0), to pack and unpack raw values without cantools
        # (tests/test_dbc_codec.py: the same bytes and values as cantools')
        self._bit_plan: dict[str, tuple[tuple[str, int, int, int], ...] | None] = {}
        self._rx_plan: dict = {}  # per message: the bit plan with each signal's raw [min, max] (RxMonitor)
        self.network_names = _networks(self.database)
        for message in self.database.messages:
            data_id = None
            if _attribute(message, "E2EProfile") == "P02":
                names = {s.name for s in message.signals}
                if not set(E2E_SIGNALS) <= names or message.length < 2:
                    raise CodecError(f"DBC message {message.name} is E2E protected but lacks "
                                     f"CRC/Counter signals or is shorter than 2 bytes")
                data_id = int(_attribute(message, "E2EDataID") or 0)
            cycle_ms = message.cycle_time
            info = MessageInfo(message.name, message.frame_id, message.is_extended_frame,
                               message.length, cycle_ms / 1000.0 if cycle_ms else None,
                               tuple(message.senders), data_id,
                               _attribute(message, NETWORK_ATTRIBUTE) or self.network_names[0],
                               _int_attribute(self.database, message, MAX_DELTA_ATTRIBUTE, 1),
                               _int_attribute(self.database, message, SYNC_ATTRIBUTE, 1),
                               _attribute(message, COUNTER_SOURCE_ATTRIBUTE) == "PlantCycle",
                               StateMachineConfig(**{
                                   key: _int_attribute(self.database, message, attribute,
                                                       getattr(StateMachineConfig, key))
                                   for key, attribute in STATE_MACHINE_ATTRIBUTES.items()}))
            if not 1 <= info.max_delta_counter < 1 << 4 or not 0 <= info.sync_counter_init < 1 << 4:
                raise CodecError(f"DBC message {message.name}: {MAX_DELTA_ATTRIBUTE} must be 1..15 and "
                                 f"{SYNC_ATTRIBUTE} 0..15")
            if (problem := info.state_machine.problem()) is not None:
                raise CodecError(f"DBC message {message.name}: {problem}")
            self._range_limits[message.name] = [
                (sig.name, *self._limits(sig, True), *self._limits(sig, False), abs(sig.scale) * 1e-6)
                for sig in message.signals if sig.minimum is not None or sig.maximum is not None]
            skip = E2E_SIGNALS if data_id is not None else ()
            self._tx_plan[message.name] = tuple(
                (sig.name, self._limits(sig, True), self._limits(sig, False), sig.unit)
                for sig in message.signals if sig.name not in skip)
            plain = (not message.is_multiplexed() and all(sig.byte_order == "little_endian" and not sig.is_float
                                                           for sig in message.signals))
            self._bit_plan[message.name] = tuple(
                (sig.name, sig.start, (1 << sig.length) - 1, 1 << (sig.length - 1) if sig.is_signed else 0)
                for sig in message.signals) if plain else None
            limits = {name: (low, high) for name, low, high, *_ in self._range_limits[message.name]}
            self._rx_plan[message.name] = tuple(
                (name, start, mask, sign, *limits.get(name, (-math.inf, math.inf)))
                for name, start, mask, sign in self._bit_plan[message.name]) if plain else None
            self._by_name[message.name] = (message, info)
            self._by_id[(message.frame_id, message.is_extended_frame)] = (message, info)
        self._tx_counters: dict[str, int] = {}
        self.last_saturated: list[str] = []  # signals clamped by the last encode(saturate=True)

    # -- lookup -------------------------------------------------------------------------------
    def info(self, name: str) -> MessageInfo:
        return self._entry(name)[1]

    def messages(self, network: str | None = None) -> list[MessageInfo]:
        """Every message, or those of one network."""
        return [info for _, info in self._by_name.values() if network is None or info.network == network]

    def networks(self) -> tuple[str, ...]:
        """The buses of the DBC (its Network attribute's values), the ECUs' own first."""
        return self.network_names

    def signal_names(self, name: str) -> list[str]:
        """Signals the caller provides (E2E signals excluded for protected messages)."""
        self._entry(name)  # (an unknown name: CodecError)
        return [sig_name for sig_name, *_ in self._tx_plan[name]]

    def signals(self, name: str) -> list[SignalInfo]:
        """Every signal of a message (E2E ones included) with unit, comment, range and value table."""
        message, _ = self._entry(name)
        return [SignalInfo(sig.name, sig.unit or "", str(sig.comment or ""), sig.minimum, sig.maximum,
                           {int(raw): str(label) for raw, label in (sig.choices or {}).items()})
                for sig in message.signals]

    def message_comment(self, name: str) -> str:
        return str(self._entry(name)[0].comment or "")

    def signal_scale(self, name: str, signal: str) -> tuple[float, float]:
        """(factor, offset) of a signal: physical = factor * raw + offset."""
        message, _ = self._entry(name)
        sig = message.get_signal_by_name(signal)
        return float(sig.scale), float(sig.offset)

    def signal_raw_range(self, name: str, signal: str) -> tuple[int, int]:
        """The raw integer range a signal may carry (its physical range, within its bit width)."""
        message, _ = self._entry(name)
        low, high = self._limits(message.get_signal_by_name(signal), True)
        return int(low), int(high)

    def raw_value(self, name: str, signal: str, physical: float) -> int:
        """A physical value as this signal carries it: round half to even, saturated to the range."""
        factor, offset = self.signal_scale(name, signal)
        low, high = self.signal_raw_range(name, signal)
        return int(min(max(round((physical - offset) / factor), low), high))

    def signal_width_range(self, name: str, signal: str) -> tuple[int, int]:
        """The raw values a signal's bit field can hold at all (its DBC range aside)."""
        message, _ = self._entry(name)
        sig = message.get_signal_by_name(signal)
        if sig.is_signed:
            return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
        return 0, (1 << sig.length) - 1

    def signal_modulo(self, name: str, signal: str) -> int:
        """How many raw values a wrapping count signal takes (its raw maximum + 1)."""
        return self.signal_raw_range(name, signal)[1] + 1

    def signal_range(self, name: str, signal: str) -> tuple[float, float]:
        message, _ = self._entry(name)
        sig = message.get_signal_by_name(signal)
        return float(sig.minimum), float(sig.maximum)

    def lookup(self, frame_id: int, is_extended: bool = False) -> MessageInfo | None:
        entry = self._by_id.get((frame_id, is_extended))
        return entry[1] if entry else None

    def _entry(self, name: str):
        try:
            return self._by_name[name]
        except KeyError:
            raise CodecError(f"no message {name!r} in {self.dbc_path.name}") from None

    # -- encode -------------------------------------------------------------------------------
    def encode(self, name: str, signals: dict[str, float], *, raw: bool = False,
               saturate: bool = False, timestamp: float = 0.0, cycle: int | None = None) -> can.Message:
        """A frame of message ``name`` with the given signal values (physical, or raw integers).

        ``cycle``: for a frame sent once per plant cycle, the cycle number; the alive counter is
        then that number mod 16 (so every node's control frames of one cycle carry the same
        counter, and a node that rejoins resumes the common sequence); otherwise the counter
        is this codec's own per-message sequence.

        Every signal except CRC/Counter must be given. Values out of the DBC range raise
        CodecError, unless ``saturate`` is set (then they are clamped to the range, as a sensor
        would saturate; clamped names are in ``last_saturated``).
        """
        message, info = self._entry(name)
        plan = self._tx_plan[name]
        if len(signals) != len(plan) or any(sig_name not in signals for sig_name, *_ in plan):
            expected = self.signal_names(name)
            if info.e2e_data_id is not None and any(s in signals for s in E2E_SIGNALS):
                raise CodecError(f"{name}: CRC and Counter are filled by the codec, not by callers")
            missing = [s for s in expected if s not in signals]
            extra = [s for s in signals if s not in expected]
            parts = []
            if missing:
                parts.append(f"missing {', '.join(missing)}")
            if extra:
                parts.append(f"unknown {', '.join(extra)}")
            raise CodecError(f"{name}: {'; '.join(parts)}")
        values = {}
        self.last_saturated.clear()
        for sig_name, raw_limits, physical_limits, sig_unit in plan:
            value = signals[sig_name]
            if isinstance(value, float) and not math.isfinite(value):
                raise CodecError(f"{name}.{sig_name} = {value} is not a finite number")
            low, high = raw_limits if raw else physical_limits
            if not low <= value <= high:
                if not saturate:
                    unit = "" if raw or not sig_unit else f" {sig_unit}"
                    kind = " (raw)" if raw else ""
                    raise CodecError(f"{name}.{sig_name} = {value:g}{unit}{kind} is outside "
                                     f"[{low:g}, {high:g}]{unit}")
                value = min(max(value, low), high)
                self.last_saturated.append(sig_name)
            values[sig_name] = value
        if info.e2e_data_id is not None:
            counter = counter_of(self._tx_counters.get(name, -1) + 1 if cycle is None else cycle)
            self._tx_counters[name] = counter
            values["Counter"] = counter
            values["CRC"] = 0
        bits = self._bit_plan[name] if raw else None
        if bits is not None and all(type(value) is int for value in values.values()):
            # the raw values lie within their DBC ranges, inside their bit fields: packed directly
            word = 0
            for sig_name, start, mask, _ in bits:
                word |= (values[sig_name] & mask) << start
            data = bytearray(word.to_bytes(info.length, "little"))
        else:
            try:
                data = bytearray(message.encode(values, scaling=not raw, strict=False))
            except Exception as exc:
                raise CodecError(f"{name}: cannot encode: {exc}") from None
        if info.e2e_data_id is not None:
            data[0] = profile2_crc(data, info.e2e_data_id)
        return can.Message(arbitration_id=info.frame_id, is_extended_id=info.is_extended,
                           data=bytes(data), dlc=info.length, timestamp=timestamp)

    def encode_raw_frame(self, name: str, raw_signals: dict) -> can.Message:
        """A frame from raw values of every signal, the alive counter included (taken modulo its
        range), with the CRC computed; no range check. For fault injection only
        (``dbc.injection``): it can make frames a receiver must reject."""
        message, info = self._entry(name)
        values = {sig.name: int(raw_signals[sig.name]) for sig in message.signals}
        if info.e2e_data_id is not None:
            values[COUNTER_SIGNAL] = counter_of(values[COUNTER_SIGNAL])
            values["CRC"] = 0
        try:
            data = bytearray(message.encode(values, scaling=False, strict=False))
        except Exception as exc:
            raise CodecError(f"{name}: cannot encode: {exc}") from None
        if info.e2e_data_id is not None:
            data[0] = profile2_crc(data, info.e2e_data_id)
        return can.Message(arbitration_id=info.frame_id, is_extended_id=info.is_extended, data=bytes(data),
                           dlc=info.length)

    @staticmethod
    def _limits(sig, raw: bool) -> tuple[float, float]:
        low = sig.minimum if sig.minimum is not None else -math.inf
        high = sig.maximum if sig.maximum is not None else math.inf
        if not raw:
            return low, high
        # raw limits: the physical range converted, and never beyond the bit width
        width_low = -(1 << (sig.length - 1)) if sig.is_signed else 0
        width_high = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        raw_low = math.ceil(round((low - sig.offset) / sig.scale, 9)) if math.isfinite(low) else width_low
        raw_high = math.floor(round((high - sig.offset) / sig.scale, 9)) if math.isfinite(high) else width_high
        return max(raw_low, width_low), min(raw_high, width_high)

    # -- decode -------------------------------------------------------------------------------
    def decode(self, frame_id: int, data: bytes, *, is_extended: bool = False,
               raw: bool = False) -> tuple[MessageInfo, dict[str, float]]:
        """(message info, signals) of a frame; numbers only (no choice names), CRC not checked."""
        entry = self._by_id.get((frame_id, is_extended))
        if entry is None:
            raise CodecError(f"frame ID 0x{frame_id:X} is not in {self.dbc_path.name}")
        message, info = entry
        if len(data) < info.length:
            raise CodecError(f"{info.name}: {len(data)} data bytes, the DBC defines {info.length}")
        if raw and self._rx_plan[info.name] is not None:  # the codec's own bit plan, no cantools
            return info, self.decode_checked_raw(info, data[:info.length])[0]
        try:
            values = message.decode(bytes(data[:info.length]), scaling=not raw,
                                    decode_choices=False)
        except Exception as exc:
            raise CodecError(f"{info.name}: cannot decode: {exc}") from None
        return info, values

    def decode_checked_raw(self, info: MessageInfo, data: bytes) -> tuple[dict[str, int], bool]:
        """(raw signals, all within their DBC ranges) of a frame of ``info``'s length: ``decode(raw=True)``
        and ``not out_of_range(raw=True)`` in one pass over the bit plan (a receiver's per-frame path)."""
        plan = self._rx_plan[info.name]
        if plan is None:
            _, values = self.decode(info.frame_id, data, is_extended=info.is_extended, raw=True)
            return values, not self.out_of_range(info, values, raw=True)
        word = int.from_bytes(data, "little")
        values, in_range = {}, True
        for sig_name, start, mask, sign, low, high in plan:
            value = (word >> start) & mask
            if value & sign:
                value -= sign << 1
            values[sig_name] = value
            if not low <= value <= high:
                in_range = False
        return values, in_range

    def out_of_range(self, info: MessageInfo, signals: dict, *, raw: bool) -> list[str]:
        """The signals of a decoded frame (raw or physical values) outside their DBC [min, max]."""
        if raw:
            return [name for name, low, high, *_ in self._range_limits[info.name] if not low <= signals[name] <= high]
        return [name for name, _, _, low, high, tol in self._range_limits[info.name]
                if not low - tol <= signals[name] <= high + tol]

    def crc_ok(self, info: MessageInfo, data: bytes) -> bool:
        """Whether a protected frame's CRC matches (True for unprotected messages)."""
        if info.e2e_data_id is None:
            return True
        return profile2_crc(data[:info.length], info.e2e_data_id) == data[0]


@dataclass(frozen=True)
class WireLayout:
    """Who is on the bus and what a sensor frame holds, read from the DBC (one copy of each fact)."""

    nodes: tuple[str, ...]  # BU_ order, the TimeoutMask bit order: PLANT, ECU_FL..ECU_RR, SUPERVISOR
    corners: tuple[str, ...]  # FL, FR, RL, RR: the corner ECUs' node names without "ECU_"
    sensor_signals: tuple[str, ...]  # the signals of a PLANT_SENSORS_<corner> frame, E2E ones excluded

    def sensor_message(self, corner: str) -> str:
        return f"{SENSOR_MESSAGE_PREFIX}{corner}"


CORNER_NODE_PREFIX = "ECU_"
SENSOR_MESSAGE_PREFIX = "PLANT_SENSORS_"


@functools.lru_cache(maxsize=8)
def wire_layout(database=None) -> WireLayout:
    """The layout of the DBC (default: the project's); a DBC without corner ECUs or sensor frames
    is a CodecError."""
    database = database if database is not None else load_database()
    nodes = tuple(node.name for node in database.nodes)
    corners = tuple(n[len(CORNER_NODE_PREFIX):] for n in nodes if n.startswith(CORNER_NODE_PREFIX))
    if not corners:
        raise CodecError("DBC names no corner ECU node (ECU_<corner>)")
    try:
        sensors = database.get_message_by_name(f"{SENSOR_MESSAGE_PREFIX}{corners[0]}")
    except KeyError:
        raise CodecError(f"DBC has no {SENSOR_MESSAGE_PREFIX}{corners[0]} message") from None
    return WireLayout(nodes, corners, tuple(sig.name for sig in sensors.signals if sig.name not in E2E_SIGNALS))


# -- the alive counter (E2E profile 2: 4 bits) and the plant cycle it stands for ------------------
def _counter_modulo() -> int:
    """The alive counter's range, from the DBC (PLANT_SYNC.Counter: 4 bits, 16 values)."""
    message = load_database().get_message_by_name("PLANT_SYNC")
    return 1 << message.get_signal_by_name(COUNTER_SIGNAL).length


COUNTER_MODULO = _counter_modulo()


def counter_of(cycle: int) -> int:
    """The alive counter of plant cycle ``cycle`` (every node's control frames of it carry it)."""
    return cycle % COUNTER_MODULO


def previous_counter(counter: int) -> int:
    return counter_of(counter - 1)


def next_cycle(cycle: int, last_counter: int | None, counter: int) -> int:
    """The cycle of a once-per-cycle frame after one of ``cycle`` with ``last_counter`` (or the
    counter itself for the first frame): one counter step ahead, a repeated counter a full turn."""
    if last_counter is None:
        return counter
    return cycle + (counter_of(counter - last_counter) or COUNTER_MODULO)


def nearest_cycle(value: int, modulo: int, cycle: int) -> int:
    """The cycle nearest ``cycle`` that is ``value`` modulo ``modulo`` (a wrapped cycle count such
    as TRUTH_SYNC.Cycle, read on another bus, that may come just before or after ``cycle``'s frames)."""
    return value + modulo * round((max(cycle, 0) - value) / modulo)


def latest_cycle_with(counter: int, cycle: int) -> int:
    """The latest cycle at or before ``cycle`` whose alive counter is ``counter``."""
    return cycle - counter_of(cycle - counter)


def sensor_quantiser(codec) -> Callable[[np.ndarray], np.ndarray]:
    """Sensor values as the ECUs decode them from the bus: DBC resolution (round half to even,
    as the codec's encode) and range (saturated); the vector's order is the wire's, signal by
    signal (``WireLayout.sensor_signals``), corner by corner within each."""
    layout = wire_layout(codec.database)
    message = layout.sensor_message(layout.corners[0])
    groups, n = layout.sensor_signals, len(layout.corners)
    lsb = np.repeat([codec.signal_scale(message, g)[0] for g in groups], n)
    low = np.repeat([codec.signal_range(message, g)[0] for g in groups], n)
    high = np.repeat([codec.signal_range(message, g)[1] for g in groups], n)

    def quantise(sensors: np.ndarray) -> np.ndarray:
        return np.rint(np.clip(sensors, low, high) / lsb) * lsb

    def counts(sensors: np.ndarray) -> np.ndarray:
        """The raw CAN counts of the quantised values (``sensor_counts_into``)."""
        out = np.empty(len(lsb), dtype=np.int64)
        sensor_counts_into(np.asarray(sensors, dtype=float), low, high, lsb, out)
        return out

    quantise.lsb, quantise.low, quantise.high, quantise.counts = lsb, low, high, counts
    return quantise


@numba.njit(cache=True)
def sensor_counts_into(sensors, low, high, lsb, out):
    """The raw counts of ``sensor_quantiser``'s values, element by element: rint(q / lsb) of
    q = rint(clip(value) / lsb) * lsb (the in-process benches' and the plant's, compiled loops too)."""
    for i in range(out.shape[0]):
        out[i] = np.int64(np.rint(np.rint(min(max(sensors[i], low[i]), high[i]) / lsb[i]) * lsb[i] / lsb[i]))


@dataclass
class RxCounts:
    ok: int = 0
    ok_some_lost: int = 0  # accepted after a counter step of 2..E2EMaxDeltaCounter, or after a resynchronisation
    repeated: int = 0
    lost_frames: int = 0  # frames missing, from the counter steps of accepted frames
    wrong_sequence: int = 0  # rejected: counter step beyond E2EMaxDeltaCounter (or behind)
    resyncs: int = 0  # a new sequence adopted after E2ESyncCounterInit frames continued it
    crc_errors: int = 0
    length_errors: int = 0
    range_errors: int = 0
    unknown_ids: int = 0
    timeouts: int = 0  # transitions into the timed-out state
    not_valid_state: int = 0  # intact frames not used: the message's E2E state was INIT or INVALID
    invalid_entries: int = 0  # transitions of the E2E state machine into INVALID

    @property
    def errors(self) -> int:
        """Frames rejected by the checks (their data was not used)."""
        return self.repeated + self.wrong_sequence + self.crc_errors + self.length_errors + self.range_errors

    def as_dict(self) -> dict[str, int]:
        return {"errors": self.errors, **{f.name: getattr(self, f.name) for f in fields(self)}}


_TALLY = {E2EStatus.OK: "ok", E2EStatus.UNPROTECTED: "ok", E2EStatus.OK_SOME_LOST: "ok_some_lost",
          E2EStatus.REPEATED: "repeated", E2EStatus.WRONG_SEQUENCE: "wrong_sequence",
          E2EStatus.CRC_ERROR: "crc_errors", E2EStatus.LENGTH_ERROR: "length_errors",
          E2EStatus.RANGE_ERROR: "range_errors"}


_ACCEPTED = (E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.UNPROTECTED)  # (tuples: an Enum hashes in Python)
_ERRORS = (E2EStatus.CRC_ERROR, E2EStatus.LENGTH_ERROR, E2EStatus.RANGE_ERROR)


class RxResult:
    """One received frame of a known message: its signals, its check result and the message's E2E
    state after it (a plain slotted class: built once per frame on every node)."""

    __slots__ = ("info", "signals", "status", "state")

    def __init__(self, info: MessageInfo, signals: dict[str, float], status: E2EStatus,
                 state: E2EState = E2EState.VALID):
        self.info = info
        self.signals = signals  # empty for a frame of the wrong length (not decoded)
        self.status = status
        self.state = state  # the message's state machine after this frame

    def __repr__(self) -> str:
        return f"RxResult({self.info.name}, {self.signals}, {self.status}, {self.state})"

    def __eq__(self, other) -> bool:
        return (isinstance(other, RxResult) and (self.info, self.signals, self.status, self.state)
                == (other.info, other.signals, other.status, other.state))

    __hash__ = None

    @property
    def valid(self) -> bool:
        """Data usable by the application: new and intact (frames may have been lost before it),
        and the message's E2E state VALID."""
        return self.status in _ACCEPTED and self.state is E2EState.VALID

    @property
    def intact(self) -> bool:
        """The frame itself passed the checks (its data is used only if also ``valid``)."""
        return self.status in _ACCEPTED


@dataclass
class _RxState:
    last_counter: int | None = None  # of the last accepted frame
    candidate: int | None = None  # counter of the last frame rejected for its sequence
    candidate_run: int = 0  # rejected frames in a row, each one counter step after the one before
    last_valid_s: float | None = None  # (the frames' now_s: their arrival on the bus, at a node)
    last_valid_read_s: float | None = None  # when the receiver read that frame (its present-tense queries)
    timed_out: bool = True
    machine: E2EState = E2EState.NODATA
    # the last E2EWindowSize check results, and how many of them are accepted / errors
    window: collections.deque = field(default_factory=collections.deque)
    window_ok: int = 0
    window_errors: int = 0
    last_intact_s: float | None = None  # the last frame the profile check accepted

    def clear_window(self) -> None:
        self.window.clear()
        self.window_ok = self.window_errors = 0


@dataclass
class RxMonitor:
    """Receive-side E2E checks and timeout bookkeeping for the messages one node listens to.

    AUTOSAR E2E profile 2 semantics, per message: a frame's data is used only if its length is the
    DBC's (else LENGTH_ERROR), its CRC matches (CRC_ERROR), every signal's raw value lies in its
    DBC [min, max] (RANGE_ERROR: the sender or the wire is broken), and its alive counter fits:

    * a message whose counter is the sender's own sequence (``E2ECounterSource`` Sequence: sync,
      heartbeats): it advanced over the last accepted frame's by 1 (OK) or up to
      ``E2EMaxDeltaCounter`` (OK_SOME_LOST). A step of 0 is REPEATED, any other WRONG_SEQUENCE;
    * a message whose counter names the plant cycle it belongs to (PlantCycle: sensors, corner
      outputs, the supervisor's command), once this node has seen a PLANT_SYNC: it is the current
      cycle's counter or up to ``E2EMaxDeltaCounter`` cycles before (else WRONG_SEQUENCE: a frame
      of a future cycle, or stale), and newer than the last accepted frame's (else REPEATED or
      WRONG_SEQUENCE). In lockstep a frame is thus used only for the cycle it names, and a node
      that rejoins (restarted, frozen, fallen behind) is taken back with its first frame of the
      current cycle, although its counter jumped.

    A rejected frame never moves the reference: a rogue or stale frame cannot make the genuine
    ones look out of sequence. Resynchronisation of a sender's own sequence (it restarted): a
    frame that fails the check starts a candidate sequence; when ``E2ESyncCounterInit`` further
    frames continue it step by step, the last of them is accepted (OK_SOME_LOST, a resync). Once
    a message has timed out (no accepted frame for ``timeout_periods`` of its periods) its next
    intact frame starts afresh; the first frame after start is accepted as it is. The plant cycle
    is the counter of the last accepted PLANT_SYNC (``cycle_counter``; the plant, which sends it,
    sets it), as long as that sync is no older than ``timeout_periods`` of its period.

    Over these checks, per protected message, the profile's state machine (AUTOSAR E2E_SMCheck,
    parameters from the DBC, ``StateMachineConfig``) on the window of the last checks: NODATA
    until a frame that is not an error comes (it counts in the window, so with E2EMinOkStateInit 1
    the first frame is used), INIT -> VALID with enough OK and few enough errors (too many:
    INVALID), VALID -> INVALID when the OK fall short or the errors exceed their limit, INVALID ->
    VALID only after enough OK with few enough errors in the window: a burst of damaged frames
    makes the message unusable until it has been clean for a while (counted: ``invalid_entries``,
    and intact frames not used meanwhile ``not_valid_state``). Data is used only while VALID.
    When no intact frame has come for ``timeout_periods`` periods, the machine starts again from
    NODATA (a restarted sender is taken back as at start). Every such window is wall-clock time,
    between the ``now_s`` of the frames given (a bus node gives each frame's arrival on the bus,
    ``dbc.node_runtime.NodeShell.arrival_s``, so that all its receivers judge a frame alike; a log's
    replay, its timestamps); ``timeout_scale`` stretches them all on a host slower than the target
    (``--timeout-scale``).

    Every node runs this once per received frame: ``receive`` is written for that (the checks of
    one message precomputed from the codec on its first frame, the state machine's window kept
    with running counts instead of recounted).
    """

    codec: CanCodec
    timeout_periods: int = TIMEOUT_PERIODS
    timeout_scale: float = 1.0  # wall-clock windows x this on a host slower than the target (NodeShell)
    counts: RxCounts = field(default_factory=RxCounts)
    per_message: dict[str, RxCounts] = field(default_factory=dict)
    cycle_counter: int | None = None  # the counter of the current plant cycle (the last PLANT_SYNC)
    cycle_seen_s: float | None = None  # when that PLANT_SYNC came (or was sent, by the plant)
    cycle_master: bool = False  # this node sends PLANT_SYNC (the plant): its cycle is always the current one
    _state: dict[str, _RxState] = field(default_factory=dict)
    # per (frame ID, extended): (info, the message's _RxState, its RxCounts, whether it is the
    # sync); built on a message's first frame
    _plans: dict = field(default_factory=dict)

    def _plan(self, key: tuple[int, bool]):
        info = self.codec.lookup(*key)
        if info is None:
            return None
        state = self._state.get(info.name)
        if state is None:
            state = self._state[info.name] = _RxState()
        counts = self.per_message.get(info.name)
        if counts is None:
            counts = self.per_message[info.name] = RxCounts()
        plan = self._plans[key] = (info, state, counts, info.name == SYNC_MESSAGE)
        return plan

    def receive(self, frame: can.Message, now_s: float, *, raw: bool = False,
                read_s: float | None = None) -> RxResult | None:
        """Check and decode one received frame (arrived at ``now_s``, read by the receiver at
        ``read_s``, default the same); None for IDs the DBC does not know."""
        if frame.is_error_frame or frame.is_remote_frame:  # (before the plan: no entry for the message)
            self.counts.unknown_ids += 1
            return None
        key = (frame.arbitration_id, frame.is_extended_id)
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plan(key)
        if plan is None:
            self.counts.unknown_ids += 1
            return None
        info, state, counts, is_sync = plan
        data = frame.data
        protected = info.e2e_data_id is not None
        gap = 0
        if len(data) != info.length:
            status, signals = E2EStatus.LENGTH_ERROR, {}
        else:
            if raw:
                signals, in_range = self.codec.decode_checked_raw(info, data)
            else:
                _, signals = self.codec.decode(frame.arbitration_id, data, is_extended=frame.is_extended_id)
                in_range = not self.codec.out_of_range(info, signals, raw=False)
            if protected and profile2_crc(data, info.e2e_data_id) != data[0]:
                status = E2EStatus.CRC_ERROR
            elif not in_range:
                status = E2EStatus.RANGE_ERROR
            elif not protected:
                status = E2EStatus.UNPROTECTED
            else:
                status, gap = self._sequence(info, int(signals[COUNTER_SIGNAL]), state, now_s)
        machine, entered_invalid = E2EState.VALID, False
        if protected:
            before = state.machine
            machine = self._state_machine(info, state, status, now_s)
            entered_invalid = machine is E2EState.INVALID and before is not E2EState.INVALID
        result = RxResult(info, signals, status, machine)
        tally_name = _TALLY[status]
        accepted = status in _ACCEPTED
        resync = status is E2EStatus.OK_SOME_LOST and gap == 0
        held_back = accepted and machine is not E2EState.VALID  # intact, not valid
        for tally in (self.counts, counts):
            values = tally.__dict__
            values[tally_name] += 1
            if gap or resync or entered_invalid or held_back:
                values["lost_frames"] += gap
                values["resyncs"] += resync
                values["invalid_entries"] += entered_invalid
                values["not_valid_state"] += held_back
        if accepted and machine is E2EState.VALID:
            state.last_valid_s = now_s
            state.last_valid_read_s = now_s if read_s is None else read_s
            state.timed_out = False
            if is_sync and status is not E2EStatus.UNPROTECTED:
                self.cycle_counter, self.cycle_seen_s = int(signals[COUNTER_SIGNAL]), now_s
        return result

    def _state_machine(self, info: MessageInfo, state: _RxState, status: E2EStatus, now_s: float) -> E2EState:
        """The message's E2E state after this frame's check result (class docstring)."""
        config = info.state_machine
        if state.machine is not E2EState.NODATA and self._silent(state.last_intact_s, info.cycle_time_s, now_s):
            state.machine = E2EState.NODATA  # nothing intact for the timeout: start again
            state.clear_window()
        accepted, error = status in _ACCEPTED, status in _ERRORS
        if accepted:
            state.last_intact_s = now_s
        if state.machine is E2EState.NODATA:
            if error:
                return state.machine
            state.machine = E2EState.INIT
            state.clear_window()
        window = state.window
        window.append((accepted, error))
        state.window_ok += accepted
        state.window_errors += error
        while len(window) > config.window_size:
            old_accepted, old_error = window.popleft()
            state.window_ok -= old_accepted
            state.window_errors -= old_error
        ok, errors = state.window_ok, state.window_errors
        if state.machine is E2EState.INIT:
            if errors > config.max_error_init:
                state.machine = E2EState.INVALID
            elif ok >= config.min_ok_init:
                state.machine = E2EState.VALID
        elif state.machine is E2EState.VALID:
            if errors > config.max_error_valid or ok < config.min_ok_valid:
                state.machine = E2EState.INVALID
        elif errors <= config.max_error_invalid and ok >= config.min_ok_invalid:
            state.machine = E2EState.VALID
        return state.machine

    def state(self, name: str) -> E2EState:
        """The E2E state machine's state of message ``name`` at this receiver."""
        state = self._state.get(name)
        return E2EState.NODATA if state is None else state.machine

    def _silent(self, last_s: float | None, period_s: float | None, now_s: float) -> bool:
        """More than ``timeout_periods`` periods (x ``timeout_scale``) since ``last_s`` (always, if
        nothing came yet)."""
        if last_s is None:
            return True
        return now_s - last_s > self.timeout_periods * (period_s or 0.0) * self.timeout_scale + 1e-9

    def _cycle_known(self, now_s: float) -> bool:
        """Whether there is a current plant cycle: a PLANT_SYNC within ``timeout_periods`` of its
        period (once the plant is gone, a PlantCycle frame, e.g. a corner's passive fallback on
        its own clock, is judged as a sequence); at the plant, which sends the syncs, always. (The
        plant's own cycle had expired too: in lockstep, waiting more than 10 periods of wall clock
        for a slow corner, it took a forged ECU_FL_OUT of the next cycle as a sequence and then
        rejected the genuine one as repeated, a stall each cycle of a masquerade in User-Mode Linux;
        reproduced in threads with FL answering 60 ms and RR 120 ms after the sync: 9 stalls in 10.)"""
        if self.cycle_counter is None:
            return False
        return self.cycle_master or not self._silent(self.cycle_seen_s, self._sync_period_s, now_s)

    @functools.cached_property
    def _sync_period_s(self) -> float | None:
        return self.codec.info(SYNC_MESSAGE).cycle_time_s

    def _stale(self, info: MessageInfo, state: _RxState, now_s: float) -> bool:
        """No accepted frame of the message for ``timeout_periods`` of its periods (or none yet);
        a message without a cycle time never goes stale once heard."""
        if state.last_counter is None:
            return True
        return bool(info.cycle_time_s) and self._silent(state.last_valid_s, info.cycle_time_s, now_s)

    def _accept(self, state: _RxState, counter: int, status: E2EStatus, gap: int) -> tuple[E2EStatus, int]:
        state.last_counter, state.candidate, state.candidate_run = counter, None, 0
        return status, gap

    def _sequence(self, info: MessageInfo, counter: int, state: _RxState, now_s: float) -> tuple[E2EStatus, int]:
        """(status, frames missing before this one) of an intact frame's alive counter."""
        fresh = self._stale(info, state, now_s)
        if fresh and state.last_counter is not None and counter == state.last_counter:
            return E2EStatus.REPEATED, 0  # a stuck sender is not taken back by its timeout
        # after start or a timeout: taken as it is (OK if it simply continues the old sequence)
        resync = (E2EStatus.OK if state.last_counter is None or counter_of(counter - state.last_counter) == 1
                  else E2EStatus.OK_SOME_LOST)
        if info.counter_is_cycle and self._cycle_known(now_s):
            if counter_of(self.cycle_counter - counter) > info.max_delta_counter:
                return E2EStatus.WRONG_SEQUENCE, 0  # a future cycle's, or stale
            if fresh:
                return self._accept(state, counter, resync, 0)
            delta = counter_of(counter - state.last_counter)
            if delta == 0:
                return E2EStatus.REPEATED, 0
            if delta > COUNTER_MODULO // 2:
                return E2EStatus.WRONG_SEQUENCE, 0  # older than the one already used
            return self._accept(state, counter, E2EStatus.OK if delta == 1 else E2EStatus.OK_SOME_LOST, delta - 1)
        if fresh:  # the first frame, or the first after a timeout: nothing to compare with
            return self._accept(state, counter, resync, 0)
        delta = counter_of(counter - state.last_counter)
        if 1 <= delta <= info.max_delta_counter:
            return self._accept(state, counter, E2EStatus.OK if delta == 1 else E2EStatus.OK_SOME_LOST, delta - 1)
        if delta == 0:
            return E2EStatus.REPEATED, 0
        continues = state.candidate is not None and counter_of(counter - state.candidate) == 1
        state.candidate_run = state.candidate_run + 1 if continues else 1
        state.candidate = counter
        if state.candidate_run > info.sync_counter_init:  # the new sequence held: adopt it
            return self._accept(state, counter, E2EStatus.OK_SOME_LOST, 0)
        return E2EStatus.WRONG_SEQUENCE, 0

    def last_valid_s(self, name: str) -> float | None:
        """When the receiver read the last valid frame of ``name`` (None: none yet)."""
        state = self._state.get(name)
        return None if state is None else state.last_valid_read_s

    def timed_out(self, name: str, now_s: float) -> bool:
        """True if no valid frame of ``name`` was read within timeout_periods cycle times of
        ``now_s``. (On the receiver's reading, not the frame's arrival: a node asks it in the
        present, between two reads, with more frames perhaps queued; on their arrival a node
        descheduled for a window would find its partners gone on waking.)"""
        info = self.codec.info(name)
        state = self._state.setdefault(name, _RxState())
        if state.last_valid_read_s is None:
            return True
        stale = self._silent(state.last_valid_read_s, info.cycle_time_s, now_s)
        if stale and not state.timed_out:
            state.timed_out = True
            self.counts.timeouts += 1
            self.per_message.setdefault(name, RxCounts()).timeouts += 1
        return stale
