"""A deterministic view of the printed platform for the landing tests (straight down, known pose), and a
check that the helper itself places the markers where its truth says."""

from __future__ import annotations

import math

import cv2
import numpy as np

from lmuav.sim.landing import sheet_textures
from schemas.landing_platform import MARKER_CODES, load_platform

TEXTURE_PX_PER_MM = 2.0


def platform_scene(
    width: int = 1280, height: int = 960, px_per_mm: float = 1.2, angle_deg: float = 30.0,
    centre: tuple[float, float] = (640.0, 480.0), background: tuple[int, int, int] = (118, 124, 121), seed: int = 0,
) -> tuple[np.ndarray, dict[str, tuple[float, float]], float]:
    """(BGR image, marker centroids in px, the platform's angle_deg by the spec's convention).

    The sheet is turned ``angle_deg`` counter-clockwise as seen, so its up axis points at 90 + angle_deg."""
    platform = load_platform()
    tex, _ = sheet_textures(platform.name)[TEXTURE_PX_PER_MM]
    th, tw = tex.shape[:2]
    m = cv2.getRotationMatrix2D((tw / 2, th / 2), angle_deg, px_per_mm / TEXTURE_PX_PER_MM)
    m[:, 2] += np.array(centre) - np.array([tw / 2, th / 2])
    img = np.empty((height, width, 3), np.uint8)
    img[:] = background
    cv2.warpAffine(tex, m, (width, height), dst=img, flags=cv2.INTER_AREA, borderMode=cv2.BORDER_TRANSPARENT)
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    markers = {}
    for code, (x, y) in zip(MARKER_CODES, platform.centroids_mm(), strict=True):
        tx, ty = (x + platform.sheet_mm[0] / 2) * TEXTURE_PX_PER_MM, (-y + platform.sheet_mm[1] / 2) * TEXTURE_PX_PER_MM
        markers[code] = (float(m[0, 0] * tx + m[0, 1] * ty + m[0, 2]), float(m[1, 0] * tx + m[1, 1] * ty + m[1, 2]))
    return img, markers, (90.0 + angle_deg + 180.0) % 360.0 - 180.0


def test_scene_truth_lies_on_the_marker_colours() -> None:
    img, markers, angle = platform_scene(angle_deg=-50.0)
    platform = load_platform()
    for m in platform.markers:
        x, y = markers[m.code]
        if m.code == "N":
            continue  # the triangle's centroid lies inside it, but close to nothing in particular
        got = img[int(round(y)), int(round(x))].astype(float)
        assert np.abs(got - np.array(m.print_srgb[::-1])).max() < 20, m.code
    n, le = np.array(markers["N"]), np.array(markers["LEB"])
    up = le - np.array(markers["LE"])
    assert math.isclose(math.degrees(math.atan2(-up[1], up[0])), angle, abs_tol=0.5)
    assert np.linalg.norm(n - [640, 480]) < 1.0
