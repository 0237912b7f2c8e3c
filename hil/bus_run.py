"""``hil run`` over the bus: the HIL bench as separate processes, like a bench of real ECUs.

Order: the embedded bus (if the spec asks for it and none is given), the logger (``hil log``),
the four ``ecu-corner`` and the ``ecu-supervisor`` processes, then ``plant-sim run`` (the time
master, which waits until it hears all five). When the plant finishes, the ECUs get SIGTERM,
then the logger; each node writes a summary (frames sent, E2E counts). The log is analysed with
``hil.log_analysis`` (the code of ``hil analyze``) into metrics.json, report.md and the plots.
A node that dies during the run does not end it: the others go on under their documented
fallbacks (a dead corner's damper at 0 A, corners nominal without the supervisor), its death is
recorded (``node_failures`` in metrics.json: which node, how, when it was last heard) and the run
exits 3. The plant's or the hub's death ends the run cleanly (the same files, exit 3). Exit 1 if
a process failed at the end or frames a node sent are missing from the log; 2 is bad input.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from ecu import generated_c
from ecu.calibration import CORNERS
from dbc.bus import PYTHON_CAN_CONFIGURATION, BusError, network_spec, parse_bus_spec
from dbc.codec import CanCodec
from dbc.embedded_bus import EmbeddedBusDown, EmbeddedBusProcess, embedded_url
from dbc.injection import LOGGER_NODE, SENDER_KINDS, parse_injections
from dbc.node_runtime import NODES, write_json_atomic
from hil.log_analysis import analyze_file, format_report, write_plots
from hil.progress import Progress
from hil.bus_logger import mcap_complete, mcap_from_log
from hil.injection_report import injection_report
from hil.injector import Injector, ProcessActions
from hil.reference import PassiveReference, meaningful_floors, normalised, verdict

STOP_TIMEOUT_S = 10.0
# the logger's: after its last frame it waits for its MCAP follower, which runs at the lowest CPU
# priority (about 40 us a frame: 2 s of CPU for a 20 s run) and, on a machine busy with other
# work, took more than 10 s (the logger was then killed, exit -9, and the run reported it failed)
LOGGER_STOP_TIMEOUT_S = 120.0
EXIT_USAGE = 2  # bad input (a node's too)
PLANT_DEATH_GRACE_S = 1.0  # the ECUs go on this long after the plant died (their fallback within 0.5 s)
EXIT_NODE_FAILED = 3  # a node (or the hub) died during the run
LOGGER_PROCESS = "logger"  # the logger's process name (nodes/logger.log); LOGGER as an --inject NODE
SIMULATED = re.compile(r"([0-9.]+) / [0-9.e+]+ s simulated")  # the plant's --progress lines


class BenchError(Exception):
    """The bench could not run; one line for the user."""


def plant_flags(args) -> list[str]:
    """The scenario flags of ``hil run`` as ``plant-sim run`` takes them."""
    flags = ["--road", args.road, "--speed", repr(args.speed), "--fault-corner", args.fault_corner,
             "--fault-time", repr(args.fault_time), "--seed", str(args.seed)]
    if args.duration is not None:
        flags += ["--duration", repr(args.duration)]
    if args.alpha is not None:
        flags += ["--alpha", repr(args.alpha)]
    for item in args.plant_param:
        flags += ["--plant-param", item]
    for item in args.sensor_noise:
        flags += ["--sensor-noise", item]
    return flags


def _python(module: str, *flags: str) -> list[str]:
    return [sys.executable, "-m", module, *flags]


class Bench:
    """The processes of one run; ``stop()`` always leaves nothing running.

    A node's process may run more than once (``restart``): each instance writes its own log and
    summary (``nodes/ECU_RL.log``, ``nodes/ECU_RL.1.log``, ...)."""

    def __init__(self, out: Path):
        self.out = out
        self.nodes_dir = out / "nodes"
        self.nodes_dir.mkdir(exist_ok=True)
        # a previous run into the same directory: its files would pass for this run's (a stale
        # run.mcap was kept when this run's logger died; a restarted node's ECU_RL.1.json counted)
        for stale in [out / "run.mcap", out / "run.mcap.tmp", *self.nodes_dir.glob("*.json"),
                      *self.nodes_dir.glob("*.log")]:
            stale.unlink(missing_ok=True)
        self.processes: dict[str, subprocess.Popen] = {}  # the latest instance of each
        self.instances: dict[str, list[tuple[subprocess.Popen, Path | None]]] = {}
        self.commands: dict[str, tuple[list[str], bool]] = {}
        self.server = None
        self._lock = threading.Lock()

    def start(self, name: str, command: list[str], summary: bool = True) -> subprocess.Popen:
        """Start ``command`` as node ``name``; with ``summary`` it gets ``--summary`` of its instance."""
        with self._lock:
            index = len(self.instances.get(name, []))
            stem = name if index == 0 else f"{name}.{index}"
            summary_path = self.nodes_dir / f"{stem}.json" if summary else None
            log = open(self.nodes_dir / f"{stem}.log", "w")
            full = [*command, *(["--summary", str(summary_path)] if summary_path else [])]
            process = subprocess.Popen(full, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            log.close()
            self.processes[name] = process
            self.instances.setdefault(name, []).append((process, summary_path))
            self.commands[name] = (command, summary)
            return process

    # the injector's hands (hil.injector.ProcessActions), by DBC node name or LOGGER
    def kill(self, node: str) -> None:
        self._signal(node, signal.SIGKILL)

    def pause(self, node: str) -> None:
        self._signal(node, signal.SIGSTOP)

    def resume(self, node: str) -> None:
        self._signal(node, signal.SIGCONT)

    def restart(self, node: str) -> None:
        name = _process_name(node)
        process = self.processes.get(name)
        if process is not None and process.poll() is None:
            process.kill()
            process.wait()
        command, summary = self.commands[name]
        self.start(name, command, summary)

    def _signal(self, node: str, sig: int) -> None:
        process = self.processes.get(_process_name(node))
        if process is not None and process.poll() is None:
            process.send_signal(sig)

    def summaries(self, name: str) -> list[dict | None]:
        return [_read_json(path) if path is not None else None for _, path in self.instances.get(name, [])]

    def terminate(self, names, timeout_s: float = STOP_TIMEOUT_S) -> None:
        for name in names:
            process = self.processes.get(name)
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGCONT)  # (a stopped node would not see SIGTERM)
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for name in names:
            process = self.processes.get(name)
            if process is None:
                continue
            try:
                process.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()

    def stop(self) -> None:
        self.terminate([n for n in self.processes if n != LOGGER_PROCESS])
        self.terminate([LOGGER_PROCESS], LOGGER_STOP_TIMEOUT_S)
        if self.server is not None:
            self.server.stop()
            self.server = None


def _process_name(node: str) -> str:
    return LOGGER_PROCESS if node == LOGGER_NODE else node


def _node_name(process_name: str) -> str:
    return LOGGER_NODE if process_name == LOGGER_PROCESS else process_name


def merged_summary(summaries: list[dict | None]) -> dict | None:
    """One node's counters over its instances; ``frames_sent`` None if an instance left none (killed)."""
    if not summaries or all(s is None for s in summaries):
        return None
    latest = next(s for s in reversed(summaries) if s is not None)
    merged = dict(latest)
    complete = all(s is not None for s in summaries)
    if "frames_sent" in latest:
        merged["frames_sent"] = sum(s["frames_sent"] for s in summaries) if complete else None
    if complete and len(summaries) > 1:
        merged["e2e_errors"] = sum(s.get("e2e_errors") or 0 for s in summaries)
        merged["e2e"] = {k: sum((s.get("e2e") or {}).get(k, 0) for s in summaries) for k in latest.get("e2e", {})}
    waits: dict[str, int] = {}
    for s in summaries:
        for what, n in ((s or {}).get("lockstep_inputs_missing") or {}).items():
            waits[what] = waits.get(what, 0) + n
    if waits:
        merged["lockstep_inputs_missing"] = waits
    merged["instances"] = len(summaries)
    return merged


def bus_for_run(spec_text: str | None, bench: Bench) -> str:
    """The bus spec the nodes get. No ``--bus``: python-can's own configuration if it names an
    interface, else ``auto``; ``auto``: vcan0 if it is up, else a private embedded bus the run
    starts (never a hub some other run or checkout started); ``embedded`` joins the one named
    by ``$FTC_EMBEDDED_BUS`` or recorded by ``hil bus start``."""
    if spec_text is None and python_can_configured():
        return PYTHON_CAN_CONFIGURATION
    spec = parse_bus_spec(spec_text or "auto")
    if spec.interface != "embedded":
        return str(spec)
    if spec.channel is None and (spec_text or "auto").strip() == "auto":
        bench.server = EmbeddedBusProcess(0)
        return f"embedded:{bench.server.url}"
    try:
        return f"embedded:{embedded_url(spec.channel)}"
    except EmbeddedBusDown as exc:
        raise BusError(str(exc)) from None


def bench_bus_for_run(bus: str) -> str:
    """The bench network's bus beside the ECUs' ``bus`` (``dbc.bus.network_spec``), as a spec."""
    networks = CanCodec().networks()
    spec = network_spec(bus, 1, networks[1])
    return f"embedded:{spec.channel}" if spec.interface == "embedded" else str(spec)


def python_can_configured() -> bool:
    """Whether python-can's configuration (~/.canrc, can.ini, CAN_INTERFACE) names an interface."""
    try:
        return bool(can.util.load_config().get("interface"))
    except can.CanError:
        return False


def _wait_file(path: Path, process: subprocess.Popen, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if process.poll() is not None:
            raise BenchError(f"{what} exited with code {process.returncode} before it was ready")
        if time.monotonic() > deadline:
            raise BenchError(f"{what} not ready after {timeout_s:g} s")
        time.sleep(0.05)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_bench(args, out: Path, settings: dict, reference: PassiveReference | None = None) -> tuple[int, dict]:
    """Run the bench; returns (exit code, metrics). ``reference``: the passive run of the same
    scenario (``hil.reference``), to normalise the figures by and to overlay on roll.png;
    ``settings["duration_s"]``, the simulated length, sizes the progress bar; ``args.inject``:
    the ``--inject`` SPECs (``dbc.injection``; the sender-side ones go to the node sending the
    message, the others to the injector node, ``hil.injector``)."""
    duration_s = settings.get("duration_s") or 1.0
    codec = CanCodec()
    injections = parse_injections(getattr(args, "inject", None) or [], codec, NODES)
    own_faults = {node: [f"--inject={i.text}" for i in injections
                         if i.kind in SENDER_KINDS and node in codec.info(i.target).senders] for node in NODES}

    bench = Bench(out)
    injector = None
    failures: list[dict] = []  # how and when nodes died during the run
    reported: set[int] = set()  # pids of the processes whose end is recorded
    try:
        bus = bus_for_run(args.bus, bench)
        bench_bus = args.bench_bus or bench_bus_for_run(bus)
        settings = {**settings, "bus": bus, "bench_bus": bench_bus}
        ready = out / "nodes" / "logger.ready"
        ready.unlink(missing_ok=True)
        logger = bench.start(LOGGER_PROCESS, _python("hil.cli", "log", "--bus", bus, "--bench-bus", bench_bus,
                                               "--out", str(out),
                                               "--time", "sim" if args.mode == "lockstep" else "wall",
                                               "--settings", json.dumps(settings), "--ready-file", str(ready)))
        print(f"hil run: starting the logger, ECU_FL..ECU_RR, SUPERVISOR and PLANT on {bus} (bench network "
              f"{bench_bus})", file=sys.stderr, flush=True)
        _wait_file(ready, logger, 30.0, "the logger")
        scale = ["--timeout-scale", repr(args.timeout_scale)]  # (a slow host: every node's windows)
        common = ["--bus", bus, "--controller", args.controller, *scale]
        for corner in CORNERS:
            bench.start(f"ECU_{corner}", _python("ecu.corner_process", "--corner", corner, *common,
                                                 *(["--float"] if args.float_law else []),
                                                 *(["--impl", "c"] if args.ecu_impl == "c" else []),
                                                 *own_faults[f"ECU_{corner}"]))
        supervisor_c = (["--impl", "c"] if args.ecu_impl == "c" and args.allocation in generated_c.C_SUPERVISOR_ALLOCATIONS
                        else [])
        bench.start("SUPERVISOR", _python("ecu.supervisor_process", *common, "--allocation", args.allocation,
                                          *supervisor_c,
                                          *own_faults["SUPERVISOR"]))
        if any(i.kind not in SENDER_KINDS for i in injections):
            injector = Injector(bus, injections, ProcessActions(bench.kill, bench.restart, bench.pause, bench.resume),
                                codec)
            injector.start()
        plant = bench.start("PLANT", _python("plant_sim.cli", "run", *plant_flags(args), "--bus", bus,
                                             "--bench-bus", bench_bus,
                                             "--mode", args.mode, "--start-timeout", "300", "--progress", *scale,
                                             *own_faults["PLANT"]))
        started = time.monotonic()
        last_line = ""
        simulated_s = 0.0
        run_started = False  # the plant heard every node and began cycling
        with Progress(duration_s, f"hil run over {bus}") as progress:
            while plant.poll() is None:
                time.sleep(0.2)
                if bench.server is not None and bench.server.process.poll() is not None:
                    failures.append(node_failure("HUB", bench.server.process.returncode,
                                                 time.monotonic() - started, simulated_s))
                    progress.note(f"hil run: the embedded bus (hub) {failures[-1]['how']}; the run ends")
                    break  # (the nodes lose the bus with it: their exits are its consequence)
                # a node that dies does not end the run: the others go on under their fallbacks
                # (a dead corner's damper at 0 A, the corners nominal without the supervisor)
                for name, instances in list(bench.instances.items()):
                    for process, _ in list(instances):
                        if name == "PLANT" or process.pid in reported or process.poll() is None:
                            continue
                        reported.add(process.pid)
                        if not run_started or process.returncode == EXIT_USAGE:  # it could not start
                            raise BenchError(f"{name} exited with code {process.returncode} before the run "
                                             f"started{_last_words(out / 'nodes' / f'{name}.log')}")
                        failures.append(node_failure(_node_name(name), process.returncode,
                                                     time.monotonic() - started, simulated_s))
                        progress.note(f"hil run: {_node_name(name)} {failures[-1]['how']} during the run; "
                                      f"the run goes on (see {out}/nodes/)")
                line = _last_progress(out / "nodes" / "PLANT.log")
                if line and line != last_line:
                    simulated = SIMULATED.search(line)
                    if simulated:
                        run_started = True
                        simulated_s = float(simulated.group(1))
                        progress.update_to(simulated_s)
                    else:  # waiting for a node, a stall: the plant's own words
                        progress.note(line)
                    last_line = line
                if time.monotonic() - started > args.timeout:
                    raise BenchError(f"the run did not finish within {args.timeout:g} s")
            if plant.returncode == 0:
                progress.update_to(duration_s)
            elif plant.returncode is not None and not any(f["node"] == "HUB" for f in failures):
                failures.append(node_failure("PLANT", plant.returncode, time.monotonic() - started, simulated_s))
                time.sleep(PLANT_DEATH_GRACE_S)  # the log then shows the ECUs' fallback
    finally:
        if injector is not None:
            injector.stop()
        bench.stop()
    codes = {name: [process.returncode for process, _ in instances] for name, instances in bench.instances.items()}
    summaries = {name: merged_summary(bench.summaries(name)) for name in bench.instances}
    # the logger died: its run.mcap ends at its last chunk, candump.log (written through every
    # cycle) goes further; the MCAP is rebuilt from the log, nothing lost
    if not mcap_complete(out / "run.mcap") and (out / "candump.log").exists():
        _trim_partial_line(out / "candump.log")
        (out / "run.mcap.tmp").unlink(missing_ok=True)
        mcap_from_log(out / "candump.log", out / "run.mcap", codec, settings)
    decoded, metrics = analyze_file(out / "candump.log", codec)
    plant_summary = summaries.get("PLANT") or {}
    logger_summary = summaries.get(LOGGER_PROCESS) or {}
    senders = [n for n in bench.instances if n != LOGGER_PROCESS]
    accounting = frame_accounting(summaries, senders, decoded, logger_summary,
                                  injector.frames_sent if injector is not None else 0)
    period_s = codec.info("PLANT_SYNC").cycle_time_s
    for failure in failures:  # when the node was last heard (its last frame in the log)
        heard = [decoded.cycles(info.name) for info in codec.messages() if failure["node"] in info.senders]
        last = max((int(c.max()) for c in heard if c.size), default=None)
        failure["last_frame_s"] = None if last is None else round(last * period_s, 6)
    metrics.update({
        **accounting,
        "deadline_misses": plant_summary.get("deadline_misses"),
        "stalls": plant_summary.get("stalls"),
        "jitter_p50_ms": plant_summary.get("jitter_p50_ms"), "jitter_p99_ms": plant_summary.get("jitter_p99_ms"),
        "rtf": plant_summary.get("rtf"), "wall_s": plant_summary.get("wall_s"),
        "mode": args.mode, "bus": settings.get("bus"), "exit_codes": codes,
        "node_failures": failures,
        "node_e2e_errors": {n: (summaries[n] or {}).get("e2e_errors") for n in senders},
        "node_e2e": {n: (summaries[n] or {}).get("e2e") for n in senders},
        "lockstep_inputs_missing": {n: summaries[n]["lockstep_inputs_missing"] for n in senders
                                   if (summaries[n] or {}).get("lockstep_inputs_missing")},
    })
    if injections:
        metrics["injections"] = injection_report(injections, decoded, codec, failures,
                                                 injector.events if injector is not None else [], settings)
    metrics.update({k: settings[k] for k in ("controller", "allocation", "road") if k in settings})
    if reference is not None:
        metrics.update(normalised(metrics, reference.metrics, meaningful_floors(codec)))
        metrics["verdict"] = verdict(metrics)
    plots = write_plots(decoded, out, codec, metrics,
                        (reference.t_s, reference.roll_rad) if reference is not None else None)
    write_json_atomic(str(out / "metrics.json"), metrics)
    (out / "report.md").write_text(format_report(metrics, settings, plots))
    if metrics["lockstep_inputs_missing"]:
        missing = "; ".join(f"{node} {', '.join(f'{what} x{n}' for what, n in counts.items())}"
                            for node, counts in metrics["lockstep_inputs_missing"].items())
        print(f"hil run: cycles stepped without a present partner's input (lost, or waited for in vain; these "
              f"cycles may differ from the in-process bench's): {missing}", file=sys.stderr)
    if failures:
        for failure in failures:
            last = "" if failure["last_frame_s"] is None else f", last heard at {failure['last_frame_s']:g} s simulated"
            print(f"hil run: {failure['node']} {failure['how']} during the run{last} (see {out}/nodes/)",
                  file=sys.stderr)
        return EXIT_NODE_FAILED, metrics
    code = 0
    exited = {n: c[-1] for n, c in codes.items() if c and c[-1] not in (0, None)}
    if exited:
        print(f"hil run: process(es) failed: {', '.join(f'{n} (exit {c})' for n, c in exited.items())}; "
              f"see {out}/nodes/", file=sys.stderr)
        code = 1
    if accounting["frames_lost"]:
        dropped = logger_summary.get("frames_dropped_by_kernel")
        buffers = logger_summary.get("receive_buffer_bytes") or [0]
        why = (f" (the kernel dropped {dropped} at the logger's full receive buffer of "
               f"{max(b or 0 for b in buffers)} bytes: the logger lacked CPU; raise net.core.rmem_max or "
               f"run it as root)") if dropped else ""
        print(f"hil run: {accounting['frames_sent']} frames sent, {accounting['frames_lost']} of them not "
              f"logged{why}", file=sys.stderr)
        code = 1
    dropped_at = {n: c for n, c in (accounting["frames_dropped_at_nodes"] or {}).items() if c}
    if dropped_at:
        print(f"hil run: the kernel dropped frames at full receive buffers of "
              f"{', '.join(f'{n} ({c})' for n, c in dropped_at.items())}: these nodes lacked CPU and saw "
              f"another bus than the others (their decisions, the isolation among them, may differ from a "
              f"run without losses); raise net.core.rmem_max or run them as root", file=sys.stderr)
    if not plant_summary.get("completed"):
        code = code or 1
    return code, metrics


def node_failure(node: str, returncode: int | None, wall_s: float, simulated_s: float) -> dict:
    """A node's death as metrics.json records it."""
    if returncode is not None and returncode < 0:
        try:
            how = f"was killed by {signal.Signals(-returncode).name}"
        except ValueError:
            how = f"was killed by signal {-returncode}"
    else:
        how = f"exited with code {returncode}"
    return {"node": node, "how": how, "returncode": returncode, "wall_s": round(wall_s, 3),
            "simulated_s_at_detection": simulated_s}


def frame_accounting(summaries: dict, senders: list[str], decoded, logger_summary: dict,
                     injected: int = 0) -> dict:
    """Frames sent against frames logged, node by node (``decoded.frames_by_sender``: the log's frames
    by their DBC sender). ``frames_lost``: frames a node sent that are not in the log (never
    negative); ``frames_foreign``: frames in the log nobody on the bench sent (IDs not in the DBC, or
    more frames of a node's messages than it sent: a rogue sender); nodes without a summary (dead)
    are not counted either way (``frames_unaccounted``)."""
    sent = {n: (summaries.get(n) or {}).get("frames_sent") for n in senders}
    lost = foreign = unaccounted = 0
    for node in set(decoded.frames_by_sender) | set(sent):
        logged = decoded.frames_by_sender.get(node, 0)
        if sent.get(node) is None:
            if node in sent:
                unaccounted += logged
            else:
                foreign += logged  # a sender the bench did not start
            continue
        lost += max(0, sent[node] - logged)
        foreign += max(0, logged - sent[node])
    return {"frames_sent": sum(v for v in sent.values() if v is not None),
            "frames_logged": logger_summary.get("frames_logged", decoded.frames),
            "frames_lost": lost,
            # the injector node's frames (hil.injector) are the bench's own, not foreign
            "frames_foreign": max(0, foreign + decoded.unknown_ids + decoded.skipped_other - injected),
            "frames_injected": injected,
            "frames_unaccounted": unaccounted,
            "frames_dropped_at_logger": logger_summary.get("frames_dropped_by_kernel"),
            "frames_dropped_at_nodes": _dropped_at_nodes(summaries, senders)}


def _dropped_at_nodes(summaries: dict, senders: list[str]) -> dict[str, int] | None:
    """Frames the kernel dropped at each node's full receive buffer (SocketCAN; None on a bus
    without that count): such a node's view of the bus differs from the others'."""
    counts = {n: (summaries.get(n) or {}).get("frames_dropped_by_kernel") for n in senders}
    known = {n: int(c) for n, c in counts.items() if c is not None}
    return known or None


def _trim_partial_line(path: Path) -> None:
    """Cut a log a killed writer left in the middle of a line back to its last whole line."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[:data.rfind(b"\n") + 1])


def _last_words(path: Path) -> str:
    """The last line a node wrote (its one-line error) after ": ", or nothing."""
    line = _last_progress(path)
    return f": {line}" if line else ""


def _last_progress(path: Path) -> str:
    try:
        with open(path, "rb") as handle:
            handle.seek(0, os.SEEK_END)
            size = handle.tell()
            handle.seek(max(0, size - 400))
            lines = handle.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return lines[-1] if lines else ""
