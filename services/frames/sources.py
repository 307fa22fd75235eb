"""Frame sources: everything that yields the observer's photos as CameraFrame messages with pose.

- ``DatasetFrameSource``: an lmuav-flight dataset folder (shared/spec/dataset.md); its telemetry
  can be replayed too.
- ``DjiFolderSource``: a folder of DJI JPEGs, pose from their EXIF/XMP (services.frames.dji).
- ``OpenCvSource``: a live camera (device index) or a video file through OpenCV, with a fixed
  pose and camera model from the user (a camera on a tripod or a test rig), JPEG-encoded, or
  raw in a shared-memory ring (``ring_slots``) for consumers on the same host: OpenCV decodes
  each frame straight into a ring slot, and nothing is encoded or copied.

A source never raises for one bad frame: it yields a ``FrameItem`` whose ``error`` says what is
wrong (unreadable or truncated image, missing metadata, a pose with NaN) and goes on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lmuav.datasets import DatasetError, iter_jsonl_lenient, read_json
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.dataset import FlightManifest, FrameRecord, TelemetryRecord
from schemas.messages import CameraFrame
from services.frames.dji import (
    DjiMetadataError,
    GeoidModel,
    intrinsics_from_exif,
    photo_time,
    pose_of,
    read_dji_photo,
)
from services.frames.images import FrameImageError, check_complete, encode_jpeg, read_image_bytes
from services.runtime.frame_ring import FrameRing


@dataclass
class FrameItem:
    """One frame of a source: the message, or the reason there is none for this name."""

    name: str
    t: float | None
    frame: CameraFrame | None = None
    error: str | None = None


class DatasetFrameSource:
    def __init__(self, root: str | Path, observer: str = "observer-1", pose_sigma_m: float = 0.05, attitude_sigma_deg: float = 1.0) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: not a dataset folder")
        self.manifest = read_json(self.root / "dataset.json", FlightManifest)
        self.observer = observer
        self.pose_sigma_m, self.attitude_sigma_deg = pose_sigma_m, attitude_sigma_deg

    def telemetry(self) -> Iterator[tuple[int, TelemetryRecord | None, str | None]]:
        path = self.root / "telemetry.jsonl"
        if not path.exists():
            return
        for lineno, record, error, _raw in iter_jsonl_lenient(path, TelemetryRecord):
            yield lineno, record, error

    def __iter__(self) -> Iterator[FrameItem]:
        for index, (_, rec, error, raw) in enumerate(iter_jsonl_lenient(self.root / "frames.jsonl", FrameRecord)):
            if rec is None:
                name = str(raw.get("frame")) if raw and "frame" in raw else f"frames.jsonl line {index + 1}"
                t = raw.get("t") if raw and isinstance(raw.get("t"), (int, float)) else None
                yield FrameItem(name, t, error=error)
                continue
            try:
                data, encoding = read_image_bytes(self.root / rec.frame)
                check_complete(data, encoding, rec.frame)
            except FrameImageError as exc:
                yield FrameItem(rec.frame, rec.t, error=str(exc))
                continue
            frame = CameraFrame(
                vehicle=self.observer,
                frame=rec.frame,
                index=index,
                t=rec.t,
                pose=rec.camera,
                camera=self.manifest.camera,
                encoding=encoding,  # type: ignore[arg-type]
                image=data,
                pose_sigma_m=self.pose_sigma_m,
                attitude_sigma_deg=self.attitude_sigma_deg,
            )
            yield FrameItem(rec.frame, rec.t, frame)


class DjiFolderSource:
    def __init__(
        self,
        folder: str | Path,
        observer: str = "observer-1",
        camera: CameraIntrinsics | None = None,
        geoid_undulation_m: float | None = None,
        utc_offset_h: float = 0.0,
    ) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DatasetError(f"{self.folder}: not a folder")
        self.observer, self.camera, self.utc_offset_h = observer, camera, utc_offset_h
        self.geoid = GeoidModel.choose(geoid_undulation_m)

    def __iter__(self) -> Iterator[FrameItem]:
        photos = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
        for index, path in enumerate(photos):
            try:
                photo = read_dji_photo(path)
                pose = pose_of(photo, self.geoid)
                camera = self.camera or intrinsics_from_exif(photo)
                data, _ = read_image_bytes(path)
                check_complete(data, "jpeg", path.name)
            except (DjiMetadataError, FrameImageError, ValueError) as exc:
                yield FrameItem(path.name, None, error=str(exc))
                continue
            t = photo_time(photo, self.utc_offset_h)
            if t is None:
                yield FrameItem(path.name, None, error=f"{path}: no DateTimeOriginal in EXIF")
                continue
            frame = CameraFrame(
                vehicle=self.observer, frame=path.name, index=index, t=t, pose=pose, camera=camera, encoding="jpeg", image=data
            )
            yield FrameItem(path.name, t, frame)


class OpenCvSource:
    """A camera device (int) or a video file (path) read with cv2.VideoCapture."""

    def __init__(
        self,
        source: int | str,
        camera: CameraIntrinsics | None = None,
        pose: CameraPose | None = None,
        observer: str = "observer-1",
        jpeg_quality: int = 92,
        max_frames: int | None = None,
        ring_slots: int = 0,
    ) -> None:
        self.source, self.camera, self.pose, self.observer = source, camera, pose, observer
        self.jpeg_quality, self.max_frames, self.ring_slots = jpeg_quality, max_frames, ring_slots

    def __iter__(self) -> Iterator[FrameItem]:
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            raise DatasetError(f"{self.source}: OpenCV cannot open this camera or video")
        is_file = isinstance(self.source, str)
        fps = cap.get(cv2.CAP_PROP_FPS) if is_file else 0.0
        start = time.time()
        index = 0
        ring: FrameRing | None = None
        ring_shape: tuple[int, ...] = ()
        try:
            while self.max_frames is None or index < self.max_frames:
                if ring is not None:
                    slot = ring.acquire(math.prod(ring_shape))
                    ok, image = cap.read(slot.array.reshape(ring_shape))
                else:
                    slot, (ok, image) = None, cap.read()
                if not ok or image is None:
                    break
                name = f"{Path(str(self.source)).name}#{index:06d}" if is_file else f"camera{self.source}#{index:06d}"
                t = start + index / fps if is_file and fps > 0 and math.isfinite(fps) else time.time()
                height, width = image.shape[:2]
                camera = self.camera
                if camera is not None and (camera.width, camera.height) != (width, height):
                    yield FrameItem(name, t, error=f"{name}: frame is {width}x{height}, the camera model {camera.width}x{camera.height}")
                    index += 1
                    continue
                if self.ring_slots:
                    if ring is None:
                        ring, ring_shape = FrameRing(f"{self.observer}-camera", image.nbytes, max(2, self.ring_slots)), image.shape
                    if image.shape != ring_shape:
                        yield FrameItem(name, t, error=f"{name}: frame is {width}x{height}, the stream began with {ring_shape[1]}x{ring_shape[0]}")
                        index += 1
                        continue
                    if slot is None:
                        slot = ring.acquire(image.nbytes)
                    if not np.shares_memory(image, slot.array):  # OpenCV chose its own buffer: one copy into the ring
                        slot.array[:] = image.reshape(-1)
                    frame = CameraFrame(
                        vehicle=self.observer, frame=name, index=index, t=t, pose=self.pose, camera=camera,
                        encoding="bgr8", image=b"", width=width, height=height, shared=ring.commit(slot),
                    )
                else:
                    frame = CameraFrame(
                        vehicle=self.observer, frame=name, index=index, t=t, pose=self.pose, camera=camera,
                        encoding="jpeg", image=encode_jpeg(image, self.jpeg_quality), width=width, height=height,
                    )
                yield FrameItem(name, t, frame)
                index += 1
        finally:
            cap.release()
            if ring is not None:
                ring.close()
