"""Service runtime between OS processes: heartbeats, validate-on-receive, shutdown in under 2 s."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from waiting import wait_until

from lmuav.launcher import wait_for_endpoint
from schemas import keys
from schemas.base import _HEADER, MAGIC
from schemas.messages import CameraFrame, Heartbeat, LogLine, TargetTelemetry
from services.runtime.bus import Bus, client_config
from tests.conftest import free_port


def _raw_envelope(schema: str, data: dict) -> bytes:
    head = json.dumps({"schema": schema, "data": data}).encode()
    return _HEADER.pack(MAGIC, len(head)) + head


MALFORMED_SENDER = """
import sys, time
from schemas import keys
from schemas.messages import TargetTelemetry
from lmuav.launcher import wait_for_endpoint
from services.runtime.bus import Bus, client_config
from tests.conftest import free_port
bad = [bytes.fromhex(h) for h in sys.argv[1:]]
bus = Bus()
key = keys.telemetry("lmuav-1")
assert bus.wait_for_subscribers(key, 10)
for i in range(30):
    bus.session.put(key, bad[i % len(bad)])
    bus.publish(key, TargetTelemetry(vehicle="lmuav-1", t=1e9 + i, lon=114, lat=30, h=float(i)))
    time.sleep(0.01)
time.sleep(0.3)
bus.close()
"""


def test_every_kind_of_malformed_payload_is_counted_and_good_ones_keep_flowing(router: str) -> None:
    good = TargetTelemetry(vehicle="x", t=1.0, lon=1, lat=2, h=3).model_dump(mode="json")
    bad_payloads = [
        b"",  # shorter than the header
        b"LMU1\xff\xff\x00\x00{}",  # header length past the end
        b"NOPE" + b"\x00" * 8,  # not an envelope
        _raw_envelope("lmuav.Heartbeat.v1", good),  # another message's schema
        _raw_envelope("lmuav.TargetTelemetry.v1", {**good, "lat": "north"}),  # field fails validation
        _raw_envelope("lmuav.TargetTelemetry.v1", {**good, "colour": 1}),  # unknown field
    ]
    got: list[TargetTelemetry] = []
    done = threading.Event()
    with Bus() as bus:

        def on_msg(_key: str, msg: TargetTelemetry) -> None:
            got.append(msg)
            if len(got) == 30:
                done.set()

        bus.subscribe("lmuav/*/telemetry", on_msg)
        proc = subprocess.run(
            [sys.executable, "-c", MALFORMED_SENDER, *(b.hex() for b in bad_payloads)],
            timeout=30, capture_output=True, text=True,
        )
        assert proc.returncode == 0, proc.stderr
        assert done.wait(5)
        assert [m.h for m in got] == [float(i) for i in range(30)]
        assert bus.counters["rejected"] == 30
        assert bus.counters["handler_errors"] == 0


def _start(module: str, *args: str, cwd: Path | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", module, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _stop_timed(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> float:
    t0 = time.monotonic()
    proc.send_signal(sig)
    proc.wait(5)
    return time.monotonic() - t0


def test_service_heartbeats_every_second_and_stops_within_2_s_of_sigterm(router: str, tmp_path: Path) -> None:
    beats: list[Heartbeat] = []
    with Bus() as bus:
        bus.subscribe(keys.heartbeat("recorder"), lambda _k, m: beats.append(m))
        proc = _start("services.recorder.service", "--out-dir", str(tmp_path), cwd=tmp_path)
        wait_until(lambda: sum(b.pid == proc.pid for b in beats) >= 3, 15)
        mine = [b for b in beats if b.pid == proc.pid]
        assert len(mine) >= 3, proc.stdout.read() if proc.poll() is not None else "no heartbeats"
        gaps = [b.t - a.t for a, b in zip(mine, mine[1:], strict=False)]
        assert all(0.8 < g < 1.3 for g in gaps), gaps
        assert mine[-1].uptime_s > mine[0].uptime_s
        assert mine[0].role == "ground" and "recorded" in mine[-1].counters
        elapsed = _stop_timed(proc)
        time.sleep(0.2)
    assert proc.returncode == 0
    assert elapsed < 2.0, f"recorder took {elapsed:.2f} s to stop"
    assert beats[-1].state == "stopping"


def test_router_service_stops_within_2_s_on_sigint_and_sigterm(tmp_path: Path) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.runtime.router", "--listen", endpoint],
            env={**os.environ, "LMUAV_ROUTER": endpoint}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True,
        )
        assert wait_for_endpoint(endpoint, 10), proc.stdout.read() if proc.poll() is not None else "not listening"
        with Bus(client_config(endpoint)) as bus:
            seen = threading.Event()
            bus.subscribe("system/router/heartbeat", lambda _k, _m, seen=seen: seen.set())
            assert seen.wait(3), "no router heartbeat"
        assert _stop_timed(proc, sig) < 2.0
        assert proc.returncode == 0


FRAME_SENDER = """
import time
from schemas import keys
from schemas.messages import CameraFrame
from services.runtime.bus import Bus
bus = Bus()
assert bus.wait_for_subscribers(keys.frame("obs-1"), 10)
for i in range(3):
    image = bytes([i]) * (3 * 1000 * 1000)
    bus.publish(keys.frame("obs-1"), CameraFrame(vehicle="obs-1", frame=str(i), index=i, t=i, encoding="jpeg",
                                                 image=image))
    time.sleep(0.1)
print(bus.counters["published_shm"])
time.sleep(0.3)
bus.close()
"""


def test_frames_cross_processes_through_shared_memory_or_by_copy(router: str) -> None:
    for shm_mb, expect_shm in (("256", True), ("0", False)):
        got: list[CameraFrame] = []
        with Bus() as bus:
            bus.subscribe(keys.frame("obs-1"), lambda _k, m, got=got: got.append(m))
            proc = subprocess.run([sys.executable, "-c", FRAME_SENDER], env={**os.environ, "LMUAV_SHM_MB": shm_mb},
                                  timeout=30, capture_output=True, text=True)
            assert proc.returncode == 0, proc.stderr
            wait_until(lambda got=got: len(got) >= 3, 5)
            assert [m.image == bytes([m.index]) * 3_000_000 for m in got] == [True] * 3
            assert int(proc.stdout.split()[-1]) == (3 if expect_shm else 0)
            if expect_shm:  # by copy, zenoh may still move big payloads through its own SHM pool
                assert bus.counters["received_shm"] == 3


def test_a_services_log_lines_reach_the_bus(router: str, tmp_path: Path) -> None:
    lines: list[LogLine] = []
    with Bus() as bus:
        bus.subscribe(keys.log("recorder"), lambda _k, m: lines.append(m))
        beat = threading.Event()
        bus.subscribe(keys.heartbeat("recorder"), lambda _k, _m: beat.set())
        proc = _start("services.recorder.service", "--out-dir", str(tmp_path))
        try:
            assert beat.wait(15), "no heartbeat"
            deadline = time.monotonic() + 5
            while not any(line.level == "warning" for line in lines) and time.monotonic() < deadline:
                bus.session.put(keys.telemetry("lmuav-9"), b"not an envelope")
                time.sleep(0.2)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(5)
    warnings = [line for line in lines if line.level == "warning"]
    assert warnings and "lmuav/lmuav-9/telemetry" in warnings[0].message
    assert all(line.service == "recorder" for line in lines)
