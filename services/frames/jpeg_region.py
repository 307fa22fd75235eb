"""A box of a JPEG decoded without the rest of the photo: libjpeg-turbo's partial decompression.

libjpeg-turbo 2.1 (Debian's) exposes row skipping and column cropping only in its libjpeg API, which
neither PyTurboJPEG nor OpenCV wraps, so ``jpeg_region.c`` (built by ``make`` into ``_jpeg_region.so``
beside this file, linked against Debian's libjpeg62-turbo) does it and ctypes calls it (the GIL is
released during the call). Against the lossless-crop transform this skips the entropy decoding of
every row below the box and the re-encoding of the cut: a 4000x3000 photo's ROI decodes in 15-25 ms
instead of 40-70. Without the library (not built) ``region`` is None and callers cut as before.
"""

from __future__ import annotations

import ctypes
import functools
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("lmuav.frames")

LIBRARY = Path(__file__).with_name("_jpeg_region.so")
_MESSAGE_SIZE = 200


class JpegRegionError(OSError):
    """libjpeg refused the data or the box (progressive, corrupt, outside the image)."""


@functools.cache
def _library() -> ctypes.CDLL | None:
    try:
        lib = ctypes.CDLL(str(LIBRARY))
    except OSError as exc:
        log.info("partial JPEG decoding unavailable (%s; `make` builds it): regions are cut losslessly instead", exc)
        return None
    u, ul = ctypes.c_uint, ctypes.c_ulong
    lib.lmuav_jpeg_region.argtypes = [ctypes.c_char_p, ul, ctypes.POINTER(u), ctypes.POINTER(u), u, u,
                                      ctypes.c_void_p, ul, ul, ctypes.c_char_p, ul]
    lib.lmuav_jpeg_region.restype = ctypes.c_int
    return lib


def available() -> bool:
    return _library() is not None


def region(data: bytes, x0: int, y0: int, x1: int, y1: int, mcu_w: int) -> np.ndarray | None:
    """BGR pixels of the box [x0, x1) x [y0, y1) (x0 a multiple of ``mcu_w``), or None without the library.

    The box's first and last columns are upsampled from the cut's chroma alone: callers keep one MCU of
    margin around what they need, as with the lossless cut. Raises JpegRegionError for data libjpeg refuses."""
    lib = _library()
    if lib is None:
        return None
    x_start, width = ctypes.c_uint(x0), ctypes.c_uint(x1 - x0)
    height = y1 - y0
    # libjpeg may widen the cut to whole iMCU columns on the right: room for one more MCU
    out = np.empty((height, x1 - x0 + mcu_w, 3), np.uint8)
    message = ctypes.create_string_buffer(_MESSAGE_SIZE)
    rc = lib.lmuav_jpeg_region(data, len(data), ctypes.byref(x_start), ctypes.byref(width), y0, height,
                               out.ctypes.data, out.strides[0], height, message, _MESSAGE_SIZE)
    if rc != 0:
        raise JpegRegionError(message.value.decode(errors="replace"))
    offset = x0 - x_start.value
    return out[:, offset:offset + (x1 - x0)]
