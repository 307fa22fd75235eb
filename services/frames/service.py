"""Frame source service (observer role): publish photos with pose on observer/<id>/frame.

``python -m services.frames.service [--config ZENOH.json5] (--dataset DIR | --dji DIR | --video PATH | --device N)``
with ``--rate HZ`` (0 = as fast as the bus takes them; datasets default to their own time
stamps' pace), ``--loop``, ``--observer ID``. ``--with-telemetry`` replays a dataset's
telemetry.jsonl on lmuav/<vehicle>/telemetry in time order with its frames, so one dataset
drives the whole observer chain. A frame that cannot be read is logged (one line), counted
(``frames_bad``) and skipped; the service keeps going.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Iterable
from pathlib import Path

from lmuav.errors import UserError
from schemas import keys
from schemas.camera import CameraIntrinsics, CameraPose
from services.frames.sources import DatasetFrameSource, DjiFolderSource, FrameItem, OpenCvSource
from services.roi.prior import telemetry_from_record
from services.runtime.bus import Bus, load_config
from services.runtime.service import ServiceRunner, run_main

log = logging.getLogger("lmuav.frames")


def _source(args: argparse.Namespace) -> tuple[Iterable[FrameItem], DatasetFrameSource | None]:
    camera = CameraIntrinsics.model_validate_json(Path(args.camera).read_text(encoding="utf-8")) if args.camera else None
    if args.dataset:
        src = DatasetFrameSource(args.dataset, observer=args.observer)
        return src, src
    if args.dji:
        return DjiFolderSource(args.dji, observer=args.observer, camera=camera, geoid_undulation_m=args.geoid_undulation, utc_offset_h=args.utc_offset), None
    pose = CameraPose.model_validate_json(args.pose) if args.pose else None
    target = args.video if args.video else int(args.device)
    return OpenCvSource(target, camera=camera, pose=pose, observer=args.observer, max_frames=args.max_frames, ring_slots=args.shared_ring), None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.frames.service", description=__doc__)
    parser.add_argument("--config", help="Zenoh client config (JSON5); default: loopback router")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--dataset", help="lmuav-flight dataset folder")
    what.add_argument("--dji", help="folder of DJI JPEGs")
    what.add_argument("--video", help="video file (OpenCV)")
    what.add_argument("--device", help="camera device index (OpenCV)")
    parser.add_argument("--observer", default="observer-1", help="observer vehicle id (key observer/<id>/frame)")
    parser.add_argument("--rate", type=float, default=None, help="frames per second (0: no pacing; default: dataset time stamps, else 2)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--with-telemetry", action="store_true", help="also publish the dataset's telemetry")
    parser.add_argument("--camera", help="camera model JSON for --dji/--video/--device")
    parser.add_argument("--pose", help="fixed camera pose JSON for --video/--device")
    parser.add_argument("--geoid-undulation", type=float, default=None, help="--dji: constant geoid undulation (m) instead of EGM96")
    parser.add_argument("--utc-offset", type=float, default=0.0, help="--dji: time zone of the drone clock (h)")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    parser.add_argument(
        "--shared-ring", type=int, default=0, metavar="SLOTS",
        help="--video/--device: publish raw frames through a shared-memory ring of SLOTS frames (consumers on this host only)",
    )
    parser.add_argument("--name", default="frames", help="service name in heartbeats")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s frames %(levelname)s %(message)s")
    try:
        source, dataset = _source(args)
    except (UserError, OSError, ValueError) as exc:
        log.error("%s", str(exc).splitlines()[0])
        return 2
    bus = Bus(load_config(args.config), name=args.name)
    runner = ServiceRunner(args.name, "observer", bus)
    runner.install_signal_handlers()
    rate = args.rate if args.rate is not None else (None if dataset is not None else 2.0)
    state: dict = {"iterator": None, "pending": None, "next_at": 0.0, "t0": None, "wall0": 0.0, "telemetry": [], "tel_i": 0, "sent": 0, "done": False}

    def restart() -> None:
        state["iterator"] = iter(source)
        state["t0"] = None
        if dataset is not None and args.with_telemetry:
            state["telemetry"] = sorted((rec for _, rec, _ in dataset.telemetry() if rec is not None), key=lambda r: r.t)
            state["tel_i"] = 0

    def publish_telemetry_until(t: float) -> None:
        records = state["telemetry"]
        while state["tel_i"] < len(records) and records[state["tel_i"]].t <= t:
            rec = records[state["tel_i"]]
            bus.publish(keys.telemetry(rec.vehicle), telemetry_from_record(rec))
            state["tel_i"] += 1

    def next_item() -> FrameItem | None:
        try:
            return next(state["iterator"])
        except StopIteration:
            if args.loop:
                restart()
                return None
            state["done"] = True
            log.info("end of source after %d frames", state["sent"])
        except UserError as exc:
            log.error("%s", exc)
            state["done"] = True
        return None

    def tick() -> None:
        if state["done"] or time.monotonic() < state["next_at"]:
            return
        item = state["pending"] or next_item()
        state["pending"] = None
        if item is None:
            return
        if item.frame is None:
            log.warning("%s", item.error)
            bus.count("frames_bad")
            return
        if rate is None:
            # the dataset's own pace: frame time stamps relative to the first one
            if state["t0"] is None:
                state["t0"], state["wall0"] = item.frame.t, time.monotonic()
            due = state["wall0"] + (item.frame.t - state["t0"])
            if time.monotonic() < due:
                state["pending"], state["next_at"] = item, due
                return
        if state["telemetry"]:
            publish_telemetry_until(item.frame.t + 0.5)
        bus.publish(keys.frame(args.observer), item.frame)
        state["sent"] += 1
        bus.count("frames_sent")
        if args.max_frames is not None and state["sent"] >= args.max_frames:
            state["done"] = True
        if rate:
            state["next_at"] = time.monotonic() + 1.0 / rate

    restart()
    try:
        runner.run(tick=tick, tick_s=0.01)
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    run_main(main)
