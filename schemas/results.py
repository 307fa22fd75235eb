"""Result files, version 1 (shared/spec/results.md)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

Point = tuple[float, float]


class DecodeResultLine(BaseModel):
    """One line of an LMUAV results.jsonl."""

    model_config = ConfigDict(extra="ignore")

    frame: str
    vehicle: str
    status: Literal["decoded", "too_few_leds", "no_target", "error"]
    leds_detected: int
    roi: tuple[float, float, float, float] | None
    nodes_px: list[Point | None]
    sequence: str | None
    check_ok: bool | None
    accepted: bool
    lon: float | None
    lat: float | None
    h: float | None
    center_px: Point | None
    reason: str | None
    ms: float


class LandingMarkerResult(BaseModel):
    model_config = ConfigDict(extra="ignore")

    centroid_px: Point
    area_px: float


class LandingResultLine(BaseModel):
    """One line of a landing results.jsonl."""

    model_config = ConfigDict(extra="ignore")

    image: str
    recognized: bool
    score: float
    center_px: Point | None
    angle_deg: float | None
    markers: dict[str, LandingMarkerResult | None]
    resolution: tuple[int, int] | None
    ms: float
