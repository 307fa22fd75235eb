"""DJI import: EXIF GPS + XMP gimbal pose, EGM96 heights, bad photos skipped with reasons, the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lmuav.cli import app
from lmuav.datasets import FlightDataset
from services.frames.dji import GeoidModel, find_geoid_grid, import_dji, pose_of, read_dji_photo
from services.frames.sources import DjiFolderSource


@pytest.fixture
def dji_dir(shared_dir: Path) -> Path:
    return shared_dir / "data" / "aerial" / "dji"


def test_pose_from_exif_and_xmp(dji_dir: Path) -> None:
    photo = read_dji_photo(dji_dir / "DJI_0010.JPG")
    assert photo.lat == pytest.approx(53 + 55 / 60 + 4223 / 500 / 3600)
    assert photo.lon == pytest.approx(27 + 34 / 60 + 7089 / 200 / 3600)
    assert (photo.yaw, photo.pitch, photo.roll, photo.altitude_msl_m) == (37.1, -89.9, 0.0, 336.66)
    assert (photo.width, photo.height, photo.model) == (4000, 2250, "FC220")


@pytest.mark.skipif(find_geoid_grid() is None, reason="no EGM96 grid (Debian package proj-data, in the Makefile's DEB_PACKAGES)")
def test_egm96_undulation_over_minsk(dji_dir: Path) -> None:
    photo = read_dji_photo(dji_dir / "DJI_0022.JPG")
    pose = pose_of(photo, GeoidModel.choose())
    # EGM96 puts the geoid ~23.3 m above the ellipsoid over Minsk
    assert pose.h - photo.altitude_msl_m == pytest.approx(23.3, abs=0.5)
    assert (pose.yaw, pose.pitch) == (126.2, -76.9)
    constant = pose_of(photo, GeoidModel.choose(undulation_m=20.0))
    assert constant.h == pytest.approx(photo.altitude_msl_m + 20.0)


def test_import_writes_a_spec_dataset_and_skips_bad_photos(dji_dir: Path, tmp_path: Path) -> None:
    src = tmp_path / "photos"
    src.mkdir()
    for name in ("DJI_0010.JPG", "DJI_0022.JPG"):
        shutil.copy(dji_dir / name, src / name)
    data = (dji_dir / "DJI_0010.JPG").read_bytes()
    start, end = data.find(b"<x:xmpmeta"), data.find(b"</x:xmpmeta>") + 12
    (src / "NO_XMP.JPG").write_bytes(data[:start] + b" " * (end - start) + data[end:])
    (src / "TRUNC.JPG").write_bytes(data[:2000])
    (src / "EMPTY.JPG").write_bytes(b"")
    out = tmp_path / "ds"
    result = CliRunner().invoke(app, ["dataset", "import-dji", str(src), str(out), "--geoid-undulation", "23.3", "--utc-offset", "3"])
    assert result.exit_code == 0, result.output
    assert "2 photos" in result.output and "constant geoid undulation +23.30 m" in result.output
    assert "NO_XMP.JPG" in result.output and "GimbalYawDegree" in result.output
    assert "TRUNC.JPG" in result.output and "EMPTY.JPG" in result.output
    ds = FlightDataset.load(out)
    assert [f.frame for f in ds.frames] == ["frames/DJI_0010.JPG", "frames/DJI_0022.JPG"]
    assert ds.frames[0].t == 1522075301.0  # 2018-03-26 17:41:41 at UTC+3 = 14:41:41 UTC
    assert ds.manifest.camera.width == 4000 and ds.manifest.camera.fx == pytest.approx(2757.9, abs=0.5)
    assert ds.frames[0].camera.h == pytest.approx(336.66 + 23.3)
    assert ds.telemetry == []


def test_import_errors_are_one_line(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["dataset", "import-dji", str(tmp_path / "missing"), str(tmp_path / "o")])
    assert result.exit_code != 0 and "not a folder" in str(result.exception)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(Exception, match="no JPEG photos"):
        import_dji(empty, tmp_path / "o2")


def test_dji_folder_source_yields_frames_and_errors(dji_dir: Path, tmp_path: Path) -> None:
    shutil.copy(dji_dir / "DJI_0010.JPG", tmp_path / "A.JPG")
    (tmp_path / "B.JPG").write_bytes((dji_dir / "DJI_0010.JPG").read_bytes()[:-5000])
    items = list(DjiFolderSource(tmp_path, geoid_undulation_m=23.3))
    assert items[0].frame is not None and items[0].frame.pose.pitch == -89.9 and items[0].frame.camera.width == 4000
    assert items[1].frame is None and "truncated JPEG" in items[1].error
    json.dumps(items[1].error)
