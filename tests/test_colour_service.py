"""The colour service as its own OS process on a real Zenoh router: matches in, decode results out."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

from colour_scenes import make_matches
from waiting import wait_until

from schemas import keys
from schemas.messages import DecodeResult, Heartbeat
from services.runtime.bus import Bus


def test_service_decodes_matches_rejects_garbage_and_stops_quickly(router: str) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "services.colour.service"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    results: list[DecodeResult] = []
    beats: list[Heartbeat] = []
    got = threading.Event()
    try:
        with Bus() as bus:
            bus.subscribe(keys.decode("obs-7"), lambda _k, m: (results.append(m), got.set()), DecodeResult)
            bus.subscribe(keys.heartbeat("colour"), lambda _k, m: beats.append(m), Heartbeat)
            assert wait_until(lambda: beats, 20), "no heartbeat from the colour service"
            matches, sequence = make_matches()
            bus.session.put(keys.matches("obs-7"), b"not an envelope")
            bus.publish(keys.matches("obs-7"), matches)
            assert got.wait(15), "no decode result"
            result = results[0]
            assert result.sequence == sequence and result.accepted and result.frame == matches.roi.frame
            n_beats = len(beats)
            wait_until(lambda: len(beats) > n_beats and beats[-1].counters.get("rejected"), 5)
            assert beats[-1].counters.get("rejected") == 1
            assert beats[-1].counters.get("decode_decoded") == 1
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0
        assert time.monotonic() - start < 2.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
