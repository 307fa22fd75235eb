"""Messages for the store from files: MCAP recordings of the bus, and results.jsonl batches with
their dataset's frame times and telemetry."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

from pydantic import ValidationError

from lmuav.datasets import FlightDataset, describe_validation_error
from lmuav.errors import UserError
from lmuav.mcaplog import iter_recorded
from schemas.base import Message
from schemas.messages import DecodeResult, TargetTelemetry
from schemas.results import DecodeResultLine

MCAP_TOPICS = ("observer/*/decode", "lmuav/*/telemetry", "ground/*/gcp/observation")


def mcap_messages(path: Path) -> Iterator[Message]:
    for _key, _ns, message in iter_recorded(path, MCAP_TOPICS):
        yield message


def dataset_messages(dataset: FlightDataset) -> Iterator[TargetTelemetry]:
    """The dataset's telemetry.jsonl as telemetry messages (no deployment ids: the store finds the hovers)."""
    for rec in dataset.telemetry:
        yield TargetTelemetry(
            vehicle=rec.vehicle, t=rec.t, lon=rec.lon, lat=rec.lat, h=rec.h, yaw=rec.yaw, source="dataset"
        )


def results_messages(
    path: Path, frame_times: dict[str, float], observer: str, problem: Callable[[str], None]
) -> Iterator[DecodeResult]:
    """Decode results from a results.jsonl (shared/spec/results.md); a bad line is reported and skipped."""
    try:
        fh = path.open(encoding="utf-8")
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    with fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                data = json.loads(line)
                rec = DecodeResultLine.model_validate(data)
            except json.JSONDecodeError as exc:
                problem(f"{path}:{lineno}: not valid JSON: {exc.msg}")
                continue
            except ValidationError as exc:
                problem(f"{path}:{lineno}: {describe_validation_error(exc)}")
                continue
            t = frame_times.get(rec.frame)
            if frame_times and t is None:
                problem(f"{path}:{lineno}: frame {rec.frame} is not in the dataset's frames.jsonl; time unknown")
            extra = {k: data[k] for k in ("symbol_confidence", "deployment_id") if data.get(k) is not None}
            try:
                yield DecodeResult(**rec.model_dump(), **extra, observer=observer, t=t or 0.0)
            except ValidationError as exc:
                problem(f"{path}:{lineno}: {describe_validation_error(exc)}")


def find_dataset(results: Path) -> Path | None:
    """The dataset folder a results.jsonl sits in (``lmuav decode`` writes it there by default)."""
    for folder in (results.parent, results.parent.parent):
        if (folder / "dataset.json").is_file() and (folder / "telemetry.jsonl").is_file():
            return folder
    return None
