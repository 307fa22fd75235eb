"""Raw frames in POSIX shared memory, written in place by their producer and read in place.

zenoh-python hands a subscriber its payload only as a copy (``ZBytes.to_bytes()``; neither
``ZBytes`` nor ``ZShm`` exposes the buffer protocol), and one copy of a 36 MB raw frame costs
7-8 ms on this class of machine, two copies (publish into Zenoh's pool, receive out of it) about
15 ms plus page faults. A raw 4000x3000 frame therefore travels as a small ``CameraFrame`` whose
``shared`` field (``schemas.messages.SharedImage``) says where the pixels lie: a slot of a ring
file under /dev/shm that the producer maps read-write and every consumer on the same host maps
read-only. Zenoh carries the ~1 KB message, so a frame reaches another process in the time of a
small message, without a copy on either side when the producer writes its pixels straight into
the slot (``FrameRing.acquire``: e.g. ``cv2.VideoCapture.read(image=slot.array)``).

Each slot has a generation counter (a seqlock): odd while the producer writes, even once the
frame is committed. A reference names the generation it was committed under, so a consumer that
falls ``slots`` frames behind finds the slot reused and gets ``SharedFrameError`` instead of a
torn image (``RingReader.is_current`` checks again after processing). A consumer on another host
(other /dev/shm) gets ``SharedFrameError`` saying so; frames for other hosts go as JPEG or raw
bytes in the message itself.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import secrets
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.messages import SharedImage

SHM_DIR = Path("/dev/shm")
PREFIX = "lmuav-ring-"
_MAGIC = b"LMUR"
_VERSION = 1
_HEAD = struct.Struct("<4sI16sIQQ")
"""magic, version, token, slots, slot stride, data offset."""
_SLOT = struct.Struct("<QQ")
"""generation, length (bytes committed)."""
_SLOT_BASE = 64
_PAGE = 4096


class SharedFrameError(ValueError):
    """A shared frame that cannot be read here; the message says why."""


def host_id() -> str:
    """This boot of this machine: processes that share it share /dev/shm (unless a container splits it,
    which the ring's token catches)."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return f"host-{os.uname().nodename}"


def _round_up(n: int, to: int) -> int:
    return (n + to - 1) // to * to


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_rings(directory: Path = SHM_DIR) -> list[Path]:
    """Delete ring files whose producer is gone (a crashed producer cannot unlink its own)."""
    removed = []
    for path in directory.glob(f"{PREFIX}*"):
        try:
            pid = int(path.name.rsplit("-", 2)[-2])
        except (ValueError, IndexError):
            continue
        if not _pid_alive(pid):
            with contextlib.suppress(OSError):
                path.unlink()
                removed.append(path)
    return removed


@dataclass
class RingSlot:
    """A slot taken for writing: fill ``array`` (or its reshaped view), then ``FrameRing.commit``."""

    index: int
    array: np.ndarray
    """Writable uint8 view of the slot's bytes (exactly the requested length)."""
    generation: int


class FrameRing:
    """The producer's ring of ``slots`` slots of up to ``slot_bytes`` each, in one file under /dev/shm."""

    def __init__(self, label: str, slot_bytes: int, slots: int = 4, directory: Path = SHM_DIR) -> None:
        if slots < 2:
            raise ValueError("a frame ring needs at least 2 slots")
        if slot_bytes <= 0:
            raise ValueError("slot_bytes must be positive")
        safe = "".join(c if c.isalnum() else "_" for c in label)[:40] or "frames"
        remove_stale_rings(directory)
        self.token = secrets.token_bytes(16)
        self.path = directory / f"{PREFIX}{safe}-{os.getpid()}-{self.token.hex()[:8]}"
        self.slots = slots
        self.stride = _round_up(slot_bytes, _PAGE)
        self.data_offset = _round_up(_SLOT_BASE + slots * _SLOT.size, _PAGE)
        size = self.data_offset + slots * self.stride
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, size)
            self._map = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        except OSError:
            os.close(fd)
            self.path.unlink(missing_ok=True)
            raise
        os.close(fd)
        _HEAD.pack_into(self._map, 0, _MAGIC, _VERSION, self.token, slots, self.stride, self.data_offset)
        self._bytes = np.frombuffer(self._map, np.uint8)
        # touch every page now: a first write into fresh shared pages page-faults at ~1.5 GB/s
        self._bytes[self.data_offset:] = 0
        self._next = 0
        self._lock = threading.Lock()
        self._host = host_id()
        self.closed = False

    def _slot_header(self, index: int) -> tuple[int, int]:
        return _SLOT.unpack_from(self._map, _SLOT_BASE + index * _SLOT.size)

    def acquire(self, nbytes: int) -> RingSlot:
        """The next slot, marked as being written (readers of its previous frame now see it gone)."""
        if self.closed:
            raise SharedFrameError(f"{self.path.name}: the ring is closed")
        if not 0 < nbytes <= self.stride:
            raise ValueError(f"a frame of {nbytes} bytes does not fit the ring's {self.stride}-byte slots")
        with self._lock:
            index = self._next
            self._next = (index + 1) % self.slots
            generation, _ = self._slot_header(index)
            generation += 1 if generation % 2 == 0 else 2  # odd: being written
            _SLOT.pack_into(self._map, _SLOT_BASE + index * _SLOT.size, generation, 0)
        start = self.data_offset + index * self.stride
        return RingSlot(index, self._bytes[start:start + nbytes], generation)

    def commit(self, slot: RingSlot) -> SharedImage:
        """Publish the slot's contents: the reference to put in ``CameraFrame.shared``."""
        generation = slot.generation + 1
        _SLOT.pack_into(self._map, _SLOT_BASE + slot.index * _SLOT.size, generation, len(slot.array))
        return SharedImage(
            host=self._host,
            ring=self.path.name,
            token=self.token.hex(),
            slot=slot.index,
            offset=self.data_offset + slot.index * self.stride,
            length=len(slot.array),
            generation=generation,
        )

    def put(self, data: bytes | bytearray | memoryview | np.ndarray) -> SharedImage:
        """Copy ``data`` into the next slot and commit it (for producers whose pixels lie elsewhere)."""
        flat = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
        slot = self.acquire(len(flat))
        slot.array[:] = flat
        return self.commit(slot)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._bytes = np.zeros(0, np.uint8)
        with contextlib.suppress(BufferError):  # a view still exported here: the mapping goes with it
            self._map.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> FrameRing:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class RingReader:
    """Maps the rings that references name (read-only, kept open for the next frames)."""

    def __init__(self, directory: Path = SHM_DIR, keep: int = 8) -> None:
        self.directory = directory
        self.keep = keep
        self._maps: OrderedDict[str, tuple[mmap.mmap, np.ndarray]] = OrderedDict()
        self._lock = threading.Lock()
        self._host = host_id()

    def _ring(self, ref: SharedImage) -> np.ndarray:
        if ref.host != self._host:
            raise SharedFrameError(
                f"the frame lies in the shared memory of another host ({ref.host[:8]}); "
                "frames for other hosts must be sent as JPEG or raw bytes"
            )
        name = ref.ring
        if "/" in name or not name.startswith(PREFIX):
            raise SharedFrameError(f"{name!r} is no lmuav frame ring")
        with self._lock:
            entry = self._maps.get(name)
            if entry is not None:
                self._maps.move_to_end(name)
                return entry[1]
            path = self.directory / name
            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:
                raise SharedFrameError(f"frame ring {name} is gone (its producer stopped) or not on this host") from None
            try:
                size = os.fstat(fd).st_size
                if size < _HEAD.size:
                    raise SharedFrameError(f"frame ring {name} is {size} bytes, too short for its header")
                mm = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ)
            finally:
                os.close(fd)
            magic, version, token, _slots, _stride, _offset = _HEAD.unpack_from(mm, 0)
            if magic != _MAGIC or version != _VERSION:
                mm.close()
                raise SharedFrameError(f"frame ring {name} has no valid header")
            if token.hex() != ref.token:
                mm.close()
                raise SharedFrameError(f"frame ring {name} is another ring of that name (another container?)")
            array = np.frombuffer(mm, np.uint8)
            self._maps[name] = (mm, array)
            while len(self._maps) > self.keep:
                self._maps.popitem(last=False)  # dropped mappings close when their last view goes
            return array

    def _generation(self, ring: np.ndarray, slot: int) -> int:
        return int(ring[_SLOT_BASE + slot * _SLOT.size:_SLOT_BASE + slot * _SLOT.size + 8].view("<u8")[0])

    def read(self, ref: SharedImage) -> np.ndarray:
        """The frame's bytes as a read-only uint8 array, no copy. Check ``is_current`` after using it."""
        ring = self._ring(ref)
        if ref.slot < 0 or ref.offset < 0 or ref.offset + ref.length > len(ring):
            raise SharedFrameError(f"reference to slot {ref.slot} runs past frame ring {ref.ring}")
        if self._generation(ring, ref.slot) != ref.generation:
            raise SharedFrameError(f"slot {ref.slot} of {ref.ring} was reused before this frame was read (the reader fell behind)")
        return ring[ref.offset:ref.offset + ref.length]

    def is_current(self, ref: SharedImage) -> bool:
        """False once the producer has begun to reuse the frame's slot (what was read may be torn)."""
        try:
            ring = self._ring(ref)
        except SharedFrameError:
            return False
        return self._generation(ring, ref.slot) == ref.generation


_READER: RingReader | None = None
_READER_LOCK = threading.Lock()


def shared_reader() -> RingReader:
    """The process's reader (one set of mappings for every consumer in it)."""
    global _READER
    with _READER_LOCK:
        if _READER is None:
            _READER = RingReader()
        return _READER
