"""What the LMUAV shows and sends, from its position samples: GNSS guard, lever arm, hover latch.

Nothing here knows the bus or the serial port (service.py wires it). The rules that keep a wrong code off
the LEDs:

* a position is used only with a fix at least ``min_fix`` and while samples keep coming (``stale_s``);
* a position the vehicle cannot have reached (faster than ``max_speed_mps`` or accelerating harder than
  ``max_accel_mps2``) is refused; a displaced position that persists for ``jump_hold_s`` is taken as the
  new truth, until then the LEDs show NO FIX;
* the code shows the LED array origin (antenna + lever arm turned by the attitude); without attitude a
  non-zero lever arm cannot be applied, so no code is shown;
* while the vehicle holds still for ``window_s`` (speed below ``speed_mps``, every sample within
  ``radius_m`` of the window mean) the code is latched to the window mean and a new deployment id is
  given; it stays fixed until the vehicle leaves the latched point by ``release_m``. While moving the
  LEDs show STANDBY (no code) unless ``live_code`` is set.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from lmuav.geometry import body_to_enu, enu_to_geodetic, geodetic_to_enu
from schemas.led_link import Mode
from schemas.messages import FixQuality, TargetTelemetry
from schemas.optical_code import DEFAULT_CODE, CodeConfig, CodeError, encode_position
from services.telemetry.sources import PositionSample, fix_at_least

log = logging.getLogger("lmuav.telemetry")

LED_STATE = {Mode.CODE: "code", Mode.NO_FIX: "no_fix", Mode.STANDBY: "standby", Mode.OFF: "off",
             Mode.LINK_LOST: "link_lost", Mode.BOOT: "off"}


@dataclass(frozen=True)
class LatchConfig:
    speed_mps: float = 0.15
    window_s: float = 2.0
    radius_m: float = 0.25
    release_m: float = 0.5
    release_speed_mps: float = 0.5
    """A reported speed above this ends the hover at once, before the vehicle has gone release_m."""


@dataclass(frozen=True)
class GuardConfig:
    min_fix: FixQuality = FixQuality.rtk_fixed
    stale_s: float = 1.0
    max_speed_mps: float = 20.0
    max_accel_mps2: float = 10.0
    jump_margin_m: float = 1.0
    jump_hold_s: float = 1.0


@dataclass(frozen=True)
class TelemetryConfig:
    vehicle: str
    guard: GuardConfig = GuardConfig()
    latch: LatchConfig = LatchConfig()
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Body frame (x right, y forward, z up) from the GNSS antenna to the LED array origin."""
    live_code: bool = False
    brightness: int = 64
    code: CodeConfig = DEFAULT_CODE


class HoverLatch:
    """Latches one position per hover; positions are ENU metres in one local frame."""

    def __init__(self, config: LatchConfig) -> None:
        self.config = config
        self.window: deque[tuple[float, np.ndarray, float | None]] = deque()
        self.mean: np.ndarray | None = None

    @property
    def latched(self) -> bool:
        return self.mean is not None

    def release(self) -> bool:
        """Drop the latch and the window; True if a latch was held."""
        held = self.latched
        self.mean = None
        self.window.clear()
        return held

    def update(self, t: float, p: np.ndarray, speed: float | None) -> str:
        """Feed one position; returns "latched", "released" or ""."""
        cfg = self.config
        if self.mean is not None:
            fast = speed is not None and speed > cfg.release_speed_mps
            if fast or np.linalg.norm(p - self.mean) > cfg.release_m:
                self.release()
                self.window.append((t, p, speed))
                return "released"
            return ""
        self.window.append((t, p, speed))
        while self.window and t - self.window[0][0] > cfg.window_s:
            self.window.popleft()
        t0, p0, _ = self.window[0]
        if t - t0 < cfg.window_s * 0.95:
            return ""
        pts = np.array([w[1] for w in self.window])
        mean = pts.mean(axis=0)
        drift_speed = float(np.linalg.norm(p - p0)) / max(t - t0, 1e-3)
        reported = [w[2] for w in self.window if w[2] is not None]
        still = (
            drift_speed < cfg.speed_mps
            and (not reported or max(reported) < cfg.speed_mps)
            and float(np.linalg.norm(pts - mean, axis=1).max()) <= cfg.radius_m
        )
        if still:
            self.mean = mean
            return "latched"
        return ""


@dataclass
class _Candidate:
    start_t: float
    last_t: float
    p: np.ndarray


class GnssGuard:
    """Refuses positions the vehicle cannot have reached; accepts a displaced position once it has persisted.

    Each position is predicted from the last accepted one and the velocity of the accepted track; it may
    deviate by ``jump_margin_m`` plus what ``max_accel_mps2`` allows in the elapsed time, and never imply
    more than ``max_speed_mps``.
    """

    def __init__(self, config: GuardConfig) -> None:
        self.config = config
        self.anchor: tuple[float, np.ndarray] | None = None
        self.velocity = np.zeros(3)
        self.candidate: _Candidate | None = None

    def _reachable(self, t: float, p: np.ndarray, t_a: float, p_a: np.ndarray, v: np.ndarray) -> bool:
        cfg = self.config
        dt = max(t - t_a, 0.0)
        error = float(np.linalg.norm(p - (p_a + v * dt)))
        too_fast = float(np.linalg.norm(p - p_a)) > cfg.max_speed_mps * dt + cfg.jump_margin_m
        return not too_fast and error <= cfg.jump_margin_m + 0.5 * cfg.max_accel_mps2 * dt * dt

    def check(self, t: float, p: np.ndarray) -> tuple[bool, float]:
        """(accepted, distance in metres from the last accepted position)."""
        if self.anchor is None:
            self.anchor = (t, p)
            return True, 0.0
        t_a, p_a = self.anchor
        dist = float(np.linalg.norm(p - p_a))
        if self._reachable(t, p, t_a, p_a, self.velocity):
            if t > t_a:
                self.velocity = 0.5 * self.velocity + 0.5 * (p - p_a) / (t - t_a)
            self.anchor, self.candidate = (t, p), None
            return True, dist
        c = self.candidate
        if c is not None and self._reachable(t, p, c.last_t, c.p, np.zeros(3)):
            c.last_t, c.p = t, p
            if t - c.start_t >= self.config.jump_hold_s:
                log.warning("GNSS position shifted by %.1f m and held for %.1f s: accepted after the jump",
                            dist, t - c.start_t)
                self.anchor, self.candidate, self.velocity = (t, p), None, np.zeros(3)
                return True, dist
        else:
            self.candidate = _Candidate(t, t, p)
        return False, dist


@dataclass
class Wanted:
    """What the LEDs should show, and the array-origin position a code encodes."""

    mode: Mode
    sequence: str | None = None
    position: tuple[float, float, float] | None = None


@dataclass
class TelemetryCore:
    config: TelemetryConfig
    counters: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self.guard = GnssGuard(self.config.guard)
        self.latch = HoverLatch(self.config.latch)
        self.origin: tuple[float, float, float] | None = None
        self.last: PositionSample | None = None
        self.last_good: PositionSample | None = None
        self.last_seen = -math.inf
        self.reason = "waiting for a first position"
        self.deployment_id: str | None = None
        self.deployments = 0
        self.wanted = Wanted(Mode.NO_FIX)
        self._live: Wanted | None = None
        self._logged_reason = ""
        self._lever = np.asarray(self.config.lever_arm_m, float)

    # --- inputs -------------------------------------------------------------------------------------------
    def update(self, sample: PositionSample, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self.last, self.last_seen = sample, now
        self.counters["samples"] += 1
        if not sample.has_position:
            self._unusable("no fix" if sample.fix == FixQuality.none else "no ellipsoidal height")
            return
        if not fix_at_least(sample.fix, self.config.guard.min_fix):
            self._unusable(f"fix {sample.fix.value} is below the required {self.config.guard.min_fix.value}")
            return
        if self.origin is None:
            self.origin = (sample.lon, sample.lat, sample.h)  # type: ignore[assignment]
        antenna = geodetic_to_enu(sample.lon, sample.lat, sample.h, *self.origin)
        accepted, dist = self.guard.check(sample.t, antenna)
        if not accepted:
            self.counters["jumps_refused"] += 1
            self._unusable(f"GNSS jump of {dist:.1f} m refused (waiting {self.config.guard.jump_hold_s:.1f} s "
                           "for the position to settle)", reason="jump")
            return
        self.last_good = sample
        if np.any(self._lever):
            if sample.yaw is None:
                self._unusable("the lever arm needs the heading and the source gives none")
                return
            antenna = antenna + body_to_enu(
                self._lever[:2], sample.yaw, self._lever[2], sample.pitch or 0.0, sample.roll or 0.0
            )[0]
        event = self.latch.update(sample.t, antenna, sample.speed_mps)
        if event == "latched":
            self.deployments += 1
            self.deployment_id = f"{self.config.vehicle}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(sample.t))}-{self.deployments}"
            self.counters["deployments"] += 1
            log.info("hovering: code latched for deployment %s", self.deployment_id)
        elif event == "released":
            log.info("moving: deployment %s ended", self.deployment_id)
            self.deployment_id = None
        self._decide(antenna)

    def tick(self, now: float | None = None) -> None:
        """Time passing without samples: a silent source makes the LEDs show NO FIX."""
        now = time.monotonic() if now is None else now
        silent = self.last is not None and now - self.last_seen > self.config.guard.stale_s
        if silent and self.reason != "stale":
            self.counters["stale"] += 1
            self._unusable(f"no position for {self.config.guard.stale_s:.1f} s", reason="stale")

    # --- decisions ----------------------------------------------------------------------------------------
    def _unusable(self, why: str, reason: str | None = None) -> None:
        if self.latch.release():
            log.info("deployment %s ended: %s", self.deployment_id, why)
        self.deployment_id = None
        self._set(Wanted(Mode.NO_FIX), reason or why, why)

    def _decide(self, array_enu: np.ndarray) -> None:
        enu = self.latch.mean if self.latch.latched else array_enu
        if not self.latch.latched and not self.config.live_code:
            self._set(Wanted(Mode.STANDBY), "moving",
                      f"no hover latched: no code until the vehicle holds still for {self.config.latch.window_s:.1f} s")
            return
        lon, lat, h = (float(v) for v in enu_to_geodetic(enu, *self.origin))  # type: ignore[misc]
        try:
            sequence = encode_position(lon, lat, h, self.config.code)
        except CodeError as exc:
            self.counters["code_errors"] += 1
            self._set(Wanted(Mode.NO_FIX), "code error", f"cannot encode the position: {exc}")
            return
        self._set(Wanted(Mode.CODE, sequence, (lon, lat, h)), "ok", "showing the code")

    def _set(self, wanted: Wanted, reason: str, message: str) -> None:
        self.wanted, self.reason = wanted, reason
        if reason != self._logged_reason:
            self._logged_reason = reason
            level = logging.INFO if wanted.mode in (Mode.CODE, Mode.STANDBY) else logging.WARNING
            log.log(level, "LEDs %s: %s", LED_STATE[wanted.mode].upper().replace("_", " "), message)

    # --- output -------------------------------------------------------------------------------------------
    def telemetry(self, led_state: str, shown_sequence: str | None) -> TargetTelemetry | None:
        """The link message; None before the first position. ``shown_sequence`` is what the LEDs confirm."""
        good, last = self.last_good, self.last
        if good is None or last is None:
            return None
        stale = self.reason == "stale"
        shown = shown_sequence is not None and shown_sequence == self.wanted.sequence
        pos = self.wanted.position if shown else None
        return TargetTelemetry(
            vehicle=self.config.vehicle, t=last.t, lon=good.lon, lat=good.lat, h=good.h,  # type: ignore[arg-type]
            yaw=good.yaw, pitch=good.pitch, roll=good.roll,
            fix=FixQuality.none if stale else last.fix,
            h_acc_m=good.h_acc_m, v_acc_m=good.v_acc_m, speed_mps=good.speed_mps, satellites=last.satellites,
            source=last.source, deployment_id=self.deployment_id, latched=self.latch.latched,
            shown_sequence=shown_sequence if shown else None,
            shown_lon=pos[0] if pos else None, shown_lat=pos[1] if pos else None, shown_h=pos[2] if pos else None,
            led_state=led_state,  # type: ignore[arg-type]
        )
