"""simulate(): the dataset directory of the three presets, its truth (with the shadow-fraction
layer), byte-identical reruns, the effects, the hard cases."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cameras import LocalFrame
from lunar_satnerf.dataset import load_dataset
from lunar_satnerf.errors import OutputError, SceneSpecError
from lunar_satnerf.imageio import read_image
from lunar_satnerf.scene import simulate
from lunar_satnerf.scene.terrain import up_from_height

TINY = dict(views=3, size=40)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return simulate("small", tmp_path_factory.mktemp("sim") / "small", **TINY)


@pytest.fixture(scope="module")
def large(tmp_path_factory):
    return simulate("large", tmp_path_factory.mktemp("sim") / "large", **TINY)


@pytest.fixture(scope="module")
def polar(tmp_path_factory):
    return simulate("polar", tmp_path_factory.mktemp("sim") / "polar", scattering__patches=12, **TINY)


def test_small_dataset_layout(small):
    ds = load_dataset(small)
    m = ds.manifest
    assert ds.site[:2] == (3.63, 26.13)
    assert m["bounds"] == {"east": [-2.5, 2.5], "north": [-2.5, 2.5]}
    assert m["effects"] == ["cast_shadows", "sensor_noise"] and set(m["effect_seconds"]) == set(m["effects"])
    assert len(ds.images) == 3 and m["reflectance"] == "lunar-lambert"
    for i, rec in enumerate(ds.images):
        cam = ds.load_camera(i)
        assert cam.kind == "pinhole" and (cam.width, cam.height) == (40, 40)
        raw = read_image(rec.image)
        assert raw.dtype == np.uint16 and raw.max() <= 4095 and rec.units == "DN"
        img = ds.load_image(i, check_camera=cam)
        assert np.all(np.isfinite(img)) and 0.02 < np.median(img) < 0.3     # lunar I/F
        assert rec.exposure_s > 0 and rec.shadow_mask.is_file()
        assert abs(float(rec.extra["sun_elevation_deg"])) <= 90
        # the scene centre is in view
        pix = cam.project(ds.frame.to_body([0.0, 0.0, 0.0]))
        assert cam.in_image(pix)
    for rel in ("quicklook.png", "truth/dem.tif", "truth/albedo.tif", "truth/points.ply", "altimetry/lola.csv"):
        assert (small / rel).is_file(), rel
    lo, hi = ds.altitude_range
    assert lo < -0.3 and hi > 0.2 and hi - lo < 1.5
    # 5 x 5 m, 0.75 m relief
    from dem import read_dem

    dem = read_dem(small / "truth" / "dem.tif")
    h = dem.heights
    assert float(np.nanmax(h) - np.nanmin(h)) == pytest.approx(0.75, abs=1e-5)


def test_large_truth_dem_matches_the_spec(large):
    """relief exactly 67.4 m; a lunar CRS; heights to 1 mm at lunar radius; points and LOLA agree."""
    from dem import read_dem
    from dem.grid import iau_family_code
    from dem.pointcloud import read_ply
    from dem.altimetry import read_altimetry

    ds = load_dataset(large)
    dem = read_dem(large / "truth" / "dem.tif")
    h = dem.heights.astype(np.float64)
    assert float(np.nanmax(h) - np.nanmin(h)) == pytest.approx(67.4, abs=1e-4)
    assert iau_family_code(dem.grid.crs) == 30110
    import shutil
    import subprocess

    if shutil.which("gdalinfo"):   # GDAL's own reader sees the lunar CRS
        info = subprocess.run(["gdalinfo", str(large / "truth" / "dem.tif")], capture_output=True, text=True, check=True)
        assert "Moon (2015)" in info.stdout and "Equidistant Cylindrical" in info.stdout
    # 700 x 700 m (the grid snaps outward by at most a posting)
    x0, y0, x1, y1 = dem.grid.bounds
    assert 700.0 <= x1 - x0 <= 700.0 + 2.5 * dem.grid.res[0]
    # the truth points (exact surface, body-fixed) lie on the DEM: sample it at their lon/lat
    pts, nrm = read_ply(large / "truth" / "points.ply")
    from cameras import xyz_to_lonlat

    lon, lat, hp = xyz_to_lonlat(pts)
    hs = dem.sample(lon, lat)
    ok = np.isfinite(hs)
    assert ok.mean() > 0.9
    # bilinear sampling of a smooth surface: small; at the DEM cells themselves exact (below)
    assert np.median(np.abs(hs[ok] - hp[ok])) < 0.05 * ds.gsd_m * 10
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-9)
    # each DEM cell is the height of the surface point at its lon/lat, to 1 mm: rebuild the
    # surface point from the local frame and check it lies h above the sphere
    frame = LocalFrame(ds.site[0], ds.site[1])
    glon, glat = dem.grid.lonlat()
    k = (slice(10, None, 97), slice(5, None, 89))
    enu = frame.lonlat_to_local(glon[k], glat[k], h[k])
    up = up_from_height(enu[..., 0], enu[..., 1], h[k], frame.body.radius)
    np.testing.assert_allclose(enu[..., 2], up, atol=1e-3)
    # LOLA shots (Pt_Radius in km) with LOLA's error budget against the truth DEM: each track off
    # by its radial error (1 m RMS) and, on slopes, by its geolocation shift (10 m per axis)
    shots = read_altimetry(large / "altimetry" / "lola.csv")
    assert len(shots) > 100
    d = shots.height_m - dem.sample(shots.lon, shots.lat)
    d = d[np.isfinite(d) & (np.abs(d) < 500.0)]          # without the odd noise return, km off
    med = np.median(d)
    assert abs(med) < 2.0 and 0.1 < 1.4826 * np.median(np.abs(d - med)) < 3.0


def test_large_views_are_orbital_and_converge(large):
    ds = load_dataset(large)
    dirs = []
    for i in range(len(ds.images)):
        cam = ds.load_camera(i)
        assert cam.kind == "pushbroom"
        o, d = cam.rays(np.array([[20.0, 20.0]]))
        dirs.append(d[0])
        alt = np.linalg.norm(o[0]) - 1737400.0
        assert 45e3 < alt < 55e3
    conv = [math.degrees(math.acos(np.clip(dirs[a] @ dirs[b], -1, 1))) for a in range(3) for b in range(a + 1, 3)]
    assert max(conv) > 10.0 and max(conv) < 60.0


def test_polar_floor_is_permanently_shadowed_but_visible(polar):
    ds = load_dataset(polar)
    assert ds.effects == ["cast_shadows", "secondary_illumination", "sensor_noise"]
    frame = ds.frame
    floor = [60.0, -40.0]      # centre of the 800 m crater
    from dem import read_dem

    dem = read_dem(polar / "truth" / "dem.tif")
    lon, lat, _ = frame.local_to_lonlat([floor[0], floor[1], 0.0])
    hf = float(dem.sample(lon, lat))
    p = frame.to_body([floor[0], floor[1], float(up_from_height(floor[0], floor[1], hf, frame.body.radius))])
    exposures = []
    for i, rec in enumerate(ds.images):
        assert rec.extra["sun_elevation_deg"] <= 1.5
        cam = ds.load_camera(i, true=True)
        c, r = (int(v) for v in cam.project(p))
        mask = read_image(rec.shadow_mask)
        assert mask[r, c] == 1                      # in shadow in every view
        exposures.append(rec.exposure_s)
    # the long (PSR) exposures of the odd views are much longer than the normal ones
    assert exposures[1] > 5 * max(exposures[0], exposures[2])


def test_polar_shadow_fraction_truth_layer(polar):
    """truth/shadow_fraction.tif: on the DEM grid, 1 on the permanently shadowed floor, and
    the per-view masks' verdict at every cell (counted over the views)."""
    from dem import raster_info, read_dem, read_raster

    ds = load_dataset(polar)
    path = ds.truth["shadow_fraction"]
    assert path == polar / "truth" / "shadow_fraction.tif"
    info = raster_info(path)
    assert info["dtype"] == "float32" and info["tags"]["PRODUCT"] == "shadow_fraction" and info["units"] == ("1",)
    frac, grid, _ = read_raster(path)
    dem = read_dem(polar / "truth" / "dem.tif")
    assert grid == dem.grid and np.all(np.isfinite(frac))
    n = len(ds.images)
    np.testing.assert_allclose(frac * n, np.rint(frac * n), atol=1e-5)     # a count of views
    assert frac.min() == 0.0 and frac.max() == 1.0
    # the floor and lower walls of the 800 m crater (centre 60 E, -40 N; 160 m deep, rim at 400 m)
    lon, lat = grid.lonlat()
    h = dem.heights.astype(np.float64)
    enu = ds.frame.lonlat_to_local(lon, lat, h)
    r = np.hypot(enu[..., 0] - 60.0, enu[..., 1] + 40.0)
    floor = r < 250.0
    assert floor.sum() > 50 and np.all(frac[floor] == 1.0)
    # the per-view masks agree: project each cell's surface point into each view's mask
    up = up_from_height(enu[..., 0], enu[..., 1], h, ds.frame.body.radius)
    pts = ds.frame.to_body(np.stack([enu[..., 0], enu[..., 1], up], -1).reshape(-1, 3))
    votes, seen = np.zeros(pts.shape[0]), np.zeros(pts.shape[0], bool)
    agree = []
    for i, rec in enumerate(ds.images):
        cam = ds.load_camera(i, true=True)
        mask = read_image(rec.shadow_mask)
        pix = cam.project(pts)
        inside = cam.in_image(pix)
        c, rr = pix[inside, 0].astype(int), pix[inside, 1].astype(int)
        certain = np.isin(frac.ravel()[inside], (0.0, 1.0))
        agree.append(np.mean(mask[rr, c][certain] == frac.ravel()[inside][certain]))
    # masks are 57 m pixels of whichever surface the pixel centre hits, cells are 38 m
    assert min(agree) > 0.95, agree


def test_shadow_fraction_needs_cast_shadows(tmp_path, monkeypatch):
    """Without cast_shadows the layer is neither computed nor written nor listed."""
    import lunar_satnerf.scene.shadows as shadows

    def trap(*a, **k):
        raise _Computed("shadow_fraction")

    monkeypatch.setattr(shadows, "shadow_fraction", trap)
    out = simulate("polar", tmp_path / "noshadow", views=2, size=16, effects="sensor_noise")
    ds = load_dataset(out)
    assert not (out / "truth" / "shadow_fraction.tif").exists() and "shadow_fraction" not in ds.truth
    assert ds.truth["shadow_masks"]          # the per-view masks are still written (attached shadows)
    with pytest.raises(_Computed, match="shadow_fraction"):   # and with cast_shadows it is computed
        simulate("polar", tmp_path / "shadow", views=2, size=16, effects="cast_shadows")


def test_same_seed_same_files(tmp_path, small, monkeypatch):
    """Every file byte for byte (the images' DateTime and the rasters' CREATED are the
    acquisition times, not the run's); in scene.json only the wall times differ."""
    import OpenImageIO as oiio

    from dem import raster_info

    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    again = simulate("small", tmp_path / "again", **TINY)
    files = sorted(p.relative_to(small) for p in small.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert {"truth/shadow_fraction.tif", "truth/dem.tif", "quicklook.png"} <= {str(f) for f in files}
    for rel in files:
        a, b = (small / rel).read_bytes(), (again / rel).read_bytes()
        if rel.name == "scene.json":
            ma, mb = json.loads(a), json.loads(b)
            assert set(ma.pop("effect_seconds")) == set(mb.pop("effect_seconds"))   # wall-clock timings
            assert ma == mb
        else:
            assert a == b, rel
    ds = load_dataset(small)
    for rec in ds.images:
        for path in (rec.image, rec.shadow_mask):
            inp = oiio.ImageInput.open(str(path))
            stamp = inp.spec().getattribute("DateTime")
            inp.close()
            assert stamp == rec.time.replace("-", ":").replace("T", " ").rstrip("Z"), path
    for name in ("dem", "albedo", "shadow_fraction"):
        assert raster_info(small / "truth" / f"{name}.tif")["tags"]["CREATED"] == "2024-01-01T00:00:00Z"
    other = simulate("small", tmp_path / "other", seed=1, **TINY)
    assert (other / "images" / "view_000.tif").read_bytes() != (small / "images" / "view_000.tif").read_bytes()


def test_refuses_an_existing_directory(small):
    with pytest.raises(OutputError, match="exists"):
        simulate("small", small, **TINY)


# ---- effects ------------------------------------------------------------------------------

_EFFECT_FUNCS = {
    "cast_shadows": ("lunar_satnerf.scene.shadows", "ShadowCaster"),
    "secondary_illumination": ("lunar_satnerf.scene.scattering", "FormFactors"),
    "sensor_noise": ("lunar_satnerf.scene.noise", "apply_sensor_noise"),
    "psf_blur": ("lunar_satnerf.scene.psf", "apply_psf"),
    "attitude_jitter": ("lunar_satnerf.scene.sensors", "jitter_terms"),
    "pointing_bias": ("lunar_satnerf.scene.sensors", "bias_camera"),
}


# computed only for a declared effect, besides the function above that does its main work
_EXTRA_TRAPS = {"cast_shadows": ("lunar_satnerf.scene.shadows", "shadow_fraction")}


class _Computed(RuntimeError):
    pass


@pytest.fixture
def booby_trapped(monkeypatch):
    """Every effect's function raises if it is called."""
    import importlib

    for effect, (mod, name) in _EFFECT_FUNCS.items():
        def trap(*a, _e=effect, **k):
            raise _Computed(_e)
        monkeypatch.setattr(importlib.import_module(mod), name, trap)
    for effect, (mod, name) in _EXTRA_TRAPS.items():
        def trap(*a, _e=effect, **k):
            raise _Computed(_e)
        monkeypatch.setattr(importlib.import_module(mod), name, trap)


def test_undeclared_effects_are_not_computed(tmp_path, booby_trapped):
    out = simulate("large", tmp_path / "none", views=2, size=16, effects="")
    ds = load_dataset(out)
    assert ds.effects == [] and ds.effect_seconds == {}
    assert "shadow_fraction" not in ds.truth and not (out / "truth" / "shadow_fraction.tif").exists()
    assert ds.images[0].units == "I/F" and read_image(ds.images[0].image).dtype == np.float32


@pytest.mark.parametrize("effect", sorted(_EFFECT_FUNCS))
def test_a_declared_effect_is_computed(tmp_path, booby_trapped, effect):
    # the trap proves the function above is the one that does the work
    with pytest.raises(_Computed, match=effect):
        simulate("polar", tmp_path / effect, views=2, size=16, effects=effect, scattering__patches=6)
    assert not (tmp_path / effect).exists()                 # nothing half-written is left


@pytest.mark.parametrize("bounces", [1, 2])
def test_further_bounces_only_when_declared(tmp_path, monkeypatch, bounces):
    """secondary_illumination with bounces = 1 never computes a further bounce (the default output
    is today's); with 2 it does."""
    import lunar_satnerf.scene.scattering as scattering

    calls = []
    real = scattering.multiple_bounces

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(scattering, "multiple_bounces", spy)
    out = simulate("polar", tmp_path / f"b{bounces}", views=2, size=16, effects="cast_shadows,secondary_illumination",
                   scattering__patches=6, scattering__bounces=bounces)
    assert load_dataset(out).manifest["truth"]["spec"]["scattering"]["bounces"] == bounces
    assert (len(calls) > 0) == (bounces > 1)


def test_pointing_bias_and_jitter_write_both_cameras(tmp_path):
    out = simulate("large", tmp_path / "pj", views=2, size=32, effects="pointing_bias,attitude_jitter,psf_blur")
    ds = load_dataset(out)
    assert set(ds.effect_seconds) == {"pointing_bias", "attitude_jitter", "psf_blur"}
    for i, rec in enumerate(ds.images):
        true, given = ds.load_camera(i, true=True), ds.load_camera(i)
        assert rec.true_camera is not None
        p = ds.frame.to_body([0.0, 0.0, 0.0])
        shift = np.linalg.norm(true.project(p) - given.project(p))
        assert 0.05 < shift < 30.0        # a few pixels of pointing error
        # the jittered true camera wobbles along the lines; the delivered one does not
        assert json.loads(rec.true_camera.read_text()) != json.loads(rec.camera.read_text())


def test_rpc_views(tmp_path):
    out = simulate("large", tmp_path / "rpc", views=2, size=32, effects="", views__sensor="rpc")
    ds = load_dataset(out)
    assert ds.images[0].camera.name == "view_000_rpc.txt"
    rpc, true = ds.load_camera(0), ds.load_camera(0, true=True)
    assert rpc.kind == "rpc" and true.kind == "pushbroom"
    p = ds.frame.to_body([[100.0, -50.0, 0.0], [-200.0, 150.0, 10.0]])
    np.testing.assert_allclose(rpc.project(p), true.project(p), atol=0.05)


# ---- hard cases -----------------------------------------------------------------------------

def _psr_spec(effects, sun_el=0.5):
    return {
        "preset": "polar",
        "effects": effects,
        "terrain": {"craters": {"count": 0}, "roughness": {"rms_m": 0.0}},
        "scattering": {"patches": 12},
        "views": {"size_px": 40, "explicit": [
            {"emission_deg": 0.0, "sun_elevation_deg": sun_el, "sun_azimuth_deg": 120.0},
            {"emission_deg": 20.0, "azimuth_deg": 200.0, "sun_elevation_deg": sun_el, "sun_azimuth_deg": 300.0}]},
    }


def _floor_pixels(ds, i):
    cam = ds.load_camera(i, true=True)
    e, n = np.meshgrid(np.linspace(0.0, 120.0, 7), np.linspace(-100.0, 20.0, 7))
    from dem import read_dem

    dem = read_dem(ds.root / "truth" / "dem.tif")
    lon, lat, _ = ds.frame.local_to_lonlat(np.stack([e.ravel(), n.ravel(), np.zeros(e.size)], -1))
    h = dem.sample(lon, lat)
    up = up_from_height(e.ravel(), n.ravel(), h, ds.frame.body.radius)
    pix = cam.project(ds.frame.to_body(np.stack([e.ravel(), n.ravel(), up], -1)))
    return pix.astype(int)


def test_half_degree_sun_floor_without_and_with_scattered_light(tmp_path):
    dark = load_dataset(simulate(_psr_spec(["cast_shadows"]), tmp_path / "dark"))
    lit = load_dataset(simulate(_psr_spec(["cast_shadows", "secondary_illumination"]), tmp_path / "lit"))
    for i in range(2):
        pix = _floor_pixels(dark, i)
        a, b = dark.load_image(i), lit.load_image(i)
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
        fa, fb = a[pix[:, 1], pix[:, 0]], b[pix[:, 1], pix[:, 0]]
        assert np.all(fa == 0.0)                       # exactly the (noise-free) floor of the detector
        assert np.all(fb > 0.0) and fb.max() < 0.01    # faint light scattered by the sunlit rim
        assert np.abs(a).max() > 1e-3                  # the sunlit terrain is lit in both
        mask = read_image(dark.images[i].shadow_mask)
        assert np.all(mask[pix[:, 1], pix[:, 0]] == 1)
    with_noise = load_dataset(simulate(_psr_spec(["cast_shadows", "sensor_noise"]), tmp_path / "noisy"))
    raw = read_image(with_noise.images[0].image)
    pix = _floor_pixels(with_noise, 0)
    floor = raw[pix[:, 1], pix[:, 0]].astype(float)
    bias = 32.0
    assert abs(floor.mean() - bias) < 3.0               # the noise floor: pedestal + read noise only


def test_sixty_degree_emission_views(tmp_path):
    spec = {"preset": "large", "effects": ["cast_shadows"],
            "views": {"size_px": 32, "explicit": [
                {"emission_deg": 60.0, "azimuth_deg": 90.0, "sun_elevation_deg": 30.0, "sun_azimuth_deg": 270.0},
                {"emission_deg": 60.0, "azimuth_deg": 300.0, "sun_elevation_deg": 40.0, "sun_azimuth_deg": 120.0}]}}
    ds = load_dataset(simulate(spec, tmp_path / "oblique"))
    for i in range(2):
        cam = ds.load_camera(i)
        img = ds.load_image(i)
        assert np.all(np.isfinite(img)) and (img > 0).mean() > 0.95
        o, d = cam.rays(np.array([[16.0, 16.0]]))
        up = ds.frame.to_body([0.0, 0.0, 1.0]) - ds.frame.to_body([0.0, 0.0, 0.0])
        assert math.degrees(math.acos(-d[0] @ up)) == pytest.approx(60.0, abs=1.0)


def test_a_camera_that_does_not_see_the_scene(tmp_path):
    spec = {"preset": "large", "views": {"size_px": 16, "explicit": [
        {"emission_deg": 10.0}, {"emission_deg": 5.0, "target_east_m": 5000.0}]}}
    with pytest.raises(SceneSpecError, match=r"views.explicit\[1\]: the camera does not see the scene"):
        simulate(spec, tmp_path / "blind")
    assert not (tmp_path / "blind").exists()


def test_truth_dem_is_the_spec_terrain_to_a_millimetre(large):
    """Rebuild the terrain from the spec in scene.json: the DEM file holds its heights."""
    from dem import read_dem
    from lunar_satnerf.scene.simulate import build_scene, dem_heights
    from lunar_satnerf.scene import spec_from_dict

    ds = load_dataset(large)
    spec = spec_from_dict(ds.manifest["truth"]["spec"])
    built = build_scene(spec)
    dem = read_dem(large / "truth" / "dem.tif")
    assert dem.grid == built.grid
    want = dem_heights(built.hf, built.frame, built.grid)
    np.testing.assert_allclose(dem.heights, want, atol=1e-3)
    # the two fixed-point iterations between h and (e, n) have converged
    np.testing.assert_allclose(dem_heights(built.hf, built.frame, built.grid, iterations=2), want, atol=1e-6)


def test_lambert_image_is_albedo_times_mu0(tmp_path):
    """Two routes to one pixel: the rendered I/F equals A (n . s) with n from the truth DEM."""
    from dem import read_dem

    spec = {"preset": "large", "effects": [], "reflectance": {"model": "lambert"},
            "albedo": {"variation": 0.0, "fresh_crater_contrast": 0.0, "mean": 0.1},
            "views": {"size_px": 48, "explicit": [
                {"emission_deg": 15.0, "azimuth_deg": 40.0, "sun_elevation_deg": 35.0, "sun_azimuth_deg": 250.0}]}}
    ds = load_dataset(simulate(spec, tmp_path / "lambert"))
    dem = read_dem(ds.root / "truth" / "dem.tif")
    cam = ds.load_camera(0)
    img = ds.load_image(0)
    frame = ds.frame
    s = frame.dirs_to_local(ds.images[0].sun_direction)
    rng = np.random.default_rng(0)
    e, n = rng.uniform(-250, 250, (2, 60))
    d = 0.5 * ds.gsd_m

    def mu0_at(e, n):
        def height(de, dn):
            lo, la, _ = frame.local_to_lonlat(np.stack([e + de, n + dn, np.zeros_like(e)], -1))
            return dem.sample(lo, la)
        he = (height(d, 0) - height(-d, 0)) / (2 * d)
        hn = (height(0, d) - height(0, -d)) / (2 * d)
        nrm = np.stack([-he, -hn, np.ones_like(he)], -1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        return np.maximum(nrm @ s, 0.0)

    lon, lat, _ = frame.local_to_lonlat(np.stack([e, n, np.zeros_like(e)], -1))
    h = dem.sample(lon, lat)
    up = up_from_height(e, n, h, frame.body.radius)
    pix = cam.project(frame.to_body(np.stack([e, n, up], -1)))
    c, r = pix[:, 0].astype(int), pix[:, 1].astype(int)
    got = img[r, c]
    want = 0.1 * mu0_at(e, n)
    # where the shading is uniform over a pixel footprint the nearest pixel must agree
    g = ds.gsd_m
    spread = np.ptp([mu0_at(e + a, n + b) for a, b in ((g, 0), (-g, 0), (0, g), (0, -g), (0, 0))], axis=0)
    smooth = spread < 0.04
    assert smooth.sum() > 15
    np.testing.assert_allclose(got[smooth], want[smooth], rtol=0.08, atol=0.003)
