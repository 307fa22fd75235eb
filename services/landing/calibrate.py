"""Learn a profile from labelled images: Lab targets, thresholds and Hu references (naive Bayes means and
covariances of the regions at the truth marker centroids, as the method trained Tables 2 and 3)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from schemas.dataset import LandingTruth
from schemas.landing_platform import MARKER_CODES, LandingProfile, MarkerProfile
from services.landing.detector import ImageSource, level_reduction, level_sizes
from services.landing.segment import ab_lookup_table, segment

THRESHOLD_SIGMAS = 3.0
"""Tl = the radius holding the training regions: mean distance + 3 standard deviations of it."""
MIN_SAMPLES = 5


class CalibrationError(ValueError):
    pass


@dataclass
class MarkerSamples:
    ab: list[tuple[float, float]]
    hu: list[np.ndarray]


def _loose_profile(base: LandingProfile) -> LandingProfile:
    """The base profile with every radius widened, so that training regions are found even off target."""
    markers = [m.model_copy(update={"threshold": m.threshold * 1.2}) for m in base.markers]
    return base.model_copy(update={"markers": markers})


def collect(
    images: Iterable[tuple[bytes, LandingTruth]], base: LandingProfile, advance: Callable[[], None] | None = None,
) -> dict[str, MarkerSamples]:
    """For each visible truth marker, the region at the first pyramid level that contains its centroid and
    whose mean colour lies on the marker's colour disc (widened by ``_loose_profile``)."""
    loose = _loose_profile(base)
    table = ab_lookup_table(loose)
    samples = {c: MarkerSamples([], []) for c in MARKER_CODES}
    for data, truth in images:
        if advance is not None:
            advance()
        if not truth.visible:
            continue
        source = ImageSource(data)
        source.reduce = level_reduction(source.width, source.height)
        wanted = {c: p for c, p in truth.markers_px.items() if p is not None}
        for size in level_sizes(source.width, source.height):
            img = source.level(size)
            sx, sy = source.width / img.shape[1], source.height / img.shape[0]
            seg = segment(img, loose, table)
            for code, (u, v) in list(wanted.items()):
                x, y = (u + 0.5) / sx - 0.5, (v + 0.5) / sy - 0.5
                m = loose.markers[MARKER_CODES.index(code)]
                for reg in seg.regions:
                    x0, y0, x1, y1 = reg.bbox
                    # a region off the marker's (widened) colour disc is its washed-out rim or another marker's
                    # colour, not a training sample of it: a finer level may show its ink
                    if np.hypot(reg.mean_a - m.a, reg.mean_b - m.b) >= m.threshold:
                        continue
                    if x0 <= x < x1 and y0 <= y < y1 and np.hypot(reg.centroid[0] - x, reg.centroid[1] - y) < 0.25 * max(x1 - x0, y1 - y0) + 1:
                        samples[code].ab.append((reg.mean_a, reg.mean_b))
                        samples[code].hu.append(reg.hu)
                        del wanted[code]
                        break
            if not wanted:
                break
    return samples


def fit_profile(samples: dict[str, MarkerSamples], base: LandingProfile, name: str = "calibrated") -> LandingProfile:
    """Means and covariances per marker; Tl from the spread; relations kept from ``base``."""
    markers = []
    for code in MARKER_CODES:
        s = samples[code]
        if len(s.ab) < MIN_SAMPLES:
            raise CalibrationError(f"marker {code}: only {len(s.ab)} labelled regions found (need {MIN_SAMPLES})")
        ab = np.array(s.ab)
        hu = np.array(s.hu)
        mean = ab.mean(0)
        cov = np.cov(ab.T)
        dist = np.hypot(*(ab - mean).T)
        threshold = float(np.clip(dist.mean() + THRESHOLD_SIGMAS * dist.std(), 8.0, 40.0))
        markers.append(MarkerProfile(
            code=code, a=round(float(mean[0]), 2), b=round(float(mean[1]), 2), threshold=round(threshold, 2),
            hu=tuple(float(v) for v in hu.mean(0)), hu_sigma=tuple(float(v) for v in np.maximum(hu.std(0), 0.05)),
            ab_cov=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
        ))
    counts = ", ".join(f"{c} {len(samples[c].ab)}" for c in MARKER_CODES)
    return base.model_copy(update={"name": name, "source": f"calibrated from labelled images ({counts} regions)", "markers": markers})
