"""Bus load, per message and in total, from the DBC schedule or measured from a candump log.

Bits per frame as can-utils' canbusload counts them (n = data bytes):
    worst case (every stuff bit):  55 + 10*n standard, 80 + 10*n extended;
    without stuffing (``-i``):     47 + 8*n standard,  67 + 8*n extended.
CAN FD frames are counted with the same formulas at the nominal bit rate (an upper bound for BRS).
Each DBC network (message attribute ``Network``) is a bus of its own: the schedule is reported
per network, a log per channel (interface name); the goal (<= 50 % worst case) is the ECUs'
network's.

A bench log is measured over its run: from the first PLANT_SYNC to the last (the cycle marker
ends each period; the last one, RunState FINISHED, ends the run), the frames outside it left
out and counted (``run_window``). Before the first sync the nodes wait for each other and send
nothing but heartbeats, for as long as start-up takes (seconds where the kernels compile); a
lockstep log stamps those frames at the run's first cycle, so a 20 s run measured from its first
frame counted a first run's start-up heartbeats in its 20 s (a fresh clone's main job: 905 of
them, "bus load 50.1 %" against the schedule's 49.92 %), and a real-time log's wait diluted its
run (49.24 %). A log without two PLANT_SYNC frames is measured from its first frame to its last.
"""

from __future__ import annotations

from collections import Counter, OrderedDict, defaultdict
from dataclasses import dataclass
from typing import Iterable

from dbc.codec import SYNC_MESSAGE, CanCodec
from hil.candump_log import LogFrame

DEFAULT_BITRATE = 500_000
LOAD_GOAL_PERCENT = 50.0


def frame_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """(worst-case, unstuffed) bits of one frame with ``n_bytes`` of data."""
    if extended:
        return 80 + 10 * n_bytes, 67 + 8 * n_bytes
    return 55 + 10 * n_bytes, 47 + 8 * n_bytes


@dataclass(frozen=True)
class LoadRow:
    name: str
    frame_id: int
    is_extended: bool
    length: int
    frames_per_s: float
    worst_bits_per_s: float
    unstuffed_bits_per_s: float
    protected: bool  # E2E-protected control traffic (False: truth/instrumentation, unknown)


@dataclass(frozen=True)
class LoadReport:
    rows: list[LoadRow]
    bitrate: int
    source: str
    duration_s: float | None = None  # measured reports
    skipped: int = 0  # frames left out (error frames); unknown IDs are rows of their own
    has_goal: bool = True  # the load goal applies (the ECUs' network)
    outside_run: int | None = None  # measured over the run (``run_window``): frames before or after it

    def percent(self, bits_per_s: float) -> float:
        return 100.0 * bits_per_s / self.bitrate

    @property
    def worst_percent(self) -> float:
        return self.percent(sum(r.worst_bits_per_s for r in self.rows))

    @property
    def unstuffed_percent(self) -> float:
        return self.percent(sum(r.unstuffed_bits_per_s for r in self.rows))

    @property
    def protected_worst_percent(self) -> float:
        return self.percent(sum(r.worst_bits_per_s for r in self.rows if r.protected))


def schedule_load(codec: CanCodec, bitrate: int = DEFAULT_BITRATE,
                  network: str | None = None) -> tuple[LoadReport, list[str]]:
    """Load of every cyclic DBC message of ``network`` (default: the ECUs') at its GenMsgCycleTime;
    also the names without a cycle."""
    network = network or codec.networks()[0]
    rows, event_messages = [], []
    for info in sorted(codec.messages(network), key=lambda m: m.frame_id):
        if not info.cycle_time_s:
            event_messages.append(info.name)
            continue
        rate = 1.0 / info.cycle_time_s
        worst, unstuffed = frame_bits(info.length, info.is_extended)
        rows.append(LoadRow(info.name, info.frame_id, info.is_extended, info.length, rate,
                            rate * worst, rate * unstuffed, info.e2e_data_id is not None))
    return (LoadReport(rows, bitrate, f"DBC schedule ({codec.dbc_path.name}), {network} network",
                       has_goal=network == codec.networks()[0]), event_messages)


def run_window(frames: Iterable[LogFrame], codec: CanCodec) -> tuple[float, float] | None:
    """(start, end) of the bench run a log holds: the times of its first and last PLANT_SYNC
    (whatever their content: the ID marks the period); None without two at distinct times, or
    with a DBC that has no such message (another car's log, measured from first frame to last)."""
    sync = [info for info in codec.messages() if info.name == SYNC_MESSAGE]
    if not sync:
        return None
    sync_id = sync[0].frame_id
    first = last = None
    for frame in frames:
        if frame.can_id == sync_id and not frame.is_extended and not frame.is_error and not frame.is_remote:
            first = frame.timestamp_s if first is None else first
            last = frame.timestamp_s
    return (first, last) if first is not None and last > first else None


def measured_load(frames: Iterable[LogFrame], codec: CanCodec, bitrate: int = DEFAULT_BITRATE,
                  source: str = "log", has_goal: bool = True,
                  window: tuple[float, float] | None = None) -> LoadReport:
    """Load measured over a log's time span (first to last frame), all its frames as one bus; or
    over ``window`` (start, end: ``run_window``), the frames at start <= t < end."""
    tally: "OrderedDict[tuple[int, bool], list]" = OrderedDict()
    first = last = None
    skipped = outside = 0
    for frame in frames:
        if window is not None and not window[0] <= frame.timestamp_s < window[1]:
            outside += 1
            continue
        first = frame.timestamp_s if first is None else first
        last = frame.timestamp_s
        if frame.is_error:
            skipped += 1
            continue
        worst, unstuffed = frame_bits(0 if frame.is_remote else frame.length, frame.is_extended)
        entry = tally.setdefault((frame.can_id, frame.is_extended), [0, 0, 0, 0])
        entry[0] += 1
        entry[1] += worst
        entry[2] += unstuffed
        entry[3] = max(entry[3], frame.length)
    if window is not None:
        span = window[1] - window[0]
    elif first is None or last <= first:
        raise ValueError(f"{source}: needs frames spanning a time interval to measure a load")
    else:
        span = last - first
    rows = []
    for (can_id, extended), (count, worst, unstuffed, length) in sorted(tally.items()):
        info = codec.lookup(can_id, extended)
        name = info.name if info else f"unknown 0x{can_id:X}"
        rows.append(LoadRow(name, can_id, extended, length, count / span, worst / span,
                            unstuffed / span, bool(info and info.e2e_data_id is not None)))
    return LoadReport(rows, bitrate, source, duration_s=span, skipped=skipped, has_goal=has_goal,
                      outside_run=outside if window is not None else None)


def channel_networks(frames: Iterable[LogFrame], codec: CanCodec) -> dict[str, str]:
    """Each channel (interface name) of a log and the DBC network most of its known frames are on
    (a channel without a DBC frame is left out)."""
    tally: dict[str, Counter] = defaultdict(Counter)
    for frame in frames:
        info = codec.lookup(frame.can_id, frame.is_extended)
        if info is not None:
            tally[frame.channel][info.network] += 1
    return {channel: counts.most_common(1)[0][0] for channel, counts in tally.items()}


def measured_load_per_channel(frames: Iterable[LogFrame], codec: CanCodec, bitrate: int = DEFAULT_BITRATE,
                              source: str = "log") -> list[LoadReport]:
    """One report per channel of a log (each interface is a bus), each over the log's run
    (``run_window``) where it holds one; the goal applies to a channel most of whose DBC frames
    are on the ECUs' network."""
    frames = list(frames)
    by_channel: "OrderedDict[str, list[LogFrame]]" = OrderedDict()
    for frame in frames:
        by_channel.setdefault(frame.channel, []).append(frame)
    network_of = channel_networks(frames, codec)
    window = run_window(frames, codec)
    reports = []
    for channel, kept in by_channel.items():
        network = network_of.get(channel)
        label = f"{source}, channel {channel}" + (f" ({network} network)" if network else "")
        reports.append(measured_load(kept, codec, bitrate, source=label,
                                     has_goal=network in (None, codec.networks()[0]), window=window))
    if not reports:
        raise ValueError(f"{source}: needs frames spanning a time interval to measure a load")
    return reports


def format_report(report: LoadReport, event_messages: list[str] | None = None) -> str:
    over = f", over {report.duration_s:.3f} s" if report.duration_s else ""
    if report.outside_run is not None:
        over += (f" (the run: first to last {SYNC_MESSAGE}; {report.outside_run} frames outside it "
                 "not counted)")
    lines = [f"Bus load at {report.bitrate / 1000:g} kbit/s, {report.source}{over}:",
             f"{'message':<22}{'id':>10}{'bytes':>6}{'frames/s':>10}{'worst %':>9}{'unstuffed %':>13}"]
    for row in report.rows:
        ident = f"0x{row.frame_id:08X}" if row.is_extended else f"0x{row.frame_id:03X}"
        lines.append(f"{row.name:<22}{ident:>10}{row.length:>6}{row.frames_per_s:>10.1f}"
                     f"{report.percent(row.worst_bits_per_s):>9.2f}"
                     f"{report.percent(row.unstuffed_bits_per_s):>13.2f}")
    total_rate = sum(r.frames_per_s for r in report.rows)
    lines.append(f"{'total':<22}{'':>10}{'':>6}{total_rate:>10.1f}{report.worst_percent:>9.2f}"
                 f"{report.unstuffed_percent:>13.2f}")
    if any(r.protected for r in report.rows):
        lines.append(f"E2E-protected control traffic alone: {report.protected_worst_percent:.2f} % worst case")
    if report.has_goal:
        verdict = "met" if report.worst_percent <= LOAD_GOAL_PERCENT else "missed"
        lines.append(f"goal <= {LOAD_GOAL_PERCENT:g} % worst case: {verdict} ({report.worst_percent:.2f} %)")
    if event_messages:
        lines.append(f"not counted (no GenMsgCycleTime): {', '.join(event_messages)}")
    if report.skipped:
        lines.append(f"error frames not counted: {report.skipped}")
    return "\n".join(lines)
