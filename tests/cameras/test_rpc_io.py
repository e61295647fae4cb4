"""RPC files: real vendor files, Planet / SkySat variants, exact round trips, rejected files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cameras import EARTH, RPCCamera
from cameras.errors import CameraError, CameraFileError
from cameras.rpc_io import (
    read_rpc_geotiff,
    read_rpc_text,
    read_rpc_xml,
    read_satnerf_json,
    rpc_to_gdal_metadata,
    write_rpc_geotiff,
    write_rpc_text,
)
from tests.conftest import LOCAL_DATA, data_file

BAD = LOCAL_DATA / "rpc_bad"


def ikonos():
    return read_rpc_text(data_file("cameras/rpc/rpc_IKONOS.txt"), body=EARTH)


def same_camera(a: RPCCamera, b: RPCCamera) -> bool:
    da, db = a.to_dict(), b.to_dict()
    return da == db and np.array_equal(a.coeffs, b.coeffs)


def test_ikonos_text_values():
    cam = ikonos()
    assert (cam.line_off, cam.samp_off, cam.lat_off, cam.lon_off, cam.height_off) == (5124.0, 6334.0, -34.903, -56.1722, 28.0)
    assert (cam.line_scale, cam.lat_scale, cam.height_scale) == (5124.0, 0.0661, 82.0)
    assert cam.coeffs[0, 1] == 1.221942364020734 and cam.coeffs[3, 19] == 1.929684859424581e-09
    assert cam.err_bias == 3.31 and cam.err_rand == 0.5
    assert cam.altitude_range == (28.0 - 82.0, 28.0 + 82.0)


def test_worldview_xml_values_and_size():
    cam = read_rpc_xml(data_file("cameras/rpc/rpc_WV2.xml"), body=EARTH)
    assert (cam.width, cam.height) == (28244, 20289)
    assert (cam.line_off, cam.samp_off, cam.height_scale) == (10108.0, 14104.0, 501.0)
    assert cam.coeffs[0, 2] == -9.314605e-01 and cam.coeffs[3, 11] == 1.714795e-06


def test_satnerf_json_values():
    path = data_file("cameras/rpc/JAX_068_001_RGB.json")
    cam = read_satnerf_json(path, body=EARTH)
    d = json.loads(Path(path).read_text())
    assert (cam.width, cam.height) == (746, 815)
    assert cam.altitude_range == (-27.0, 30.0)  # min_alt / max_alt, not the normalisation range
    assert cam.line_off == d["rpc"]["row_offset"] and cam.lon_scale == d["rpc"]["lon_scale"]
    assert cam.coeffs[2].tolist() == d["rpc"]["col_num"]


@pytest.mark.parametrize("variant", ["planet_negative_lat_scale.txt", "skysat_unit_scales.txt"])
def test_planet_and_skysat_variants_are_the_same_camera(variant):
    ref = ikonos()
    cam = read_rpc_text(BAD / variant, body=EARTH)
    if "planet" in variant:
        assert cam.lat_scale == -ref.lat_scale
    else:
        assert cam.lat_scale == cam.lon_scale == 1.0
    rng = np.random.default_rng(0)
    lon = ref.lon_off + rng.uniform(-1, 1, 300) * ref.lon_scale
    lat = ref.lat_off + rng.uniform(-1, 1, 300) * ref.lat_scale
    h = ref.height_off + rng.uniform(-1, 1, 300) * ref.height_scale
    pix = ref.project_lonlat(lon, lat, h)
    np.testing.assert_allclose(cam.project_lonlat(lon, lat, h), pix, atol=1e-6)
    lo, la, ok = cam.localize(pix, h, return_converged=True)
    assert ok.all()
    np.testing.assert_allclose(lo, lon, atol=1e-9)
    np.testing.assert_allclose(la, lat, atol=1e-9)


def test_gdal_agrees_on_the_negative_scale_variant():
    from rasterio.rpc import RPC
    from rasterio.transform import RPCTransformer, TransformDirection

    cam = read_rpc_text(BAD / "planet_negative_lat_scale.txt", body=EARTH)
    lon, lat, h = np.array([-56.18, -56.15]), np.array([-34.92, -34.88]), np.array([0.0, 50.0])
    with RPCTransformer(RPC.from_gdal(rpc_to_gdal_metadata(cam))) as tr:
        c, r = tr._transform(lon, lat, h, transform_direction=TransformDirection.reverse)
    np.testing.assert_allclose(cam.project_lonlat(lon, lat, h), np.column_stack([c, r]), atol=1e-6)


@pytest.mark.parametrize("name,message", [
    ("truncated_rpc.txt", "LINE_NUM_COEFF_4"),
    ("zero_scale_rpc.txt", "lat_scale must be non-zero"),
    ("unsupported_rpc.xml", "RPB/IMAGE"),
])
def test_rejected_files_name_the_file_and_the_problem(name, message):
    reader = read_rpc_xml if name.endswith(".xml") else read_rpc_text
    with pytest.raises(CameraFileError, match=message) as info:
        reader(BAD / name)
    assert name in str(info.value)


def test_text_round_trip_is_exact(tmp_path):
    for cam in (ikonos(), read_rpc_text(BAD / "skysat_unit_scales.txt", body=EARTH)):
        path = write_rpc_text(cam, tmp_path / "rpc.txt")
        back = read_rpc_text(path, body=EARTH, width=cam.width, height=cam.height)
        assert same_camera(back, cam)
    assert [p.name for p in tmp_path.iterdir()] == ["rpc.txt"]  # no temporary left behind


def test_geotiff_round_trip_is_exact_and_gdal_reads_it(tmp_path):
    import rasterio
    from rasterio.transform import RPCTransformer, TransformDirection

    cam = read_rpc_xml(data_file("cameras/rpc/rpc_WV2.xml"), body=EARTH)
    path = write_rpc_geotiff(cam, tmp_path / "img.tif")
    assert path.stat().st_size < 200_000  # sparse: no pixel data for a 28244 x 20289 image
    back = read_rpc_geotiff(path, body=EARTH)
    assert same_camera(back, cam)
    with rasterio.open(path) as src:
        rpcs = src.rpcs
    with RPCTransformer(rpcs) as tr:
        c, r = tr._transform(np.array([-0.33]), np.array([45.65]), np.array([100.0]),
                             transform_direction=TransformDirection.reverse)
    np.testing.assert_allclose(cam.project_lonlat(-0.33, 45.65, 100.0), [c[0], r[0]], atol=1e-6)


def test_geotiff_with_pixels(tmp_path):
    c = np.zeros((4, 20))
    c[0, 2] = c[2, 1] = c[1, 0] = c[3, 0] = 1.0
    cam = RPCCamera(c, line_off=1.5, samp_off=2.5, lat_off=0.1, lon_off=0.2, height_off=0.0, line_scale=2.0,
                    samp_scale=3.0, lat_scale=0.01, lon_scale=0.01, height_scale=10.0, width=6, height=4)
    img = np.arange(24, dtype=np.uint16).reshape(4, 6)
    path = write_rpc_geotiff(cam, tmp_path / "small.tif", image=img)
    import rasterio

    with rasterio.open(path) as src:
        assert np.array_equal(src.read(1), img)
    assert same_camera(read_rpc_geotiff(path), cam)
    with pytest.raises(CameraError, match=r"\(bands, 4, 6\)"):
        write_rpc_geotiff(cam, tmp_path / "bad.tif", image=np.zeros((3, 3)))


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_geotiff_without_rpc_is_rejected(tmp_path):
    import rasterio

    path = tmp_path / "plain.tif"
    with rasterio.open(path, "w", driver="GTiff", width=2, height=2, count=1, dtype="uint8") as dst:
        dst.write(np.zeros((1, 2, 2), np.uint8))
    with pytest.raises(CameraFileError, match="no RPC metadata"):
        read_rpc_geotiff(path)


def test_satnerf_rejections(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"rpc": {"row_num": [0.0] * 20}}))
    with pytest.raises(CameraFileError, match="lacks"):
        read_satnerf_json(path)
    path.write_text("{not json")
    with pytest.raises(CameraFileError, match="not valid JSON"):
        read_satnerf_json(path)


finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e300, max_value=1e300)
nonzero = finite.filter(lambda v: v != 0.0)


@settings(max_examples=25, deadline=None)
@given(coeffs=st.lists(finite, min_size=80, max_size=80), offs=st.lists(finite, min_size=5, max_size=5),
       scales=st.lists(nonzero, min_size=5, max_size=5))
def test_text_and_json_round_trips_are_bit_exact(tmp_path_factory, coeffs, offs, scales):
    from cameras import load_camera, save_camera

    c = np.array(coeffs).reshape(4, 20)
    c[[1, 3], 0] = 1.0
    names = ("line", "samp", "lat", "lon", "height")
    kw = {f"{n}_off": v for n, v in zip(names, offs)} | {f"{n}_scale": v for n, v in zip(names, scales)}
    cam = RPCCamera(c, width=10, height=10, altitude_range=(-1.0, 1.0), **kw)
    d = tmp_path_factory.mktemp("rt")
    back = read_rpc_text(write_rpc_text(cam, d / "r.txt"), width=10, height=10, altitude_range=(-1.0, 1.0))
    assert same_camera(back, cam)
    assert same_camera(load_camera(save_camera(cam, d / "r.json")), cam)
