"""The landing service as an OS process on a real Zenoh router: downward-camera frames in, LandingTarget on
the bus, MAVLink 2 LANDING_TARGET over UDP loopback to a pymavlink receiver at >= 10 Hz."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import cv2
import pytest
from waiting import wait_until

from lmuav.errors import UserError
from schemas import keys
from schemas.camera import CameraIntrinsics
from schemas.messages import CameraFrame, Heartbeat, LandingTarget
from services.landing.mavlink import angles, check_url, mavutil
from services.runtime.bus import Bus
from tests.test_landing_scenes import platform_scene

CAMERA = CameraIntrinsics(width=1280, height=960, fx=1000.0, fy=1000.0, cx=639.5, cy=479.5, dist=[0, 0, 0, 0, 0])
CENTRE = (800.0, 400.0)


@pytest.fixture(scope="module", autouse=True)
def compiled_segmentation() -> None:
    """The segmentation's compiled loops in their on-disk cache before a service starts (a first compile takes
    seconds, longer than the test waits for the service's heartbeats)."""
    from services.landing.kernels import warm_up

    warm_up()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_angles_and_url_rules() -> None:
    assert angles((639.5, 479.5), CAMERA) == pytest.approx((0.0, 0.0), abs=1e-9)
    ax, ay = angles((1639.5, 479.5 - 1000.0), CAMERA)
    assert ax == pytest.approx(math.pi / 4, abs=1e-6) and ay == pytest.approx(-math.pi / 4, abs=1e-6)
    # a half-size image of the same camera: the same ray
    assert angles((319.5, 239.5), CAMERA, (640, 480)) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert check_url("udpout:127.0.0.1:14551") and check_url("/dev/ttyACM0")
    for bad in ("udpout:10.0.0.2:14550", "tcp:192.168.1.1:5760", "udpbcast:127.255.255.255:14550", "bogus"):
        with pytest.raises(UserError):
            check_url(bad)


def test_service_publishes_targets_and_streams_landing_target(router: str) -> None:
    port = _free_udp_port()
    receiver = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    img, _, _ = platform_scene(px_per_mm=1.2, centre=CENTRE, angle_deg=20.0)
    jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.landing.service", "--vehicle", "t1", "--fc", f"udpout:127.0.0.1:{port}",
         "--name", "landing-test", "--hold-s", "3.0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy(),
    )
    targets: list[LandingTarget] = []
    beats: list[Heartbeat] = []
    mav: list[tuple[float, object]] = []
    stop = threading.Event()

    def receive() -> None:
        while not stop.is_set():
            msg = receiver.recv_match(type=["LANDING_TARGET", "HEARTBEAT"], blocking=True, timeout=0.2)
            if msg is not None:
                mav.append((time.monotonic(), msg))

    rx = threading.Thread(target=receive, daemon=True)
    rx.start()
    try:
        with Bus() as bus:
            bus.subscribe(keys.landing_target("t1"), lambda _k, m: targets.append(m), LandingTarget)
            bus.subscribe(keys.heartbeat("landing-test"), lambda _k, m: beats.append(m), Heartbeat)
            assert wait_until(lambda: beats, 20, poll_s=0.1), "the service never sent a heartbeat"
            # 5 Hz camera: the service must still feed the flight controller at >= 10 Hz. At least 3 s of frames,
            # longer until five targets are out (a loaded CI machine slows each frame several times over)
            t_min, t_max = time.monotonic() + 3.0, time.monotonic() + 15.0
            i = 0
            while time.monotonic() < t_min or (len(targets) < 5 and time.monotonic() < t_max):
                bus.publish(keys.landing_frame("t1"), CameraFrame(
                    vehicle="t1", frame=f"f{i:03d}", index=i, t=1.7e9 + i * 0.2, camera=CAMERA, encoding="jpeg", image=jpeg,
                ))
                i += 1
                time.sleep(0.2)
            bad = CameraFrame(vehicle="t1", frame="bad", t=1.8e9, encoding="bgr8", width=10, height=10, image=b"\x00" * 7)
            bus.publish(keys.landing_frame("t1"), bad)
            time.sleep(1.5)
            stop.set()
            rx.join(2)
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            good = [t for t in targets if t.frame != "bad"]
            assert len(good) >= 5 and all(t.recognized for t in good)  # frames that wait are dropped under load
            want = angles(CENTRE, CAMERA)
            assert good[-1].angle_x_rad == pytest.approx(want[0], abs=0.01)
            assert good[-1].angle_y_rad == pytest.approx(want[1], abs=0.01)
            assert good[-1].distance_m == pytest.approx(1000.0 / 1.2 / 1000.0, rel=0.1)
            bad_result = [t for t in targets if t.frame == "bad"]
            assert bad_result and bad_result[0].recognized is False
            assert beats[-1].counters.get("bad_frames", 0) >= 1 and beats[-1].counters.get("recognized", 0) >= 5
            landing = [(ts, m) for ts, m in mav if m.get_type() == "LANDING_TARGET"]
            assert any(m.get_type() == "HEARTBEAT" for _, m in mav)
            assert len(landing) >= 20
            # The hold outlasts the slowest frame a loaded CI machine took, so the stream is the schedule's alone;
            # the schedule itself is checked exactly, on a fake clock, below
            first = landing[0][0]
            window = [ts for ts, _ in landing if first + 0.5 <= ts <= first + 2.5]
            gaps = sorted(b - a for a, b in zip(window, window[1:], strict=False))
            assert len(window) >= 17 and gaps[len(gaps) // 2] <= 0.105, f"{len(window)} LANDING_TARGET in 2 s: {gaps}"
            msg = landing[-1][1]
            assert msg.frame == mavutil.mavlink.MAV_FRAME_BODY_FRD
            assert msg.get_msgbuf()[0] == 0xFD  # MAVLink 2
            assert msg.angle_x == pytest.approx(want[0], abs=0.01) and msg.angle_y == pytest.approx(want[1], abs=0.01)
            assert msg.distance == pytest.approx(0.833, rel=0.1)
            assert msg.type == mavutil.mavlink.LANDING_TARGET_TYPE_VISION_FIDUCIAL and msg.position_valid == 0
            assert msg.time_usec == int(good[-1].t * 1e6)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=5)
        assert time.monotonic() - t0 < 2.5 and proc.returncode == 0
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        receiver.close()


class _RecordingSender:
    def __init__(self) -> None:
        self.sent: list[int] = []

    def heartbeat_if_due(self) -> None:
        pass

    def send(self, t_us: int, _ax: float, _ay: float, _dist: float | None) -> None:
        self.sent.append(t_us)


def test_stream_schedule_holds_rate_without_bursts(monkeypatch: pytest.MonkeyPatch) -> None:
    """tick() at the runner's 20 ms with jitter sends exactly --rate-hz; a late tick does not stretch the
    period below the rate; a stall longer than a period restarts the schedule instead of bursting; the
    target stops going out --hold-s after its recognition."""
    from services.landing import service as landing_service

    clock = [1000.0]
    monkeypatch.setattr(landing_service.time, "monotonic", lambda: clock[0])
    sender = _RecordingSender()
    null_bus = type("NullBus", (), {"count": lambda self, _name: None})()
    svc = landing_service.LandingService(null_bus, "t1", None, sender, None, rate_hz=10.0, hold_s=2.0)  # type: ignore[arg-type]
    svc._latest = (clock[0], 0.1, -0.1, 1.0, 7)

    def run_ticks(seconds: float, step: float) -> list[float]:
        times = []
        end = clock[0] + seconds
        while clock[0] < end:
            before = len(sender.sent)
            svc.tick()
            if len(sender.sent) > before:
                times.append(clock[0])
            clock[0] += step
        return times

    try:
        steady = run_ticks(1.0, 0.021)  # 21 ms ticks: each send is the first tick at or after its due time
        assert len(steady) == 10
        assert all(0.083 < b - a < 0.106 for a, b in zip(steady, steady[1:], strict=False))
        clock[0] += 0.35  # a stall of 3.5 periods: one send on return, then every 100 ms again, no burst
        after = run_ticks(0.5, 0.02)
        assert len(after) == 5 and all(b - a == pytest.approx(0.1, abs=0.021) for a, b in zip(after, after[1:], strict=False))
        clock[0] = svc._latest[0] + 2.01  # older than --hold-s: nothing goes out
        assert run_ticks(0.5, 0.02) == []
    finally:
        svc.close()
