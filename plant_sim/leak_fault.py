"""Leaking-damper fault of eq. (7): the faulty corner delivers alpha*F_sa from the onset time on."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_sim.vehicle_parameters import CORNERS


class FaultError(ValueError):
    """A fault definition that cannot be simulated."""


@dataclass(frozen=True)
class LeakFault:
    """One leaking damper (or none).

    ``alpha`` is the fraction of the damper force still delivered (eq. 7): 1 is healthy,
    0.5 means half of F_sa is lost. ``corner`` is FL, FR, RL, RR or None for a healthy car.
    """

    corner: str | None = None
    alpha: float = 1.0
    onset_s: float = 0.0

    def __post_init__(self) -> None:
        if self.corner is not None and self.corner not in CORNERS:
            raise FaultError(f"unknown corner {self.corner!r}; expected one of {', '.join(CORNERS)} or none")
        if not (math.isfinite(self.alpha) and 0.0 <= self.alpha <= 1.0):
            raise FaultError(f"alpha must be in [0, 1], got {self.alpha}")
        if not (math.isfinite(self.onset_s) and self.onset_s >= 0.0):
            raise FaultError(f"fault time must be >= 0 s, got {self.onset_s}")

    @classmethod
    def from_cli(cls, corner: str, alpha: float, onset_s: float) -> "LeakFault":
        """Corner name as typed (case-insensitive, 'none' for no fault)."""
        name = corner.strip().upper()
        fault = cls(None if name == "NONE" else name, alpha, onset_s)
        return fault

    def alpha_per_corner(self) -> np.ndarray:
        """alpha of each corner after the onset (1 where healthy)."""
        alpha = np.ones(4)
        if self.corner is not None:
            alpha[CORNERS.index(self.corner)] = self.alpha
        return alpha
