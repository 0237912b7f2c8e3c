"""Shared helpers for the plant tests."""

pytest_plugins = ["hil.pytest_plugin"]

import numpy as np
import pytest

from plant_sim import dynamics
from plant_sim.roads import Road


class FunctionRoad(Road):
    """A road given by a Python function of time (tests only)."""

    def __init__(self, heights, name="test-road"):
        self._heights = heights
        self.name = name
        self.speed_mps = 0.0

    def heights_m(self, t_s):
        return self._heights(np.asarray(t_s, dtype=float))


@pytest.fixture
def flat_road():
    return FunctionRoad(lambda t: np.zeros((t.size, 4)), "flat")


def column(table, name):
    return table[:, dynamics.output_names().index(name)]
