"""The embedded bus: one CAN bus shared by processes on a kernel without vcan.

A small hub on 127.0.0.1 (TCP) to which every node process connects; each frame a client sends
reaches every other client (and the sender itself if it asked for its own frames), like nodes on
one CAN bus: per-sender order is kept, and the hub forwards frames in the order it receives them,
so all receivers see one common order (a frame sent after receiving another is seen after it
everywhere). Filters (python-can ``can_filters``) are given at construction and applied in the
hub, so a node is not woken by frames it does not listen to.

One hub carries several buses (networks), like a CAN interface card with several channels: a
client names its network in the URL's path (``tcp://127.0.0.1:PORT/bench``; none: the default
network) and hears only the frames sent on it.

Wire protocol (ours; version 1): the client sends one JSON line ``{"version": 1, "filters": [...],
"receive_own_messages": bool, "network": name}`` (``network`` optional, default ""), the hub
answers ``OK\\n``; then both sides exchange records of
a 15-byte little-endian header (timestamp f64 s, arbitration id u32, flags u8: 1 extended,
2 remote, 4 error, 8 FD, 16 BRS, 32 ESI, DLC u8, data length u8) and the data bytes. The hub
stamps each record it forwards with its arrival there (Unix time; what the sender wrote is
replaced), so every receiver of a frame gets the same timestamp, as SocketCAN's kernel stamps a
frame on vcan (the nodes judge the E2E windows on it: ``dbc.node_runtime.NodeShell.arrival_s``;
a replay with a log's old times, ``python -m can.player``, is stamped anew). One
thread and one ``selectors`` loop serve all clients; what a client cannot take at once is
queued for it (a client whose queue passes ``MAX_QUEUE_BYTES`` is dropped: a stuck node must
not stall the bus). A client that disappears (even by SIGKILL) is dropped when its socket
closes; a dead hub surfaces in every client as ``EmbeddedBusDown`` (a ``can.CanOperationError``)
at the next receive or send, and ``shutdown`` never blocks.

This replaced python-can-remote's websocket server (one thread per client and direction): on
this machine's two cores it used about 0.25 ms of CPU per forwarded frame, a third of the bench's
CPU, and capped the lockstep bench near 1x real time (measured with ``benchmarks/hil_bench.py``).

Run a hub in the foreground with ``python -m dbc.embedded_bus [--port N]``; it prints
``READY tcp://127.0.0.1:PORT`` once it accepts clients.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import selectors
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

HOST = "127.0.0.1"
READY_PREFIX = "READY "
STATE_ENV = "FTC_EMBEDDED_BUS"  # URL of the embedded bus to join, overrides the state file
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<dIBBB")
STAMP = struct.Struct("<d")  # the header's first field, the timestamp
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR, FLAG_FD, FLAG_BRS, FLAG_ESI = 1, 2, 4, 8, 16, 32
MAX_QUEUE_BYTES = 64 << 20
SHUTDOWN_DRAIN_S = 0.5
HELLO_LIMIT = 1 << 16


class EmbeddedBusDown(can.CanOperationError):
    """The embedded bus server cannot be reached or went away."""


def encode_record(msg: can.Message) -> bytes:
    flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
             | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0)
             | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_ESI if msg.error_state_indicator else 0))
    data = bytes(msg.data or b"")
    return HEADER.pack(msg.timestamp, msg.arbitration_id, flags, msg.dlc, len(data)) + data  # (restamped by the hub)


def decode_record(buffer: bytes | bytearray | memoryview, offset: int) -> tuple[can.Message | None, int]:
    """(message, next offset) of the record at ``offset``, or (None, offset) if it is incomplete."""
    if len(buffer) - offset < HEADER.size:
        return None, offset
    timestamp, can_id, flags, dlc, length = HEADER.unpack_from(buffer, offset)
    end = offset + HEADER.size + length
    if len(buffer) < end:
        return None, offset
    if not flags:  # a classic data frame with an 11-bit ID (the bench's every frame): the defaults
        return can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=False, dlc=dlc,
                           data=bytes(buffer[offset + HEADER.size:end]), check=False), end
    msg = can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=bool(flags & FLAG_EXTENDED),
                      is_remote_frame=bool(flags & FLAG_REMOTE), is_error_frame=bool(flags & FLAG_ERROR),
                      is_fd=bool(flags & FLAG_FD), bitrate_switch=bool(flags & FLAG_BRS),
                      error_state_indicator=bool(flags & FLAG_ESI), dlc=dlc,
                      data=bytes(buffer[offset + HEADER.size:end]), check=False)
    return msg, end


def _record_end(buffer: bytearray, offset: int) -> int:
    """End of the record at ``offset`` (or -1 if incomplete) without building a message."""
    if len(buffer) - offset < HEADER.size:
        return -1
    end = offset + HEADER.size + buffer[offset + HEADER.size - 1]
    return end if len(buffer) >= end else -1


def _matches(filters, can_id: int, extended: bool) -> bool:
    if not filters:
        return True
    for f in filters:
        if "extended" in f and bool(f["extended"]) != extended:
            continue
        if (can_id ^ f["can_id"]) & f["can_mask"] == 0:
            return True
    return False


def _exact_ids(filters) -> frozenset | None:
    """The (id, extended) pairs a filter list passes, if every filter names one exact ID (its type
    given, its mask the whole ID): the hub then tests a frame with one set look-up; else None."""
    if not filters:
        return None
    for f in filters:  # a malformed one raises (the hub drops the client at its hello)
        if not isinstance(f["can_id"], int) or not isinstance(f["can_mask"], int):
            raise TypeError("a filter's can_id and can_mask must be integers")
    ids = set()
    for f in filters:
        if "extended" not in f:
            return None
        extended = bool(f["extended"])
        full = 0x1FFFFFFF if extended else 0x7FF
        if f["can_mask"] & full != full:
            return None
        ids.add((f["can_id"] & full, extended))
    return frozenset(ids)


def _close_quietly(sock) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        sock.close()
    except OSError:
        pass


# ---------------------------------------------------------------------------------- server ----
class _Client:
    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.hello_done = False
        self.filters = None
        self.exact_ids: frozenset | None = None  # _exact_ids(filters)
        self.receive_own = False
        self.network = ""
        self.writing = False


class EmbeddedBusServer:
    """The hub itself (in-process): ``serve_forever()`` in a thread, ``shutdown()`` to stop it.

    Binds 127.0.0.1 only."""

    def __init__(self, port: int = 0):
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((HOST, port))
        except OSError:
            self._listener.close()
            raise
        self._listener.listen(64)
        self._listener.setblocking(False)
        self.server_port = self._listener.getsockname()[1]
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self.clients: list[_Client] = []
        self._stop = threading.Event()
        self._stopped = threading.Event()
        self.frames_forwarded = 0

    @property
    def url(self) -> str:
        return f"tcp://{HOST}:{self.server_port}"

    def serve_forever(self, poll_interval: float = 0.1) -> None:
        try:
            while not self._stop.is_set():
                for key, events in self._selector.select(poll_interval):
                    if key.data is None:
                        self._accept()
                        continue
                    client = key.data
                    if events & selectors.EVENT_READ:
                        self._read(client)
                    if events & selectors.EVENT_WRITE and client in self.clients:
                        self._flush(client)
                for client in list(self.clients):
                    if len(client.outbuf) > MAX_QUEUE_BYTES:
                        self._drop(client)  # stuck: it must not stall the bus
                    elif client.outbuf and not client.writing:
                        self._flush(client)
        finally:
            self._stopped.set()

    def shutdown(self) -> None:
        self._stop.set()
        self._stopped.wait(5.0)

    def server_close(self) -> None:
        for client in list(self.clients):
            self._drop(client)
        try:
            self._selector.unregister(self._listener)
        except (KeyError, ValueError):
            pass
        self._listener.close()
        self._selector.close()

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock)
        self.clients.append(client)
        self._selector.register(sock, selectors.EVENT_READ, client)

    def _drop(self, client: _Client) -> None:
        if client in self.clients:
            self.clients.remove(client)
        try:
            self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        _close_quietly(client.sock)

    def _read(self, client: _Client) -> None:
        try:
            chunk = client.sock.recv(1 << 16)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(client)
            return
        client.inbuf += chunk
        if not client.hello_done and not self._hello(client):
            return
        buffer, offset = client.inbuf, 0
        arrived_s = None  # the arrival of this read's records (one clock reading)
        while True:
            end = _record_end(buffer, offset)
            if end < 0:
                break
            if arrived_s is None:
                arrived_s = time.time()
            record = buffer[offset:end]  # (a copy)
            STAMP.pack_into(record, 0, arrived_s)
            can_id, flags = struct.unpack_from("<IB", record, 8)
            extended = bool(flags & FLAG_EXTENDED)
            key = (can_id, extended)
            for other in self.clients:
                if (other is not client or other.receive_own) and other.hello_done \
                        and other.network == client.network \
                        and (key in other.exact_ids if other.exact_ids is not None
                             else _matches(other.filters, can_id, extended)):
                    other.outbuf += record
            self.frames_forwarded += 1
            offset = end
        del buffer[:offset]

    def _hello(self, client: _Client) -> bool:
        line_end = client.inbuf.find(b"\n")
        if line_end < 0:
            if len(client.inbuf) > HELLO_LIMIT:
                self._drop(client)
            return False
        try:
            hello = json.loads(bytes(client.inbuf[:line_end]))
            client.filters = hello.get("filters") or None
            client.exact_ids = _exact_ids(client.filters)  # (a filter without can_id/can_mask: dropped)
            client.receive_own = bool(hello.get("receive_own_messages", False))
            client.network = str(hello.get("network") or "")
            if hello.get("version") != PROTOCOL_VERSION:
                raise ValueError("version")
        except (ValueError, AttributeError, TypeError, KeyError):
            self._drop(client)
            return False
        del client.inbuf[:line_end + 1]
        client.hello_done = True
        client.outbuf += b"OK\n"
        return True

    def _flush(self, client: _Client) -> None:
        try:
            sent = client.sock.send(client.outbuf)
        except BlockingIOError:
            sent = 0
        except OSError:
            self._drop(client)
            return
        del client.outbuf[:sent]
        want_write = bool(client.outbuf)
        if want_write != client.writing:
            client.writing = want_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            self._selector.modify(client.sock, events, client)


def serve(port: int = 0, state_file: Path | None = None, log_file: Path | None = None) -> int:
    """Run a hub until SIGINT/SIGTERM; after READY, output goes to ``log_file`` if given."""
    try:
        server = EmbeddedBusServer(port)
    except OSError as exc:
        print(f"embedded bus: cannot listen on {HOST}:{port}: {exc.strerror}", file=sys.stderr)
        return 1

    def _stop(*_):
        server._stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if state_file is not None:
        write_state(state_file, server.url, os.getpid())
    print(READY_PREFIX + server.url, flush=True)
    if log_file is not None:  # detached: the starter stops reading our pipes after READY
        log_fd = os.open(log_file, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.close(log_fd)
    try:
        server.serve_forever(0.2)
    finally:
        server.server_close()
        if state_file is not None:
            remove_state(state_file, os.getpid())
    return 0


# ------------------------------------------------------------------- server process control ----
def default_state_file() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/ftc-suspension-{os.getuid()}"
    return Path(base) / "ftc-suspension" / "embedded-bus.json"


def write_state(path: Path, url: str, pid: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"url": url, "pid": pid}))
    os.replace(tmp, path)


def read_state(path: Path) -> dict | None:
    """The recorded server, or None if there is none or its process is gone."""
    try:
        state = json.loads(path.read_text())
        url, pid = str(state["url"]), int(state["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    return {"url": url, "pid": pid}


def remove_state(path: Path, pid: int) -> None:
    state = read_state(path)
    if state is None or state["pid"] == pid:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


class EmbeddedBusProcess:
    """A server in a child process: started, health-checked and stopped by our code."""

    def __init__(self, port: int = 0, state_file: Path | None = None, detach: bool = False,
                 start_timeout_s: float = 10.0):
        cmd = [sys.executable, "-m", "dbc.embedded_bus", "--port", str(port)]
        if state_file is not None:
            cmd += ["--state-file", str(state_file)]
        if detach:
            log_file = (state_file or default_state_file()).with_suffix(".log")
            log_file.parent.mkdir(parents=True, exist_ok=True)
            cmd += ["--log-file", str(log_file)]
        self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        stdin=subprocess.DEVNULL, text=True,
                                        start_new_session=detach)
        self.url = self._wait_ready(start_timeout_s)
        if not health_check(self.url):
            self.stop()
            raise EmbeddedBusDown(f"embedded bus at {self.url} started but does not serve clients")

    def _wait_ready(self, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        stdout = self.process.stdout
        while time.monotonic() < deadline:
            ready, _, _ = select.select([stdout], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                break
            line = stdout.readline()
            if not line:  # the process ended
                err = self.process.stderr.read().strip().splitlines()
                self.process.wait()
                raise EmbeddedBusDown("embedded bus server failed to start"
                                      + (f": {err[-1]}" if err else ""))
            if line.startswith(READY_PREFIX):
                return line[len(READY_PREFIX):].strip()
        self.stop()
        raise EmbeddedBusDown(f"embedded bus server did not become ready in {timeout_s:g} s")

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        for stream in (self.process.stdout, self.process.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def health_check(url: str, timeout_s: float = 3.0) -> bool:
    """True if a client can join the bus at ``url`` (connection and hello answered)."""
    try:
        bus = EmbeddedBusClient(url, connect_timeout_s=timeout_s)
    except EmbeddedBusDown:
        return False
    bus.shutdown()
    return True


# ---------------------------------------------------------------------------------- client ----
def parse_url(url: str) -> tuple[str, int, str]:
    """(host, port, network) of ``tcp://HOST:PORT[/NETWORK]`` (network "" = the default one)."""
    text = url.strip()
    if text.startswith("tcp://"):
        text = text[len("tcp://"):]
    address, _, network = text.partition("/")
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in text or "/" in network.strip("/"):
        raise EmbeddedBusDown(f"embedded bus address {url!r} is not tcp://HOST:PORT[/NETWORK]")
    return host or HOST, int(port), network.strip("/")


def network_url(url: str, network: str) -> str:
    """The URL of another network on the same hub (``network`` "" = the default one)."""
    host, port, _ = parse_url(url)
    return f"tcp://{host}:{port}" + (f"/{network}" if network else "")


def embedded_url(channel: str | None) -> str:
    """URL of the embedded bus named by a channel: tcp://HOST:PORT, HOST:PORT or PORT, each with an
    optional /NETWORK; none: the bus in ``$FTC_EMBEDDED_BUS``, else the one ``hil bus start`` recorded."""
    if channel:
        channel = str(channel)
        if channel.partition("/")[0].isdigit():
            return f"tcp://127.0.0.1:{channel}"
        return channel if "://" in channel else f"tcp://{channel}"
    if os.environ.get(STATE_ENV):
        return os.environ[STATE_ENV]
    state = read_state(default_state_file())
    if state is None:
        raise EmbeddedBusDown("no embedded bus is running: start one with 'hil bus start' "
                              f"(or set {STATE_ENV}, or use 'hil run', which starts its own)")
    return state["url"]


class EmbeddedBusClient(can.BusABC):
    """A python-can bus on the embedded bus at ``channel`` (see ``embedded_url``).

    Registered as python-can's interface ``embedded`` (pyproject entry point), so
    ``can.Bus(interface="embedded", channel="tcp://127.0.0.1:PORT")``, ``python -m can.logger -i
    embedded -c ...``, ``python -m can.viewer`` and ``cantools monitor -i embedded`` join a bench."""

    def __init__(self, channel: str | None = None, can_filters=None, receive_own_messages: bool = False,
                 connect_timeout_s: float = 5.0, **kwargs):
        url = embedded_url(channel)
        self.url = url
        host, port, network = parse_url(url)
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            hello = {"version": PROTOCOL_VERSION, "filters": list(can_filters) if can_filters else None,
                     "receive_own_messages": bool(receive_own_messages), "network": network}
            self._sock.sendall(json.dumps(hello).encode() + b"\n")
            answer = b""
            while not answer.endswith(b"\n") and len(answer) < 64:
                chunk = self._sock.recv(1)
                if not chunk:
                    raise ConnectionResetError(104, "connection closed by the server")
                answer += chunk
            if answer != b"OK\n":
                raise ConnectionResetError(104, "not an embedded bus server")
        except (OSError, ValueError) as exc:
            if hasattr(self, "_sock"):
                _close_quietly(self._sock)
            raise EmbeddedBusDown(f"cannot join the embedded bus at {url}: {_describe(exc)}") from None
        self._sock.settimeout(None)
        self._inbuf = bytearray()
        self._offset = 0
        self.channel_info = f"embedded bus {url}"
        super().__init__(channel=url, can_filters=can_filters, **kwargs)

    def _recv_internal(self, timeout):
        deadline = None  # read the clock only once the buffer holds no whole record
        while True:
            msg, end = decode_record(self._inbuf, self._offset)
            if msg is not None:
                self._offset = end
                if self._offset > (1 << 16):
                    del self._inbuf[:self._offset]
                    self._offset = 0
                return msg, True  # filtered by the hub
            if timeout is None:
                remaining = None
            elif timeout <= 0.0:
                remaining = 0.0  # a poll: no clock needed
            elif deadline is None:
                deadline, remaining = time.monotonic() + timeout, timeout
            else:
                remaining = max(deadline - time.monotonic(), 0.0)
            try:
                ready, _, _ = select.select([self._sock], [], [], remaining)
            except (OSError, ValueError) as exc:
                raise EmbeddedBusDown(f"embedded bus at {self.url} went away: {_describe(exc)}") from None
            if not ready:
                return None, True
            try:
                chunk = self._sock.recv(1 << 16)
            except OSError as exc:
                raise EmbeddedBusDown(f"embedded bus at {self.url} went away: {_describe(exc)}") from None
            if not chunk:
                raise EmbeddedBusDown(f"embedded bus at {self.url} went away: connection closed by the server")
            self._inbuf += chunk

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``recv`` without its per-frame wrapper: the hub has applied the filters."""
        return self._recv_internal(timeout)[0]

    def send(self, msg: can.Message, timeout=None) -> None:
        self._write(encode_record(msg))

    def send_many(self, msgs) -> None:
        """Several frames in one write (the hub still forwards them one by one, in this order)."""
        self._write(b"".join(encode_record(msg) for msg in msgs))

    def _write(self, records: bytes) -> None:
        try:
            self._sock.sendall(records)
        except (OSError, ValueError) as exc:
            raise EmbeddedBusDown(f"embedded bus at {self.url} went away: {_describe(exc)}") from None

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        """Leave the bus without losing what was sent: half-close, read until the hub closes (at most
        ``SHUTDOWN_DRAIN_S``), then close. (Closing a socket with unread data makes the kernel send a
        reset, and the hub could lose the last frames this client sent.)"""
        if self._is_shutdown:
            return
        try:
            self._sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + SHUTDOWN_DRAIN_S
            while (remaining := deadline - time.monotonic()) > 0:
                ready, _, _ = select.select([self._sock], [], [], remaining)
                if not ready or not self._sock.recv(1 << 16):
                    break
        except OSError:
            pass
        _close_quietly(self._sock)
        super().shutdown()


def _describe(exc: BaseException) -> str:
    if isinstance(exc, ConnectionRefusedError):
        return "connection refused (no server on that port)"
    if isinstance(exc, socket.timeout):
        return "timed out"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dbc.embedded_bus",
                                     description="Serve the embedded CAN bus on 127.0.0.1.")
    parser.add_argument("--port", type=int, default=0, help="TCP port (default: a free one)")
    parser.add_argument("--state-file", type=Path, default=None,
                        help="record url and pid here while serving")
    parser.add_argument("--log-file", type=Path, default=None,
                        help="after READY, send output here (for a detached server)")
    args = parser.parse_args(argv)
    return serve(args.port, args.state_file, args.log_file)


if __name__ == "__main__":
    sys.exit(main())
