"""Isolation decision of the supervisor: which damper leaks, and when (a pure step function).

Each cycle the supervisor gets the four GLR scores of ``ecu.parity_space.glr_scores`` (residual
energy in noise variances that a fault at each corner alone explains). A corner is isolated
when its score is above ``detect_threshold`` and exceeds the runner-up by ``separation_ratio``
for ``persistence`` consecutive cycles; the decision then latches (a leak does not heal) and its
time is the cycle at which it is made. Thresholds come from fault-free runs
(``python -m ecu.fdi_thresholds``), not from a scenario with a fault.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ecu.calibration import CORNERS


@dataclass(frozen=True)
class IsolationSettings:
    detect_threshold: float
    separation_ratio: float
    persistence: int


@dataclass(frozen=True)
class IsolationState:
    candidate: int | None = None
    run_length: int = 0
    run_start_s: float | None = None
    isolated: str | None = None
    isolated_at_s: float | None = None


def isolation_step(settings: IsolationSettings, state: IsolationState, scores: np.ndarray,
                   t_s: float) -> IsolationState:
    if state.isolated is not None:
        return state
    order = np.argsort(scores)
    best, second = int(order[-1]), float(scores[order[-2]])
    strong = scores[best] > settings.detect_threshold and scores[best] > settings.separation_ratio * max(second, 1e-12)
    if not strong:
        return IsolationState()
    if state.candidate == best:
        run, start = state.run_length + 1, state.run_start_s
    else:
        run, start = 1, t_s
    if run >= settings.persistence:
        return IsolationState(best, run, start, CORNERS[best], t_s)
    return IsolationState(best, run, start)
