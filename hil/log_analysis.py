"""``hil analyze``: a candump log decoded with the DBC, the run's metrics recomputed, plots drawn.

Reads our ``candump.log`` or any can-utils log (``-x`` R/T suffixes, CAN FD ``##`` lines, error
frames, extended IDs: all parsed by ``hil.candump_log``; frames whose ID the DBC does not know,
FD, remote and error frames are skipped and counted). Per message the E2E checks of the
receivers are replayed (``dbc.codec.RxMonitor`` on the log's timestamps).

Metrics (the keys of the in-process run; None where the bus does not carry the quantity):
roll/pitch/heave-acceleration RMS from TRUTH_BODY; the isolated corner and the isolation time
(first SUP_CMD naming a corner, at the start of its cycle: frames are placed in their plant cycle
by their alive counter, see ``_cycle_of``); false alarms (a corner isolated other
than the one whose TRUTH_FDELTA is non-zero, or before its loss starts); the fault-estimate
error (that corner's FaultEstimate against its F_delta at the truth samples after isolation); the
largest CurrentSetpoint; E2E errors; and the bus load measured over the log's run (first to
last PLANT_SYNC: ``hil.busload.run_window``, ``measured_load``, 55 + 10 n bits per frame) per
network: a channel (the log's interface name) belongs to the DBC network most of its frames
belong to. Bench-network frames (the truth) belong to the cycle of the TRUTH_SYNC before them.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import can
import numpy as np

from dbc.codec import CanCodec, CodecError, RxMonitor, latest_cycle_with, nearest_cycle
from ecu.calibration import CORNERS
from hil.bus_logger import MCAP_MAGIC, read_mcap_frames
from hil.busload import DEFAULT_BITRATE, channel_networks, measured_load, run_window
from hil.candump_log import LogFrame, read_log
from hil.reference import NORMALISED

TRUTH_MESSAGES = ("TRUTH_BODY", "TRUTH_FDELTA", "TRUTH_DAMPER_FORCE")


class LogContentError(ValueError):
    """A well-formed log that holds nothing to analyse; the message is one line for the user."""


@dataclass
class DecodedLog:
    series: dict = field(default_factory=lambda: defaultdict(list))  # message -> [(t, cycle, signals)]
    frames: int = 0
    start_s: float = 0.0  # timestamp of the first frame
    unknown_ids: int = 0
    skipped_other: int = 0  # FD, remote and error frames
    e2e: dict = field(default_factory=dict)
    load_percent: float | None = None  # the ECUs' network (the DBC's first)
    load_unstuffed_percent: float | None = None
    bench_load_percent: float | None = None  # the bench's instrumentation network(s), worst case
    channels: set = field(default_factory=set)
    frames_by_sender: Counter = field(default_factory=Counter)  # frames of the DBC's IDs, by the message's sender
    mcap_complete: bool | None = None  # an MCAP input: finished (True) or read up to its last chunk (False)

    def times(self, name: str) -> np.ndarray:
        """Seconds from the log's first frame (a log's timestamps are Unix times)."""
        return np.array([t - self.start_s for t, _, _ in self.series.get(name, [])])

    def cycles(self, name: str) -> np.ndarray:
        """Plant cycle of each frame: PLANT_SYNC frames seen before it, minus one."""
        return np.array([k for _, k, _ in self.series.get(name, [])], dtype=np.int64)

    def values(self, name: str, signal: str) -> np.ndarray:
        return np.array([s[signal] for _, _, s in self.series.get(name, [])], dtype=float)


def decode_log(lines, codec: CanCodec, source: str = "log", bitrate: int = DEFAULT_BITRATE) -> DecodedLog:
    """Decode every frame of a log (raises LogFormatError with the line number of a bad line)."""
    return decode_frames(read_log(lines, source), codec, source, bitrate)


def decode_frames(frames: Iterable[LogFrame], codec: CanCodec, source: str = "log",
                  bitrate: int = DEFAULT_BITRATE) -> DecodedLog:
    """Decode logged frames (a candump log's or an MCAP file's, in order)."""
    decoded = DecodedLog()
    monitor = RxMonitor(codec)
    kept: list[LogFrame] = []
    ecu_network = codec.networks()[0]
    truth_cycle_modulo = codec.signal_modulo("TRUTH_SYNC", "Cycle")
    cycle = bench_cycle = -1
    for frame in frames:
        if decoded.frames == 0:
            decoded.start_s = frame.timestamp_s
        decoded.frames += 1
        decoded.channels.add(frame.channel)
        kept.append(frame)
        if frame.is_fd or frame.is_remote or frame.is_error:
            decoded.skipped_other += 1
            continue
        info = codec.lookup(frame.can_id, frame.is_extended)
        if info is None:
            decoded.unknown_ids += 1
            continue
        if info.senders:
            decoded.frames_by_sender[info.senders[0]] += 1
        message = _as_message(frame)
        try:
            result = monitor.receive(message, frame.timestamp_s)
        except CodecError:
            decoded.unknown_ids += 1
            continue
        if not result.valid:  # the receivers reject it too (E2E): counted, not believed
            continue
        if info.name == "PLANT_SYNC":
            cycle += 1
        if info.name == "TRUTH_SYNC":  # the bench network's own cycle marker, nearest the ECUs' count
            bench_cycle = nearest_cycle(int(result.signals["Cycle"]), truth_cycle_modulo, cycle)
        frame_cycle = (bench_cycle if info.network != ecu_network and bench_cycle >= 0
                       else _cycle_of(info, result.signals, cycle))
        decoded.series[info.name].append((frame.timestamp_s, frame_cycle, result.signals))
    counts = monitor.counts
    decoded.e2e = {"e2e_errors": counts.errors, **{k: v for k, v in counts.as_dict().items()
                                                   if k not in ("errors", "ok", "unknown_ids")}}
    network_of = channel_networks(kept, codec)
    window = run_window(kept, codec)  # (the run: start-up's heartbeats left out)
    for network in codec.networks():
        frames = [f for f in kept if network_of.get(f.channel, ecu_network) == network]
        try:
            report = measured_load(frames, codec, bitrate, source=source, window=window)
        except ValueError:
            continue
        if network != ecu_network:
            decoded.bench_load_percent = (decoded.bench_load_percent or 0.0) + report.worst_percent
        else:
            decoded.load_percent, decoded.load_unstuffed_percent = report.worst_percent, report.unstuffed_percent
    return decoded


CYCLE_MESSAGES_PREFIXES = ("PLANT_SENSORS_", "ECU_", "SUP_CMD")


def _cycle_of(info, signals: dict, sync_cycle: int) -> int:
    """The plant cycle a frame belongs to.

    Control frames sent once per cycle carry the cycle mod 16 in their alive counter: such a frame
    belongs to the latest cycle with that counter (a supervisor command may be logged after the
    next cycle's sync, the plant does not wait for it). Other frames belong to the cycle of the
    last PLANT_SYNC before them.
    """
    if info.name.startswith(CYCLE_MESSAGES_PREFIXES) and "Counter" in signals and sync_cycle >= 0:
        return latest_cycle_with(int(signals["Counter"]), sync_cycle)
    return sync_cycle


def _as_message(frame: LogFrame):
    return can.Message(arbitration_id=frame.can_id, is_extended_id=frame.is_extended, data=frame.data,
                       timestamp=frame.timestamp_s)


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x ** 2))) if x.size else None


def metrics_from_log(decoded: DecodedLog, period_s: float) -> dict:
    roll = decoded.values("TRUTH_BODY", "Roll")
    truth_t = decoded.times("TRUTH_FDELTA")
    truth_k = decoded.cycles("TRUTH_FDELTA")
    fdelta = np.column_stack([decoded.values("TRUTH_FDELTA", f"FDelta{c}") for c in CORNERS]) \
        if truth_t.size else np.zeros((0, 4))
    faulty = None
    onset_s = None
    if fdelta.size:
        peaks = np.abs(fdelta).max(axis=0)
        if peaks.max() > 0:
            faulty = int(np.argmax(peaks))
            onset_s = float(truth_k[np.argmax(np.abs(fdelta[:, faulty]) > 0)] * period_s)
    iso = decoded.values("SUP_CMD", "IsolatedCorner")
    isolated = isolation_time = None
    names_a_corner = (iso >= 1) & (iso <= len(CORNERS))  # (a value outside the VAL_ table names none)
    if names_a_corner.any():
        first = int(np.argmax(names_a_corner))
        isolated = CORNERS[int(iso[first]) - 1]
        isolation_time = float(decoded.cycles("SUP_CMD")[first] * period_s)
    false_alarms = 0
    if isolated is not None:
        wrong = faulty is None or CORNERS.index(isolated) != faulty
        early = onset_s is not None and isolation_time < onset_s - period_s
        false_alarms = int(wrong or early)
    estimate_error = None
    if isolated is not None and faulty is not None and CORNERS.index(isolated) == faulty:
        name = f"ECU_{isolated}_OUT"
        est_k, est = decoded.cycles(name), decoded.values(name, "FaultEstimate")
        by_cycle = dict(zip(est_k.tolist(), est.tolist()))  # the estimate of cycle k, from sample k's sensors
        pairs = [(by_cycle[k], f) for k, f in zip(truth_k.tolist(), fdelta[:, faulty].tolist())
                 if k * period_s >= isolation_time and k in by_cycle]
        if pairs:
            est_a, true = np.array(pairs).T
            denominator = _rms(true)
            if denominator:
                estimate_error = float(np.sqrt(np.mean((est_a - true) ** 2)) / denominator)
    setpoints = [decoded.values(f"ECU_{c}_OUT", "CurrentSetpoint") for c in CORNERS]
    max_current = max((float(s.max()) for s in setpoints if s.size), default=None)
    syncs = decoded.cycles("PLANT_SYNC")
    cycles_run = int(syncs.max()) if syncs.size else None  # the last sync (FINISHED) follows the last cycle
    return {
        "roll_rms_rad": _rms(roll),
        "pitch_rms_rad": _rms(decoded.values("TRUTH_BODY", "Pitch")),
        "heave_acc_rms_mps2": _rms(decoded.values("TRUTH_BODY", "HeaveAcc")),
        "tyre_force_rms_n": None,  # not on the bus
        "isolated_corner": isolated,
        "isolation_time_s": isolation_time,
        "fault_onset_s": onset_s,
        "false_alarms": false_alarms,
        "fault_estimate_rel_rms_error": estimate_error,
        "max_current_a": max_current,
        "compensation_not_deliverable_fraction": None,  # the corners' status is not on the bus
        "compensation_saturated_fraction": None,
        "sim_s": cycles_run * period_s if cycles_run else None,
        "truth_samples": int(roll.size),
        **decoded.e2e,
        "bus_load_percent": decoded.load_percent,
        "bus_load_unstuffed_percent": decoded.load_unstuffed_percent,
        "bench_bus_load_percent": decoded.bench_load_percent,
        "frames_in_log": decoded.frames,
        "unknown_ids": decoded.unknown_ids,
        "skipped_fd_remote_error": decoded.skipped_other,
    }


def write_plots(decoded: DecodedLog, out_dir: Path, codec: CanCodec, metrics: dict | None = None,
                passive_roll: tuple[np.ndarray, np.ndarray] | None = None) -> list[Path]:
    """The run's plots. roll.png overlays ``passive_roll`` ((t, roll) of the passive reference) and
    marks the leak's onset and the isolation (``metrics``); residuals.png marks the decision
    threshold and ResidualNorm's DBC range limit, where the signal saturates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    metrics = metrics or {}
    period = codec.info("PLANT_SYNC").cycle_time_s
    fig, ax = plt.subplots(figsize=(8, 3))
    if passive_roll is not None:
        ax.plot(passive_roll[0], passive_roll[1] * 1e3, lw=0.8, color="0.6", label="passive (0 A), same scenario")
    # simulation time from the cycle index (the log's own times include the wait for the nodes)
    ax.plot(decoded.cycles("TRUTH_BODY") * period, decoded.values("TRUTH_BODY", "Roll") * 1e3, lw=0.8,
            color="C0", label="this run")
    for key, label, color in (("fault_onset_s", "leak onset", "C3"), ("isolation_time_s", "isolation", "C2")):
        if metrics.get(key) is not None:
            ax.axvline(metrics[key], color=color, lw=0.8, ls="--", label=f"{label} {metrics[key]:.3f} s")
    title = "Roll angle (TRUTH_BODY)"
    if metrics.get("roll_rms_normalised") is not None:
        title += f": RMS {metrics['roll_rms_normalised']:.2f}x passive"
    ax.set(xlabel="t (s)", ylabel="roll (mrad)", title=title)
    ax.legend(fontsize=7, loc="upper right")
    save(fig, "roll.png")
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    td = decoded.times("TRUTH_DAMPER_FORCE")
    ts = decoded.times("SUP_CMD")
    for ax, c in zip(axes, CORNERS):
        ax.plot(td, decoded.values("TRUTH_DAMPER_FORCE", f"DamperForce{c}"), lw=0.6, label="damper force")
        if ts.size:
            ax.plot(ts, decoded.values("SUP_CMD", f"CompForce{c}"), lw=0.8, label="compensation request")
        ax.set_ylabel(f"{c} (N)")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t (s)")
    save(fig, "forces.png")
    fig, ax = plt.subplots(figsize=(8, 3))
    for c in CORNERS:
        name = f"ECU_{c}_OUT"
        ax.plot(decoded.times(name), decoded.values(name, "CurrentSetpoint"), lw=0.6, label=c)
    ax.set(xlabel="t (s)", ylabel="current setpoint (A)", title="Damper currents (ECU_xx_OUT)")
    ax.legend(fontsize=7)
    save(fig, "currents.png")
    fig, ax = plt.subplots(figsize=(8, 3))
    for c in CORNERS:
        name = f"ECU_{c}_OUT"
        ax.plot(decoded.times(name), decoded.values(name, "ResidualNorm"), lw=0.6, label=c)
    ax.axhline(1.0, color="k", lw=0.5, ls="--", label="threshold")
    limit = codec.signal_range("ECU_FL_OUT", "ResidualNorm")[1]
    ax.axhline(limit, color="C3", lw=0.6, ls=":", label=f"DBC range limit {limit:g} (saturates)")
    ax.set(xlabel="t (s)", ylabel="sqrt(score / threshold)", title="Isolation residuals (ResidualNorm)")
    ax.legend(fontsize=7)
    save(fig, "residuals.png")
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    tf = decoded.times("TRUTH_FDELTA")
    for ax, c in zip(axes, CORNERS):
        ax.plot(tf, decoded.values("TRUTH_FDELTA", f"FDelta{c}"), lw=0.8, label="F_delta (truth)")
        name = f"ECU_{c}_OUT"
        ax.plot(decoded.times(name), decoded.values(name, "FaultEstimate"), "--", lw=0.6, label="F_delta estimate")
        ax.set_ylabel(f"{c} (N)")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("F_delta estimate of each corner's ECU (it assumes its own damper leaks;\n"
                 "only the isolated corner's estimate is a measurement)", fontsize=9)
    save(fig, "fault_estimates.png")
    return written


def format_report(metrics: dict, settings: dict | None = None, plots=()) -> str:
    lines = ["# HIL run report", ""]
    ratios = [(label, metrics[name]) for name, label in NORMALISED.values() if metrics.get(name) is not None]
    if ratios:  # the figures a reader wants first: against the passive suspension on the same scenario
        lines += [f"**{metrics['verdict']}**" if metrics.get("verdict") else "", "",
                  "| RMS / passive (same road, fault, plant) | ratio |", "| --- | --- |"]
        lines += [f"| {label} | {value:.3f} |" for label, value in ratios]
        lines.append("")
    if settings:
        lines += ["## Settings", "", "| setting | value |", "| --- | --- |"]
        lines += [f"| {k} | {v} |" for k, v in settings.items()]
        lines.append("")
    lines += ["## Metrics", "", "| metric | value |", "| --- | --- |"]
    for key, value in metrics.items():
        text = f"{value:.6g}" if isinstance(value, float) else ("-" if value is None else str(value))
        lines.append(f"| {key} | {text} |")
    if plots:
        lines += ["", "## Plots", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in plots]
    return "\n".join(lines) + "\n"


def read_log_file(path: Path) -> tuple[list[LogFrame], bool | None]:
    """The frames of a candump log or of an MCAP file (``hil log``'s run.mcap: its raw frames, up to
    its last complete chunk if its writer was killed), and whether the MCAP is complete (None: a
    candump log). A bad line is a LogFormatError; a binary file not MCAP, a UnicodeDecodeError."""
    with open(path, "rb") as handle:
        is_mcap = handle.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    if is_mcap:
        with open(path, "rb") as handle:
            return read_mcap_frames(handle, str(path))
    with open(path, encoding="ascii", errors="strict") as handle:
        return list(read_log(handle, str(path))), None


def analyze_file(path: Path, codec: CanCodec, bitrate: int = DEFAULT_BITRATE) -> tuple[DecodedLog, dict]:
    """Decode and measure a log: a candump log, or an MCAP file (``hil log``'s run.mcap, its raw
    frames; one whose writer was killed is read up to its last complete chunk, and
    ``DecodedLog.mcap_complete`` says so). A log with no valid frame of the DBC is a LogContentError."""
    frames, complete = read_log_file(path)
    decoded = decode_frames(frames, codec, source=str(path), bitrate=bitrate)
    decoded.mcap_complete = complete
    if not decoded.series:
        what = ("has no frames" if decoded.frames == 0
                else f"has {decoded.frames} frames, none of them a valid frame of {codec.dbc_path.name}")
        raise LogContentError(f"{path} {what}: nothing to analyse")
    period = codec.info("PLANT_SYNC").cycle_time_s
    return decoded, metrics_from_log(decoded, period)
