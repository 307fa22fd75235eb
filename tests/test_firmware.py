"""The LED firmware: builds with avr-gcc and fits, passes its host unit test, and under simavr shows
exactly the commanded colours (decoded from the WS2812 waveform), keeps them on corrupt input and
switches to the link-lost pattern after 2 s."""

from __future__ import annotations

import re

from firmware_sim import build, run_script

from schemas.led_link import (
    LINK_TIMEOUT_S,
    Ack,
    DeviceStatus,
    FrameParser,
    Mode,
    Result,
    build_frame,
    parse_reply,
    pattern_grb,
    show_frame,
)
from schemas.optical_code import encode_position, symbols_of

CODE_A = encode_position(113.9065789, 29.7940173, 158.57)
CODE_B = encode_position(113.9065285, 29.7940121, 39.62)


def _replies(tx: bytes) -> list[tuple[int, Ack | DeviceStatus]]:
    parser = FrameParser()
    frames = parser.feed(tx)
    assert parser.frames_bad == 0 and parser.bytes_skipped == 0
    return [(f.seq, parse_reply(f)) for f in frames]


def test_build_fits_and_host_unit_test_passes() -> None:
    out = build()
    flash, flash_max, ram, ram_max = map(int, re.search(r"flash (\d+) / (\d+) bytes, RAM (\d+) / (\d+)", out).groups())
    assert flash <= flash_max and ram <= ram_max
    assert re.search(r"protocol tests: \d+ checks, 0 failures", out)


def test_simavr_shows_commanded_colours_and_survives_corruption() -> None:
    good_a = show_frame(1, Mode.CODE, 200, symbols_of(CODE_A))
    good_b = show_frame(2, Mode.CODE, 90, symbols_of(CODE_B))
    corrupt = bytearray(show_frame(3, Mode.CODE, 90, symbols_of(CODE_A)))
    corrupt[10] ^= 0x02  # a symbol flipped on the wire: the CRC must catch it
    out = run_script([
        ("run", 5), ("send", good_a), ("run", 20), ("send", bytes(corrupt)), ("run", 20),
        ("send", b"\x00\xa5\x7f garbage"), ("run", 40), ("send", good_b), ("run", 20),
        ("send", show_frame(4, Mode.NO_FIX, 100)), ("run", 20),
    ])
    assert all(f.timing_errors == 0 for f in out.leds)
    shown = [f.grb for f in out.leds]
    # boot (dark), code A, code B, no fix: the corrupt frame and the garbage changed nothing
    assert shown == [
        pattern_grb(Mode.OFF, 1),
        pattern_grb(Mode.CODE, 200, symbols_of(CODE_A)),
        pattern_grb(Mode.CODE, 90, symbols_of(CODE_B)),
        pattern_grb(Mode.NO_FIX, 100),
    ]
    replies = _replies(out.tx)
    hello_seq, hello = replies[0]
    assert hello_seq == 0 and isinstance(hello, DeviceStatus) and hello.state == Mode.BOOT
    acks = [(seq, r.result, r.state) for seq, r in replies[1:]]
    assert acks == [
        (1, Result.OK, Mode.CODE),
        (3, Result.BAD_CRC, Mode.CODE),
        (0xFF, Result.BAD_LENGTH, Mode.CODE),
        (2, Result.OK, Mode.CODE),
        (4, Result.OK, Mode.NO_FIX),
    ]


def test_simavr_link_lost_after_two_seconds_then_recovers_and_watchdog_holds() -> None:
    code = symbols_of(CODE_A)
    out = run_script([
        ("run", 5), ("send", show_frame(1, Mode.CODE, 150, code)), ("run", 1900),
        ("send", build_frame(0x02, 9)), ("run", 200), ("run", 500),
        ("send", show_frame(2, Mode.CODE, 150, code)), ("run", 50),
    ])
    assert [f.grb for f in out.leds] == [
        pattern_grb(Mode.OFF, 1), pattern_grb(Mode.CODE, 150, code),
        pattern_grb(Mode.LINK_LOST, 1), pattern_grb(Mode.CODE, 150, code),
    ]
    t_code, t_lost = out.leds[1].t_us, out.leds[2].t_us
    assert abs((t_lost - t_code) - LINK_TIMEOUT_S * 1e6) <= 5_000  # ms tick and the 0.6 ms refresh
    replies = _replies(out.tx)
    # the watchdog is armed to reset (WDE, not just interrupt) after 250 ms (WDP2)...
    assert out.wdtcsr & 0x08 and not out.wdtcsr & 0x40 and out.wdtcsr & 0x27 == 0x04
    # ...and the main loop keeps it fed: one hello only in 2.7 s of run time, no watchdog reset
    assert sum(isinstance(r, DeviceStatus) and seq == 0 for seq, r in replies) == 1
    status = [r for seq, r in replies if seq == 9][0]
    assert isinstance(status, DeviceStatus) and status.state == Mode.CODE and status.frames_ok == 1
