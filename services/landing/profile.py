"""Platform profiles: the relation tables computed from a platform design, and the paper's printed tables."""

from __future__ import annotations

import itertools
import json
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from schemas.landing_platform import (
    DEFAULT_PLATFORM_NAME,
    MARKER_CODES,
    LandingPlatform,
    LandingProfile,
    MarkerProfile,
    PlatformError,
    load_platform,
    read_profile,
)

PAPER_PROFILE_PATH = Path(__file__).with_name("profiles") / "paper.json"
PROFILE_NAMES = ("design", "paper")

PAIRS: tuple[tuple[int, int], ...] = tuple(itertools.combinations(range(6), 2))
"""The 15 marker pairs (i < j) in MARKER_CODES order: area relations Ar01..Ar15."""
PAIR_PAIRS: tuple[tuple[int, int], ...] = tuple(itertools.combinations(range(15), 2))
"""The 105 pairs of pairs (p < q): distance relations Dst001..Dst105 and angle relations Ang001..Ang105."""

HU_FLOOR = 1e-15
"""|h| below this is clipped before the log so degenerate moments of symmetric shapes stay finite."""


def pair_name(k: int) -> str:
    i, j = PAIRS[k]
    return f"{MARKER_CODES[i]}_{MARKER_CODES[j]}"


def log_hu(moments: dict[str, float]) -> np.ndarray:
    """The seven Hu moments scaled as the method's Table 3: sign(h) ln|h|."""
    return signed_log(cv2.HuMoments(moments).ravel())


def signed_log(h: np.ndarray) -> np.ndarray:
    return np.sign(h) * np.log(np.maximum(np.abs(h), HU_FLOOR))


def image_axes(points_mm: np.ndarray) -> np.ndarray:
    """Sheet millimetres (y up) -> zenithal image axes (y down)."""
    return points_mm * np.array([1.0, -1.0])


def relation_values(centroids_img: np.ndarray, areas: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observed area ratios (15), distance ratios (105) and angle differences (105, degrees, wrapped
    to (-180, 180]) for six markers; NaN wherever a marker involved is missing (NaN centroid/area)."""
    i, j = np.array(PAIRS).T
    area_ratio = areas[i] / areas[j]
    vec = centroids_img[j] - centroids_img[i]
    dist = np.hypot(vec[:, 0], vec[:, 1])
    ang = np.degrees(np.arctan2(vec[:, 1], vec[:, 0]))
    p, q = np.array(PAIR_PAIRS).T
    with np.errstate(divide="ignore", invalid="ignore"):
        dist_ratio = dist[p] / dist[q]
    return area_ratio, dist_ratio, wrap_deg(ang[p] - ang[q])


def wrap_deg(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def design_relations(platform: LandingPlatform) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return relation_values(image_axes(platform.centroids_mm()), platform.areas_mm2())


def _view_homographies() -> list[np.ndarray]:
    """Sheet-mm -> pixel homographies of a camera seeing the sheet from 0 to 60 deg off vertical."""
    f, dist_mm = 1500.0, 1200.0
    k = np.array([[f, 0, 800], [0, f, 800], [0, 0, 1.0]])
    views = []
    for incl in (0, 20, 40, 60):
        for az in range(0, 360, 45 if incl else 360):
            t, a = np.radians(incl), np.radians(az)
            cam = dist_mm * np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
            fwd = -cam / np.linalg.norm(cam)
            up = np.array([0.0, 1.0, 0.0]) if incl == 0 else np.array([0.0, 0.0, 1.0])
            right = np.cross(fwd, up)
            right /= np.linalg.norm(right)
            down = np.cross(fwd, right)
            r = np.stack([right, down, fwd])
            tvec = -r @ cam
            views.append(k @ np.column_stack([r[:, 0], r[:, 1], tvec]))
    return views


def design_hu(platform: LandingPlatform) -> tuple[np.ndarray, np.ndarray]:
    """Mean and spread of each marker's log-Hu moments over views of the design from 0-60 deg."""
    views = _view_homographies()
    means, sigmas = [], []
    for m in platform.markers:
        samples = []
        for h in views:
            pts = cv2.perspectiveTransform(m.polygon().reshape(-1, 1, 2), h).reshape(-1, 2)
            pts -= pts.min(0) - 4
            mask = np.zeros((int(pts[:, 1].max()) + 8, int(pts[:, 0].max()) + 8), np.uint8)
            cv2.fillPoly(mask, [np.round(pts * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
            samples.append(log_hu(cv2.moments(mask, binaryImage=True)))
        s = np.array(samples)
        means.append(s.mean(0))
        sigmas.append(np.maximum(s.std(0), 0.05))
    return np.array(means), np.array(sigmas)


def design_profile(platform: LandingPlatform) -> LandingProfile:
    """Everything from the design file: its Lab targets and thresholds, Hu of rendered views, the relations."""
    areas, dists, angles = design_relations(platform)
    hu, hu_sigma = design_hu(platform)
    markers = [
        MarkerProfile(
            code=m.code, a=m.lab_target.a, b=m.lab_target.b, threshold=m.threshold,
            hu=tuple(hu[i]), hu_sigma=tuple(hu_sigma[i]),
        )
        for i, m in enumerate(platform.markers)
    ]
    return LandingProfile(
        name="design", source=f"computed from the platform design {platform.name!r}", platform=platform.name,
        markers=markers, area_ratio=areas.tolist(), distance_ratio=dists.tolist(), angle_deg=angles.tolist(),
    )


def paper_profile(platform: LandingPlatform | None = None) -> LandingProfile:
    """The printed Tables 2-6; the angles the source text lost come from the (zenithal) design."""
    data = json.loads(PAPER_PROFILE_PATH.read_text(encoding="utf-8"))
    printed = data.pop("angle_deg_printed")
    _, _, design_angles = design_relations(platform or load_platform(DEFAULT_PLATFORM_NAME))
    data["angle_deg"] = [*printed, *design_angles[len(printed):].tolist()]
    return LandingProfile.model_validate(data)


@cache
def _default_design_profile() -> LandingProfile:
    return design_profile(load_platform(DEFAULT_PLATFORM_NAME))


def load_profile(source: str | Path | None = None, platform: LandingPlatform | None = None) -> LandingProfile:
    """'design' (default: from the platform file), 'paper', or a profile JSON file (from `calibrate`)."""
    if source is None or source == "design":
        if platform is None or platform.name == DEFAULT_PLATFORM_NAME:
            return _default_design_profile()
        return design_profile(platform)
    if source == "paper":
        return paper_profile(platform)
    path = Path(source)
    if not path.is_file():
        raise PlatformError(f"{path}: no such profile file (and not one of {', '.join(PROFILE_NAMES)})")
    return read_profile(path)
