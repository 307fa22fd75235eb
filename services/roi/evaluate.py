"""Score the ROI and light-spot stage against a simulated dataset's truth (issue 5's metrics).

Per in-view truth line (frame x vehicle):
- ROI hit: the truth centre lies inside the ROI; ROI complete: every visible truth LED does;
- spots are matched one to one to the visible truth LEDs (Hungarian, on distance) within 0.35 x
  the frame's smallest truth LED spacing (at least 1 px), as shared/spec/results.md scores nodes;
  recall = matched LEDs / visible LEDs, precision = matched spots / spots, centroid error of matches;
- time: projection + spot detection per frame, JPEG/PNG decoding separately.
Everything is also split by range bin and by each condition tag of truth.jsonl.
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from lmuav.datasets import DatasetError, FlightDataset
from lmuav.evaluate import NODE_TOLERANCE, RANGE_BINS_M
from schemas.dataset import FlightTruth
from schemas.led_template import load_template
from schemas.messages import RoiResult
from services.frames.images import FrameImageError, decode_frame
from services.frames.sources import DatasetFrameSource
from services.roi.extract import RoiConfig, extract_roi
from services.roi.prior import select_prior, telemetry_from_record


@dataclass
class FrameScore:
    frame: str
    vehicle: str
    status: str
    reason: str | None
    range_m: float | None
    tags: dict[str, Any]
    visible: int
    spots: int
    matched: int
    roi_hit: bool
    roi_complete: bool
    errors_px: list[float] = field(default_factory=list)
    ms_roi_spots: float = 0.0
    ms_decode: float = 0.0


def match_spots(truth_px: np.ndarray, spots_px: np.ndarray, tolerance: float) -> list[tuple[int, int, float]]:
    """One-to-one (truth index, spot index, distance) pairs within ``tolerance``, minimising total distance."""
    if len(truth_px) == 0 or len(spots_px) == 0:
        return []
    d = np.linalg.norm(truth_px[:, None, :] - spots_px[None, :, :], axis=2)
    cost = np.where(d <= tolerance, d, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c), float(d[r, c])) for r, c in zip(rows, cols, strict=True) if d[r, c] <= tolerance]


def tolerance_px(visible: np.ndarray) -> float:
    if len(visible) < 2:
        return 1.0
    d = np.linalg.norm(visible[:, None] - visible[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return max(1.0, NODE_TOLERANCE * float(d.min()))


def score_frame(roi: RoiResult, truth: FlightTruth) -> FrameScore:
    leds = [p for p in truth.leds_px if p is not None]
    visible = np.array(leds, float).reshape(-1, 2)
    spots = np.array([[s.x, s.y] for s in roi.spots], float).reshape(-1, 2)
    pairs = match_spots(visible, spots, tolerance_px(visible))
    box = roi.roi

    def inside(p: tuple[float, float]) -> bool:
        # the box holds pixels x0..x1-1; pixel centres are integers (OpenCV), so its extent is [x0-0.5, x1-0.5)
        return box is not None and box[0] - 0.5 <= p[0] < box[2] - 0.5 and box[1] - 0.5 <= p[1] < box[3] - 0.5

    return FrameScore(
        frame=truth.frame,
        vehicle=truth.vehicle,
        status=roi.status,
        reason=roi.reason,
        range_m=truth.range_m,
        tags=dict(truth.tags),
        visible=len(visible),
        spots=len(spots),
        matched=len(pairs),
        roi_hit=truth.center_px is not None and inside(truth.center_px),
        roi_complete=bool(len(visible)) and all(inside(tuple(p)) for p in visible),
        errors_px=[d for _, _, d in pairs],
        ms_roi_spots=roi.ms.get("project", 0.0) + roi.ms.get("spots", 0.0),
    )


def range_bin(range_m: float | None) -> str:
    if range_m is None:
        return "unknown"
    for lo, hi in zip(RANGE_BINS_M[:-1], RANGE_BINS_M[1:], strict=True):
        if lo <= range_m < hi:
            return f"{lo:.0f}-{hi:.0f} m" if math.isfinite(hi) else f">= {lo:.0f} m"
    return "unknown"


def summarise(scores: list[FrameScore]) -> dict[str, Any]:
    in_view = [s for s in scores if s.visible > 0]
    visible = sum(s.visible for s in in_view)
    spots = sum(s.spots for s in in_view)
    matched = sum(s.matched for s in in_view)
    errors = [e for s in in_view for e in s.errors_px]
    times = [s.ms_roi_spots for s in in_view if s.ms_roi_spots > 0]
    decode = [s.ms_decode for s in in_view if s.ms_decode > 0]
    return {
        "frames": len(in_view),
        "roi_hit_rate": _ratio(sum(s.roi_hit for s in in_view), len(in_view)),
        "roi_complete_rate": _ratio(sum(s.roi_complete for s in in_view), len(in_view)),
        "no_target": sum(s.status == "no_target" for s in in_view),
        "errors": sum(s.status == "error" for s in in_view),
        "recall": _ratio(matched, visible),
        "precision": _ratio(matched, spots),
        "all_found_rate": _ratio(sum(s.matched == s.visible for s in in_view), len(in_view)),
        "centroid_median_px": float(np.median(errors)) if errors else None,
        "centroid_p95_px": float(np.percentile(errors, 95)) if errors else None,
        "ms_roi_spots_median": float(np.median(times)) if times else None,
        "ms_roi_spots_p95": float(np.percentile(times, 95)) if times else None,
        "ms_decode_median": float(np.median(decode)) if decode else None,
    }


def _ratio(n: int, d: int) -> float | None:
    return n / d if d else None


IDENTITY_TAGS = ("control_point",)
"""Tags that name a frame's group rather than a condition: not split by."""


def breakdowns(scores: list[FrameScore], max_range_m: float | None = 150.0, max_values: int = 8) -> dict[str, Any]:
    """Summaries overall, up to ``max_range_m``, per range bin and per value of each condition tag
    (tags with 2 to ``max_values`` distinct values; continuous ones such as exposure are left out)."""
    groups: dict[str, list[FrameScore]] = defaultdict(list)
    values: dict[str, set] = defaultdict(set)
    for s in scores:
        for key, value in s.tags.items():
            if isinstance(value, (str, int, bool)) or value is None:
                values[key].add(value)
    split_by = {k for k, v in values.items() if 2 <= len(v) <= max_values and k not in IDENTITY_TAGS}
    for s in scores:
        groups[f"range {range_bin(s.range_m)}"].append(s)
        for key, value in s.tags.items():
            if key in split_by:
                groups[f"{key}={value}"].append(s)
    out: dict[str, Any] = {"all": summarise(scores)}
    if max_range_m is not None:
        out[f"range <= {max_range_m:g} m"] = summarise([s for s in scores if s.range_m is not None and s.range_m <= max_range_m])
    out.update({name: summarise(group) for name, group in sorted(groups.items())})
    return out


def evaluate_spots(
    root: str | Path,
    *,
    config: RoiConfig | None = None,
    limit: int | None = None,
    on_frame: Callable[[int, int], None] | None = None,
) -> tuple[list[FrameScore], dict[str, Any]]:
    """Run extract_roi on every frame of a dataset with truth and score it. Returns (per line, summaries)."""
    config = config or RoiConfig()
    dataset = FlightDataset.load(root, with_truth=True)
    if not dataset.truth:
        raise DatasetError(f"{dataset.root}: no truth.jsonl to evaluate against")
    template = load_template(dataset.manifest.led_template)
    truth_of: dict[str, list[FlightTruth]] = defaultdict(list)
    for t in dataset.truth:
        truth_of[t.frame].append(t)
    items = list(DatasetFrameSource(dataset.root))
    if limit is not None:
        items = items[:limit]
    scores: list[FrameScore] = []
    for i, item in enumerate(items):
        truths = truth_of.get(item.name, [])
        image = None
        decode_ms = 0.0
        error = item.error
        if item.frame is not None:
            started = time.perf_counter()
            try:
                image = decode_frame(item.frame)
            except FrameImageError as exc:
                error = str(exc)
            decode_ms = (time.perf_counter() - started) * 1e3
        for truth in truths:
            if not truth.in_view:
                continue
            if item.frame is None or image is None:
                roi = RoiResult(observer=config.observer, vehicle=truth.vehicle, frame=item.name, t=item.t or 0.0, status="error", reason=error)
            else:
                choice = select_prior(dataset.telemetry, item.frame.t, truth.vehicle, config.max_gap_s)
                prior = telemetry_from_record(choice.record) if choice.record is not None else None
                roi = extract_roi(item.frame, prior, template, image=image, config=config, vehicle=truth.vehicle)
                if prior is None:
                    roi.reason = choice.reason
            score = score_frame(roi, truth)
            score.ms_decode = decode_ms
            scores.append(score)
        if on_frame is not None:
            on_frame(i + 1, len(items))
    return scores, breakdowns(scores)


def write_report(path: Path, scores: list[FrameScore], summary: dict[str, Any], meta: dict[str, Any]) -> None:
    data = {"meta": meta, "summary": summary, "frames": [asdict(s) for s in scores]}
    path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
