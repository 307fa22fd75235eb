"""Read and write datasets in the layouts of shared/spec/dataset.md with errors that name file, line and key."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from lmuav.errors import UserError
from schemas.dataset import (
    FlightManifest,
    FlightTruth,
    FrameRecord,
    LandingManifest,
    LandingTruth,
    TelemetryRecord,
)

M = TypeVar("M", bound=BaseModel)


class DatasetError(UserError):
    """A dataset that does not follow the spec; the message says file, line and key."""


def describe_validation_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
    if err["type"] == "missing":
        return f"missing required key '{loc}'"
    return f"key '{loc}': {err['msg']}"


def read_json(path: Path, model: type[M]) -> M:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise DatasetError(f"{path}: file not found") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: not valid JSON: {exc.msg}") from exc
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise DatasetError(f"{path}: {describe_validation_error(exc)}") from exc


def iter_jsonl_lenient(path: Path, model: type[M]) -> Iterator[tuple[int, M | None, str | None, dict | None]]:
    """(line number, record or None, error or None, raw object or None) for each non-empty line.

    One bad line (not JSON, a missing key, NaN in a pose) is reported and the rest still read; only a file
    that cannot be opened raises DatasetError.
    """
    try:
        fh = path.open(encoding="utf-8")
    except FileNotFoundError as exc:
        raise DatasetError(f"{path}: file not found") from exc
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    with fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                raw = json.loads(line)
            except json.JSONDecodeError as exc:
                yield lineno, None, f"{path}:{lineno}: not valid JSON: {exc.msg}", None
                continue
            try:
                yield lineno, model.model_validate(raw), None, raw
            except ValidationError as exc:
                yield lineno, None, f"{path}:{lineno}: {describe_validation_error(exc)}", raw if isinstance(raw, dict) else None


def iter_jsonl(path: Path, model: type[M]) -> Iterator[tuple[int, M]]:
    """(line number, record) for each non-empty line; the first bad line raises DatasetError naming it."""
    for lineno, record, error, _raw in iter_jsonl_lenient(path, model):
        if error is not None:
            raise DatasetError(error)
        assert record is not None
        yield lineno, record


def read_jsonl(path: Path, model: type[M]) -> list[M]:
    return [rec for _, rec in iter_jsonl(path, model)]


def write_jsonl(path: Path, records: list[BaseModel] | list[dict]) -> None:
    with path.open("w", encoding="utf-8") as fh:
        for rec in records:
            data = rec.model_dump(mode="json") if isinstance(rec, BaseModel) else rec
            fh.write(json.dumps(data, separators=(",", ":")) + "\n")


@dataclass
class FlightDataset:
    root: Path
    manifest: FlightManifest
    frames: list[FrameRecord]
    telemetry: list[TelemetryRecord]
    truth: list[FlightTruth] | None

    @classmethod
    def load(cls, root: str | Path, with_truth: bool = True) -> FlightDataset:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: not a dataset folder")
        manifest = read_json(root / "dataset.json", FlightManifest)
        frames = read_jsonl(root / "frames.jsonl", FrameRecord)
        telemetry = read_jsonl(root / "telemetry.jsonl", TelemetryRecord)
        truth_path = root / "truth.jsonl"
        truth = read_jsonl(truth_path, FlightTruth) if with_truth and truth_path.exists() else None
        return cls(root, manifest, frames, telemetry, truth)

    def image_path(self, frame: FrameRecord | str) -> Path:
        name = frame if isinstance(frame, str) else frame.frame
        return self.root / name


@dataclass
class LandingDataset:
    root: Path
    manifest: LandingManifest
    images: list[str]
    truth: list[LandingTruth] | None

    @classmethod
    def load(cls, root: str | Path) -> LandingDataset:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: not a dataset folder")
        manifest = read_json(root / "dataset.json", LandingManifest)
        truth_path = root / "truth.jsonl"
        truth = read_jsonl(truth_path, LandingTruth) if truth_path.exists() else None
        if truth is not None:
            images = [t.image for t in truth]
        else:
            images = sorted(
                str(p.relative_to(root)) for p in (root / "images").rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg")
            )
        return cls(root, manifest, images, truth)
