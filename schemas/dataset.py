"""Dataset layouts, version 1 (shared/spec/dataset.md): manifests and per-line records."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.camera import CameraIntrinsics, CameraPose

Point = tuple[float, float]


class Encoding(BaseModel):
    model_config = ConfigDict(extra="ignore")

    digits: tuple[int, int, int] = (5, 6, 7)
    resolution: tuple[float, float, float] = (1e-7, 1e-7, 0.01)


class FlightManifest(BaseModel):
    """dataset.json of an LMUAV flight dataset."""

    model_config = ConfigDict(extra="ignore")

    kind: Literal["lmuav-flight"]
    version: Literal[1]
    camera: CameraIntrinsics
    led_template: str | dict[str, Any] = "lmuav-x4-19"
    encoding: Encoding = Field(default_factory=Encoding)


class FrameRecord(BaseModel):
    """A line of frames.jsonl."""

    model_config = ConfigDict(extra="ignore")

    frame: str
    t: float
    camera: CameraPose


class TelemetryRecord(BaseModel):
    """A line of telemetry.jsonl."""

    model_config = ConfigDict(extra="ignore")

    t: float
    vehicle: str
    lon: float
    lat: float
    h: float
    yaw: float | None = None


class FlightTruth(BaseModel):
    """A line of truth.jsonl of a flight dataset (evaluation only)."""

    model_config = ConfigDict(extra="ignore")

    frame: str
    vehicle: str
    in_view: bool
    sequence: str | None = None
    lon: float | None = None
    lat: float | None = None
    h: float | None = None
    center_px: Point | None = None
    leds_px: list[Point | None] = Field(default_factory=list)
    range_m: float | None = None
    tags: dict[str, Any] = Field(default_factory=dict)


class LandingManifest(BaseModel):
    """dataset.json of a landing image set."""

    model_config = ConfigDict(extra="ignore")

    kind: Literal["landing"]
    version: Literal[1]
    platform: str | dict[str, Any] = "face-a3"
    camera: CameraIntrinsics | None = None


class LandingTruth(BaseModel):
    """A line of truth.jsonl of a landing image set."""

    model_config = ConfigDict(extra="ignore")

    image: str
    visible: bool
    markers_px: dict[str, Point | None] = Field(default_factory=dict)
    center_px: Point | None = None
    angle_deg: float | None = None
    distance_m: float | None = None
    inclination_deg: float | None = None
    lighting: Literal["sunny", "cloudy", "shade", "indoor"] | None = None
    tags: dict[str, Any] = Field(default_factory=dict)
