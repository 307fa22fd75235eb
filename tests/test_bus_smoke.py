"""Typed messages cross a real Zenoh session between two OS processes on loopback."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

from schemas.messages import TargetTelemetry
from services.runtime.bus import Bus

SENDER = """
import sys, time
from schemas import keys
from schemas.messages import TargetTelemetry
from services.runtime.bus import Bus
bus = Bus()
assert bus.wait_for_subscribers(keys.telemetry("lmuav-1"), 10)
for i in range(20):
    bus.publish(keys.telemetry("lmuav-1"), TargetTelemetry(vehicle="lmuav-1", t=1e9 + i, lon=114, lat=30, h=50 + i))
    bus.session.put(keys.telemetry("lmuav-1"), b"garbage that is no envelope")
    time.sleep(0.02)
time.sleep(0.3)
bus.close()
"""


def test_two_processes_exchange_typed_messages(router: str) -> None:
    got: list[TargetTelemetry] = []
    done = threading.Event()
    with Bus() as bus:

        def on_msg(key: str, msg) -> None:
            got.append(msg)
            if len(got) == 20:
                done.set()

        bus.subscribe("lmuav/*/telemetry", on_msg)
        proc = subprocess.run([sys.executable, "-c", SENDER], timeout=30, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        done.wait(5)
        time.sleep(0.1)
        assert [m.h for m in got] == [50 + i for i in range(20)]
        assert all(isinstance(m, TargetTelemetry) for m in got)
        assert bus.counters["rejected"] == 20
        assert bus.counters["received"] == 20


BURST_SENDER = """
from schemas import keys
from schemas.messages import TargetTelemetry
from services.runtime.bus import Bus
bus = Bus()
assert bus.wait_for_subscribers(keys.telemetry("lmuav-1"), 10)
for i in range(2000):
    bus.publish(keys.telemetry("lmuav-1"), TargetTelemetry(vehicle="lmuav-1", t=1e9 + i, lon=114, lat=30, h=50))
bus.close()
"""


def test_a_burst_reaches_a_busy_subscriber_whole(router: str) -> None:
    """A replay sends minutes of telemetry at once; with Zenoh's default congestion control a fifth was lost."""
    got: list[float] = []
    with Bus() as bus:

        def on_msg(_key: str, msg: TargetTelemetry) -> None:
            got.append(msg.t)
            time.sleep(0.0005)  # a service doing its work in the callback

        bus.subscribe("lmuav/*/telemetry", on_msg)
        proc = subprocess.run([sys.executable, "-c", BURST_SENDER], timeout=60, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        deadline = time.monotonic() + 20
        while len(got) < 2000 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert got == [1e9 + i for i in range(2000)]
