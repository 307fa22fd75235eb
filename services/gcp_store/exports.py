"""Control points for photogrammetry software: OpenDroneMap, Metashape, Pix4D, GeoJSON (QGIS).

Coordinates come from WGS84 (EPSG:4979: lon, lat, ellipsoidal height). Projected outputs use a
UTM zone chosen with pyproj from the points' centre, or a CRS the user names; heights stay
ellipsoidal. Axis order is each format's: ODM and Metashape write easting/longitude first;
Pix4D follows the axis order of the CRS definition (as its import dialog requires: EPSG:4326 is
latitude, longitude; UTM is easting, northing); GeoJSON is longitude, latitude (RFC 7946).

Pixels: the store holds OpenCV coordinates (the top-left pixel's centre is (0, 0)). ODM reads
them that way (OpenSfM adds half a pixel when it normalises); Metashape and Pix4D measure from
the top-left corner of the image, so they get +0.5 px.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import PurePosixPath

import numpy as np
from pyproj import CRS, Transformer
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from pyproj.exceptions import CRSError

from lmuav.errors import UserError
from schemas.messages import ControlPoint, GcpObservation

FORMATS = ("odm", "metashape", "pix4d", "geojson")
CORNER_ORIGIN_PX = 0.5
"""Shift from OpenCV pixel coordinates to coordinates measured from the image's top-left corner."""


class ExportError(UserError):
    pass


@dataclass(frozen=True)
class Projection:
    crs: CRS
    header: str
    """What the first line of an ODM file says (a PROJ string for UTM, like ODM's own files)."""


def utm_for(points: Sequence[ControlPoint]) -> Projection:
    """The WGS84 UTM zone of the points' centre."""
    if not points:
        raise ExportError("no control points to export")
    lon = float(np.mean([p.lon for p in points]))
    lat = float(np.mean([p.lat for p in points]))
    infos = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    infos = [i for i in infos if i.code.startswith(("326", "327"))]
    if not infos:
        raise ExportError(f"no WGS84 UTM zone covers lon {lon:.6f}, lat {lat:.6f} (polar regions: give --crs)")
    crs = CRS.from_epsg(int(infos[0].code))
    zone = int(infos[0].code[3:])
    south = " +south" if infos[0].code.startswith("327") else ""
    return Projection(crs, f"+proj=utm +zone={zone}{south} +ellps=WGS84 +datum=WGS84 +units=m +no_defs")


def named_crs(text: str) -> Projection:
    """A CRS the user names ("EPSG:32650", a PROJ string or WKT)."""
    try:
        crs = CRS.from_user_input(text)
    except CRSError as exc:
        raise ExportError(f"--crs {text!r}: not a coordinate reference system pyproj knows ({exc})") from exc
    if crs.is_geocentric:
        raise ExportError(f"--crs {text!r}: a geocentric CRS has no easting/northing; name a projected or geographic one")
    auth = crs.to_authority()
    header = f"{auth[0]}:{auth[1]}" if auth else crs.to_proj4()
    return Projection(crs, header)


def _xy(points: Sequence[ControlPoint], proj: Projection) -> list[tuple[float, float, float]]:
    """(x, y, z) with easting/longitude first."""
    tf = Transformer.from_crs("EPSG:4326", proj.crs, always_xy=True)
    out = []
    for p in points:
        x, y = tf.transform(p.lon, p.lat)
        out.append((float(x), float(y), p.h))
    return out


def _fmt(v: float, geographic: bool) -> str:
    return f"{v:.9f}" if geographic else f"{v:.3f}"


def image_name(obs: GcpObservation, full_path: bool) -> str:
    return obs.frame if full_path else PurePosixPath(obs.frame.replace("\\", "/")).name


def _check_names(points: Sequence[ControlPoint], full_path: bool) -> None:
    seen: dict[str, str] = {}
    for p in points:
        for o in p.observations:
            name = image_name(o, full_path)
            if any(c.isspace() for c in name):
                raise ExportError(f"image name {name!r} (control point {p.gcp_id}) holds whitespace, which ODM cannot read")
            if seen.setdefault(name, o.frame) != o.frame:
                raise ExportError(
                    f"photos {seen[name]} and {o.frame} share the image name {name}; export with --image-paths"
                )


def _pixel_observations(p: ControlPoint) -> list[GcpObservation]:
    return [o for o in p.observations if o.x_px is not None and o.y_px is not None]


def odm(points: Sequence[ControlPoint], proj: Projection, full_path: bool = False) -> str:
    """OpenDroneMap gcp_list.txt: the projection, then ``geo_x geo_y geo_z im_x im_y image_name gcp_name``."""
    _check_names(points, full_path)
    geographic = proj.crs.is_geographic
    lines = [proj.header]
    for p, (x, y, z) in zip(points, _xy(points, proj), strict=True):
        for o in _pixel_observations(p):
            lines.append(
                "\t".join(
                    [_fmt(x, geographic), _fmt(y, geographic), f"{z:.3f}", f"{o.x_px:.2f}", f"{o.y_px:.2f}",
                     image_name(o, full_path), p.gcp_id]
                )
            )
    return "\n".join(lines) + "\n"


def _csv(rows: list[list[str]], comment: str | None = None) -> str:
    buf = io.StringIO()
    if comment:
        buf.write(f"# {comment}\n")
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def metashape(
    points: Sequence[ControlPoint], proj: Projection, accuracy_m: float, full_path: bool = False
) -> tuple[str, str]:
    """Metashape reference CSV (label, x, y, z, accuracy) and marker projections CSV (image, marker, x, y px)."""
    _check_names(points, full_path)
    geographic = proj.crs.is_geographic
    markers = [
        [p.gcp_id, _fmt(x, geographic), _fmt(y, geographic), f"{z:.3f}", f"{max(accuracy_m, p.spread_m):.3f}"]
        for p, (x, y, z) in zip(points, _xy(points, proj), strict=True)
    ]
    crs_name = proj.crs.to_string()
    projections = [
        [image_name(o, full_path), p.gcp_id, f"{o.x_px + CORNER_ORIGIN_PX:.2f}", f"{o.y_px + CORNER_ORIGIN_PX:.2f}"]
        for p in points
        for o in _pixel_observations(p)
    ]
    return (
        _csv([["label", "x", "y", "z", "accuracy"], *markers], f"{crs_name}, x = easting/longitude, z = ellipsoidal height (m)"),
        _csv([["image", "marker", "x", "y"], *projections], "pixels from the image's top-left corner"),
    )


def pix4d(
    points: Sequence[ControlPoint], proj: Projection, accuracy_m: float, accuracy_px: float, full_path: bool = False
) -> tuple[str, str]:
    """Pix4D GCP CSV (label, coordinates in the CRS's axis order, z, accuracy horizontal/vertical) and marks CSV."""
    _check_names(points, full_path)
    geographic = proj.crs.is_geographic
    axes = [a.direction.lower() for a in proj.crs.axis_info[:2]]
    north_first = axes[:1] == ["north"]
    gcps = []
    for p, (x, y, z) in zip(points, _xy(points, proj), strict=True):
        a, b = (y, x) if north_first else (x, y)
        acc = f"{max(accuracy_m, p.spread_m):.3f}"
        gcps.append([p.gcp_id, _fmt(a, geographic), _fmt(b, geographic), f"{z:.3f}", acc, acc])
    marks = [
        [image_name(o, full_path), p.gcp_id, f"{o.x_px + CORNER_ORIGIN_PX:.2f}", f"{o.y_px + CORNER_ORIGIN_PX:.2f}",
         f"{accuracy_px:.2f}"]
        for p in points
        for o in _pixel_observations(p)
    ]
    return _csv(gcps), _csv(marks)


def geojson(points: Sequence[ControlPoint]) -> str:
    """A FeatureCollection of points [lon, lat, h] for QGIS, with the consensus details as properties."""
    features = []
    for p in points:
        features.append(
            {
                "type": "Feature",
                "id": p.gcp_id,
                "geometry": {"type": "Point", "coordinates": [p.lon, p.lat, p.h]},
                "properties": {
                    "gcp_id": p.gcp_id,
                    "vehicle": p.vehicle,
                    "deployment_id": p.deployment_id,
                    "sequence": p.sequence,
                    "confirmed": p.confirmed,
                    "reason": p.reason,
                    "n_photos": p.n_photos,
                    "n_agree": p.n_agree,
                    "spread_m": p.spread_m,
                    "h_ellipsoidal_m": p.h,
                    "photos": [
                        {"frame": o.frame, "x_px": o.x_px, "y_px": o.y_px} for o in p.observations
                    ],
                    "outliers": [{"frame": o.frame, "reason": o.outlier_reason} for o in p.outliers],
                },
            }
        )
    return json.dumps({"type": "FeatureCollection", "features": features}, indent=1) + "\n"
