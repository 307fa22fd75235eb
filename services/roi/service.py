"""ROI service: observer/*/frame + lmuav/*/telemetry -> extract_roi -> observer/<id>/roi.

``python -m services.roi.service [--config ZENOH.json5] [--template FILE] [--vehicle ID ...]``.
Telemetry is kept per vehicle (services.roi.prior.TelemetryHistory); each frame is processed
for every target vehicle (those named with --vehicle, else every vehicle heard so far), on one
worker thread behind a small queue so Zenoh's callback thread never blocks. When ROI extraction
falls behind, the oldest waiting frames are dropped and counted. A frame that cannot be decoded
or has no pose gives an RoiResult with status ``error`` and the reason; the service goes on.
"""

from __future__ import annotations

import argparse
import logging

from schemas import keys
from schemas.led_template import LedTemplate, TemplateError, load_template
from schemas.messages import CameraFrame, RoiResult, TargetTelemetry
from services.frames.images import frame_is_current
from services.roi.extract import RoiConfig, extract_roi
from services.roi.prior import DEFAULT_CATCH_UP_S, TelemetryHistory
from services.runtime.bus import Bus
from services.runtime.service import run_main
from services.runtime.worker import DropOldestWorker, Subscription, run_worker_service

log = logging.getLogger("lmuav.roi")


class RoiWorker:
    """Keeps the telemetry history; frames are queued and processed on a DropOldestWorker thread."""

    def __init__(self, bus: Bus, template: LedTemplate, config: RoiConfig, vehicles: list[str], max_queue: int = 4) -> None:
        self.bus, self.template, self.config, self.vehicles = bus, template, config, vehicles
        self.history = TelemetryHistory()
        self.worker: DropOldestWorker[CameraFrame] = DropOldestWorker(
            bus, self.handle_frame, "roi-worker", max_queue, dropped_counter="frames_dropped"
        )

    def on_telemetry(self, _key: str, record: TargetTelemetry) -> None:
        self.history.add(record)
        self.bus.count("telemetry")

    def on_frame(self, key: str, frame: CameraFrame) -> None:
        self.worker.offer(key, frame)

    def process(self, observer: str, frame: CameraFrame) -> list[RoiResult]:
        config = RoiConfig(**{**self.config.__dict__, "observer": observer})
        vehicles = self.vehicles or self.history.vehicles()
        results = []
        for vehicle in vehicles:
            # each target's ROI decodes only its part of a JPEG; a raw frame in shared memory is read in place
            choice = self.history.nearest(frame.t, vehicle, config.max_gap_s, DEFAULT_CATCH_UP_S)
            roi = extract_roi(frame, choice.record, self.template, config=config, vehicle=vehicle)
            if choice.record is None:
                roi.reason = choice.reason
            results.append(roi)
        if not vehicles:
            self.bus.count("frames_without_targets")
        if frame.shared is not None and not frame_is_current(frame):
            # the producer reused the shared-memory slot while we read it: the crops may be torn
            self.bus.count("frames_overwritten")
            reason = f"{frame.frame}: overwritten in shared memory while being read (ROI extraction fell behind the camera)"
            results = [
                RoiResult(observer=observer, vehicle=r.vehicle, frame=frame.frame, index=frame.index, t=frame.t, status="error", reason=reason)
                for r in results
            ]
        return results

    def handle_frame(self, key: str, frame: CameraFrame) -> None:
        observer = key.split("/")[1]
        for roi in self.process(observer, frame):
            self.bus.count(f"roi_{roi.status}")
            if roi.status == "error":
                log.warning("%s (%s): %s", roi.frame, roi.vehicle, roi.reason)
            self.bus.publish(keys.roi(observer), roi)

    def start(self) -> None:
        self.worker.start()

    def stop(self) -> None:
        self.worker.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.roi.service", description=__doc__)
    parser.add_argument("--config", help="Zenoh client config (JSON5); default: loopback router")
    parser.add_argument("--template", help="LED template file (default: the project's lmuav-x4-19)")
    parser.add_argument("--vehicle", action="append", default=[], help="target vehicle id (repeat); default: every one heard")
    parser.add_argument("--max-gap", type=float, default=RoiConfig.max_gap_s, help="telemetry farther than this (s) from a photo is no prior")
    parser.add_argument("--prior-sigma", type=float, default=RoiConfig.prior_sigma_h_m, help="horizontal 1-sigma of the linked position (m)")
    parser.add_argument("--name", default="roi", help="service name in heartbeats")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s roi %(levelname)s %(message)s")
    try:
        template = load_template(args.template)
    except TemplateError as exc:
        log.error("%s", exc)
        return 2
    config = RoiConfig(max_gap_s=args.max_gap, prior_sigma_h_m=args.prior_sigma, prior_sigma_v_m=args.prior_sigma * 5 / 3)
    def build(bus: Bus) -> tuple[RoiWorker, list[Subscription]]:
        worker = RoiWorker(bus, template, config, args.vehicle)
        return worker, [
            ("lmuav/*/telemetry", worker.on_telemetry, TargetTelemetry),
            ("observer/*/frame", worker.on_frame, CameraFrame),
        ]

    return run_worker_service(args.name, "observer", args.config, build)

if __name__ == "__main__":
    run_main(main)
