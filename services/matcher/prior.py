"""Priors from telemetry and the observer pose: where template +y points in the image, how long one unit is."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lmuav.geometry import body_to_enu, geodetic_to_enu, pose_rotation, project_enu
from schemas.led_template import LedTemplate
from schemas.messages import RoiResult


@dataclass(frozen=True)
class ViewPrior:
    rotation: float | None
    """Rotation (rad) taking template directions to image up-coordinates (x, -y); None without a heading."""
    unit_px: float | None
    """Image length (px) of one template unit in its most foreshortened direction; None without prior and pose."""


def view_prior(roi: RoiResult, template: LedTemplate) -> ViewPrior:
    """The rotation and unit-length priors of the ROI's target, from one projection through the observer's camera.

    Rotation: the array origin and a point one template unit ahead of it (along the
    telemetry heading, levelled by the telemetry pitch and roll where given). Unit length:
    the smaller singular value of the projection's Jacobian at the array, which does not
    depend on the target's heading, so a prior without yaw serves.
    """
    prior, pose, camera = roi.prior, roi.pose, roi.camera
    if prior is None or pose is None or camera is None:
        return ViewPrior(None, None)
    centre = geodetic_to_enu(prior.lon, prior.lat, prior.h, pose.lon, pose.lat, pose.h).reshape(3)
    offsets = [np.array([[template.unit_m, 0.0, 0.0], [0.0, template.unit_m, 0.0]])]  # one unit east, one north
    has_heading = prior.yaw is not None and math.isfinite(prior.yaw)
    if has_heading:
        offsets.append(
            body_to_enu([[0.0, template.unit_m]], prior.yaw, pitch_deg=prior.pitch or 0.0, roll_deg=prior.roll or 0.0)
        )
    px, depth = project_enu(np.vstack([centre, centre + np.vstack(offsets)]), pose_rotation(pose), camera)
    if not np.all(np.isfinite(px)) or np.any(depth <= 0):
        return ViewPrior(None, None)
    unit = float(np.linalg.svd(np.column_stack([px[1] - px[0], px[2] - px[0]]), compute_uv=False)[-1])
    rotation = None
    if has_heading:
        d = px[3] - px[0]
        if np.hypot(*d) >= 1e-9:
            rotation = math.atan2(-d[1], d[0]) - math.pi / 2
    return ViewPrior(rotation, unit if unit > 0 else None)
