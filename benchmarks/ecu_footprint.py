"""Footprint of the generated C ECU code (issue 16; prints, asserts nothing):

    python benchmarks/ecu_footprint.py

The corner's integer LPV law, the whole corner ECU step, the supervisor step and the chassis law's float32 cycle
(``python -m ecu.codegen``): ROM and RAM bytes (``size`` of the
object for this machine at -O2 and for a 32-bit target, -m32 -ffreestanding -Os; the step's stack
frame from gcc's -fstack-usage; the state struct), nanoseconds per step in C (a loop of 10^6 steps
over recorded-like inputs, compiled -O2) and in Python (the run time's numba kernel, and its plain
Python form), and the operation count per step, to judge the worst-case time on a 100-200 MHz MCU
against the 5 ms period.
"""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from ecu import chassis_codegen, chassis_float32, codegen, constrained_allocation, corner_ecu, lpv_fixed_point, supervisor_ecu  # noqa: E402
from ecu.fault_isolation import IsolationState  # noqa: E402
from benchmark_args import parser_for  # noqa: E402

def _harness(header: str, declarations: str, setup: str, body: str, state: str) -> str:
    """A C timing loop of 10^6 steps: prints ns per step, a checksum bit and sizeof ``state``."""
    return rf"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <string.h>
#include <time.h>
#include "{header}"
int main(void) {{
    {declarations}
    struct timespec t0, t1;
    long i; int j; int32_t total = 0; const long n = 1000000;
    {setup}
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (i = 0; i < n; i++) {{
        {body}
    }}
    clock_gettime(CLOCK_MONOTONIC, &t1);
    (void)j;
    printf("%.1f %d %u\n", ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / n, (int)(total & 1),
           (unsigned)sizeof {state});
    return 0;
}}
"""


HARNESS = _harness("lpv_corner.h", "lpv_corner_state s = {{0}, 0};", "", """int32_t z = (int32_t)((i * 37) % 2001) - 1000, r = (int32_t)((i * 91) % 1601) - 800;
        total += lpv_corner_step(&LPV_CORNER_FL, &s, z, r, (int32_t)(i % 64) * 128);""", "s")
CORNER_HARNESS = _harness("corner_ecu.h", "corner_ecu_state s; corner_ecu_inputs in; corner_ecu_outputs out;",
                          """memset(&s, 0, sizeof s);
    memset(&in, 0, sizeof in);
    memset(&out, 0, sizeof out);
    in.command_valid = 1;
    in.isolated_corner = 1;""", """for (j = 0; j < 16; j++) {
            in.sensors[j] = (int32_t)((i * (37 + j)) % 2001) - 1000;
        }
        in.ftc_state = (i / 1000) % 2 ? CORNER_ECU_FTC_CHASSIS : CORNER_ECU_FTC_COMPENSATING_CONSTRAINED;
        in.comp_force[0] = (int32_t)(i % 201) - 100;
        in.previous_setpoints[0] = out.setpoint;
        corner_ecu_step(&CORNER_ECU_FL, &s, &in, &out);
        total += out.setpoint;""", "s")
SUPERVISOR_CYCLE = """for (j = 0; j < 16; j++) {
            in.sensors[j] = (int32_t)((i * (37 + j)) % 401) - 200;
        }
        in.previous_setpoints[i % 4] = (int32_t)(i % 2001);
        supervisor_ecu_step(&SUPERVISOR_ECU, &s, &in, &out);
        total += out.comp_force[1];"""
SUPERVISOR_STATE = "supervisor_ecu_state s; supervisor_ecu_inputs in; supervisor_ecu_outputs out;"
# monitoring (no leak isolated), and the worst case: FL isolated, the loss ratio and the constrained allocation
SUPERVISOR_HARNESS = _harness("supervisor_ecu.h", SUPERVISOR_STATE, """supervisor_ecu_init(&s);
    memset(&in, 0, sizeof in);""", SUPERVISOR_CYCLE, "s")
SUPERVISOR_ISOLATED_HARNESS = _harness("supervisor_ecu.h", SUPERVISOR_STATE, """supervisor_ecu_init(&s);
    s.isolated = 0;
    memset(&in, 0, sizeof in);""", SUPERVISOR_CYCLE, "s")


CHASSIS_SPEED_KMH = 30.0  # the chassis law's rear road preview on (VehicleSpeed)


def supervisor_step_python_ns(config, isolated: str | None = None) -> float:
    """``supervisor_ecu.supervisor_step`` per call (integer FDI; monitoring, or with ``isolated`` that
    corner's leak isolated: the loss ratio and the configuration's allocation every cycle; the
    chassis law at CHASSIS_SPEED_KMH)."""
    state = dataclasses.replace(supervisor_ecu.initial_state(config), isolation=IsolationState(isolated=isolated))
    speed_raw = round(CHASSIS_SPEED_KMH / config.wire.speed_lsb_kmh)
    n = 5000
    supervisor_ecu.supervisor_step(config, state, np.zeros(16, dtype=np.int64), np.zeros(4), 0.0)  # (compiled kernels)
    started = time.perf_counter()
    for i in range(n):
        sensors = np.array([(i * (37 + j)) % 401 - 200 for j in range(16)])
        state, _ = supervisor_ecu.supervisor_step(config, state, sensors, np.full(4, i % 2001), i * 0.005,
                                                  vehicle_speed_raw=speed_raw)
    return (time.perf_counter() - started) / n * 1e9


def corner_step_python_ns(configs) -> float:
    """``corner_ecu.corner_step`` per call (FTC, the corner's own FDI, SUP_CMD naming it, constrained)."""
    config = configs["FL"]
    state = corner_ecu.initial_state(config)
    n = 5000
    started = time.perf_counter()
    for i in range(n):
        sensors = np.array([(i * (37 + j)) % 2001 - 1000 for j in range(16)])
        command = corner_ecu.SupervisorCommand(corner_ecu.FTC_COMPENSATING_CONSTRAINED, 1, (i % 201 - 100, 0, 0, 0))
        state, _ = corner_ecu.corner_step(config, state, sensors, np.zeros(4, dtype=np.int64), command)
    return (time.perf_counter() - started) / n * 1e9


# a 32-bit x86 computes float at float precision only with SSE (the chassis law's C checks FLT_EVAL_METHOD)
FLOAT32_M32 = ["-msse2", "-mfpmath=sse"]


def object_figures(gcc: str, flags: list, tmp: Path, source: str, function: str):
    """(stack frame bytes of ``function`` at -O2, (text, data, bss) for the 32-bit target or None) of one
    generated source."""
    src, stem = tmp / source, Path(source).stem
    subprocess.run([gcc, *flags, "-O2", "-fstack-usage", "-c", str(src), "-o", str(tmp / f"{stem}.o")],
                   check=True, cwd=tmp)
    stack = [line for line in (tmp / f"{stem}.su").read_text().splitlines() if function in line]
    m32 = subprocess.run([gcc, *flags, "-m32", *FLOAT32_M32, "-ffreestanding", "-Os", "-c", str(src), "-o",
                          str(tmp / f"{stem}32.o")], capture_output=True, text=True)
    return int(stack[0].split()[-2]) if stack else None, size_of(tmp / f"{stem}32.o") if m32.returncode == 0 else None


def step_figures(gcc: str, flags: list, tmp: Path, source: str, function: str, harness: str, *other_sources: Path):
    """``object_figures`` of one generated step, then the ns per step of the harness and the state's sizeof."""
    stack_bytes, target = object_figures(gcc, flags, tmp, source, function)
    src, stem = tmp / source, Path(source).stem
    (tmp / f"{stem}_harness.c").write_text(harness)
    subprocess.run([gcc, *flags, "-O2", "-I", str(tmp), str(tmp / f"{stem}_harness.c"), str(src),
                    *(str(p) for p in other_sources), "-o", str(tmp / f"{stem}_bench")], check=True)
    run = subprocess.run([str(tmp / f"{stem}_bench")], check=True, capture_output=True, text=True).stdout.split()
    return stack_bytes, target, float(run[0]), int(run[2])


def size_of(obj: Path) -> tuple[int, int, int]:
    """(text, data, bss) bytes of an object file (Berkeley format: const tables count as text)."""
    line = subprocess.run(["size", str(obj)], check=True, capture_output=True, text=True).stdout.splitlines()[1]
    text, data, bss = (int(v) for v in line.split()[:3])
    return text, data, bss


def python_ns_per_step(fx, plain: bool) -> float:
    """``lpv_fixed_point.step`` per call: its numba kernel, or (``plain``) the kernel's Python form."""
    state = lpv_fixed_point.initial_state(fx)
    n = 2000 if plain else 20000
    compiled = lpv_fixed_point.step_kernel
    if plain:
        lpv_fixed_point.step_kernel = compiled.py_func
    try:
        lpv_fixed_point.step(fx, state, 0, 0, 0)  # (numba's first call loads the compiled kernel)
        started = time.perf_counter()
        for i in range(n):
            state, _ = lpv_fixed_point.step(fx, state, (i * 37) % 2001 - 1000, (i * 91) % 1601 - 800, (i % 64) * 128)
        return (time.perf_counter() - started) / n * 1e9
    finally:
        lpv_fixed_point.step_kernel = compiled


def main() -> int:
    parser_for(__doc__).parse_args()  # --help; a bad flag is one line, exit 2
    gcc = shutil.which("gcc")
    if gcc is None:
        print("ecu_footprint: gcc not found (apt-get install gcc)", file=sys.stderr)
        return 2
    corners = codegen.stored_corners()
    fx = corners["FL"]
    n = fx.A.shape[1]
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        codegen.generate(tmp, corners)
        src = tmp / codegen.SOURCE_NAME
        flags = ["-std=c99", "-Wall", "-Wextra", "-Werror"]
        subprocess.run([gcc, *flags, "-O2", "-fstack-usage", "-c", str(src), "-o", str(tmp / "host.o")],
                       check=True, cwd=tmp)
        host = size_of(tmp / "host.o")
        stack = [line for line in (tmp / "host.su").read_text().splitlines() if "lpv_corner_step" in line]
        stack_bytes = int(stack[0].split()[-2]) if stack else None
        m32 = subprocess.run([gcc, *flags, "-m32", "-ffreestanding", "-Os", "-c", str(src), "-o", str(tmp / "m32.o")],
                             capture_output=True, text=True)
        target = size_of(tmp / "m32.o") if m32.returncode == 0 else None
        (tmp / "harness.c").write_text(HARNESS)
        subprocess.run([gcc, *flags, "-O2", "-I", str(tmp), str(tmp / "harness.c"), str(src), "-o", str(tmp / "bench")],
                       check=True)
        c_ns = float(subprocess.run([str(tmp / "bench")], check=True, capture_output=True, text=True).stdout.split()[0])
        configs = codegen.stored_corner_configs()
        supervisor_config = codegen.stored_supervisor_config(allocation="constrained")
        chassis_design = codegen.stored_chassis_design()
        codegen.generate(tmp, corners, configs, supervisor_config, chassis_design)
        chassis_src = tmp / chassis_codegen.CHASSIS_SOURCE_NAME
        corner_stack_bytes, corner_target, corner_c_ns, corner_state_bytes = step_figures(
            gcc, flags, tmp, codegen.CORNER_SOURCE_NAME, "corner_ecu_step", CORNER_HARNESS, src)
        sup_stack_bytes, sup_target, sup_c_ns, sup_state_bytes = step_figures(
            gcc, flags, tmp, codegen.SUPERVISOR_SOURCE_NAME, "supervisor_ecu_step", SUPERVISOR_HARNESS, src,
            chassis_src)
        sup_isolated_c_ns = step_figures(gcc, flags, tmp, codegen.SUPERVISOR_SOURCE_NAME, "supervisor_ecu_step",
                                         SUPERVISOR_ISOLATED_HARNESS, src, chassis_src)[2]
        chassis_stack_bytes, chassis_target = object_figures(gcc, flags, tmp, chassis_codegen.CHASSIS_SOURCE_NAME,
                                                             "chassis_law_cycle")
        chassis_config = codegen.stored_supervisor_config(allocation="chassis")
        chassis_dir = tmp / "chassis"
        codegen.generate(chassis_dir, corners, configs, chassis_config, chassis_design)
        speed_raw = round(CHASSIS_SPEED_KMH / chassis_config.wire.speed_lsb_kmh)
        harness = _harness("supervisor_ecu.h", SUPERVISOR_STATE, f"""supervisor_ecu_init(&s);
    memset(&in, 0, sizeof in);
    in.vehicle_speed = {speed_raw};""", SUPERVISOR_CYCLE, "s")
        chassis_c_ns = step_figures(gcc, flags, chassis_dir, codegen.SUPERVISOR_SOURCE_NAME, "supervisor_ecu_step",
                                    harness, chassis_dir / codegen.SOURCE_NAME,
                                    chassis_dir / chassis_codegen.CHASSIS_SOURCE_NAME)[2]
    corner_python_ns = corner_step_python_ns(configs)
    sup_python_ns = supervisor_step_python_ns(supervisor_config)
    sup_isolated_python_ns = supervisor_step_python_ns(supervisor_config, "FL")
    chassis_python_ns = supervisor_step_python_ns(chassis_config)
    python_step_ns = python_ns_per_step(fx, plain=False)
    plain_ns = python_ns_per_step(fx, plain=True)
    coefficients = (n + 1) * (n + 2)
    # counted from the generated step: blending 4 per coefficient, A x n^2, B y 2n, C x n, and 18 in
    # scheduling, weights, output and filter; adds: blending with its rounding 4 per coefficient
    multiplies = 4 * coefficients + n * n + 3 * n + 18
    adds = 4 * coefficients + n * n + 3 * n + 20
    state_bytes = 4 * n + 4
    print(f"corner LPV law ({n} states, 4 vertices, {4 * coefficients} coefficients per corner, 4 corners' "
          f"tables in one object; generated by python -m ecu.codegen):")
    print(f"  ROM, this machine -O2: text {host[0]} B, data {host[1]} B, bss {host[2]} B")
    if target is not None:
        print(f"  ROM, 32-bit target -m32 -ffreestanding -Os: text {target[0]} B, data {target[1]} B, bss {target[2]} B"
              f" (of it {4 * 4 * coefficients * 4} B coefficient tables, "
              f"{2 * 4 * len(lpv_fixed_point.TANH_Q15)} B tanh tables)")
    else:
        print(f"  32-bit target: gcc -m32 failed: {m32.stderr.strip().splitlines()[-1:]}")
    print(f"  RAM: state {state_bytes} B per corner; step stack frame {stack_bytes} B (-fstack-usage, -O2)")
    print(f"  time per step: C {c_ns:.0f} ns; Python run time (numba kernel + call) {python_step_ns:.0f} ns "
          f"({python_step_ns / c_ns:.0f}x); plain Python {plain_ns:.0f} ns ({plain_ns / c_ns:.0f}x)")
    print(f"  operations per step: about {multiplies} multiplies (64-bit), {adds} adds, 4 table look-ups "
          f"with interpolation, 1 division (past a table's end only); at one 64-bit multiply-add per 4 cycles "
          f"on a 150 MHz Cortex-M4 about {multiplies * 4 / 150:.0f} us of the 5 000 us period")
    m = configs["FL"].fdi.ky.shape[0]
    # counted from corner_ecu.c: the FDI (whitening 16m + 4m multiplies, 4 of tanh * current, this
    # corner's projection and estimate 2m, its square), the held currents, eq. 29 / the chassis
    # current and the loss ratio (about 20), 5 table look-ups (the FDI's 4, the corner's own)
    corner_multiplies = multiplies + 20 * m + 4 + 2 * m + 1 + 20
    print("corner ECU step (corner_ecu.c: the law above, the corner's integer FDI, held currents, eq. 29 or the "
          "chassis-law current, loss ratio, ECU_xx_OUT):")
    if corner_target is not None:
        print(f"  ROM, 32-bit target -m32 -ffreestanding -Os: text {corner_target[0]} B, data {corner_target[1]} B "
              f"(FDI tables, the four corners' configurations) on top of the law's object")
    print(f"  RAM: state {corner_state_bytes} B per corner (sizeof corner_ecu_state here: law, compensation current, "
          f"loss sums, held currents); step stack frame {corner_stack_bytes} B (-fstack-usage, -O2) besides the law's")
    print(f"  time per step: C {corner_c_ns:.0f} ns; Python run time (corner_ecu.corner_step) {corner_python_ns:.0f} ns "
          f"({corner_python_ns / corner_c_ns:.0f}x)")
    print(f"  operations per step: about {corner_multiplies} multiplies, 2 divisions (eq. 29 or the chassis current, "
          f"the residual norm), 1 integer square root; on a 150 MHz Cortex-M4 about "
          f"{corner_multiplies * 4 / 150:.0f} us of the 5 000 us period")
    print("supervisor ECU step (supervisor_ecu.c: held currents, the integer FDI of the four hypotheses, the eq. 7 "
          "gate, isolation, loss ratio, eq. 25 or the constrained allocation, SUP_CMD):")
    if sup_target is not None:
        print(f"  ROM, 32-bit target -m32 -ffreestanding -Os: text {sup_target[0]} B, data {sup_target[1]} B "
              f"(+ the tanh table of lpv_corner.o: {4 * len(lpv_fixed_point.TANH_Q15)} B)")
    print(f"  RAM: state {sup_state_bytes} B (sizeof supervisor_ecu_state here); step stack frame {sup_stack_bytes} B")
    print(f"  time per step, monitoring: C {sup_c_ns:.0f} ns; Python run time (supervisor_ecu.supervisor_step) "
          f"{sup_python_ns:.0f} ns ({sup_python_ns / sup_c_ns:.0f}x)")
    print(f"  time per step, a leak isolated, constrained allocation ({constrained_allocation.SWEEPS} sweeps): C "
          f"{sup_isolated_c_ns:.0f} ns; Python {sup_isolated_python_ns:.0f} ns "
          f"({sup_isolated_python_ns / sup_isolated_c_ns:.0f}x)")
    # counted from supervisor_ecu.c's constrained_forces: per sweep and damper 4 multiplies for the
    # step's numerator, 3 for the residual, 1 division; intervals, target and forces about 40
    sweeps = constrained_allocation.SWEEPS
    print(f"  operations of the constrained allocation: about {sweeps * 4 * 7 + 40} multiplies and {sweeps * 4 + 4} "
          f"divisions (64-bit: a library call on a Cortex-M4, ~100 cycles each), about "
          f"{(4 * (sweeps * 4 * 7 + 40) + 100 * (sweeps * 4 + 4)) / 150:.0f} us at 150 MHz")
    g = chassis_design.gains
    n, nr, lag = 4 * g.horizon_steps, 2 * (g.horizon_steps + chassis_design.preview_steps), chassis_float32.N_LAG
    table_bytes = 4 * chassis_design.kernel_table[0].size
    # counted from chassis_law.c (multiply-adds; the estimator's ~150 and each tanh's 11 besides):
    # the state's prediction and motion rows, the cost's gradient and predicted motion, the cost
    # blend (two mixes of H, g_state, g_lost, g_road: 2 multiplies each), per pass the motion along
    # the plan, g_lost and the QP's sweeps
    x_aug = chassis_float32.N_AUG
    prediction = x_aug * (x_aug + 4 + 4 + 2) + 2 * 4 * x_aug
    gradient = 3 * n * (lag + nr)
    blend = 2 * 2 * (2 * n * n + n * lag + n * nr)
    per_pass = 4 * n * n + n * n + g.qp_sweeps * n * n
    macs = 150 + prediction + gradient + blend + g.qp_passes * per_pass
    divisions = g.qp_passes * (g.qp_sweeps * n + n) + 20
    tanh_calls = 8 + g.qp_passes * n
    cycles = 4 * (macs + 11 * tanh_calls) + 14 * divisions  # Cortex-M4F: ~4 cycles per float multiply-add with loads, VDIV 14
    print(f"chassis law (chassis_law.c, float32; called by supervisor_ecu.c with --allocation chassis; horizon "
          f"{g.horizon_steps}, {g.qp_passes} QPs of {g.qp_sweeps} sweeps over {n} forces, preview {nr // 2 - g.horizon_steps} "
          f"periods):")
    if chassis_target is not None:
        print(f"  ROM, 32-bit target -m32 -msse2 -mfpmath=sse -ffreestanding -Os: text {chassis_target[0]} B (of it the "
              f"table {table_bytes} B: four costs' QP matrices, the motion rows, the model), data {chassis_target[1]} B")
    state_floats = chassis_float32.state_size(g.horizon_steps, chassis_design.history_steps)
    print(f"  RAM: state {4 * state_floats} B ({state_floats} floats, of them {8 * chassis_design.history_steps} B "
          f"the front road history of the preview); stack frame of chassis_law_cycle {chassis_stack_bytes} B")
    print(f"  time per supervisor step with the chassis law: C {chassis_c_ns:.0f} ns; Python run time "
          f"(supervisor_step, numba kernel) {chassis_python_ns:.0f} ns ({chassis_python_ns / chassis_c_ns:.1f}x)")
    print(f"  operations per cycle: about {macs} float multiply-adds (the cost blend's {blend} only while a "
          f"schedule is between two costs), {divisions} divisions, {tanh_calls} tanh; on a 150 MHz Cortex-M4F "
          f"(single-precision FPU) about {cycles / 150:.0f} us of the 5 000 us period")
    return 0


if __name__ == "__main__":
    sys.exit(main())
