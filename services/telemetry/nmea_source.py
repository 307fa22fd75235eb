"""GNSS receiver over NMEA 0183 (serial or UDP): GGA (position, quality, geoid separation), RMC (date, speed),
GST (accuracy), HDT (heading). Any talker (GP, GN, GL, GA, GB). Lines with a bad checksum or bad fields are
counted and dropped; a sample is made on each GGA.
"""

from __future__ import annotations

import calendar
import math
import socket
import time
from dataclasses import dataclass

import serial

from schemas.messages import FixQuality
from services.runtime.net import is_loopback
from services.telemetry.led_driver import port_problem
from services.telemetry.sources import PositionSample, Source, SourceError, register_source, split_baud

GGA_QUALITY = {
    "0": FixQuality.none,
    "1": FixQuality.fix_3d,
    "2": FixQuality.dgps,
    "3": FixQuality.dgps,  # PPS
    "4": FixQuality.rtk_fixed,
    "5": FixQuality.rtk_float,
    "6": FixQuality.none,  # dead reckoning: not a measurement
    "7": FixQuality.none,  # manual input
    "8": FixQuality.none,  # simulation
}
KNOT_MPS = 0.514444
MAX_LINE = 120  # NMEA allows 82 characters; longer lines are noise


class NmeaError(ValueError):
    pass


def checksum(body: str) -> int:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return c


def split_sentence(line: str) -> tuple[str, list[str]]:
    """``$GNGGA,...*hh`` -> ("GGA", fields); NmeaError on a bad frame or checksum."""
    line = line.strip()
    if len(line) > MAX_LINE:
        raise NmeaError(f"line of {len(line)} characters")
    if not line.startswith(("$", "!")):
        raise NmeaError("does not start with $")
    body, star, given = line[1:].partition("*")
    if not star:
        raise NmeaError("has no checksum")
    try:
        if int(given, 16) != checksum(body):
            raise NmeaError(f"checksum {given} != {checksum(body):02X}")
    except ValueError as exc:
        raise NmeaError(f"checksum {given!r} is not hex") from exc
    fields = body.split(",")
    if len(fields[0]) != 5:
        raise NmeaError(f"address {fields[0]!r} is not talker + 3-letter type")
    return fields[0][2:], fields[1:]


def _angle(value: str, hemi: str, deg_digits: int, what: str) -> float:
    if not value or hemi not in ("N", "S", "E", "W"):
        raise NmeaError(f"{what} {value!r} {hemi!r} is empty or has no hemisphere")
    try:
        deg = int(value[:deg_digits])
        minutes = float(value[deg_digits:])
    except ValueError as exc:
        raise NmeaError(f"{what} {value!r} is not ddmm.mmmm") from exc
    if minutes >= 60:
        raise NmeaError(f"{what} {value!r} has {minutes} minutes")
    out = deg + minutes / 60.0
    return -out if hemi in ("S", "W") else out


def _float(value: str, what: str) -> float | None:
    if value == "":
        return None
    try:
        out = float(value)
    except ValueError as exc:
        raise NmeaError(f"{what} {value!r} is not a number") from exc
    if not math.isfinite(out):
        raise NmeaError(f"{what} {value!r} is not finite")
    return out


def _time_of_day(value: str) -> float:
    try:
        hh, mm, ss = int(value[0:2]), int(value[2:4]), float(value[4:])
    except ValueError as exc:
        raise NmeaError(f"time {value!r} is not hhmmss.ss") from exc
    if hh > 23 or mm > 59 or ss >= 61:
        raise NmeaError(f"time {value!r} is out of range")
    return hh * 3600 + mm * 60 + ss


@dataclass
class Gga:
    tod: float
    lon: float | None
    lat: float | None
    h: float | None
    """Ellipsoidal: altitude MSL + geoid separation."""
    fix: FixQuality
    satellites: int | None


def parse_gga(f: list[str], geoid_separation_m: float | None) -> Gga:
    if len(f) < 11:
        raise NmeaError(f"GGA has {len(f)} fields, at least 11 expected")
    tod = _time_of_day(f[0])
    fix = GGA_QUALITY.get(f[5])
    if fix is None:
        raise NmeaError(f"GGA quality {f[5]!r} is unknown")
    sats = int(f[6]) if f[6].isdigit() else None
    if fix == FixQuality.none:
        return Gga(tod, None, None, None, fix, sats)
    lat = _angle(f[1], f[2], 2, "latitude")
    lon = _angle(f[3], f[4], 3, "longitude")
    if abs(lat) > 90 or abs(lon) > 180:
        raise NmeaError(f"position {lat}, {lon} is outside the globe")
    alt = _float(f[8], "altitude")
    sep = _float(f[10], "geoid separation")
    if sep is None:
        sep = geoid_separation_m
    h = None if alt is None or sep is None else alt + sep
    return Gga(tod, lon, lat, h, fix, sats)


@register_source("nmea")
class NmeaSource(Source):
    """``nmea:serial:/dev/ttyUSB0@115200`` or ``nmea:udp:HOST:PORT`` (listens there)."""

    def __init__(self, spec: str, arg: str, geoid_separation_m: float | None = None, **_: object) -> None:
        super().__init__(spec)
        self.geoid_separation_m = geoid_separation_m
        transport, _, where = arg.partition(":")
        self._buf = b""
        self._date: tuple[int, int, int] | None = None
        self._speed: float | None = None
        self._speed_tod: float | None = None
        self._acc: tuple[float, float | None, float | None] | None = None  # tod, h_acc, v_acc
        self._heading: tuple[float, float] | None = None  # degrees, monotonic time
        self._serial: serial.Serial | None = None
        self._sock: socket.socket | None = None
        self._next_open = 0.0
        if transport == "serial":
            self._port, self._baud = split_baud(where, 115200)
            self._open_serial(first=True)
        elif transport == "udp":
            host, _, port = where.rpartition(":")
            if host and not is_loopback(host):
                raise SourceError(f"{spec}: {host} is not a loopback address (only 127.0.0.0/8 is allowed)")
            try:
                self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._sock.bind((host or "127.0.0.1", int(port)))
            except (OSError, ValueError) as exc:
                raise SourceError(f"{spec}: cannot listen on UDP {where!r}: {exc}") from exc
            self._sock.setblocking(False)
        else:
            raise SourceError(f"{spec}: transport {transport!r} is not serial or udp")

    def _open_serial(self, first: bool = False) -> None:
        try:
            self._serial = serial.serial_for_url(self._port, baudrate=self._baud, timeout=0)
            self.forget("serial_lost")
            if not first:
                self.note_once("serial_back", f"serial port {self._port} is back")
        except (serial.SerialException, OSError, ValueError) as exc:
            if first:
                raise SourceError(f"{self.spec}: cannot open {self._port}: {port_problem(exc)}") from exc
            self._serial = None
            self._next_open = time.monotonic() + 1.0

    def _read(self) -> bytes:
        if self._sock is not None:
            chunks = []
            while True:
                try:
                    chunks.append(self._sock.recv(4096) + b"\n")
                except BlockingIOError:
                    return b"".join(chunks)
                except OSError as exc:
                    self.fault("read_errors", f"UDP receive failed: {exc}")
                    return b"".join(chunks)
        if self._serial is None:
            if time.monotonic() >= self._next_open:
                self._open_serial()
            return b""
        try:
            return self._serial.read(self._serial.in_waiting or 1)
        except (serial.SerialException, OSError) as exc:
            self.counters["nmea_serial_lost"] += 1
            self.note_once("serial_lost", f"serial port {self._port} lost ({exc}); reopening every 1 s")
            self.forget("serial_back")
            self._serial.close()
            self._serial = None
            self._buf = b""
            self._next_open = time.monotonic() + 1.0
            return b""

    def poll(self) -> list[PositionSample]:
        self._buf += self._read()
        *lines, self._buf = self._buf.split(b"\n")
        if len(self._buf) > 4 * MAX_LINE:
            self.fault("garbled", f"{len(self._buf)} bytes without a line end")
            self._buf = b""
        out = []
        for raw in lines:
            line = raw.decode("ascii", errors="replace").strip()
            if not line:
                continue
            try:
                sample = self._line(line)
            except NmeaError as exc:
                self.fault("bad_sentences", f"bad NMEA sentence {line[:40]!r}: {exc}")
                continue
            self.counters["nmea_sentences"] += 1
            if sample is not None:
                out.append(sample)
        return out

    def _line(self, line: str) -> PositionSample | None:
        kind, f = split_sentence(line)
        if kind == "RMC" and len(f) >= 9:
            if len(f[8]) == 6 and f[8].isdigit():
                self._date = (2000 + int(f[8][4:6]), int(f[8][2:4]), int(f[8][0:2]))
            speed = _float(f[6], "speed")
            self._speed = speed * KNOT_MPS if speed is not None and f[1] == "A" else None
            self._speed_tod = _time_of_day(f[0]) if f[0] else None
        elif kind == "GST" and len(f) >= 8:
            sd_lat, sd_lon, sd_alt = (_float(v, "GST deviation") for v in f[5:8])
            h_acc = math.hypot(sd_lat, sd_lon) if sd_lat is not None and sd_lon is not None else None
            self._acc = (_time_of_day(f[0]), h_acc, sd_alt)
        elif kind == "HDT" and len(f) >= 1:
            heading = _float(f[0], "heading")
            self._heading = None if heading is None else (heading % 360.0, time.monotonic())
        elif kind == "GGA":
            return self._sample(parse_gga(f, self.geoid_separation_m))
        return None

    def _sample(self, gga: Gga) -> PositionSample:
        lon, lat, h = gga.lon, gga.lat, gga.h
        if gga.fix == FixQuality.none:
            self.note_once("no_fix", "GGA reports no fix: LEDs show NO FIX")
        else:
            self.forget("no_fix")
            if h is None:
                self.fault("no_ellipsoid_height", "GGA lacks altitude or geoid separation: no code is shown "
                           "(give --geoid-separation-m if the receiver leaves it out)")
                lon = lat = None
        acc = self._acc if self._acc is not None and abs(self._acc[0] - gga.tod) < 0.5 else None
        heading = self._heading if self._heading is not None and time.monotonic() - self._heading[1] < 0.5 else None
        speed = self._speed if self._speed_tod is not None and abs(self._speed_tod - gga.tod) < 1.5 else None
        return PositionSample(
            t=self._epoch(gga.tod), lon=lon, lat=lat, h=h, fix=gga.fix, source=self.spec,
            yaw=heading[0] if heading else None,
            h_acc_m=acc[1] if acc else None, v_acc_m=acc[2] if acc else None,
            speed_mps=speed, satellites=gga.satellites,
        )

    def _epoch(self, tod: float) -> float:
        """GGA carries only the time of day: the date comes from RMC, else from the clock (nearest day)."""
        if self._date is not None:
            return calendar.timegm((*self._date, 0, 0, 0)) + tod
        now = time.time()
        midnight = now - now % 86400
        t = midnight + tod
        return t - 86400 if t - now > 43200 else t + 86400 if now - t > 43200 else t

    def close(self) -> None:
        if self._serial is not None:
            self._serial.close()
        if self._sock is not None:
            self._sock.close()
