"""The MCAP writer of ``hil log``: a process of its own, at the lowest CPU priority, that follows
candump.log as the logger writes it and puts every whole line into run.mcap.

    python -m hil.mcap_follower LOG MCAP [--dbc PATH] [--settings JSON]

The logger flushes candump.log once per cycle; this process reads what is there, encodes it
(``hil.bus_logger.McapRecorder``: decoded channels, raw frames, events) and hands each batch to
the operating system, so run.mcap grows in chunks during the run and a reader sees a file
readable up to its last complete chunk. During the run it has Linux's SCHED_IDLE policy (where
it may leave it again: root, or RLIMIT_NICE >= 1; else nice 19 alone) and takes only the CPU the
bench leaves idle (measured on this 2-core machine: encoding inside the logger process cost the
lockstep bench a quarter of its speed, 0.87x against 1.18x real time on T1; at nice 19 alone the
follower still cost it 10 %: 1.89x against 2.08x with it stopped); once the logger has gone, back
to the normal policy at the logger's own nice value for the backlog where the kernel allows that
(root, or RLIMIT_NICE high enough), else at nice 19 (the logger takes over from a follower other
work starves: ``hil.bus_logger.BusLogger.finish_mcap``). Its standard input is a pipe from the logger:
when that closes (the logger finished, or was killed) it reads the log to its last whole line,
finishes the file (summary, footer) and exits.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import select
import signal
import sys
import time
from pathlib import Path

from dbc.codec import CanCodec, CodecError
from hil.bus_logger import McapRecorder
from hil.candump_log import LogFormatError, parse_line

POLL_S = 0.02  # how long it sleeps when the log has nothing new
READ_BYTES = 1 << 16


def _writer_gone(stream) -> bool:
    """Whether the logger closed its end of the pipe (it finished or died)."""
    readable, _, _ = select.select([stream], [], [], 0.0)
    return bool(readable) and os.read(stream.fileno(), 1) == b""


def follow(log_path: Path, mcap_path: Path, codec: CanCodec, settings: dict, writer_gone,
           on_writer_gone=None) -> int:
    """Put every whole line of ``log_path`` into ``mcap_path`` until ``writer_gone()``; returns frames.
    ``on_writer_gone()`` is called once, as soon as the writer is seen gone (the backlog follows)."""
    recorder = McapRecorder(mcap_path, codec, settings)
    frames, pending, line_no = 0, "", 0
    gone = False
    with open(log_path, encoding="ascii", errors="replace") as handle:
        while True:
            if not gone and writer_gone():  # (before the read: an empty read after it is the end)
                gone = True
                if on_writer_gone is not None:
                    on_writer_gone()
            text = handle.read(READ_BYTES)
            if not text:
                if gone:
                    break  # (a partial last line of a killed logger is left out, as hil run trims it)
                time.sleep(POLL_S)
                continue
            *lines, pending = (pending + text).split("\n")
            for line in lines:
                line_no += 1
                frame = parse_line(line, line_no, str(log_path))
                if frame is None:
                    continue
                recorder.add_logged(frame)
                frames += 1
            recorder.flush()
    recorder.finish()
    return frames


def _can_leave_idle_policy() -> bool:
    """Whether the kernel will let this process back from SCHED_IDLE to the normal policy at nice
    19: as root, or with an RLIMIT_NICE of at least 1 (sched(7)). Without that the follower stays
    at nice 19 only: idle-only to the end, other busy processes could starve the run's last step."""
    if os.geteuid() == 0:
        return True
    try:
        return resource.getrlimit(resource.RLIMIT_NICE)[0] >= 1
    except (AttributeError, OSError, ValueError):
        return False


def _leave_idle_policy(nice: int) -> None:
    """The run is over: back to the normal policy, at ``nice`` (the logger's) where the kernel lets
    this process lower its nice value again, so that other busy processes cannot starve the
    backlog's end (measured: beside three busy loops on this 2-core machine a follower at nice 19
    had not finished a 10 s real-time run's run.mcap when ``hil run`` gave up on its logger, 120 s)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except (AttributeError, OSError):
        pass


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="hil.mcap_follower", description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("mcap")
    parser.add_argument("--dbc", default=None)
    parser.add_argument("--settings", default="{}")
    args = parser.parse_args(argv)
    # it ends when the logger closes the pipe, not on the terminal's Ctrl-C (the logger drains first)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logger_nice = os.getpriority(os.PRIO_PROCESS, 0)  # (inherited from the logger)
    try:
        os.nice(19)
    except OSError:
        pass
    if _can_leave_idle_policy():  # Linux: during the run only on a core nothing else wants (nice 19
        try:  # still cost the bench 10 %)
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (AttributeError, OSError):
            pass
    try:
        follow(Path(args.log), Path(args.mcap), CanCodec(args.dbc) if args.dbc else CanCodec(),
               json.loads(args.settings), lambda: _writer_gone(sys.stdin),
               lambda: _leave_idle_policy(logger_nice))
    except (OSError, LogFormatError, CodecError, ValueError) as exc:
        print(f"hil.mcap_follower: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
