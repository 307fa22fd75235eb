"""Every bus message: named and versioned, wire and JSON round trips, JSON Schema that validates its JSON."""

from __future__ import annotations

import base64
import json

import jsonschema
import pytest

from schemas import keys
from schemas.base import Message, WireError
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.messages import (
    ALL_MESSAGES,
    CameraFrame,
    ControlPoint,
    DecodeResult,
    GcpObservation,
    Heartbeat,
    LandingMarker,
    LandingTarget,
    LightSpot,
    LogLine,
    NodeMatches,
    RoiResult,
    TargetTelemetry,
)

POSE = CameraPose(lon=114.3, lat=30.5, h=120.0, yaw=10.0, pitch=-90.0, roll=0.0)
CAMERA = CameraIntrinsics(width=4000, height=3000, fx=3000, fy=3000, cx=2000, cy=1500)
SPOT = LightSpot(x=10.5, y=20.5, area=12, peak=250, mean=200, bbox=(8, 18, 13, 23), pixels=[(10, 20), (11, 20)])
ROI = RoiResult(observer="obs-1", vehicle="lmuav-1", frame="f.jpg", t=1.0, status="ok", roi=(0, 0, 64, 32),
                spots=[SPOT], crop=bytes(range(256)) * 24, crop_origin=(0, 0), crop_width=64, crop_height=32,
                pose=POSE, camera=CAMERA)
SAMPLES: list[Message] = [
    TargetTelemetry(vehicle="lmuav-1", t=1.7e9, lon=114.3, lat=30.5, h=50.0, yaw=12.0, fix="rtk_fixed"),
    CameraFrame(vehicle="obs-1", frame="frames/0001.jpg", t=1.7e9, pose=POSE, camera=CAMERA, encoding="bgr8",
                width=4, height=2, image=bytes([0xFB, 0xFF, 0xFE]) * 8),
    ROI,
    NodeMatches(roi=ROI, status="ok", spot_of_led=[0, None], confidence=[0.9, 0.0], nodes_px=[(10.5, 20.5), None]),
    DecodeResult(frame="f.jpg", vehicle="lmuav-1", status="decoded", sequence="0" * 19, check_ok=True, accepted=True),
    GcpObservation(gcp_id="g1", vehicle="lmuav-1", frame="f.jpg", t=1.0, sequence="0" * 19, lon=1, lat=2, h=3,
                   x_px=1, y_px=2),
    Heartbeat(service="recorder", pid=42, t=1.0, uptime_s=3.0, counters={"recorded": 5}),
    ControlPoint(gcp_id="g1", vehicle="lmuav-1", sequence="0" * 19, lon=1, lat=2, h=3, n_photos=3, n_agree=3,
                 confirmed=True),
    LandingTarget(vehicle="lmuav-1", frame="1.png", t=1.0, recognized=True, score=0.9, center_px=(10.0, 20.0),
                  markers={"N": LandingMarker(code="N", centroid_px=(1.0, 2.0), area_px=5.0), "M": None}),
    LogLine(service="roi", t=1.0, level="warning", message="rejected a message", key="observer/obs-1/frame"),
    SPOT,
    LandingMarker(code="LE", centroid_px=(1.0, 2.0), area_px=5.0, contour_px=[(0.0, 0.0), (2.0, 0.0), (1.0, 3.0)]),
]


def test_samples_cover_every_message_type() -> None:
    assert {type(m) for m in SAMPLES} == set(ALL_MESSAGES)


def test_every_message_has_a_unique_versioned_schema_name() -> None:
    names = [m.full_schema_name() for m in ALL_MESSAGES]
    assert len(set(names)) == len(names)
    assert all(n.startswith("lmuav.") and ".v" in n for n in names)


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_wire_and_json_round_trips(message: Message) -> None:
    mtype = type(message)
    assert mtype.from_wire(message.to_wire()) == message
    assert mtype.from_json_bytes(message.to_json_bytes()) == message
    assert json.loads(message.to_json_bytes()) == message.to_json_dict()


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_json_form_validates_against_the_json_schema_with_standard_base64(message: Message) -> None:
    schema = type(message).json_schema()
    body = message.to_json_dict()
    jsonschema.validate(body, schema)
    assert schema["title"] == type(message).full_schema_name()
    if isinstance(message, CameraFrame):
        assert schema["properties"]["image"]["contentEncoding"] == "base64"
        assert base64.b64decode(body["image"], validate=True) == message.image  # not the URL-safe alphabet


def test_raw_frame_travels_without_base64() -> None:
    frame = CameraFrame(vehicle="obs-1", frame="x", t=0, encoding="bgr8", width=400, height=300,
                        image=bytes(400 * 300 * 3))
    wire = frame.to_wire()
    assert len(wire) < len(frame.image) + 1000


def test_wire_rejects_other_schemas_and_truncation() -> None:
    wire = SAMPLES[0].to_wire()
    with pytest.raises(WireError, match="schema"):
        Heartbeat.from_wire(wire)
    with pytest.raises(WireError):
        TargetTelemetry.from_wire(wire[:10])
    frame_wire = SAMPLES[1].to_wire()
    with pytest.raises(WireError, match="blob"):
        CameraFrame.from_wire(frame_wire[:-1])


def test_keys_take_ids_and_map_to_their_message() -> None:
    assert keys.telemetry("lmuav-2") == "lmuav/lmuav-2/telemetry"
    assert keys.message_for_key(keys.frame("obs-1")) is CameraFrame
    assert keys.message_for_key(keys.heartbeat("recorder")) is Heartbeat
    assert keys.message_for_key("observer/obs-1/unknown") is None
    for bad in ("a/b", "*", "", "x y"):
        with pytest.raises(ValueError, match="may hold only"):
            keys.telemetry(bad)
