"""LED template files (shared/spec/led_template.json): load and validate."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.model_files import load_design

DEFAULT_TEMPLATE_PATH = Path(__file__).with_name("led_template_default.json")
DEFAULT_TEMPLATE_NAME = "lmuav-x4-19"
MAX_LEVER_ARM_M = 3.0
"""Larger offsets between the GNSS antenna and the LED array are a unit mistake (mm for m), not a drone."""


class TemplateError(ValueError):
    """A template file that cannot be used; the message names the file and the problem."""


class LedSpec(BaseModel):
    model_config = ConfigDict(extra="ignore")

    index: int = Field(ge=0)
    role: Literal["direction", "data"]
    digit: int | None = None
    arm: str | None = None
    xy: tuple[float, float]


class LedTemplate(BaseModel):
    """The LED layout in template units (adjacent LEDs on an arm 1 unit apart), body frame x right, y forward."""

    model_config = ConfigDict(extra="ignore")

    name: str
    version: int = 1
    description: str = ""
    unit_m: float = Field(gt=0)
    led_height_m: float = 0.0
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Body-frame offset (x right, y forward, z up) from the GNSS antenna to the array origin."""
    reference_point: str = ""
    leds: list[LedSpec]

    @model_validator(mode="after")
    def _check_layout(self) -> LedTemplate:
        if any(not math.isfinite(v) or abs(v) > MAX_LEVER_ARM_M for v in self.lever_arm_m):
            raise ValueError(f"lever_arm_m {self.lever_arm_m} must be finite metres within ±{MAX_LEVER_ARM_M}")
        if any(not all(math.isfinite(v) for v in led.xy) for led in self.leds):
            raise ValueError("LED positions must be finite numbers")
        idx = [led.index for led in self.leds]
        if sorted(idx) != list(range(len(idx))):
            raise ValueError(f"LED indices must be 0..{len(idx) - 1} each once, got {sorted(idx)}")
        self.leds.sort(key=lambda led: led.index)
        if self.leds[0].role != "direction" or any(led.role != "data" for led in self.leds[1:]):
            raise ValueError("index 0 must be the direction LED and every other LED a data LED")
        for led in self.leds[1:]:
            if led.digit is not None and led.digit != led.index:
                raise ValueError(f"LED {led.index} carries digit {led.digit}; data LED i must carry digit d_i")
        pts = self.xy_units()
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        np.fill_diagonal(d, np.inf)
        if d.min() <= 1e-6:
            raise ValueError("two LEDs share a position")
        return self

    @property
    def n_leds(self) -> int:
        return len(self.leds)

    @property
    def n_data(self) -> int:
        return len(self.leds) - 1

    def xy_units(self) -> np.ndarray:
        """(N, 2) LED positions in template units, row i = template index i."""
        return np.array([led.xy for led in self.leds], dtype=float)

    def xy_m(self) -> np.ndarray:
        """(N, 2) LED positions in metres in the body frame (x right, y forward)."""
        return self.xy_units() * self.unit_m

    def min_spacing_units(self) -> float:
        pts = self.xy_units()
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        np.fill_diagonal(d, np.inf)
        return float(d.min())

    def extent_radius_m(self) -> float:
        return float(np.linalg.norm(self.xy_m(), axis=1).max())


def load_template(source: str | Path | dict | None = None) -> LedTemplate:
    """Load a template: None or the default name -> the project's copy; a path; or an inline object."""
    return load_design(
        source, LedTemplate, known_name=DEFAULT_TEMPLATE_NAME, default=_default_template, error=TemplateError,
        what="LED template",
    )


@cache
def _default_template() -> LedTemplate:
    return LedTemplate.model_validate_json(DEFAULT_TEMPLATE_PATH.read_text(encoding="utf-8"))
