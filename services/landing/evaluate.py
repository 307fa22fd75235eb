"""Scoring landing results against truth by shared/spec/results.md's rule, split by condition."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from schemas.dataset import LandingTruth
from schemas.landing_platform import MARKER_CODES
from schemas.results import LandingResultLine

MATCH_FRACTION = 0.25
"""A marker counts where it lies within 0.25 a (a = truth distance N to LE, in pixels) of its truth centroid."""
MIN_CORRECT_MARKERS = 3


def correct_markers(result: LandingResultLine, truth: LandingTruth) -> int:
    """How many reported markers lie within 0.25 a of their truth centroid."""
    n, le = truth.markers_px.get("N"), truth.markers_px.get("LE")
    if n is None or le is None:
        # a hidden N or LE: take a from the truth centre and the design's LE offset of one unit
        pts = {c: p for c, p in truth.markers_px.items() if p is not None}
        a = _unit_from_truth(pts, truth.center_px)
    else:
        a = math.dist(n, le)
    if a is None or a <= 0:
        return 0
    hits = 0
    for code in MARKER_CODES:
        got, want = result.markers.get(code), truth.markers_px.get(code)
        if got is not None and want is not None and math.dist(got.centroid_px, want) <= MATCH_FRACTION * a:
            hits += 1
    return hits


def _unit_from_truth(pts: dict[str, tuple[float, float]], centre: tuple[float, float] | None) -> float | None:
    """a from any visible marker at one unit from N (LEB-LE, LE-N, N-M, REB-RE, RE-N all measure a)."""
    unit_pairs = (("LEB", "LE"), ("REB", "RE"), ("N", "M"), ("RE", "N"))
    for p, q in unit_pairs:
        if p in pts and q in pts:
            return math.dist(pts[p], pts[q])
    if centre is not None:
        for code in ("LE", "RE", "M"):
            if code in pts:
                return math.dist(pts[code], centre)
    return None


def is_correct(result: LandingResultLine, truth: LandingTruth) -> bool:
    return result.recognized and truth.visible and correct_markers(result, truth) >= MIN_CORRECT_MARKERS


@dataclass
class Tally:
    n: int = 0
    hits: int = 0

    @property
    def rate(self) -> float:
        return self.hits / self.n if self.n else float("nan")


@dataclass
class Evaluation:
    positives: Tally = field(default_factory=Tally)
    negatives: Tally = field(default_factory=Tally)
    """hits = false positives."""
    by_distance: dict[str, Tally] = field(default_factory=dict)
    by_distance_cumulative: dict[str, Tally] = field(default_factory=dict)
    by_inclination: dict[str, Tally] = field(default_factory=dict)
    by_inclination_cumulative: dict[str, Tally] = field(default_factory=dict)
    by_lighting: dict[str, Tally] = field(default_factory=dict)
    by_tag: dict[str, Tally] = field(default_factory=dict)
    scores: list[tuple[float, float | None, float | None, str | None]] = field(default_factory=list)
    """(score, distance_m, inclination_deg, lighting) of every visible platform."""
    failures: list[str] = field(default_factory=list)
    mean_ms: float = 0.0


DISTANCE_BINS = ((0, 2), (2, 4), (4, 6), (6, 8), (8, math.inf))
INCLINATION_BINS = ((0, 10), (10, 20), (20, 30), (30, 40), (40, math.inf))


def _bin_label(lo: float, hi: float, unit: str) -> str:
    return f">{lo:g} {unit}" if math.isinf(hi) else f"{lo:g}-{hi:g} {unit}"


def _add_binned(exclusive: dict[str, Tally], cumulative: dict[str, Tally], bins, value: float | None, ok: bool, unit: str) -> None:
    if value is None:
        return
    for lo, hi in bins:
        if lo <= value < hi:
            t = exclusive.setdefault(_bin_label(lo, hi, unit), Tally())
            t.n += 1
            t.hits += ok
        if math.isinf(hi):
            if value >= lo:
                t = cumulative.setdefault(_bin_label(lo, hi, unit), Tally())
                t.n += 1
                t.hits += ok
        elif value < hi:
            t = cumulative.setdefault(f"0-{hi:g} {unit}", Tally())
            t.n += 1
            t.hits += ok


def evaluate(pairs: list[tuple[LandingResultLine, LandingTruth]]) -> Evaluation:
    ev = Evaluation()
    for key_bins, unit in ((DISTANCE_BINS, "m"), (INCLINATION_BINS, "deg")):
        for lo, hi in key_bins:
            target = (ev.by_distance, ev.by_distance_cumulative) if unit == "m" else (ev.by_inclination, ev.by_inclination_cumulative)
            target[0].setdefault(_bin_label(lo, hi, unit), Tally())
            target[1].setdefault(_bin_label(lo, hi, unit) if math.isinf(hi) else f"0-{hi:g} {unit}", Tally())
    total_ms = 0.0
    for result, truth in pairs:
        total_ms += result.ms
        if not truth.visible:
            ev.negatives.n += 1
            ev.negatives.hits += result.recognized
            if result.recognized:
                ev.failures.append(f"{truth.image}: false positive (score {result.score:.2f})")
            continue
        ok = is_correct(result, truth)
        ev.positives.n += 1
        ev.positives.hits += ok
        if not ok:
            ev.failures.append(f"{truth.image}: missed (score {result.score:.2f}, {correct_markers(result, truth)} markers right)")
        _add_binned(ev.by_distance, ev.by_distance_cumulative, DISTANCE_BINS, truth.distance_m, ok, "m")
        _add_binned(ev.by_inclination, ev.by_inclination_cumulative, INCLINATION_BINS, truth.inclination_deg, ok, "deg")
        if truth.lighting is not None:
            t = ev.by_lighting.setdefault(truth.lighting, Tally())
            t.n += 1
            t.hits += ok
        for tag, value in truth.tags.items():
            if value is True:
                t = ev.by_tag.setdefault(tag, Tally())
                t.n += 1
                t.hits += ok
        ev.scores.append((result.score, truth.distance_m, truth.inclination_deg, truth.lighting))
    ev.mean_ms = total_ms / len(pairs) if pairs else 0.0
    return ev
