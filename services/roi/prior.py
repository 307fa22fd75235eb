"""The prior for a photo: the target's telemetry record nearest in time (paper, section 2.3).

A record too far from the photo time is no prior at all: the target moves, and a stale position
would put the ROI in the wrong place. ``max_gap_s`` says how far is too far.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from schemas.dataset import TelemetryRecord
from schemas.messages import TargetTelemetry

DEFAULT_MAX_GAP_S = 1.0
"""Telemetry arrives at 5-10 Hz; a gap over 1 s means the link dropped and the prior is stale."""
DEFAULT_CATCH_UP_S = 0.5
"""How long a photo waits for its vehicle's telemetry to reach the photo's time: Zenoh delivers samples
of different keys on their own paths, so a photo may overtake the telemetry sent before it."""


class Timed(Protocol):
    t: float
    vehicle: str


R = TypeVar("R", bound=Timed)


@dataclass(frozen=True)
class PriorChoice(Generic[R]):
    """The chosen record (None when there is none usable), its time gap and why it was refused."""

    record: R | None
    gap_s: float | None
    reason: str | None = None


def select_prior(telemetry_records: Iterable[R], t: float, vehicle: str, max_gap_s: float = DEFAULT_MAX_GAP_S) -> PriorChoice[R]:
    """The record of ``vehicle`` nearest in time to ``t``; refused when more than ``max_gap_s`` away."""
    best: R | None = None
    best_gap = float("inf")
    for rec in telemetry_records:
        if rec.vehicle != vehicle:
            continue
        gap = abs(rec.t - t)
        if gap < best_gap:
            best, best_gap = rec, gap
    return _judge(best, best_gap, vehicle, max_gap_s)


def _judge(best: R | None, gap: float, vehicle: str, max_gap_s: float) -> PriorChoice[R]:
    if best is None:
        return PriorChoice(None, None, f"no telemetry from {vehicle}")
    if gap > max_gap_s:
        return PriorChoice(None, gap, f"nearest telemetry from {vehicle} is {gap:.2f} s from the photo (max {max_gap_s:g} s)")
    return PriorChoice(best, gap)


class TelemetryHistory:
    """Recent telemetry per vehicle, kept sorted by time, for services that see records one by one."""

    def __init__(self, keep_s: float = 120.0) -> None:
        self.keep_s = keep_s
        self._times: dict[str, list[float]] = {}
        self._records: dict[str, list[TargetTelemetry]] = {}
        self._lock = threading.Condition()

    def add(self, record: TargetTelemetry) -> None:
        with self._lock:
            times = self._times.setdefault(record.vehicle, [])
            records = self._records.setdefault(record.vehicle, [])
            i = bisect.bisect_right(times, record.t)
            times.insert(i, record.t)
            records.insert(i, record)
            cut = bisect.bisect_left(times, times[-1] - self.keep_s)
            if cut:
                del times[:cut], records[:cut]
            self._lock.notify_all()

    def vehicles(self) -> list[str]:
        with self._lock:
            return sorted(self._times)

    def nearest(
        self, t: float, vehicle: str, max_gap_s: float = DEFAULT_MAX_GAP_S, catch_up_s: float = 0.0
    ) -> PriorChoice[TargetTelemetry]:
        """The record nearest to ``t``; first waits up to ``catch_up_s`` for a record at or after ``t``, since the
        nearest one cannot be known before the next one is in (and a replay's burst may still be arriving)."""
        with self._lock:
            self._lock.wait_for(lambda: bool(self._times.get(vehicle)) and self._times[vehicle][-1] >= t, catch_up_s)
            times = self._times.get(vehicle, [])
            records = self._records.get(vehicle, [])
            i = bisect.bisect_left(times, t)
            candidates = [j for j in (i - 1, i) if 0 <= j < len(times)]
            if not candidates:
                return _judge(None, float("inf"), vehicle, max_gap_s)
            j = min(candidates, key=lambda k: abs(times[k] - t))
            return _judge(records[j], abs(times[j] - t), vehicle, max_gap_s)


def telemetry_from_record(record: TelemetryRecord) -> TargetTelemetry:
    """A dataset telemetry line as the bus message the link would have carried."""
    return TargetTelemetry(vehicle=record.vehicle, t=record.t, lon=record.lon, lat=record.lat, h=record.h, yaw=record.yaw, source="dataset")
