"""LANDING_TARGET to a flight controller, the way ArduPilot's precision landing (PLND_TYPE = 1, companion)
takes it: MAVLink 2, MAV_FRAME_BODY_FRD, angle_x / angle_y the target's angular offset from the image
centre (image x right, y down; ArduPilot turns them into the body line of sight for a downward camera
whose image top faces the nose), distance when known, a HEARTBEAT every second.
"""

from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from lmuav.errors import UserError  # noqa: E402
from lmuav.geometry import camera_matrix  # noqa: E402
from schemas.camera import CameraIntrinsics  # noqa: E402
from services.runtime.net import NETWORK_PREFIXES, mavlink_url_problem  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pymavlink was imported before MAVLINK20 was set
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")

SOURCE_SYSTEM = 1
"""The vehicle's system id: a companion computer speaks as a component of its own vehicle."""
HEARTBEAT_S = 1.0


def check_url(url: str) -> str:
    """Network URLs must stay on loopback (a router such as mavlink-router forwards to the FC); serial is fine."""
    if url.startswith(NETWORK_PREFIXES):
        problem = mavlink_url_problem(url)
        if problem is not None:
            raise UserError(f"flight controller URL {url!r}: {problem}")
        return url
    if url.startswith("/dev/") or url.startswith("COM"):
        return url
    raise UserError(f"flight controller URL {url!r}: use udpout:127.0.0.1:PORT, tcp:127.0.0.1:PORT or a serial device")


def angles(center_px: tuple[float, float], camera: CameraIntrinsics, image_size: tuple[int, int] | None = None) -> tuple[float, float]:
    """(angle_x, angle_y) in radians of an image point from the optical axis, lens distortion removed."""
    u, v = center_px
    if image_size is not None and (image_size[0], image_size[1]) != (camera.width, camera.height):
        u, v = (u + 0.5) * camera.width / image_size[0] - 0.5, (v + 0.5) * camera.height / image_size[1] - 0.5
    norm = cv2.undistortPoints(np.array([[[u, v]]], float), camera_matrix(camera), np.asarray(camera.dist, float)).reshape(2)
    return math.atan(float(norm[0])), math.atan(float(norm[1]))


class LandingTargetSender:
    def __init__(self, url: str, component: int = mavutil.mavlink.MAV_COMP_ID_ONBOARD_COMPUTER) -> None:
        self.url = check_url(url)
        try:
            self.conn = mavutil.mavlink_connection(self.url, source_system=SOURCE_SYSTEM, source_component=component)
        except Exception as exc:  # pymavlink raises OSError, SerialException... with the cause
            raise UserError(f"{url}: cannot open MAVLink connection: {exc}") from exc
        self._next_heartbeat = 0.0
        self.sent = 0

    def heartbeat_if_due(self) -> None:
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self.conn.mav.heartbeat_send(
                mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
            self._next_heartbeat = now + HEARTBEAT_S

    def send(self, time_usec: int, angle_x: float, angle_y: float, distance_m: float | None,
             size_rad: tuple[float, float] = (0.0, 0.0)) -> None:
        self.heartbeat_if_due()
        self.conn.mav.landing_target_send(
            time_usec, 0, mavutil.mavlink.MAV_FRAME_BODY_FRD, angle_x, angle_y,
            float(distance_m) if distance_m is not None else 0.0, size_rad[0], size_rad[1],
            type=mavutil.mavlink.LANDING_TARGET_TYPE_VISION_FIDUCIAL, position_valid=0,
        )
        self.sent += 1

    def close(self) -> None:
        self.conn.close()
