"""The LED link: frame format, and the pyserial host side through a pseudo-terminal against the real
firmware running in simavr, including corrupt frames and the cable pulled and plugged back."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import pytest
from firmware_sim import PtyFirmware, chain_states
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.led_link import (
    FrameParser,
    FrameType,
    LinkFormatError,
    Mode,
    Result,
    build_frame,
    crc16,
    parse_reply,
    pattern_grb,
    show_frame,
)
from schemas.optical_code import encode_position, symbols_of
from services.telemetry.led_driver import LedDriver, LedLink, LedLinkError, Pattern

CODE_A = encode_position(113.9065789, 29.7940173, 158.57)
CODE_B = encode_position(113.9065285, 29.7940121, 39.62)


def test_crc_and_frame_layout() -> None:
    assert crc16(b"123456789") == 0x29B1
    frame = show_frame(7, Mode.CODE, 200, symbols_of(CODE_A))
    assert frame[0] == 0xA5 and frame[1] == 23 and frame[2] == FrameType.SHOW and frame[3] == 7
    assert frame[4] == Mode.CODE and frame[5] == 200 and list(frame[6:25]) == symbols_of(CODE_A)
    assert int.from_bytes(frame[25:], "big") == crc16(frame[1:25])


def test_parser_resynchronises_and_counts() -> None:
    parser = FrameParser()
    ack = build_frame(FrameType.ACK, 5, bytes([Result.OK, Mode.CODE]))
    corrupt = bytearray(ack)
    corrupt[4] ^= 1
    frames = parser.feed(b"noise" + bytes(corrupt) + b"\xa5\xff" + ack[:3])
    assert frames == [] and parser.frames_bad == 2 and parser.in_frame
    frames = parser.feed(ack[3:] + ack)
    assert parser.frames_bad == 2
    assert len(frames) == 2  # the bad length byte ended the bogus frame, so the split ack still parses
    reply = parse_reply(frames[0])
    assert reply.seq == 5 and reply.result == Result.OK and reply.state == Mode.CODE


@pytest.mark.parametrize(
    ("args", "words"),
    [
        ((1, Mode.CODE, 64, None), "needs 19 symbols"),
        ((1, Mode.CODE, 64, [0] * 18), "need 19 symbols"),
        ((1, Mode.CODE, 64, [0] * 18 + [4]), "need 19 symbols in 0..3"),
        ((1, Mode.CODE, 0, [0] * 19), "brightness 0"),
        ((1, Mode.LINK_LOST, 64, None), "cannot be requested"),
        ((300, Mode.OFF, 64, None), "sequence number 300"),
    ],
)
def test_bad_frames_are_refused(args, words) -> None:
    with pytest.raises(LinkFormatError, match=words):
        show_frame(*args)


def test_unknown_reply_is_refused() -> None:
    with pytest.raises(LinkFormatError, match="unexpected device frame type 0x33"):
        parse_reply(FrameParser().feed(build_frame(0x33, 1, b"x"))[0])


def _wait(cond, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_link_against_firmware_in_simavr_through_a_pty() -> None:
    fw = PtyFirmware()
    try:
        link = LedLink(fw.path)
        ack = link.show(Pattern(Mode.CODE, 120, CODE_A))
        assert ack.result == Result.OK and ack.state == Mode.CODE
        corrupt = bytearray(Pattern(Mode.CODE, 120, CODE_B).frame(77))
        corrupt[12] ^= 0x01
        link.write_raw(bytes(corrupt))
        time.sleep(0.05)
        status = link.status()
        assert status.state == Mode.CODE and status.frames_ok == 1 and status.frames_bad == 1
        link.show(Pattern(Mode.CODE, 60, CODE_B))
        link.close()
        assert _wait(lambda: len(fw.leds) >= 3)
        boot = [pattern_grb(Mode.OFF, 1), pattern_grb(Mode.LINK_LOST, 1)]  # link lost if the host is slow to start
        assert fw.leds[0].grb == boot[0]
        assert [f.grb for f in fw.leds if f.grb not in boot] == [
            pattern_grb(Mode.CODE, 120, symbols_of(CODE_A)),
            pattern_grb(Mode.CODE, 60, symbols_of(CODE_B)),
        ]
        assert all(f.timing_errors == 0 for f in fw.leds)
    finally:
        fw.stop()


def test_driver_survives_unplug_and_replug(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="lmuav.telemetry.led")
    port = tmp_path / "ttyLED"  # a stable name, like /dev/serial/by-id/..., re-pointed on replug
    fw = PtyFirmware()
    os.symlink(fw.path, port)
    driver = LedDriver(str(port), keepalive_s=0.2, reconnect_s=0.2, brightness=80).start()
    fw2 = None
    try:
        driver.want(Pattern(Mode.CODE, 80, CODE_A))
        assert _wait(lambda: driver.shown() == ("code", CODE_A))
        assert _wait(lambda: fw.leds and fw.leds[-1].grb == pattern_grb(Mode.CODE, 80, symbols_of(CODE_A)))
        driver.want(Pattern(Mode.CODE, 80, CODE_B))
        assert driver.shown() == ("code", None)  # not yet confirmed: no sequence is claimed
        assert _wait(lambda: driver.shown() == ("code", CODE_B))

        restarts = driver.counters["led_restarts"]
        fw.reset()  # the controller restarts (brown-out, DTR): its hello makes the host re-send at once
        assert _wait(lambda: driver.counters["led_restarts"] == restarts + 1)
        assert any("(re)started" in r.getMessage() for r in caplog.records)
        assert _wait(lambda: fw.leds[-1].grb == pattern_grb(Mode.CODE, 80, symbols_of(CODE_B)))

        fw.stop()  # cable pulled
        assert _wait(lambda: driver.shown() == ("link_lost", None))
        assert _wait(lambda: any("LED link lost" in r.getMessage() for r in caplog.records))
        assert _wait(lambda: any("LED link down" in r.getMessage() for r in caplog.records))

        fw2 = PtyFirmware()  # plugged back: a fresh controller on the same name
        port.unlink()
        os.symlink(fw2.path, port)
        assert _wait(lambda: driver.shown() == ("code", CODE_B))
        assert _wait(lambda: fw2.leds and fw2.leds[-1].grb == pattern_grb(Mode.CODE, 80, symbols_of(CODE_B)))
        assert driver.counters["led_connects"] == 2
        # every pattern either controller showed is one the host asked for: no wrong code in between
        wanted = [pattern_grb(Mode.OFF, 1), pattern_grb(Mode.LINK_LOST, 1), pattern_grb(Mode.NO_FIX, 80)] + [
            pattern_grb(Mode.CODE, 80, symbols_of(c)) for c in (CODE_A, CODE_B)
        ]
        # a reset can cut a refresh short; the chain then still shows the pattern it had (see chain_states)
        unwanted = [g for g in chain_states(fw.leds) + chain_states(fw2.leds) if g not in wanted]
        assert not unwanted, f"patterns nobody asked for: {unwanted[:3]}"
    finally:
        driver.stop()
        fw.stop()
        if fw2 is not None:
            fw2.stop()


def test_driver_reports_a_missing_port(tmp_path: Path) -> None:
    with pytest.raises(LedLinkError, match="cannot open"):
        LedLink(str(tmp_path / "nothing"))


noise = st.binary(max_size=40).map(lambda b: b.replace(b"\xa5", b""))
acks = st.tuples(st.integers(0, 254), st.sampled_from(list(Result)), st.sampled_from(list(Mode)))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(noise, acks), max_size=8), st.binary(max_size=60), st.integers(1, 17))
def test_parser_finds_every_frame_between_noise_and_never_invents_one(parts, junk, chunk) -> None:
    stream = b"".join(n + build_frame(FrameType.ACK, s, bytes([r, m])) for n, (s, r, m) in parts)
    parser = FrameParser()
    frames = []
    for i in range(0, len(stream), chunk):  # bytes arrive in arbitrary pieces
        frames += parser.feed(stream[i:i + chunk])
    assert [(f.seq, *f.payload) for f in frames] == [(s, r, m) for _, (s, r, m) in parts]
    # arbitrary bytes: whatever comes out carries a CRC that matches
    for f in FrameParser().feed(junk):
        body = bytes([len(f.payload) + 2, f.type, f.seq]) + f.payload
        assert build_frame(f.type, f.seq, f.payload)[1:-2] == body


def test_led_cli_show_and_status_against_the_simulated_controller() -> None:
    from typer.testing import CliRunner

    from lmuav.errors import UserError
    from lmuav.led_cli import app

    fw = PtyFirmware()
    try:
        runner = CliRunner()
        out = runner.invoke(app, ["show", fw.path, "0", "10223", "111021", "0331322", "--brightness", "30"])
        assert out.exit_code == 0 and "controller shows code" in out.output, out.output
        out = runner.invoke(app, ["status", fw.path])
        assert out.exit_code == 0 and "code" in out.output and "frames ok" in out.output
        out = runner.invoke(app, ["show", fw.path, "--mode", "blink"])
        assert isinstance(out.exception, UserError) and "choose one of" in str(out.exception)
        assert _wait(lambda: fw.leds[-1].grb == pattern_grb(Mode.CODE, 30, symbols_of("0102231110210331322")))
    finally:
        fw.stop()
