"""Turn a CameraFrame's image bytes into a BGR array, and image files into CameraFrame payloads.

Every failure is a ``FrameImageError`` whose message says what is wrong with which frame, so a
caller can report ``status: error`` with that reason and go on with the next frame.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from schemas.messages import CameraFrame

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


def decode_bgr(data: bytes, encoding: str, name: str, width: int | None = None, height: int | None = None) -> np.ndarray:
    """Decode to an (H, W, 3) uint8 BGR array. Raw encodings need width and height."""
    if encoding in ("jpeg", "png"):
        check_complete(data, encoding, name)
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise FrameImageError(f"{name}: the {encoding.upper()} data cannot be decoded")
        return image
    channels = {"bgr8": 3, "rgb8": 3, "mono8": 1}.get(encoding)
    if channels is None:
        raise FrameImageError(f"{name}: unknown image encoding {encoding!r}")
    if not width or not height:
        raise FrameImageError(f"{name}: raw {encoding} frame without width and height")
    expected = width * height * channels
    if len(data) != expected:
        raise FrameImageError(f"{name}: raw {encoding} frame of {len(data)} bytes, expected {width}x{height}x{channels} = {expected}")
    pixels = np.frombuffer(data, np.uint8).reshape(height, width, channels)
    if encoding == "rgb8":
        return np.ascontiguousarray(pixels[:, :, ::-1])
    if encoding == "mono8":
        return cv2.cvtColor(pixels, cv2.COLOR_GRAY2BGR)
    return pixels


def decode_frame(frame: CameraFrame) -> np.ndarray:
    return decode_bgr(frame.image, frame.encoding, frame.frame, frame.width, frame.height)


def encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise FrameImageError("OpenCV could not encode the image as JPEG")
    return buf.tobytes()
