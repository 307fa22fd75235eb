"""Messages for the store from files: MCAP recordings of the bus, and results.jsonl batches with
their dataset's frame times and telemetry."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pydantic_core
from pydantic import ValidationError

from lmuav.datasets import FlightDataset, describe_validation_error
from lmuav.errors import UserError
from lmuav.mcaplog import iter_recorded
from schemas.base import Message
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.messages import DecodeResult, TargetTelemetry
from schemas.results import DecodeResultLine

MCAP_TOPICS = ("observer/*/decode", "lmuav/*/telemetry", "ground/*/gcp/observation")


def mcap_messages(path: Path) -> Iterator[Message]:
    for _key, _ns, message in iter_recorded(path, MCAP_TOPICS):
        yield message


def dataset_poses(dataset: FlightDataset) -> tuple[dict[str, float], dict[str, CameraPose], CameraIntrinsics]:
    """A dataset's frame times, observer camera poses (frames.jsonl) and camera: what ``results_messages`` needs."""
    return {f.frame: f.t for f in dataset.frames}, {f.frame: f.camera for f in dataset.frames}, dataset.manifest.camera


def dataset_messages(dataset: FlightDataset) -> Iterator[TargetTelemetry]:
    """The dataset's telemetry.jsonl as telemetry messages (no deployment ids: the store finds the hovers)."""
    for rec in dataset.telemetry:
        yield TargetTelemetry(
            vehicle=rec.vehicle, t=rec.t, lon=rec.lon, lat=rec.lat, h=rec.h, yaw=rec.yaw, source="dataset"
        )


def results_messages(
    path: Path,
    frame_times: dict[str, float],
    observer: str,
    problem: Callable[[str], None],
    poses: dict[str, CameraPose] | None = None,
    camera: CameraIntrinsics | None = None,
) -> Iterator[DecodeResult]:
    """Decode results from a results.jsonl (shared/spec/results.md); a bad line is reported and skipped.

    ``poses`` (frame -> the observer camera's pose, the dataset's frames.jsonl) and ``camera`` (its intrinsics) give
    each photo its view of the array, as the bus's decode messages carry it: the store then places and checks codes
    by where the photos saw the array (``placement.py``)."""
    try:
        fh = path.open(encoding="utf-8")
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    with fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                data = pydantic_core.from_json(line)  # a third of json.loads' time
            except ValueError as exc:
                problem(f"{path}:{lineno}: not valid JSON: {exc}")
                continue
            try:
                # the line's own model checks that results.md's keys are all there; the message
                # validates once more from the fields (half the time of constructing it from keywords)
                rec = DecodeResultLine.model_validate(data)
                t = frame_times.get(rec.frame)
                extra = {k: data[k] for k in ("symbol_confidence", "deployment_id") if data.get(k) is not None}
                if poses is not None and camera is not None and (pose := poses.get(rec.frame)) is not None:
                    extra |= {"pose": pose, "camera": camera}
                message = DecodeResult.model_validate({**rec.__dict__, **extra, "observer": observer, "t": t or 0.0})
            except ValidationError as exc:
                problem(f"{path}:{lineno}: {describe_validation_error(exc)}")
                continue
            if frame_times and t is None:
                problem(f"{path}:{lineno}: frame {rec.frame} is not in the dataset's frames.jsonl; time unknown")
            yield message


def find_dataset(results: Path) -> Path | None:
    """The dataset folder a results.jsonl sits in (``lmuav decode`` writes it there by default)."""
    for folder in (results.parent, results.parent.parent):
        if (folder / "dataset.json").is_file() and (folder / "telemetry.jsonl").is_file():
            return folder
    return None
