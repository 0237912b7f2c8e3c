"""The embedded bus: one CAN bus shared by processes on a kernel without vcan.

A python-can-remote websocket server, bound to 127.0.0.1, hosts one python-can ``virtual``
channel; each client process gets its own virtual bus on that channel, so every frame a client
sends reaches every other client, like nodes on one CAN bus (per-sender order is kept; two
receivers may see two concurrent senders interleaved differently).

Known flaws of python-can-remote 0.3 handled here:
* a client killed with SIGKILL left its server-side virtual bus registered, its queue filling
  forever: the per-client loops here always shut the per-client bus down;
* ``set_filters()`` after construction is ignored: filters are taken at construction only, and
  applied both on the server side and in the client;
* a dead server surfaced as a websocket error (not a ``can.CanError``) or, in ``shutdown()``,
  as a hang: the client raises ``EmbeddedBusDown`` (a ``can.CanOperationError``) and shuts down
  within a bounded time.

Run a server in the foreground with ``python -m hil.embedded_bus [--port N]``; it prints
``READY ws://127.0.0.1:PORT/`` once it accepts clients.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from http.server import HTTPServer
from pathlib import Path
from socketserver import ThreadingMixIn

import can
from can_remote.client import RemoteBus
from can_remote.protocol import RemoteError
from can_remote.server import ClientRequestHandler, RemoteServerProtocol
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

HOST = "127.0.0.1"
VIRTUAL_CHANNEL = "ftc-embedded-bus"
READY_PREFIX = "READY "
STATE_ENV = "FTC_EMBEDDED_BUS"  # URL of the embedded bus to join, overrides the state file


class EmbeddedBusDown(can.CanOperationError):
    """The embedded bus server cannot be reached or went away."""


# ---------------------------------------------------------------------------------- server ----
class _ClientProtocol(RemoteServerProtocol):
    """Per-client protocol whose loops always release the client's virtual bus."""

    def _send_to_client(self):
        try:
            while self.running:
                msg = self.bus.recv(0.2)
                if msg is not None:
                    self.send_msg(msg)
        except Exception:  # the client's socket is gone
            pass
        finally:
            self.running = False
            self.bus.shutdown()
            _close_quietly(self._ws.socket)

    def run(self):
        self._send_thread.start()
        try:
            self._receive_from_client()
        except Exception:  # connection reset, malformed frame: drop this client only
            pass
        finally:
            self.running = False
            _close_quietly(self._ws.socket)
            self._send_thread.join(2.0)


def _close_quietly(sock):
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        sock.close()
    except OSError:
        pass


class _ClientHandler(ClientRequestHandler):
    def start_websocket(self):
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
        offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
        protocol_name = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
        self.send_header("Sec-WebSocket-Protocol", protocol_name)
        self.end_headers()
        websocket = WebSocket(None, protocol_name, sock=self.request)
        try:
            protocol = _ClientProtocol(self.server.config, websocket)
        except Exception:
            return
        self.server.clients.append(protocol)
        try:
            protocol.run()
        finally:
            self.server.clients.remove(protocol)
            self.close_connection = True


class EmbeddedBusServer(ThreadingMixIn, HTTPServer):
    """The server itself (in-process). Binds 127.0.0.1 only."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, port: int = 0):
        self.config = {"interface": "virtual", "channel": VIRTUAL_CHANNEL,
                       "preserve_timestamps": True}
        self.clients: list[_ClientProtocol] = []
        HTTPServer.__init__(self, (HOST, port), _ClientHandler)

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.server_port}/"


def serve(port: int = 0, state_file: Path | None = None, log_file: Path | None = None) -> int:
    """Run a server until SIGINT/SIGTERM; after READY, output goes to ``log_file`` if given."""
    try:
        server = EmbeddedBusServer(port)
    except OSError as exc:
        print(f"embedded bus: cannot listen on {HOST}:{port}: {exc.strerror}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def _stop(*_):
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    thread.start()
    if state_file is not None:
        write_state(state_file, server.url, os.getpid())
    print(READY_PREFIX + server.url, flush=True)
    if log_file is not None:  # detached: the starter stops reading our pipes after READY
        log_fd = os.open(log_file, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.close(log_fd)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        server.shutdown()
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
        cmd = [sys.executable, "-m", "hil.embedded_bus", "--port", str(port)]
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
    """True if a client can join the bus at ``url`` (full websocket + bus handshake)."""
    try:
        bus = EmbeddedBusClient(url, connect_timeout_s=timeout_s)
    except EmbeddedBusDown:
        return False
    bus.shutdown()
    return True


# ---------------------------------------------------------------------------------- client ----
class EmbeddedBusClient(can.BusABC):
    """A python-can bus on the embedded bus at ``url``."""

    def __init__(self, url: str, can_filters=None, receive_own_messages: bool = False,
                 connect_timeout_s: float = 5.0, **kwargs):
        self.url = url
        config = {"receive_own_messages": receive_own_messages}
        if can_filters:
            config["can_filters"] = list(can_filters)
        previous = socket.getdefaulttimeout()
        socket.setdefaulttimeout(connect_timeout_s)
        try:
            self._remote = RemoteBus(url, **config)
        except (OSError, RemoteError, AssertionError, WebsocketClosed, ValueError) as exc:
            raise EmbeddedBusDown(f"cannot join the embedded bus at {url}: "
                                  f"{_describe(exc)}") from None
        finally:
            socket.setdefaulttimeout(previous)
        self._remote.socket.settimeout(None)
        self.channel_info = f"embedded bus {url}"
        super().__init__(channel=url, can_filters=can_filters, **kwargs)

    def _recv_internal(self, timeout):
        try:
            msg = self._remote.recv(timeout)
        except (WebsocketClosed, OSError, ValueError, RemoteError) as exc:
            raise EmbeddedBusDown(f"embedded bus at {self.url} went away: {_describe(exc)}") from None
        return msg, False

    def send(self, msg: can.Message, timeout=None) -> None:
        if not msg.timestamp:
            msg.timestamp = time.time()
        try:
            self._remote.send(msg)
        except (OSError, ValueError) as exc:
            raise EmbeddedBusDown(f"embedded bus at {self.url} went away: {_describe(exc)}") from None

    def fileno(self) -> int:
        return self._remote.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        ws = self._remote.remote_protocol._ws
        try:
            ws.close()
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline and ws.wait(0.1):
                ws.read()
        except Exception:
            pass
        _close_quietly(ws.socket)
        can.BusABC.shutdown(self._remote)  # skip RemoteBus.shutdown: it can loop forever
        super().shutdown()


def _describe(exc: BaseException) -> str:
    if isinstance(exc, WebsocketClosed):
        return "connection closed by the server"
    if isinstance(exc, ConnectionRefusedError):
        return "connection refused (no server on that port)"
    if isinstance(exc, socket.timeout):
        return "timed out"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.embedded_bus",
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
