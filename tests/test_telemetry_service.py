"""The telemetry service as an OS process: a scripted flight in, TargetTelemetry on the bus at >= 5 Hz and
the firmware (simavr, behind a pty) showing exactly the code the telemetry reports."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from firmware_sim import PtyFirmware

from schemas import keys
from schemas.led_link import Mode, pattern_grb
from schemas.messages import Heartbeat, TargetTelemetry
from schemas.optical_code import recover_position, symbols_of
from services.runtime.bus import Bus

PLAN = {
    "version": 1, "origin": {"lon": 113.9065568, "lat": 29.7940299, "h": 150.0}, "rate_hz": 10, "seed": 5,
    "legs": [{"hover_s": 4}, {"to": {"e": 6, "n": 0, "u": 0}, "speed_mps": 3}, {"hover_s": 30}],
}


class Collector:
    def __init__(self, bus: Bus, vehicle: str) -> None:
        self.telemetry: list[tuple[float, TargetTelemetry]] = []
        self.heartbeats: list[Heartbeat] = []
        self.lock = threading.Lock()
        self._seen = 0
        bus.subscribe(keys.telemetry(vehicle), self._on_telemetry)
        bus.subscribe(keys.heartbeat(f"telemetry-{vehicle}"), lambda _k, m: self.heartbeats.append(m))
        # the service runs as --name telemetry-<vehicle>, as one per vehicle would

    def _on_telemetry(self, _key: str, msg: TargetTelemetry) -> None:
        with self.lock:
            self.telemetry.append((time.monotonic(), msg))

    def wait(self, cond, timeout: float = 15.0) -> TargetTelemetry:
        """The first message after the previous wait's match that satisfies ``cond``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                for i in range(self._seen, len(self.telemetry)):
                    if cond(self.telemetry[i][1]):
                        self._seen = i + 1
                        return self.telemetry[i][1]
            time.sleep(0.05)
        raise AssertionError(f"no telemetry matched within {timeout} s; last: {self.telemetry[-1:]}")


def _start(tmp_path: Path, vehicle: str, led_port: str) -> subprocess.Popen:
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(PLAN))
    return subprocess.Popen(
        [sys.executable, "-m", "services.telemetry.service", "--vehicle", vehicle, "--name", f"telemetry-{vehicle}",
         "--source", f"plan:{plan}@2",
         "--led-port", led_port, "--brightness", "40", "--hover-window", "1.5"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def _stop(proc: subprocess.Popen) -> str:
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=10)
    assert time.monotonic() - t0 < 2.5, "the service must exit within 2 s of SIGTERM"
    assert proc.returncode == 0, out
    return out


def test_service_publishes_and_the_leds_show_the_reported_code(router: str, tmp_path: Path) -> None:
    fw = PtyFirmware()
    proc = _start(tmp_path, "lmuav-t", fw.path)
    try:
        with Bus() as bus:
            got = Collector(bus, "lmuav-t")
            first = got.wait(lambda m: m.led_state == "code" and m.shown_sequence is not None)
            assert first.latched and first.deployment_id
            moving = got.wait(lambda m: m.deployment_id is None)
            assert moving.shown_sequence is None and not moving.latched
            second = got.wait(lambda m: m.led_state == "code" and m.deployment_id not in (None, first.deployment_id))
            time.sleep(1.0)
            with got.lock:
                stamps = [t for t, _ in got.telemetry]
                msgs = [m for _, m in got.telemetry]
            assert got.heartbeats and got.heartbeats[-1].counters["samples"] > 50
        out = _stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
        fw.stop()
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert rate >= 5.0, rate
    assert max(b - a for a, b in zip(stamps, stamps[1:], strict=False)) < 0.5
    # the telemetry prior recovers the shown code's position
    rec = recover_position(second.shown_sequence, second.lon, second.lat, second.h)
    assert abs(rec.lon - second.shown_lon) < 1e-7 and abs(rec.h - second.shown_h) < 0.01
    # the LEDs end on the second code, and every code they ever showed is one the telemetry reported
    assert fw.leds[-1].grb == pattern_grb(Mode.CODE, 40, symbols_of(second.shown_sequence))
    reported = {m.shown_sequence for m in msgs if m.shown_sequence}
    codes = {tuple(pattern_grb(Mode.CODE, 40, symbols_of(s))) for s in reported}
    not_codes = [pattern_grb(m, 40) for m in (Mode.OFF, Mode.NO_FIX, Mode.STANDBY, Mode.LINK_LOST)]
    for frame in fw.leds:
        assert tuple(frame.grb) in codes or frame.grb in not_codes, frame
    assert "hovering: code latched" in out


def test_service_without_its_led_controller_claims_no_code(router: str, tmp_path: Path) -> None:
    proc = _start(tmp_path, "lmuav-u", str(tmp_path / "ttyUSB-unplugged"))
    try:
        with Bus() as bus:
            got = Collector(bus, "lmuav-u")
            latched = got.wait(lambda m: m.latched)
            time.sleep(0.5)
            assert latched.led_state == "link_lost" and latched.shown_sequence is None
        out = _stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "LED link down" in out and out.count("LED link down") == 1


def test_service_bad_source_is_one_line_error(router: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "services.telemetry.service", "--source", "gps:/dev/ttyUSB0"],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("error: source 'gps:/dev/ttyUSB0': unknown kind 'gps'")


def test_service_bad_vehicle_id_or_hover_setting_is_a_usage_error_not_a_traceback(capsys) -> None:
    import pytest

    from services.telemetry.service import parse_args

    for argv, words in ((["--vehicle", "a/b"], "--vehicle: vehicle id 'a/b' may hold only"),
                        (["--hover-window", "-1"], "--hover-window -1.0: must be a positive number"),
                        (["--release", "nan"], "--release nan: must be a positive number")):
        with pytest.raises(SystemExit) as exit_info:
            parse_args(argv)
        assert exit_info.value.code == 2
        assert words in capsys.readouterr().err.strip().splitlines()[-1]
    assert parse_args([]).hover_window == 2.0
