"""Geodesy and camera geometry shared by the simulator, the observer pipeline and the viewer.

Conventions are shared/spec/dataset.md's: WGS84 (EPSG:4979), ENU tangent planes, the DJI
gimbal pose (yaw clockwise from north, pitch elevation, roll about the optical axis), and
OpenCV pinhole projection with distortion.
"""

from __future__ import annotations

from functools import cache, lru_cache

import cv2
import numpy as np
from pyproj import Transformer

from schemas.camera import CameraIntrinsics, CameraPose


@cache
def _to_ecef() -> Transformer:
    return Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)


@cache
def _from_ecef() -> Transformer:
    return Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)


def _enu_rotation(lon0: float, lat0: float) -> np.ndarray:
    """Rows: east, north, up unit vectors in ECEF at (lon0, lat0)."""
    lo, la = np.radians(lon0), np.radians(lat0)
    return np.array(
        [
            [-np.sin(lo), np.cos(lo), 0.0],
            [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
            [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)],
        ]
    )


def geodetic_to_enu(lon, lat, h, lon0: float, lat0: float, h0: float) -> np.ndarray:
    """WGS84 points -> ENU metres in the tangent plane at (lon0, lat0, h0). Returns (..., 3)."""
    x, y, z = _to_ecef().transform(np.asarray(lon, float), np.asarray(lat, float), np.asarray(h, float))
    x0, y0, z0 = _to_ecef().transform(lon0, lat0, h0)
    d = np.stack([np.asarray(x) - x0, np.asarray(y) - y0, np.asarray(z) - z0], axis=-1)
    return d @ _enu_rotation(lon0, lat0).T


def enu_to_geodetic(enu, lon0: float, lat0: float, h0: float) -> np.ndarray:
    """ENU metres at (lon0, lat0, h0) -> WGS84 (..., 3) as lon, lat, h."""
    enu = np.asarray(enu, float)
    x0, y0, z0 = _to_ecef().transform(lon0, lat0, h0)
    ecef = enu @ _enu_rotation(lon0, lat0) + np.array([x0, y0, z0])
    lon, lat, h = _from_ecef().transform(ecef[..., 0], ecef[..., 1], ecef[..., 2])
    return np.stack([lon, lat, h], axis=-1)


def rotation_cam_from_enu(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R with rows right, down, forward (spec's gimbal convention, angles in degrees)."""
    y, p, r = np.radians([yaw, pitch, roll])
    f = np.array([np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), np.sin(p)])
    r0 = np.array([np.cos(y), -np.sin(y), 0.0])
    d0 = np.cross(f, r0)
    right = r0 * np.cos(r) + d0 * np.sin(r)
    down = d0 * np.cos(r) - r0 * np.sin(r)
    return np.stack([right, down, f])


def pose_rotation(pose: CameraPose) -> np.ndarray:
    return rotation_cam_from_enu(pose.yaw, pose.pitch, pose.roll)


def camera_matrix(camera: CameraIntrinsics) -> np.ndarray:
    return np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])


def project_enu(points_enu, rotation: np.ndarray, camera: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project ENU points (relative to the camera centre) into pixels with distortion.

    Returns (pixels (N, 2), depth (N,)); points behind the camera get NaN pixels.
    """
    pts = np.atleast_2d(np.asarray(points_enu, float))
    cam = pts @ rotation.T
    depth = cam[:, 2].copy()
    px = np.full((len(pts), 2), np.nan)
    ahead = depth > 1e-6
    if ahead.any():
        out, _ = cv2.projectPoints(
            cam[ahead].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera_matrix(camera), np.asarray(camera.dist, float)
        )
        px[ahead] = out.reshape(-1, 2)
    return px, depth


def project_geodetic(lon, lat, h, pose: CameraPose, camera: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project WGS84 points into the photo taken at ``pose``."""
    enu = geodetic_to_enu(lon, lat, h, pose.lon, pose.lat, pose.h)
    return project_enu(enu.reshape(-1, 3), pose_rotation(pose), camera)


def body_to_enu(xy_body, heading_deg: float, z_body=None, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Body-frame points (x right, y forward, z up; metres) -> ENU offsets, for a vehicle with that heading.

    Pitch is nose-up positive, roll is right-wing-down positive (aviation convention).
    """
    xy = np.atleast_2d(np.asarray(xy_body, float))
    z = np.zeros(len(xy)) if z_body is None else np.broadcast_to(np.asarray(z_body, float), (len(xy),))
    body = np.column_stack([xy[:, 0], xy[:, 1], z])
    p, r = np.radians([pitch_deg, roll_deg])
    # pitch about body x (right), roll about body y (forward), then heading about up
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(r), 0, -np.sin(r)], [0, 1, 0], [np.sin(r), 0, np.cos(r)]])
    y = np.radians(heading_deg)
    # body x (right) -> (cos y, -sin y, 0); body y (forward) -> (sin y, cos y, 0)
    rz = np.array([[np.cos(y), np.sin(y), 0], [-np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return body @ (rz @ ry @ rx).T


def undistort_pixels(px, camera: CameraIntrinsics) -> np.ndarray:
    """Distorted pixels -> normalised image coordinates (x/z, y/z)."""
    pts = np.asarray(px, float).reshape(-1, 1, 2)
    out = cv2.undistortPoints(pts, camera_matrix(camera), np.asarray(camera.dist, float))
    return out.reshape(-1, 2)


def attitude_jacobian(points_enu, yaw: float, pitch: float, roll: float, step_deg: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image points (N, 2) of ENU points (relative to the camera centre) seen at these gimbal angles, and
    their derivatives by yaw, pitch and roll (N, 2, 3, per degree): how each angle's error moves each point's image,
    which depends on the view (at nadir, yaw and roll both turn the image about its centre)."""
    pts = np.atleast_2d(np.asarray(points_enu, float))
    rotations = _stepped_rotations(float(yaw), float(pitch), float(roll), float(step_deg))
    cam = pts @ rotations.reshape(12, 3).T  # (N, 4 rotations x 3 axes)
    with np.errstate(divide="ignore", invalid="ignore"):
        image = cam.reshape(-1, 4, 3)[:, :, :2] / cam.reshape(-1, 4, 3)[:, :, 2:3]
        pred = np.where(cam[:, 2:3] > 1e-6, image[:, 0], np.nan)
        jac = ((image[:, 1:] - image[:, :1]) / step_deg).transpose(0, 2, 1)
    return pred, jac


@lru_cache(maxsize=4096)
def _stepped_rotations(yaw: float, pitch: float, roll: float, step_deg: float) -> np.ndarray:
    """(4, 3, 3): the rotation at these angles, then with yaw, pitch and roll each stepped (the poses of a store's
    photos come back at every vote)."""
    base = (yaw, pitch, roll)
    out = [rotation_cam_from_enu(*base)]
    for k in range(3):
        out.append(rotation_cam_from_enu(*(a + step_deg if i == k else a for i, a in enumerate(base))))
    out_arr = np.stack(out)
    out_arr.flags.writeable = False
    return out_arr


def attitude_chi2(residual: np.ndarray, jac: np.ndarray, attitude_cov: np.ndarray, iso: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chi-square (N,) of image residuals (N, 2, normalised coordinates) whose covariance is an attitude error's
    (3 x 3, deg^2, yaw / pitch / roll) carried through ``attitude_jacobian``'s derivatives ``jac``, plus ``iso`` (N,)
    on each image axis; and the covariances' determinants (N,)."""
    cov = jac @ np.asarray(attitude_cov, float) @ jac.transpose(0, 2, 1)
    a, b, d = cov[:, 0, 0] + iso, cov[:, 0, 1], cov[:, 1, 1] + iso
    det = a * d - b * b
    x, y = residual[:, 0], residual[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        chi2 = (x * x * d - 2 * x * y * b + y * y * a) / det
    return np.where(np.isfinite(chi2), np.maximum(chi2, 0.0), np.inf), det
