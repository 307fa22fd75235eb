"""Camera intrinsics and pose, exactly as shared/spec/dataset.md defines them."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


class CameraIntrinsics(BaseModel):
    """OpenCV pinhole camera with the OpenCV (k1, k2, p1, p2, k3) distortion model."""

    model_config = ConfigDict(extra="ignore")

    model: Literal["opencv"] = "opencv"
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    dist: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0], min_length=4, max_length=8)

    @field_validator("fx", "fy", "cx", "cy")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be finite")
        return v


class CameraPose(BaseModel):
    """Gimbal pose: WGS84 position (ellipsoidal h) and yaw/pitch/roll in degrees (DJI convention)."""

    model_config = ConfigDict(extra="ignore")

    lon: float = Field(ge=-180, le=180)
    lat: float = Field(ge=-90, le=90)
    h: float
    yaw: float
    pitch: float = Field(ge=-90.0001, le=90.0001)
    roll: float

    @field_validator("lon", "lat", "h", "yaw", "pitch", "roll")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be finite (got NaN or infinity)")
        return v
