"""Every message that crosses the bus. Each has a schema name and version (see base.Message)."""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from schemas.base import Message
from schemas.camera import CameraIntrinsics, CameraPose

Point = tuple[float, float]
Box = tuple[float, float, float, float]


class FixQuality(StrEnum):
    """GNSS fix state, ordered from worst to best (MAVLink GPS_FIX_TYPE / NMEA GGA quality)."""

    none = "none"
    fix_2d = "2d"
    fix_3d = "3d"
    dgps = "dgps"
    rtk_float = "rtk_float"
    rtk_fixed = "rtk_fixed"


class TargetTelemetry(Message):
    """What the light-marker UAV sends over the link (and shows on its LEDs)."""

    schema_name = "lmuav.TargetTelemetry"
    schema_version = 1

    vehicle: str
    t: float
    """GNSS time, seconds since the Unix epoch."""
    lon: float
    lat: float
    h: float
    """Ellipsoidal height of the GNSS antenna, metres."""
    yaw: float | None = None
    """Heading of the body +y (template forward) axis, degrees clockwise from north."""
    pitch: float | None = None
    roll: float | None = None
    fix: FixQuality = FixQuality.none
    h_acc_m: float | None = None
    v_acc_m: float | None = None
    speed_mps: float | None = None
    satellites: int | None = None
    source: str = ""
    deployment_id: str | None = None
    """Changes whenever the vehicle starts moving; every photo of one hover shares it."""
    latched: bool = False
    shown_sequence: str | None = None
    """The 19-symbol code the LEDs show (check digit first); None while no valid code is shown."""
    shown_lon: float | None = None
    shown_lat: float | None = None
    shown_h: float | None = None
    """The array origin position that ``shown_sequence`` encodes."""
    led_state: Literal["code", "no_fix", "standby", "link_lost", "off"] = "off"
    """standby: a good fix but the vehicle moves, so no code is shown (see services/telemetry)."""

    @field_validator("lon", "lat", "h", "t")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be finite")
        return v


RAW_CHANNELS = {"bgr8": 3, "rgb8": 3, "mono8": 1}
"""Channels of each raw CameraFrame encoding."""


class SharedImage(BaseModel):
    """Where a raw frame's pixels lie in its host's shared memory (services.runtime.frame_ring).

    Consumers on that host read them in place; no copy travels over the bus."""

    host: str
    """Boot id of the host whose /dev/shm holds the ring."""
    ring: str
    """File name of the ring under /dev/shm."""
    token: str
    """The ring's random token (hex): a file of that name in another container is not this ring."""
    slot: int = Field(ge=0)
    offset: int = Field(ge=0)
    length: int = Field(gt=0)
    generation: int = Field(ge=0)
    """The slot's generation when the frame was committed; a changed one means the slot was reused."""


class CameraFrame(Message):
    """One photo of the observer (or the landing camera) with its pose and intrinsics.

    Raw frames between processes of one host may leave ``image`` empty and put their pixels in
    shared memory instead (``shared``)."""

    schema_name = "lmuav.CameraFrame"
    schema_version = 1

    vehicle: str
    """The vehicle whose camera took it."""
    frame: str
    """Stable name of the photo, e.g. the dataset path 'frames/0001.jpg'."""
    index: int = 0
    t: float
    pose: CameraPose | None = None
    camera: CameraIntrinsics | None = None
    encoding: Literal["jpeg", "png", "bgr8", "rgb8", "mono8"]
    width: int | None = None
    height: int | None = None
    """Required for raw encodings."""
    image: bytes
    pose_sigma_m: float = 0.05
    attitude_sigma_deg: float = 1.0
    shared: SharedImage | None = None
    """Set when the pixels are in shared memory (``image`` is then empty)."""

    @model_validator(mode="after")
    def _shared_is_raw(self) -> CameraFrame:
        if self.shared is None:
            return self
        channels = RAW_CHANNELS.get(self.encoding)
        if channels is None or not self.width or not self.height:
            raise ValueError("a frame in shared memory must be raw (bgr8, rgb8, mono8) with width and height")
        if self.shared.length != self.width * self.height * channels:
            raise ValueError(f"shared frame of {self.shared.length} bytes is not {self.width}x{self.height}x{channels}")
        if self.image:
            raise ValueError("a frame in shared memory carries no image bytes")
        return self


class LightSpot(Message):
    """A light spot found in an ROI, in full-image pixel coordinates."""

    schema_name = "lmuav.LightSpot"
    schema_version = 1

    x: float
    y: float
    area: float
    peak: float
    """Peak brightness 0..255."""
    mean: float
    bbox: tuple[int, int, int, int]
    """x0, y0, x1, y1 (exclusive) in full-image pixels."""
    pixels: list[tuple[int, int]] = Field(default_factory=list)
    """The spot's mask as full-image (x, y) pixels."""
    score: float = 1.0


class RoiResult(Message):
    """Coarse localisation and light spots for one frame and one target vehicle."""

    schema_name = "lmuav.RoiResult"
    schema_version = 1

    observer: str
    vehicle: str
    frame: str
    index: int = 0
    t: float
    status: Literal["ok", "no_target", "too_few_leds", "error"]
    reason: str | None = None
    roi: Box | None = None
    prior_center_px: Point | None = None
    prior: TargetTelemetry | None = None
    pose: CameraPose | None = None
    camera: CameraIntrinsics | None = None
    spots: list[LightSpot] = Field(default_factory=list)
    crop: bytes | None = None
    """The ROI as raw BGR8 pixels (crop_width x crop_height), for colour classification."""
    crop_origin: tuple[int, int] | None = None
    crop_width: int | None = None
    crop_height: int | None = None
    ms: dict[str, float] = Field(default_factory=dict)
    """Per-stage processing times in milliseconds."""


class NodeMatches(Message):
    """Which light spot is which template LED."""

    schema_name = "lmuav.NodeMatches"
    schema_version = 1

    roi: RoiResult
    status: Literal["ok", "no_target", "too_few_leds", "error"]
    reason: str | None = None
    spot_of_led: list[int | None] = Field(default_factory=list)
    """Template index -> index into roi.spots, or None."""
    confidence: list[float] = Field(default_factory=list)
    nodes_px: list[Point | None] = Field(default_factory=list)
    homography: list[list[float]] | None = None
    """3x3, template units -> full-image pixels."""
    center_px: Point | None = None
    method: str = ""
    ms: dict[str, float] = Field(default_factory=dict)


class DecodeResult(Message):
    """One frame's decode: the fields of shared/spec/results.md plus what the GCP store and viewer need."""

    schema_name = "lmuav.DecodeResult"
    schema_version = 1

    frame: str
    vehicle: str
    status: Literal["decoded", "too_few_leds", "no_target", "error"]
    leds_detected: int = 0
    roi: Box | None = None
    nodes_px: list[Point | None] = Field(default_factory=list)
    sequence: str | None = None
    check_ok: bool | None = None
    accepted: bool = False
    lon: float | None = None
    lat: float | None = None
    h: float | None = None
    center_px: Point | None = None
    reason: str | None = None
    ms: float = 0.0
    # beyond results.md
    observer: str = ""
    index: int = 0
    t: float = 0.0
    symbol_confidence: list[float] | None = None
    symbols: list[int | None] | None = None
    """A partial reading (status ``too_few_leds``): each symbol read (0-3), None where its LED was not matched;
    confidences in ``symbol_confidence``. The GCP store votes on the symbols read; results.md has no field for it."""
    read_sequence: str | None = None
    """Where a failed check digit was repaired: the code as read (``sequence`` holds the repair); None otherwise.
    The GCP store votes with it, since photos that share a misreading get the same repair."""
    deployment_id: str | None = None
    reprojection_px: float | None = None
    code_error: float | None = None
    """The decoder's estimate of the probability that the code read is wrong (per-symbol error rates through the check
    digit; for a filled hidden digit, any symbol error); None where the check digit failed."""
    cycle_posterior: float | None = None
    """The decoder's posterior of the code cycle it chose for the position (the prior, projection and range weighed
    over the neighbouring cycles); the GCP store trusts an unaccepted photo's position only where it is sure."""
    pose: CameraPose | None = None
    camera: CameraIntrinsics | None = None
    stage_ms: dict[str, float] = Field(default_factory=dict)

    def result_line(self) -> dict:
        """The line of results.jsonl, exactly the fields of shared/spec/results.md."""
        from schemas.results import DecodeResultLine

        return DecodeResultLine.model_validate(self.model_dump(include=set(DecodeResultLine.model_fields))).model_dump(
            mode="json"
        )


class GcpObservation(Message):
    """One photo's observation of a control point (accepted decode)."""

    schema_name = "lmuav.GcpObservation"
    schema_version = 1

    gcp_id: str
    deployment_id: str | None = None
    vehicle: str
    frame: str
    t: float
    sequence: str
    lon: float | None
    lat: float | None
    h: float | None
    """The photo's own decoded position; None for a partial reading, which has no full code to recover it from."""
    x_px: float | None = None
    y_px: float | None = None
    """Image point of the array origin (OpenCV convention: the top-left pixel's centre is 0, 0)."""
    quality: float = 1.0
    observer: str = ""
    outlier_reason: str | None = None
    """Set when the consensus over the deployment's photos outvoted this photo's reading."""


class ControlPoint(Message):
    """A control point confirmed by consensus over several photos of one deployment."""

    schema_name = "lmuav.ControlPoint"
    schema_version = 1

    gcp_id: str
    vehicle: str
    deployment_id: str | None = None
    sequence: str
    lon: float | None
    lat: float | None
    h: float | None
    """None only for an unconfirmed point whose photos carry no position (partial readings alone)."""
    spread_m: float = 0.0
    n_photos: int = 0
    n_agree: int = 0
    confirmed: bool = False
    reason: str | None = None
    """Why the control point is not confirmed (None when it is)."""
    observations: list[GcpObservation] = Field(default_factory=list)
    """The photos that agree with the consensus (the pixel observations an export writes)."""
    outliers: list[GcpObservation] = Field(default_factory=list)


class LandingMarker(Message):
    schema_name = "lmuav.LandingMarker"
    schema_version = 1

    code: str
    centroid_px: Point
    area_px: float
    contour_px: list[Point] = Field(default_factory=list)


class LandingTarget(Message):
    """The landing recogniser's result for one downward-camera frame."""

    schema_name = "lmuav.LandingTarget"
    schema_version = 1

    vehicle: str
    frame: str
    t: float
    recognized: bool
    score: float
    center_px: Point | None = None
    angle_deg: float | None = None
    markers: dict[str, LandingMarker | None] = Field(default_factory=dict)
    resolution: tuple[int, int] | None = None
    angle_x_rad: float | None = None
    angle_y_rad: float | None = None
    distance_m: float | None = None
    ms: float = 0.0


class Heartbeat(Message):
    schema_name = "lmuav.Heartbeat"
    schema_version = 1

    service: str
    role: str = ""
    host: str = ""
    pid: int
    t: float
    uptime_s: float
    state: Literal["starting", "running", "stopping"] = "running"
    counters: dict[str, int] = Field(default_factory=dict)


class LogLine(Message):
    schema_name = "lmuav.LogLine"
    schema_version = 1

    service: str
    t: float
    level: Literal["debug", "info", "warning", "error"]
    message: str
    key: str | None = None


ALL_MESSAGES: tuple[type[Message], ...] = (
    TargetTelemetry,
    CameraFrame,
    LightSpot,
    RoiResult,
    NodeMatches,
    DecodeResult,
    GcpObservation,
    ControlPoint,
    LandingMarker,
    LandingTarget,
    Heartbeat,
    LogLine,
)
