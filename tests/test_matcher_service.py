"""The matcher service as its own OS process on a real Zenoh router: ROIs in, node matches out."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np
from waiting import wait_until

from schemas import keys
from schemas.led_template import load_template
from schemas.messages import Heartbeat, LightSpot, NodeMatches, RoiResult
from services.matcher.synthetic import random_view
from services.runtime.bus import Bus


def _roi(points: np.ndarray, frame: str) -> RoiResult:
    spots = [LightSpot(x=float(x), y=float(y), area=5.0, peak=250.0, mean=200.0, bbox=(0, 0, 1, 1)) for x, y in points]
    return RoiResult(observer="obs-3", vehicle="lmuav-1", frame=frame, t=1.0, status="ok", spots=spots)


def test_service_matches_rois_survives_bad_input_and_stops_quickly(router: str) -> None:
    template = load_template()
    view = random_view(template.xy_units(), np.random.default_rng(31), n_extra=(2, 2))
    proc = subprocess.Popen([sys.executable, "-m", "services.matcher.service"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    results: dict[str, NodeMatches] = {}
    beats: list[Heartbeat] = []
    got = threading.Event()

    def on_matches(_key: str, m: NodeMatches) -> None:
        results[m.roi.frame] = m
        if len(results) == 2:
            got.set()

    try:
        with Bus() as bus:
            bus.subscribe(keys.matches("obs-3"), on_matches, NodeMatches)
            bus.subscribe(keys.heartbeat("matcher"), lambda _k, m: beats.append(m), Heartbeat)
            assert wait_until(lambda: beats, 20), "no heartbeat from the matcher service"
            bus.session.put(keys.roi("obs-3"), b"not an envelope")
            bus.publish(keys.roi("obs-3"), _roi(np.array([[1.0, 2.0], [3.0, 4.0]]), "frames/bad.jpg"))
            bus.publish(keys.roi("obs-3"), _roi(view.spots_px, "frames/good.jpg"))
            assert got.wait(15), f"matches for {sorted(results)} only"
            bad, good = results["frames/bad.jpg"], results["frames/good.jpg"]
            assert bad.status == "too_few_leds" and "2 usable light spots" in bad.reason
            assert good.status == "ok"
            assert good.spot_of_led == [int(j) for j in view.truth_spot_of]
            assert np.hypot(*(np.array(good.center_px) - view.center_px)) < 0.5
            wait_until(lambda: beats[-1].counters.get("match_ok"), 5)
            counters = beats[-1].counters
            assert counters.get("rejected") == 1
            assert counters.get("match_ok") == 1 and counters.get("match_too_few_leds") == 1
        assert proc.poll() is None, "the service died"
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0
        assert time.monotonic() - start < 2.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
