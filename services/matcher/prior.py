"""Priors from telemetry and the observer pose: where template +y points in the image, how long one unit is."""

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


def predicted_unit_px(roi: RoiResult, template: LedTemplate) -> float | None:
    """Image length (px) of one template unit in its most foreshortened direction, or None without prior and pose.

    The smaller singular value of the projection's Jacobian at the array: it does not depend
    on the target's heading, so a prior without yaw serves.
    """
    prior, pose, camera = roi.prior, roi.pose, roi.camera
    if prior is None or pose is None or camera is None:
        return None
    centre = geodetic_to_enu(prior.lon, prior.lat, prior.h, pose.lon, pose.lat, pose.h).reshape(3)
    steps = body_to_enu([[template.unit_m, 0.0], [0.0, template.unit_m]], 0.0)
    px, depth = project_enu(np.vstack([centre, centre + steps]), pose_rotation(pose), camera)
    if not np.all(np.isfinite(px)) or np.any(depth <= 0):
        return None
    jac = np.column_stack([px[1] - px[0], px[2] - px[0]])
    unit = float(np.linalg.svd(jac, compute_uv=False)[-1])
    return unit if unit > 0 else None
