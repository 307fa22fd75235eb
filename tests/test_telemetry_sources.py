"""Position sources against real transports: NMEA through a pty and UDP, MAVLink from a pymavlink sender
over UDP loopback; garbled input, no fix, missing ellipsoidal height, a pulled cable."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port

from schemas.led_link import Mode
from schemas.messages import FixQuality
from services.telemetry.core import TelemetryConfig, TelemetryCore
from services.telemetry.nmea_source import NmeaError, checksum, parse_gga, split_sentence
from services.telemetry.sources import PositionSample, Source, open_source


def nmea(body: str) -> bytes:
    return f"${body}*{checksum(body):02X}\r\n".encode()


GGA = "GNGGA,092725.00,2947.641794,N,11354.393408,E,4,24,0.6,128.500,M,-8.200,M,1.0,0101"
RMC = "GNRMC,092725.00,A,2947.641794,N,11354.393408,E,0.010,45.0,140524,,,D"
GST = "GNGST,092725.00,0.8,0.012,0.010,30.0,0.011,0.009,0.020"


def _poll(source: Source, want: int, timeout: float = 5.0) -> list[PositionSample]:
    out: list[PositionSample] = []
    end = time.monotonic() + timeout
    while len(out) < want and time.monotonic() < end:
        out += source.poll()
        time.sleep(0.01)
    return out


def test_gga_fields_and_checksum() -> None:
    kind, fields = split_sentence(nmea(GGA).decode())
    gga = parse_gga(fields, None)
    assert kind == "GGA" and gga.fix == FixQuality.rtk_fixed and gga.satellites == 24
    assert gga.lat == pytest.approx(29 + 47.641794 / 60) and gga.lon == pytest.approx(113 + 54.393408 / 60)
    assert gga.h == pytest.approx(128.5 - 8.2)  # ellipsoidal = MSL + geoid separation
    with pytest.raises(NmeaError, match="checksum"):
        split_sentence(f"${GGA}*00")
    with pytest.raises(NmeaError, match="latitude"):
        parse_gga(split_sentence(nmea(GGA.replace("2947.641794,N", "2947.64x,N")).decode())[1], None)


def test_nmea_through_a_pty_with_garbled_lines(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    master, slave = os.openpty()
    port = tmp_path / "ttyGNSS"
    os.symlink(os.ttyname(slave), port)
    source = open_source(f"nmea:serial:{port}@115200")
    try:
        os.write(master, nmea(RMC) + nmea(GST) + nmea(GGA))
        os.write(master, b"$GNGGA,092726.00,2947.6417\r\n")  # cut off: no checksum
        os.write(master, nmea(GGA)[:-5] + b"FF\r\n")  # bad checksum
        os.write(master, b"\x00\xff\xfe binary noise \x13\r\n")
        os.write(master, nmea(GGA.replace(",4,24,", ",9,24,")))  # unknown quality
        os.write(master, nmea(GGA.replace("092725.00", "092726.00").replace(",4,24,", ",0,00,")))  # no fix
        samples = _poll(source, 2)
        assert len(samples) == 2
        good, nofix = samples
        assert good.fix == FixQuality.rtk_fixed and good.h == pytest.approx(120.3)
        assert good.t == pytest.approx(1715678845.0)  # 2024-05-14 09:27:25 UTC from RMC's date
        assert good.speed_mps == pytest.approx(0.010 * 0.514444)
        assert good.h_acc_m == pytest.approx((0.011**2 + 0.009**2) ** 0.5) and good.v_acc_m == 0.020
        assert not nofix.has_position and nofix.fix == FixQuality.none
        assert source.counters["nmea_bad_sentences"] == 4
        assert sum("bad NMEA sentence" in r.getMessage() for r in caplog.records) == 1  # logged once, counted
        core = TelemetryCore(TelemetryConfig("lmuav-1"))
        for s in samples:
            core.update(s)
        assert core.wanted.mode == Mode.NO_FIX

        os.close(master)  # cable pulled
        master = -1
        _poll(source, 1, timeout=0.3)
        assert source.counters["nmea_serial_lost"] == 1
        assert any("lost" in r.getMessage() and "reopening" in r.getMessage() for r in caplog.records)
        master2, slave2 = os.openpty()  # plugged back under the same name
        port.unlink()
        os.symlink(os.ttyname(slave2), port)
        time.sleep(1.1)
        source.poll()  # reopens
        os.write(master2, nmea(GGA))
        assert len(_poll(source, 1)) == 1
        os.close(master2)
        os.close(slave2)
    finally:
        source.close()
        if master >= 0:
            os.close(master)
        os.close(slave)


def test_nmea_over_udp_loopback_without_geoid_separation(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    port = free_port()
    source = open_source(f"nmea:udp:127.0.0.1:{port}")
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(nmea(GGA), ("127.0.0.1", port))
            tx.sendto(nmea(GGA.replace("-8.200,M", ",M")), ("127.0.0.1", port))  # receiver leaves out N
        good, missing = _poll(source, 2)
        assert good.has_position and not missing.has_position and missing.fix == FixQuality.rtk_fixed
        assert any("geoid separation" in r.getMessage() for r in caplog.records)
    finally:
        source.close()
    fixed = open_source(f"nmea:udp:127.0.0.1:{port}", geoid_separation_m=-8.2)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(nmea(GGA.replace("-8.200,M", ",M")), ("127.0.0.1", port))
        (sample,) = _poll(fixed, 1)
        assert sample.h == pytest.approx(120.3)
    finally:
        fixed.close()


SENDER = r"""
import os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
port, fix, with_ellipsoid = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1"
m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
got_request = False
for i in range(26):
    m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
    m.mav.attitude_send(i * 100, 0.01, -0.02, 1.5707963, 0, 0, 0)
    m.mav.global_position_int_send(i * 100, 297940299, 1139065568, 158130, 50000, 3, 4, 0, 9000)
    m.mav.gps_raw_int_send(int(1.7e15) + i * 100000, fix, 297940299, 1139065568, 150000, 50, 80, 5, 9000, 22,
                           158130 if with_ellipsoid else 0, 14, 20, 0, 0, 0)
    msg = m.recv_match(type="COMMAND_LONG", blocking=False)
    if msg is not None and msg.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
        got_request = True
    time.sleep(0.03)
print("stream request" if got_request else "no stream request")
"""


def _mavlink_run(fix: int, with_ellipsoid: bool) -> tuple[list[PositionSample], Source, str]:
    port = free_port()
    source = open_source(f"mavlink:udpin:127.0.0.1:{port}")
    proc = subprocess.Popen(
        [sys.executable, "-c", SENDER, str(port), str(fix), "1" if with_ellipsoid else "0"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        samples = _poll(source, 26, timeout=15)
        out, _ = proc.communicate(timeout=15)
    finally:
        proc.kill()
        source.close()
    return samples, source, out


def test_mavlink_over_udp_loopback_rtk_fixed() -> None:
    samples, _, out = _mavlink_run(fix=6, with_ellipsoid=True)
    assert len(samples) >= 20
    s = samples[-1]
    assert s.fix == FixQuality.rtk_fixed
    assert (s.lon, s.lat, s.h) == pytest.approx((113.9065568, 29.7940299, 158.13))
    assert s.yaw == pytest.approx(90.0, abs=1e-3) and s.pitch == pytest.approx(-1.146, abs=1e-2)
    assert s.speed_mps == pytest.approx(0.05) and s.h_acc_m == pytest.approx(0.014) and s.satellites == 22
    assert s.t == pytest.approx(1.7e9, abs=10)
    assert out.strip() == "stream request"  # we asked the flight controller for the three messages
    core = TelemetryCore(TelemetryConfig("lmuav-1"))
    for x in samples:
        core.update(x, now=x.t - 1.7e9)
    assert core.wanted.mode == Mode.CODE and core.latch.latched


def test_mavlink_without_fix_or_ellipsoid_height_shows_no_code(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    samples, _, _ = _mavlink_run(fix=1, with_ellipsoid=True)
    assert samples and all(s.fix == FixQuality.none and not s.has_position for s in samples)
    assert sum("no fix" in r.getMessage() for r in caplog.records) == 1
    samples, source, _ = _mavlink_run(fix=5, with_ellipsoid=False)
    assert samples and all(not s.has_position for s in samples)
    assert source.counters["mavlink_no_ellipsoid_height"] == len(samples)
    assert any("alt_ellipsoid" in r.getMessage() for r in caplog.records)
    core = TelemetryCore(TelemetryConfig("lmuav-1"))
    for x in samples:
        core.update(x)
    assert core.wanted.mode == Mode.NO_FIX


@pytest.mark.parametrize(
    ("spec", "problem"),
    [
        ("nmea:udp:10.0.0.1:10110", "10.0.0.1 is not a loopback address"),
        ("mavlink:udpin:0.0.0.0:14550", "0.0.0.0 is not a loopback address"),
        ("mavlink:tcp:192.168.1.1:5760", "192.168.1.1 is not a loopback address"),
        ("mavlink:udpbcast:127.255.255.255:14550", "broadcast is not allowed"),
        ("nmea:serial:/dev/lmuav-missing@115200", "cannot open /dev/lmuav-missing: no such file or directory"),
    ],
)
def test_sources_refuse_addresses_off_loopback_and_name_serial_problems(spec: str, problem: str) -> None:
    from lmuav.errors import UserError

    with pytest.raises(UserError) as info:
        open_source(spec)
    assert str(info.value) == f"{spec}: {problem}" + (
        " (only 127.0.0.0/8 is allowed)" if "loopback" in problem else
        " (only 127.0.0.0/8 unicast)" if "broadcast" in problem else "")
