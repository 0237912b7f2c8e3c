"""The chassis law's per-cycle arithmetic in float32 with a fixed operation order (issue 16).

``ecu.chassis_control`` designs the law in float64 (Riccati equation, condensing, at start-up)
and stores its constants here, rounded once to float32, in one flat table; every cycle then
computes only in float32, each operation on two float32 values rounded to float32 (IEEE 754
binary32, round to nearest even), in the order the code below writes it:

* sums and dot products accumulate left to right from the first term (``_mv``: y_i = ((A_i0 x_0 +
  A_i1 x_1) + ...)), never by BLAS or pairwise summation;
* tanh by a rational approximation of our own (``tanh_f32``: odd polynomial of degree 13 over an
  even one of degree 6 in Horner form, clamped at |x| = 7.9; measured over 2^20 points in
  [-10, 10]: at most 3.7e-7 from tanh, 6 float32 ulp), no libm call; the only other functions
  are min, max, comparisons and truncation to an integer;
* every constant a cycle needs is in the table (0.5 Ts too; 1 - e for a filter factor e is
  computed at run time), so a C compiler with FLT_EVAL_METHOD 0 and no contraction of a*b+c into an
  FMA (``-std=c99``; ``-ffp-contract=off``) reproduces every bit (``ecu.chassis_codegen`` writes
  that C from this code; ``tests/test_codegen.py`` compares them cycle by cycle).

Layouts (the generated C's table, state and vectors follow them):

* the table ``t`` (float32): the scalars of SCALARS at their index, then the arrays of ARRAYS
  (row-major, shapes ``table_shapes``) at the offsets of the int64 vector ``o`` (index
  ``O_<NAME>``), which also holds the dimensions (horizon N, preview M, history, QP passes and
  sweeps) and the modes (preview on, a rough-road cost);
* the state ``s`` (float32, ``STATE_FIELDS`` then the plan and the front road history);
* the inputs ``inp`` (INPUTS) and outputs ``out`` (OUTPUTS) of one cycle.

What each step computes, and why, is documented in ``ecu.chassis_control`` (the estimator, the
schedules, the rear road preview, the MPC); this module only fixes how. With a float64 table
(``ChassisDesign.float64_reference``) the same code is the law's float reference, in double.
Measured on T1 and T2 (closed loop, FTC): per cycle, from the same state, the float32 command is
within 0.002 N RMS (0.04 N at most) of the double one; over a run, a SUP_CMD count now and then
falls on the other side of a rounding and the runs part: roll / passive T1 0.0895 against 0.0894,
T2 0.5823 both (``tests/test_chassis_control.py``). The runs most sensitive to such a flip moved
more: T2 fault-free with a 15 ms current lag 0.741 against 0.725 (a change of 1e-4 in the MR
force weight moves the double law there to 0.743-0.760), T1 with the calibration off the truth
0.116 against 0.107 (the same change: 0.107-0.110).
"""

from __future__ import annotations

import numba
import numpy as np

F32 = np.float32
ZERO, HALF, ONE, TWO = F32(0.0), F32(0.5), F32(1.0), F32(2.0)

# tanh_f32: p(x)/q(x), p odd (x^1..x^13), q even (x^0..x^6); |x| >= TANH_CLAMP: +-p/q at the clamp
TANH_CLAMP = F32(7.90531110763549805)
TANH_TINY = F32(0.0004)  # below: tanh(x) = x to float32 precision
TANH_P = np.array([-2.76076847742355e-16, 2.00018790482477e-13, -8.60467152213735e-11, 5.12229709037114e-08,
                   1.48572235717979e-05, 6.37261928875436e-04, 4.89352455891786e-03], dtype=np.float32)  # x^13 .. x^1
TANH_Q = np.array([1.19825839466702e-06, 1.18534705686654e-04, 2.26843463243900e-03, 4.89352518554385e-03],
                  dtype=np.float32)  # x^6 .. x^0

# the table's scalars, at these indices of t
SCALARS = ("a1", "a2", "fc", "imax", "b1", "b2", "kt", "ts", "half_ts", "rate_leak", "attitude_blend",
           "rate_anchor", "level_road_blend", "level_road_anchor", "road_roll_lowpass", "road_roll_decay",
           "road_roll_scale2", "rough_low2", "rough_width2", "lag_decay", "lag_start_share", "wheelbase",
           "road_decay")
(T_A1, T_A2, T_FC, T_IMAX, T_B1, T_B2, T_KT, T_TS, T_HALF_TS, T_RATE_LEAK, T_ATTITUDE_BLEND, T_RATE_ANCHOR,
 T_LEVEL_BLEND, T_LEVEL_ANCHOR, T_ROAD_ROLL_LOWPASS, T_ROAD_ROLL_DECAY, T_ROAD_ROLL_SCALE2, T_ROUGH_LOW2,
 T_ROUGH_WIDTH2, T_LAG_DECAY, T_LAG_START_SHARE, T_WHEELBASE, T_ROAD_DECAY) = range(len(SCALARS))
COSTS = ("cost", "accommodation", "level_road", "rough_road")  # ecu.chassis_control.ChassisDesign's HorizonCosts
# the table's arrays (offsets in o), by name; (rows, cols) from N = horizon, M = preview periods
ARRAYS = ("ks", "mus", "inertia_from_corners", "body_loads", "momentum_inverse", "tyre_from_body_loads", "tyre_warp",
          "attitude_from_corners", "corner_map", "F", "G", "Gf", "road_input", "zdef_rows", "zdefdot_rows",
          *(f"{part}_{cost}" for cost in COSTS for part in ("H", "g_state", "g_lost", "g_road")),
          *(f"{rows}_{part}" for rows in ("zdef_plan", "zdefdot_plan") for part in ("state", "input", "lost", "road")))
(O_KS, O_MUS, O_INERTIA_FROM_CORNERS, O_BODY_LOADS, O_MOMENTUM_INVERSE, O_TYRE_FROM_BODY_LOADS, O_TYRE_WARP,
 O_ATTITUDE_FROM_CORNERS, O_CORNER_MAP, O_F, O_G, O_GF, O_ROAD_INPUT, O_ZDEF_ROWS, O_ZDEFDOT_ROWS,
 O_H, O_G_STATE, O_G_LOST, O_G_ROAD) = range(19)  # O_H + 4 * cost index: that cost's H (and so on)
O_ZDEF_PLAN = O_H + 4 * len(COSTS)  # + 0..3: state, input, lost, road; O_ZDEFDOT_PLAN the same
O_ZDEFDOT_PLAN = O_ZDEF_PLAN + 4
# after the array offsets in o: dimensions and modes
DIMENSIONS = ("horizon", "preview", "history", "passes", "sweeps", "preview_on", "rough_cost")
(D_HORIZON, D_PREVIEW, D_HISTORY, D_PASSES, D_SWEEPS, D_PREVIEW_ON, D_ROUGH_COST) = range(
    len(ARRAYS), len(ARRAYS) + len(DIMENSIONS))

N_AUG = 18  # the law's augmented state (14 vehicle states, 4 road heights)
N_LAG = N_AUG + 4  # with the dampers' force-equivalent currents
# x indices (eq. 11 order): heave, z_us x4, roll, pitch, their rates, road x4
X_BODY, X_BODY_RATE, X_Z_US, X_Z_US_RATE, X_ROAD = (0, 5, 6), (7, 12, 13), 1, 8, 14

# the state vector: these fields, then the plan (4N), then the front road history (history x 2)
STATE_FIELDS = (("body_rate", 3), ("body_attitude", 3), ("tyre_loads", 3), ("zdefdot_mps", 4), ("command_n", 4),
                ("over_road", 3), ("road_roll_rate_radps", 1), ("road_roll_ms", 1), ("front_road_count", 1))
S_RATE, S_ATTITUDE, S_LOADS, S_ZDEFDOT, S_COMMAND, S_OVER_ROAD, S_ROAD_ROLL_RATE, S_ROAD_ROLL_MS, S_FRONT_COUNT, \
    S_PLAN = np.cumsum([0] + [size for _, size in STATE_FIELDS]).tolist()
# the inputs of a cycle: 16 sensors (the DBC's order), held currents (A), remaining shares alpha,
# lost forces F_hat (N), the setpoints the corners apply over [t_k, t_k+1) (A), speed (m/s), and the
# SUP_CMD force counts' LSB (N; 0: no quantisation) and range
INPUTS = (("sensors", 16), ("held_a", 4), ("alpha", 4), ("lost_n", 4), ("applied_a", 4), ("speed_mps", 1),
          ("force_lsb_n", 1), ("force_min", 1), ("force_max", 1))
I_SENSORS, I_HELD, I_ALPHA, I_LOST, I_APPLIED, I_SPEED, I_FORCE_LSB, I_FORCE_MIN, I_FORCE_MAX, N_INPUTS = np.cumsum(
    [0] + [size for _, size in INPUTS]).tolist()
# the outputs: the command at full authority (N), x at t_k, the level-road and rough-road shares
OUTPUTS = (("command_n", 4), ("x_estimate", N_AUG), ("level_road_share", 1), ("rough_road_share", 1))
R_COMMAND, R_X, R_LEVEL_SHARE, R_ROUGH_SHARE, N_OUTPUTS = np.cumsum([0] + [size for _, size in OUTPUTS]).tolist()


def state_size(horizon: int, history: int) -> int:
    return S_PLAN + 4 * horizon + 2 * history


def table_shapes(horizon: int, preview: int) -> dict[str, tuple[int, int]]:
    """(rows, cols) of every array of ARRAYS."""
    n, nr = 4 * horizon, 2 * (horizon + preview)
    shapes = {"ks": (1, 4), "mus": (1, 4), "inertia_from_corners": (3, 4), "body_loads": (3, 4),
              "momentum_inverse": (3, 3), "tyre_from_body_loads": (4, 3), "tyre_warp": (4, 4),
              "attitude_from_corners": (3, 4), "corner_map": (4, 3), "F": (N_AUG, N_AUG), "G": (N_AUG, 4),
              "Gf": (N_AUG, 4), "road_input": (N_AUG, 2), "zdef_rows": (4, N_AUG), "zdefdot_rows": (4, N_AUG)}
    for cost in COSTS:
        shapes.update({f"H_{cost}": (n, n), f"g_state_{cost}": (n, N_LAG), f"g_lost_{cost}": (n, n),
                       f"g_road_{cost}": (n, nr)})
    for rows in ("zdef_plan", "zdefdot_plan"):
        shapes.update({f"{rows}_state": (n, N_LAG), f"{rows}_input": (n, n), f"{rows}_lost": (n, n),
                       f"{rows}_road": (n, nr)})
    return shapes


def pack_table(scalars: dict[str, float], arrays: dict[str, np.ndarray], dimensions: dict[str, int],
               dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """(t, o): the values rounded once to float32 in the layout above (float64: the same code's
    float reference, every value and operation in double)."""
    shapes = table_shapes(dimensions["horizon"], dimensions["preview"])
    parts = [np.array([scalars[name] for name in SCALARS], dtype=np.float64)]
    offsets, at = [], len(SCALARS)
    for name in ARRAYS:
        value = np.asarray(arrays[name], dtype=np.float64).reshape(shapes[name])
        offsets.append(at)
        parts.append(value.ravel())
        at += value.size
    t = np.concatenate(parts).astype(dtype)
    o = np.array(offsets + [int(dimensions[name]) for name in DIMENSIONS], dtype=np.int64)
    return t, o


@numba.njit(cache=True)
def tanh_f32(x):
    """tanh of a float32 (module docstring): Horner in x^2, then p/q."""
    if x > TANH_CLAMP:
        x = TANH_CLAMP
    elif x < -TANH_CLAMP:
        x = -TANH_CLAMP
    if -TANH_TINY < x < TANH_TINY:
        return x
    x2 = x * x
    p = TANH_P[0]
    for i in range(1, TANH_P.shape[0]):
        p = p * x2 + TANH_P[i]
    p = p * x
    q = TANH_Q[0]
    for i in range(1, TANH_Q.shape[0]):
        q = q * x2 + TANH_Q[i]
    return p / q


@numba.njit(cache=True)
def _mv(t, at, rows, cols, x, y):
    """y = A x, A rows x cols at t[at:] (row-major), each row summed left to right."""
    for i in range(rows):
        acc = ZERO
        base = at + i * cols
        for j in range(cols):
            acc = acc + t[base + j] * x[j]
        y[i] = acc


@numba.njit(cache=True)
def _mv_add(t, at, rows, cols, x, y):
    """y += A x, each row continuing y_i's sum left to right."""
    for i in range(rows):
        acc = y[i]
        base = at + i * cols
        for j in range(cols):
            acc = acc + t[base + j] * x[j]
        y[i] = acc


@numba.njit(cache=True)
def _mix(a, b, share):
    """(1 - share) a + share b; a at share <= 0 and b at share >= 1, without the arithmetic."""
    if share >= ONE:
        return b
    if share <= ZERO:
        return a
    return (ONE - share) * a + share * b


@numba.njit(cache=True)
def rough_road_share_f32(road_roll_ms, low2, width2):
    """q of the rough-road schedule: (ms - low^2) / (high^2 - low^2) clipped to 0..1; 0 without it (width 0)."""
    if width2 <= ZERO:
        return ZERO
    return min(max((road_roll_ms - low2) / width2, ZERO), ONE)


@numba.njit(cache=True)
def box_qp(H, g, lo, hi, start, sweeps):
    """min 1/2 u'Hu + g'u, lo <= u <= hi: cyclic coordinate descent, exact clipped 1-D steps, fixed sweeps.

    A bounded-time ECU task of sweeps * n^2 multiply-adds (``.py_func``: the same code in Python)."""
    n = g.shape[0]
    u = np.empty_like(g)
    for i in range(n):
        u[i] = min(max(start[i], lo[i]), hi[i])
    for _ in range(sweeps):
        for j in range(n):
            gradient = g[j]
            for i in range(n):
                gradient += H[j, i] * u[i]
            u[j] = min(max(u[j] - gradient / H[j, j], lo[j]), hi[j])
    return u


@numba.njit(cache=True)
def estimate(t, o, s, new, sensors, held, lost, r1, x):
    """The estimator (``ecu.chassis_control.estimate_state``): x at t_k, and into ``new`` (the state
    after this cycle) the body rates, attitude, tyre loads, attitude over the road plane, road roll
    rate and its mean square; returns the level-road share s."""
    zdef, zdefdot = sensors[8:12], sensors[12:16]
    ks, mus = o[O_KS], o[O_MUS]
    wheel = np.empty(4, t.dtype)
    for j in range(4):
        wheel[j] = t[mus + j] * sensors[4 + j]
    loads = np.empty(3, t.dtype)
    wheel_loads = np.empty(3, t.dtype)
    _mv(t, o[O_INERTIA_FROM_CORNERS], 3, 4, sensors[0:4], loads)
    _mv(t, o[O_BODY_LOADS], 3, 4, wheel, wheel_loads)
    for i in range(3):
        loads[i] = loads[i] - wheel_loads[i]
    momentum = np.empty(4, t.dtype)
    for j in range(4):
        momentum[j] = t[mus + j] * (zdefdot[j] - s[S_ZDEFDOT + j])
    momentum_loads = np.empty(3, t.dtype)
    _mv(t, o[O_BODY_LOADS], 3, 4, momentum, momentum_loads)
    impulse = np.empty(3, t.dtype)
    for i in range(3):
        impulse[i] = t[T_HALF_TS] * (s[S_LOADS + i] + loads[i]) - momentum_loads[i]
    rate = np.empty(3, t.dtype)
    _mv(t, o[O_MOMENTUM_INVERSE], 3, 3, impulse, rate)
    for i in range(3):
        rate[i] = t[T_RATE_LEAK] * s[S_RATE + i] + rate[i]
    # the tyre forces: body loads measured, the warp mode by the damper model (eq. 1d-4)
    warp_in = np.empty(4, t.dtype)
    for j in range(4):
        damper = ((t[T_B1] * zdefdot[j] + t[T_B2] * zdef[j]) + (t[T_FC] * r1[j]) * held[j]) - lost[j]
        warp_in[j] = (t[ks + j] * zdef[j] + damper) - wheel[j]
    tyre = np.empty(4, t.dtype)
    warp = np.empty(4, t.dtype)
    _mv(t, o[O_TYRE_FROM_BODY_LOADS], 4, 3, loads, tyre)
    _mv(t, o[O_TYRE_WARP], 4, 4, warp_in, warp)
    over_in = np.empty(4, t.dtype)
    for j in range(4):
        tyre[j] = tyre[j] + warp[j]
        over_in[j] = zdef[j] + tyre[j] / t[T_KT]
    over_road = np.empty(3, t.dtype)
    _mv(t, o[O_ATTITUDE_FROM_CORNERS], 3, 4, over_in, over_road)
    step = np.empty(3, t.dtype)
    predicted = np.empty(3, t.dtype)
    for i in range(3):
        step[i] = t[T_HALF_TS] * (s[S_RATE + i] + rate[i])
        predicted[i] = s[S_ATTITUDE + i] + step[i]
    # the level-road schedule's road roll rate (none on the first cycle: no attitude over the road before it)
    measured = ZERO
    if s[S_FRONT_COUNT] > ZERO:
        measured = (step[1] - (over_road[1] - s[S_OVER_ROAD + 1])) / t[T_TS]
    lowpass, decay = t[T_ROAD_ROLL_LOWPASS], t[T_ROAD_ROLL_DECAY]
    road_roll_rate = lowpass * s[S_ROAD_ROLL_RATE] + (ONE - lowpass) * measured
    road_roll_ms = decay * s[S_ROAD_ROLL_MS] + (ONE - decay) * (road_roll_rate * road_roll_rate)
    scale2 = t[T_ROAD_ROLL_SCALE2]
    share = ZERO
    if scale2 > ZERO:
        share = min(max(TWO - road_roll_ms / scale2, ZERO), ONE)
    attitude = np.empty(3, t.dtype)
    for i in range(3):
        blend, anchor = t[T_ATTITUDE_BLEND], t[T_RATE_ANCHOR]
        if i == 1:
            blend = (ONE - share) * blend + share * t[T_LEVEL_BLEND]
            anchor = (ONE - share) * anchor + share * t[T_LEVEL_ANCHOR]
        attitude[i] = blend * predicted[i] + (ONE - blend) * over_road[i]
        rate[i] = rate[i] + anchor * (over_road[i] - predicted[i])
    corner_pos = np.empty(4, t.dtype)
    corner_vel = np.empty(4, t.dtype)
    _mv(t, o[O_CORNER_MAP], 4, 3, attitude, corner_pos)
    _mv(t, o[O_CORNER_MAP], 4, 3, rate, corner_vel)
    for i in range(3):
        x[X_BODY[i]] = attitude[i]
        x[X_BODY_RATE[i]] = rate[i]
        new[S_RATE + i] = rate[i]
        new[S_ATTITUDE + i] = attitude[i]
        new[S_LOADS + i] = loads[i]
        new[S_OVER_ROAD + i] = over_road[i]
    for j in range(4):
        x[X_Z_US + j] = corner_pos[j] - zdef[j]
        x[X_Z_US_RATE + j] = corner_vel[j] - zdefdot[j]
        x[X_ROAD + j] = x[X_Z_US + j] - tyre[j] / t[T_KT]
    new[S_ROAD_ROLL_RATE] = road_roll_rate
    new[S_ROAD_ROLL_MS] = road_roll_ms
    return share


@numba.njit(cache=True)
def _front_road(front, count, position):
    """The front road history at a fractional period index (linear between periods, the newest at its end)."""
    i = int(position)
    if i >= count - 1:
        return front[2 * (count - 1)]
    f = position - F32(i)
    return front[2 * i] + f * (front[2 * i + 2] - front[2 * i])


@numba.njit(cache=True)
def road_innovations(t, o, front, count, rear, speed, innovations):
    """The rear road's innovations e = r(m+1) - lam r(m), m = 0..N+M, into ``innovations``
    ((N+M+1) x 2, zero where unknown): ``ecu.chassis_control.rear_road_preview``. ``front``: the
    front road history (history x 2, newest last), ``count`` of it estimates; ``rear``: RL, RR now."""
    total = o[D_HORIZON] + o[D_PREVIEW]
    for i in range(2 * (total + 1)):
        innovations[i] = ZERO
    if o[D_PREVIEW_ON] == 0 or not speed > ZERO:
        return
    history = o[D_HISTORY]
    delay = (t[T_WHEELBASE] / speed) / t[T_TS]  # periods
    if not delay <= F32(count - 1):
        return
    known = min(int(delay), total + 1)
    start = F32(history - 1) - delay  # the front road at k - delay, as a history index
    for j in range(2):
        column = front[j:]
        first = _front_road(column, history, start)
        road = rear[j]
        for m in range(known):
            ahead = rear[j] + (_front_road(column, history, start + F32(m + 1)) - first)
            innovations[2 * m + j] = ahead - t[T_ROAD_DECAY] * road
            road = ahead


@numba.njit(cache=True)
def quantise_f32(value, lsb, low, high):
    """value / lsb rounded half away from zero, saturated to [low, high] (a SUP_CMD count)."""
    q = min(max(value / lsb, low), high)
    if q >= ZERO:
        return int(q + HALF)
    return -int(HALF - q)


@numba.njit(cache=True)
def chassis_cycle(t, o, s, new, inp, out, raw):
    """One supervisor cycle k (``ecu.chassis_control.chassis_step``): from the state ``s`` into
    ``new``, the outputs into ``out`` and, with a force LSB, the SUP_CMD counts into ``raw``."""
    horizon, preview, history = o[D_HORIZON], o[D_PREVIEW], o[D_HISTORY]
    n, nr = 4 * horizon, 2 * (horizon + preview)
    sensors = inp[I_SENSORS:I_SENSORS + 16]
    held, alpha, lost_in, applied = inp[I_HELD:I_HELD + 4], inp[I_ALPHA:I_ALPHA + 4], inp[I_LOST:I_LOST + 4], \
        inp[I_APPLIED:I_APPLIED + 4]
    a1, a2, fc, b1, b2 = t[T_A1], t[T_A2], t[T_FC], t[T_B1], t[T_B2]
    zdef, zdefdot = sensors[8:12], sensors[12:16]
    r1 = np.empty(4, t.dtype)
    for j in range(4):
        r1[j] = tanh_f32(a1 * zdefdot[j] + a2 * zdef[j])
    x = np.empty(N_AUG, t.dtype)
    share = estimate(t, o, s, new, sensors, held, lost_in, r1, x)
    # the forces over [t_k, t_k+1): the corners' setpoints of last cycle's command (with a current lag its mean)
    u_now = np.empty(4, t.dtype)
    lost_now = np.empty(4, t.dtype)
    for j in range(4):
        u_now[j] = r1[j] * (applied[j] + (held[j] - applied[j]) * t[T_LAG_START_SHARE])
        lost_now[j] = (ONE - alpha[j]) * ((b1 * zdefdot[j] + b2 * zdef[j]) + fc * u_now[j])
    # the front road history: shifted by a period, this cycle's FL, FR road last
    front = new[S_PLAN + n:]
    old_front = s[S_PLAN + n:]
    for i in range(2 * (history - 1)):
        front[i] = old_front[i + 2]
    front[2 * (history - 1)] = x[X_ROAD]
    front[2 * (history - 1) + 1] = x[X_ROAD + 1]
    count = min(int(s[S_FRONT_COUNT]) + 1, history)
    new[S_FRONT_COUNT] = F32(count)
    innovations = np.empty(2 * (horizon + preview + 1), t.dtype)
    road_innovations(t, o, front, count, x[X_ROAD + 2:X_ROAD + 4], inp[I_SPEED], innovations)
    road_now, road_plan = innovations[0:2], innovations[2:]
    x_next = np.empty(N_AUG, t.dtype)
    _mv(t, o[O_F], N_AUG, N_AUG, x, x_next)
    _mv_add(t, o[O_G], N_AUG, 4, u_now, x_next)
    _mv_add(t, o[O_GF], N_AUG, 4, lost_now, x_next)
    _mv_add(t, o[O_ROAD_INPUT], N_AUG, 2, road_now, x_next)
    zdef_next = np.empty(4, t.dtype)
    zdefdot_next = np.empty(4, t.dtype)
    _mv(t, o[O_ZDEF_ROWS], 4, N_AUG, x_next, zdef_next)
    _mv(t, o[O_ZDEFDOT_ROWS], 4, N_AUG, x_next, zdefdot_next)
    state_lag = np.empty(N_LAG, t.dtype)
    for i in range(N_AUG):
        state_lag[i] = x_next[i]
    for j in range(4):
        r1_next = tanh_f32(a1 * zdefdot_next[j] + a2 * zdef_next[j])
        state_lag[N_AUG + j] = (alpha[j] * r1_next) * (applied[j] + (held[j] - applied[j]) * t[T_LAG_DECAY])
    # the cost: with a leak isolated the accommodation's, towards the level road's by s; then
    # towards the rough road's by q
    leak = False
    for j in range(4):
        if alpha[j] < ONE:
            leak = True
    rough = rough_road_share_f32(new[S_ROAD_ROLL_MS], t[T_ROUGH_LOW2], t[T_ROUGH_WIDTH2])
    first = 1 if leak else 0  # the accommodation's cost, else the fault-free one
    H = np.empty((n, n), t.dtype)
    g_state = np.empty(n, t.dtype)
    g_lost = np.empty((n, n), t.dtype)
    sizes = (n * n, n * N_LAG, n * n, n * nr)
    g_state_m = np.empty(n * N_LAG, t.dtype)
    g_road_m = np.empty(n * nr, t.dtype)
    for part in range(4):
        base = o[O_H + 4 * first + part]
        level = o[O_H + 4 * 2 + part]
        rough_at = o[O_H + 4 * 3 + part]
        for e in range(sizes[part]):
            value = t[base + e]
            if leak:
                value = _mix(value, t[level + e], share)
            if o[D_ROUGH_COST] != 0:
                value = _mix(value, t[rough_at + e], rough)
            if part == 0:
                H[e // n, e % n] = value
            elif part == 1:
                g_state_m[e] = value
            elif part == 2:
                g_lost[e // n, e % n] = value
            else:
                g_road_m[e] = value
    _mv(g_state_m, 0, n, N_LAG, state_lag, g_state)
    _mv_add(g_road_m, 0, n, nr, road_plan, g_state)
    # the plan: last cycle's shifted by a period (its last period repeated), the intervals and the
    # leak's lost passive force re-predicted along it, a fixed number of passes
    plan = np.empty(n, t.dtype)
    for i in range(n - 4):
        plan[i] = s[S_PLAN + 4 + i]
    for j in range(4):
        plan[n - 4 + j] = s[S_PLAN + n - 4 + j]
    lost = np.zeros(n, t.dtype)
    zdef_state = np.empty(n, t.dtype)
    zdefdot_state = np.empty(n, t.dtype)
    _mv(t, o[O_ZDEF_PLAN], n, N_LAG, state_lag, zdef_state)
    _mv_add(t, o[O_ZDEF_PLAN + 3], n, nr, road_plan, zdef_state)
    _mv(t, o[O_ZDEFDOT_PLAN], n, N_LAG, state_lag, zdefdot_state)
    _mv_add(t, o[O_ZDEFDOT_PLAN + 3], n, nr, road_plan, zdefdot_state)
    zdef_plan = np.empty(n, t.dtype)
    zdefdot_plan = np.empty(n, t.dtype)
    lo = np.empty(n, t.dtype)
    hi = np.empty(n, t.dtype)
    g = np.empty(n, t.dtype)
    imax = t[T_IMAX]
    for _ in range(o[D_PASSES]):
        for i in range(n):
            zdef_plan[i] = zdef_state[i]
            zdefdot_plan[i] = zdefdot_state[i]
        _mv_add(t, o[O_ZDEF_PLAN + 1], n, n, plan, zdef_plan)
        _mv_add(t, o[O_ZDEF_PLAN + 2], n, n, lost, zdef_plan)
        _mv_add(t, o[O_ZDEFDOT_PLAN + 1], n, n, plan, zdefdot_plan)
        _mv_add(t, o[O_ZDEFDOT_PLAN + 2], n, n, lost, zdefdot_plan)
        for i in range(n):
            j = i % 4
            b = (alpha[j] * tanh_f32(a1 * zdefdot_plan[i] + a2 * zdef_plan[i])) * imax  # the setpoint's, 0..Imax
            lo[i] = min(ZERO, b)
            hi[i] = max(ZERO, b)
            lost[i] = (ONE - alpha[j]) * (b1 * zdefdot_plan[i] + b2 * zdef_plan[i])
        for i in range(n):
            acc = g_state[i]
            for k in range(n):
                acc = acc + g_lost[i, k] * lost[k]
            g[i] = acc
        plan = box_qp(H, g, lo, hi, plan, o[D_SWEEPS])
    for i in range(n):
        new[S_PLAN + i] = plan[i]
    for j in range(4):
        command = ZERO
        if alpha[j] > ZERO:
            command = (fc * plan[j]) / alpha[j]  # the MR force of the setpoint, at full authority
        out[R_COMMAND + j] = command
        new[S_ZDEFDOT + j] = zdefdot[j]
        if inp[I_FORCE_LSB] > ZERO:
            raw[j] = quantise_f32(command, inp[I_FORCE_LSB], inp[I_FORCE_MIN], inp[I_FORCE_MAX])
            new[S_COMMAND + j] = F32(raw[j]) * inp[I_FORCE_LSB]
        else:
            new[S_COMMAND + j] = command
    for i in range(N_AUG):
        out[R_X + i] = x[i]
    out[R_LEVEL_SHARE] = share
    out[R_ROUGH_SHARE] = rough
