"""Host side of the LED link (schemas/led_link.py) on pyserial: send the wanted pattern, confirm it by ack,
survive the cable being pulled and plugged back.

``LedDriver`` runs one thread. It (re)opens the port, sends the wanted pattern at once when it changes and
again every ``keepalive_s`` (well inside the device's 2 s link timeout), and reports what the LEDs are
*known* to show: only an acked CODE frame counts as a code being shown.
"""

from __future__ import annotations

import contextlib
import logging
import os
import termios
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import serial

from schemas.led_link import (
    BAUD,
    LINK_TIMEOUT_S,
    Ack,
    DeviceStatus,
    FrameParser,
    FrameType,
    LinkFormatError,
    Mode,
    Result,
    build_frame,
    parse_reply,
    show_frame,
)
from schemas.optical_code import symbols_of

log = logging.getLogger("lmuav.telemetry.led")


def port_problem(exc: BaseException) -> str:
    """pyserial's open error in plain words (it repeats the port and the errno)."""
    if "Inappropriate ioctl" in str(exc):
        return "not a serial port"
    errno = getattr(exc, "errno", None)
    if isinstance(errno, int):
        return os.strerror(errno).lower()
    return str(exc)


class LedLinkError(IOError):
    """The LED controller did not confirm a frame (no port, no ack, NAKs)."""


@dataclass(frozen=True)
class Pattern:
    """What the host wants the LEDs to show."""

    mode: Mode
    brightness: int = 64
    sequence: str | None = None
    """The 19-symbol code for Mode.CODE."""

    def frame(self, seq: int) -> bytes:
        symbols = symbols_of(self.sequence) if self.sequence is not None else None
        return show_frame(seq, self.mode, self.brightness, symbols)


class LedLink:
    """One open serial port to the controller: a frame out, its ack back, with retries."""

    def __init__(
        self,
        port: str,
        baud: int = BAUD,
        ack_timeout_s: float = 0.1,
        retries: int = 3,
        on_restart: Callable[[DeviceStatus], None] | None = None,
        counters: Counter[str] | None = None,
    ) -> None:
        self.port_name, self.ack_timeout_s, self.retries = port, ack_timeout_s, retries
        self.on_restart = on_restart
        self.counters: Counter[str] = Counter() if counters is None else counters
        self._parser = FrameParser()
        self._seq = 0
        try:
            self._port = serial.serial_for_url(port, baudrate=baud, timeout=0.01, write_timeout=0.5)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LedLinkError(f"cannot open {port}: {port_problem(exc)}") from exc

    def close(self) -> None:
        with contextlib.suppress(serial.SerialException, OSError):
            self._port.close()

    def show(self, pattern: Pattern) -> Ack:
        """Send ``pattern`` until the device acks it OK; LedLinkError after ``retries`` tries."""
        last = "no reply"
        for _ in range(self.retries):
            self._seq = (self._seq + 1) % 255  # 0xFF is the device's "sequence unknown"
            reply = self._exchange(pattern.frame(self._seq), self._seq)
            if isinstance(reply, Ack) and reply.result == Result.OK:
                self.counters["led_acks"] += 1
                return reply
            if isinstance(reply, Ack):
                self.counters["led_naks"] += 1
                last = f"NAK {reply.result.name}"
            else:
                self.counters["led_timeouts"] += 1
                last = f"no ack within {self.ack_timeout_s * 1000:.0f} ms"
        raise LedLinkError(f"{self.port_name}: the LED controller did not confirm {pattern.mode.name} ({last})")

    def status(self) -> DeviceStatus:
        self._seq = (self._seq + 1) % 255
        reply = self._exchange(build_frame(FrameType.STATUS, self._seq), self._seq, want=DeviceStatus)
        if not isinstance(reply, DeviceStatus):
            raise LedLinkError(f"{self.port_name}: no status reply")
        return reply

    def write_raw(self, data: bytes) -> None:
        """Bytes straight onto the wire (tests use it to inject corrupt frames)."""
        self._port.write(data)

    def _exchange(self, frame: bytes, seq: int, want: type = Ack) -> Ack | DeviceStatus | None:
        try:
            # what came unasked (a restart's hello, late acks) is read, not flushed: a restart must be seen
            self._replies(self._port.read(self._port.in_waiting))
            self._port.write(frame)
            self.counters["led_frames_sent"] += 1
            deadline = time.monotonic() + self.ack_timeout_s
            while time.monotonic() < deadline:
                for reply_seq, reply in self._replies(self._port.read(64)):
                    if reply_seq == seq and isinstance(reply, want | Ack):
                        return reply
            return None
        except (serial.SerialException, OSError, termios.error) as exc:  # a pulled cable: EIO, as termios.error too
            raise LedLinkError(f"{self.port_name}: {exc}") from exc

    def _replies(self, data: bytes) -> list[tuple[int, Ack | DeviceStatus]]:
        out: list[tuple[int, Ack | DeviceStatus]] = []
        for frame in self._parser.feed(data):
            try:
                reply = parse_reply(frame)
            except LinkFormatError as exc:
                self.counters["led_bad_replies"] += 1
                log.warning("LED link %s: %s", self.port_name, exc)
                continue
            if isinstance(reply, DeviceStatus) and frame.seq == 0 and reply.state == Mode.BOOT:
                if self.on_restart is not None:
                    self.on_restart(reply)
                self.counters["led_restarts"] += 1
                continue
            out.append((frame.seq, reply))
        return out


class LedDriver:
    """Keeps the LED controller showing the wanted pattern and knows what it shows."""

    def __init__(
        self, port: str, baud: int = BAUD, keepalive_s: float = 0.25, reconnect_s: float = 1.0, brightness: int = 64
    ) -> None:
        self.port, self.baud = port, baud
        self.keepalive_s, self.reconnect_s = keepalive_s, reconnect_s
        self.counters: Counter[str] = Counter()
        self._wanted = Pattern(Mode.NO_FIX, brightness)
        self._confirmed: Pattern | None = None
        self._confirmed_at = 0.0
        self._changed = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._link: LedLink | None = None
        self._thread = threading.Thread(target=self._run, name="led-driver", daemon=True)

    def start(self) -> LedDriver:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._changed.set()
        self._thread.join(timeout=2)
        if self._link is not None:
            self._link.close()

    def want(self, pattern: Pattern) -> None:
        with self._lock:
            changed = pattern != self._wanted
            self._wanted = pattern
        if changed:
            self._changed.set()

    def shown(self) -> tuple[str, str | None]:
        """(led_state, sequence): what the LEDs are known to show; the sequence only for a confirmed code."""
        with self._lock:
            pattern, at = self._confirmed, self._confirmed_at
            wanted = self._wanted
        if pattern is None or time.monotonic() - at > LINK_TIMEOUT_S:
            return "link_lost", None
        if pattern.mode == Mode.CODE:
            # until the new code is acked the LEDs may still show the old one: claim no sequence
            return "code", pattern.sequence if pattern == wanted else None
        return pattern.mode.name.lower(), None

    def _run(self) -> None:
        down_logged = False
        while not self._stop.is_set():
            if self._link is None:
                try:
                    self._link = LedLink(self.port, self.baud, on_restart=self._restarted, counters=self.counters)
                    log.info("LED link %s open", self.port)
                    self.counters["led_connects"] += 1
                    down_logged = False
                except LedLinkError as exc:
                    if not down_logged:
                        log.warning("LED link down: %s; retrying every %.0f s", exc, self.reconnect_s)
                        down_logged = True
                    self._stop.wait(self.reconnect_s)
                    continue
            with self._lock:
                pattern = self._wanted
            self._changed.clear()
            try:
                self._link.show(pattern)
                with self._lock:
                    self._confirmed, self._confirmed_at = pattern, time.monotonic()
            except LedLinkError as exc:
                self.counters["led_failures"] += 1
                log.warning("LED link lost: %s; reconnecting", exc)
                self._drop()
                continue
            self._changed.wait(self.keepalive_s)

    def _drop(self) -> None:
        with self._lock:
            self._confirmed = None
        if self._link is not None:
            self._link.close()
            self._link = None

    def _restarted(self, status: DeviceStatus) -> None:
        log.warning("LED controller on %s (re)started (up %d s); re-sending the pattern", self.port, status.uptime_s)
        self._changed.set()
