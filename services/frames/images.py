"""Turn a CameraFrame's image bytes into a BGR array, and image files into CameraFrame payloads.

Every failure is a ``FrameImageError`` whose message says what is wrong with which frame, so a
caller can report ``status: error`` with that reason and go on with the next frame.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from schemas.messages import RAW_CHANNELS, CameraFrame
from services.runtime.frame_ring import SharedFrameError, shared_reader

ENCODING_OF_SUFFIX = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}
_JPEG_EOI = b"\xff\xd9"
_PNG_IEND = b"IEND\xaeB`\x82"


class FrameImageError(ValueError):
    """An image that cannot be read; the message names the frame and the problem."""


def encoding_for_path(path: Path) -> str:
    encoding = ENCODING_OF_SUFFIX.get(path.suffix.lower())
    if encoding is None:
        raise FrameImageError(f"{path}: unsupported image type {path.suffix!r} (JPEG or PNG expected)")
    return encoding


def read_image_bytes(path: Path) -> tuple[bytes, str]:
    """The file's bytes and CameraFrame encoding; a missing or empty file is a FrameImageError."""
    encoding = encoding_for_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameImageError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if not data:
        raise FrameImageError(f"{path}: empty file")
    return data, encoding


def check_complete(data: bytes, encoding: str, name: str) -> None:
    """Reject truncated JPEG/PNG files, which OpenCV would otherwise decode with a grey or black tail."""
    if encoding == "jpeg":
        if not data.startswith(b"\xff\xd8"):
            raise FrameImageError(f"{name}: not a JPEG file (no start-of-image marker)")
        if _JPEG_EOI not in data[-64:]:
            raise FrameImageError(f"{name}: truncated JPEG (no end-of-image marker)")
    elif encoding == "png":
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise FrameImageError(f"{name}: not a PNG file (bad signature)")
        if _PNG_IEND not in data[-32:]:
            raise FrameImageError(f"{name}: truncated PNG (no IEND chunk)")


def decode_bgr(data: bytes | np.ndarray, encoding: str, name: str, width: int | None = None, height: int | None = None) -> np.ndarray:
    """Decode to an (H, W, 3) uint8 BGR array. Raw encodings need width and height."""
    if encoding in ("jpeg", "png"):
        check_complete(data, encoding, name)
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise FrameImageError(f"{name}: the {encoding.upper()} data cannot be decoded")
        return image
    pixels = _raw_array(data, encoding, name, width, height)
    if encoding == "rgb8":
        return np.ascontiguousarray(pixels[:, :, ::-1])
    if encoding == "mono8":
        return cv2.cvtColor(pixels, cv2.COLOR_GRAY2BGR)
    return pixels


def _raw_array(data: bytes | np.ndarray, encoding: str, name: str, width: int | None, height: int | None) -> np.ndarray:
    channels = RAW_CHANNELS.get(encoding)
    if channels is None:
        raise FrameImageError(f"{name}: unknown image encoding {encoding!r}")
    if not width or not height:
        raise FrameImageError(f"{name}: raw {encoding} frame without width and height")
    expected = width * height * channels
    if len(data) != expected:
        raise FrameImageError(f"{name}: raw {encoding} frame of {len(data)} bytes, expected {width}x{height}x{channels} = {expected}")
    return np.frombuffer(data, np.uint8).reshape(height, width, channels)


def _frame_data(frame: CameraFrame) -> bytes | np.ndarray:
    if frame.shared is None:
        return frame.image
    try:
        return shared_reader().read(frame.shared)
    except SharedFrameError as exc:
        raise FrameImageError(f"{frame.frame}: {exc}") from exc


def decode_frame(frame: CameraFrame) -> np.ndarray:
    """The frame's BGR pixels; a bgr8 frame in shared memory is a read-only view of it, no copy
    (check ``frame_is_current`` after using it)."""
    return decode_bgr(_frame_data(frame), frame.encoding, frame.frame, frame.width, frame.height)


def raw_pixels(frame: CameraFrame) -> np.ndarray:
    """A raw frame's (H, W, C) pixels in its own channel order, without a copy (shared memory too)."""
    return _raw_array(_frame_data(frame), frame.encoding, frame.frame, frame.width, frame.height)


def frame_is_current(frame: CameraFrame) -> bool:
    """False when a shared-memory frame's slot was reused while it was being read (it may be torn)."""
    return frame.shared is None or shared_reader().is_current(frame.shared)


def encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise FrameImageError("OpenCV could not encode the image as JPEG")
    return buf.tobytes()
