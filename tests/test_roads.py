"""Road scenarios: T1/T2 definitions, ISO 8608 spectra, CSV round trip and CSV validation."""

import numpy as np
import pytest

from plant_sim.leak_fault import LeakFault
from plant_sim.roads import (CsvRoad, Iso8608Road, RoadError, iso8608_gd_n0, road_from_spec,
                             write_road_csv)
from plant_sim.simulation import PlantSimulation, run_open_loop

WHEELBASE_M = 3.67
SPEED_MPS = 30.0 / 3.6


def test_t1_is_an_in_phase_chirp_with_delayed_rear():
    road = road_from_spec("T1", 30.0, WHEELBASE_M, None, 0)
    t = np.arange(0.0, 21.0, 1e-4)
    z = road.heights_m(t)
    np.testing.assert_array_equal(z[:, 0], z[:, 1])  # left = right: no roll input
    delay = int(round(WHEELBASE_M / SPEED_MPS / 1e-4))
    np.testing.assert_allclose(z[delay:, 2], z[:-delay, 0], atol=2e-3)
    assert abs(z[:, 0].max() - 0.05) < 1e-4
    # frequency from zero crossings follows the linear sweep 0.5 -> 8 Hz over 20 s
    crossings = t[1:][np.diff(np.signbit(z[:, 0])) & (t[1:] < 20.0)]
    measured_hz = 1.0 / (2.0 * np.diff(crossings))
    expected_hz = 0.5 + 7.5 / 20.0 * 0.5 * (crossings[1:] + crossings[:-1])
    np.testing.assert_allclose(measured_hz, expected_hz, atol=0.05)
    assert measured_hz[-1] > 7.8
    assert abs(z[t >= 20.0, 0]).max() < 1e-9  # ends at zero and stays there


def test_t2_has_five_bumps_per_side_right_shifted_half_wheelbase():
    road = road_from_spec("T2", 30.0, WHEELBASE_M, None, 0)
    t = np.arange(0.0, 6.0, 1e-4)
    z = road.heights_m(t)
    for corner in range(4):
        starts = np.flatnonzero(np.diff((z[:, corner] > 1e-6).astype(int)) == 1)
        assert starts.size == 5
    assert abs(z[:, 0].max() - 0.05) < 1e-6
    shift = int(round(0.5 * WHEELBASE_M / SPEED_MPS / 1e-4))
    np.testing.assert_allclose(z[shift:, 1], z[:-shift, 0], atol=2e-3)
    assert np.max(np.abs(z[:, 0] - z[:, 1])) > 0.04  # the sides differ: roll is excited


@pytest.mark.parametrize("road_class", ["A", "C", "E"])
def test_iso8608_displacement_psd_matches_its_class(road_class):
    road = Iso8608Road(road_class, SPEED_MPS, WHEELBASE_M, 2000.0, seed=3)
    profile = road.left_m[road.x_m > 10.0]  # past the fade-in
    n = profile.size
    dx = road.GRID_M
    spectrum = np.fft.rfft(profile * np.hanning(n))
    psd = 2.0 * np.abs(spectrum) ** 2 * dx / (n * np.mean(np.hanning(n) ** 2))
    freq = np.fft.rfftfreq(n, dx)
    band = (freq > 0.05) & (freq < 1.0)
    gd_n0_estimate = np.mean(psd[band] * (freq[band] / 0.1) ** 2)
    assert gd_n0_estimate == pytest.approx(iso8608_gd_n0(road_class), rel=0.15)


def test_iso8608_roads_are_seeded_and_sides_independent():
    a = road_from_spec("iso8608:B", 30.0, WHEELBASE_M, 10.0, seed=1)
    b = road_from_spec("iso8608:B", 30.0, WHEELBASE_M, 10.0, seed=1)
    c = road_from_spec("iso8608:B", 30.0, WHEELBASE_M, 10.0, seed=2)
    t = np.linspace(0, 10, 2001)
    np.testing.assert_array_equal(a.heights_m(t), b.heights_m(t))
    assert np.any(a.heights_m(t) != c.heights_m(t))
    z = a.heights_m(t)
    assert abs(np.corrcoef(z[400:, 0], z[400:, 1])[0, 1]) < 0.5
    assert np.all(z[0] == 0.0)  # faded in: no step at t = 0


def test_csv_road_round_trip_reproduces_the_run(tmp_path):
    road = road_from_spec("T2", 30.0, WHEELBASE_M, None, 0)
    t = np.arange(0.0, 6.0 + 1e-9, 2.5e-4)  # the plant's half-step grid
    path = tmp_path / "t2.csv"
    write_road_csv(str(path), t, road.heights_m(t))
    csv_road = road_from_spec(f"csv:{path}", 30.0, WHEELBASE_M, None, 0)
    assert csv_road.default_duration_s == pytest.approx(6.0)
    fault = LeakFault("FL", 0.2, 1.5)
    original, _ = run_open_loop(PlantSimulation(road, 6.0, fault=fault), 1.0)
    replayed, _ = run_open_loop(PlantSimulation(csv_road, 6.0, fault=fault), 1.0)
    np.testing.assert_allclose(replayed, original, atol=1e-9 * np.abs(original).max())


def test_csv_road_is_resampled_to_the_plant_grid(tmp_path):
    path = tmp_path / "ramp.csv"
    path.write_text("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n1,0.01,0.02,0.03,0.04\n")
    road = CsvRoad(str(path))
    np.testing.assert_allclose(road.heights_m(np.array([0.25])), [[0.0025, 0.005, 0.0075, 0.01]])


@pytest.mark.parametrize("text, message", [
    ("t,zr_fl,zr_fr,zr_rl\n0,0,0,0\n1,0,0,0\n", "lacks column(s) zr_rr"),
    ("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n1,0,0,0,0\n1,0,0,0,0\n", "line 4: t is not increasing"),
    ("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n1,nan,0,0,0\n", "line 3: NaN"),
    ("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n1,abc,0,0,0\n", "line 3: not 5 numbers"),
    ("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n1,0,0,1e300,0\n", "line 3: zr_rl = 1e.300 m is beyond"),
    ("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n", "at least 2 data rows"),
    ("", "is empty"),
])
def test_bad_csv_roads_are_refused_with_the_reason(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(RoadError, match=message.replace("(", r"\(").replace(")", r"\)")):
        CsvRoad(str(path))


def test_run_longer_than_the_csv_road_is_refused(tmp_path):
    path = tmp_path / "short.csv"
    path.write_text("t,zr_fl,zr_fr,zr_rl,zr_rr\n0,0,0,0,0\n1,0,0,0,0\n")
    with pytest.raises(RoadError, match="ends at 1.0 s"):
        PlantSimulation(CsvRoad(str(path)), 2.0)


@pytest.mark.parametrize("spec", ["T3", "iso8608:F", "iso8608:", "csv:", "chirp"])
def test_unknown_roads_are_refused(spec):
    with pytest.raises(RoadError):
        road_from_spec(spec, 30.0, WHEELBASE_M, None, 0)
