"""Coarse localisation: prior selection, projected ROI with uncertainty, statuses for bad input."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from spot_scenes import make_scene

from schemas.messages import TargetTelemetry
from services.roi import RoiConfig, TelemetryHistory, extract_roi, select_prior


def _tel(t: float, vehicle: str = "lmuav-1", **kw) -> TargetTelemetry:
    return TargetTelemetry(vehicle=vehicle, t=t, lon=114.0, lat=30.0, h=50.0, **kw)


def test_select_prior_nearest_of_the_vehicle_and_refuses_stale() -> None:
    records = [_tel(10.0), _tel(10.4), _tel(10.45, vehicle="other"), _tel(11.0)]
    choice = select_prior(records, 10.5, "lmuav-1", max_gap_s=1.0)
    assert choice.record is records[1] and choice.gap_s == pytest.approx(0.1)
    stale = select_prior(records, 14.0, "lmuav-1", max_gap_s=1.0)
    assert stale.record is None and "3.00 s" in stale.reason and "max 1 s" in stale.reason
    none = select_prior(records, 10.0, "nobody", max_gap_s=1.0)
    assert none.record is None and "no telemetry from nobody" in none.reason


def test_history_matches_select_prior_for_out_of_order_records() -> None:
    history = TelemetryHistory()
    records = [_tel(t) for t in (5.0, 3.0, 4.0, 9.0, 7.5)]
    for r in records:
        history.add(r)
    for t in (2.0, 3.4, 4.6, 6.0, 8.0, 9.9):
        assert history.nearest(t, "lmuav-1", 10.0).record.t == select_prior(records, t, "lmuav-1", 10.0).record.t
    assert history.nearest(30.0, "lmuav-1", 1.0).record is None


def test_history_waits_for_the_telemetry_a_photo_overtook() -> None:
    history = TelemetryHistory()
    history.add(_tel(1.0))
    late = threading.Timer(0.2, history.add, args=(_tel(10.05),))
    late.start()
    started = time.monotonic()
    choice = history.nearest(10.0, "lmuav-1", 1.0, catch_up_s=5.0)
    assert choice.record is not None and choice.record.t == 10.05
    assert 0.15 < time.monotonic() - started < 2.0
    # once a record at or after the photo is in, nothing is waited for; without one, at most catch_up_s
    started = time.monotonic()
    assert history.nearest(5.0, "lmuav-1", 10.0, catch_up_s=5.0).record.t == 1.0
    assert history.nearest(30.0, "lmuav-1", 1.0, catch_up_s=0.1).record is None
    assert time.monotonic() - started < 1.0


def test_roi_holds_the_whole_array_and_spots_are_accurate() -> None:
    scene = make_scene(range_m=40.0, f=1800.0, offset_px=(60.0, -40.0), glints=2)
    roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image)
    assert roi.status == "ok", roi.reason
    x0, y0, x1, y1 = roi.roi
    assert np.all((scene.leds_px >= [x0, y0]) & (scene.leds_px < [x1, y1]))
    # the projected prior centre is the projection of the (error-free here) prior
    assert np.hypot(*(np.array(roi.prior_center_px) - scene.center_px)) < 0.05
    spots = np.array([[s.x, s.y] for s in roi.spots])
    d = np.linalg.norm(scene.leds_px[:, None] - spots[None], axis=2)
    assert len(roi.spots) == 19 and np.median(d.min(axis=1)) < 0.3
    # crop: raw BGR8 of the box that was searched, at crop_origin
    ox, oy = roi.crop_origin
    crop = np.frombuffer(roi.crop, np.uint8).reshape(roi.crop_height, roi.crop_width, 3)
    assert np.array_equal(crop, scene.image[oy : oy + roi.crop_height, ox : ox + roi.crop_width])
    for s in roi.spots:
        px = np.array(s.pixels)
        assert len(px) == s.area and px[:, 0].min() >= s.bbox[0] and px[:, 0].max() < s.bbox[2]
        assert abs(px.mean(axis=0) - [s.x, s.y]).max() < 1.5
    assert set(roi.ms) >= {"project", "spots", "total"}


def test_unknown_heading_uses_a_circle_and_more_uncertainty_grows_the_box() -> None:
    scene = make_scene(range_m=60.0, f=1800.0, heading=75.0)
    prior = scene.prior.model_copy(update={"yaw": None})
    small = extract_roi(scene.frame, prior, scene.template, image=scene.image, config=RoiConfig(prior_sigma_h_m=0.2, prior_sigma_v_m=0.2))
    big = extract_roi(scene.frame, prior, scene.template, image=scene.image, config=RoiConfig(prior_sigma_h_m=1.0, prior_sigma_v_m=1.0))
    for roi in (small, big):
        x0, y0, x1, y1 = roi.roi
        assert np.all((scene.leds_px >= [x0, y0]) & (scene.leds_px < [x1, y1]))
    width = lambda r: r.roi[2] - r.roi[0]  # noqa: E731
    assert width(big) > width(small) + 2 * 3 * 0.8 * 1800 / 60 * 0.8
    # attitude uncertainty: 1 degree more is ~ f * 3 * 1 deg more on each side
    wobbly = scene.frame.model_copy(update={"attitude_sigma_deg": 1.5})
    more = extract_roi(wobbly, prior, scene.template, image=scene.image, config=RoiConfig(prior_sigma_h_m=0.2, prior_sigma_v_m=0.2))
    assert width(more) - width(small) == pytest.approx(2 * 1800 * np.tan(np.radians(3.0)), rel=0.25)


def test_no_prior_outside_image_behind_camera_give_no_target() -> None:
    scene = make_scene(range_m=40.0)
    assert extract_roi(scene.frame, None, scene.template, image=scene.image, vehicle="lmuav-1").status == "no_target"
    far = scene.prior.model_copy(update={"lon": scene.prior.lon + 0.01})  # ~1 km east
    roi = extract_roi(scene.frame, far, scene.template, image=scene.image)
    assert roi.status == "no_target" and "outside" in roi.reason and roi.spots == []
    above = scene.prior.model_copy(update={"h": scene.prior.h + 200.0})  # camera looks down, target above it
    roi = extract_roi(scene.frame, above, scene.template, image=scene.image)
    assert roi.status == "no_target" and "behind the camera" in roi.reason


def test_bad_frames_give_error_with_reason() -> None:
    scene = make_scene(range_m=40.0)
    truncated = scene.frame.model_copy(update={"image": scene.frame.image[: len(scene.frame.image) // 2]})
    roi = extract_roi(truncated, scene.prior, scene.template)
    assert roi.status == "error" and "truncated JPEG" in roi.reason
    garbage = scene.frame.model_copy(update={"image": b"\xff\xd8" + b"\x00" * 100 + b"\xff\xd9"})
    assert "cannot be decoded" in extract_roi(garbage, scene.prior, scene.template).reason
    no_pose = scene.frame.model_copy(update={"pose": None})
    assert extract_roi(no_pose, scene.prior, scene.template).status == "error"
    small = scene.image[:100, :100]
    roi = extract_roi(scene.frame, scene.prior, scene.template, image=np.ascontiguousarray(small))
    assert roi.status == "error" and "100x100" in roi.reason


def test_decoding_from_the_frame_bytes_matches_a_given_image() -> None:
    scene = make_scene(range_m=40.0)
    from services.frames.images import decode_frame

    a = extract_roi(scene.frame, scene.prior, scene.template)
    b = extract_roi(scene.frame, scene.prior, scene.template, image=decode_frame(scene.frame))
    assert a.status == b.status == "ok" and [s.x for s in a.spots] == [s.x for s in b.spots] and "decode" in a.ms
