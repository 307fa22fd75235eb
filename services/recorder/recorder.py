"""Write bus traffic to rotating MCAP files from a background thread.

The Zenoh callback only enqueues ``(key, payload, times)``; one writer thread decodes, validates
and writes (a raw frame in shared memory is copied out on receipt and queued as the message it was
already parsed into, not encoded and parsed again), so a slow disk or a 36 MB frame never stalls the session. The writer closes its
chunk and fsyncs every ``flush_s`` seconds (default 0.5), so ``kill -9`` loses at most the last
``flush_s`` seconds plus the backlog; a file past ``max_bytes`` is finished and a new one begun.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import zenoh

from lmuav.mcaplog import McapLogWriter
from schemas.base import Message, WireError
from schemas.keys import message_for_key
from schemas.messages import CameraFrame
from services.runtime.bus import parse_key_expr
from services.runtime.frame_ring import SharedFrameError, shared_reader

log = logging.getLogger("lmuav.recorder")

_STOP = object()
_SMALL = 64 * 1024
"""A CameraFrame envelope this short carries no pixels: maybe a reference to shared memory."""


class Recorder:
    def __init__(
        self,
        out_dir: str | Path,
        prefix: str = "lmuav",
        max_bytes: int = 1 << 30,
        flush_s: float = 0.5,
        chunk_size: int = 1 << 20,
        max_backlog_bytes: int = 1 << 30,
        exclude: Iterable[str] = (),
    ) -> None:
        self.out_dir = Path(out_dir)
        self.prefix, self.max_bytes, self.flush_s, self.chunk_size = prefix, max_bytes, flush_s, chunk_size
        self.max_backlog_bytes = max_backlog_bytes
        self.exclude = [parse_key_expr(e, "--exclude") for e in exclude]
        self.counters: Counter[str] = Counter()
        self.files: list[Path] = []
        self._queue: queue.Queue[object] = queue.Queue()
        self._backlog = 0
        self._lock = threading.Lock()
        self._logged: set[tuple[str, str]] = set()
        self._writer: McapLogWriter | None = None
        self._deadline = float("inf")
        self._stop_taken = False
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def offer(self, key: str, payload: bytes, publish_ns: int) -> None:
        """Queue one sample (called on Zenoh's thread; never blocks)."""
        if self.exclude and any(e.intersects(zenoh.KeyExpr(key)) for e in self.exclude):
            return
        item: bytes | CameraFrame | None = payload
        if len(payload) < _SMALL and message_for_key(key) is CameraFrame:
            item = self._with_shared_pixels(key, payload)
            if item is None:
                return
        size = len(item.image) if isinstance(item, CameraFrame) else len(item)
        with self._lock:
            if self._backlog + size > self.max_backlog_bytes:
                self.counters["dropped_backlog"] += 1
                return
            self._backlog += size
        self._queue.put((key, item, size, time.time_ns(), publish_ns))

    def _with_shared_pixels(self, key: str, payload: bytes) -> bytes | CameraFrame | None:
        """A raw frame in shared memory is recorded with its pixels, read now, before its producer
        reuses the slot (the queue may be seconds long): the frame with them inlined, the payload
        unchanged when it refers to no shared memory, None when the pixels are gone already."""
        try:
            frame = CameraFrame.from_wire(payload)
        except (WireError, ValueError):
            return payload  # _write counts and reports it
        if frame.shared is None:
            return payload
        try:
            pixels = shared_reader().read(frame.shared).tobytes()
        except SharedFrameError as exc:
            with self._lock:
                self._skip("shared_frames_lost", key, str(exc))
            return None
        if not shared_reader().is_current(frame.shared):
            with self._lock:
                self._skip("shared_frames_lost", key, "its shared-memory slot was reused while it was copied")
            return None
        return frame.model_copy(update={"image": pixels, "shared": None})

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {**self.counters, "backlog_bytes": self._backlog}

    def _skip(self, what: str, key: str, reason: str) -> None:
        self.counters[what] += 1
        if (key, reason) not in self._logged:
            self._logged.add((key, reason))
            log.warning("not recording a message on %s: %s", key, reason)

    def _new_file(self) -> McapLogWriter:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        path = self.out_dir / f"{self.prefix}-{stamp}-{len(self.files):03d}.mcap"
        writer = McapLogWriter(path, chunk_size=self.chunk_size)
        self.files.append(path)
        self.counters["files"] += 1
        log.info("recording to %s", path)
        return writer

    def _write(self, key: str, payload: bytes | Message, log_ns: int, publish_ns: int) -> None:
        mtype = message_for_key(key)
        if mtype is None:
            self._skip("unknown_key", key, "no schema is known for this key")
            return
        if isinstance(payload, Message):
            message = payload
        else:
            try:
                message = mtype.from_wire(payload)
            except (WireError, ValueError) as exc:
                self._skip("rejected", key, str(exc).splitlines()[0])
                return
        if self._writer is None:
            self._writer = self._new_file()
        self._writer.write(key, message, log_ns, publish_ns or log_ns)
        self.counters["recorded"] += 1

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_s
        while True:
            timeout = max(0.0, min(next_flush, self._deadline) - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                self._stop_taken = True
                break
            if time.monotonic() >= self._deadline:
                if item is not None:
                    self.counters["dropped_at_stop"] += 1
                break
            if item is not None:
                key, payload, size, log_ns, publish_ns = item  # type: ignore[misc]
                with self._lock:
                    self._backlog -= size
                try:
                    self._write(key, payload, log_ns, publish_ns)
                except OSError as exc:
                    self._skip("write_errors", key, f"cannot write: {exc}")
            if time.monotonic() >= next_flush:
                next_flush = time.monotonic() + self.flush_s
                self._flush_and_rotate()
        self._finish()

    def _flush_and_rotate(self) -> None:
        writer = self._writer
        if writer is None or writer.unflushed == 0:
            return
        writer.flush()
        if writer.size >= self.max_bytes:
            writer.close()
            self._writer = None  # the next message opens the next file

    def _finish(self) -> None:
        left = self._queue.qsize() - (0 if self._stop_taken else 1)
        if left:
            self.counters["dropped_at_stop"] += left
            log.warning("stopped with %d messages still queued; they are not recorded", left)
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def close(self, timeout_s: float = 1.0) -> None:
        """Write what is queued (for at most ``timeout_s``), then finish the file."""
        self._deadline = time.monotonic() + timeout_s
        self._queue.put(_STOP)
        self._thread.join(timeout_s + 0.5)
