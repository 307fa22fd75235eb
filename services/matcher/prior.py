"""Rotation prior: where template +y points in the image, from the target's heading and the camera pose."""

from __future__ import annotations

import math

import numpy as np

from lmuav.geometry import body_to_enu, geodetic_to_enu, pose_rotation, project_enu
from schemas.led_template import LedTemplate
from schemas.messages import RoiResult


def predicted_rotation(roi: RoiResult, template: LedTemplate) -> float | None:
    """Rotation (rad) taking template directions to image up-coordinates (x, -y), or None without a heading.

    Projects the array origin and a point one template unit ahead of it (along the
    telemetry heading, levelled by the telemetry pitch and roll where given) through the
    observer's pose and camera.
    """
    prior, pose, camera = roi.prior, roi.pose, roi.camera
    if prior is None or prior.yaw is None or pose is None or camera is None or not math.isfinite(prior.yaw):
        return None
    centre = geodetic_to_enu(prior.lon, prior.lat, prior.h, pose.lon, pose.lat, pose.h).reshape(3)
    ahead = body_to_enu(
        [[0.0, template.unit_m]], prior.yaw, pitch_deg=prior.pitch or 0.0, roll_deg=prior.roll or 0.0
    )[0]
    px, depth = project_enu(np.stack([centre, centre + ahead]), pose_rotation(pose), camera)
    if not np.all(np.isfinite(px)) or np.any(depth <= 0):
        return None
    d = px[1] - px[0]
    if np.hypot(*d) < 1e-9:
        return None
    return math.atan2(-d[1], d[0]) - math.pi / 2
