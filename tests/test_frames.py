"""Frame sources (dataset folder, video through OpenCV) and the frames -> ROI services over a real Zenoh router."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from spot_scenes import make_scene, write_dataset
from waiting import wait_until

from schemas.messages import CameraFrame, RoiResult
from services.frames.sources import DatasetFrameSource, OpenCvSource
from services.runtime.bus import Bus


def _dataset(root: Path, n: int = 3, telemetry_offset_s: float = 0.0) -> None:
    write_dataset(root, [make_scene(range_m=40.0, f=1800.0, offset_px=(10.0 * i, -5.0 * i), seed=i) for i in range(n)], telemetry_offset_s=telemetry_offset_s)


def test_dataset_source_reports_bad_frames_and_goes_on(tmp_path: Path) -> None:
    _dataset(tmp_path, n=3)
    lines = (tmp_path / "frames.jsonl").read_text().splitlines()
    nan_pose = json.loads(lines[0])
    nan_pose["frame"] = "frames/nan.jpg"
    lines.insert(1, json.dumps(nan_pose).replace('"yaw": 10.0', '"yaw": NaN'))
    lines.insert(2, "{not json")
    missing = json.loads(lines[0]) | {"frame": "frames/missing.jpg"}
    lines.append(json.dumps(missing))
    (tmp_path / "frames.jsonl").write_text("\n".join(lines) + "\n")
    data = (tmp_path / "frames/0001.jpg").read_bytes()
    (tmp_path / "frames/0001.jpg").write_bytes(data[: len(data) // 3])
    items = list(DatasetFrameSource(tmp_path))
    assert [i.frame is not None for i in items] == [True, False, False, False, True, False]
    assert "NaN" in items[1].error and items[1].name == "frames/nan.jpg"
    assert "not valid JSON" in items[2].error
    assert "truncated JPEG" in items[3].error
    assert "cannot read" in items[5].error and "missing.jpg" in items[5].error
    assert items[0].frame.camera.fx == 1800.0 and items[0].frame.encoding == "jpeg"


def test_video_file_source_yields_jpeg_frames(video_clip: Path) -> None:
    items = list(OpenCvSource(str(video_clip)))
    assert len(items) == 5 and all(i.frame is not None for i in items)
    assert abs(items[1].frame.t - items[0].frame.t - 0.1) < 1e-6 and items[0].frame.frame == "clip.avi#000000"
    decoded = cv2.imdecode(np.frombuffer(items[3].frame.image, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (48, 64, 3) and abs(int(decoded.mean()) - 120) < 4


def test_frames_and_roi_services_over_the_bus(router: str, tmp_path: Path) -> None:
    _dataset(tmp_path, n=3)
    got: list[RoiResult] = []
    done = threading.Event()
    with Bus() as bus:

        def on_roi(_key: str, roi: RoiResult) -> None:
            got.append(roi)
            if len(got) >= 3:
                done.set()

        bus.subscribe("observer/*/roi", on_roi, RoiResult)
        roi_proc = subprocess.Popen([sys.executable, "-m", "services.roi.service", "--vehicle", "lmuav-1"], stderr=subprocess.PIPE, text=True)
        time.sleep(2.0)
        frames_proc = subprocess.Popen(
            [sys.executable, "-m", "services.frames.service", "--dataset", str(tmp_path), "--with-telemetry", "--rate", "4"],
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert done.wait(30), f"got {len(got)} ROI results"
            # a frame whose JPEG is cut short: an error result with the reason, and the service goes on
            bad = make_scene(range_m=40.0, f=1800.0).frame
            bad = bad.model_copy(update={"frame": "bad.jpg", "image": bad.image[:500]})
            count = len(got)
            bus.publish("observer/observer-1/frame", bad)
            wait_until(lambda: any(r.frame == "bad.jpg" for r in got[count:]), 10)
            errors = [r for r in got[count:] if r.frame == "bad.jpg"]
            assert errors and errors[0].status == "error" and "truncated JPEG" in errors[0].reason
            assert roi_proc.poll() is None
        finally:
            for proc in (frames_proc, roi_proc):
                proc.send_signal(signal.SIGTERM)
            started = time.monotonic()
            codes = [p.wait(10) for p in (frames_proc, roi_proc)]
            stopped_in = time.monotonic() - started
    assert codes == [0, 0] and stopped_in < 4.0
    assert [r.status for r in got[:3]] == ["ok", "ok", "ok"]
    assert all(len(r.spots) == 19 and r.crop is not None and r.prior is not None for r in got[:3])
    assert got[0].frame == "frames/0000.jpg" and got[0].observer == "observer-1"


def test_jpeg_region_decode_equals_the_full_decode() -> None:
    from services.frames.images import _turbojpeg, decode_frame, decode_region, encode_jpeg, image_size

    assert _turbojpeg() is not None, "libturbojpeg0 (Makefile DEB_PACKAGES) and PyTurboJPEG are set up by make"
    rng = np.random.default_rng(5)
    image = cv2.GaussianBlur(rng.integers(0, 255, (600, 808, 3), np.uint8), (0, 0), 2)
    frame = CameraFrame(vehicle="o", frame="r.jpg", t=0.0, encoding="jpeg", image=encode_jpeg(image, 90))
    full = decode_frame(frame)
    assert image_size(frame) == (808, 600)
    for box in [(101, 77, 333, 260), (0, 0, 40, 40), (700, 10, 808, 90), (0, 0, 808, 600), (500, 560, 600, 600)]:
        region = decode_region(frame, box)
        x0, y0, x1, y1 = box
        cut = region.pixels[y0 - region.y0:y1 - region.y0, x0 - region.x0:x1 - region.x0]
        assert np.array_equal(cut, full[y0:y1, x0:x1]), box
    small = decode_region(frame, (101, 77, 333, 260))
    assert not small.whole and small.pixels.shape[0] * small.pixels.shape[1] < 0.25 * 808 * 600
    # 600 x 808 ends in a partial MCU row and column: boxes on those edges are cut too, not decoded whole
    assert not decode_region(frame, (500, 560, 600, 600)).whole
    assert not decode_region(frame, (700, 10, 808, 90)).whole
    assert decode_region(frame, (0, 0, 808, 600)).whole


def test_partial_jpeg_decoding_equals_libjpeg_turbos_full_decode_and_refuses_bad_data() -> None:
    from turbojpeg import TurboJPEG

    from services.frames import jpeg_region
    from services.frames.images import encode_jpeg

    assert jpeg_region.available(), "make builds services/frames/_jpeg_region.so"
    rng = np.random.default_rng(8)
    image = cv2.GaussianBlur(rng.integers(0, 255, (1000, 1208, 3), np.uint8), (0, 0), 1.5)
    data = encode_jpeg(image, 92)
    full = TurboJPEG().decode(data)
    boxes = [(0, 0, 1208, 16), (0, 984, 1208, 1000), (1200, 0, 1208, 1000), (16, 16, 1192, 984)]
    for _ in range(40):
        x0, y0 = int(rng.integers(0, 1150)) // 16 * 16, int(rng.integers(0, 950))
        boxes.append((x0, y0, int(rng.integers(x0 + 8, 1209)), int(rng.integers(y0 + 1, 1001))))
    for x0, y0, x1, y1 in boxes:
        pixels = jpeg_region.region(data, x0, y0, x1, y1, 16)
        assert pixels is not None and pixels.shape == (y1 - y0, x1 - x0, 3)
        # rows are exact; only the cut's first and last columns may differ (their chroma neighbours are cut off)
        inner = slice(1 if x0 > 0 else 0, -1 if x1 < 1208 else None)
        assert np.array_equal(pixels[:, inner], full[y0:y1, x0:x1][:, inner]), (x0, y0, x1, y1)
    for bad in (data[: len(data) // 2] + b"\xff\xd9", b"\xff\xd8" + bytes(200)):  # truncated; no header
        with pytest.raises(jpeg_region.JpegRegionError):
            jpeg_region.region(bad, 0, 800, 64, 900, 16)
    with pytest.raises(jpeg_region.JpegRegionError, match="outside"):
        jpeg_region.region(data, 0, 990, 64, 1010, 16)
