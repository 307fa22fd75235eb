"""Turn a CameraFrame's image bytes into a BGR array, and image files into CameraFrame payloads.

Every failure is a ``FrameImageError`` whose message says what is wrong with which frame, so a
caller can report ``status: error`` with that reason and go on with the next frame.
"""

from __future__ import annotations

import functools
import logging
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from schemas.messages import RAW_CHANNELS, CameraFrame
from services.frames import jpeg_region
from services.runtime.frame_ring import SharedFrameError, shared_reader

ENCODING_OF_SUFFIX = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}
_JPEG_EOI = b"\xff\xd9"
_PNG_IEND = b"IEND\xaeB`\x82"

log = logging.getLogger("lmuav.frames")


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


@functools.cache
def _turbojpeg() -> Any:
    """libjpeg-turbo's TurboJPEG API (Debian libturbojpeg0), or None: then regions come from full decodes."""
    try:
        from turbojpeg import TurboJPEG

        return TurboJPEG()
    except (ImportError, OSError, RuntimeError) as exc:
        log.info("TurboJPEG unavailable (%s): JPEG regions are cut from full decodes", str(exc).splitlines()[0])
        return None


def image_size(frame: CameraFrame) -> tuple[int, int] | None:
    """(width, height) without decoding the pixels where the format allows (JPEG header; raw), else None.
    A truncated or unreadable JPEG is a FrameImageError."""
    if frame.encoding in RAW_CHANNELS:
        return (frame.width, frame.height) if frame.width and frame.height else None
    tj = _turbojpeg() if frame.encoding == "jpeg" else None
    if tj is None:
        return None
    check_complete(frame.image, "jpeg", frame.frame)
    try:
        width, height, _sub, _cs = tj.decode_header(frame.image)
    except OSError as exc:
        raise FrameImageError(f"{frame.frame}: the JPEG data cannot be decoded ({str(exc).splitlines()[0]})") from exc
    if width <= 0 or height <= 0:
        raise FrameImageError(f"{frame.frame}: the JPEG data cannot be decoded (its header gives a {width}x{height} image)")
    return int(width), int(height)


def jpeg_ycc420_planes(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The Y, Cb and Cr planes of a 4:2:0 JPEG as stored (Y full size, Cb and Cr half size each way, full-range
    JFIF YCbCr), decoded once with no colour conversion or chroma upsampling; None for any other JPEG, data
    libjpeg-turbo refuses or warns about (truncated), or without TurboJPEG (then decode the image as usual)."""
    tj = _turbojpeg()
    if tj is None:
        return None
    try:
        width, height, subsample, _cs = tj.decode_header(data)
        if subsample != 2 or width < 2 or height < 2:  # TJSAMP_420
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # libjpeg-turbo's warnings (a truncated file) refuse the data too
            y, cb, cr = tj.decode_to_yuv_planes(data)
    except (OSError, UserWarning):
        return None
    if y.shape != (height, width) or cb.shape != (-(-height // 2), -(-width // 2)) or cr.shape != cb.shape:
        return None
    return y, cb, cr


class Region(NamedTuple):
    pixels: np.ndarray
    """BGR, covering the asked box."""
    x0: int
    y0: int
    """Image coordinates of ``pixels[0, 0]``."""
    whole: bool
    """The whole image was decoded (``pixels`` is all of it)."""


def decode_region(frame: CameraFrame, box: tuple[int, int, int, int]) -> Region:
    """BGR pixels covering ``box`` (x0, y0, x1, y1, exclusive, inside the image).

    A JPEG is decoded only in the MCUs around the box plus one MCU of margin, so the box's pixels
    equal a full decode's (the margin keeps chroma upsampling at the cut's edge out of the box): by
    libjpeg-turbo's partial decompression (``jpeg_region``: entropy decoding down to the box's last
    row, inverse DCT and colour conversion only of the box) or, without it or for a progressive
    file, its lossless cut (entropy decoding of the whole file, then of the cut again). Other
    encodings, or a JPEG both refuse, are decoded whole and sliced.
    """
    tj = _turbojpeg() if frame.encoding == "jpeg" else None
    if tj is not None:
        check_complete(frame.image, "jpeg", frame.frame)
        try:
            from turbojpeg import tjMCUHeight, tjMCUWidth

            width, height, subsample, _cs = tj.decode_header(frame.image)
            known = 0 <= subsample < len(tjMCUWidth)
            mcu_w, mcu_h = (tjMCUWidth[subsample], tjMCUHeight[subsample]) if known else (16, 16)
            x0 = max(0, (box[0] // mcu_w - 1) * mcu_w)
            y0 = max(0, (box[1] // mcu_h - 1) * mcu_h)
            x1 = min(width, (-(-box[2] // mcu_w) + 1) * mcu_w)
            y1 = min(height, (-(-box[3] // mcu_h) + 1) * mcu_h)
            try:
                region = jpeg_region.region(frame.image, x0, y0, x1, y1, mcu_w) if (x1 - x0) * (y1 - y0) < width * height else None
            except jpeg_region.JpegRegionError:
                region = None  # e.g. a progressive file: the lossless cut below takes those
            if region is None and (x1 - x0) * (y1 - y0) < 0.4 * width * height:
                # a cut of most of the frame costs more than decoding it whole; crop_multiple, not crop: crop
                # clips the cut to whole MCUs, which drops the image's partial last MCU row or column (3000 =
                # 187.5 MCUs of 16), and every box touching that edge was then decoded whole
                region = tj.decode(tj.crop_multiple(frame.image, [(x0, y0, x1 - x0, y1 - y0)])[0])
        except OSError:
            region = None  # e.g. an arithmetic-coded file: decode it whole below
        if region is not None and region.shape[:2] == (y1 - y0, x1 - x0):
            return Region(region, x0, y0, False)
    return Region(decode_frame(frame), 0, 0, True)


def frame_is_current(frame: CameraFrame) -> bool:
    """False when a shared-memory frame's slot was reused while it was being read (it may be torn)."""
    return frame.shared is None or shared_reader().is_current(frame.shared)


def encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise FrameImageError("OpenCV could not encode the image as JPEG")
    return buf.tobytes()
