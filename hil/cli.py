"""``hil``: the bench's command line.

    hil busload [--dbc PATH] [--bitrate 500000] [LOG]   bus load from the DBC schedule or a candump log
    hil bus serve [--port N]                            run an embedded bus in the foreground
    hil bus start | stop | status                       a background embedded bus for separately started nodes

Every bad input ends in one line on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time

from dbc.codec import CanCodec, CodecError
from hil import busload
from hil.candump_log import LogFormatError, read_log
from hil.embedded_bus import (EmbeddedBusDown, EmbeddedBusProcess, default_state_file, health_check,
                              read_state, remove_state, serve)

PROG = "hil"
EXIT_USAGE = 2


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _cmd_busload(args) -> int:
    if args.bitrate <= 0:
        raise UsageError(f"--bitrate must be > 0, got {args.bitrate}")
    codec = CanCodec(args.dbc)
    if args.log is None:
        report, events = busload.schedule_load(codec, args.bitrate)
        print(busload.format_report(report, events))
        return 0
    try:
        with open(args.log, errors="strict") as handle:
            report = busload.measured_load(read_log(handle, source=args.log), codec, args.bitrate,
                                           source=args.log)
    except UnicodeDecodeError:
        raise UsageError(f"{args.log} is not a text candump log") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print(busload.format_report(report))
    return 0


def _cmd_bus_serve(args) -> int:
    return serve(args.port, None)


def _cmd_bus_start(args) -> int:
    state_file = default_state_file()
    state = read_state(state_file)
    if state is not None and health_check(state["url"]):
        print(f"embedded bus already running at {state['url']} (pid {state['pid']})")
        return 0
    server = EmbeddedBusProcess(args.port, state_file=state_file, detach=True)
    for stream in (server.process.stdout, server.process.stderr):
        stream.close()
    print(f"embedded bus running at {server.url} (pid {server.pid}); stop it with 'hil bus stop'")
    return 0


def _cmd_bus_stop(args) -> int:
    state_file = default_state_file()
    state = read_state(state_file)
    if state is None:
        print("no embedded bus is running")
        return 0
    os.kill(state["pid"], signal.SIGTERM)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and read_state(state_file) is not None:
        time.sleep(0.05)
    if read_state(state_file) is not None:
        os.kill(state["pid"], signal.SIGKILL)
        remove_state(state_file, state["pid"])
    print(f"embedded bus at {state['url']} stopped")
    return 0


def _cmd_bus_status(args) -> int:
    state = read_state(default_state_file())
    if state is None:
        print("no embedded bus is running")
        return 1
    healthy = health_check(state["url"])
    print(f"embedded bus at {state['url']} (pid {state['pid']}): "
          f"{'serving' if healthy else 'NOT answering'}")
    return 0 if healthy else 1


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="HIL bench of the fault-tolerant suspension")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    load = sub.add_parser("busload", help="bus load from the DBC schedule or a candump log")
    load.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    load.add_argument("--bitrate", type=int, default=busload.DEFAULT_BITRATE, help="bit/s (default 500000)")
    load.add_argument("log", nargs="?", default=None, help="candump -L log to measure")
    load.set_defaults(handler=_cmd_busload)

    bus = sub.add_parser("bus", help="the embedded bus (for kernels without vcan)")
    bus_sub = bus.add_subparsers(dest="bus_command", required=True, parser_class=_Parser)
    serve_p = bus_sub.add_parser("serve", help="serve in the foreground until Ctrl-C")
    serve_p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: free)")
    serve_p.set_defaults(handler=_cmd_bus_serve)
    start_p = bus_sub.add_parser("start", help="start in the background and record it")
    start_p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: free)")
    start_p.set_defaults(handler=_cmd_bus_start)
    bus_sub.add_parser("stop", help="stop the recorded background bus").set_defaults(handler=_cmd_bus_stop)
    bus_sub.add_parser("status", help="is the recorded bus serving?").set_defaults(handler=_cmd_bus_status)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return args.handler(args)
    except (UsageError, CodecError, LogFormatError, EmbeddedBusDown) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except FileNotFoundError as exc:
        print(f"{PROG}: error: {exc.filename}: no such file", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"{PROG}: error: {exc.filename or ''}: {exc.strerror}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
