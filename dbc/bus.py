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
from dataclasses import dataclass
from pathlib import Path

import can

from dbc.embedded_bus import EmbeddedBusClient, EmbeddedBusDown, embedded_url, network_url

AUTO_VCAN = "vcan0"
AUTO_BENCH_VCAN = "vcan1"  # the bench network's bus beside it (network_spec)
PYTHON_CAN_CONFIGURATION = "config"  # the spec of python-can's own configuration
ARPHRD_CAN = 280
IFF_UP = 0x1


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
        return can.Bus(**kwargs)
    except OSError as exc:
        raise BusError(_describe_os_error(bus_spec, exc)) from None
    except (can.CanError, ValueError, NotImplementedError, ImportError) as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if bus_spec.interface is None:
            raise BusError("no bus given (--bus) and python-can's configuration names none "
                           f"usable: {detail}") from None
        raise BusError(f"cannot open {bus_spec}: {detail}") from None


def _describe_os_error(spec: BusSpec, exc: OSError) -> str:
    if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
        return (f"cannot open {spec}: this kernel has no SocketCAN support; "
                "use --bus embedded (or auto)")
    if exc.errno == errno.ENODEV:
        return (f"cannot open {spec}: no network interface {spec.channel!r}; create it with "
                "'sudo hil/vcan-up' or use --bus embedded")
    return f"cannot open {spec}: {exc.strerror or exc}"
