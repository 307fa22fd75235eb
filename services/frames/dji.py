"""DJI photos: pose from EXIF GPS and the drone-dji XMP tags, and `lmuav dataset import-dji`.

DJI writes ``AbsoluteAltitude`` (and EXIF GPSAltitude) as height above mean sea level, not
above the WGS84 ellipsoid the spec's ``h`` is. The import adds the geoid undulation N of EGM96
(h = H + N), interpolated in PROJ's ``egm96_15.gtx`` 15' grid through a pyproj vgridshift
pipeline. Debian ships the grid in ``proj-data`` (/usr/share/proj); pyproj's own data
directory and $PROJ_DATA are searched too. Without the grid the import refuses to guess:
the user gives the undulation (``--geoid-undulation``, metres, e.g. from a geoid calculator
for the survey area), which is then applied as a constant.
"""

from __future__ import annotations

import math
import os
import re
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta, timezone
from functools import cache
from pathlib import Path

import exifread
from pyproj import Transformer

from lmuav.errors import UserError
from schemas.camera import CameraIntrinsics, CameraPose

GEOID_GRIDS = ("us_nga_egm96_15.tif", "egm96_15.gtx")
_XMP_TAGS = ("GimbalYawDegree", "GimbalPitchDegree", "GimbalRollDegree", "AbsoluteAltitude", "RelativeAltitude")
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


class DjiMetadataError(ValueError):
    """A photo whose metadata cannot give a pose; the message names the file and what is missing."""


@dataclass(frozen=True)
class DjiPhoto:
    path: Path
    lon: float
    lat: float
    altitude_msl_m: float
    """AbsoluteAltitude (XMP), else EXIF GPSAltitude: above mean sea level."""
    yaw: float
    pitch: float
    roll: float
    width: int
    height: int
    taken: datetime | None
    """DateTimeOriginal as written (local time of the drone, no zone)."""
    focal_35mm: float | None
    make: str
    model: str


def _ratio(value: object) -> float:
    num, den = getattr(value, "num", None), getattr(value, "den", None)
    if num is None:
        return float(str(value))
    if den == 0:
        raise ValueError("zero denominator")
    return num / den


def _dms(tag: object) -> float:
    d, m, s = (_ratio(v) for v in tag.values)  # type: ignore[attr-defined]
    return d + m / 60.0 + s / 3600.0


def read_xmp(data: bytes) -> dict[str, float]:
    """The drone-dji numeric tags of the XMP packet (attribute or element form)."""
    start = data.find(b"<x:xmpmeta")
    end = data.find(b"</x:xmpmeta>", start)
    if start < 0 or end < 0:
        return {}
    packet = data[start:end].decode("utf-8", errors="replace")
    tags: dict[str, float] = {}
    for name in _XMP_TAGS:
        m = re.search(rf'drone-dji:{name}\s*=\s*"([^"]*)"', packet) or re.search(rf"<drone-dji:{name}>([^<]*)<", packet)
        if m:
            try:
                tags[name] = float(m.group(1))
            except ValueError:
                continue
    return tags


def read_dji_photo(path: Path) -> DjiPhoto:
    """Pose and camera facts of one DJI JPEG; raises DjiMetadataError naming what is missing."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DjiMetadataError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if not data.startswith(b"\xff\xd8"):
        raise DjiMetadataError(f"{path}: not a JPEG file")
    with path.open("rb") as fh:
        try:
            exif = exifread.process_file(fh, details=False)
        except Exception as exc:  # exifread raises assorted errors on corrupt files
            raise DjiMetadataError(f"{path}: unreadable EXIF: {exc}") from exc
    need = ["GPS GPSLatitude", "GPS GPSLongitude"]
    missing = [k for k in need if k not in exif]
    if missing:
        raise DjiMetadataError(f"{path}: no EXIF GPS position ({', '.join(missing)} missing)")
    try:
        lat = _dms(exif["GPS GPSLatitude"]) * (-1 if str(exif.get("GPS GPSLatitudeRef", "N")).startswith("S") else 1)
        lon = _dms(exif["GPS GPSLongitude"]) * (-1 if str(exif.get("GPS GPSLongitudeRef", "E")).startswith("W") else 1)
    except (ValueError, AttributeError, TypeError) as exc:
        raise DjiMetadataError(f"{path}: malformed EXIF GPS position: {exc}") from exc
    xmp = read_xmp(data)
    gimbal = [k for k in ("GimbalYawDegree", "GimbalPitchDegree", "GimbalRollDegree") if k not in xmp]
    if gimbal:
        raise DjiMetadataError(f"{path}: no DJI XMP gimbal attitude ({', '.join(gimbal)} missing)")
    if "AbsoluteAltitude" in xmp:
        altitude = xmp["AbsoluteAltitude"]
    elif "GPS GPSAltitude" in exif:
        altitude = _ratio(exif["GPS GPSAltitude"].values[0]) * (-1 if str(exif.get("GPS GPSAltitudeRef", "0")) == "1" else 1)
    else:
        raise DjiMetadataError(f"{path}: no altitude (neither XMP AbsoluteAltitude nor EXIF GPSAltitude)")
    values = [lon, lat, altitude, xmp["GimbalYawDegree"], xmp["GimbalPitchDegree"], xmp["GimbalRollDegree"]]
    if not all(math.isfinite(v) for v in values):
        raise DjiMetadataError(f"{path}: pose contains NaN or infinity")
    width = _int_tag(exif, "EXIF ExifImageWidth")
    height = _int_tag(exif, "EXIF ExifImageLength")
    if not width or not height:
        raise DjiMetadataError(f"{path}: no image size in EXIF")
    taken = None
    stamp = exif.get("EXIF DateTimeOriginal") or exif.get("Image DateTime")
    if stamp is not None:
        try:
            taken = datetime.strptime(str(stamp).strip(), "%Y:%m:%d %H:%M:%S")
        except ValueError:
            taken = None
    f35 = exif.get("EXIF FocalLengthIn35mmFilm")
    return DjiPhoto(
        path=path,
        lon=lon,
        lat=lat,
        altitude_msl_m=altitude,
        yaw=xmp["GimbalYawDegree"],
        pitch=xmp["GimbalPitchDegree"],
        roll=xmp["GimbalRollDegree"],
        width=width,
        height=height,
        taken=taken,
        focal_35mm=float(_ratio(f35.values[0])) if f35 is not None and f35.values and _ratio(f35.values[0]) > 0 else None,
        make=str(exif.get("Image Make", "")).strip(),
        model=str(exif.get("Image Model", "")).strip(),
    )


def _int_tag(exif: dict, key: str) -> int | None:
    tag = exif.get(key)
    try:
        return int(tag.values[0]) if tag is not None else None
    except (ValueError, TypeError, IndexError, AttributeError):
        return None


def find_geoid_grid() -> Path | None:
    """The EGM96 grid file, searched where pyproj and the system keep PROJ data."""
    import pyproj.datadir

    dirs = [d for d in os.environ.get("PROJ_DATA", os.environ.get("PROJ_LIB", "")).split(os.pathsep) if d]
    dirs += [pyproj.datadir.get_data_dir(), pyproj.datadir.get_user_data_dir(), "/usr/share/proj", "/usr/local/share/proj"]
    for d in dirs:
        for name in GEOID_GRIDS:
            candidate = Path(d) / name
            if candidate.is_file():
                return candidate
    return None


@cache
def _geoid_transformer(grid: str) -> Transformer:
    return Transformer.from_pipeline(
        f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        f"+step +proj=vgridshift +grids={grid} +multiplier=1 +step +proj=unitconvert +xy_in=rad +xy_out=deg"
    )


@dataclass(frozen=True)
class GeoidModel:
    """MSL height -> ellipsoidal height: EGM96 from a grid, or a constant undulation the user gave."""

    grid: Path | None = None
    undulation_m: float | None = None

    @classmethod
    def choose(cls, undulation_m: float | None = None) -> GeoidModel:
        if undulation_m is not None:
            return cls(undulation_m=undulation_m)
        grid = find_geoid_grid()
        if grid is None:
            raise UserError(
                "no EGM96 geoid grid (egm96_15.gtx) found to turn DJI's above-sea-level altitude into an ellipsoidal "
                "height: install Debian's proj-data package, or pass --geoid-undulation METRES for the survey area"
            )
        return cls(grid=grid)

    def describe(self) -> str:
        if self.grid is not None:
            return f"EGM96 geoid from {self.grid}"
        return f"constant geoid undulation {self.undulation_m:+.2f} m (given by the user)"

    def ellipsoidal(self, lon: float, lat: float, h_msl: float) -> float:
        if self.grid is None:
            return h_msl + float(self.undulation_m or 0.0)
        _, _, h = _geoid_transformer(str(self.grid)).transform(lon, lat, h_msl, errcheck=True)
        if not math.isfinite(h):
            raise DjiMetadataError(f"({lon:.6f}, {lat:.6f}) lies outside the geoid grid {self.grid}")
        return float(h)


def pose_of(photo: DjiPhoto, geoid: GeoidModel) -> CameraPose:
    """DJI gimbal angles are the spec's convention already (yaw from north clockwise, pitch -90 down)."""
    return CameraPose(
        lon=photo.lon,
        lat=photo.lat,
        h=geoid.ellipsoidal(photo.lon, photo.lat, photo.altitude_msl_m),
        yaw=photo.yaw,
        pitch=photo.pitch,
        roll=photo.roll,
    )


def photo_time(photo: DjiPhoto, utc_offset_h: float) -> float | None:
    """Seconds since the epoch; DJI's DateTimeOriginal is local time, ``utc_offset_h`` says which zone."""
    if photo.taken is None:
        return None
    zone = timezone(timedelta(hours=utc_offset_h))
    return photo.taken.replace(tzinfo=zone).astimezone(UTC).timestamp()


def intrinsics_from_exif(photo: DjiPhoto) -> CameraIntrinsics:
    """An uncalibrated pinhole from the 35 mm equivalent focal length (diagonal rule), no distortion."""
    if photo.focal_35mm is None:
        raise DjiMetadataError(f"{photo.path}: no FocalLengthIn35mmFilm in EXIF; pass --camera FILE with calibrated intrinsics")
    f = photo.focal_35mm / _FULL_FRAME_DIAGONAL_MM * math.hypot(photo.width, photo.height)
    return CameraIntrinsics(width=photo.width, height=photo.height, fx=f, fy=f, cx=(photo.width - 1) / 2, cy=(photo.height - 1) / 2)


@dataclass
class ImportReport:
    imported: list[str]
    skipped: list[tuple[str, str]]
    camera: CameraIntrinsics
    camera_source: str
    geoid: str
    time_note: str


def import_dji(
    src: Path,
    out: Path,
    *,
    camera: CameraIntrinsics | None = None,
    geoid_undulation_m: float | None = None,
    utc_offset_h: float = 0.0,
    link: bool = False,
    telemetry: Path | None = None,
    led_template: str = "lmuav-x4-19",
) -> ImportReport:
    """A folder of DJI JPEGs -> an lmuav-flight dataset (dataset.json, frames/, frames.jsonl, telemetry.jsonl).

    Photos whose metadata cannot give a pose are skipped and listed with the reason; the rest go on.
    """
    import json

    if not src.is_dir():
        raise UserError(f"{src}: not a folder")
    photos = sorted(p for p in src.iterdir() if p.suffix.lower() in (".jpg", ".jpeg") and p.is_file())
    if not photos:
        raise UserError(f"{src}: no JPEG photos")
    geoid = GeoidModel.choose(geoid_undulation_m)
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not empty")
    (out / "frames").mkdir(parents=True, exist_ok=True)

    lines: list[dict] = []
    skipped: list[tuple[str, str]] = []
    size: tuple[int, int] | None = None
    first: DjiPhoto | None = None
    for path in photos:
        try:
            photo = read_dji_photo(path)
            pose = pose_of(photo, geoid)
        except (DjiMetadataError, ValueError) as exc:
            skipped.append((path.name, str(exc)))
            continue
        if size is None:
            size, first = (photo.width, photo.height), photo
        elif (photo.width, photo.height) != size:
            skipped.append((path.name, f"{path}: {photo.width}x{photo.height}, the first photo is {size[0]}x{size[1]}"))
            continue
        t = photo_time(photo, utc_offset_h)
        if t is None:
            skipped.append((path.name, f"{path}: no DateTimeOriginal in EXIF"))
            continue
        target = out / "frames" / path.name
        if link:
            target.symlink_to(path.resolve())
        else:
            shutil.copyfile(path, target)
        lines.append({"frame": f"frames/{path.name}", "t": t, "camera": pose.model_dump(mode="json")})
    if first is None or not lines:
        raise UserError(f"{src}: no photo with a usable DJI pose ({'; '.join(r for _, r in skipped[:3])})")
    if camera is None:
        camera_model, camera_source = intrinsics_from_exif(first), f"estimated from EXIF (35 mm equivalent {first.focal_35mm:g} mm), no distortion"
    else:
        camera_model, camera_source = camera, "given"
    if (camera_model.width, camera_model.height) != size:
        raise UserError(f"camera model is {camera_model.width}x{camera_model.height} but the photos are {size[0]}x{size[1]}")
    manifest = {"kind": "lmuav-flight", "version": 1, "camera": camera_model.model_dump(mode="json"), "led_template": led_template}
    (out / "dataset.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    lines.sort(key=lambda rec: rec["t"])
    (out / "frames.jsonl").write_text("".join(json.dumps(rec) + "\n" for rec in lines), encoding="utf-8")
    if telemetry is not None:
        shutil.copyfile(telemetry, out / "telemetry.jsonl")
    else:
        (out / "telemetry.jsonl").write_text("", encoding="utf-8")
    note = f"DateTimeOriginal read as UTC{utc_offset_h:+g} h"
    return ImportReport([rec["frame"] for rec in lines], skipped, camera_model, camera_source, geoid.describe(), note)
