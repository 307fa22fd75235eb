"""Zenoh key expressions. Vehicle and service ids are parameters so several UAVs share one bus.

Every key starts with its host role (``lmuav``, ``observer``, ``ground``, ``system``), the
second chunk is the vehicle, station or service id. ``TOPICS`` maps each key pattern to the
message it carries; the recorder and replay use it to find a key's schema.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from schemas.base import Message
from schemas.messages import (
    CameraFrame,
    ControlPoint,
    DecodeResult,
    GcpObservation,
    Heartbeat,
    LandingTarget,
    LogLine,
    NodeMatches,
    RoiResult,
    TargetTelemetry,
)

_ID = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _id(value: str, what: str) -> str:
    if not _ID.match(value):
        raise ValueError(f"{what} id {value!r} may hold only letters, digits, '_', '.' and '-'")
    return value


def telemetry(vehicle: str) -> str:
    """Target UAV telemetry (the communication link)."""
    return f"lmuav/{_id(vehicle, 'vehicle')}/telemetry"


def landing_frame(vehicle: str) -> str:
    """The target UAV's downward camera."""
    return f"lmuav/{_id(vehicle, 'vehicle')}/landing/frame"


def landing_target(vehicle: str) -> str:
    return f"lmuav/{_id(vehicle, 'vehicle')}/landing/target"


def frame(observer: str) -> str:
    """Observer camera frames with pose."""
    return f"observer/{_id(observer, 'observer')}/frame"


def roi(observer: str) -> str:
    return f"observer/{_id(observer, 'observer')}/roi"


def matches(observer: str) -> str:
    return f"observer/{_id(observer, 'observer')}/matches"


def decode(observer: str) -> str:
    return f"observer/{_id(observer, 'observer')}/decode"


def gcp_observation(station: str) -> str:
    return f"ground/{_id(station, 'station')}/gcp/observation"


def gcp_confirmed(station: str) -> str:
    return f"ground/{_id(station, 'station')}/gcp/confirmed"


def heartbeat(service: str) -> str:
    return f"system/{_id(service, 'service')}/heartbeat"


def log(service: str) -> str:
    return f"system/{_id(service, 'service')}/log"


@dataclass(frozen=True)
class Topic:
    pattern: str
    """Zenoh key expression matching every key of this topic."""
    message: type[Message]


TOPICS: tuple[Topic, ...] = (
    Topic("lmuav/*/telemetry", TargetTelemetry),
    Topic("lmuav/*/landing/frame", CameraFrame),
    Topic("lmuav/*/landing/target", LandingTarget),
    Topic("observer/*/frame", CameraFrame),
    Topic("observer/*/roi", RoiResult),
    Topic("observer/*/matches", NodeMatches),
    Topic("observer/*/decode", DecodeResult),
    Topic("ground/*/gcp/observation", GcpObservation),
    Topic("ground/*/gcp/confirmed", ControlPoint),
    Topic("system/*/heartbeat", Heartbeat),
    Topic("system/*/log", LogLine),
)


def message_for_key(key: str) -> type[Message] | None:
    """The message type a concrete key carries, or None for a key outside the project's topics."""
    parts = key.split("/")
    for topic in TOPICS:
        pat = topic.pattern.split("/")
        if len(pat) == len(parts) and all(p == "*" or p == k for p, k in zip(pat, parts, strict=True)):
            return topic.message
    return None
