"""The ECUs' generated C steps in an ECU process: ``ecu-corner --impl c``, ``ecu-supervisor --impl c`` (issue 16).

``build_library`` generates ``lpv_corner.c``, ``corner_ecu.c``, ``supervisor_ecu.c`` and ``chassis_law.c``
(``ecu.codegen``, from the same calibration, controllers, FDI design and thresholds the process
runs) and builds them with gcc into a shared library in a temporary directory (removed once
loaded). ``CCornerStep(config, calibration_path)`` steps the C ``corner_ecu_step`` through ctypes:
same inputs as ``ecu.corner_ecu.corner_step`` (raw CAN counts), the four wire fields of ECU_xx_OUT
back as a ``CornerOutput``. The C configuration is filled from the process's own ``CornerConfig``
(controller, current and loss-ratio constants, threshold, signal ranges), only the law's
coefficient tables come from the library. ``CSupervisorStep`` likewise for ``supervisor_ecu_step``
(the integer FDI with the paper's allocation, eq. 25, the constrained allocation or the chassis
law, whose float32 table is the library's ROM: checked against the process's design), SUP_CMD
back as a ``SupervisorCommand``. At start each steps C and Python side by
side over a few hundred
synthetic cycles and refuses to run if any output differs (a stale or foreign build).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ecu import chassis_codegen, codegen, constrained_allocation, corner_ecu, supervisor_ecu
from ecu import current_fixed_point as cfp

CFLAGS = ("-std=c99", "-O2", "-shared", "-fPIC")
SELF_CHECK_CYCLES = 300
_NO_COMMAND = corner_ecu.SupervisorCommand(0, 0, (0, 0, 0, 0))  # (its fields unread: command_valid = 0)


class GeneratedCError(Exception):
    """A generated C step cannot be built or disagrees with the Python run time (one line)."""


def c_structs(n_states: int):
    """ctypes mirrors of corner_ecu.h's state, configuration, inputs and outputs structs."""
    class Law(ctypes.Structure):
        _fields_ = [("x", ctypes.c_int32 * n_states), ("w_q20", ctypes.c_int32)]

    class State(ctypes.Structure):
        _fields_ = [("law", Law), ("comp_q8", ctypes.c_int64), ("loss_num", ctypes.c_int64),
                    ("loss_den", ctypes.c_int64), ("held_q16", ctypes.c_int64 * 4)]

    class Config(ctypes.Structure):
        _fields_ = [("index", ctypes.c_int32), ("controller", ctypes.c_int32), ("law", ctypes.c_void_p),
                    ("currents", ctypes.c_int64 * len(cfp.PARAM_NAMES)), ("loss", ctypes.c_int64 * 4),
                    ("k_estimate_q20", ctypes.c_int64), ("detect_threshold_q", ctypes.c_int64),
                    ("residual_scale", ctypes.c_int64), ("estimate_min", ctypes.c_int64),
                    ("estimate_max", ctypes.c_int64), ("residual_max", ctypes.c_int64)]

    class Inputs(ctypes.Structure):
        _fields_ = [("sensors", ctypes.c_int32 * 16), ("previous_setpoints", ctypes.c_int32 * 4),
                    ("command_valid", ctypes.c_int32), ("ftc_state", ctypes.c_int32),
                    ("isolated_corner", ctypes.c_int32), ("comp_force", ctypes.c_int32 * 4)]

    class Outputs(ctypes.Structure):
        _fields_ = [("mode", ctypes.c_int32), ("setpoint", ctypes.c_int32), ("fault_estimate", ctypes.c_int32),
                    ("residual_norm", ctypes.c_int32)]

    return State, Config, Inputs, Outputs


def build_library(calibration_path: str | None, gcc: str | None = None) -> ctypes.CDLL:
    """Generate the ECUs' C from the stored files (``calibration_path``: the ECU calibration), build it, load it."""
    gcc = gcc or shutil.which("gcc")
    if gcc is None:
        raise GeneratedCError("--impl c needs gcc to build the generated C (apt-get install gcc)")
    with tempfile.TemporaryDirectory(prefix="ecu-c-") as tmp:
        out = Path(tmp)
        try:
            codegen.generate(out, codegen.stored_corners(calibration_path),
                             codegen.stored_corner_configs(calibration_path),
                             codegen.stored_supervisor_config(calibration_path),
                             codegen.stored_chassis_design(calibration_path))
        except codegen.CodegenError as exc:
            raise GeneratedCError(f"cannot generate the C: {exc}") from None
        library = out / "libecu.so"
        sources = (codegen.SOURCE_NAME, codegen.CORNER_SOURCE_NAME, codegen.SUPERVISOR_SOURCE_NAME,
                   chassis_codegen.CHASSIS_SOURCE_NAME)
        done = subprocess.run([gcc, *CFLAGS, *(str(out / name) for name in sources), "-o", str(library)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise GeneratedCError(f"gcc could not build the generated C: {last}")
        return ctypes.CDLL(str(library))  # (the file may go once loaded)


class CCornerStep:
    """``corner_step`` of one corner ECU, computed by the generated C."""

    def __init__(self, config: corner_ecu.CornerConfig, calibration_path: str | None = None,
                 library: ctypes.CDLL | None = None):
        if config.float_law:
            raise GeneratedCError("--impl c runs the integer law; --float is the Python float reference")
        self.config = config
        self.library = library if library is not None else build_library(calibration_path)
        # the law's state size (a passive corner has no law: the stored one's); a library built with
        # another law than the config's fails the self-check below
        law = config.fixed_law if config.fixed_law is not None else codegen.stored_corners(calibration_path)[config.corner]
        self.State, Config, self.Inputs, self.Outputs = c_structs(law.A.shape[1])
        stored = Config.in_dll(self.library, f"CORNER_ECU_{config.corner}")
        wire = config.wire
        self.c_config = Config(config.index, codegen.CONTROLLER_CODES[config.controller], stored.law,
                               (ctypes.c_int64 * len(cfp.PARAM_NAMES))(*config.currents.params().tolist()),
                               (ctypes.c_int64 * 4)(*config.loss.params().tolist()), config.k_estimate_q20,
                               config.detect_threshold_q, config.residual_scale, *wire.estimate_raw_range,
                               wire.residual_raw_range[1])
        self._step = self.library.corner_ecu_step
        self._step.restype = None
        self._step.argtypes = [ctypes.c_void_p] * 4
        self.state = self.State()
        self._self_check()
        self.state = self.State()

    def step(self, sensors_raw, previous_setpoints_raw, command: corner_ecu.SupervisorCommand | None
             ) -> corner_ecu.CornerOutput:
        valid = command is not None
        command = command or _NO_COMMAND
        inputs = self.Inputs((ctypes.c_int32 * 16)(*(int(v) for v in sensors_raw)),
                             (ctypes.c_int32 * 4)(*(int(v) for v in previous_setpoints_raw)), int(valid),
                             command.ftc_state, command.isolated_corner,
                             (ctypes.c_int32 * 4)(*command.compensation_force_raw))
        out = self.Outputs()
        self._step(ctypes.byref(self.c_config), ctypes.byref(self.state), ctypes.byref(inputs), ctypes.byref(out))
        return corner_ecu.CornerOutput(out.mode, out.setpoint, out.fault_estimate, out.residual_norm)

    def _self_check(self) -> None:
        """C and Python side by side over synthetic cycles (every FtcState, this corner isolated)."""
        config = self.config
        state = corner_ecu.initial_state(config)
        rng = np.random.default_rng(0)
        states = (corner_ecu.FTC_MONITORING, corner_ecu.FTC_COMPENSATING_EQ25, corner_ecu.FTC_COMPENSATING_CONSTRAINED,
                  corner_ecu.FTC_CHASSIS)
        for k in range(SELF_CHECK_CYCLES):
            sensors = rng.integers(-400, 401, 16)
            setpoints = rng.integers(0, 2001, 4)
            command = None if k % 10 == 0 else corner_ecu.SupervisorCommand(
                states[(k // 25) % 4], config.index + 1 if k > 100 else 0, tuple(int(f) for f in rng.integers(-300, 301, 4)))
            state, expected = corner_ecu.corner_step(config, state, sensors, setpoints, command)
            got = self.step(sensors, setpoints, command)
            if (got.mode, got.setpoint_raw, got.fault_estimate_raw, got.residual_norm_raw) != (
                    expected.mode, expected.setpoint_raw, expected.fault_estimate_raw, expected.residual_norm_raw):
                raise GeneratedCError(f"the generated C corner step of {config.corner} differs from the Python run time "
                                   f"at self-check cycle {k}")



def supervisor_structs(chassis_state_size: int = 0):
    """ctypes mirrors of supervisor_ecu.h's state, configuration, inputs and outputs structs (the
    state's chassis-law vector of ``chassis_state_size`` floats: a library's CHASSIS_STATE_LENGTH)."""
    class State(ctypes.Structure):
        _fields_ = [("held_q16", ctypes.c_int64 * 4), ("loss_num", ctypes.c_int64), ("loss_den", ctypes.c_int64),
                    ("candidate", ctypes.c_int32), ("run_length", ctypes.c_int32), ("isolated", ctypes.c_int32),
                    ("command", ctypes.c_int32 * 4), ("command_before", ctypes.c_int32 * 4),
                    ("tanh_before", ctypes.c_int64 * 4), ("remaining_q15", ctypes.c_int64),
                    ("body_sums", ctypes.c_int64 * 6), ("chassis", ctypes.c_float * chassis_state_size)]

    class Config(ctypes.Structure):
        _fields_ = [("controller", ctypes.c_int32), ("currents", ctypes.c_int64 * len(cfp.PARAM_NAMES)),
                    ("loss", ctypes.c_int64 * 4), ("threshold_q", ctypes.c_int64), ("separation_q16", ctypes.c_int64),
                    ("persistence", ctypes.c_int64), ("min_ratio_num", ctypes.c_int64),
                    ("min_ratio_den", ctypes.c_int64), ("max_ratio_num", ctypes.c_int64),
                    ("max_ratio_den", ctypes.c_int64), ("realloc_q20", (ctypes.c_int64 * 4) * 4),
                    ("force_min", ctypes.c_int64), ("force_max", ctypes.c_int64), ("allocation", ctypes.c_int32),
                    ("a_q16", (ctypes.c_int64 * 4) * 3), ("col_norm2_q32", ctypes.c_int64 * 4),
                    ("constrained", ctypes.c_int64 * len(constrained_allocation.PARAM_NAMES))]

    class Inputs(ctypes.Structure):
        _fields_ = [("sensors", ctypes.c_int32 * 16), ("previous_setpoints", ctypes.c_int32 * 4),
                    ("vehicle_speed", ctypes.c_int32)]

    class Outputs(ctypes.Structure):
        _fields_ = [("ftc_state", ctypes.c_int32), ("isolated_corner", ctypes.c_int32),
                    ("comp_force", ctypes.c_int32 * 4)]

    return State, Config, Inputs, Outputs


# the supervisor allocations its generated C computes
C_SUPERVISOR_ALLOCATIONS = tuple(codegen.SUPERVISOR_ALLOCATION_CODES)


def chassis_state_size(library: ctypes.CDLL) -> int:
    """The chassis law's state size a library was generated with."""
    return ctypes.c_int32.in_dll(library, "CHASSIS_STATE_LENGTH").value


def check_chassis_table(library: ctypes.CDLL, design) -> None:
    """The library's chassis-law table (ROM) is the design's, bit for bit, or one clear error."""
    table = design.kernel_table[0]
    rom = np.ctypeslib.as_array((ctypes.c_float * table.size).in_dll(library, "CHASSIS_TABLE"))
    if rom.view(np.int32).tobytes() != table.view(np.int32).tobytes():
        raise GeneratedCError("the generated C's chassis law was made from another [chassis] calibration than "
                              "the process's")


def supervisor_c_config(config: supervisor_ecu.SupervisorConfig):
    """A ``supervisor_ecu_config`` struct (ctypes) holding this Python configuration's values."""
    Config = supervisor_structs()[1]
    fields = []
    for (name, kind), value in zip(Config._fields_, codegen.supervisor_config_values(config)):
        if isinstance(value, list) and value and isinstance(value[0], list):
            fields.append(kind(*(kind._type_(*row) for row in value)))
        elif isinstance(value, list):
            fields.append(kind(*value))
        else:
            fields.append(value)
    return Config(*fields)


class CSupervisorStep:
    """``supervisor_step`` of the supervisor ECU (integer FDI, allocation paper, constrained or chassis),
    computed by the generated C."""

    def __init__(self, config: supervisor_ecu.SupervisorConfig, calibration_path: str | None = None,
                 library: ctypes.CDLL | None = None):
        if config.allocation not in C_SUPERVISOR_ALLOCATIONS or config.float_fdi:
            raise GeneratedCError("--impl c: the supervisor's generated C covers the integer FDI (not --float-fdi)")
        self.config = config
        self.library = library if library is not None else build_library(calibration_path)
        if config.chassis is not None:
            check_chassis_table(self.library, config.chassis)
        self.State, _, self.Inputs, self.Outputs = supervisor_structs(chassis_state_size(self.library))
        self.c_config = supervisor_c_config(config)
        self._step = self.library.supervisor_ecu_step
        self._step.restype = None
        self._step.argtypes = [ctypes.c_void_p] * 4
        self._init = self.library.supervisor_ecu_init
        self._init.argtypes = [ctypes.c_void_p]
        self.state = self._initial_state()
        self._self_check()
        self.state = self._initial_state()

    def _initial_state(self):
        state = self.State()
        self._init(ctypes.byref(state))
        return state

    def step(self, sensors_raw, previous_setpoints_raw, vehicle_speed_raw: int = 0) -> corner_ecu.SupervisorCommand:
        inputs = self.Inputs((ctypes.c_int32 * 16)(*(int(v) for v in sensors_raw)),
                             (ctypes.c_int32 * 4)(*(int(v) for v in previous_setpoints_raw)), int(vehicle_speed_raw))
        out = self.Outputs()
        self._step(ctypes.byref(self.c_config), ctypes.byref(self.state), ctypes.byref(inputs), ctypes.byref(out))
        return corner_ecu.SupervisorCommand(out.ftc_state, out.isolated_corner, tuple(out.comp_force))

    def _self_check(self) -> None:
        """C and Python side by side over synthetic cycles (small random sensors and setpoints)."""
        state = supervisor_ecu.initial_state(self.config)
        rng = np.random.default_rng(0)
        for k in range(SELF_CHECK_CYCLES):
            sensors, setpoints = rng.integers(-200, 201, 16), rng.integers(0, 2001, 4)
            speed = int(rng.integers(0, 2001))
            state, expected = supervisor_ecu.supervisor_step(self.config, state, sensors, setpoints, k * 0.005,
                                                             vehicle_speed_raw=speed)
            if self.step(sensors, setpoints, speed) != expected.command:
                raise GeneratedCError(f"the generated C supervisor step differs from the Python run time at self-check "
                                   f"cycle {k}")
