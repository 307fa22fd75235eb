"""The serial frame format between the onboard computer and the LED microcontroller (firmware/).

Every frame, both directions::

    0xA5 | LEN | TYPE | SEQ | PAYLOAD (LEN - 2 bytes) | CRC16 (big endian)

``LEN`` counts TYPE, SEQ and PAYLOAD (2..MAX_BODY). The CRC is CRC-16/CCITT-FALSE (poly 0x1021,
init 0xFFFF) over LEN, TYPE, SEQ and PAYLOAD. 115200 baud, 8N1.

Host -> device:
  * SHOW:   payload = MODE, BRIGHTNESS, 19 symbols (0 white, 1 red, 2 green, 3 blue; LED index order)
  * STATUS: empty payload
Device -> host:
  * ACK:    payload = RESULT, STATE (SEQ echoes the request; RESULT != OK is a NAK, the frame was dropped)
  * STATUS_REPLY: payload = STATE, frames_ok (u16 BE), frames_bad (u16 BE), uptime_s (u16 BE)

The device refreshes the LEDs (interrupts off, about 0.6 ms) after a valid SHOW and *before* it
acks, so a host that waits for the ack never sends into that window. A corrupt frame leaves the
shown pattern untouched; 2 s without a valid frame switches to the LINK_LOST pattern. Only CODE
lights all 19 LEDs in code colours; every other state lights the direction LED alone in a colour
outside the code alphabet, so an observer can never read it as a code.

The firmware implements the same numbers in firmware/src/protocol.h; tests compare the two.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

START = 0xA5
MAX_BODY = 40
N_LEDS = 19
BAUD = 115200
LINK_TIMEOUT_S = 2.0
LINK_LOST_BRIGHTNESS = 32
"""The device's own brightness for the link-lost pattern (it has no host value to trust then)."""


class FrameType(IntEnum):
    SHOW = 0x01
    STATUS = 0x02
    ACK = 0x81
    STATUS_REPLY = 0x82


class Mode(IntEnum):
    """What the host asks the LEDs to show, and (with BOOT and LINK_LOST) what the device reports it shows."""

    BOOT = 0
    CODE = 1
    NO_FIX = 2
    STANDBY = 3
    OFF = 4
    LINK_LOST = 5


HOST_MODES = (Mode.CODE, Mode.NO_FIX, Mode.STANDBY, Mode.OFF)


class Result(IntEnum):
    OK = 0
    BAD_CRC = 1
    BAD_LENGTH = 2
    BAD_TYPE = 3
    BAD_PAYLOAD = 4


class LinkFormatError(ValueError):
    """A frame that cannot be built (bad symbols, brightness, mode)."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value 0x29B1 for b'123456789')."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def build_frame(frame_type: int, seq: int, payload: bytes = b"") -> bytes:
    if not 0 <= seq <= 255:
        raise LinkFormatError(f"sequence number {seq} is outside 0..255")
    if len(payload) + 2 > MAX_BODY:
        raise LinkFormatError(f"payload of {len(payload)} bytes exceeds {MAX_BODY - 2}")
    body = bytes([len(payload) + 2, frame_type, seq]) + payload
    return bytes([START]) + body + struct.pack(">H", crc16(body))


def show_payload(mode: Mode, brightness: int, symbols: list[int] | tuple[int, ...] | None = None) -> bytes:
    if mode not in HOST_MODES:
        raise LinkFormatError(f"mode {mode!r} cannot be requested by the host")
    if not 1 <= brightness <= 255:
        raise LinkFormatError(f"brightness {brightness} is outside 1..255")
    if symbols is None:
        if mode == Mode.CODE:
            raise LinkFormatError("CODE mode needs 19 symbols")
        symbols = [0] * N_LEDS
    if len(symbols) != N_LEDS or any(not isinstance(s, int) or not 0 <= s <= 3 for s in symbols):
        raise LinkFormatError(f"need {N_LEDS} symbols in 0..3, got {list(symbols)}")
    return bytes([int(mode), brightness, *symbols])


def show_frame(seq: int, mode: Mode, brightness: int, symbols: list[int] | tuple[int, ...] | None = None) -> bytes:
    return build_frame(FrameType.SHOW, seq, show_payload(mode, brightness, symbols))


@dataclass(frozen=True)
class Frame:
    type: int
    seq: int
    payload: bytes


@dataclass(frozen=True)
class Ack:
    seq: int
    result: Result
    state: Mode


@dataclass(frozen=True)
class DeviceStatus:
    state: Mode
    frames_ok: int
    frames_bad: int
    uptime_s: int


def parse_reply(frame: Frame) -> Ack | DeviceStatus:
    """A device frame as an Ack or DeviceStatus; LinkFormatError for anything else."""
    try:
        if frame.type == FrameType.ACK and len(frame.payload) == 2:
            return Ack(frame.seq, Result(frame.payload[0]), Mode(frame.payload[1]))
        if frame.type == FrameType.STATUS_REPLY and len(frame.payload) == 7:
            ok, bad, up = struct.unpack(">HHH", frame.payload[1:])
            return DeviceStatus(Mode(frame.payload[0]), ok, bad, up)
    except ValueError as exc:
        raise LinkFormatError(f"device frame type 0x{frame.type:02x} holds an unknown value: {exc}") from exc
    raise LinkFormatError(f"unexpected device frame type 0x{frame.type:02x} with {len(frame.payload)} payload bytes")


class FrameParser:
    """Streaming parser (the same state machine as the firmware): feed bytes, get whole valid frames.

    Bytes outside a frame and frames with a bad length or CRC are dropped and counted; the parser
    resynchronises on the next start byte.
    """

    def __init__(self) -> None:
        self.frames_bad = 0
        self.bytes_skipped = 0
        self._buf = bytearray()
        self._need = 0

    def reset(self) -> None:
        """Forget a partial frame (after a stall or a reconnect)."""
        self._buf.clear()

    @property
    def in_frame(self) -> bool:
        return bool(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        frames = []
        for byte in data:
            frame = self._feed_byte(byte)
            if frame is not None:
                frames.append(frame)
        return frames

    def _feed_byte(self, byte: int) -> Frame | None:
        buf = self._buf
        if not buf:
            if byte == START:
                buf.append(byte)
            else:
                self.bytes_skipped += 1
            return None
        buf.append(byte)
        if len(buf) == 2:
            if not 2 <= byte <= MAX_BODY:
                self.frames_bad += 1
                buf.clear()
            return None
        length = buf[1]
        if len(buf) < 2 + length + 2:
            return None
        body = bytes(buf[1:2 + length])
        crc = struct.unpack(">H", bytes(buf[2 + length:]))[0]
        buf.clear()
        if crc != crc16(body):
            self.frames_bad += 1
            return None
        return Frame(body[1], body[2], body[3:])


# The colours each state shows, as (G, R, B) per LED in chain order: what the WS2812s receive.
def symbol_grb(symbol: int, brightness: int) -> tuple[int, int, int]:
    b = brightness
    return ((b, b, b), (0, b, 0), (b, 0, 0), (0, 0, b))[symbol]


def pattern_grb(mode: Mode, brightness: int, symbols: list[int] | tuple[int, ...] | None = None) -> list[tuple[int, int, int]]:
    """The exact GRB values the firmware sends for a state (tests compare the firmware against this)."""
    b = brightness
    dark = [(0, 0, 0)] * N_LEDS
    if mode == Mode.CODE:
        if symbols is None:
            raise LinkFormatError("CODE mode needs 19 symbols")
        return [symbol_grb(s, b) for s in symbols]
    first = {
        Mode.NO_FIX: (b // 2, b, 0),  # amber
        Mode.STANDBY: (b, 0, b),  # cyan
        Mode.LINK_LOST: (0, LINK_LOST_BRIGHTNESS, LINK_LOST_BRIGHTNESS),  # magenta
    }.get(mode)
    return dark if first is None else [first, *dark[1:]]
