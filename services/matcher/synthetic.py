"""Random matching problems: the template seen by a pinhole camera from above, with noise, extra and missing spots.

Used by the unit tests, the benchmark and ``lmuav eval-matching --synthetic``; no images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.matcher.homography import apply, jacobian


@dataclass
class SyntheticView:
    spots_px: np.ndarray
    """(m, 2) observed centroids in pixels (shuffled)."""
    truth_spot_of: np.ndarray
    """Template index -> spot index, -1 for a hidden LED."""
    truth_px: np.ndarray
    """(n, 2) true image points of all LEDs, visible or not."""
    homography: np.ndarray
    center_px: np.ndarray
    rotation: float
    """True rotation of template directions into image up-coordinates at the origin (rad)."""


def view_homography(
    rng: np.random.Generator,
    *,
    px_per_unit: float,
    tilt_deg: float,
    image_size: tuple[int, int] = (4000, 3000),
) -> np.ndarray:
    """Template units -> pixels for a camera above the plane, tilted by ``tilt_deg``, random heading and position."""
    f = 3000.0
    tilt = math.radians(tilt_deg)
    az = rng.uniform(0, 2 * math.pi)
    dist = f / px_per_unit
    c = dist * np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    z = -c / np.linalg.norm(c)
    helper = np.array([math.cos(rng.uniform(0, 2 * math.pi)), math.sin(rng.uniform(0, 2 * math.pi)), 0.3])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    t = -r @ c
    cx = rng.uniform(0.2, 0.8) * image_size[0]
    cy = rng.uniform(0.2, 0.8) * image_size[1]
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    h = k @ np.column_stack([r[:, 0], r[:, 1], t])
    return h / h[2, 2]


def random_view(
    template_xy: np.ndarray,
    rng: np.random.Generator,
    *,
    px_per_unit: tuple[float, float] = (8.0, 30.0),
    tilt_deg: tuple[float, float] = (0.0, 35.0),
    noise_px: float = 0.3,
    n_extra: tuple[int, int] = (0, 6),
    n_missing: tuple[int, int] = (0, 0),
    keep_direction: bool = True,
) -> SyntheticView:
    n = len(template_xy)
    h = view_homography(rng, px_per_unit=rng.uniform(*px_per_unit), tilt_deg=rng.uniform(*tilt_deg))
    truth_px = apply(h, template_xy)
    visible = np.ones(n, dtype=bool)
    k_missing = int(rng.integers(n_missing[0], n_missing[1] + 1))
    pool = np.arange(1 if keep_direction else 0, n)
    visible[rng.choice(pool, size=min(k_missing, len(pool)), replace=False)] = False
    points = [truth_px[visible] + rng.normal(scale=noise_px, size=(int(visible.sum()), 2))]
    unit = float(np.median(np.linalg.norm(np.diff(truth_px[1:6], axis=0), axis=1)))
    lo, hi = truth_px.min(axis=0) - 1.5 * unit, truth_px.max(axis=0) + 1.5 * unit
    extras: list[np.ndarray] = []
    for _ in range(int(rng.integers(n_extra[0], n_extra[1] + 1))):
        for _try in range(50):
            p = rng.uniform(lo, hi)
            near = np.vstack([truth_px, *extras]) if extras else truth_px
            if np.min(np.linalg.norm(near - p, axis=1)) > 0.6 * unit:
                extras.append(p[None])
                break
    spots = np.vstack(points + extras)
    order = rng.permutation(len(spots))
    spots = spots[order]
    position = np.empty(len(order), dtype=int)
    position[order] = np.arange(len(order))
    truth_spot_of = np.full(n, -1)
    truth_spot_of[np.flatnonzero(visible)] = position[: int(visible.sum())]
    j = jacobian(h, np.zeros(2))
    fwd = j @ np.array([0.0, 1.0])
    rotation = math.atan2(-fwd[1], fwd[0]) - math.pi / 2
    return SyntheticView(spots, truth_spot_of, truth_px, h, apply(h, np.zeros((1, 2)))[0], rotation)
