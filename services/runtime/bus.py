"""Open a Zenoh session from a config file and publish/subscribe typed messages.

The one-machine default is loopback only: every service is a Zenoh *client* of one router
(``lmuav bus router``, started by ``lmuav up``) listening on tcp/127.0.0.1:7447, with
multicast scouting off. A message that fails validation on receive is counted, logged once
per key and reason, and dropped; the callback never raises into Zenoh.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from lmuav.errors import UserError
from schemas.base import Message, WireError
from schemas.keys import message_for_key
from services.runtime.net import endpoint_problem

log = logging.getLogger("lmuav.bus")

M = TypeVar("M", bound=Message)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
ENV_ROUTER = "LMUAV_ROUTER"
"""Overrides the router endpoint (tests run each on its own port)."""
ENV_SHM_MB = "LMUAV_SHM_MB"
"""Size of this process's Zenoh shared-memory pool in MB (default 256); 0 sends every payload by copy."""
SHM_THRESHOLD = 64 * 1024
"""Payloads at least this large (frames, ROI crops) go out through shared memory."""


class BusConfigError(UserError):
    pass


class BusClosedError(RuntimeError):
    """A publish after close() began."""


def router_endpoint() -> str:
    return os.environ.get(ENV_ROUTER, DEFAULT_ROUTER)


def client_config(endpoint: str | None = None) -> dict[str, Any]:
    endpoint = endpoint or router_endpoint()
    problem = endpoint_problem(endpoint)
    if problem:
        raise BusConfigError(f"{problem} (from {ENV_ROUTER})" if endpoint == os.environ.get(ENV_ROUTER) else problem)
    return {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }


def router_config(endpoint: str | None = None) -> dict[str, Any]:
    endpoint = endpoint or router_endpoint()
    problem = endpoint_problem(endpoint)
    if problem:
        raise BusConfigError(problem)
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
    }


def load_config(path: str | Path | None, endpoint: str | None = None) -> zenoh.Config:
    """A zenoh.Config from a JSON5 file in deploy/, or the loopback client default."""
    if path is None:
        return zenoh.Config.from_json5(json.dumps(client_config(endpoint)))
    path = Path(path)
    if not path.is_file():
        raise BusConfigError(f"{path}: Zenoh config file not found" + (" (a directory)" if path.is_dir() else ""))
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises ZError with the parser's words
        raise BusConfigError(f"{path}: not a valid Zenoh config: {zenoh_config_problem(exc)}") from exc


def parse_key_expr(text: str, what: str) -> zenoh.KeyExpr:
    """A Zenoh key expression from user input; an invalid one is a UserError naming ``what`` gave it."""
    try:
        return zenoh.KeyExpr(text)
    except zenoh.ZError as exc:
        raise UserError(f"{what} {text!r} is not a valid Zenoh key expression ({zenoh_reason(exc)})") from exc


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source location it ends with."""
    return " ".join(re.sub(r"\s+at /\S+\.rs:\d+\.?\s*$", "", str(exc).strip()).split())


def zenoh_config_problem(exc: BaseException) -> str:
    """Zenoh's config error as one line: where (line, column) and what, without its Rust source location
    or the JSON5 parser's multi-line excerpt."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?\s*$", "", str(exc).strip())  # not zenoh_reason: keep the lines
    serde = re.search(r'msg: "(.*)", location: Some\(Location \{ line: (\d+), column: (\d+) \}\)', text)
    if serde:
        return f"line {serde[2]}, column {serde[3]}: {serde[1]}"
    pest = re.search(r"-->\s*(\d+):(\d+)", text)
    what = re.search(r"^\s*=\s*(.+)$", text, re.MULTILINE)
    if pest and what:
        return f"line {pest[1]}, column {pest[2]}: {what[1]}"
    return " ".join(text.split())


def _shm_pool_bytes(requested_mb: float, first: int) -> int:
    """The pool size: as asked, but at most half of what /dev/shm has free (containers often give
    it 64 MB; touching a segment past that kills the process with SIGBUS)."""
    pool = int(requested_mb * 1e6)
    try:
        st = os.statvfs("/dev/shm")
        pool = min(pool, st.f_bavail * st.f_frsize // 2)
    except OSError:
        pass
    if pool < 2 * first:
        raise MemoryError(f"/dev/shm leaves room for a pool of {pool} bytes, too small for {first}-byte payloads")
    return pool


_malloc_tuned = False


def keep_large_allocations() -> None:
    """Let glibc reuse freed heap memory for frame-sized buffers instead of fresh mmap pages.

    glibc serves every allocation above its mmap threshold (at most 32 MB) with new pages, so
    each copy of a 36 MB raw frame page-faults ~9000 times; raising the threshold made that copy
    about 3x faster here (docs/benchmarks.md). Freed memory goes back to the OS past 512 MB.
    """
    global _malloc_tuned
    if _malloc_tuned:
        return
    _malloc_tuned = True
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: nothing to tune
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 256 << 20)
    libc.mallopt(m_trim_threshold, 512 << 20)


class Bus:
    """One Zenoh session with typed publishers and validating subscribers."""

    def __init__(self, config: zenoh.Config | dict[str, Any] | None = None, name: str = "lmuav") -> None:
        if config is None:
            config = load_config(None)
        elif isinstance(config, dict):
            config = zenoh.Config.from_json5(json.dumps(config))
        keep_large_allocations()
        self.name = name
        self.counters: Counter[str] = Counter()
        self._logged: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self._subscribers: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._closing = threading.Event()
        """Set first thing in close(): callbacks still in flight then neither run handlers nor publish
        (a handler that logs would publish a LogLine while its subscriber is being undeclared)."""
        self._shm: Any = None
        self._shm_mb = float(os.environ.get(ENV_SHM_MB, "256"))
        try:
            self.session = zenoh.open(config)
        except Exception as exc:
            reason = re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", " ".join(str(exc).split())).strip()
            hint = ""
            if "Unable to connect" in reason:
                hint = f"; is a router running there? (`lmuav up` starts one; {ENV_ROUTER} or --config choose it)"
            raise BusConfigError(f"cannot open the Zenoh session: {reason}{hint}") from exc

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def _publisher(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            # Zenoh's default drops a sample when the send queue stays full for a millisecond: on a loaded host a
            # replay lost a fifth of a telemetry burst, and frames went missing. Blocking loses nothing; the consumers
            # that must keep up with a camera drop the oldest frames themselves, and count them.
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = pub
        return pub

    def wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        """True once some subscriber anywhere on the bus matches ``key`` (False after the timeout)."""
        pub = self._publisher(key)
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return True

    def publish(self, key: str, message: Message, *, count: bool = True) -> None:
        """Send one message; ``count=False`` leaves it out of ``counters['published']`` (heartbeats)."""
        if self._closing.is_set():
            raise BusClosedError(f"the bus is closing; {key} not sent")
        pub = self._publisher(key)
        parts = message.wire_parts()
        if len(parts) == 2 and len(parts[1]) >= SHM_THRESHOLD:
            # One large blob (a frame): header as the attachment, the blob alone as the payload,
            # so the subscriber uses the received bytes as the field without slicing a copy.
            blob = self._shm_payload(parts[1:], len(parts[1]))
            pub.put(blob if blob is not None else parts[1], attachment=parts[0])
        else:
            size = sum(len(p) for p in parts)
            payload = self._shm_payload(parts, size) if size >= SHM_THRESHOLD else None
            pub.put(payload if payload is not None else b"".join(parts))
        if count:
            self.count("published")

    def _shm_payload(self, parts: list[bytes], size: int) -> Any:
        """The envelope written into a shared-memory buffer, or None (SHM off, pool full or absent).

        Zenoh hands a SHM buffer to subscribers on this host by reference (through the router too)
        and copies it only onto links to other hosts.
        """
        if self._shm_mb <= 0:
            return None
        try:
            if self._shm is None:
                self._shm = zenoh.shm.ShmProvider.default_backend(_shm_pool_bytes(self._shm_mb, size))
            buf = self._shm.alloc(size, zenoh.shm.GarbageCollect(zenoh.shm.Defragment()))
        except Exception as exc:  # no SHM on this host, or every buffer still held by readers
            if self._shm is None:
                self._shm_mb = 0  # no pool: stop trying
            self.count("shm_fallback")
            with self._lock:
                first = ("shm", type(exc).__name__) not in self._logged
                self._logged.add(("shm", type(exc).__name__))
            if first:
                log.info("shared memory unavailable (%s); sending by copy", str(exc).splitlines()[0] if str(exc) else exc)
            return None
        offset = 0
        for part in parts:
            buf[offset:offset + len(part)] = part
            offset += len(part)
        self.count("published_shm")
        return buf

    def publisher(self, key: str, message_type: type[M]) -> TypedPublisher[M]:
        return TypedPublisher(self, key, message_type)

    def subscribe(
        self,
        key_expr: str,
        callback: Callable[[str, Message], None],
        message_type: type[Message] | None = None,
    ) -> Any:
        """Call ``callback(key, message)`` for each valid message; bad payloads are counted and dropped.

        Without ``message_type`` the type is looked up from the concrete key (schemas.keys.TOPICS).
        """

        def on_sample(sample: zenoh.Sample) -> None:
            if self._closing.is_set():
                return
            key = str(sample.key_expr)
            mtype = message_type or message_for_key(key)
            if mtype is None:
                self._reject(key, "no schema is known for this key")
                return
            payload, attachment = sample.payload, sample.attachment
            try:
                if attachment is None:
                    msg = mtype.from_wire(payload.to_bytes())
                else:
                    msg = mtype.from_wire(attachment.to_bytes(), blobs=payload.to_bytes())
            except (WireError, ValueError) as exc:
                self._reject(key, str(exc).splitlines()[0])
                return
            self.count("received")
            if payload.as_shm() is not None:
                self.count("received_shm")
            try:
                callback(key, msg)
            except Exception:  # a handler bug must not kill the Zenoh callback thread
                self.count("handler_errors")
                log.exception("handler for %s failed", key)

        sub = self.session.declare_subscriber(parse_key_expr(key_expr, "key expression"), on_sample)
        self._subscribers.append(sub)
        return sub

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes, int], None]) -> Any:
        """Raw envelopes (as ``Message.to_wire`` makes them) with their key and Zenoh timestamp
        (ns, 0 when absent); for the recorder."""

        def on_sample(sample: zenoh.Sample) -> None:
            if self._closing.is_set():
                return
            ts = sample.timestamp
            ns = int(ts.get_time().timestamp() * 1e9) if ts is not None else 0
            attachment = sample.attachment
            payload = sample.payload.to_bytes()
            if attachment is not None:  # header sent apart from a large blob: one envelope again
                payload = attachment.to_bytes() + payload
            try:
                callback(str(sample.key_expr), payload, ns)
            except Exception:
                self.count("handler_errors")
                log.exception("raw handler for %s failed", sample.key_expr)

        sub = self.session.declare_subscriber(parse_key_expr(key_expr, "key expression"), on_sample)
        self._subscribers.append(sub)
        return sub

    def _reject(self, key: str, reason: str) -> None:
        self.count("rejected")
        with self._lock:
            first = (key, reason) not in self._logged
            self._logged.add((key, reason))
        if first:
            log.warning("rejected a message on %s: %s", key, reason)

    def close(self) -> None:
        self._closing.set()
        for sub in self._subscribers:
            with contextlib.suppress(Exception):  # already gone with the session
                sub.undeclare()
        self._subscribers.clear()
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TypedPublisher(Generic[M]):
    def __init__(self, bus: Bus, key: str, message_type: type[M]) -> None:
        self.bus, self.key, self.message_type = bus, key, message_type

    def put(self, message: M) -> None:
        if not isinstance(message, self.message_type):
            raise TypeError(f"{self.key} carries {self.message_type.__name__}, not {type(message).__name__}")
        self.bus.publish(self.key, message)
