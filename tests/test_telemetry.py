"""Telemetry core on scripted flights: hover latch with GNSS noise, jumps, outages, fix levels, lever arm."""

from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path

import numpy as np
import pytest

from lmuav.geometry import geodetic_to_enu
from schemas.led_link import Mode
from schemas.led_template import load_template
from schemas.messages import FixQuality
from schemas.optical_code import encode_position, recover_position
from services.telemetry.core import GuardConfig, TelemetryConfig, TelemetryCore
from services.telemetry.plan import fly, load_plan
from services.telemetry.sources import SourceError, open_source

ORIGIN = {"lon": 113.9065568, "lat": 29.7940299, "h": 150.0}


def _plan(tmp_path: Path, legs: list[dict], **extra) -> Path:
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"version": 1, "origin": ORIGIN, "rate_hz": 10, "seed": 3, "legs": legs, **extra}))
    return path


def _fly(path: Path, config: TelemetryConfig | None = None):
    """Run the core over every sample (monotonic time = plan time); one record per sample."""
    core = TelemetryCore(config or TelemetryConfig(vehicle="lmuav-1"))
    samples = fly(load_plan(path), 1.7e9)
    records = []
    for s in samples:
        core.update(s, now=s.t - 1.7e9)
        w = core.wanted
        records.append((s, w.mode, w.sequence, w.position, core.deployment_id))
    return core, records


def _enu(p) -> np.ndarray:
    return geodetic_to_enu(p[0], p[1], p[2], ORIGIN["lon"], ORIGIN["lat"], ORIGIN["h"])


def test_hover_latch_one_code_per_hover_with_gnss_noise(tmp_path: Path) -> None:
    path = _plan(tmp_path, [
        {"hover_s": 6},
        {"to": {"e": 30, "n": -10, "u": 5}, "speed_mps": 8, "accel_mps2": 4},
        {"hover_s": 6},
        {"to": {"e": 0, "n": 20, "u": 0}, "speed_mps": 5},
        {"hover_s": 6},
    ], noise_m={"horizontal": 0.02, "vertical": 0.03})
    core, records = _fly(path)
    hovers = [np.zeros(3), np.array([30.0, -10, 5]), np.array([0.0, 20, 0])]
    deployments: dict[str, set[str]] = {}
    for _, mode, seq, pos, dep in records:
        if mode == Mode.CODE:
            assert dep is not None and seq == encode_position(*pos)
            deployments.setdefault(dep, set()).add(seq)
        else:
            assert mode == Mode.STANDBY and seq is None and dep is None
    assert len(deployments) == 3  # three hovers, three deployments, one code each
    assert all(len(codes) == 1 for codes in deployments.values())
    for dep, truth in zip(deployments, hovers, strict=True):
        pos = next(p for _, m, _, p, d in records if d == dep)
        assert np.linalg.norm(_enu(pos) - truth) < 0.05  # the window mean beats the 2-3 cm noise
    # the code latches within window_s (+ a sample) of the hover start and not before
    first_code = next(i for i, r in enumerate(records) if r[1] == Mode.CODE)
    assert 19 <= first_code <= 22
    assert core.counters["deployments"] == 3
    assert core.counters["jumps_refused"] == 0  # speeding up and braking at 2 m/s² is no GNSS jump


def test_latched_code_recovers_the_hover_point_with_the_telemetry_prior(tmp_path: Path) -> None:
    core, records = _fly(_plan(tmp_path, [{"hover_s": 4}]))
    msg = core.telemetry("code", core.wanted.sequence)
    assert msg is not None and msg.latched and msg.led_state == "code"
    assert msg.shown_sequence == core.wanted.sequence
    rec = recover_position(msg.shown_sequence, msg.lon, msg.lat, msg.h)
    assert rec.lon == pytest.approx(msg.shown_lon, abs=0.6e-7)  # within half a quantum
    assert rec.lat == pytest.approx(msg.shown_lat, abs=0.6e-7)
    assert rec.h == pytest.approx(msg.shown_h, abs=0.006)
    # a code the LEDs have not confirmed is never reported as shown
    other = core.telemetry("code", "0" * 19)
    assert other.shown_sequence is None and other.shown_lon is None


def test_gnss_jump_shows_no_fix_and_never_a_wrong_code(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="lmuav.telemetry")
    path = _plan(tmp_path, [
        {"hover_s": 4},
        {"glitch": {"e": 35, "n": 3}, "duration_s": 0.5},  # a short multipath jump
        {"hover_s": 4},
        {"glitch": {"e": 12}, "duration_s": 0.8},
        {"hover_s": 4},
    ], noise_m={"horizontal": 0.01, "vertical": 0.01})
    core, records = _fly(path)
    modes = [m for _, m, *_ in records]
    assert modes[40:45] == [Mode.NO_FIX] * 5
    assert modes[85:93] == [Mode.NO_FIX] * 8
    assert core.counters["jumps_refused"] == 5 + 8
    deps = []
    for s, mode, _seq, pos, dep in records:
        if mode == Mode.CODE:
            # the code always shows where the vehicle truly is (the hover point at the origin)
            assert np.linalg.norm(_enu(pos)) < 0.05, (s.t, pos)
            deps.append(dep)
    assert len(set(deps)) == 3  # each jump ended a deployment; the hover after it is a new one
    msgs = [r.getMessage() for r in caplog.records]
    assert any(re.search(r"LEDs NO FIX: GNSS jump of 35\.\d m refused", m) for m in msgs)
    assert sum("LEDs NO FIX" in m for m in msgs) == 2


def test_a_lasting_shift_is_accepted_after_the_hold_time(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """An RTK re-fix that moves the solution for good must not leave the LEDs stuck on NO FIX."""
    caplog.set_level(logging.INFO, logger="lmuav.telemetry")
    path = _plan(tmp_path, [{"hover_s": 3}, {"glitch": {"n": 8}, "duration_s": 5.0}])
    core, records = _fly(path)
    modes = [m for _, m, *_ in records]
    assert modes[30:40] == [Mode.NO_FIX] * 10  # jump_hold_s of refusals
    assert Mode.CODE in modes[60:]  # then a fresh hover window at the new position latches
    assert np.linalg.norm(_enu(records[-1][3]) - [0, 8, 0]) < 0.05
    assert any("accepted after" in r.getMessage() for r in caplog.records)


def test_outage_low_fix_and_silence_show_no_fix(tmp_path: Path) -> None:
    path = _plan(tmp_path, [
        {"hover_s": 3}, {"outage_s": 1.0}, {"hover_s": 3}, {"hover_s": 3, "fix": "rtk_float"},
    ])
    core, records = _fly(path)
    assert [m for _, m, *_ in records[30:40]] == [Mode.NO_FIX] * 10
    assert all(m == Mode.NO_FIX for _, m, *_ in records[70:])
    assert core.reason.startswith("fix rtk_float is below")
    relaxed, records = _fly(path, TelemetryConfig("lmuav-1", guard=GuardConfig(min_fix=FixQuality.rtk_float)))
    assert records[-1][1] == Mode.CODE
    # a source that falls silent: NO FIX after stale_s
    core.update(records[25][0], now=100.0)
    core.tick(now=100.5)
    assert core.reason != "stale"
    core.tick(now=101.2)
    assert core.wanted.mode == Mode.NO_FIX and core.reason == "stale"
    assert core.telemetry("no_fix", None).fix == FixQuality.none


def test_lever_arm_turns_with_heading(tmp_path: Path) -> None:
    lever = (0.0, 0.5, -0.2)  # array origin 0.5 m ahead of and 0.2 m below the antenna
    cfg = TelemetryConfig("lmuav-1", lever_arm_m=lever)
    core, records = _fly(_plan(tmp_path, [{"hover_s": 3, "yaw_deg": 90}], noise_m={"horizontal": 0, "vertical": 0}), cfg)
    pos = records[-1][3]
    assert _enu(pos) == pytest.approx([0.5, 0.0, -0.2], abs=1e-3)  # heading east: forward is +e
    # without heading a lever arm cannot be applied: no code
    nmea_like = [s.__class__(**{**s.__dict__, "yaw": None}) for s in fly(load_plan(tmp_path / "plan.json"), 0.0)]
    core = TelemetryCore(cfg)
    for s in nmea_like:
        core.update(s, now=s.t)
    assert core.wanted.mode == Mode.NO_FIX and "heading" in core.reason


def test_default_template_lever_arm_and_spec_copy(shared_dir: Path) -> None:
    ours = load_template(None)
    spec = load_template(shared_dir / "spec" / "led_template.json")
    assert ours.xy_units().tolist() == spec.xy_units().tolist()
    assert ours.lever_arm_m == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("legs", "words"),
    [
        ([], "legs"),
        ([{"hover_s": 2, "to": {"e": 1}}], "exactly one of"),
        ([{"to": {"e": 1, "lon": 113.0}}], "either e/n/u"),
        ([{"hover_s": -1}], "hover_s"),
    ],
)
def test_bad_plan_files_name_the_field(tmp_path: Path, legs, words) -> None:
    with pytest.raises(SourceError, match=words):
        open_source(f"plan:{_plan(tmp_path, legs)}")


def test_bad_source_specs() -> None:
    with pytest.raises(SourceError, match="unknown kind 'gps'"):
        open_source("gps:/dev/ttyUSB0")
    with pytest.raises(SourceError, match="expected KIND:ARGUMENT"):
        open_source("mavlink")
    with pytest.raises(SourceError, match="no such plan file"):
        open_source("plan:/nonexistent/plan.json")
    with pytest.raises(SourceError, match="transport 'tcp'"):
        open_source("nmea:tcp:127.0.0.1:1")


def test_plan_source_plays_in_time_and_loops(tmp_path: Path) -> None:
    path = _plan(tmp_path, [{"hover_s": 1.0}], loop=True)
    source = open_source(f"plan:{path}@20")  # 20x real time: one pass per 50 ms
    got = []
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        got += source.poll()
        time.sleep(0.01)
    assert len(got) > 60  # several passes
    ts = [s.t for s in got]
    assert all(b > a for a, b in zip(ts, ts[1:], strict=False))
    assert ts[-1] - ts[0] == pytest.approx(0.1 * (len(ts) - 1), abs=1e-4)  # epoch seconds: float64 rounding
    with pytest.raises(SourceError, match="playback rate"):
        open_source(f"plan:{path}@fast")


@pytest.mark.parametrize(
    ("legs", "extra", "words"),
    [
        ([{"hover_s": 1e12}], {}, "legs.0: the plan would last more than 24 h"),
        ([{"hover_s": 5}, {"to": {"lon": 100.0, "lat": 1.0, "h": 1.0}, "speed_mps": 0.001}], {},
         "legs.1: the plan would last more than 24 h"),
        ([{"hover_s": 5}], {"version": 2}, "version: Input should be 1"),
    ],
)
def test_a_plan_too_long_to_make_or_of_a_newer_version_is_refused(
    tmp_path: Path, legs: list, extra: dict, words: str
) -> None:
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"version": 1, "origin": {"lon": 1.0, "lat": 1.0, "h": 1.0}, "legs": legs, **extra}))
    with pytest.raises(SourceError) as info:
        open_source(f"plan:{path}")
    assert str(info.value) == f"{path}: {words}"
