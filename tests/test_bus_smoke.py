"""Typed messages cross a real Zenoh session between two OS processes on loopback."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

from waiting import wait_until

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
from services.runtime.bus import Bus, client_config
config = client_config()
# a send queue of one unbatched sample that may wait 1 us for room: congestion in every burst (with Zenoh's
# default drop policy this sender lost 100-950 of the 2000 samples in each of three runs)
config["transport"] = {"link": {"tx": {"queue": {"size": {"data": 1}, "batching": {"enabled": False},
                                                   "congestion_control": {"drop": {"wait_before_drop": 1}}}}}}
bus = Bus(config)
assert bus.wait_for_subscribers(keys.telemetry("lmuav-1"), 10)
for i in range(2000):
    bus.publish(keys.telemetry("lmuav-1"), TargetTelemetry(vehicle="lmuav-1", t=1e9 + i, lon=114, lat=30, h=50))
bus.close()
"""


def test_a_burst_through_a_congested_link_arrives_whole(router: str) -> None:
    """A replay sends minutes of telemetry at once; publishers block rather than drop, so none of it is lost."""
    got: list[float] = []
    with Bus() as bus:
        bus.subscribe("lmuav/*/telemetry", lambda _key, msg: got.append(msg.t), TargetTelemetry)
        proc = subprocess.run([sys.executable, "-c", BURST_SENDER], timeout=60, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        wait_until(lambda: len(got) >= 2000, 20)
    assert got == [1e9 + i for i in range(2000)]
