"""Position sources as plugins: each turns one kind of input into ``PositionSample``s.

A source is named by a spec ``KIND:ARGUMENT``:

* ``mavlink:udpin:127.0.0.1:14550`` / ``mavlink:tcp:127.0.0.1:5760`` / ``mavlink:/dev/ttyACM0@57600``:
  a flight controller (any connection string pymavlink's mavutil takes, ``@BAUD`` for serial)
* ``nmea:serial:/dev/ttyUSB0@115200`` / ``nmea:udp:127.0.0.1:10110``: a GNSS receiver's NMEA 0183
* ``plan:flights/demo.json``: a scripted flight (services/telemetry/plan.py)

More kinds register with ``@register_source("kind")``. Sources never block: ``poll()`` returns what
arrived since the last call. Bad input is counted in ``counters`` and logged once per kind of fault.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from lmuav.errors import UserError
from schemas.messages import FixQuality

log = logging.getLogger("lmuav.telemetry.source")

FIX_ORDER = list(FixQuality)


def fix_at_least(fix: FixQuality, minimum: FixQuality) -> bool:
    return FIX_ORDER.index(fix) >= FIX_ORDER.index(minimum)


@dataclass(frozen=True)
class PositionSample:
    """One position epoch of the GNSS antenna (WGS84, ellipsoidal height), with what the source knows besides."""

    t: float
    """GNSS time, seconds since the Unix epoch."""
    lon: float | None
    lat: float | None
    h: float | None
    """None while the source has no usable position (no fix, no ellipsoidal height)."""
    fix: FixQuality
    source: str
    yaw: float | None = None
    pitch: float | None = None
    roll: float | None = None
    h_acc_m: float | None = None
    v_acc_m: float | None = None
    speed_mps: float | None = None
    satellites: int | None = None

    @property
    def has_position(self) -> bool:
        return self.lon is not None and self.lat is not None and self.h is not None


class SourceError(UserError):
    """A source spec or device that cannot be used."""


class Source:
    """Base of every source plugin."""

    kind = ""

    def __init__(self, spec: str) -> None:
        self.spec = spec
        self.counters: Counter[str] = Counter()
        self._logged: set[str] = set()

    def poll(self) -> list[PositionSample]:
        raise NotImplementedError

    def close(self) -> None:
        """Release the device or socket."""

    def fault(self, what: str, detail: str) -> None:
        """Count a bad input and log it the first time this kind of fault happens."""
        self.counters[f"{self.kind}_{what}"] += 1
        if what not in self._logged:
            self._logged.add(what)
            log.warning("%s: %s (further ones are counted, not logged)", self.spec, detail)

    def note_once(self, what: str, message: str) -> None:
        if what not in self._logged:
            self._logged.add(what)
            log.warning("%s: %s", self.spec, message)

    def forget(self, what: str) -> None:
        """Let a fault be logged again (it cleared and may come back)."""
        self._logged.discard(what)


SOURCES: dict[str, Callable[..., Source]] = {}


def register_source(kind: str) -> Callable[[type[Source]], type[Source]]:
    def deco(cls: type[Source]) -> type[Source]:
        cls.kind = kind
        SOURCES[kind] = cls
        return cls

    return deco


def open_source(spec: str, **options: object) -> Source:
    """The source for ``KIND:ARGUMENT`` (options are passed to the plugin)."""
    # the plugins register themselves on import
    from services.telemetry import mavlink_source, nmea_source, plan  # noqa: F401

    kind, sep, arg = spec.partition(":")
    if not sep or not arg:
        raise SourceError(f"source {spec!r}: expected KIND:ARGUMENT, kinds: {', '.join(sorted(SOURCES))}")
    if kind not in SOURCES:
        raise SourceError(f"source {spec!r}: unknown kind {kind!r}, known: {', '.join(sorted(SOURCES))}")
    return SOURCES[kind](spec, arg, **options)


def split_baud(arg: str, default: int) -> tuple[str, int]:
    """``/dev/ttyUSB0@115200`` -> ("/dev/ttyUSB0", 115200)."""
    path, sep, baud = arg.rpartition("@")
    if not sep:
        return arg, default
    try:
        return path, int(baud)
    except ValueError as exc:
        raise SourceError(f"{arg!r}: baud rate {baud!r} is not a number") from exc
