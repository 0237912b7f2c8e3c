"""Reading and writing can-utils candump logs (``candump -L`` / ``-l`` format).

A line is ``(SECONDS.FRACTION) INTERFACE FRAME [R|T]`` with 6 or 9 decimals. FRAME is
``ID#DATA`` (classic; ``ID#R`` / ``ID#Rn`` remote; ``ID#DATA_E`` a classic DLC above 8 written as
its hex digit), or ``ID##FDATA`` (CAN FD, F = flags nibble: BRS 1, ESI 2). IDs of 3 hex digits
are standard, of 8 extended; an 8-digit ID with 0x20000000 set is an error frame. Empty lines and
lines starting with ``#`` are skipped; anything else that does not parse is an error with its
line number.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable, Iterator, TextIO

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
FD_BRS = 0x1
FD_ESI = 0x2
FD_DLC_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

_LINE = re.compile(r"^\((\d+)\.(\d{6}|\d{9})\)\s+(\S+)\s+(\S+?)(?:\s+([RT]))?\s*$")
_HEX = re.compile(r"^[0-9A-Fa-f]*$")


class LogFormatError(ValueError):
    """A line that is not a candump log line."""

    def __init__(self, line_no: int, reason: str, source: str = "log"):
        super().__init__(f"{source} line {line_no}: {reason}")
        self.line_no = line_no


@dataclass(frozen=True)
class LogFrame:
    timestamp_s: float
    timestamp_text: str  # as written, to reproduce the line byte-exactly
    channel: str
    can_id: int  # without flags
    is_extended: bool
    data: bytes
    is_remote: bool = False
    is_error: bool = False
    is_fd: bool = False
    fd_flags: int = 0
    dlc: int | None = None  # set when it differs from len(data) (RTR length, classic DLC 9..15)
    direction: str | None = None  # 'R' or 'T' when written with candump -x

    @property
    def length(self) -> int:
        return len(self.data)


def parse_line(line: str, line_no: int = 0, source: str = "log") -> LogFrame | None:
    """One log line as a frame; None for blank and comment lines."""
    text = line.strip()
    if not text or text.startswith("#"):
        return None
    match = _LINE.match(text)
    if not match:
        raise LogFormatError(line_no, "not '(SECONDS.MICROS) INTERFACE ID#DATA'", source)
    seconds, fraction, channel, frame, direction = match.groups()
    timestamp = float(f"{seconds}.{fraction}")
    return _parse_frame(frame, timestamp, f"{seconds}.{fraction}", channel, direction, line_no, source)


def _parse_frame(frame, timestamp, ts_text, channel, direction, line_no, source):
    def fail(reason):
        raise LogFormatError(line_no, reason, source)

    ident, sep, rest = frame.partition("#")
    if not sep:
        fail(f"frame {frame!r} has no '#'")
    if not _HEX.match(ident) or len(ident) not in (3, 8):
        fail(f"CAN ID {ident!r} is not 3 (standard) or 8 (extended) hex digits")
    raw_id = int(ident, 16)
    extended = len(ident) == 8
    common = dict(timestamp_s=timestamp, timestamp_text=ts_text, channel=channel,
                  direction=direction)
    if extended and raw_id & CAN_ERR_FLAG:
        data = _hex_bytes(rest, fail)
        return LogFrame(can_id=raw_id & CAN_EFF_MASK, is_extended=True, data=data, is_error=True,
                        **common)
    if extended and raw_id > CAN_EFF_MASK:
        fail(f"extended CAN ID {ident} is above 0x1FFFFFFF")
    if not extended and raw_id > 0x7FF:
        fail(f"standard CAN ID {ident} is above 0x7FF")
    if rest.startswith("#"):  # CAN FD
        body = rest[1:]
        if not body or body[0] not in "0123456789ABCDEFabcdef":
            fail("CAN FD frame without its flags nibble")
        data = _hex_bytes(body[1:], fail)
        if len(data) not in FD_DLC_LENGTHS:
            fail(f"CAN FD frame with {len(data)} data bytes (not a valid FD length)")
        return LogFrame(can_id=raw_id, is_extended=extended, data=data, is_fd=True,
                        fd_flags=int(body[0], 16), **common)
    if rest[:1] in ("R", "r"):
        dlc_text = rest[1:]
        if dlc_text and (len(dlc_text) != 1 or dlc_text not in "012345678"):
            fail(f"remote frame length {dlc_text!r} is not 0..8")
        return LogFrame(can_id=raw_id, is_extended=extended, data=b"", is_remote=True,
                        dlc=int(dlc_text) if dlc_text else 0, **common)
    dlc = None
    if "_" in rest:
        rest, _, dlc_text = rest.partition("_")
        if len(dlc_text) != 1 or dlc_text.upper() not in "9ABCDEF":
            fail(f"DLC suffix _{dlc_text} is not _9.._F")
        dlc = int(dlc_text, 16)
    data = _hex_bytes(rest, fail)
    if len(data) > 8:
        fail(f"classic CAN frame with {len(data)} data bytes")
    if dlc is not None and len(data) != 8:
        fail("a DLC suffix needs 8 data bytes")
    return LogFrame(can_id=raw_id, is_extended=extended, data=data, dlc=dlc, **common)


def _hex_bytes(text, fail) -> bytes:
    text = text.replace(".", "")
    if len(text) % 2 or not _HEX.match(text):
        fail(f"data {text!r} is not whole hex bytes")
    return bytes.fromhex(text)


def read_log(lines: Iterable[str], source: str = "log") -> Iterator[LogFrame]:
    """Frames of a log, in order; raises LogFormatError at the first malformed line."""
    for line_no, line in enumerate(lines, start=1):
        frame = parse_line(line, line_no, source)
        if frame is not None:
            yield frame


def format_line(timestamp_s: float, channel: str, can_id: int, data: bytes,
                is_extended: bool = False) -> str:
    """A classic data frame as ``candump -L`` writes it: ``(%010lu.%06lu)``, uppercase hex."""
    ident = f"{can_id:08X}" if is_extended else f"{can_id:03X}"
    seconds, micros = divmod(round(timestamp_s * 1_000_000), 1_000_000)
    return f"({seconds:010d}.{micros:06d}) {channel} {ident}#{data.hex().upper()}"


def write_log(handle: TextIO, frames: Iterable[tuple[float, str, int, bytes, bool]]) -> int:
    count = 0
    for timestamp_s, channel, can_id, data, is_extended in frames:
        handle.write(format_line(timestamp_s, channel, can_id, data, is_extended) + "\n")
        count += 1
    return count
