"""Result files, version 1 (shared/spec/results.md)."""

from __future__ import annotations

import re
from typing import Literal

from pydantic import BaseModel, ConfigDict

Point = tuple[float, float]

_REPAIR = re.compile(r"symbol (\d+) \(confidence [0-9.]+\) repaired from ([0-3]) to ([0-3])")


def repair_note(led: int, confidence: float, read: int, repaired: int) -> str:
    """How lmuav's decoder names, in a line's ``reason``, one symbol it changed to repair a failed check digit
    (results.md has no field for the code as read; ``repairs_in`` reads the note back)."""
    return f"symbol {led} (confidence {confidence:.2f}) repaired from {read} to {repaired} by the check digit"


def repairs_in(reason: str | None) -> list[tuple[int, int, int]]:
    """(symbol, value read, value repaired) of every ``repair_note`` in ``reason``."""
    return [(int(led), int(read), int(repaired)) for led, read, repaired in _REPAIR.findall(reason or "")]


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
