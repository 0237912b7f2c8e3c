"""True vehicle and MR-damper parameters of the simulated car (paper, Table I).

This is the plant's truth and the only place Table I is written down for the plant. The ECUs
carry their own calibration (which may differ); they never import this module.

Corner order everywhere: 1..4 = FL, FR, RL, RR (eq. 5).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from dbc.codec import wire_layout

CORNERS: tuple[str, ...] = wire_layout().corners  # FL, FR, RL, RR: the DBC's corners, the sensors' order


class ParameterError(ValueError):
    """A parameter override that cannot be applied (unknown name, bad value)."""


@dataclass(frozen=True)
class VehicleParameters:
    """Table I of the paper, SI units; names carry the unit.

    Front/rear pairs: corners FL, FR use the ``_front`` values, RL, RR the ``_rear`` ones.
    The MR damper (eq. 4) is the same model at every corner.
    """

    ms_kg: float = 2032.0  # total sprung mass
    ixx_kgm2: float = 844.0  # roll inertia (theta)
    iyy_kgm2: float = 4434.0  # pitch inertia (phi)
    lf_m: float = 1.56  # COG to front axle
    lr_m: float = 2.11  # COG to rear axle
    tf_m: float = 0.85  # COG to front-left tyre (half front track)
    tr_m: float = 0.85  # COG to rear-left tyre (half rear track)
    ks_front_npm: float = 43_500.0
    ks_rear_npm: float = 39_300.0
    kt_npm: float = 230_000.0  # tyre stiffness, all corners
    mus_front_kg: float = 81.5
    mus_rear_kg: float = 140.0
    b1_nspm: float = 2_830.0  # passive viscous coefficient, eq. (4a)
    b2_npm: float = -7_897.0  # passive stiffness coefficient, eq. (4a)
    fc_npa: float = 600.9  # MR dynamic yield force per ampere, eq. (4b)
    a1_spm: float = 37.8  # eq. (4b), s/m
    a2_pm: float = 22.1  # eq. (4b), 1/m
    imax_a: float = 6.0  # damper current saturation (0..imax)
    damper_tau_s: float = 0.0  # MR current time constant: first-order lag of each damper's current (0 = none)

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not math.isfinite(value):
                raise ParameterError(f"plant parameter {field.name} must be finite, got {value}")
        positive = ("ms_kg", "ixx_kgm2", "iyy_kgm2", "lf_m", "lr_m", "tf_m", "tr_m",
                    "ks_front_npm", "ks_rear_npm", "kt_npm", "mus_front_kg", "mus_rear_kg",
                    "imax_a")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ParameterError(f"plant parameter {name} must be > 0, got {getattr(self, name)}")
        for name in ("b1_nspm", "fc_npa", "a1_spm", "damper_tau_s"):
            if getattr(self, name) < 0.0:
                raise ParameterError(f"plant parameter {name} must be >= 0, got {getattr(self, name)}")

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    def ks_npm(self) -> np.ndarray:
        """Spring stiffness per corner FL, FR, RL, RR."""
        return np.array([self.ks_front_npm, self.ks_front_npm, self.ks_rear_npm, self.ks_rear_npm])

    def mus_kg(self) -> np.ndarray:
        """Unsprung mass per corner FL, FR, RL, RR."""
        return np.array([self.mus_front_kg, self.mus_front_kg, self.mus_rear_kg, self.mus_rear_kg])

    def corner_lever_arms_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(pitch arm, roll arm) per corner such that z_s,i = z_sc + pitch_arm_i·phi + roll_arm_i·theta (eq. 5)."""
        pitch_arm = np.array([self.lf_m, self.lf_m, -self.lr_m, -self.lr_m])
        roll_arm = np.array([-self.tf_m, self.tf_m, -self.tr_m, self.tr_m])
        return pitch_arm, roll_arm

    def with_overrides(self, overrides: dict[str, float]) -> "VehicleParameters":
        """A copy with some fields replaced; unknown names raise ParameterError."""
        known = {f.name for f in dataclasses.fields(self)}
        for name in overrides:
            if name not in known:
                raise ParameterError(
                    f"unknown plant parameter {name!r}; known: {', '.join(sorted(known))}")
        return dataclasses.replace(self, **overrides)


def parse_override(text: str) -> tuple[str, float]:
    """Parse one ``NAME=VALUE`` override as given on the command line."""
    name, sep, value_text = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ParameterError(f"plant parameter override {text!r} is not NAME=VALUE")
    try:
        value = float(value_text)
    except ValueError:
        raise ParameterError(f"plant parameter {name}: {value_text!r} is not a number") from None
    return name, value


def parameters_from_overrides(texts: list[str] | None) -> VehicleParameters:
    """Table I with the ``NAME=VALUE`` overrides applied in order."""
    overrides: dict[str, float] = {}
    for text in texts or []:
        name, value = parse_override(text)
        overrides[name] = value
    return VehicleParameters().with_overrides(overrides)
