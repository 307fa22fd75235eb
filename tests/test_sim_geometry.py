"""Projection and the spec's pose convention, checked against hand-computed values and in rendered frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmuav.geometry import project_enu, rotation_cam_from_enu
from lmuav.sim.scenario import rotation_to_angles
from schemas.camera import CameraIntrinsics

CAM = CameraIntrinsics(width=4000, height=3000, fx=6000, fy=6000, cx=1999.5, cy=1499.5, dist=[0, 0, 0, 0, 0])


def px_of(point_enu, yaw, pitch, roll, cam=CAM):
    px, depth = project_enu(np.array([point_enu], float), rotation_cam_from_enu(yaw, pitch, roll), cam)
    return px[0], depth[0]


def test_nadir_yaw0_projects_by_hand():
    # 5 m east, 10 m north, 100 m below a camera looking straight down with the image top to the north
    (u, v), z = px_of((5.0, 10.0, -100.0), 0.0, -90.0, 0.0)
    assert z == pytest.approx(100.0)
    assert u == pytest.approx(1999.5 + 6000 * 5 / 100)  # east is right
    assert v == pytest.approx(1499.5 - 6000 * 10 / 100)  # north is up


def test_distortion_by_hand():
    k1, k2 = -0.1, 0.05
    cam = CAM.model_copy(update={"dist": [k1, k2, 0.0, 0.0, 0.0]})
    (u, v), _ = px_of((5.0, 10.0, -100.0), 0.0, -90.0, 0.0, cam)
    x, y = 0.05, -0.1
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2
    assert u == pytest.approx(1999.5 + 6000 * x * f)
    assert v == pytest.approx(1499.5 + 6000 * y * f)


def test_yaw_sign_clockwise_from_north():
    # yaw 90: the optical axis heads east; looking down, the image top points east
    (u, v), _ = px_of((10.0, 0.0, -100.0), 90.0, -90.0, 0.0)
    assert u == pytest.approx(1999.5, abs=1e-6) and v < 1499.5
    # horizontal camera with yaw 90 sees a point due east straight ahead
    (u, v), z = px_of((100.0, 0.0, 0.0), 90.0, 0.0, 0.0)
    assert (u, v) == pytest.approx((1999.5, 1499.5)) and z == pytest.approx(100.0)


def test_pitch_sign_elevation():
    # pitch -60 (looking north and down): a point straight below lies in the lower half of the image
    (u, v), _ = px_of((0.0, 0.0, -100.0), 0.0, -60.0, 0.0)
    assert u == pytest.approx(1999.5) and v > 1499.5
    # exactly 30 deg below the axis
    assert v == pytest.approx(1499.5 + 6000 * math.tan(math.radians(30)))


def test_roll_sign_right_side_down():
    # positive roll turns the camera's right side down: a point ahead-right now appears above the centre
    (u, v), _ = px_of((10.0, 100.0, 0.0), 0.0, 0.0, 10.0)
    assert u > 1999.5 and v < 1499.5
    r = math.radians(10)
    assert v == pytest.approx(1499.5 + 6000 * (-10 * math.sin(r)) / 100)


@pytest.mark.parametrize("angles", [(0.0, -90.0, 0.0), (37.0, -75.0, 1.5), (-120.0, -89.999, -0.4), (170.0, -10.0, 3.0)])
def test_angles_round_trip(angles):
    rot = rotation_cam_from_enu(*angles)
    back = rotation_cam_from_enu(*rotation_to_angles(rot))
    assert np.allclose(rot, back, atol=1e-9)


def test_distortion_fold_back_is_not_in_view():
    """The wide lens' polynomial maps a direction 66 deg off axis back near the image centre; the simulator
    must not count such a point as visible."""
    from lmuav.sim.common import project_in_view
    from lmuav.sim.presets import camera_preset

    cam = camera_preset("wide")
    rot = rotation_cam_from_enu(0.0, -90.0, 0.0)  # camera x = east, y = south, z = down
    far_off_axis = np.array([[2.28, 0.0, -1.0], [0.2, 0.0, -1.0]])
    px, _ = project_enu(far_off_axis, rot, cam)
    assert 0 <= px[0, 0] < cam.width and 0 <= px[0, 1] < cam.height  # the raw model folds it into the image
    _, ok = project_in_view(far_off_axis, rot, cam)
    assert ok.tolist() == [False, True]


def test_ground_maps_interpolation_matches_per_pixel_rays():
    """The coarse-grid maps agree with tracing every pixel's ray, also for a crop of the image (the target
    region is rendered that way, so it must line up with the frame around it)."""
    from lmuav.sim.common import GroundTexture, crop_camera, ground_maps
    from lmuav.sim.presets import camera_preset

    cam = camera_preset("wide", 0.25)
    rot = rotation_cam_from_enu(30.0, -70.0, 1.0)
    tex = GroundTexture(np.zeros((500, 800, 3), np.uint8), 0.05, (5.0, -3.0), 20.0)
    exact_x, exact_y = ground_maps(cam, rot, -150.0, tex, step=1)
    # tolerance: a tenth of an image pixel, in texture pixels
    tol = 0.1 * float(np.median(np.hypot(np.diff(exact_x, axis=1), np.diff(exact_y, axis=1))))
    mx, my = ground_maps(cam, rot, -150.0, tex, step=16)
    assert np.abs(mx - exact_x).max() < tol and np.abs(my - exact_y).max() < tol
    cx, cy = ground_maps(crop_camera(cam, 300, 200, 420, 290), rot, -150.0, tex, step=8)
    assert np.abs(cx - exact_x[200:290, 300:420]).max() < tol and np.abs(cy - exact_y[200:290, 300:420]).max() < tol
