"""Telemetry service of the light-marker UAV (role lmuav): position source -> guard/lever arm/hover latch ->
LED controller over serial, and TargetTelemetry on ``lmuav/<vehicle>/telemetry`` at ``--rate-hz``.

    python -m services.telemetry.service --vehicle lmuav-1 --source mavlink:udpin:127.0.0.1:14550 \
        --led-port /dev/ttyUSB0
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

from lmuav.errors import UserError
from schemas import keys
from schemas.led_link import N_LEDS
from schemas.led_template import TemplateError, load_template
from schemas.messages import FixQuality
from schemas.optical_code import CodeConfig, CodeError
from services.runtime.bus import Bus, load_config
from services.runtime.service import ServiceRunner, run_main
from services.telemetry.core import LED_STATE, GuardConfig, LatchConfig, TelemetryConfig, TelemetryCore
from services.telemetry.led_driver import LedDriver, Pattern
from services.telemetry.sources import Source, open_source

log = logging.getLogger("lmuav.telemetry")

DEMO_PLAN = Path(__file__).with_name("demo_flight.json")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.telemetry.service", description=__doc__.split("\n")[0])
    p.add_argument("--config", help="Zenoh JSON5 config (default: client of the local router)")
    p.add_argument("--name", default="telemetry", help="service name in heartbeats (one per vehicle)")
    p.add_argument("--vehicle", default="lmuav-1", help="vehicle id in the key expressions")
    p.add_argument("--source", default=f"plan:{DEMO_PLAN}",
                   help="mavlink:URL, nmea:serial:DEV@BAUD, nmea:udp:HOST:PORT or plan:FILE[@RATE]")
    p.add_argument("--template", default=None, help="LED template file (default: the project's copy); gives the lever arm")
    p.add_argument("--led-port", default=None, help="serial port of the LED controller (none: no LEDs attached)")
    p.add_argument("--led-baud", type=int, default=115200)
    p.add_argument("--brightness", type=int, default=64, help="LED brightness 1..255")
    p.add_argument("--min-fix", default=FixQuality.rtk_fixed.value, choices=[f.value for f in FixQuality],
                   help="weakest fix that may show a code")
    p.add_argument("--geoid-separation-m", type=float, default=None,
                   help="use MSL height + this when the source gives no ellipsoidal height")
    p.add_argument("--hover-speed", type=float, default=LatchConfig.speed_mps, help="m/s below which the vehicle holds still")
    p.add_argument("--hover-window", type=float, default=LatchConfig.window_s, help="s of stillness before the code latches")
    p.add_argument("--hover-radius", type=float, default=LatchConfig.radius_m, help="m: spread allowed inside the window")
    p.add_argument("--release", type=float, default=LatchConfig.release_m, help="m from the latched point that ends a deployment")
    p.add_argument("--max-speed", type=float, default=GuardConfig.max_speed_mps, help="m/s: faster position changes are GNSS jumps")
    p.add_argument("--live-code", action="store_true", help="show the live code while moving (default: STANDBY)")
    p.add_argument("--digits", default="5,6,7", help="base-4 digits of lon,lat,h (observers must use the same)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="telemetry publish rate (>= 5)")
    args = p.parse_args(argv)
    if args.rate_hz < 5:
        p.error("--rate-hz must be at least 5")
    if not 1 <= args.brightness <= 255:
        p.error("--brightness must be in 1..255")
    try:
        keys.telemetry(args.vehicle)
    except ValueError as exc:
        p.error(f"--vehicle: {exc}")
    for option in ("hover_speed", "hover_window", "hover_radius", "release", "max_speed"):
        value = getattr(args, option)
        if not (math.isfinite(value) and value > 0):
            p.error(f"--{option.replace('_', '-')} {value}: must be a positive number")
    try:
        args.code = CodeConfig(digits=tuple(int(d) for d in args.digits.split(",")))  # type: ignore[arg-type]
    except (ValueError, CodeError) as exc:
        p.error(f"--digits {args.digits!r}: {exc}")
    if args.code.n_symbols != N_LEDS:
        p.error(f"--digits {args.digits!r} gives {args.code.n_symbols} symbols; the LED array has {N_LEDS}")
    return args


class TelemetryService:
    """One source, one optional LED driver, one core; ``step()`` is the service's tick."""

    def __init__(self, args: argparse.Namespace, bus: Bus) -> None:
        try:
            template = load_template(args.template)
        except TemplateError as exc:
            raise UserError(str(exc)) from exc
        if template.n_leds != args.code.n_symbols:
            raise UserError(f"template {template.name!r} has {template.n_leds} LEDs, the code needs {args.code.n_symbols}")
        self.config = TelemetryConfig(
            vehicle=args.vehicle,
            guard=GuardConfig(min_fix=FixQuality(args.min_fix), max_speed_mps=args.max_speed),
            latch=LatchConfig(args.hover_speed, args.hover_window, args.hover_radius, args.release),
            lever_arm_m=template.lever_arm_m, live_code=args.live_code, brightness=args.brightness, code=args.code,
        )
        self.bus = bus
        self.key = keys.telemetry(args.vehicle)
        self.core = TelemetryCore(self.config)
        self.source: Source = open_source(args.source, geoid_separation_m=args.geoid_separation_m)
        self.driver = LedDriver(args.led_port, args.led_baud, brightness=args.brightness).start() if args.led_port else None
        self.period = 1.0 / args.rate_hz
        self._next_publish = 0.0
        self._waiting_logged = False

    def counters(self) -> dict[str, int]:
        out = dict(self.core.counters) | dict(self.source.counters)
        if self.driver is not None:
            out |= dict(self.driver.counters)
        return out

    def step(self) -> None:
        try:
            samples = self.source.poll()
        except Exception as exc:  # a plugin bug must not stop the telemetry: the core goes stale -> NO FIX
            samples = []
            self.source.fault("poll_errors", f"source failed: {exc!r}")
        for sample in samples:
            self.core.update(sample)
        self.core.tick()
        wanted = self.core.wanted
        if self.driver is not None:
            self.driver.want(Pattern(wanted.mode, self.config.brightness, wanted.sequence))
            led_state, shown = self.driver.shown()
        else:  # no LEDs attached: report what they would show
            led_state, shown = LED_STATE[wanted.mode], wanted.sequence
        now = time.monotonic()
        if now < self._next_publish:
            return
        self._next_publish = max(self._next_publish + self.period, now)
        msg = self.core.telemetry(led_state, shown)
        if msg is None:
            if not self._waiting_logged:
                log.info("waiting for a first position from %s", self.source.spec)
                self._waiting_logged = True
            return
        self.bus.publish(self.key, msg)

    def close(self) -> None:
        if self.driver is not None:
            self.driver.stop()
        self.source.close()


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    args = parse_args(argv)
    try:
        bus = Bus(load_config(args.config), name="telemetry")
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        service = TelemetryService(args, bus)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        bus.close()
        return 2
    runner = ServiceRunner(args.name, "lmuav", bus)
    runner.extra_counters = service.counters
    runner.install_signal_handlers()
    log.info("telemetry for %s from %s, LEDs on %s", args.vehicle, args.source, args.led_port or "(none)")
    try:
        runner.run(service.step, tick_s=0.02)
    finally:
        service.close()
        bus.close()
    return 0


if __name__ == "__main__":
    run_main(main)
