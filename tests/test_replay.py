"""`lmuav replay` republishes a recording onto a real bus with its original (scaled) timing."""

from __future__ import annotations

import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from lmuav.mcaplog import McapLogWriter
from schemas import keys
from schemas.messages import CameraFrame, Heartbeat, TargetTelemetry
from services.runtime.bus import Bus

T0 = 1_765_000_000 * 10**9
STEP_NS = 60_000_000  # 60 ms between recorded messages


def _recording(path: Path) -> list[tuple[str, object]]:
    sequence: list[tuple[str, object]] = []
    with McapLogWriter(path) as writer:
        for i in range(30):
            if i % 3 == 0:
                key, msg = keys.frame("obs-1"), CameraFrame(
                    vehicle="obs-1", frame=f"{i}.jpg", index=i, t=i, encoding="jpeg", image=bytes([i]) * 100
                )
            else:
                key, msg = keys.telemetry("lmuav-1"), TargetTelemetry(vehicle="lmuav-1", t=i, lon=1, lat=2, h=i)
            writer.write(key, msg, T0 + i * STEP_NS)
            sequence.append((key, msg))
            if i % 10 == 0:
                writer.write(keys.heartbeat("old"), Heartbeat(service="old", pid=1, t=i, uptime_s=i), T0 + i * STEP_NS)
    return sequence


def _collect(bus: Bus, keyexpr: str) -> tuple[list[tuple[str, object, float]], threading.Lock]:
    got: list[tuple[str, object, float]] = []
    lock = threading.Lock()

    def on_msg(key: str, msg: object) -> None:
        with lock:
            got.append((key, msg, time.monotonic()))

    bus.subscribe(keyexpr, on_msg)
    return got, lock


def _replay(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lmuav.cli", "replay", *args], capture_output=True, text=True,
                          timeout=60)


def test_replay_reproduces_the_recorded_sequence_with_scaled_timing(router: str, tmp_path: Path) -> None:
    log = tmp_path / "flight.mcap"
    sequence = _recording(log)
    with Bus() as bus:
        got, lock = _collect(bus, "**")
        result = _replay(str(log), "--speed", "2")
        assert result.returncode == 0, result.stderr
        time.sleep(0.2)
        with lock:
            received = [(k, m) for k, m, _ in got if not k.startswith("system/")]
            arrivals = [t for k, _, t in got if not k.startswith("system/")]
    assert received == sequence  # order, keys and contents; recorded heartbeats stay out by default
    gaps = [b - a for a, b in zip(arrivals, arrivals[1:], strict=False)]
    assert abs(statistics.median(gaps) - STEP_NS / 2e9) < 0.01, gaps
    span = arrivals[-1] - arrivals[0]
    assert abs(span - 29 * STEP_NS / 2e9) < 0.15, span


def test_replay_fast_with_topic_filter(router: str, tmp_path: Path) -> None:
    log = tmp_path / "flight.mcap"
    sequence = _recording(log)
    with Bus() as bus:
        got, lock = _collect(bus, "**")
        t0 = time.monotonic()
        result = _replay(str(log), "--fast", "--topics", "lmuav/*/telemetry,system/**")
        assert result.returncode == 0, result.stderr
        time.sleep(0.2)
        with lock:
            keys_seen = [k for k, _, _ in got]
            telemetry = [m for k, m, _ in got if k == keys.telemetry("lmuav-1")]
    assert telemetry == [m for k, m in sequence if k == keys.telemetry("lmuav-1")]
    assert keys.frame("obs-1") not in keys_seen
    assert keys_seen.count(keys.heartbeat("old")) == 3
    assert time.monotonic() - t0 < 29 * STEP_NS / 1e9 + 5  # includes the interpreter start


def test_replay_of_a_missing_or_broken_file_is_one_line_error(tmp_path: Path, lmuav_cli) -> None:
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    for path, words in ((tmp_path / "none.mcap", "no such file"), (broken, "no complete message")):
        code, _, err = lmuav_cli("replay", str(path), "--fast", "--settle", "0")
        assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err
