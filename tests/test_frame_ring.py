"""Raw frames through the shared-memory ring: in place, between real processes over a real Zenoh router."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from schemas import keys
from schemas.messages import CameraFrame
from services.frames.images import FrameImageError, decode_frame, frame_is_current
from services.frames.sources import OpenCvSource
from services.runtime.bus import Bus
from services.runtime.frame_ring import (
    PREFIX,
    SHM_DIR,
    FrameRing,
    RingReader,
    SharedFrameError,
    remove_stale_rings,
)


def _frame(ref, width: int, height: int, name: str = "f") -> CameraFrame:
    return CameraFrame(vehicle="obs", frame=name, t=0.0, encoding="bgr8", width=width, height=height, image=b"", shared=ref)


def test_slot_round_trip_and_reuse_detected(tmp_path: Path) -> None:
    image = np.random.default_rng(3).integers(0, 255, (30, 40, 3), np.uint8)
    with FrameRing("t", image.nbytes, slots=2, directory=tmp_path) as ring:
        reader = RingReader(tmp_path)
        ref = ring.put(image)
        view = reader.read(ref)
        assert not view.flags.writeable and np.array_equal(view.reshape(image.shape), image)
        assert reader.is_current(ref)
        ring.put(image)
        assert reader.is_current(ref)  # the other slot
        slot = ring.acquire(image.nbytes)  # the first slot again: being written
        assert not reader.is_current(ref)
        with pytest.raises(SharedFrameError, match="reused"):
            reader.read(ref)
        slot.array[:] = 7
        newer = ring.commit(slot)
        assert newer.generation > ref.generation and reader.read(newer).max() == 7
        path = ring.path
    assert not path.exists()


def test_references_that_cannot_be_read_here(tmp_path: Path) -> None:
    with FrameRing("t", 100, directory=tmp_path) as ring:
        ref = ring.put(bytes(100))
    reader = RingReader(tmp_path)
    with pytest.raises(SharedFrameError, match="gone"):
        reader.read(ref)
    with pytest.raises(SharedFrameError, match="another host"):
        reader.read(ref.model_copy(update={"host": "0000-other"}))
    with pytest.raises(SharedFrameError, match="no lmuav frame ring"):
        reader.read(ref.model_copy(update={"ring": "../etc/passwd"}))
    with FrameRing("t", 100, directory=tmp_path) as other:
        impostor = ref.model_copy(update={"ring": other.path.name})
        with pytest.raises(SharedFrameError, match="another ring"):
            reader.read(impostor)


def test_camera_frame_validation_of_shared_frames(tmp_path: Path) -> None:
    with FrameRing("t", 12, directory=tmp_path) as ring:
        ref = ring.put(bytes(12))
        with pytest.raises(ValueError, match="must be raw"):
            CameraFrame(vehicle="o", frame="f", t=0, encoding="jpeg", image=b"", shared=ref)
        with pytest.raises(ValueError, match="is not 3x2x3"):
            _frame(ref, 3, 2)
        frame = _frame(ref, 2, 2)
        assert CameraFrame.from_wire(frame.to_wire()).shared == ref


def test_stale_rings_of_dead_producers_are_removed(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    dead = tmp_path / f"{PREFIX}cam-{proc.stdout.strip()}-deadbeef"
    dead.write_bytes(b"x")
    with FrameRing("live", 10, directory=tmp_path) as ring:
        assert not dead.exists() and ring.path.exists()
        assert remove_stale_rings(tmp_path) == []


def test_video_source_decodes_into_the_ring(video_clip: Path) -> None:
    seen = []
    for item in OpenCvSource(str(video_clip), ring_slots=8):
        frame = item.frame
        assert frame is not None and frame.shared is not None and frame.image == b"" and frame.encoding == "bgr8"
        seen.append(int(decode_frame(frame).mean()))
    assert len(seen) == 5 and all(abs(m - 40 * i) < 4 for i, m in enumerate(seen))
    assert not (SHM_DIR / frame.shared.ring).exists()  # the source removed its ring at the end


_PUBLISHER = """
import sys, time
import numpy as np
from schemas import keys
from schemas.messages import CameraFrame
from services.runtime.bus import Bus
from services.runtime.frame_ring import FrameRing
bus = Bus()
assert bus.wait_for_subscribers(keys.frame("obs"), 10)
with FrameRing("obs-camera", 640 * 480 * 3, slots=3) as ring:
    for i in range(8):
        slot = ring.acquire(640 * 480 * 3)
        slot.array[:] = i  # a camera driver writing the frame in place
        ref = ring.commit(slot)
        bus.publish(keys.frame("obs"), CameraFrame(vehicle="obs", frame=f"f{i}", index=i, t=time.time(), encoding="bgr8",
                                                  width=640, height=480, image=b"", shared=ref))
        time.sleep(0.15)
    time.sleep(float(sys.argv[1]))
bus.close()
"""


def test_raw_frames_between_processes_in_place(router: str) -> None:
    got: list[tuple[int, int, bool]] = []
    late: list[str] = []
    done = threading.Event()

    def on_frame(_key: str, frame: CameraFrame) -> None:
        try:
            pixels = decode_frame(frame)
        except FrameImageError as exc:
            late.append(str(exc))
            return
        got.append((frame.index, int(pixels[::97, ::89].mean()), frame_is_current(frame)))
        if len(got) == 8:
            done.set()

    with Bus() as bus:
        bus.subscribe(keys.frame("obs"), on_frame, CameraFrame)
        proc = subprocess.Popen([sys.executable, "-c", _PUBLISHER, "1.0"], stderr=subprocess.PIPE, text=True)
        try:
            assert done.wait(30), (got, late, proc.stderr.read() if proc.poll() is not None else "")
        finally:
            proc.wait(20)
        assert proc.returncode == 0, proc.stderr.read()
        assert got == [(i, i, True) for i in range(8)] and not late
        assert bus.counters["received"] == 8


def test_a_reader_that_falls_behind_gets_a_clear_error(tmp_path: Path) -> None:
    with FrameRing("t", 300, slots=2, directory=tmp_path) as ring:
        frames = [_frame(ring.put(bytes([i]) * 300), 10, 10, f"f{i}") for i in range(3)]
        reader = RingReader(tmp_path)
        assert reader.read(frames[2].shared)[0] == 2
        with pytest.raises(SharedFrameError, match="fell behind"):
            reader.read(frames[0].shared)


def test_recorder_keeps_the_pixels_of_shared_frames(tmp_path: Path) -> None:
    from lmuav.mcaplog import iter_recorded
    from services.recorder.recorder import Recorder

    image = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(5, 4, 3)
    recorder = Recorder(tmp_path / "rec")
    with FrameRing("rec", image.nbytes, slots=2) as ring:
        kept = _frame(ring.put(image), 4, 5, "kept")
        recorder.offer(keys.frame("obs"), kept.to_wire(), 0)
        lost = _frame(ring.put(image), 4, 5, "lost")
        ring.put(image)
        ring.put(image)  # both slots reused: "lost" can no longer be read
        recorder.offer(keys.frame("obs"), lost.to_wire(), 0)
    recorder.close()
    (path,) = recorder.files
    ((key, _t, frame),) = list(iter_recorded(path))
    assert key == keys.frame("obs") and frame.frame == "kept" and frame.shared is None
    assert np.array_equal(decode_frame(frame), image)
    assert recorder.counters["shared_frames_lost"] == 1 and recorder.counters["recorded"] == 1
