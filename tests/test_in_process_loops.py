"""The in-process bench's two loops (``hil.scenario``): the compiled loop (whole simulated seconds in
one numba call) gives the stepwise loop's result (the nodes' Python step functions, cycle by cycle, as
the ECU processes call them) bit for bit, and the same again with numba's JIT off (plain Python)."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dbc.codec import CanCodec
from ecu.calibration import load_calibration
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench, ScenarioResult
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation, SensorNoise
from plant_sim.vehicle_parameters import VehicleParameters

CALIBRATION, CODEC, SETTINGS = load_calibration(), CanCodec(), load_isolation_settings()
RESULT_FIELDS = [f.name for f in dataclasses.fields(ScenarioResult) if f.name != "wall_s"]


def _simulation(case: str) -> PlantSimulation:
    if case == "T1":
        return PlantSimulation(road_from_spec("T1", 30.0, 3.67, None, 0), 3.0, fault=LeakFault("FL", 0.5, 0.0))
    if case == "T2":
        return PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), 3.0, fault=LeakFault("RL", 0.2, 1.5))
    # ISO C at 60 km/h, a leak at FR, sensor noise, the MR current lag and a plant off the ECUs' calibration
    params = VehicleParameters().with_overrides({"damper_tau_s": 0.015, "ms_kg": 2235.0, "kt_npm": 210000.0})
    return PlantSimulation(road_from_spec("iso8608:C", 60.0, 3.67, 3.0, 4), 3.0, params=params,
                           fault=LeakFault("FR", 0.3, 1.0), noise=SensorNoise(0.05, 0.2, 1e-4, 1e-3), seed=3)


def _assert_equal(stepwise: ScenarioResult, compiled: ScenarioResult) -> None:
    for name in RESULT_FIELDS:
        a, b = getattr(stepwise, name), getattr(compiled, name)
        assert type(a) is type(b), name
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        else:
            assert a == b, name


@pytest.mark.parametrize("controller, allocation, case", [
    ("passive", "paper", "T1"), ("lpv", "paper", "T2"), ("ftc", "paper", "T1"), ("ftc", "paper", "mismatch"),
    ("ftc", "constrained", "T2"), ("ftc", "constrained", "mismatch"), ("ftc", "chassis", "T2"),
    ("ftc", "chassis", "mismatch")])
def test_the_compiled_loop_is_the_stepwise_loop_bit_for_bit(controller, allocation, case):
    stepwise = InProcessBench(CALIBRATION, CODEC, SETTINGS, controller, allocation=allocation, compiled=False)
    compiled = InProcessBench(CALIBRATION, CODEC, SETTINGS, controller, allocation=allocation)
    assert compiled.compiled and not stepwise.compiled
    reference, result = stepwise.run(_simulation(case)), compiled.run(_simulation(case))
    _assert_equal(reference, result)
    if controller == "ftc" and case != "mismatch":  # the runs exercised the isolation and its allocation
        assert reference.isolated_corner == _simulation(case).fault.corner
        assert np.any(reference.compensation_forces_n != 0)


def test_the_compiled_loop_reports_progress_once_per_simulated_second():
    seen = []
    InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc").run(_simulation("T1"), progress=seen.append)
    assert seen == pytest.approx([1.0, 2.0, 3.0])


def test_float_references_run_the_stepwise_loop():
    for options in ({"float_law": True}, {"float_fdi": True}):
        assert not InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc", **options).compiled


_PLAIN_PYTHON_RUN = """
import sys
import numpy as np
from dbc.codec import CanCodec
from ecu.calibration import load_calibration
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation
import numba
assert numba.config.DISABLE_JIT
results = [InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc", allocation=sys.argv[2],
                          compiled=compiled).run(PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), 1.8,
                                                                 fault=LeakFault("FL", 0.2, 1.5)))
           for compiled in (False, True)]
np.savez(sys.argv[1], **{f"{name}_{i}": getattr(result, name) for i, result in enumerate(results)
                         for name in ("table", "setpoints_raw", "compensation_forces_n", "scores")},
         isolated=str(results[1].isolated_corner))
"""


@pytest.mark.parametrize("allocation", ["constrained", "chassis"])
def test_the_compiled_loop_is_the_same_code_in_plain_python(tmp_path, allocation):
    """NUMBA_DISABLE_JIT=1: every kernel runs as the Python it is written in; there the two loops
    agree bit for bit, and with the compiled run every ECU output is the same (the plant's float64
    differs from the compiled plant's in the last bits: libm's and LLVM's tanh and exp)."""
    out = tmp_path / "plain.npz"
    done = subprocess.run([sys.executable, "-c", _PLAIN_PYTHON_RUN, str(out), allocation], capture_output=True,
                          text=True, env={**os.environ, "NUMBA_DISABLE_JIT": "1"},
                          cwd=Path(__file__).resolve().parents[1], timeout=900)
    assert done.returncode == 0, done.stderr
    plain = np.load(out)
    for name in ("table", "setpoints_raw", "compensation_forces_n", "scores"):
        assert np.array_equal(plain[f"{name}_0"], plain[f"{name}_1"]), name
    sim = PlantSimulation(road_from_spec("T2", 30.0, 3.67, None, 0), 1.8, fault=LeakFault("FL", 0.2, 1.5))
    jitted = InProcessBench(CALIBRATION, CODEC, SETTINGS, "ftc", allocation=allocation).run(sim)
    assert str(plain["isolated"]) == str(jitted.isolated_corner) == "FL"
    assert np.array_equal(plain["setpoints_raw_1"], jitted.setpoints_raw)
    assert np.array_equal(plain["compensation_forces_n_1"], jitted.compensation_forces_n)
    assert np.array_equal(plain["scores_1"], jitted.scores)
    assert np.allclose(plain["table_1"], jitted.table, rtol=0.0, atol=1e-9)


def test_the_kernel_cache_is_keyed_by_every_source_file(tmp_path):
    """dbc.compiled_cache: a kernel's cache must not outlive an edit of a kernel it calls in another
    file (numba checks only its own file), so the cache directory is keyed by all our sources."""
    from dbc import compiled_cache
    for package in compiled_cache.PACKAGES:
        (tmp_path / package).mkdir()
        (tmp_path / package / "kernels.py").write_text("x = 1\n")
    key = compiled_cache.source_key(tmp_path)
    assert compiled_cache.source_key(tmp_path) == key
    (tmp_path / "ecu" / "kernels.py").write_text("x = 2\n")
    assert compiled_cache.source_key(tmp_path) != key


_CACHED_KERNEL_RUN = """
import numba
from ecu import lpv_fixed_point
from dbc import compiled_cache
assert numba.config.CACHE_DIR == str(compiled_cache.cache_directory())
lpv_fixed_point.signed_tanh_q15(1 << 20)
print(numba.config.CACHE_DIR)
"""


def test_kernels_cache_in_the_source_keyed_directory_and_older_versions_are_removed(tmp_path):
    from dbc import compiled_cache
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    env.pop("NUMBA_DISABLE_JIT", None)
    stale = tmp_path / compiled_cache.cache_directory().parent.name / "0123456789abcdef"
    stale.mkdir(parents=True)
    done = subprocess.run([sys.executable, "-c", _CACHED_KERNEL_RUN], capture_output=True, text=True, env=env,
                          cwd=Path(__file__).resolve().parents[1], timeout=300)
    assert done.returncode == 0, done.stderr
    directory = Path(done.stdout.strip())
    assert directory.parent.parent == tmp_path and directory.name == compiled_cache.source_key()
    assert list(directory.rglob("*.nbi")), "no kernel was cached there"
    assert not stale.exists()
