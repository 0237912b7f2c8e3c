"""Generated C of the corner's integer LPV law (issue 16): warning-free, and bit-exact with the Python
run time on every cycle of recorded runs (software in the loop: the inputs each corner's law got in
in-process FTC runs, replayed into the C step through ctypes)."""

import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from dbc.codec import CanCodec
from ecu import codegen, lpv_fixed_point
from ecu.calibration import CORNERS, load_calibration
from ecu.q_format import ONE_Q15
from ecu.fdi_calibration import load_isolation_settings
from hil.scenario import InProcessBench
from plant_sim.leak_fault import LeakFault
from plant_sim.roads import road_from_spec
from plant_sim.simulation import PlantSimulation

GCC = shutil.which("gcc")
pytestmark = pytest.mark.skipif(GCC is None, reason="gcc not installed")
WARNINGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2"]


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("codegen")
    assert codegen.main(["--out", str(out)]) == 0
    library = out / "liblpv_corner.so"
    subprocess.run([GCC, *WARNINGS, "-shared", "-fPIC", str(out / codegen.SOURCE_NAME), "-o", str(library)],
                   check=True, capture_output=True, text=True)
    return out, ctypes.CDLL(str(library))


def test_the_generated_c_compiles_warning_free_also_for_a_32_bit_target(generated):
    out, _ = generated
    text = (out / codegen.SOURCE_NAME).read_text() + (out / codegen.HEADER_NAME).read_text()
    assert "double" not in text and "float" not in text and "malloc" not in text and "math.h" not in text
    done = subprocess.run([GCC, *WARNINGS, "-m32", "-ffreestanding", "-c", str(out / codegen.SOURCE_NAME),
                           "-o", str(out / "lpv32.o")], capture_output=True, text=True)
    if done.returncode != 0 and "unrecognized" in done.stderr:
        pytest.skip("this gcc has no -m32")
    assert done.returncode == 0, done.stderr


def _c_step(lib, n: int):
    """(the C step function with its ctypes signature, the state struct type) for ``n`` states."""
    class State(ctypes.Structure):
        _fields_ = [("x", ctypes.c_int32 * n), ("w_q20", ctypes.c_int32)]
    step = lib.lpv_corner_step
    step.restype = ctypes.c_int32
    step.argtypes = [ctypes.c_void_p, ctypes.POINTER(State), ctypes.c_int32, ctypes.c_int32, ctypes.c_int32]
    return step, State


def _recorded_law_calls(monkeypatch, road: str, fault: LeakFault, duration_s: float) -> list:
    """Every call of the corners' integer law in an in-process FTC run: (fx, state before, inputs, result)."""
    bench = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc")
    calls = []
    real_step = lpv_fixed_point.step

    def recording_step(fx, state, zdef_raw, zdefdot_raw, comp_q15=0):
        result = real_step(fx, state, zdef_raw, zdefdot_raw, comp_q15)
        calls.append((fx, state, (zdef_raw, zdefdot_raw, comp_q15), result))
        return result

    monkeypatch.setattr(lpv_fixed_point, "step", recording_step)
    bench.run(PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 3), duration_s, fault=fault))
    monkeypatch.undo()
    return bench, calls


@pytest.mark.parametrize("road, fault", [("T1", LeakFault("FL", 0.5, 0.0)), ("T2", LeakFault("FL", 0.2, 1.5)),
                                         ("iso8608:C", LeakFault(None, 1.0, 0.0))], ids=["T1", "T2", "isoC"])
def test_the_c_law_is_the_python_law_on_every_recorded_cycle(generated, monkeypatch, road, fault):
    _, lib = generated
    bench, calls = _recorded_law_calls(monkeypatch, road, fault, 3.0)
    stored = codegen.stored_corners()
    coeffs = {}
    for corner, config in zip(CORNERS, bench.corners):  # the C tables are the run time's laws
        fx = config.fixed_law
        assert np.array_equal(stored[corner].stacked, fx.stacked)
        assert np.array_equal(stored[corner].kernel_params(), fx.kernel_params())
        coeffs[id(fx)] = ctypes.byref(ctypes.c_char.in_dll(lib, f"LPV_CORNER_{corner}"))
    n = bench.corners[0].fixed_law.A.shape[1]
    c_step, state_type = _c_step(lib, n)
    assert len(calls) == 4 * 600
    compensating = 0
    for cycle, (fx, before, (zdef, zdefdot, comp), (after, current)) in enumerate(calls):
        c_state = state_type((ctypes.c_int32 * n)(*before.x.tolist()), before.w_q20)
        c_current = c_step(coeffs[id(fx)], ctypes.byref(c_state), zdef, zdefdot, comp)
        assert (c_current, list(c_state.x), c_state.w_q20) == (current, after.x.tolist(), after.w_q20), cycle
        compensating += comp != 0
    if fault.corner is not None:
        assert compensating > 0  # the compensation input was exercised


def test_saturation_and_table_ends_match_on_random_inputs_over_the_whole_dbc_range(generated):
    """Inputs the runs never reach: full-range deflections and rates, large compensation currents."""
    _, lib = generated
    stored = codegen.stored_corners()
    codec = CanCodec()
    low_z, high_z = codec.signal_raw_range("PLANT_SENSORS_FL", "SuspDeflection")
    low_r, high_r = codec.signal_raw_range("PLANT_SENSORS_FL", "SuspDeflectionRate")
    rng = np.random.default_rng(5)
    fx = stored["RR"]
    c_step, state_type = _c_step(lib, fx.A.shape[1])
    coeffs = ctypes.byref(ctypes.c_char.in_dll(lib, "LPV_CORNER_RR"))
    state = lpv_fixed_point.initial_state(fx)
    c_state = state_type()
    saturated = 0
    for _ in range(3000):
        zdef, rate = int(rng.integers(low_z, high_z + 1)), int(rng.integers(low_r, high_r + 1))
        comp = int(rng.integers(-ONE_Q15, 3 * ONE_Q15))
        state, current = lpv_fixed_point.step(fx, state, zdef, rate, comp)
        c_current = c_step(coeffs, ctypes.byref(c_state), zdef, rate, comp)
        assert (c_current, list(c_state.x), c_state.w_q20) == (current, state.x.tolist(), state.w_q20)
        saturated += abs(state.w_q20) == fx.w_limit_q20
    assert saturated > 0  # the anti-windup clamp was reached


def test_bad_out_is_one_line_and_exit_2(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    assert codegen.main(["--out", str(target)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ecu.codegen: error:") and "\n" not in err
