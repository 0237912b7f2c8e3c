"""Road profiles z_r per corner (FL, FR, RL, RR) as functions of time, in metres.

Scenarios of the paper's section V, with the choices the paper leaves open fixed here:

T1  chirp, left and right in phase: z_r = 0.05*sin(2*pi*(f0*t + (f1 - f0)*t^2/(2*T))),
    f0 = 0.5 Hz, f1 = 8 Hz, T = 20 s (the sweep; the phase ends at 85 full turns so z_r returns to
    0 smoothly), zero afterwards. Default run: 20 s.
T2  five bumps per side, each a (1 - cos) bump 0.05 m high and 1.0 m long, 6.0 m apart (start to
    start), the first starting 4.0 m ahead of the front axle at t = 0; the right-side bumps are
    shifted by half a wheelbase, so they excite roll. Default run: 6 s.
In all speed-based roads the rear wheels see the front wheels' road delayed by wheelbase / speed.
ISO 8608: random road of class A..E, displacement PSD Gd(n) = Gd(n0)*(n/n0)^-2, n0 = 0.1 cycle/m,
    Gd(n0) = 16e-6*4^k m^3 (k = 0 for A .. 4 for E), band 0.011..2.83 cycle/m, independent left and
    right tracks, faded in over the first 5 m; seeded. Default run: 10 s.
CSV: columns ``t,zr_fl,zr_fr,zr_rl,zr_rr`` (s, m), linearly interpolated to the plant grid.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import numpy as np

from dbc.codec import KMH_TO_MPS, load_database


class RoadError(ValueError):
    """A road that cannot be built or read."""


class Road:
    """A road: heights per corner as a function of time."""

    name: str = "road"
    speed_mps: float  # the vehicle's speed over it (0: unknown, a road file)
    default_duration_s: float = 10.0
    end_time_s: float = math.inf  # the road is defined on [0, end_time_s]

    def heights_m(self, t_s: np.ndarray) -> np.ndarray:
        """Array of shape (len(t_s), 4): z_r for FL, FR, RL, RR."""
        raise NotImplementedError


def _axle_delayed(left_m, right_m, t_s, delay_s):
    """Stack FL, FR from the front functions and RL, RR as the same road ``delay_s`` later."""
    t = np.asarray(t_s, dtype=float)
    return np.stack([left_m(t), right_m(t), left_m(t - delay_s), right_m(t - delay_s)], axis=1)


@dataclass(frozen=True)
class ChirpRoad(Road):
    """Test 1: linear chirp f0..f1 over ``sweep_s``, same on left and right."""

    speed_mps: float
    wheelbase_m: float
    amplitude_m: float = 0.05
    f0_hz: float = 0.5
    f1_hz: float = 8.0
    sweep_s: float = 20.0
    name: str = "T1"
    default_duration_s: float = 20.0

    def _front(self, t):
        tc = np.clip(t, 0.0, self.sweep_s)
        phase = 2 * np.pi * (self.f0_hz * tc + (self.f1_hz - self.f0_hz) * tc**2 / (2 * self.sweep_s))
        z = self.amplitude_m * np.sin(phase)
        return np.where((t >= 0.0) & (t <= self.sweep_s), z, 0.0)

    def heights_m(self, t_s):
        return _axle_delayed(self._front, self._front, t_s, self.wheelbase_m / self.speed_mps)


@dataclass(frozen=True)
class BumpsRoad(Road):
    """Test 2: ``count`` (1 - cos) bumps per side; right side shifted by half a wheelbase."""

    speed_mps: float
    wheelbase_m: float
    height_m: float = 0.05
    length_m: float = 1.0
    spacing_m: float = 6.0
    first_m: float = 4.0
    count: int = 5
    name: str = "T2"
    default_duration_s: float = 6.0

    def _track(self, offset_m):
        def height(t):
            x = np.asarray(t) * self.speed_mps - self.first_m - offset_m
            z = np.zeros_like(x)
            for b in range(self.count):
                u = (x - b * self.spacing_m) / self.length_m
                inside = (u >= 0.0) & (u <= 1.0)
                z = z + np.where(inside, 0.5 * self.height_m * (1.0 - np.cos(2 * np.pi * u)), 0.0)
            return z
        return height

    def heights_m(self, t_s):
        return _axle_delayed(self._track(0.0), self._track(0.5 * self.wheelbase_m), t_s,
                             self.wheelbase_m / self.speed_mps)


ISO8608_CLASSES = "ABCDE"


def iso8608_gd_n0(road_class: str) -> float:
    """Geometric-mean Gd(n0) of an ISO 8608 class, m^3 (n0 = 0.1 cycle/m)."""
    return 16e-6 * 4.0 ** ISO8608_CLASSES.index(road_class)


class Iso8608Road(Road):
    """Seeded ISO 8608 random road, built by inverse FFT with random phases on a spatial grid."""

    N0_CPM = 0.1
    BAND_CPM = (0.011, 2.83)
    GRID_M = 0.02
    FADE_IN_M = 5.0

    def __init__(self, road_class: str, speed_mps: float, wheelbase_m: float, length_m: float,
                 seed: int):
        if road_class not in ISO8608_CLASSES:
            raise RoadError(f"ISO 8608 class must be one of A..E, got {road_class!r}")
        self.name = f"iso8608:{road_class}"
        self.default_duration_s = 10.0
        self.road_class = road_class
        self.speed_mps = speed_mps
        self.wheelbase_m = wheelbase_m
        rng = np.random.default_rng(seed)
        n_points = int(2 ** math.ceil(math.log2(max(length_m, 100.0) / self.GRID_M)))
        self.x_m = np.arange(n_points) * self.GRID_M
        self.left_m = self._profile(rng, n_points)
        self.right_m = self._profile(rng, n_points)

    def _profile(self, rng, n_points):
        dn = 1.0 / (n_points * self.GRID_M)
        n = np.arange(n_points // 2 + 1) * dn
        gd = np.zeros_like(n)
        band = (n >= self.BAND_CPM[0]) & (n <= self.BAND_CPM[1])
        gd[band] = iso8608_gd_n0(self.road_class) * (n[band] / self.N0_CPM) ** -2.0
        amplitude = np.sqrt(2.0 * gd * dn)  # one-sided PSD -> cosine amplitude per line
        phases = rng.uniform(0.0, 2 * np.pi, size=n.size)
        spectrum = 0.5 * n_points * amplitude * np.exp(1j * phases)
        z = np.fft.irfft(spectrum, n=n_points)
        fade = np.clip(self.x_m / self.FADE_IN_M, 0.0, 1.0)
        fade = 0.5 * (1.0 - np.cos(np.pi * fade))
        return z * fade

    def _track(self, profile):
        def height(t):
            x = np.asarray(t) * self.speed_mps
            return np.where(x >= 0.0, np.interp(x, self.x_m, profile), 0.0)
        return height

    def heights_m(self, t_s):
        return _axle_delayed(self._track(self.left_m), self._track(self.right_m), t_s,
                             self.wheelbase_m / self.speed_mps)


CSV_COLUMNS = ("t", "zr_fl", "zr_fr", "zr_rl", "zr_rr")
CSV_HEIGHT_LIMIT_M = 1000.0  # |z_r| beyond this is no road (a profile with its grade fits): 1e300 m overflowed the plant


class CsvRoad(Road):
    """Road heights per corner read from a CSV file, linearly interpolated."""

    def __init__(self, path: str):
        self.name = f"csv:{path}"
        self.speed_mps = 0.0  # a file of heights per corner: no speed
        try:
            with open(path, newline="") as handle:
                rows = list(csv.reader(handle))
        except OSError as exc:
            raise RoadError(f"cannot read road CSV {path}: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise RoadError(f"road CSV {path} is not a text file") from None
        if not rows:
            raise RoadError(f"road CSV {path} is empty")
        header = [h.strip() for h in rows[0]]
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            raise RoadError(f"road CSV {path} lacks column(s) {', '.join(missing)}; "
                            f"needs {','.join(CSV_COLUMNS)}")
        index = [header.index(c) for c in CSV_COLUMNS]
        values = np.empty((len(rows) - 1, 5))
        for line_no, row in enumerate(rows[1:], start=2):
            try:
                values[line_no - 2] = [float(row[i]) for i in index]
            except (ValueError, IndexError):
                raise RoadError(f"road CSV {path} line {line_no}: not 5 numbers") from None
        if values.shape[0] < 2:
            raise RoadError(f"road CSV {path} needs at least 2 data rows")
        bad = ~np.isfinite(values)
        if bad.any():
            line_no = int(np.argwhere(bad)[0][0]) + 2
            raise RoadError(f"road CSV {path} line {line_no}: NaN or infinite value")
        high = np.abs(values[:, 1:]) > CSV_HEIGHT_LIMIT_M
        if high.any():
            row, column = (int(i) for i in np.argwhere(high)[0])
            raise RoadError(f"road CSV {path} line {row + 2}: {CSV_COLUMNS[column + 1]} = {values[row, column + 1]:g} m "
                            f"is beyond +-{CSV_HEIGHT_LIMIT_M:g} m")
        t = values[:, 0]
        steps = np.diff(t)
        if (steps <= 0).any():
            line_no = int(np.argmax(steps <= 0)) + 3
            raise RoadError(f"road CSV {path} line {line_no}: t is not increasing")
        if t[0] > 0.0:
            raise RoadError(f"road CSV {path} starts at t = {t[0]} s; it must start at t <= 0")
        self.t_s = t
        self.z_m = values[:, 1:]
        self.end_time_s = float(t[-1])
        self.default_duration_s = float(t[-1])

    def heights_m(self, t_s):
        t = np.asarray(t_s, dtype=float)
        return np.stack([np.interp(t, self.t_s, self.z_m[:, i]) for i in range(4)], axis=1)


def write_road_csv(path: str, t_s: np.ndarray, heights_m: np.ndarray) -> None:
    """Write a road in the CSV format ``CsvRoad`` reads."""
    table = np.column_stack([t_s, heights_m])
    np.savetxt(path, table, delimiter=",", header=",".join(CSV_COLUMNS), comments="", fmt="%.12g")


def speed_limit_kmh() -> float:
    """The highest speed the bus carries: VEHICLE_SPEED.VehicleSpeed's range in the DBC (a run
    faster than that would tell the supervisor's preview the saturated speed, silently)."""
    return float(load_database().get_message_by_name("VEHICLE_SPEED").get_signal_by_name("VehicleSpeed").maximum)


def road_from_spec(spec: str, speed_kmh: float, wheelbase_m: float, duration_s: float | None,
                   seed: int) -> Road:
    """Build the road named on the command line: T1, T2, iso8608:A..E or csv:PATH."""
    if not (math.isfinite(speed_kmh) and speed_kmh > 0.0):
        raise RoadError(f"speed must be > 0 km/h, got {speed_kmh}")
    if speed_kmh > (limit_kmh := speed_limit_kmh()):
        raise RoadError(f"speed must be <= {limit_kmh:g} km/h (what VEHICLE_SPEED carries, the DBC), got {speed_kmh:g}")
    speed_mps = speed_kmh * KMH_TO_MPS
    if spec == "T1":
        return ChirpRoad(speed_mps, wheelbase_m)
    if spec == "T2":
        return BumpsRoad(speed_mps, wheelbase_m)
    kind, _, arg = spec.partition(":")
    if kind == "iso8608" and arg:
        length_m = speed_mps * (duration_s if duration_s is not None else 10.0) + wheelbase_m + 10.0
        return Iso8608Road(arg.upper(), speed_mps, wheelbase_m, length_m, seed)
    if kind == "csv" and arg:
        return CsvRoad(arg)
    raise RoadError(f"unknown road {spec!r}; expected T1, T2, iso8608:A..E or csv:PATH")
