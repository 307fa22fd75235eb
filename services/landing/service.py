"""Landing service: the LMUAV's downward camera frames in, LandingTarget out on the bus, and MAVLink
LANDING_TARGET to the flight controller.

    python -m services.landing.service --vehicle lmuav-1 --fc udpout:127.0.0.1:14551

Frames are recognised on a worker thread, newest first (a frame that waits while a newer one arrives
is dropped and counted). While a recognised target is younger than --hold-s, LANDING_TARGET is sent
at least --rate-hz times a second (ArduPilot's precision landing wants a steady >= 10 Hz stream).
Recognition runs on one core (OpenCV and BLAS single-threaded): on a two-core companion computer the
other core keeps the stream and the bus on time however long a frame takes.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np

from lmuav.errors import UserError
from schemas import keys
from schemas.camera import CameraIntrinsics
from schemas.messages import CameraFrame, LandingTarget
from services.landing.detector import LandingDetection, LandingDetector
from services.landing.mavlink import LandingTargetSender, angles
from services.runtime.bus import Bus, load_config
from services.runtime.service import ServiceRunner, compute_on_one_core, run_main

log = logging.getLogger("lmuav.landing")


def frame_image(frame: CameraFrame) -> np.ndarray | bytes:
    """The frame's pixels: encoded bytes for JPEG/PNG, an array for raw encodings (sizes checked)."""
    if frame.encoding in ("jpeg", "png"):
        return frame.image
    channels = {"bgr8": 3, "rgb8": 3, "mono8": 1}[frame.encoding]
    if not frame.width or not frame.height:
        raise ValueError(f"raw {frame.encoding} frame without width/height")
    if len(frame.image) != frame.width * frame.height * channels:
        raise ValueError(f"{frame.encoding} frame of {len(frame.image)} bytes is not {frame.width} x {frame.height} x {channels}")
    img = np.frombuffer(frame.image, np.uint8).reshape(frame.height, frame.width, channels)
    if frame.encoding == "rgb8":
        img = img[:, :, ::-1]
    return img if channels == 3 else img[:, :, 0]


class LandingService:
    def __init__(self, bus: Bus, vehicle: str, detector: LandingDetector, sender: LandingTargetSender | None,
                 camera: CameraIntrinsics | None, rate_hz: float, hold_s: float) -> None:
        self.bus, self.vehicle, self.detector, self.sender = bus, vehicle, detector, sender
        self.camera, self.rate_hz, self.hold_s = camera, rate_hz, hold_s
        self.key_out = keys.landing_target(vehicle)
        self._pending: CameraFrame | None = None
        self._cond = threading.Condition()
        self._stop = False
        self._latest: tuple[float, float, float, float | None, int] | None = None
        """(monotonic time of recognition, angle_x, angle_y, distance, time_usec) of the newest target."""
        self._next_due = 0.0
        self._send_lock = threading.Lock()
        self._worker = threading.Thread(target=self._work, name="landing-worker", daemon=True)
        self._worker.start()

    def on_frame(self, _key: str, frame: CameraFrame) -> None:
        with self._cond:
            if self._pending is not None:
                self.bus.count("frames_dropped")
            self._pending = frame
            self._cond.notify()

    def _work(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait(0.5)
                if self._stop:
                    return
                frame, self._pending = self._pending, None
            try:
                self.process(frame)
            except Exception:  # one bad frame must not stop the service
                self.bus.count("frame_errors")
                log.exception("frame %s failed", frame.frame)

    def process(self, frame: CameraFrame) -> LandingTarget:
        camera = frame.camera or self.camera
        try:
            image = frame_image(frame)
        except ValueError as exc:
            self.bus.count("bad_frames")
            log.warning("frame %s from %s: %s", frame.frame, frame.vehicle, exc)
            det = LandingDetection(recognized=False, score=0.0, error=str(exc))
        else:
            det = self.detector.detect(image, camera)
            if det.error is not None:
                self.bus.count("bad_frames")
                log.warning("frame %s from %s: %s", frame.frame, frame.vehicle, det.error)
        target = LandingTarget(
            vehicle=self.vehicle, frame=frame.frame, t=frame.t, recognized=det.recognized, score=det.score,
            center_px=det.center_px, angle_deg=det.angle_deg, markers=det.message_markers(), resolution=det.resolution,
            distance_m=det.distance_m, ms=det.ms,
        )
        if det.recognized and det.center_px is not None and camera is not None:
            ax, ay = angles(det.center_px, camera, det.image_size)
            target.angle_x_rad, target.angle_y_rad = ax, ay
            self.bus.count("recognized")
            with self._send_lock:
                self._latest = (time.monotonic(), ax, ay, det.distance_m, int(frame.t * 1e6))
            self._send_latest()
        elif det.recognized:
            self.bus.count("recognized_without_intrinsics")
        self.bus.publish(self.key_out, target)
        return target

    def _send_latest(self) -> None:
        if self.sender is None:
            return
        with self._send_lock:
            if self._latest is None or time.monotonic() - self._latest[0] > self.hold_s:
                return
            _, ax, ay, dist, t_us = self._latest
            self.sender.send(t_us, ax, ay, dist)
        self.bus.count("landing_target_sent")

    def tick(self) -> None:
        if self.sender is None:
            return
        self.sender.heartbeat_if_due()
        now, period = time.monotonic(), 1.0 / self.rate_hz
        if now < self._next_due:
            return
        # The due time moves by whole periods, so a late tick on a busy machine does not stretch the period below
        # --rate-hz; after a stall of more than a period the schedule restarts from now rather than bursting.
        self._next_due = self._next_due + period if now - self._next_due < period else now + period
        self._send_latest()

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._worker.join(2.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.landing.service", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="Zenoh client config (JSON5); default: loopback router")
    parser.add_argument("--vehicle", default="lmuav-1", help="vehicle id whose landing camera to read")
    parser.add_argument("--fc", help="flight controller MAVLink URL (udpout:127.0.0.1:PORT, tcp:..., /dev/ttyX); none: bus only")
    parser.add_argument("--profile", default="design", help="design, paper or a profile JSON from `lmuav landing calibrate`")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="least LANDING_TARGET rate while a target is held")
    parser.add_argument("--hold-s", type=float, default=0.5, help="resend a recognised target for this long")
    parser.add_argument("--name", default="landing", help="service name in heartbeats")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s landing %(levelname)s %(message)s")
    # Multi-threaded OpenCV took both cores of a loaded two-core machine and starved the sender: 12
    # LANDING_TARGET in 2 s where 20 were due (CI, stop 20).
    compute_on_one_core()
    try:
        detector = LandingDetector(args.profile)
        sender = LandingTargetSender(args.fc) if args.fc else None
        bus = Bus(load_config(args.config), name=args.name)
    except (UserError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    runner = ServiceRunner(args.name, "lmuav", bus)
    runner.install_signal_handlers()
    service = LandingService(bus, args.vehicle, detector, sender, None, args.rate_hz, args.hold_s)
    bus.subscribe(keys.landing_frame(args.vehicle), service.on_frame, CameraFrame)
    try:
        runner.run(tick=service.tick, tick_s=0.02)
    finally:
        service.close()
        bus.close()
        if sender is not None:
            sender.close()
    return 0


if __name__ == "__main__":
    run_main(main)
