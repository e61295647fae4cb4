"""load_camera / save_camera: dispatch on content, our JSON round trips, atomic writes, errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cameras import EARTH, MOON, PinholeCamera, RPCCamera, load_camera, lonlat_to_xyz, save_camera
from cameras.errors import CameraFileError
from cameras.rpc_io import read_rpc_text
from tests.conftest import LOCAL_DATA, data_file


def pinhole():
    return PinholeCamera.look_at(lonlat_to_xyz(3.6, 26.1, 8e4), lonlat_to_xyz(3.6, 26.1, 0.0), width=320,
                                 height=240, fov_deg=10.0, distortion=(-0.02, 0.0, 1e-4, 0.0))


def test_pinhole_json_round_trip_exact(tmp_path):
    cam = pinhole()
    path = save_camera(cam, tmp_path / "cam.json")
    d = json.loads(path.read_text())
    assert d["format"] == "lunar-satnerf/camera" and d["version"] == 1 and d["kind"] == "pinhole"
    back = load_camera(path)
    assert isinstance(back, PinholeCamera) and back.to_dict() == cam.to_dict()
    assert [p.name for p in tmp_path.iterdir()] == ["cam.json"]


def test_rpc_json_keeps_its_body_and_altitude_range(tmp_path):
    cam = read_rpc_text(data_file("cameras/rpc/rpc_IKONOS.txt"), body=EARTH).copy(altitude_range=(0.0, 60.0))
    back = load_camera(save_camera(cam, tmp_path / "rpc.json"))  # body default MOON: the file's wins
    assert isinstance(back, RPCCamera) and back.body is EARTH and back.altitude_range == (0.0, 60.0)
    assert np.array_equal(back.coeffs, cam.coeffs) and back.to_dict() == cam.to_dict()


@pytest.mark.parametrize("name,misleading", [
    ("rpc_IKONOS.txt", "camera.json"),
    ("rpc_WV2.xml", "camera.txt"),
    ("JAX_068_001_RGB.json", "camera.xml"),
])
def test_vendor_files_are_recognised_by_content(tmp_path, name, misleading):
    src = data_file(f"cameras/rpc/{name}")
    dst = tmp_path / misleading
    shutil.copy(src, dst)
    cam = load_camera(dst, body=EARTH)
    assert isinstance(cam, RPCCamera) and cam.body is EARTH


def test_variants_and_geotiff_by_content(tmp_path):
    cam = load_camera(LOCAL_DATA / "rpc_bad" / "planet_negative_lat_scale.txt")
    assert cam.lat_scale < 0 and cam.body is MOON
    path = save_camera(cam, tmp_path / "tags.tif")
    shutil.move(path, tmp_path / "image.dat")
    back = load_camera(tmp_path / "image.dat")
    assert np.array_equal(back.coeffs, cam.coeffs) and back.lat_scale == cam.lat_scale


def test_our_json_under_another_suffix(tmp_path):
    cam = pinhole()
    path = tmp_path / "cam.txt"
    path.write_text(json.dumps(cam.to_dict()))
    assert isinstance(load_camera(path), PinholeCamera)


def test_rpc_text_save_is_exact(tmp_path):
    cam = read_rpc_text(LOCAL_DATA / "rpc_bad" / "skysat_unit_scales.txt")
    back = load_camera(save_camera(cam, tmp_path / "rpc.txt"))
    assert np.array_equal(back.coeffs, cam.coeffs)


def test_isd_json_is_a_pushbroom(nac_isd_paths):
    pytest.importorskip("cameras.pushbroom")
    cam = load_camera(nac_isd_paths[0])
    assert cam.kind == "pushbroom" and (cam.width, cam.height) == (5064, 52224)


@pytest.mark.parametrize("content,message", [
    (b"", "empty file"),
    (b"\x00\x01\x02\xff\xfe binary", "binary file"),
    (b"{broken json", "corrupt JSON"),
    (b"[1, 2, 3]", "not an object"),
    (b'{"hello": "world"}', "no known camera format"),
    (b"just some text\n", "unknown camera file format"),
    (b'{"format": "lunar-satnerf/camera", "version": 1, "kind": "fisheye"}', "unknown camera kind"),
    (b'{"format": "lunar-satnerf/camera", "version": 7, "kind": "pinhole"}', "version 7"),
    (b'{"format": "lunar-satnerf/camera", "version": 1, "kind": "pinhole", "width": 4}', "lacks"),
    (b'{"format": "lunar-satnerf/camera", "version": 1, "kind": "pinhole", "width": 4, "height": 4,'
     b' "K": [[1, 0], [0, 1]], "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]}', r"\(3, 3\)"),
])
def test_unknown_or_corrupt_files_are_rejected_by_name(tmp_path, content, message):
    path = tmp_path / "mystery.cam"
    path.write_bytes(content)
    with pytest.raises(CameraFileError, match=message) as info:
        load_camera(path)
    assert "mystery.cam" in str(info.value)
    assert isinstance(info.value, ValueError)


def test_unknown_format_lists_the_accepted_ones(tmp_path):
    path = tmp_path / "x.bin"
    path.write_text("nothing here")
    with pytest.raises(CameraFileError, match="accepted formats: our camera JSON.*Sat-NeRF.*IKONOS.*GeoTIFF"):
        load_camera(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(CameraFileError, match="no such camera file"):
        load_camera(tmp_path / "nope.json")
    with pytest.raises(CameraFileError, match="directory"):
        load_camera(tmp_path)


def test_rejected_fixture_through_load_camera():
    with pytest.raises(CameraFileError, match="truncated_rpc.txt.*LINE_NUM_COEFF_4"):
        load_camera(LOCAL_DATA / "rpc_bad" / "truncated_rpc.txt")
    with pytest.raises(CameraFileError, match="RPB/IMAGE"):
        load_camera(LOCAL_DATA / "rpc_bad" / "unsupported_rpc.xml")


def test_save_refuses_what_does_not_fit_and_leaves_nothing(tmp_path):
    cam = pinhole()
    with pytest.raises(CameraFileError, match="only an RPC camera"):
        save_camera(cam, tmp_path / "cam.txt")
    with pytest.raises(CameraFileError, match="unknown suffix"):
        save_camera(cam, tmp_path / "cam.yaml")
    assert list(tmp_path.iterdir()) == []


def test_save_replaces_atomically(tmp_path):
    path = tmp_path / "cam.json"
    path.write_text("old")
    save_camera(pinhole(), path)
    assert json.loads(path.read_text())["kind"] == "pinhole"
    assert [p.name for p in tmp_path.iterdir()] == ["cam.json"]
