"""What each ``--inject`` did, read from the run's log: metrics.json's ``injections`` list.

Per injection, in simulation time (the plant's cycles): its window; which nodes detected it
(their heartbeat's E2EErrors rose, or their TimeoutMask named the node acted on); the
reactions within ``REACTION_S`` after the window (every value-table signal that changed: corner
modes, node states, FTC state, isolated corner); for a node acted on, when it was last heard
and when it was heard again; and whether control stayed within bounds: no corner isolated but
the leaking one (none on a fault-free run), every setpoint inside the DBC's current range.
Only frames the receivers accept are read (``hil.log_analysis``)."""

from __future__ import annotations

import numpy as np

from dbc.codec import CanCodec
from dbc.injection import PROCESS_KINDS, Injection
from dbc.node_runtime import NODES, PARTNER_MESSAGE

REACTION_S = 1.0
WATCHED = (("SUP_CMD", "FtcState"), ("SUP_CMD", "IsolatedCorner"),
           *((f"ECU_{c}_OUT", "CornerMode") for c in ("FL", "FR", "RL", "RR")),
           *((f"HB_{n}", "NodeState") for n in NODES))


def _sim_times(decoded, name: str, period_s: float) -> np.ndarray:
    return decoded.cycles(name) * period_s


def _label(codec: CanCodec, name: str, signal: str, value: float) -> str:
    for sig in codec.signals(name):
        if sig.name == signal:
            return sig.choices.get(int(value), f"{int(value)}")
    return f"{value:g}"


def injection_report(injections: list[Injection], decoded, codec: CanCodec, failures: list[dict],
                     injector_events, settings: dict) -> list[dict]:
    period_s = codec.info("PLANT_SYNC").cycle_time_s
    leak = settings.get("fault_corner") or None
    leak = None if leak in (None, "none", "") else leak
    low, high = codec.signal_range("ECU_FL_OUT", "CurrentSetpoint")
    setpoints_ok = all(((decoded.values(f"ECU_{c}_OUT", "CurrentSetpoint") >= low)
                        & (decoded.values(f"ECU_{c}_OUT", "CurrentSetpoint") <= high)).all()
                       for c in ("FL", "FR", "RL", "RR"))
    iso_t = _sim_times(decoded, "SUP_CMD", period_s)
    iso = decoded.values("SUP_CMD", "IsolatedCorner")
    report = []
    for injection in injections:
        start = injection.start_s
        end = injection.end_s
        until = end + REACTION_S
        entry = {"spec": injection.text, "kind": injection.kind, "target": injection.target,
                 "start_s": start, "end_s": end,
                 "injector": [f"{e.what} at {e.sim_s:g} s" for e in injector_events if e.injection == injection.text]}
        detected = {}
        for node in NODES:
            name = f"HB_{node}"
            t, errors = _sim_times(decoded, name, period_s), decoded.values(name, "E2EErrors")
            before = errors[t < start]
            base = before[-1] if before.size else 0
            rose = (t >= start) & (t <= until) & (errors > base)
            if rose.any():
                detected[node] = f"E2E errors from {t[rose][0]:g} s"
            if injection.kind in PROCESS_KINDS and injection.target in NODES and node != injection.target:
                mask = decoded.values(name, "TimeoutMask").astype(int)
                bit = 1 << NODES.index(injection.target)
                saw = (t >= start) & (t <= until + REACTION_S) & ((mask & bit) != 0)
                if saw.any():
                    detected[node] = (detected.get(node, "") + ("; " if node in detected else "")
                                      + f"{injection.target} timed out at {t[saw][0]:g} s")
        entry["detected_by"] = detected
        reactions = []
        for name, signal in WATCHED:
            t, values = _sim_times(decoded, name, period_s), decoded.values(name, signal)
            if not t.size:
                continue
            before = values[t < start]
            previous = before[-1] if before.size else None
            for k in np.flatnonzero((t >= start) & (t <= until)):
                if previous is None or values[k] != previous:
                    if previous is not None:
                        reactions.append(f"{name}.{signal} {_label(codec, name, signal, previous)} -> "
                                         f"{_label(codec, name, signal, values[k])} at {t[k]:g} s")
                    previous = values[k]
        entry["reactions"] = reactions
        if injection.kind in PROCESS_KINDS and injection.target in PARTNER_MESSAGE:
            lead = PARTNER_MESSAGE[injection.target]
            t = _sim_times(decoded, lead, period_s)
            before = t[t <= start]
            entry["last_heard_s"] = float(before[-1]) if before.size else None
            gap = np.flatnonzero(np.diff(t) > 3 * period_s)
            if injection.kind == "restart":  # its first frame after the restart
                after = t[t > start]
                rejoined = [float(after[0])] if after.size else []
            else:  # the first frame after the silence it caused
                rejoined = [float(t[i + 1]) for i in gap if t[i] >= start - period_s]
            entry["heard_again_s"] = rejoined[0] if rejoined else None
        isolated = sorted({("FL", "FR", "RL", "RR")[int(v) - 1] for v, ti in zip(iso, iso_t)
                           if 1 <= v <= 4 and ti >= start})
        entry["isolated"] = isolated
        died = [f["node"] for f in failures if f["node"] != injection.target]
        entry["within_bounds"] = bool(setpoints_ok and all(c == leak for c in isolated))
        if died and injection.kind not in PROCESS_KINDS:
            entry["other_failures"] = died
        report.append(entry)
    return report
