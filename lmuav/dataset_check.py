"""Validate a dataset folder against shared/spec/dataset.md; every problem names the file, the line and the key.

Errors are what a reader of the spec would trip over (missing or malformed keys, files that are not there,
truth that contradicts itself); warnings are legal but suspicious (a frame far from any telemetry record).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from PIL import Image, UnidentifiedImageError
from pydantic import BaseModel, ValidationError

from lmuav.datasets import describe_validation_error
from schemas.dataset import (
    FlightManifest,
    FlightTruth,
    FrameRecord,
    LandingManifest,
    LandingTruth,
    TelemetryRecord,
)
from schemas.landing_platform import MARKER_CODES, PlatformError, load_platform
from schemas.led_template import DEFAULT_TEMPLATE_NAME, LedTemplate, TemplateError, load_template
from schemas.optical_code import CodeConfig, CodeError, encode_position, sequence_check_ok, validate_sequence

M = TypeVar("M", bound=BaseModel)

KINDS = ("lmuav-flight", "landing")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_PRIOR_GAP_S = 5.0


@dataclass(frozen=True)
class Problem:
    file: str
    line: int | None
    key: str | None
    message: str
    severity: str = "error"

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        key = f" key '{self.key}':" if self.key else ""
        return f"{where}:{key} {self.message}"


@dataclass
class CheckReport:
    root: Path
    kind: str | None = None
    problems: list[Problem] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "warning"]

    @property
    def ok(self) -> bool:
        return not self.errors


class _Collector:
    def __init__(self, report: CheckReport, limit: int) -> None:
        self.report, self.limit = report, limit

    def add(self, file: str, line: int | None, key: str | None, message: str, severity: str = "error") -> None:
        self.report.problems.append(Problem(file, line, key, message, severity))

    @property
    def full(self) -> bool:
        return len(self.report.errors) >= self.limit

    def pydantic(self, file: str, line: int | None, exc: ValidationError) -> None:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"]) or None
        if err["type"] == "missing":
            self.add(file, line, loc, "missing required key")
        else:
            self.add(file, line, loc, describe_validation_error(exc).split(": ", 1)[-1])


def check_dataset(root: str | Path, max_errors: int = 20, check_images: bool = True) -> CheckReport:
    """Check a flight dataset or a landing image set; stops collecting after ``max_errors`` errors."""
    root = Path(root)
    report = CheckReport(root)
    out = _Collector(report, max_errors)
    if not root.is_dir():
        out.add(str(root), None, None, "not a dataset folder")
        return report
    raw = _read_json(root / "dataset.json", out)
    if raw is None:
        return report
    kind = raw.get("kind") if isinstance(raw, dict) else None
    if not isinstance(raw, dict):
        out.add("dataset.json", None, None, "must hold a JSON object")
        return report
    if kind is None:
        out.add("dataset.json", None, "kind", f"missing required key (one of {', '.join(KINDS)})")
        return report
    if kind not in KINDS:
        out.add("dataset.json", None, "kind", f"unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
        return report
    report.kind = kind
    if kind == "lmuav-flight":
        _check_flight(root, raw, out, check_images)
    else:
        _check_landing(root, raw, out, check_images)
    return report


# ---------------------------------------------------------------- shared pieces


def _read_json(path: Path, out: _Collector) -> Any | None:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        out.add(path.name, None, None, "file not found")
        return None
    except (OSError, UnicodeDecodeError) as exc:
        out.add(path.name, None, None, f"cannot read: {exc}")
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        out.add(path.name, exc.lineno, None, f"not valid JSON: {exc.msg}")
        return None


def _lines(root: Path, name: str, model: type[M], out: _Collector, required: bool) -> Iterator[tuple[int, M]]:
    """Valid records of a JSONL file; each bad line becomes a problem and is skipped."""
    path = root / name
    if not path.is_file():
        if required:
            out.add(name, None, None, "file not found")
        return
    with path.open(encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            if out.full:
                return
            if not line.strip():
                continue
            try:
                data = json.loads(line)
            except json.JSONDecodeError as exc:
                out.add(name, lineno, None, f"not valid JSON: {exc.msg}")
                continue
            if not isinstance(data, dict):
                out.add(name, lineno, None, "must hold a JSON object")
                continue
            try:
                yield lineno, model.model_validate(data)
            except ValidationError as exc:
                out.pydantic(name, lineno, exc)


def _relative_file(root: Path, rel: str, file: str, line: int, key: str, out: _Collector) -> Path | None:
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts:
        out.add(file, line, key, f"{rel!r} must be a path inside the dataset folder")
        return None
    full = root / p
    if not full.is_file():
        out.add(file, line, key, f"{rel!r}: file not found")
        return None
    if full.suffix.lower() not in IMAGE_SUFFIXES:
        out.add(file, line, key, f"{rel!r}: images must be JPEG or PNG")
        return None
    return full


def _image_size(path: Path, file: str, line: int, key: str, out: _Collector) -> tuple[int, int] | None:
    try:
        with Image.open(path) as im:
            if im.format not in ("JPEG", "PNG"):
                out.add(file, line, key, f"{path.name}: is {im.format}, not JPEG or PNG")
                return None
            return im.size
    except (UnidentifiedImageError, OSError) as exc:
        out.add(file, line, key, f"{path.name}: not a readable image ({exc.__class__.__name__})")
        return None


def _check_point(pt: tuple[float, float] | None, w: int | None, h: int | None, file: str, line: int, key: str, out: _Collector) -> None:
    if pt is None or w is None or h is None:
        return
    x, y = pt
    if not (math.isfinite(x) and math.isfinite(y)):
        out.add(file, line, key, "pixel is not finite")
    elif not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
        out.add(file, line, key, f"pixel ({x:.1f}, {y:.1f}) lies outside the {w}x{h} image")


# ---------------------------------------------------------------- flight datasets


def _template_of(root: Path, source: str | dict, out: _Collector) -> LedTemplate | None:
    try:
        if isinstance(source, str) and source != DEFAULT_TEMPLATE_NAME:
            path = root / source
            if not path.is_file():
                out.add("dataset.json", None, "led_template", f"unknown template name {source!r} (known: {DEFAULT_TEMPLATE_NAME})")
                return None
            return load_template(path)
        return load_template(source)
    except TemplateError as exc:
        out.add("dataset.json", None, "led_template", str(exc))
        return None


def _check_flight(root: Path, raw: dict, out: _Collector, check_images: bool) -> None:
    try:
        manifest = FlightManifest.model_validate(raw)
    except ValidationError as exc:
        out.pydantic("dataset.json", None, exc)
        return
    template = _template_of(root, manifest.led_template, out)
    try:
        code = CodeConfig(tuple(manifest.encoding.digits), tuple(manifest.encoding.resolution))
    except CodeError as exc:
        out.add("dataset.json", None, "encoding", str(exc))
        return
    cam = manifest.camera
    counts = out.report.counts

    frames: dict[str, float] = {}
    for lineno, rec in _lines(root, "frames.jsonl", FrameRecord, out, required=True):
        if rec.frame in frames:
            out.add("frames.jsonl", lineno, "frame", f"{rec.frame!r} is listed twice")
            continue
        if not math.isfinite(rec.t):
            out.add("frames.jsonl", lineno, "t", "must be a finite number")
            continue
        frames[rec.frame] = rec.t
        path = _relative_file(root, rec.frame, "frames.jsonl", lineno, "frame", out)
        if path is not None and check_images:
            size = _image_size(path, "frames.jsonl", lineno, "frame", out)
            if size is not None and size != (cam.width, cam.height):
                out.add("frames.jsonl", lineno, "frame", f"{rec.frame}: image is {size[0]}x{size[1]}, camera says {cam.width}x{cam.height}")
    counts["frames"] = len(frames)
    if not frames and not out.full and (root / "frames.jsonl").is_file():
        out.add("frames.jsonl", None, None, "holds no frames")

    telemetry: dict[str, list[float]] = defaultdict(list)
    for lineno, rec in _lines(root, "telemetry.jsonl", TelemetryRecord, out, required=True):
        bad = [k for k in ("t", "lon", "lat", "h") if not math.isfinite(getattr(rec, k))]
        if bad:
            out.add("telemetry.jsonl", lineno, bad[0], "must be a finite number")
        elif not (-180 <= rec.lon <= 180):
            out.add("telemetry.jsonl", lineno, "lon", f"{rec.lon} is outside -180..180")
        elif not (-90 <= rec.lat <= 90):
            out.add("telemetry.jsonl", lineno, "lat", f"{rec.lat} is outside -90..90")
        elif rec.yaw is not None and not math.isfinite(rec.yaw):
            out.add("telemetry.jsonl", lineno, "yaw", "must be a finite number or null")
        else:
            telemetry[rec.vehicle].append(rec.t)
    counts["telemetry"] = sum(len(v) for v in telemetry.values())
    if not telemetry and not out.full and (root / "telemetry.jsonl").is_file():
        out.add("telemetry.jsonl", None, None, "holds no records; the decoder needs a prior for every frame")

    if telemetry and frames:
        stamps = np.sort(np.concatenate([np.asarray(v) for v in telemetry.values()]))
        for name, t in frames.items():
            i = np.searchsorted(stamps, t)
            gap = min(abs(stamps[j] - t) for j in (i - 1, i) if 0 <= j < len(stamps))
            if gap > MAX_PRIOR_GAP_S:
                out.add("frames.jsonl", None, "t", f"{name}: nearest telemetry record is {gap:.1f} s away", "warning")

    truth_frames: set[str] = set()
    truth_keys: set[tuple[str, str]] = set()
    n_truth = 0
    for lineno, rec in _lines(root, "truth.jsonl", FlightTruth, out, required=False):
        n_truth += 1
        if (rec.frame, rec.vehicle) in truth_keys:
            out.add("truth.jsonl", lineno, "frame", f"{rec.frame!r} has a second line for vehicle {rec.vehicle!r}")
            continue
        truth_keys.add((rec.frame, rec.vehicle))
        _check_flight_truth(rec, lineno, frames, telemetry, template, code, cam.width, cam.height, out)
        truth_frames.add(rec.frame)
    counts["truth"] = n_truth
    if n_truth and frames:
        missing = [f for f in frames if f not in truth_frames]
        if missing:
            out.add("truth.jsonl", None, "frame", f"{len(missing)} frames have no truth line, e.g. {missing[0]!r}", "warning")


def _check_flight_truth(
    rec: FlightTruth,
    lineno: int,
    frames: dict[str, float],
    telemetry: dict[str, list[float]],
    template: LedTemplate | None,
    code: CodeConfig,
    w: int,
    h: int,
    out: _Collector,
) -> None:
    f = "truth.jsonl"
    if frames and rec.frame not in frames:
        out.add(f, lineno, "frame", f"{rec.frame!r} is not in frames.jsonl")
    if telemetry and rec.vehicle not in telemetry:
        out.add(f, lineno, "vehicle", f"{rec.vehicle!r} never appears in telemetry.jsonl", "warning")
    if rec.sequence is not None:
        try:
            validate_sequence(rec.sequence, code)
        except CodeError as exc:
            out.add(f, lineno, "sequence", str(exc))
        else:
            if not sequence_check_ok(rec.sequence, code):
                out.add(f, lineno, "sequence", f"{rec.sequence}: check digit does not match the data digits")
            elif None in (rec.lon, rec.lat, rec.h):
                key = next(k for k in ("lon", "lat", "h") if getattr(rec, k) is None)
                out.add(f, lineno, key, "missing: a truth sequence needs the position it encodes")
            else:
                try:
                    shown = encode_position(rec.lon, rec.lat, rec.h, code)
                except CodeError as exc:
                    out.add(f, lineno, "lon", str(exc))
                else:
                    if shown != rec.sequence:
                        out.add(f, lineno, "sequence", f"{rec.sequence} is not the code of lon/lat/h (that is {shown})")
    if template is not None and rec.leds_px and len(rec.leds_px) != template.n_leds:
        out.add(f, lineno, "leds_px", f"has {len(rec.leds_px)} entries, the template has {template.n_leds} LEDs")
    for i, pt in enumerate(rec.leds_px):
        _check_point(pt, w, h, f, lineno, f"leds_px.{i}", out)
    _check_point(rec.center_px, w, h, f, lineno, "center_px", out)
    if not rec.in_view and any(p is not None for p in rec.leds_px):
        out.add(f, lineno, "in_view", "is false but leds_px holds visible LEDs")
    if rec.range_m is not None and not (math.isfinite(rec.range_m) and rec.range_m > 0):
        out.add(f, lineno, "range_m", "must be a positive number")


# ---------------------------------------------------------------- landing image sets


def _check_landing(root: Path, raw: dict, out: _Collector, check_images: bool) -> None:
    try:
        manifest = LandingManifest.model_validate(raw)
    except ValidationError as exc:
        out.pydantic("dataset.json", None, exc)
        return
    try:
        source = manifest.platform
        if isinstance(source, str) and (root / source).is_file():
            source = root / source
        load_platform(source)
    except PlatformError as exc:
        out.add("dataset.json", None, "platform", str(exc))
    cam = manifest.camera
    w, h = (cam.width, cam.height) if cam else (None, None)
    counts = out.report.counts
    images_dir = root / "images"
    on_disk = (
        {str(p.relative_to(root)) for p in images_dir.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES}
        if images_dir.is_dir()
        else set()
    )
    counts["images"] = len(on_disk)
    if not on_disk and not (root / "truth.jsonl").is_file():
        out.add("images", None, None, "no JPEG or PNG images found")
    seen: set[str] = set()
    n_truth = 0
    for lineno, rec in _lines(root, "truth.jsonl", LandingTruth, out, required=False):
        n_truth += 1
        f = "truth.jsonl"
        if rec.image in seen:
            out.add(f, lineno, "image", f"{rec.image!r} is listed twice")
            continue
        seen.add(rec.image)
        path = _relative_file(root, rec.image, f, lineno, "image", out)
        size = _image_size(path, f, lineno, "image", out) if path is not None and check_images else None
        if size is not None and w is not None and size != (w, h):
            out.add(f, lineno, "image", f"{rec.image}: image is {size[0]}x{size[1]}, camera says {w}x{h}")
        iw, ih = size if size is not None else (w, h)
        unknown = [k for k in rec.markers_px if k not in MARKER_CODES]
        if unknown:
            out.add(f, lineno, f"markers_px.{unknown[0]}", f"unknown marker; markers are {', '.join(MARKER_CODES)}")
        for code, pt in rec.markers_px.items():
            _check_point(pt, iw, ih, f, lineno, f"markers_px.{code}", out)
        if rec.visible:
            _check_point(rec.center_px, iw, ih, f, lineno, "center_px", out)
            if rec.center_px is None:
                out.add(f, lineno, "center_px", "missing: a visible platform needs its centre pixel")
        else:
            shown = [k for k, v in rec.markers_px.items() if v is not None]
            if shown:
                out.add(f, lineno, f"markers_px.{shown[0]}", "visible is false but the marker has a pixel")
        if rec.inclination_deg is not None and not 0 <= rec.inclination_deg <= 90:
            out.add(f, lineno, "inclination_deg", f"{rec.inclination_deg} is outside 0..90")
        if rec.distance_m is not None and not rec.distance_m > 0:
            out.add(f, lineno, "distance_m", "must be positive")
    counts["truth"] = n_truth
    if n_truth:
        untold = sorted(on_disk - seen)
        if untold:
            out.add("truth.jsonl", None, "image", f"{len(untold)} images have no truth line, e.g. {untold[0]!r}", "warning")
