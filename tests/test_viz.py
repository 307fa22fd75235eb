"""The rerun viewer side: messages -> .rrd, read back with rerun's RrdReader."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from waiting import wait_until

from schemas import keys
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.messages import (
    CameraFrame,
    ControlPoint,
    DecodeResult,
    Heartbeat,
    LandingMarker,
    LandingTarget,
    LightSpot,
    NodeMatches,
    RoiResult,
    TargetTelemetry,
)
from services.runtime.bus import Bus
from services.viz.rerun_log import RerunLogger

SEQ = "0102231110210331322"
CAM = CameraIntrinsics(width=640, height=480, fx=500, fy=500, cx=320, cy=240)
POSE = CameraPose(lon=114.0, lat=30.0, h=150.0, yaw=10.0, pitch=-90.0, roll=0.0)


def _messages() -> list[tuple[str, object]]:
    ok, jpeg = cv2.imencode(".jpg", np.full((480, 640, 3), 40, np.uint8))
    assert ok
    frame = CameraFrame(vehicle="obs-1", frame="frames/0001.jpg", index=1, t=1.7e9, pose=POSE, camera=CAM,
                        encoding="jpeg", image=jpeg.tobytes())
    spots = [LightSpot(x=300 + i, y=200 + i, area=12, peak=255, mean=200, bbox=(0, 0, 1, 1)) for i in range(21)]
    roi = RoiResult(observer="obs-1", vehicle="lmuav-1", frame=frame.frame, index=1, t=frame.t, status="ok",
                    roi=(250, 150, 400, 300), prior_center_px=(320, 240), spots=spots, ms={"spots": 3.2})
    nodes = [(300.0 + i, 200.0 + i) for i in range(19)]
    matches = NodeMatches(roi=roi, status="ok", spot_of_led=list(range(19)), confidence=[1.0] * 19, nodes_px=nodes,
                          center_px=(310.0, 210.0))
    decode = DecodeResult(frame=frame.frame, vehicle="lmuav-1", status="decoded", leds_detected=21, roi=roi.roi,
                          nodes_px=nodes, sequence=SEQ, check_ok=True, accepted=True, lon=114.0, lat=30.0, h=120.0,
                          center_px=(310.0, 210.0), ms=40.0, observer="obs-1", index=1, t=frame.t)
    tel = [TargetTelemetry(vehicle="lmuav-1", t=1.7e9 + i * 0.2, lon=114.0 + i * 1e-6, lat=30.0, h=120.0) for i in range(5)]
    cp = ControlPoint(gcp_id="gcp-1", vehicle="lmuav-1", sequence=SEQ, lon=114.0, lat=30.0, h=120.0, n_photos=3,
                      n_agree=3, confirmed=True)
    landing = LandingTarget(vehicle="lmuav-1", frame="images/1.png", t=1.7e9, recognized=True, score=0.91,
                            center_px=(100.0, 100.0),
                            markers={"N": LandingMarker(code="N", centroid_px=(100, 100), area_px=50,
                                                        contour_px=[(90, 90), (110, 90), (100, 120)]), "M": None})
    hb = Heartbeat(service="roi", pid=1, t=1.7e9, uptime_s=3.0, counters={"received": 4})
    return [
        (keys.frame("obs-1"), frame), (keys.roi("obs-1"), roi), (keys.matches("obs-1"), matches),
        (keys.decode("obs-1"), decode), *[(keys.telemetry("lmuav-1"), t) for t in tel],
        (keys.gcp_confirmed("gs"), cp), (keys.landing_target("lmuav-1"), landing), (keys.heartbeat("roi"), hb),
    ]


def _read_rrd(path: Path) -> dict[str, list]:
    rows: dict[str, list] = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:
                rows[f"{chunk.entity_path}|{name}"].extend(batch.column(name).to_pylist())
    return rows


def _assert_contents(rows: dict[str, list]) -> None:
    assert len(rows["/observer/obs-1/image|EncodedImage:blob"]) == 1
    spots = rows["/observer/obs-1/image/spots|Points2D:positions"]
    assert len(spots) == 1 and len(spots[0]) == 21
    assert len(rows["/observer/obs-1/image/roi|Boxes2D:half_sizes"][0]) == 1
    doc = rows["/observer/obs-1/decode|TextDocument:text"][0][0]
    assert "0 10223 111021 0331322" in doc and "accepted" in doc
    labels = rows["/observer/obs-1/image/template|Points2D:labels"][-1]
    assert labels[0] == "0:white" and labels[1] == "1:red" and len(labels) == 19
    assert len(rows["/world/lmuav/lmuav-1/track|LineStrips3D:strips"]) == 5
    assert rows["/world/gcp|Points3D:labels"][0] == ["gcp-1 confirmed (3/3)"]
    assert rows["/landing/lmuav-1/image/center|Points2D:labels"][0] == ["score 0.91"]
    assert len(rows["/world/observer/obs-1/camera|Pinhole:image_from_camera"]) == 1
    assert rows["/metrics/heartbeat/roi/received|Scalars:scalars"][0] == [4.0]


def test_logger_writes_entities_read_back(tmp_path: Path) -> None:
    rec = rr.RecordingStream("lmuav-test")
    path = tmp_path / "out.rrd"
    rec.save(str(path))
    logger = RerunLogger(rec)
    for key, msg in _messages():
        logger.log_message(key, msg)
    rec.flush()
    rec.disconnect()
    _assert_contents(_read_rrd(path))
    assert logger.counts["TargetTelemetry"] == 5


@pytest.mark.timeout(60)
def test_viz_service_streams_bus_to_rrd(router: str, tmp_path: Path) -> None:
    path = tmp_path / "live.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "services.viz.service", "--save", str(path)])
    try:
        with Bus() as bus:
            bus.subscribe("system/viz/heartbeat", lambda k, m: None)
            assert wait_until(lambda: bus.counters["received"] > 0, 20), "viz service sent no heartbeat"
            for key, msg in _messages():
                bus.publish(key, msg)  # type: ignore[arg-type]
                time.sleep(0.02)
            time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    assert proc.returncode == 0
    _assert_contents(_read_rrd(path))


def test_replay_to_rerun_converts_a_recording(tmp_path: Path) -> None:
    from lmuav.mcaplog import McapLogWriter

    log = tmp_path / "flight.mcap"
    with McapLogWriter(log) as writer:
        for i, (key, msg) in enumerate(_messages()):
            writer.write(key, msg, log_time_ns=int(1.7e18) + i * 1_000_000)  # type: ignore[arg-type]
    out = tmp_path / "flight.rrd"
    proc = subprocess.run([sys.executable, "-m", "lmuav.cli", "replay", str(log), "--to-rerun", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "written to" in proc.stdout
    _assert_contents(_read_rrd(out))


@pytest.mark.timeout(60)
def test_viz_service_exits_promptly_when_its_viewer_is_not_there(router: str) -> None:
    from tests.conftest import free_port

    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"  # nothing listens: the gRPC sink keeps retrying
    proc = subprocess.Popen([sys.executable, "-m", "services.viz.service", "--connect", url],
                            stderr=subprocess.PIPE, text=True)
    try:
        with Bus() as bus:
            bus.subscribe("system/viz/heartbeat", lambda k, m: None)
            assert wait_until(lambda: bus.counters["received"] > 0, 20), "viz service sent no heartbeat"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert time.monotonic() - t0 < 2.5, "the rerun SDK's 5 s shutdown wait was not skipped"
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in proc.stderr.read()
