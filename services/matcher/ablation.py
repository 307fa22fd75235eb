"""The paper's matcher ablation (Table 1) on a flight dataset, with our full method beside it.

For every in-view truth frame the ROI is extracted once (the real spot detector on the
photo, or, with ``source="truth"``, the truth LED points and the simulator's distractors
plus noise), then each configuration matches it. As in the paper, frames with fewer light
spots than the template has LEDs are left out of the accuracy. Accuracy is Eq. 9 with
the outside scorer's rule (shared/spec/results.md, lmuav.evaluate.node_accuracy).
"""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from lmuav.datasets import FlightDataset
from lmuav.evaluate import NODE_TOLERANCE, Scored, node_accuracy
from schemas.dataset import FlightTruth
from schemas.led_template import LedTemplate
from schemas.messages import LightSpot, NodeMatches, RoiResult
from schemas.results import DecodeResultLine
from services.matcher.match import MatchConfig, match_roi

CEILING = "detection ceiling"
"""Row name of the best any matcher can do with the spots: each truth LED takes its nearest spot."""

PAPER_ACCURACY: dict[str, float] = {
    "RRWM": 0.5147,
    "RRWM+RANSAC": 0.5288,
    "two-stage RRWM": 0.9559,
    "two-stage RRWM+RANSAC": 0.9803,
}
"""Table 1 of the published paper (38 real photos)."""

CONFIGS: dict[str, MatchConfig] = {
    "RRWM": MatchConfig.paper(two_stage=False, ransac=False),
    "RRWM+RANSAC": MatchConfig.paper(two_stage=False, ransac=True),
    "two-stage RRWM": MatchConfig.paper(two_stage=True, ransac=False),
    "two-stage RRWM+RANSAC": MatchConfig.paper(two_stage=True, ransac=True),
    "ours (full)": MatchConfig(),
    "ours, no heading": MatchConfig(heading_prior=False),
}


@dataclass
class AblationRow:
    method: str
    paper: float | None
    accuracy: float | None
    """Eq. 9 over the retained frames."""
    right: int
    total: int
    frames: int
    perfect: int
    """Frames with every visible LED matched right."""
    center_median_px: float | None
    ms_median: float | None
    symmetric: int = 0
    """Frames whose assignment is mostly a symmetric image of the truth (half turn or mirror): the symmetry failure."""


def _result_line(m: NodeMatches) -> DecodeResultLine:
    return DecodeResultLine(
        frame=m.roi.frame,
        vehicle=m.roi.vehicle,
        status="decoded",  # every retained frame counts in Eq. 9; a failed match has no node right
        leds_detected=len(m.roi.spots),
        roi=m.roi.roi,
        nodes_px=m.nodes_px,
        sequence=None,
        check_ok=None,
        accepted=False,
        lon=None,
        lat=None,
        h=None,
        center_px=m.center_px,
        reason=m.reason,
        ms=m.ms.get("total", 0.0),
    )


def _symmetric_failure(truth: FlightTruth, m: NodeMatches, template: LedTemplate) -> bool:
    """True when more matched nodes sit on the LED a template symmetry (not the identity) maps them to than on their own."""
    from services.matcher.match import template_symmetries_of

    pts = [(i, p) for i, p in enumerate(truth.leds_px) if p is not None]
    if len(pts) < 3:
        return False
    tp = np.array([p for _, p in pts], float)
    d = np.linalg.norm(tp[:, None] - tp[None], axis=2)
    np.fill_diagonal(d, np.inf)
    tol = max(1.0, NODE_TOLERANCE * float(d.min()))
    seen = np.full(template.n_leds, -1)
    for i, q in enumerate(m.nodes_px):
        if q is not None:
            dist = np.linalg.norm(tp - np.asarray(q), axis=1)
            k = int(np.argmin(dist))
            if dist[k] <= tol:
                seen[i] = pts[k][0]
    own = int(np.sum(seen == np.arange(template.n_leds)))
    mirrored = [
        int(np.sum((seen >= 0) & (seen == sym.permutation)))
        for sym in template_symmetries_of(template)
        if not np.allclose(sym.matrix, np.eye(2))
    ]
    return max(mirrored, default=0) > max(own, 2)


def _nearest_spots(truth: FlightTruth, roi: RoiResult, template: LedTemplate) -> NodeMatches:
    """The best any matcher could do with these spots: each truth LED gets its nearest spot."""
    pts = np.array([(s.x, s.y) for s in roi.spots], float).reshape(-1, 2)
    nodes: list[tuple[float, float] | None] = []
    for p in truth.leds_px[: template.n_leds]:
        if p is None or not len(pts):
            nodes.append(None)
            continue
        j = int(np.argmin(np.linalg.norm(pts - np.asarray(p), axis=1)))
        nodes.append((float(pts[j, 0]), float(pts[j, 1])))
    return NodeMatches(roi=roi, status="ok", nodes_px=nodes)


def truth_rois(dataset: FlightDataset, template: LedTemplate, *, seed: int = 0, noise_px: float = 0.3) -> list[tuple[FlightTruth, RoiResult]]:
    """ROIs whose spots are the visible truth LEDs and the simulator's distractors (nav lights, glints), with noise.

    Prior, measured pose and camera are the decoder's, so the heading prior works as on real spots.
    """
    from services.roi import RoiConfig, select_prior
    from services.roi.prior import telemetry_from_record

    rng = np.random.default_rng(seed)
    frames = {f.frame: f for f in dataset.frames}
    distractors: dict[tuple[str, str], list] = {}
    truth_path = dataset.root / "truth.jsonl"
    for line in truth_path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            raw = json.loads(line)
            distractors[(raw.get("frame"), raw.get("vehicle"))] = [d["px"] for d in raw.get("distractors_px") or [] if d.get("px")]
    out = []
    for truth in dataset.truth or []:
        record = frames.get(truth.frame)
        if not truth.in_view or record is None:
            continue
        pts = [p for p in truth.leds_px if p is not None] + distractors.get((truth.frame, truth.vehicle), [])
        xy = np.array(pts, float).reshape(-1, 2) + rng.normal(0.0, noise_px, (len(pts), 2))
        spots = [LightSpot(x=x, y=y, area=4.0, peak=255.0, mean=200.0, bbox=(0, 0, 1, 1)) for x, y in xy[rng.permutation(len(xy))]]
        choice = select_prior(dataset.telemetry, record.t, truth.vehicle, RoiConfig.max_gap_s)
        prior = telemetry_from_record(choice.record) if choice.record is not None else None
        roi = RoiResult(
            observer="truth",
            vehicle=truth.vehicle,
            frame=truth.frame,
            t=record.t,
            status="ok" if len(spots) >= template.n_leds else "too_few_leds",
            prior=prior,
            pose=record.camera,
            camera=dataset.manifest.camera,
            spots=spots,
        )
        out.append((truth, roi))
    return out


def detected_rois(
    dataset: FlightDataset, template: LedTemplate, progress: Progress | None = None
) -> list[tuple[FlightTruth, RoiResult]]:
    """Run the real ROI extraction on every in-view truth frame (prior, pose and camera as the decoder has them)."""
    from lmuav.pipeline import camera_frame
    from services.frames.images import FrameImageError, decode_bgr, read_image_bytes
    from services.roi import RoiConfig, extract_roi, select_prior
    from services.roi.prior import telemetry_from_record

    index = {f.frame: i for i, f in enumerate(dataset.frames)}
    config = RoiConfig()
    wanted = [t for t in dataset.truth or [] if t.in_view and t.frame in index]
    task = progress.add_task("ROI extraction", total=len(wanted)) if progress else None
    out = []
    for truth in wanted:
        i = index[truth.frame]
        try:
            data, encoding = read_image_bytes(dataset.image_path(truth.frame))
            image = decode_bgr(data, encoding, truth.frame)
        except FrameImageError:
            continue  # an unreadable photo has no spots; the dataset checker reports it
        frame = camera_frame(dataset, i, data, encoding, config.observer)
        choice = select_prior(dataset.telemetry, frame.t, truth.vehicle, config.max_gap_s)
        prior = telemetry_from_record(choice.record) if choice.record is not None else None
        try:
            roi = extract_roi(frame, prior, template, image=image, config=config, vehicle=truth.vehicle)
        except Exception as exc:  # a detector bug on one frame becomes an error ROI, the others go on
            roi = RoiResult(
                observer=config.observer, vehicle=truth.vehicle, frame=truth.frame, t=frame.t, status="error",
                reason=f"ROI extraction failed: {type(exc).__name__}: {exc}",
            )  # fmt: skip
        out.append((truth, roi))
        if progress is not None and task is not None:
            progress.advance(task)
    return out


def ablation_rows(
    rois: list[tuple[FlightTruth, RoiResult]],
    template: LedTemplate,
    *,
    configs: dict[str, MatchConfig] | None = None,
    min_spots: int | None = None,
) -> list[AblationRow]:
    """Match every retained ROI with each configuration; one row per configuration."""
    min_spots = template.n_leds if min_spots is None else min_spots
    retained = [(t, r) for t, r in rois if r.status in ("ok", "too_few_leds") and len(r.spots) >= min_spots]
    ceiling = [Scored(t, _result_line(_nearest_spots(t, r, template))) for t, r in retained]
    right, total = node_accuracy(ceiling)
    rows = [
        AblationRow(
            method=CEILING,
            paper=None,
            accuracy=right / total if total else None,
            right=right,
            total=total,
            frames=len(retained),
            perfect=sum(int(a == b) for a, b in (node_accuracy([s]) for s in ceiling)),
            center_median_px=None,
            ms_median=None,
        )
    ]
    for name, config in (configs or CONFIGS).items():
        items, centre_err, times = [], [], []
        perfect = symmetric = 0
        for truth, roi in retained:
            t0 = time.perf_counter()
            m = match_roi(roi, template, config=config)
            times.append((time.perf_counter() - t0) * 1e3)
            scored = Scored(truth, _result_line(m))
            items.append(scored)
            right, total = node_accuracy([scored])
            perfect += int(right == total)
            symmetric += int(_symmetric_failure(truth, m, template))
            if m.center_px is not None and truth.center_px is not None:
                centre_err.append(math.dist(m.center_px, truth.center_px))
        right, total = node_accuracy(items)
        rows.append(
            AblationRow(
                method=name,
                paper=PAPER_ACCURACY.get(name),
                accuracy=right / total if total else None,
                right=right,
                total=total,
                frames=len(retained),
                perfect=perfect,
                center_median_px=statistics.median(centre_err) if centre_err else None,
                ms_median=statistics.median(times) if times else None,
                symmetric=symmetric,
            )
        )
    return rows


def ablation_table(rows: list[AblationRow], title: str) -> Table:
    table = Table(
        title=title,
        caption="all right: frames with every visible LED right; flipped: frames matched as a half-turned or mirrored "
        "array; center err: median px; ms: median per ROI",
    )
    for col in ("Method", "Paper", "Ours", "right/visible", "all right", "flipped", "center err", "ms"):
        table.add_column(col, justify="left" if col == "Method" else "right")
    for r in rows:
        table.add_row(
            r.method,
            "-" if r.paper is None else f"{100 * r.paper:.2f} %",
            "-" if r.accuracy is None else f"{100 * r.accuracy:.2f} %",
            f"{r.right}/{r.total}",
            f"{r.perfect}/{r.frames}",
            "-" if r.accuracy is None or r.method == CEILING else str(r.symmetric),
            "-" if r.center_median_px is None else f"{r.center_median_px:.3f} px",
            "-" if r.ms_median is None else f"{r.ms_median:.2f}",
        )
    return table


SOURCES = {
    "detected": "spots the ROI detector finds in the photos",
    "truth": "truth LEDs + the simulator's distractors, 0.3 px noise",
}


def print_ablation(
    dataset_root: Path, console: Console, *, sources: tuple[str, ...] = ("detected", "truth"), seed: int = 0
) -> dict[str, list[AblationRow]]:
    """Table 1 of the paper for a dataset, once per spot source (see ``SOURCES``); returns the rows per source."""
    from lmuav.errors import UserError
    from lmuav.pipeline import dataset_template

    dataset = FlightDataset.load(dataset_root)
    template = dataset_template(dataset)
    if dataset.truth is None:
        raise UserError(f"{dataset_root}: no truth.jsonl; the ablation needs the true LED points")
    in_view = sum(1 for t in dataset.truth if t.in_view)
    out = {}
    for source in sources:
        if source == "truth":
            rois = truth_rois(dataset, template, seed=seed)
        elif source == "detected":
            with Progress(console=console, transient=True) as progress:
                rois = detected_rois(dataset, template, progress)
        else:
            raise UserError(f"unknown spot source {source!r}; choose from {', '.join(SOURCES)}")
        rows = out[source] = ablation_rows(rois, template)
        console.print(
            ablation_table(
                rows,
                f"Table 1. Graph matching ablation: {SOURCES[source]} "
                f"({rows[0].frames} of {in_view} in-view frames with >= {template.n_leds} spots)",
            )
        )
    return out
