"""Generated C of the corner ECU (issue 16): its integer LPV law and its whole cycle, warning-free, and
bit-exact with the Python run time on every cycle of recorded runs (software in the loop: the inputs
each corner's law and each corner ECU got in in-process FTC runs, replayed into the C step through
ctypes)."""

import ctypes
import dataclasses
import shutil
import subprocess

import numpy as np
import pytest

from dbc.codec import CanCodec
from ecu import chassis_codegen, chassis_control, chassis_float32, codegen, generated_c, corner_ecu, lpv_fixed_point, supervisor_ecu
from ecu import current_fixed_point as cfp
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


CORNER_SOURCES = (codegen.SOURCE_NAME, codegen.CORNER_SOURCE_NAME)
SOURCES = (*CORNER_SOURCES, codegen.SUPERVISOR_SOURCE_NAME, chassis_codegen.CHASSIS_SOURCE_NAME)
FLOAT32_FILES = (chassis_codegen.CHASSIS_HEADER_NAME, chassis_codegen.CHASSIS_SOURCE_NAME,
                 codegen.SUPERVISOR_HEADER_NAME, codegen.SUPERVISOR_SOURCE_NAME)
# float32 at float precision on a 32-bit x86 (FLT_EVAL_METHOD 0; the chassis law's C checks it)
FLOAT32_FLAGS = ["-msse2", "-mfpmath=sse"]


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("codegen")
    assert codegen.main(["--out", str(out)]) == 0
    library = out / "libcorner_ecu.so"
    subprocess.run([GCC, *WARNINGS, "-shared", "-fPIC", *(str(out / name) for name in SOURCES), "-o", str(library)],
                   check=True, capture_output=True, text=True)
    return out, ctypes.CDLL(str(library))


@pytest.mark.parametrize("source", SOURCES)
def test_the_generated_c_compiles_warning_free_also_for_a_32_bit_target(generated, source):
    """Integers only in the corner ECU; float32 only in the chassis law and the supervisor that
    feeds it (no double anywhere, no libm, no malloc)."""
    out, _ = generated
    files = [path for path in out.iterdir() if path.suffix in (".c", ".h")]
    text = "".join(path.read_text() for path in files)
    integer_text = "".join(path.read_text() for path in files if path.name not in FLOAT32_FILES)
    assert "double" not in text and "malloc" not in text and "math.h" not in text
    assert "float" not in integer_text
    flags = FLOAT32_FLAGS if source in FLOAT32_FILES else []
    done = subprocess.run([GCC, *WARNINGS, "-m32", *flags, "-ffreestanding", "-c", str(out / source),
                           "-o", str(out / "object32.o")], capture_output=True, text=True)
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
    """Every cycle of the corners' integer law in an in-process FTC run (the stepwise loop, inside
    ``corner_ecu.corner_kernel``): (fx, state before, inputs, result), the result as the corner step
    returned it and, checked here, as ``lpv_fixed_point.step`` computes it from those inputs."""
    bench = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc", compiled=False)
    calls = []
    real_step = corner_ecu.corner_step

    def recording_step(config, state, sensors, setpoints, command, fdi_out=None):
        new_state, out = real_step(config, state, sensors, setpoints, command, fdi_out)
        i = config.index
        inputs = (int(sensors[8 + i]), int(sensors[12 + i]),
                  int(cfp.comp_in_mean_current_q15(config._current_params, state.compensation_q8)))
        current = round(out.nominal_current_a / config.wire.current_lsb_a)
        law_state, law_current = lpv_fixed_point.step(config.fixed_law, state.law, *inputs)
        assert (law_current, law_state.x.tolist(), law_state.w_q20) == (current, new_state.law.x.tolist(),
                                                                        new_state.law.w_q20)
        calls.append((config.fixed_law, state.law, inputs, (new_state.law, current)))
        return new_state, out

    monkeypatch.setattr(corner_ecu, "corner_step", recording_step)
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


class _CornerC:
    """corner_ecu.h's structs (ecu.generated_c.c_structs) and its step, for one build."""

    def __init__(self, lib, n_states: int):
        State, _, Inputs, Outputs = generated_c.c_structs(n_states)
        self.State, self.Inputs, self.Outputs = State, Inputs, Outputs
        self.step = lib.corner_ecu_step
        self.step.restype = None
        self.configs = {c: ctypes.byref(ctypes.c_char.in_dll(lib, f"CORNER_ECU_{c}")) for c in CORNERS}

    def inputs(self, sensors, setpoints, command):
        valid = command is not None
        command = command or corner_ecu.SupervisorCommand(0, 0, (0, 0, 0, 0))
        return self.Inputs((ctypes.c_int32 * 16)(*map(int, sensors)), (ctypes.c_int32 * 4)(*map(int, setpoints)),
                           int(valid), command.ftc_state, command.isolated_corner,
                           (ctypes.c_int32 * 4)(*command.compensation_force_raw))

    def run(self, corner, state, inputs):
        out = self.Outputs()
        self.step(self.configs[corner], ctypes.byref(state), ctypes.byref(inputs), ctypes.byref(out))
        return out.mode, out.setpoint, out.fault_estimate, out.residual_norm


def _recorded_corner_cycles(monkeypatch, road, fault, allocation, duration_s, calibration=None):
    """Every corner step of an in-process FTC run: (corner, sensors, previous setpoints, command, outputs)."""
    calibration = calibration or load_calibration()
    bench = InProcessBench(calibration, CanCodec(), load_isolation_settings(), "ftc", allocation=allocation,
                           compiled=False)
    cycles = []
    real_step = corner_ecu.corner_step

    def recording_step(config, state, sensors, setpoints, command, fdi_out=None):
        result = real_step(config, state, sensors, setpoints, command, fdi_out)
        out = result[1]
        cycles.append((config.corner, np.array(sensors), np.array(setpoints), command,
                       (out.mode, out.setpoint_raw, out.fault_estimate_raw, out.residual_norm_raw)))
        return result

    monkeypatch.setattr(corner_ecu, "corner_step", recording_step)
    bench.run(PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 3), duration_s, fault=fault))
    monkeypatch.undo()
    return cycles


@pytest.mark.parametrize("road, fault, allocation", [
    ("T1", LeakFault("FL", 0.5, 0.0), "paper"),
    ("T2", LeakFault("FL", 0.2, 1.5), "constrained"),
    ("T2", LeakFault("FL", 0.2, 1.5), "chassis"),
    ("iso8608:C", LeakFault(None, 1.0, 0.0), "chassis"),
    ("iso8608:C", LeakFault("RR", 0.3, 1.0), "paper")], ids=["T1-paper", "T2-constrained", "T2-chassis",
                                                           "isoC-chassis", "isoC-RR-paper"])
def test_the_c_corner_ecu_is_the_python_corner_step_on_every_recorded_cycle(generated, monkeypatch, road, fault,
                                                                             allocation):
    """Software in the loop: the raw CAN inputs each corner got, replayed into the C step from its
    initial state; every ECU_xx_OUT field equal on every cycle."""
    _, lib = generated
    stored = codegen.stored_corners()
    c = _CornerC(lib, stored["FL"].A.shape[1])
    cycles = _recorded_corner_cycles(monkeypatch, road, fault, allocation, 3.0)
    assert len(cycles) == 4 * 600
    states = {corner: c.State() for corner in CORNERS}
    modes = set()
    for k, (corner, sensors, setpoints, command, outputs) in enumerate(cycles):
        got = c.run(corner, states[corner], c.inputs(sensors, setpoints, command))
        assert got == outputs, (k // 4, corner)
        modes.add(outputs[0])
    expected_mode = {"chassis": corner_ecu.MODE_CHASSIS}.get(allocation, corner_ecu.MODE_COMPENSATING)
    assert expected_mode in modes or fault.corner is None and allocation != "chassis"


def test_the_c_corner_ecu_with_a_current_lag_in_the_calibration(generated, monkeypatch):
    """The held currents' lag arithmetic: a calibration with current_time_constant_s (the C
    configuration is generated from it)."""
    out, _ = generated
    calibration = load_calibration()
    lagged = dataclasses.replace(calibration, damper=dict(calibration.damper, current_time_constant_s=0.015))
    settings = load_isolation_settings()
    configs = {corner: corner_ecu.make_corner_config(corner, lagged, CanCodec(), settings) for corner in CORNERS}
    lag_dir = out / "lagged"
    codegen.generate(lag_dir, codegen.stored_corners(), configs)
    library = lag_dir / "liblagged.so"
    subprocess.run([GCC, *WARNINGS, "-shared", "-fPIC", *(str(lag_dir / name) for name in CORNER_SOURCES), "-o",
                    str(library)], check=True, capture_output=True, text=True)
    c = _CornerC(ctypes.CDLL(str(library)), configs["FL"].fixed_law.A.shape[1])
    cycles = _recorded_corner_cycles(monkeypatch, "T2", LeakFault("FL", 0.2, 1.5), "chassis", 2.0, lagged)
    states = {corner: c.State() for corner in CORNERS}
    for k, (corner, sensors, setpoints, command, outputs) in enumerate(cycles):
        assert c.run(corner, states[corner], c.inputs(sensors, setpoints, command)) == outputs, (k // 4, corner)


def test_the_c_corner_ecu_on_random_inputs_over_the_whole_dbc_range(generated):
    """Inputs no run reaches: full-range sensors and forces, every FtcState, the isolated corner
    anywhere, missing commands; one state carried through (loss ratio sums included)."""
    _, lib = generated
    stored = codegen.stored_corners()
    c = _CornerC(lib, stored["FL"].A.shape[1])
    configs = codegen.stored_corner_configs()
    codec = CanCodec()
    sensor_ranges = [codec.signal_raw_range("PLANT_SENSORS_FL", name) for name in corner_ecu.SENSOR_SIGNALS]
    force_low, force_high = codec.signal_raw_range("SUP_CMD", "CompForceFL")
    rng = np.random.default_rng(11)
    near_halving = (1 << 40) - (1 << 27)
    for corner, start_sums in (("FL", (0, 0)), ("RR", (-(1 << 39) - 1, near_halving)),
                               ("FR", (-(1 << 39) - 2, near_halving)), ("RL", (-(1 << 38) - 3, near_halving))):
        config = configs[corner]
        state, c_state = corner_ecu.initial_state(config), c.State()
        # sums just below the halving (fault_isolation.LOSS_SUM_BITS), negative numerators
        state = dataclasses.replace(state, loss_num=start_sums[0], loss_den=start_sums[1])
        c_state.loss_num, c_state.loss_den = start_sums
        for _ in range(800):
            scale = rng.choice([0.02, 0.2, 1.0])
            sensors = np.array([int(rng.integers(lo, hi + 1) * scale) for lo, hi in sensor_ranges for _ in range(4)])
            setpoints = rng.integers(0, 2001, 4)
            command = None if rng.random() < 0.1 else corner_ecu.SupervisorCommand(
                int(rng.choice([corner_ecu.FTC_MONITORING, corner_ecu.FTC_COMPENSATING_EQ25,
                                corner_ecu.FTC_COMPENSATING_CONSTRAINED, corner_ecu.FTC_CHASSIS])),
                int(rng.choice([0, config.index + 1, 1 + (config.index + 1) % 4])),
                tuple(int(rng.integers(force_low, force_high + 1) * rng.choice([0.0, 0.05, 1.0])) for _ in range(4)))
            state, out = corner_ecu.corner_step(config, state, sensors, setpoints, command)
            got = c.run(corner, c_state, c.inputs(sensors, setpoints, command))
            assert got == (out.mode, out.setpoint_raw, out.fault_estimate_raw, out.residual_norm_raw)
            assert (c_state.loss_num, c_state.loss_den, c_state.comp_q8) == (state.loss_num, state.loss_den,
                                                                             state.compensation_q8)
        # the loss ratio ran (and its sums were halved)
        assert state.loss_den < start_sums[1] if start_sums[1] else state.loss_den > 0


class _SupervisorC:
    """supervisor_ecu.h's step (ctypes, the structs of ``ecu.generated_c``) for one build: with the
    generated ``const SUPERVISOR_ECU`` configuration, or with a Python configuration's values."""

    def __init__(self, lib, config=None):
        self.lib = lib
        self.State, _, self.Inputs, self.Outputs = generated_c.supervisor_structs(generated_c.chassis_state_size(lib))
        self._config = generated_c.supervisor_c_config(config) if config is not None else None
        self.config = (ctypes.byref(self._config) if config is not None
                       else ctypes.byref(ctypes.c_char.in_dll(lib, "SUPERVISOR_ECU")))

    def initial_state(self):
        state = self.State()
        self.lib.supervisor_ecu_init(ctypes.byref(state))
        return state

    def run(self, state, sensors, setpoints, speed=0):
        inputs = self.Inputs((ctypes.c_int32 * 16)(*map(int, sensors)), (ctypes.c_int32 * 4)(*map(int, setpoints)),
                             int(speed))
        out = self.Outputs()
        self.lib.supervisor_ecu_step(self.config, ctypes.byref(state), ctypes.byref(inputs), ctypes.byref(out))
        return out.ftc_state, out.isolated_corner, tuple(out.comp_force)


def _recorded_supervisor_cycles(monkeypatch, road, fault, duration_s, allocation="paper"):
    """Every supervisor step of an in-process FTC run: (sensors, previous setpoints, SUP_CMD, loss
    sums, VehicleSpeed)."""
    bench = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc", allocation=allocation,
                           compiled=False)
    cycles = []
    real_step = supervisor_ecu.supervisor_step

    def recording_step(config, state, sensors, setpoints, t_s, fdi_out=None, vehicle_speed_raw=0):
        new_state, out = real_step(config, state, sensors, setpoints, t_s, fdi_out, vehicle_speed_raw)
        command = out.command
        cycles.append((np.array(sensors), np.array(setpoints),
                       (command.ftc_state, command.isolated_corner, tuple(command.compensation_force_raw)),
                       (new_state.loss_num, new_state.loss_den), vehicle_speed_raw))
        return new_state, out

    monkeypatch.setattr(supervisor_ecu, "supervisor_step", recording_step)
    bench.run(PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 3), duration_s, fault=fault))
    monkeypatch.undo()
    return cycles


@pytest.mark.parametrize("road, fault, allocation", [
    ("T1", LeakFault("FL", 0.5, 0.0), "paper"), ("T2", LeakFault("FL", 0.2, 1.5), "paper"),
    ("iso8608:C", LeakFault("RR", 0.3, 1.0), "paper"), ("iso8608:C", LeakFault(None, 1.0, 0.0), "paper"),
    ("T1", LeakFault("FL", 0.5, 0.0), "constrained"), ("T2", LeakFault("FL", 0.2, 1.5), "constrained"),
    ("iso8608:C", LeakFault("RR", 0.3, 1.0), "constrained"),
    ("T1", LeakFault("FL", 0.5, 0.0), "chassis"), ("T2", LeakFault("FL", 0.2, 1.5), "chassis"),
    ("iso8608:C", LeakFault("RR", 0.3, 1.0), "chassis"), ("iso8608:C", LeakFault(None, 1.0, 0.0), "chassis")],
    ids=["T1", "T2", "isoC-RR", "isoC-fault-free", "T1-constrained", "T2-constrained", "isoC-RR-constrained",
         "T1-chassis", "T2-chassis", "isoC-RR-chassis", "isoC-fault-free-chassis"])
def test_the_c_supervisor_ecu_is_the_python_supervisor_step_on_every_recorded_cycle(generated, monkeypatch, road,
                                                                                     fault, allocation):
    """Software in the loop: SUP_CMD (FtcState, IsolatedCorner, CompForce x4) and the loss-ratio sums
    equal on every cycle, from the C's initial state; eq. (25) with the generated ROM configuration,
    the constrained allocation and the chassis law with the Python configuration's values in the C
    struct (the chassis law's float32 table: the ROM's, generated from the same calibration)."""
    _, lib = generated
    config = (None if allocation == "paper" else supervisor_ecu.make_supervisor_config(
        load_calibration(), CanCodec(), load_isolation_settings(), "ftc", allocation))
    c = _SupervisorC(lib, config)
    cycles = _recorded_supervisor_cycles(monkeypatch, road, fault, 3.0, allocation)
    assert len(cycles) == 600
    state = c.initial_state()
    for k, (sensors, setpoints, command, sums, speed) in enumerate(cycles):
        assert c.run(state, sensors, setpoints, speed) == command, k
        assert (state.loss_num, state.loss_den) == sums, k
    isolated = {command[1] for _, _, command, *_ in cycles}
    assert isolated == ({0, CORNERS.index(fault.corner) + 1} if fault.corner else {0})


@pytest.mark.parametrize("allocation", ["paper", "constrained", "chassis"])
def test_the_c_supervisor_ecu_on_random_and_noisy_inputs_with_a_low_threshold(generated, monkeypatch, allocation):
    """A threshold far below the stored one (so scores cross it often): full-range random sensors and
    setpoints (the eq. 7 gate and the separation veto them), and a recorded T2 leak run with random
    noise on every sensor, restarted at random cycles (isolations, the loss ratio, the allocation)."""
    out, _ = generated
    settings = dataclasses.replace(load_isolation_settings(), detect_threshold=50.0)
    config = supervisor_ecu.make_supervisor_config(load_calibration(), CanCodec(), settings, "ftc", allocation)
    low_dir = out / f"low-threshold-{allocation}"
    codegen.generate(low_dir, codegen.stored_corners(), None, config, codegen.stored_chassis_design())
    library = low_dir / "libsupervisor.so"
    subprocess.run([GCC, *WARNINGS, "-shared", "-fPIC", str(low_dir / codegen.SOURCE_NAME),
                    str(low_dir / codegen.SUPERVISOR_SOURCE_NAME), str(low_dir / chassis_codegen.CHASSIS_SOURCE_NAME),
                    "-o", str(library)], check=True, capture_output=True, text=True)
    c = _SupervisorC(ctypes.CDLL(str(library)))  # the configuration generated into ROM
    codec = CanCodec()
    sensor_ranges = [codec.signal_raw_range("PLANT_SENSORS_FL", name) for name in corner_ecu.SENSOR_SIGNALS]
    recorded = _recorded_supervisor_cycles(monkeypatch, "T2", LeakFault("FL", 0.2, 1.0), 2.0, allocation)
    rng = np.random.default_rng(3)
    vetoed = isolations = 0
    for run in range(24):
        state, c_state = supervisor_ecu.initial_state(config), c.initial_state()
        start = int(rng.integers(0, 300))
        for k in range(80):
            if run % 2:  # recorded, with noise
                sensors, setpoints, *_ = recorded[start + k]
                sensors = sensors + rng.integers(-3, 4, 16)
            else:
                scale = [0.002, 0.01, 0.05][run % 3]
                sensors = np.array([int(rng.integers(lo, hi + 1) * scale) for lo, hi in sensor_ranges for _ in range(4)])
                setpoints = rng.integers(0, 2001, 4)
            state, py = supervisor_ecu.supervisor_step(config, state, sensors, setpoints, k * 0.005)
            command = (py.command.ftc_state, py.command.isolated_corner, tuple(py.command.compensation_force_raw))
            assert c.run(c_state, sensors, setpoints) == command, (run, k)
            assert (c_state.loss_num, c_state.loss_den) == (state.loss_num, state.loss_den)
            vetoed += state.isolation.isolated is None and py.scores.max() > 50.0 and state.isolation.candidate is None
        isolations += state.isolation.isolated is not None
    assert vetoed > 0 and isolations > 0  # both branches of the decision taken


def test_without_float_precision_the_chassis_law_does_not_compile(generated):
    """x87 arithmetic (FLT_EVAL_METHOD 2, gcc's default with -m32) would round differently from
    float32: the generated C refuses to build there rather than compute other bits."""
    out, _ = generated
    done = subprocess.run([GCC, *WARNINGS, "-m32", "-mfpmath=387", "-ffreestanding", "-c",
                           str(out / chassis_codegen.CHASSIS_SOURCE_NAME), "-o", str(out / "x87.o")],
                          capture_output=True, text=True)
    if done.returncode != 0 and "unrecognized" in done.stderr:
        pytest.skip("this gcc has no -m32")
    assert done.returncode != 0 and "FLT_EVAL_METHOD" in done.stderr


R_LEVEL, R_ROUGH = chassis_float32.R_LEVEL_SHARE, chassis_float32.R_ROUGH_SHARE  # the shares in the outputs


def _recorded_chassis_cycles(monkeypatch, road: str, fault: LeakFault, duration_s: float) -> list:
    """Every cycle of the chassis law in an in-process FTC run (the stepwise loop): (state vector,
    inputs, next vector, outputs, SUP_CMD counts), as the Python run time computed them: the inputs
    as ``supervisor_ecu.supervisor_kernel`` makes them, ``chassis_control.cycle`` of them checked to
    be what the supervisor step did."""
    bench = InProcessBench(load_calibration(), CanCodec(), load_isolation_settings(), "ftc", allocation="chassis",
                           compiled=False)
    cycles, real_step = [], supervisor_ecu.supervisor_step

    def recording_step(config, state, sensors, setpoints, t_s, fdi_out=None, vehicle_speed_raw=0):
        new_state, sup_out = real_step(config, state, sensors, setpoints, t_s, fdi_out, vehicle_speed_raw)
        sensors = np.asarray(sensors, dtype=np.int64)
        inputs = supervisor_ecu.chassis_law_inputs(
            config.kernel_consts, config.kernel_tables[-1], config._current_params,
            supervisor_ecu.state_vector(state)[0], supervisor_ecu.state_vector(new_state)[0], sensors,
            supervisor_ecu.corner_tanh_q15(config._current_params, sensors), sup_out.estimates_n.astype(np.int64),
            np.int64(vehicle_speed_raw))
        law_state, out = chassis_control.cycle(config.chassis, state.chassis, inputs)
        assert np.array_equal(law_state.vector, new_state.chassis.vector)
        assert out.command_raw == sup_out.command.compensation_force_raw
        cycles.append((state.chassis.vector.copy(), inputs.copy(), law_state.vector.copy(),
                       np.concatenate([out.command_n, out.x_estimate, [out.level_road_share, out.rough_road_share]]
                                      ).astype(np.float32), out.command_raw))
        return new_state, sup_out

    monkeypatch.setattr(supervisor_ecu, "supervisor_step", recording_step)
    bench.run(PlantSimulation(road_from_spec(road, 30.0, 3.67, None, 3), duration_s, fault=fault))
    monkeypatch.undo()
    return cycles


@pytest.fixture(scope="module")
def chassis_library(generated):
    out, _ = generated
    library = out / "libchassis_law.so"
    subprocess.run([GCC, *WARNINGS, "-shared", "-fPIC", str(out / chassis_codegen.CHASSIS_SOURCE_NAME),
                    "-o", str(library)], check=True, capture_output=True, text=True)
    lib = ctypes.CDLL(str(library))
    lib.chassis_law_cycle.restype = None
    lib.chassis_law_cycle.argtypes = [ctypes.c_void_p] * 5
    lib.chassis_law_init.restype = None
    lib.chassis_law_init.argtypes = [ctypes.c_void_p]
    return lib


@pytest.mark.parametrize("road, fault, blended", [("T1", LeakFault("FL", 0.5, 0.0), R_LEVEL),
                                                  ("T2", LeakFault("FL", 0.2, 1.5), R_ROUGH),
                                                  ("T2", LeakFault(None, 1.0, 0.0), R_ROUGH),
                                                  ("iso8608:C", LeakFault("RR", 0.3, 1.0), None)],
                         ids=["T1", "T2", "T2-fault-free", "isoC-RR"])
def test_the_c_chassis_law_is_the_python_float32_law_on_every_recorded_cycle(chassis_library, monkeypatch, road,
                                                                             fault, blended):
    """Software in the loop: from the C's own initial state, chained through its own states, every
    bit of the state, the outputs (command, x estimate, the two shares) and the SUP_CMD counts
    equal on every cycle of in-process chassis runs (T1 with the level-road schedule, T2 with the
    rough-road one and the preview, a leak isolated or none)."""
    cycles = _recorded_chassis_cycles(monkeypatch, road, fault, 3.0)
    assert len(cycles) == 600
    size = cycles[0][0].size
    state = np.empty(size, dtype=np.float32)
    chassis_library.chassis_law_init(state.ctypes.data)
    assert np.array_equal(state.view(np.int32), cycles[0][0].view(np.int32))
    next_state, out, raw = np.empty(size, dtype=np.float32), np.empty(24, dtype=np.float32), np.zeros(4, np.int32)
    largest, blending = 0.0, 0
    for k, (_, inputs, expected_next, expected_out, expected_raw) in enumerate(cycles):
        inputs = np.ascontiguousarray(inputs, dtype=np.float32)
        chassis_library.chassis_law_cycle(state.ctypes.data, next_state.ctypes.data, inputs.ctypes.data,
                                          out.ctypes.data, raw.ctypes.data)
        assert np.array_equal(next_state.view(np.int32), expected_next.view(np.int32)), k
        assert np.array_equal(out.view(np.int32), expected_out.view(np.int32)), k
        assert tuple(int(r) for r in raw) == expected_raw, k
        state, next_state = next_state, state
        largest = max(largest, float(np.abs(out[:4]).max()))
        blending += blended is not None and 0.0 < out[blended] < 1.0
    assert largest > 500.0  # the law does command forces (N)
    assert blended is None or blending > 10  # cycles between two costs (the schedule's interpolation)


def test_a_c_chassis_law_of_another_calibration_is_refused_in_one_line(generated):
    """ecu-supervisor --impl c: the library's chassis table (ROM, the stored [chassis]) against the
    process's design; another roll weight is another table."""
    _, lib = generated
    calibration = load_calibration()
    other = dataclasses.replace(calibration, chassis=dict(calibration.chassis,
                                                          roll_weight=2.0 * calibration.chassis["roll_weight"]))
    config = supervisor_ecu.make_supervisor_config(other, CanCodec(), load_isolation_settings(), "ftc", "chassis")
    with pytest.raises(generated_c.GeneratedCError, match="another \\[chassis\\] calibration"):
        generated_c.CSupervisorStep(config, library=lib)
    stored = supervisor_ecu.make_supervisor_config(calibration, CanCodec(), load_isolation_settings(), "ftc", "chassis")
    generated_c.CSupervisorStep(stored, library=lib)  # the stored one runs (its self-check passes)
