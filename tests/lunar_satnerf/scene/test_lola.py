"""LOLA-like shots: the five-spot pattern, spacing, the orbit's tracks, LOLA's error budget
(geolocation, radial, range noise, outliers), and the PDS RDR CSV."""

from __future__ import annotations

import numpy as np
import pytest

from cameras import LocalFrame
from dem.altimetry import read_altimetry, write_lola_csv
from lunar_satnerf.scene.lola import pass_heading_deg, pass_spacing_m, simulate_altimetry, track_lines
from lunar_satnerf.scene.spec import AltimetrySpec
from lunar_satnerf.scene.terrain import TerrainHeights


@pytest.fixture
def terrain():
    n, dx = 161, 5.0
    e0 = -400.0
    ee, nn = np.meshgrid(e0 + dx * np.arange(n), e0 + dx * np.arange(n))
    return TerrainHeights(10.0 * np.sin(ee / 60.0) * np.cos(nn / 90.0) - 20.0, e0, e0, dx), LocalFrame(3.5, 26.0)


def test_shots_follow_the_tracks_and_the_surface(terrain, tmp_path):
    hf, frame = terrain
    bounds = (-350.0, 350.0, -350.0, 350.0)
    spec = AltimetrySpec(tracks=3, noise_m=0.0, bias_m=0.0, geolocation_m=0.0, radial_error_m=0.0, outlier_rate=0.0)
    shots = simulate_altimetry(spec, hf, frame, bounds, np.random.default_rng(0))
    assert len(shots) > 50
    assert set(np.unique(shots.spot)) == {1, 2, 3, 4, 5} and set(np.unique(shots.track)) == {1, 2, 3}
    # noise-free shots lie on the terrain: their height equals h at their (e, n)
    enu = frame.lonlat_to_local(shots.lon, shots.lat, shots.height_m)
    np.testing.assert_allclose(shots.height_m, hf.height(enu[:, 0], enu[:, 1]), atol=1e-6)
    inside = (np.abs(enu[:, 0]) <= 350.0 + 1e-6) & (np.abs(enu[:, 1]) <= 350.0 + 1e-6)
    assert inside.all()
    # 57 m between shots along track (28 Hz), the five spots within ~25 m of the centre spot
    t1 = (shots.track == 1) & (shots.spot == 1)
    p = enu[t1][:, :2]
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    np.testing.assert_allclose(step, 57.0, atol=1e-6)
    # round trip through the PDS RDR CSV (Pt_Radius in km)
    path = write_lola_csv(tmp_path / "lola.csv", shots)
    header = path.read_text().splitlines()[0]
    assert "Pt_Longitude" in header and "Pt_Latitude" in header and "Pt_Radius" in header
    back = read_altimetry(path)
    np.testing.assert_allclose(back.height_m, shots.height_m, atol=2e-4)


def test_noise_and_bias(terrain):
    hf, frame = terrain
    bounds = (-350.0, 350.0, -350.0, 350.0)
    clean = simulate_altimetry(AltimetrySpec(noise_m=0.0, outlier_rate=0.0), hf, frame, bounds, np.random.default_rng(1))
    noisy = simulate_altimetry(AltimetrySpec(noise_m=0.1, bias_m=0.5, outlier_rate=0.0), hf, frame, bounds,
                               np.random.default_rng(1))
    assert len(clean) == len(noisy) > 100
    d = noisy.height_m - clean.height_m
    assert d.mean() == pytest.approx(0.5, abs=0.02)
    assert d.std() == pytest.approx(0.1, rel=0.15)


# ---- the orbit's tracks and LOLA's error budget ---------------------------------------------------

def _plane(a: float, b: float, n: int = 401, dx: float = 10.0):
    e0 = -0.5 * (n - 1) * dx
    ee, nn = np.meshgrid(e0 + dx * np.arange(n), e0 + dx * np.arange(n))
    return TerrainHeights(a * ee + b * nn - 1900.0, e0, e0, dx)


def _ideal(**kw):
    base = dict(noise_m=0.0, geolocation_m=0.0, radial_error_m=0.0, outlier_rate=0.0)
    return AltimetrySpec(**{**base, **kw})


def test_orbit_tracks_are_spaced_and_headed_as_the_orbit_dictates():
    """A polar orbit's passes at 26 N: north-south, both directions 2 pi R cos(lat) / N apart
    along the parallel; an 88 deg orbit's cross at +-2.2 deg; near the pole they converge."""
    frame = LocalFrame(3.5, 26.0)
    bounds = (-1500.0, 1500.0, -1500.0, 1500.0)
    spacing = pass_spacing_m(26.0, 30000, frame.body.radius)
    assert spacing == pytest.approx(2 * np.pi * frame.body.radius * np.cos(np.radians(26.0)) / 30000)
    counts = []
    for seed in range(20):
        lines = track_lines(_ideal(), frame, bounds, np.random.default_rng(seed))
        dirs = np.array([d for _, d in lines])
        # i = 90: north-south (the meridians converge by 4e-4 rad over the 3 km at 26 N)
        np.testing.assert_allclose(np.abs(dirs[:, 1]), 1.0, atol=1e-6)
        xs = np.array([p[0] for p, _ in lines])
        counts.append(int(((xs >= -1500) & (xs <= 1500)).sum()))
    # two directions, each one pass per `spacing` along the parallel
    assert np.mean(counts) == pytest.approx(2 * 3000.0 / spacing, rel=0.1)
    psi = pass_heading_deg(26.0, 88.0)
    lines = track_lines(_ideal(inclination_deg=88.0), frame, bounds, np.random.default_rng(0))
    az = np.array([np.degrees(np.arctan2(d[0], d[1])) % 180.0 for _, d in lines])
    x = np.array([p[0] for p, _ in lines])
    up = az < 90.0                      # ascending passes; the others descend
    # at the site's meridian exactly the orbit's heading (elsewhere meridian convergence, 0.03 deg)
    assert az[up][np.argmin(np.abs(x[up]))] == pytest.approx(psi, abs=0.01)
    assert az[~up][np.argmin(np.abs(x[~up]))] == pytest.approx(180.0 - psi, abs=0.01)
    polar = LocalFrame(45.0, -89.5)
    lines = track_lines(_ideal(orbits=250), polar, (-1000.0, 1000.0, -1000.0, 1000.0), np.random.default_rng(0))
    tilt = [float(np.degrees(np.arctan2(d[0], d[1]))) % 180.0 for _, d in lines]
    tilt = [t - 180.0 if t > 90.0 else t for t in tilt]
    assert len(lines) >= 6 and np.ptp(tilt) > 3.0          # meridians converge toward the pole 15 km away
    assert track_lines(_ideal(inclination_deg=80.0), polar, bounds, np.random.default_rng(0)) == []


def test_geolocation_error_shifts_each_track_and_shows_on_slopes():
    """On a plane h = a e + b n, a track shifted by (de, dn) records heights off by -(a de + b dn),
    one constant per track; across tracks its spread is |grad h| * sigma."""
    a, b = 0.2, -0.1
    hf, frame = _plane(a, b), LocalFrame(3.5, 26.0)
    bounds = (-1500.0, 1500.0, -1500.0, 1500.0)
    spec = _ideal(geolocation_m=15.0, orbits=300000)
    shots = simulate_altimetry(spec, hf, frame, bounds, np.random.default_rng(3))
    enu = frame.lonlat_to_local(shots.lon, shots.lat, shots.height_m)
    d = shots.height_m - hf.height(enu[:, 0], enu[:, 1])
    per_track = []
    for t in np.unique(shots.track):
        dt = d[shots.track == t]
        assert np.ptp(dt) < 1e-3 * max(1.0, abs(dt).max())       # one shift per track
        per_track.append(dt[0])
    assert len(per_track) > 40
    assert np.std(per_track) == pytest.approx(np.hypot(a, b) * 15.0, rel=0.25)
    # the recorded positions themselves are off by ~15 m per axis, not the heights on flat ground
    flat = simulate_altimetry(spec, _plane(0.0, 0.0), frame, bounds, np.random.default_rng(3))
    np.testing.assert_allclose(flat.height_m, -1900.0, atol=1e-6)


def test_radial_error_noise_and_outliers():
    """Flat ground: each track offset by its radial error (sigma 1 m), shots by range noise, and a
    share of the shots kilometres off (flag 0, as the editor missed them)."""
    hf, frame = _plane(0.0, 0.0), LocalFrame(3.5, 26.0)
    bounds = (-1500.0, 1500.0, -1500.0, 1500.0)
    spec = _ideal(radial_error_m=1.0, noise_m=0.1, orbits=300000, outlier_rate=0.01)
    shots = simulate_altimetry(spec, hf, frame, bounds, np.random.default_rng(5))
    d = shots.height_m + 1900.0
    far = np.abs(d) > 500.0
    assert far.mean() == pytest.approx(0.01, rel=0.3)
    assert np.all((np.abs(d[far]) >= 1000.0) & (np.abs(d[far]) <= 5000.0)) and np.all(shots.flag == 0)
    med = np.array([np.median(d[(shots.track == t) & ~far]) for t in np.unique(shots.track)])
    assert len(med) > 40 and np.std(med) == pytest.approx(1.0, rel=0.25)
    within = np.concatenate([d[(shots.track == t) & ~far] - m for t, m in zip(np.unique(shots.track), med)])
    assert np.std(within) == pytest.approx(0.1, rel=0.15)


def test_presets_use_lolas_error_budget():
    """`large` and `polar` fly LOLA as it is (the orbit's passes, its errors); `small` is a
    laboratory scene with ideal, scaled-down shots."""
    from lunar_satnerf.scene import preset

    for name in ("large", "polar"):
        alt = preset(name).altimetry
        assert alt.tracks is None and alt.geolocation_m == 10.0 and alt.radial_error_m == 1.0
        assert alt.outlier_rate > 0 and alt.along_track_m == 57.0 and alt.spot_offset_m == 25.0
    small = preset("small").altimetry
    assert small.tracks == 4 and small.geolocation_m == small.radial_error_m == small.outlier_rate == 0.0
