"""The node loops themselves (corner, supervisor, plant), in threads of this process on python-can's
``virtual`` bus: no subprocess, no hub. The HIL suite runs the same loops as processes."""

import itertools
import threading

import numpy as np
import pytest

from dbc.codec import CanCodec
from dbc.node_runtime import STATE_DEGRADED
from ecu import corner_process, supervisor_process
from ecu.calibration import CORNERS, load_calibration
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench
from plant_sim.bench_process import PlantNode
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

_names = itertools.count()


class Nodes:
    """ECU nodes looping in threads on one virtual bus until ``stop()``."""

    def __init__(self, corners=CORNERS, supervisor=True, allocation="paper"):
        self.bus = f"virtual:node-loops-{next(_names)}"
        self.corners = {c: corner_process.CornerNode(corner_process.parse_args(["--corner", c, "--bus", self.bus]))
                        for c in corners}
        self.supervisor = (supervisor_process.SupervisorNode(supervisor_process.parse_args(
            ["--bus", self.bus, "--allocation", allocation])) if supervisor else None)
        self.threads = []
        for node in [*self.corners.values(), *([self.supervisor] if self.supervisor else [])]:
            self.start(node)

    def start(self, node):
        thread = threading.Thread(target=node.loop, daemon=True)
        thread.start()
        self.threads.append((node, thread))

    def stop(self, node=None):
        for each, thread in self.threads:
            if node is None or each is node:
                each.shell.stop_requested = True
                thread.join(10.0)
                assert not thread.is_alive()


def simulation(duration_s=2.0, fault=LeakFault("FL", 0.2, 1.0)):
    return PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), duration_s, fault=fault)


def run_plant(nodes, sim, **kwargs):
    plant = PlantNode(sim, nodes.bus, "lockstep", stall_timeout_s=kwargs.pop("stall_timeout_s", 1.0),
                      start_timeout_s=30.0, **kwargs)
    try:
        summary = plant.run()
    finally:
        plant.shell.close()
    return plant, summary


def test_lockstep_in_threads_is_the_in_process_bench_frame_for_frame():
    nodes = Nodes()
    try:
        plant, summary = run_plant(nodes, simulation())
    finally:
        nodes.stop()
    assert summary["completed"] and summary["stalls"] == 0
    reference = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc").run(simulation())
    n = simulation().n_periods
    assert np.array_equal(plant.setpoint_log, reference.setpoints_raw[:n])
    assert reference.isolated_corner == "FL"


def after_start(nodes, *actions):
    """A thread that, once the corners run, does each (delay s, action) in turn."""

    def work():
        while not any(n.has_run for n in nodes.corners.values()):
            threading.Event().wait(0.01)
        for delay_s, action in actions:
            threading.Event().wait(delay_s)
            action()

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    return thread


def test_when_the_supervisor_stops_the_corners_run_degraded_and_the_run_completes():
    nodes = Nodes()
    states = {}
    helper = after_start(nodes, (0.3, lambda: nodes.stop(nodes.supervisor)),
                         (0.5, lambda: states.update({c: n.shell.state for c, n in nodes.corners.items()})))
    try:
        plant, summary = run_plant(nodes, simulation(3.0, LeakFault()))
    finally:
        helper.join(10.0)
        nodes.stop()
    assert summary["completed"] and summary["stalls"] == 0  # the plant never waits for the supervisor
    assert set(states.values()) == {STATE_DEGRADED}
    assert plant.setpoint_log[-1].any()  # the corners' own law still runs


def test_a_corner_that_stops_is_a_stall_then_passive_and_a_restarted_one_is_heard_again():
    nodes = Nodes()
    restarted = []

    def restart():
        restarted.append(corner_process.CornerNode(corner_process.parse_args(["--corner", "RR", "--bus", nodes.bus])))
        nodes.start(restarted[-1])

    helper = after_start(nodes, (0.5, lambda: nodes.stop(nodes.corners["RR"])), (0.5, restart))
    try:
        plant, summary = run_plant(nodes, simulation(3.0, LeakFault()), stall_timeout_s=0.2)
    finally:
        helper.join(10.0)
        nodes.stop()
    assert restarted and summary["completed"] and summary["stalls"] == 1
    rr = plant.setpoint_log[:, CORNERS.index("RR")]
    others = plant.setpoint_log[:, [CORNERS.index(c) for c in ("FL", "FR", "RL")]]
    away = np.flatnonzero((rr == 0) & others.any(axis=1))
    assert away.size > 20  # 0 A (passive) while it was away, as the others kept running
    assert np.any(rr[away.max() + 1:] > 0)  # and its setpoints again after the restart


@pytest.mark.parametrize("argv, message", [(["--corner", "XX", "--bus", "virtual:x"], "unknown corner"),
                                           (["--corner", "FL", "--controller", "pid", "--bus", "virtual:x"],
                                            "unknown controller")])
def test_a_bad_corner_flag_is_one_line(argv, message):
    with pytest.raises(corner_process.NodeError, match=message):
        corner_process.CornerNode(corner_process.parse_args(argv))
