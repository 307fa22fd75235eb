"""Flight plan and nuisances: codes lacking colours, telemetry and pose errors, distractors in the image."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lmuav.geometry import geodetic_to_enu
from lmuav.sim.common import aerial_photos, load_aerial
from lmuav.sim.presets import camera_preset, difficulty_preset
from lmuav.sim.render import FlightRenderer
from lmuav.sim.scenario import plan_flight, position_lacking_colours
from schemas.led_template import load_template
from schemas.optical_code import encode_position

CAM = camera_preset("tele", 0.25)
TEMPLATE = load_template()


def test_position_lacking_colours_uses_only_allowed_symbols():
    rng = np.random.default_rng(5)
    for allowed in ({0, 1, 2}, {1, 2}, {0, 2, 3}):
        lon, lat, h = position_lacking_colours(113.9065, 29.794, (60.0, 140.0), 25.0, allowed, rng)
        seq = encode_position(lon, lat, h)
        assert set(int(c) for c in seq) <= allowed
        assert 60.0 <= h <= 140.0
    # red and blue only: 5 + 7 odd digits and 6 more make an even sum, so the check digit would be 0 or 2
    assert position_lacking_colours(113.9065, 29.794, (60.0, 140.0), 25.0, {1, 3}, rng) is None


def test_codes_lack_colours_when_asked():
    diff = replace(difficulty_preset("paper"), p_missing_colours=1.0)
    plan = plan_flight(np.random.default_rng(8), "urban", diff, CAM, TEMPLATE, 6, 1, 2)
    assert sum(cp.lacks_colours_by_design for cp in plan.control_points) >= 5
    for cp in plan.control_points:
        assert cp.absent_colours or not cp.lacks_colours_by_design
        assert cp.sequence == encode_position(cp.lon, cp.lat, cp.h)
        assert diff.lmuav_agl_m[0] - 0.01 <= cp.agl_m <= diff.lmuav_agl_m[1] + 0.01


def test_geometry_and_errors_follow_the_preset():
    diff = difficulty_preset("paper")
    plan = plan_flight(np.random.default_rng(9), "hilly", diff, CAM, TEMPLATE, 23, 2, 2)
    assert len(plan.shots) == 46
    assert [s.strip_side for s in plan.shots[:2]] == ["right", "left"]
    inside = [s for s in plan.shots if s.placement == "inside"]
    for shot in inside:
        cp = plan.control_points[shot.cp]
        dist = float(np.linalg.norm(shot.cam_enu - cp.enu))
        assert diff.range_m[0] - 1e-6 <= dist <= diff.range_m[1] + 1e-6
        assert shot.off_nadir_deg <= diff.max_off_nadir_deg + 1e-6
        assert shot.cam_enu[2] > cp.enu[2]  # the observer is above the LMUAV
        assert cp.t_arrive < shot.t < cp.t_leave
        # cross-flight-line: photos alternate between the strips on either side of the point
        a = np.radians(plan.strip_azimuth_deg)
        across = float((shot.cam_enu[:2] - cp.enu[:2]) @ np.array([np.cos(a), -np.sin(a)]))
        assert across >= 0 if shot.strip_side == "right" else across <= 0
    # observer attitude errors: sub-degree, not zero
    yaw_err = np.array([((s.measured_pose.yaw - s.true_pose.yaw + 180) % 360) - 180 for s in inside if s.true_pose.pitch > -85])
    assert 0.05 < np.abs(yaw_err).mean() < 3.0
    # telemetry: 5 Hz, metre-level error at the hover points
    t = np.array([r["t"] for r in plan.telemetry])
    assert abs(np.median(np.diff(t)) - 0.2) < 1e-6
    errs = []
    for cp in plan.control_points:
        k = int(np.argmin(np.abs(t - (cp.t_arrive + 2.0))))
        r = plan.telemetry[k]
        e = geodetic_to_enu(r["lon"], r["lat"], r["h"], cp.lon, cp.lat, cp.h)
        errs.append(np.hypot(e[0], e[1]))
    assert 0.2 < np.median(errs) < 6.0


def test_distractors_and_hidden_leds_are_rendered_and_recorded(shared_dir):
    diff = replace(difficulty_preset("easy"), p_nav_lights=1.0, p_glints=1.0, p_hidden_leds=1.0, range_m=(35.0, 40.0))
    cam = camera_preset("tele", 0.5)
    photos = aerial_photos(shared_dir / "data" / "aerial", ("copr",))
    rng = np.random.default_rng(10)
    plan = plan_flight(rng, "wilderness", diff, cam, TEMPLATE, 4, 1, len(photos))
    renderer = FlightRenderer(plan, cam, TEMPLATE, diff, [(load_aerial(p, 4), g * 4) for p, g in photos], rng, 0.5)
    hidden_seen = 0
    for k, shot in enumerate(plan.shots):
        img, truth = renderer.render(shot, np.random.default_rng(50 + k))
        tags = truth["tags"]
        assert tags["nav_lights"] and tags["glints"] >= 1
        # hiding needs an oblique view: its chance grows with the off-nadir angle
        hidden_seen += tags["hidden_leds"] > 0
        assert sum(p is None for p in truth["leds_px"]) == tags["hidden_leds"] == 19 - tags["visible_leds"]
        kinds = [d["kind"] for d in truth["distractors_px"]]
        assert kinds.count("nav_light") == 4 and kinds.count("glint") == tags["glints"]
        for d in truth["distractors_px"]:
            x, y = (round(v) for v in d["px"])
            if 2 <= x < cam.width - 2 and 2 <= y < cam.height - 2 and d["kind"] == "glint":
                assert img[y - 1:y + 2, x - 1:x + 2].max() > 200, d
    assert hidden_seen >= 2


def test_telemetry_is_the_antenna_behind_the_lever_arm():
    """The link sends the GNSS antenna's position; the array origin is the antenna plus the lever arm turned by
    the heading (what services.roi and services.colour assume)."""
    from lmuav.geometry import body_to_enu

    data = TEMPLATE.model_dump()
    data["lever_arm_m"] = (0.05, -0.2, -0.1)
    template = type(TEMPLATE).model_validate(data)
    diff = replace(difficulty_preset("easy"), telemetry_bias_m=0.0, telemetry_noise_m=0.0)
    plan = plan_flight(np.random.default_rng(12), "urban", diff, CAM, template, 3, 1, 2)
    t = np.array([r["t"] for r in plan.telemetry])
    for cp in plan.control_points:
        r = plan.telemetry[int(np.argmin(np.abs(t - (cp.t_arrive + 1.0))))]
        antenna = geodetic_to_enu(r["lon"], r["lat"], r["h"], cp.lon, cp.lat, cp.h).reshape(3)
        expect = -body_to_enu([0.05, -0.2], cp.heading_deg, z_body=-0.1).reshape(3)
        assert np.allclose(antenna, expect, atol=2e-3)
