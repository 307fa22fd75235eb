"""Landing platform files (shared/spec/landing_platform.json): load and validate."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas.model_files import load_design, read_model_file

DEFAULT_PLATFORM_PATH = Path(__file__).with_name("landing_platform_default.json")
DEFAULT_PLATFORM_NAME = "face-a3"
MARKER_CODES: tuple[str, ...] = ("LEB", "LE", "REB", "RE", "N", "M")
"""The six markers in the published method's order (Tables 2-6 enumerate pairs in this order)."""


class PlatformError(ValueError):
    """A platform file that cannot be used; the message names the file and the problem."""


class LabTarget(BaseModel):
    model_config = ConfigDict(extra="ignore")

    L: float = Field(ge=0, le=100)
    a: float = Field(ge=-128, le=127)
    b: float = Field(ge=-128, le=127)


class PlatformMarker(BaseModel):
    model_config = ConfigDict(extra="ignore")

    code: str
    description: str = ""
    lab_target: LabTarget
    threshold: float = Field(gt=0)
    print_srgb: tuple[int, int, int]
    polygon_mm: list[tuple[float, float]] = Field(min_length=3)
    area_mm2: float | None = None
    centroid_mm: tuple[float, float] | None = None

    @field_validator("print_srgb")
    @classmethod
    def _srgb_range(cls, v: tuple[int, int, int]) -> tuple[int, int, int]:
        if any(not 0 <= c <= 255 for c in v):
            raise ValueError("sRGB components must lie in 0..255")
        return v

    def polygon(self) -> np.ndarray:
        return np.asarray(self.polygon_mm, dtype=float)

    def polygon_area_mm2(self) -> float:
        """Shoelace area of the printed polygon."""
        x, y = self.polygon().T
        return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)

    def polygon_centroid_mm(self) -> tuple[float, float]:
        x, y = self.polygon().T
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        cross = x * yn - xn * y
        a = cross.sum() / 2
        return float(((x + xn) * cross).sum() / (6 * a)), float(((y + yn) * cross).sum() / (6 * a))


class LandingPlatform(BaseModel):
    """Six coloured markers on a white sheet; millimetres, origin at the sheet centre, x right, y up."""

    model_config = ConfigDict(extra="ignore")

    name: str
    version: int = 1
    description: str = ""
    sheet_mm: tuple[float, float]
    background_srgb: tuple[int, int, int] = (255, 255, 255)
    unit_a_mm: float = Field(gt=0)
    markers: list[PlatformMarker]

    @model_validator(mode="after")
    def _check_markers(self) -> LandingPlatform:
        codes = [m.code for m in self.markers]
        if sorted(codes) != sorted(MARKER_CODES):
            raise ValueError(f"markers must be exactly {', '.join(MARKER_CODES)} once each, got {', '.join(codes)}")
        self.markers.sort(key=lambda m: MARKER_CODES.index(m.code))
        half_w, half_h = self.sheet_mm[0] / 2, self.sheet_mm[1] / 2
        for m in self.markers:
            p = m.polygon()
            if np.any(np.abs(p[:, 0]) > half_w + 1e-6) or np.any(np.abs(p[:, 1]) > half_h + 1e-6):
                raise ValueError(f"marker {m.code}: polygon leaves the {self.sheet_mm[0]:g} x {self.sheet_mm[1]:g} mm sheet")
            if m.polygon_area_mm2() <= 0:
                raise ValueError(f"marker {m.code}: polygon has no area")
        return self

    def marker(self, code: str) -> PlatformMarker:
        return self.markers[MARKER_CODES.index(code)]

    def centroids_mm(self) -> np.ndarray:
        """(6, 2) marker centroids computed from the polygons, in MARKER_CODES order."""
        return np.array([m.polygon_centroid_mm() for m in self.markers])

    def areas_mm2(self) -> np.ndarray:
        return np.array([m.polygon_area_mm2() for m in self.markers])


def load_platform(source: str | Path | dict | None = None) -> LandingPlatform:
    """Load a platform: None or the default name -> the project's copy; a path; or an inline object."""
    return load_design(
        source, LandingPlatform, known_name=DEFAULT_PLATFORM_NAME, default=_default_platform, error=PlatformError,
        what="landing platform",
    )


@cache
def _default_platform() -> LandingPlatform:
    return LandingPlatform.model_validate_json(DEFAULT_PLATFORM_PATH.read_text(encoding="utf-8"))


class MarkerProfile(BaseModel):
    """What the recogniser knows of one marker: Table 2 (colour) and Table 3 (shape) of the method."""

    model_config = ConfigDict(extra="ignore")

    code: str
    a: float
    """Target a* (Tl_a)."""
    b: float
    """Target b* (Tl_b)."""
    threshold: float = Field(gt=0)
    """Tl: the segmentation and candidate radius in the a*b* plane."""
    hu: tuple[float, float, float, float, float, float, float]
    """Reference log-scaled Hu moments, sign(h) ln|h|."""
    hu_sigma: tuple[float, float, float, float, float, float, float] | None = None
    """Spread of each moment; when given, D_Hu weighs each difference by 1/sigma (naive Bayes)."""
    ab_cov: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Covariance of the marker's mean (a*, b*) over the training regions (calibration report only)."""


class SheetVerification(BaseModel):
    """The check of a recognised group against the printed sheet (services/landing/verify.py, beyond the
    method): the group's view predicts the sheet's border and the markers' cores, and the native pixels there
    give a factor in 0..1, the product of one linear ramp per cue (1 at or above the cue's ``*_full`` share,
    its ``*_floor`` at or below ``*_none``). A group is reported where the factor reaches ``min_factor``."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    min_factor: float = Field(0.5, ge=0, le=1)
    border_search_mm: float = Field(24.0, gt=0)
    """How far from the predicted outline the border's step is looked for (the view's misfit)."""
    border_contrast: float = Field(15.0, gt=0)
    """The least drop of paperness (8-bit L less twice the chroma) across the border, going outward."""
    min_points: int = Field(8, ge=1)
    """Border profiles in view needed for the border to count."""
    min_core_points: int = Field(3, ge=1)
    """Core points in view needed for a marker's core to count."""
    border_none: float = 0.2
    border_full: float = 0.55
    border_floor: float = Field(0.3, ge=0, le=1)
    cores_none: float = 0.45
    cores_full: float = 0.75
    cores_floor: float = Field(0.1, ge=0, le=1)
    covered_share: float = Field(0.5, ge=0, le=1)
    min_covered_markers: int = Field(3, ge=0, le=6)
    """A group is kept only where at least this many markers have ``covered_share`` of their predicted polygon in
    their colour (the simulator's visibility rule: half a marker's printed area, three markers); 0: off."""


class LandingProfile(BaseModel):
    """A platform profile: colour targets, thresholds, Hu references and the 15/105/105 relation tables.

    Relations enumerate the marker pairs (i < j) in MARKER_CODES order, P = (LEB-LE, LEB-REB, ...,
    N-M); area relation k is area(P_k[0]) / area(P_k[1]); distance and angle relations run over
    pairs of pairs (p < q) of P: d(P_p) / d(P_q) and ang(P_p) - ang(P_q), angles of the line from the
    first to the second marker of a pair in image axes (x right, y down), degrees.
    """

    model_config = ConfigDict(extra="ignore")

    name: str
    source: str = ""
    platform: str = DEFAULT_PLATFORM_NAME
    markers: list[MarkerProfile]
    area_ratio: list[float] = Field(min_length=15, max_length=15)
    distance_ratio: list[float] = Field(min_length=105, max_length=105)
    angle_deg: list[float] = Field(min_length=105, max_length=105)
    area_threshold: float = Field(0.6, gt=0)
    """ArT."""
    distance_threshold: float = Field(0.55, gt=0)
    """DT."""
    angle_threshold_deg: float = Field(40.0, gt=0)
    """AgT."""
    min_region_px: int = Field(50, ge=1)
    max_region_px: int = Field(80000, ge=1)
    score_threshold: float = Field(0.5, ge=0, le=1)
    """P(A)·P(B) needed to report the platform (the method: 0.5)."""
    min_relation_score: float = Field(0.8, ge=0, le=1)
    """P(B) needed as well. The method has none (0): with six markers, P(A) = 1 lets scattered clutter whose
    relations half hold reach 0.5; a real platform's relations hold far better (the paper's examples: P(B)
    of 0.83-1.0), so 0.8 removes such false positives."""
    sheet_verification: SheetVerification = Field(default_factory=SheetVerification)
    notes: list[str] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> LandingProfile:
        codes = [m.code for m in self.markers]
        if sorted(codes) != sorted(MARKER_CODES):
            raise ValueError(f"profile markers must be exactly {', '.join(MARKER_CODES)}, got {', '.join(codes)}")
        self.markers.sort(key=lambda m: MARKER_CODES.index(m.code))
        if self.min_region_px > self.max_region_px:
            raise ValueError("min_region_px exceeds max_region_px")
        return self

    def marker(self, code: str) -> MarkerProfile:
        return self.markers[MARKER_CODES.index(code)]


def read_profile(path: str | Path) -> LandingProfile:
    return read_model_file(Path(path), LandingProfile, PlatformError, "landing profile")
