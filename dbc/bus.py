"""The one seam from a bus spec to a python-can Bus.

Specs (``--bus``):
    socketcan:vcan0      SocketCAN (any ``INTERFACE:CHANNEL`` python-can knows works the same way)
    embedded             the embedded bus: ``$FTC_EMBEDDED_BUS`` if set, else the one recorded by
                         ``hil bus start``
    embedded:URL|PORT    the embedded bus at tcp://127.0.0.1:PORT (or the given URL)
    auto                 socketcan:vcan0 if vcan0 and vcan1 (the bench network) exist and are up,
                         else embedded
    config, (none)       python-can's own configuration (~/.canrc, can.ini, CAN_INTERFACE/CAN_CHANNEL)
Errors come as ``BusError`` with a one-line message.

The DBC names two networks (message attribute ``Network``): the ECUs' bus, which ``--bus``
names, and the bench's instrumentation bus (truth frames). Unless given (``--bench-bus``), the
second one is derived from the first (``network_spec``): the next interface of the same kind
(``vcan0`` -> ``vcan1``, ``can0`` -> ``can1``; a name without a number gets ``-bench``), or on
the embedded bus the same hub's network ``/bench``.
"""

from __future__ import annotations

import errno
import re
import socket
import struct
from dataclasses import dataclass
from pathlib import Path

import can

from dbc.embedded_bus import EmbeddedBusClient, EmbeddedBusDown, embedded_url, network_url

AUTO_VCAN = "vcan0"
AUTO_BENCH_VCAN = "vcan1"  # the bench network's bus beside it (network_spec)
PYTHON_CAN_CONFIGURATION = "config"  # the spec of python-can's own configuration
ARPHRD_CAN = 280
IFF_UP = 0x1
# A kernel (SocketCAN) socket's receive buffer, for every node and the logger (``open_bus``): the
# kernel's default (net.core.rmem_default, 208 KiB here: about 280 frames) overflowed at the
# supervisor in User-Mode Linux's real-time runs (its thread descheduled for half a second at
# times): it lost 72 of 2 001 PLANT_SYNCs and some of every corner's outputs the plant had applied,
# and isolated a corner before the leak (or another corner). 8 MiB hold about 10 000 frames.
RECEIVE_BUFFER_BYTES = 8 << 20
# Linux socket options python's socket module does not name (asm-generic/socket.h).
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
SK_MEMINFO_DROPS = 8  # index of the drop count in SO_MEMINFO's u32 array (linux/sock_diag.h)


class BusError(Exception):
    """A bus that cannot be opened; the message is one line for the user."""


@dataclass(frozen=True)
class BusSpec:
    interface: str | None  # None: python-can configuration
    channel: str | None

    def __str__(self) -> str:
        if self.interface is None:
            return "python-can configuration"
        return f"{self.interface}:{self.channel}" if self.channel else self.interface


def parse_bus_spec(text: str | None) -> BusSpec:
    """Parse a ``--bus`` value (``auto`` is resolved here, against this machine)."""
    if text is None or text.strip() in ("", PYTHON_CAN_CONFIGURATION):
        return BusSpec(None, None)
    text = text.strip()
    if text == "auto":
        return resolve_auto()
    interface, sep, channel = text.partition(":")
    if interface == "embedded":
        return BusSpec("embedded", channel or None)
    if not sep or not channel:
        raise BusError(f"bus spec {text!r} is not INTERFACE:CHANNEL, embedded[:PORT], auto or config")
    if interface not in can.VALID_INTERFACES:
        raise BusError(f"unknown python-can interface {interface!r} in bus spec {text!r}")
    return BusSpec(interface, channel)


def interface_is_up(name: str) -> bool:
    """True if a CAN network interface ``name`` exists here and is administratively up."""
    base = Path("/sys/class/net") / name
    try:
        kind = int((base / "type").read_text())
        flags = int((base / "flags").read_text(), 16)
    except (OSError, ValueError):
        return False
    return kind == ARPHRD_CAN and bool(flags & IFF_UP)


def resolve_auto() -> BusSpec:
    if interface_is_up(AUTO_VCAN) and interface_is_up(AUTO_BENCH_VCAN):
        return BusSpec("socketcan", AUTO_VCAN)
    return BusSpec("embedded", None)


def network_spec(spec: str | BusSpec | None, index: int, network: str) -> BusSpec:
    """The bus of the DBC's network number ``index`` (``network`` its name) beside the ECUs' bus
    ``spec`` (index 0: ``spec`` itself); see the module docstring."""
    bus_spec = spec if isinstance(spec, BusSpec) else parse_bus_spec(spec)
    if index == 0:
        return bus_spec
    suffix = network.lower()
    if bus_spec.interface == "embedded":
        try:
            return BusSpec("embedded", network_url(embedded_url(bus_spec.channel), suffix))
        except EmbeddedBusDown as exc:
            raise BusError(str(exc)) from None
    interface, channel = bus_spec.interface, bus_spec.channel
    if interface is None:
        try:
            config = can.util.load_config()
        except can.CanError as exc:
            raise BusError(f"python-can's configuration: {exc}") from None
        interface, channel = config.get("interface"), config.get("channel")
        if not interface or channel is None:
            raise BusError(f"cannot derive the {network} network's bus from python-can's configuration "
                           "(it names no interface and channel): give it with --bench-bus")
    match = re.fullmatch(r"(.*?)(\d+)", str(channel))
    derived = f"{match.group(1)}{int(match.group(2)) + index}" if match else f"{channel}-{suffix}"
    return BusSpec(interface, derived)


def open_bus(spec: str | BusSpec | None, *, can_filters=None,
             receive_own_messages: bool = False) -> can.BusABC:
    """Open the bus named by ``spec``; filters are applied at construction."""
    bus_spec = spec if isinstance(spec, BusSpec) else parse_bus_spec(spec)
    if bus_spec.interface == "embedded":
        try:
            return EmbeddedBusClient(bus_spec.channel, can_filters=can_filters,
                                     receive_own_messages=receive_own_messages)
        except EmbeddedBusDown as exc:
            raise BusError(str(exc)) from None
    kwargs = {"can_filters": can_filters, "receive_own_messages": receive_own_messages}
    if bus_spec.interface is not None:
        kwargs.update(interface=bus_spec.interface, channel=bus_spec.channel)
    try:
        bus = can.Bus(**kwargs)
    except OSError as exc:
        raise BusError(_describe_os_error(bus_spec, exc)) from None
    except (can.CanError, ValueError, NotImplementedError, ImportError) as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if bus_spec.interface is None:
            raise BusError("no bus given (--bus) and python-can's configuration names none "
                           f"usable: {detail}") from None
        raise BusError(f"cannot open {bus_spec}: {detail}") from None
    enlarge_receive_buffer(bus)
    return bus


def send_frames(bus: can.BusABC, frames: list[can.Message]) -> None:
    """Send ``frames`` in their order: in one write where the bus can (``send_many``: the embedded
    bus, where a run of frames then costs the hub and every receiver one wake-up), else one by one."""
    if len(frames) > 1 and hasattr(bus, "send_many"):
        bus.send_many(frames)
    else:
        for frame in frames:
            bus.send(frame)


def _kernel_socket(bus) -> socket.socket | None:
    sock = getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) else None


def enlarge_receive_buffer(bus, size: int = RECEIVE_BUFFER_BYTES) -> int | None:
    """A larger kernel receive buffer for a SocketCAN bus (``open_bus`` gives every one), so that
    its reader rides out seconds without the CPU (a loaded machine, User-Mode Linux), reading its
    backlog late, instead of losing frames the other nodes have. SO_RCVBUFFORCE (root or
    CAP_NET_ADMIN) passes ``net.core.rmem_max``; otherwise SO_RCVBUF, capped by it. Returns the
    size the kernel granted (twice what was asked; None: not a kernel socket)."""
    sock = _kernel_socket(bus)
    if sock is None:
        return None
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
            break
        except OSError:  # (SO_RCVBUFFORCE without the capability: EPERM)
            continue
    return receive_buffer_bytes(bus)


def receive_buffer_bytes(bus) -> int | None:
    """The kernel receive buffer's size of a SocketCAN bus (None: not a kernel socket)."""
    sock = _kernel_socket(bus)
    return None if sock is None else sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def kernel_drops(bus) -> int | None:
    """Frames the kernel dropped for this socket because its receive buffer was full
    (SO_MEMINFO's drop count, Linux >= 4.6; None where there is no such count)."""
    sock = _kernel_socket(bus)
    if sock is None:
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * 16)
    except OSError:
        return None
    values = struct.unpack(f"{len(raw) // 4}I", raw[:len(raw) // 4 * 4])
    return values[SK_MEMINFO_DROPS] if len(values) > SK_MEMINFO_DROPS else None


def _describe_os_error(spec: BusSpec, exc: OSError) -> str:
    if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
        return (f"cannot open {spec}: this kernel has no SocketCAN support; "
                "use --bus embedded (or auto)")
    if exc.errno == errno.ENODEV:
        return (f"cannot open {spec}: no network interface {spec.channel!r}; create it with "
                "'sudo hil/vcan-up' or use --bus embedded")
    return f"cannot open {spec}: {exc.strerror or exc}"
