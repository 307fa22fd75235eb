"""Coarse localisation: project the LED array's extent around the prior and grow it by the uncertainty.

The prior position (WGS84) goes to the ENU frame at the camera (lmuav.geometry, pyproj); the
array's footprint -- the template LEDs turned by the target's heading, or a circle of the array's
radius when the heading is unknown -- is widened by k sigma of the combined position error in
every horizontal direction and up/down, and the camera is turned by +-k sigma of the attitude
error about each of its axes. The ROI is the pixel bounding box of all those projections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from lmuav.geometry import body_to_enu, camera_matrix, geodetic_to_enu, pose_rotation, undistort_pixels
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.led_template import LedTemplate
from schemas.messages import TargetTelemetry

_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 16, endpoint=False)), np.sin(np.linspace(0, 2 * np.pi, 16, endpoint=False))], axis=1)
_DIRECTIONS8 = _CIRCLE[::2]


@dataclass(frozen=True)
class Uncertainty:
    """One-sigma errors that the ROI has to cover."""

    horizontal_m: float
    vertical_m: float
    attitude_deg: float
    k: float = 3.0


@dataclass(frozen=True)
class RoiGeometry:
    box: tuple[float, float, float, float]
    """x0, y0, x1, y1 clipped to the image (x1, y1 exclusive)."""
    center_px: tuple[float, float]
    range_m: float
    px_per_m: float
    spacing_px: float
    """Smallest LED spacing in pixels, seen face on."""
    min_spacing_px: float
    """Smallest LED spacing after foreshortening by the viewing angle."""
    array_radius_px: float
    sigma_px: tuple[float, float]
    """One-sigma uncertainty of the centre in x and y: the unclipped box's half size beyond the array, over k."""
    leds_offset_px: np.ndarray | None = None
    """(N, 2) the template's LEDs projected with the prior's heading (heading 0 when it has none), as pixel
    offsets from ``center_px``: the array's shape in this photo, up to the prior's position error."""


class OutsideImage(ValueError):
    """The prior's ROI does not reach into the image (or lies behind the camera)."""


def _axis_rotation(axis: int, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    rot = np.eye(3)
    rot[i, i], rot[i, j], rot[j, i], rot[j, j] = c, -s, s, c
    return rot


@lru_cache(maxsize=32)
def _normalised_bounds(camera_json: str) -> tuple[float, float, float, float]:
    """The undistorted (x/z, y/z) box that covers the image, widened by a quarter each way.

    Points beyond it are clamped before distortion: the polynomial model folds back far outside
    the calibrated field and would put far-away points inside the image.
    """
    camera = CameraIntrinsics.model_validate_json(camera_json)
    w, h = camera.width, camera.height
    border = np.array([[x, y] for x in np.linspace(0, w - 1, 9) for y in (0, h - 1)] + [[x, y] for y in np.linspace(0, h - 1, 9) for x in (0, w - 1)])
    norm = undistort_pixels(border, camera)
    x0, y0 = norm.min(axis=0)
    x1, y1 = norm.max(axis=0)
    pad_x, pad_y = 0.25 * (x1 - x0), 0.25 * (y1 - y0)
    return float(x0 - pad_x), float(y0 - pad_y), float(x1 + pad_x), float(y1 + pad_y)


def _project_camera_points(cam: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Camera-frame points with z > 0 -> distorted pixels, clamped to the image's field first."""
    x0, y0, x1, y1 = _normalised_bounds(camera.model_dump_json())
    norm = cam[:, :2] / cam[:, 2:3]
    norm[:, 0] = np.clip(norm[:, 0], x0, x1)
    norm[:, 1] = np.clip(norm[:, 1], y0, y1)
    obj = np.column_stack([norm, np.ones(len(norm))]).reshape(-1, 1, 3)
    px, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), camera_matrix(camera), np.asarray(camera.dist, float))
    return px.reshape(-1, 2)


@dataclass(frozen=True)
class TemplateShape:
    """What the projection and the spot detector read of a template, worked out once per template object."""

    leds_body_m: np.ndarray
    """(N, 2) LED positions plus the lever arm's horizontal part: body-frame offsets from the antenna."""
    leds_z_m: float
    """The LEDs' height above the antenna (LED height plus the lever arm's vertical part)."""
    lever_m: np.ndarray
    hull: np.ndarray
    """Indices of the LEDs on the convex hull of ``leds_body_m`` (a turn about the up axis keeps it)."""
    circle_radius_m: float
    """The array's reach from the antenna when the heading is unknown."""
    extent_radius_m: float
    spacing_m: float
    """Smallest LED spacing in metres."""
    hub_fraction: float
    """The innermost LED's distance from the array's centre over the extent radius."""


_SHAPES: dict[int, tuple[LedTemplate, TemplateShape]] = {}


def template_shape(template: LedTemplate) -> TemplateShape:
    """The template's ``TemplateShape``, cached by object (templates are not modified while in use)."""
    known = _SHAPES.get(id(template))
    if known is not None and known[0] is template:
        return known[1]
    lever = np.asarray(template.lever_arm_m, float)
    xy = template.xy_m()
    leds = xy + lever[:2]
    extent = template.extent_radius_m()
    shape = TemplateShape(
        leds_body_m=leds,
        leds_z_m=template.led_height_m + lever[2],
        lever_m=lever,
        hull=cv2.convexHull(leds.astype(np.float32), returnPoints=False).ravel(),
        circle_radius_m=extent + float(np.hypot(lever[0], lever[1])),
        extent_radius_m=extent,
        spacing_m=template.min_spacing_units() * template.unit_m,
        hub_fraction=float(np.linalg.norm(xy, axis=1).min() / extent) if extent > 0 else 0.0,
    )
    if len(_SHAPES) >= 16:
        _SHAPES.clear()
    _SHAPES[id(template)] = (template, shape)
    return shape


def array_footprint_enu(shape: TemplateShape, yaw_deg: float | None) -> np.ndarray:
    """ENU offsets (metres) from the GNSS antenna that the array can occupy."""
    if yaw_deg is not None:
        return body_to_enu(shape.leds_body_m, yaw_deg, z_body=shape.leds_z_m)
    return np.column_stack([_CIRCLE * shape.circle_radius_m, np.full(len(_CIRCLE), shape.leds_z_m)])


@lru_cache(maxsize=8)
def _attitude_turns(angle_rad: float) -> tuple[np.ndarray, ...]:
    """No turn, then the camera turned by -angle and +angle about each of its axes."""
    return (np.eye(3), *(_axis_rotation(axis, sign * angle_rad) for axis in range(3) for sign in (-1.0, 1.0)))


def project_roi(
    prior: TargetTelemetry,
    pose: CameraPose,
    camera: CameraIntrinsics,
    template: LedTemplate,
    uncertainty: Uncertainty,
    margin_px: float,
) -> RoiGeometry:
    """The ROI of the target in this photo; raises OutsideImage when it does not reach into the image."""
    shape = template_shape(template)
    antenna = geodetic_to_enu(prior.lon, prior.lat, prior.h, pose.lon, pose.lat, pose.h).reshape(3)
    lever = shape.lever_m
    if prior.yaw is not None:
        origin = antenna + body_to_enu(lever[:2], prior.yaw, z_body=lever[2]).reshape(3)
    else:
        origin = antenna + np.array([0.0, 0.0, lever[2]])
    footprint = antenna + array_footprint_enu(shape, prior.yaw)
    leds = footprint if prior.yaw is not None else antenna + array_footprint_enu(shape, 0.0)
    rotation = pose_rotation(pose)
    centre_cam = rotation @ origin
    if centre_cam[2] <= 0.1:
        raise OutsideImage(f"the prior lies behind the camera ({centre_cam[2]:.1f} m along the optical axis)")

    k = uncertainty.k
    horizontal = np.column_stack([_DIRECTIONS8 * k * uncertainty.horizontal_m, np.zeros(len(_DIRECTIONS8))])
    vertical = np.array([[0.0, 0.0, -k * uncertainty.vertical_m], [0.0, 0.0, k * uncertainty.vertical_m]])
    offsets = (horizontal[:, None, :] + vertical[None, :, :]).reshape(-1, 3)
    # a projection maps convex sets to convex sets: the box's extremes come from the footprint's hull
    # (a quad-X array's arm tips), not from every LED (3x fewer points to project and distort)
    hull = footprint[shape.hull] if prior.yaw is not None else footprint
    cloud = (hull[:, None, :] + offsets[None, :, :]).reshape(-1, 3)

    turns = _attitude_turns(math.radians(k * uncertainty.attitude_deg))
    cam = np.concatenate([(turn @ rotation @ cloud.T).T for turn in turns])
    ahead = cam[:, 2] > 0.1
    if not ahead.any():
        raise OutsideImage("the ROI lies behind the camera")
    # the box's points, the centre and (when all are ahead) the LEDs in one projection
    leds_cam = (rotation @ leds.T).T
    leds_ahead = bool((leds_cam[:, 2] > 0.1).all())
    box_cam = cam[ahead]
    px = _project_camera_points(np.vstack([box_cam, centre_cam.reshape(1, 3), leds_cam]) if leds_ahead else np.vstack([box_cam, centre_cam.reshape(1, 3)]), camera)
    projected = px[len(box_cam):]
    px = px[: len(box_cam)]
    if not ahead.all():
        # part of the uncertainty volume is behind the camera: the ROI is unbounded towards the image edges
        px = np.vstack([px, [[0.0, 0.0], [camera.width - 1.0, camera.height - 1.0]]])

    x0, y0 = px.min(axis=0) - margin_px
    x1, y1 = px.max(axis=0) + margin_px
    half_x = max(1.0, (x1 - x0) / 2 - margin_px)
    half_y = max(1.0, (y1 - y0) / 2 - margin_px)
    cx0, cy0 = max(0.0, math.floor(x0)), max(0.0, math.floor(y0))
    cx1, cy1 = min(float(camera.width), math.ceil(x1) + 1.0), min(float(camera.height), math.ceil(y1) + 1.0)
    if cx1 - cx0 < 1 or cy1 - cy0 < 1:
        raise OutsideImage(
            f"the ROI [{x0:.0f}, {y0:.0f}, {x1:.0f}, {y1:.0f}] lies outside the {camera.width}x{camera.height} image"
        )

    centre_px = projected[0]
    depth = float(centre_cam[2])
    range_m = float(np.linalg.norm(origin))
    px_per_m = camera.fx / depth
    spacing_px = shape.spacing_m * px_per_m
    radius_px = shape.extent_radius_m * px_per_m
    view_dir = origin / max(range_m, 1e-9)
    foreshortening = max(abs(float(view_dir[2])), 0.2)
    return RoiGeometry(
        box=(cx0, cy0, cx1, cy1),
        center_px=(float(centre_px[0]), float(centre_px[1])),
        range_m=range_m,
        px_per_m=px_per_m,
        spacing_px=spacing_px,
        min_spacing_px=spacing_px * foreshortening,
        array_radius_px=radius_px,
        sigma_px=(
            max(1.0, (half_x - radius_px) / uncertainty.k),
            max(1.0, (half_y - radius_px) / uncertainty.k),
        ),
        leds_offset_px=projected[1:] - projected[0] if leds_ahead else None,
    )
