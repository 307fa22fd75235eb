"""Scripted flights from a plan file (JSON), for tests and demos: ``plan:PATH`` or ``plan:PATH@RATE`` (RATE x
real time). The plan is flown as legs from an origin; GNSS noise, outages and jumps are part of the script.

    {
      "version": 1,
      "origin": {"lon": 113.9065568, "lat": 29.7940299, "h": 150.0},
      "rate_hz": 10, "fix": "rtk_fixed", "yaw_deg": 0,
      "noise_m": {"horizontal": 0.01, "vertical": 0.015}, "seed": 1,
      "legs": [
        {"hover_s": 6},
        {"to": {"e": 20, "n": 5, "u": 0}, "speed_mps": 4, "yaw_deg": 90},
        {"hover_s": 6},
        {"outage_s": 1.5},
        {"glitch": {"e": 40}, "duration_s": 0.4},
        {"to": {"lon": 113.9066, "lat": 29.7941, "h": 140}, "speed_mps": 5},
        {"hover_s": 5, "fix": "rtk_float"}
      ]
    }

``to`` is an ENU offset in metres from the origin (e, n, u) or an absolute WGS84 point, flown at up to
``speed_mps`` with ``accel_mps2`` (default 2) to speed up and brake. ``outage_s`` reports no
fix while the vehicle holds still; ``glitch`` reports the position offset by (e, n, u) metres while the true
position stays put. ``loop: true`` repeats the legs forever.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from lmuav.geometry import enu_to_geodetic, geodetic_to_enu
from schemas.messages import FixQuality
from schemas.model_files import read_model_file
from services.telemetry.sources import PositionSample, Source, SourceError, register_source


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Geo(_Strict):
    lon: float = Field(ge=-180, le=180)
    lat: float = Field(ge=-90, le=90)
    h: float


class Target(_Strict):
    e: float | None = None
    n: float | None = None
    u: float | None = None
    lon: float | None = Field(default=None, ge=-180, le=180)
    lat: float | None = Field(default=None, ge=-90, le=90)
    h: float | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> Target:
        enu = [self.e, self.n, self.u]
        geo = [self.lon, self.lat, self.h]
        if any(v is not None for v in enu) and any(v is not None for v in geo):
            raise ValueError("give either e/n/u metres or lon/lat/h, not both")
        if any(v is not None for v in geo) and any(v is None for v in geo):
            raise ValueError("an absolute point needs all of lon, lat, h")
        return self


class Noise(_Strict):
    horizontal: float = Field(default=0.01, ge=0)
    vertical: float = Field(default=0.015, ge=0)


class Leg(_Strict):
    hover_s: float | None = Field(default=None, gt=0)
    to: Target | None = None
    speed_mps: float = Field(default=3.0, gt=0)
    accel_mps2: float = Field(default=2.0, gt=0)
    """Speeding up and braking at this rate, as a flight controller does."""
    outage_s: float | None = Field(default=None, gt=0)
    glitch: Target | None = None
    duration_s: float = Field(default=0.5, gt=0)
    fix: FixQuality | None = None
    yaw_deg: float | None = None

    @model_validator(mode="after")
    def _one_action(self) -> Leg:
        actions = [a for a in ("hover_s", "to", "outage_s", "glitch") if getattr(self, a) is not None]
        if len(actions) != 1:
            raise ValueError(f"a leg needs exactly one of hover_s, to, outage_s, glitch (got {actions or 'none'})")
        if self.glitch is not None and self.glitch.lon is not None:
            raise ValueError("a glitch is an e/n/u offset in metres")
        return self


MAX_PLAN_S = 24 * 3600.0


class FlightPlan(_Strict):
    version: Literal[1] = 1
    origin: Geo
    rate_hz: float = Field(default=10.0, gt=0, le=100)
    fix: FixQuality = FixQuality.rtk_fixed
    yaw_deg: float = 0.0
    noise_m: Noise = Noise()
    seed: int = 0
    loop: bool = False
    legs: list[Leg] = Field(min_length=1)


def load_plan(path: str | Path) -> FlightPlan:
    return read_model_file(Path(path), FlightPlan, SourceError, "plan")


def _target_enu(target: Target, origin: Geo, here: np.ndarray) -> np.ndarray:
    if target.lon is not None:
        return geodetic_to_enu(target.lon, target.lat, target.h, origin.lon, origin.lat, origin.h)
    return np.array([
        here[0] if target.e is None else target.e,
        here[1] if target.n is None else target.n,
        here[2] if target.u is None else target.u,
    ])


def _trapezoid(dist: float, v_max: float, accel: float, dt: float) -> list[tuple[float, float]]:
    """(distance along, speed) every dt of a move that accelerates, cruises and brakes; ends at dist."""
    v_peak = min(v_max, float(np.sqrt(accel * dist)))
    t_ramp = v_peak / accel
    d_ramp = 0.5 * accel * t_ramp**2
    t_total = 2 * t_ramp + max(dist - 2 * d_ramp, 0.0) / v_peak if v_peak > 0 else 0.0
    out = []
    t = dt
    while t < t_total:
        if t < t_ramp:
            along, speed = 0.5 * accel * t * t, accel * t
        elif t > t_total - t_ramp:
            left = t_total - t
            along, speed = dist - 0.5 * accel * left * left, accel * left
        else:
            along, speed = d_ramp + v_peak * (t - t_ramp), v_peak
        out.append((along, speed))
        t += dt
    out.append((dist, 0.0))
    return out


def fly(plan: FlightPlan, t0: float) -> list[PositionSample]:
    """Every sample of one pass through the plan, times from ``t0``."""
    dt = 1.0 / plan.rate_hz
    rng = np.random.default_rng(plan.seed)
    here = np.zeros(3)
    yaw = plan.yaw_deg
    t = 0.0
    times, truth, reported_offset, fixes, yaws, speeds = [], [], [], [], [], []

    def emit(pos: np.ndarray, offset: np.ndarray, fix: FixQuality, speed: float) -> None:
        nonlocal t
        times.append(t)
        truth.append(pos.copy())
        reported_offset.append(offset)
        fixes.append(fix)
        yaws.append(yaw)
        speeds.append(speed)
        t += dt

    planned_s = 0.0
    for number, leg in enumerate(plan.legs):
        fix = leg.fix or plan.fix
        if leg.yaw_deg is not None:
            yaw = leg.yaw_deg % 360.0
        goal = _target_enu(leg.to, plan.origin, here) if leg.to is not None else here
        dist = float(np.linalg.norm(goal - here))
        # every sample is made up front: a mistyped duration or speed must not eat the memory
        planned_s += (dist / leg.speed_mps + leg.speed_mps / leg.accel_mps2 if leg.to is not None
                      else leg.hover_s or leg.outage_s or leg.duration_s)
        if planned_s > MAX_PLAN_S:
            raise SourceError(f"legs.{number}: the plan would last more than {MAX_PLAN_S / 3600:.0f} h")
        if leg.to is not None:
            start = here.copy()
            for along, speed in _trapezoid(dist, leg.speed_mps, leg.accel_mps2, dt):
                emit(start + (goal - start) * (along / dist if dist else 1.0), np.zeros(3), fix, speed)
            here = goal
        else:
            duration = leg.hover_s or leg.outage_s or leg.duration_s
            offset = np.zeros(3) if leg.glitch is None else _target_enu(leg.glitch, plan.origin, np.zeros(3))
            for _ in range(max(1, round(duration / dt))):
                emit(here, offset, FixQuality.none if leg.outage_s else fix, 0.0)
    truth_arr = np.array(truth)
    noise = np.column_stack([
        rng.normal(0, plan.noise_m.horizontal, (len(truth), 2)), rng.normal(0, plan.noise_m.vertical, len(truth))
    ])
    reported = truth_arr + np.array(reported_offset) + noise
    geo = enu_to_geodetic(reported, plan.origin.lon, plan.origin.lat, plan.origin.h)
    out = []
    for i, (lon, lat, h) in enumerate(geo):
        none = fixes[i] == FixQuality.none
        out.append(PositionSample(
            t=t0 + times[i], lon=None if none else float(lon), lat=None if none else float(lat),
            h=None if none else float(h), fix=fixes[i], source="plan", yaw=yaws[i], pitch=0.0, roll=0.0,
            h_acc_m=None if none else plan.noise_m.horizontal * 1.4142, v_acc_m=None if none else plan.noise_m.vertical,
            speed_mps=speeds[i], satellites=None if none else 24,
        ))
    return out


@register_source("plan")
class PlanSource(Source):
    """Plays a plan in real time (or ``@RATE`` times faster) against the wall clock."""

    def __init__(self, spec: str, arg: str, **_: object) -> None:
        super().__init__(spec)
        path, sep, rate = arg.rpartition("@")
        if not sep:
            path, rate = arg, "1"
        try:
            self.rate = float(rate)
        except ValueError as exc:
            raise SourceError(f"{spec}: playback rate {rate!r} is not a number") from exc
        if not self.rate > 0:
            raise SourceError(f"{spec}: playback rate must be positive")
        self.plan = load_plan(path)
        self._start = time.time()
        try:
            self._samples = fly(self.plan, self._start)
        except SourceError as exc:
            raise SourceError(f"{path}: {exc}") from exc
        self._period = self._samples[-1].t - self._start + 1.0 / self.plan.rate_hz
        self._next = 0
        self._pass = 0

    def poll(self) -> list[PositionSample]:
        now = self._start + (time.time() - self._start) * self.rate
        out = []
        while True:
            if self._next >= len(self._samples):
                if not self.plan.loop:
                    return out
                self._next, self._pass = 0, self._pass + 1
            sample = self._samples[self._next]
            offset = self._pass * self._period
            if sample.t + offset > now:
                return out
            out.append(sample if not offset else _shifted(sample, offset))
            self._next += 1


def _shifted(sample: PositionSample, dt: float) -> PositionSample:
    return replace(sample, t=sample.t + dt)
