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
from dataclasses import dataclass, field, replace
from multiprocessing.pool import Pool
from pathlib import Path

from lmuav.datasets import FlightDataset
from lmuav.errors import UserError
from lmuav.placement import (
    AttitudeBias,
    PlacementConfig,
    View,
    fit_attitude_bias,
    fit_attitude_scatter,
)
from schemas.led_template import LedTemplate, TemplateError, load_template
from schemas.messages import CameraFrame, DecodeResult, NodeMatches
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
    fit_attitude: bool = True
    """After every frame is decoded, fit the observer's attitude bias and per-photo scatter from the photos whose code
    cycle is beyond doubt even with the bias unknown (``lmuav.placement``), and decode the other frames'
    colours again with the bias taken off and the fitted scatter in the position check (one photo alone must allow
    for an unknown bias, which costs right codes where the attitude is better than that)."""
    min_sure_photos: int = 5
    """Fewer such photos leave the first pass's results (the bias unknown)."""
    attitude_floor_deg: float = 0.5
    """Least per-photo attitude error the fitted scatter may claim: it comes from accepted photos (their projection
    within the gate) with the bias fitted to them, so it runs low (paper tuning flights, 0.5 deg drawn: 0.3-0.55 fitted;
    a floor of 0.3 lost 2 accepted right codes there that 0.5 keeps)."""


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

    def decode_vehicle(self, frame: CameraFrame, vehicle: str) -> tuple[DecodeResult, NodeMatches]:
        choice = select_prior(self.dataset.telemetry, frame.t, vehicle, self.roi_config.max_gap_s)
        prior = telemetry_from_record(choice.record) if choice.record is not None else None
        roi = extract_roi(frame, prior, self.template, config=self.roi_config, vehicle=vehicle)
        if prior is None and roi.status == "no_target":
            roi.reason = choice.reason or roi.reason
        matches = match_roi(roi, self.template, config=self.config.match)
        return decode_matches(matches, self.template, code=self.code, config=self.config.decode), matches

    def process(self, index: int) -> list[DecodeResult]:
        """One result per target vehicle for frame ``index``; never raises."""
        return [result for result, _ in self.process_keeping(index)]

    def process_keeping(self, index: int) -> list[tuple[DecodeResult, NodeMatches | None]]:
        """``process``'s results, each with the matches it was decoded from (None where it failed before)."""
        start = time.perf_counter()
        name = self.dataset.frames[index].frame
        n = self.template.n_leds
        try:
            # not decoded here: each target's ROI decodes only its part of the photo (services.frames.images.decode_region)
            data, encoding = read_image_bytes(self.dataset.image_path(name))
        except FrameImageError as exc:
            return [(error_result(name, v, str(exc), n, index, (time.perf_counter() - start) * 1e3), None) for v in self.vehicles]
        frame = camera_frame(self.dataset, index, data, encoding, self.config.observer)
        read_ms = (time.perf_counter() - start) * 1e3
        out = []
        for vehicle in self.vehicles:
            t0 = time.perf_counter()
            matches: NodeMatches | None = None
            try:
                result, matches = self.decode_vehicle(frame, vehicle)
            except Exception as exc:  # a bug in one stage must not end the run; the line says what happened
                result = error_result(name, vehicle, f"{type(exc).__name__}: {exc}", n, index)
            result.stage_ms["read"] = read_ms
            result.ms = read_ms / len(self.vehicles) + (time.perf_counter() - t0) * 1e3
            out.append((result, matches))
        return out


_WORKER: Chain | None = None


def _init_worker(root: str, config: ChainConfig) -> None:
    global _WORKER
    import signal

    from services.runtime.service import compute_on_one_core

    # Ctrl-C reaches the whole process group: the parent ends the pool, a worker must not print its own traceback
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    compute_on_one_core()  # the processes are the parallelism
    _WORKER = Chain(FlightDataset.load(root, with_truth=False), config)


def _work_keeping(index: int) -> list[tuple[DecodeResult, NodeMatches | None]]:
    assert _WORKER is not None
    return _WORKER.process_keeping(index)


def flight_attitude(results: list[DecodeResult], config: ChainConfig) -> tuple[AttitudeBias, float] | None:
    """The observer's attitude bias and per-photo scatter (deg) from the accepted photos whose cycle their own view
    places beyond doubt with the bias unknown; None with fewer than ``min_sure_photos`` of them."""
    placement = PlacementConfig(
        attitude_noise_deg=config.decode.verify.attitude_sigma_deg, attitude_bias_deg=config.decode.verify.attitude_bias_sigma_deg
    )
    samples = []
    for r in results:
        view = View.of(r.pose, r.camera, r.center_px) if r.accepted and r.sequence and r.lon is not None else None
        if view is not None:
            samples.append((view, r.sequence, (r.lon, r.lat, r.h)))
    bias = fit_attitude_bias(samples, placement)  # type: ignore[arg-type]
    if bias.n_photos < config.min_sure_photos:
        return None
    sure = [(view, position) for view, _seq, position in samples]
    return bias, fit_attitude_scatter(sure, bias, placement, config.attitude_floor_deg)  # type: ignore[arg-type]


def attitude_decode_config(results: list[DecodeResult], config: ChainConfig) -> DecodeConfig | None:
    """``config.decode`` with the flight's attitude (``flight_attitude``) in its position check: the fitted bias taken
    off each photo's attitude, its covariance and the fitted scatter; None where it cannot be fitted."""
    fitted = flight_attitude(results, config)
    if fitted is None:
        return None
    bias, scatter = fitted
    verify = replace(config.decode.verify, attitude_sigma_deg=scatter, attitude_bias_deg=bias.deg, attitude_bias_cov=bias.cov)
    return replace(config.decode, verify=verify)


def redecode(
    pairs: list[tuple[DecodeResult, NodeMatches | None]],
    template: LedTemplate,
    code: CodeConfig,
    decode: DecodeConfig,
    pool: Pool | None = None,
) -> list[DecodeResult]:
    """The results with every decoded frame's colours decoded again under ``decode``, in ``pool``'s workers when
    given; the others as they were."""
    results = [r for r, _ in pairs]
    todo = [i for i, (first, matches) in enumerate(pairs) if matches is not None and first.status == "decoded"]
    jobs = [(pairs[i][1], decode) for i in todo]
    if pool is not None:
        again = pool.map(_redecode_in_worker, jobs, chunksize=4)
    else:
        again = [decode_matches(matches, template, code=code, config=job_config) for matches, job_config in jobs]
    out = list(results)
    for i, result in zip(todo, again, strict=True):
        first = pairs[i][0]
        result.stage_ms["read"] = first.stage_ms.get("read", 0.0)
        result.ms = first.ms + result.stage_ms["colour"]
        out[i] = result
    return out


def redecode_with_attitude(
    pairs: list[tuple[DecodeResult, NodeMatches | None]],
    template: LedTemplate,
    code: CodeConfig,
    config: ChainConfig,
    pool: Pool | None = None,
) -> list[DecodeResult]:
    """``redecode`` with the flight's attitude in the position check (``attitude_decode_config``); the first pass's
    results where that cannot be fitted."""
    results = [r for r, _ in pairs]
    decode = attitude_decode_config(results, config) if config.fit_attitude else None
    return results if decode is None else redecode(pairs, template, code, decode, pool)


def _redecode_in_worker(job: tuple[NodeMatches | None, DecodeConfig]) -> DecodeResult:
    assert _WORKER is not None and job[0] is not None
    return decode_matches(job[0], _WORKER.template, code=_WORKER.code, config=job[1])


@dataclass
class Revision:
    """Every frame's results again, after the second pass: they replace all the lists sent before."""

    batches: list[list[DecodeResult]]


def run_chain(
    dataset: FlightDataset,
    *,
    workers: int = 1,
    config: ChainConfig = ChainConfig(),
) -> Iterator[list[DecodeResult] | Revision]:
    """Results of every frame in dataset order (one list per frame, one entry per vehicle), as each frame is done;
    with ``config.fit_attitude``, then one ``Revision`` of them all (the first pass's lines stand in for the final ones
    until it comes, so an interrupted run keeps them)."""
    indices = range(len(dataset.frames))
    pool = None
    batches: Iterator[list[tuple[DecodeResult, NodeMatches | None]]]
    if workers <= 1:
        chain = Chain(dataset, config)
        batches = map(chain.process_keeping, indices)
    else:
        ctx = mp.get_context("forkserver" if os.name == "posix" else "spawn")
        pool = ctx.Pool(workers, initializer=_init_worker, initargs=(str(dataset.root), config))
        batches = pool.imap(_work_keeping, indices, chunksize=1)
    try:
        if not config.fit_attitude:
            for batch in batches:
                yield [result for result, _ in batch]
            return
        frames: list[list[tuple[DecodeResult, NodeMatches | None]]] = []
        for batch in batches:
            frames.append(batch)
            yield [result for result, _ in batch]
        pairs = [pair for batch in frames for pair in batch]
        final = iter(redecode_with_attitude(pairs, dataset_template(dataset), dataset_code(dataset), config, pool=pool))
        yield Revision([[next(final) for _ in batch] for batch in frames])
    finally:
        if pool is not None:
            pool.terminate()


def decode_flight(dataset: FlightDataset, *, workers: int = 1, config: ChainConfig = ChainConfig()) -> list[DecodeResult]:
    """``run_chain``'s final results, flat, in dataset order."""
    batches: list[list[DecodeResult]] = []
    for item in run_chain(dataset, workers=workers, config=config):
        if isinstance(item, Revision):
            batches = item.batches
        else:
            batches.append(item)
    return [result for batch in batches for result in batch]


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def results_path(dataset_root: Path, out: Path | None) -> Path:
    return out or dataset_root / "results.jsonl"
