"""The observer chain in-process: dataset frame + prior -> ROI -> matches -> decode, in N worker processes.

Each frame's JPEG is read once (in a worker); each target vehicle's ROI decodes only its part of it;
per vehicle the prior is its telemetry record nearest in time (services.roi.prior). Every
failure of one frame becomes ``status: error`` with a reason and the run goes on.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from lmuav.datasets import FlightDataset
from lmuav.errors import UserError
from schemas.led_template import LedTemplate, TemplateError, load_template
from schemas.messages import CameraFrame, DecodeResult
from schemas.optical_code import CodeConfig, CodeError
from services.colour import DecodeConfig, decode_matches
from services.frames.images import FrameImageError, read_image_bytes
from services.matcher.match import MatchConfig, match_roi
from services.roi import RoiConfig, extract_roi, select_prior
from services.roi.prior import telemetry_from_record

NO_VEHICLE = ""
"""Vehicle of a result line when the dataset's telemetry names no target at all."""


@dataclass(frozen=True)
class ChainConfig:
    observer: str = "observer-1"
    roi: RoiConfig = field(default_factory=RoiConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)


def dataset_template(dataset: FlightDataset) -> LedTemplate:
    try:
        return load_template(dataset.manifest.led_template)
    except TemplateError as exc:
        raise UserError(f"{dataset.root / 'dataset.json'}: led_template: {exc}") from exc


def dataset_code(dataset: FlightDataset) -> CodeConfig:
    enc = dataset.manifest.encoding
    try:
        return CodeConfig(digits=tuple(enc.digits), resolution=tuple(enc.resolution))  # type: ignore[arg-type]
    except CodeError as exc:
        raise UserError(f"{dataset.root / 'dataset.json'}: encoding: {exc}") from exc


def dataset_vehicles(dataset: FlightDataset) -> list[str]:
    return sorted({rec.vehicle for rec in dataset.telemetry}) or [NO_VEHICLE]


def camera_frame(dataset: FlightDataset, index: int, image: bytes, encoding: str, observer: str) -> CameraFrame:
    record = dataset.frames[index]
    return CameraFrame(
        vehicle=observer,
        frame=record.frame,
        index=index,
        t=record.t,
        pose=record.camera,
        camera=dataset.manifest.camera,
        encoding=encoding,  # type: ignore[arg-type]
        image=image,
    )


def error_result(frame: str, vehicle: str, reason: str, n_leds: int, index: int = 0, ms: float = 0.0) -> DecodeResult:
    return DecodeResult(frame=frame, vehicle=vehicle, status="error", reason=reason, nodes_px=[None] * n_leds, index=index, ms=ms)


class Chain:
    """Everything one process needs to decode the frames of one dataset."""

    def __init__(self, dataset: FlightDataset, config: ChainConfig = ChainConfig()) -> None:
        self.dataset = dataset
        self.config = config
        self.template = dataset_template(dataset)
        self.code = dataset_code(dataset)
        self.vehicles = dataset_vehicles(dataset)
        self.roi_config = RoiConfig(**{**self.config.roi.__dict__, "observer": config.observer})

    def decode_vehicle(self, frame: CameraFrame, vehicle: str) -> DecodeResult:
        choice = select_prior(self.dataset.telemetry, frame.t, vehicle, self.roi_config.max_gap_s)
        prior = telemetry_from_record(choice.record) if choice.record is not None else None
        roi = extract_roi(frame, prior, self.template, config=self.roi_config, vehicle=vehicle)
        if prior is None and roi.status == "no_target":
            roi.reason = choice.reason or roi.reason
        matches = match_roi(roi, self.template, config=self.config.match)
        return decode_matches(matches, self.template, code=self.code, config=self.config.decode)

    def process(self, index: int) -> list[DecodeResult]:
        """One result per target vehicle for frame ``index``; never raises."""
        start = time.perf_counter()
        name = self.dataset.frames[index].frame
        n = self.template.n_leds
        try:
            # not decoded here: each target's ROI decodes only its part of the photo (services.frames.images.decode_region)
            data, encoding = read_image_bytes(self.dataset.image_path(name))
        except FrameImageError as exc:
            return [error_result(name, v, str(exc), n, index, (time.perf_counter() - start) * 1e3) for v in self.vehicles]
        frame = camera_frame(self.dataset, index, data, encoding, self.config.observer)
        read_ms = (time.perf_counter() - start) * 1e3
        out = []
        for vehicle in self.vehicles:
            t0 = time.perf_counter()
            try:
                result = self.decode_vehicle(frame, vehicle)
            except Exception as exc:  # a bug in one stage must not end the run; the line says what happened
                result = error_result(name, vehicle, f"{type(exc).__name__}: {exc}", n, index)
            result.stage_ms["read"] = read_ms
            result.ms = read_ms / len(self.vehicles) + (time.perf_counter() - t0) * 1e3
            out.append(result)
        return out


_WORKER: Chain | None = None


def _init_worker(root: str, config: ChainConfig) -> None:
    global _WORKER
    from threadpoolctl import threadpool_limits

    # the processes are the parallelism; nested thread pools only fight over the cores
    threadpool_limits(1)
    cv2.setNumThreads(1)
    _WORKER = Chain(FlightDataset.load(root, with_truth=False), config)


def _work(index: int) -> list[DecodeResult]:
    assert _WORKER is not None
    return _WORKER.process(index)


def run_chain(
    dataset: FlightDataset,
    *,
    workers: int = 1,
    config: ChainConfig = ChainConfig(),
) -> Iterator[list[DecodeResult]]:
    """Results of every frame in dataset order (one list per frame, one entry per vehicle)."""
    indices = range(len(dataset.frames))
    if workers <= 1:
        chain = Chain(dataset, config)
        for i in indices:
            yield chain.process(i)
        return
    ctx = mp.get_context("forkserver" if os.name == "posix" else "spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(str(dataset.root), config)) as pool:
        yield from pool.imap(_work, indices, chunksize=1)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def results_path(dataset_root: Path, out: Path | None) -> Path:
    return out or dataset_root / "results.jsonl"
