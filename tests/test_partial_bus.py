"""Partial readings end to end over a real Zenoh router: the colour service publishes them, the GCP service votes with them."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

from colour_scenes import TARGET, make_matches
from waiting import wait_until

from schemas import keys
from schemas.messages import ControlPoint, DecodeResult, Heartbeat, TargetTelemetry
from services.gcp_store.store import GcpStore
from services.runtime.bus import Bus

ROOT = Path(__file__).resolve().parents[1]


def _frame(index: int, hidden: tuple[int, ...]):
    matches, sequence = make_matches(hidden=hidden, seed=index)
    roi = matches.roi
    prior = roi.prior.model_copy(update={"deployment_id": "dep-1", "t": 100.0 + index})
    roi = roi.model_copy(update={"frame": f"frames/{index:04d}.jpg", "t": 100.0 + index, "index": index, "prior": prior})
    return matches.model_copy(update={"roi": roi}), sequence


def test_colour_service_sends_partial_readings_and_the_gcp_service_confirms_with_them(router: str, tmp_path: Path) -> None:
    db = tmp_path / "g.sqlite"
    colour = subprocess.Popen([sys.executable, "-m", "services.colour.service"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    gcp = subprocess.Popen(
        [sys.executable, "-m", "services.gcp_store.service", "--db", str(db), "--station", "st1"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    decodes: list[DecodeResult] = []
    confirmed: list[ControlPoint] = []
    got_cp = threading.Event()
    try:
        with Bus() as bus:
            beats: set[str] = set()
            bus.subscribe("system/*/heartbeat", lambda _k, m: beats.add(m.service), Heartbeat)
            bus.subscribe(keys.decode("obs-1"), lambda _k, m: decodes.append(m), DecodeResult)

            def on_cp(_k: str, cp: ControlPoint) -> None:
                confirmed.append(cp)
                if cp.n_agree == 3:
                    got_cp.set()

            bus.subscribe(keys.gcp_confirmed("st1"), on_cp, ControlPoint)
            assert wait_until(lambda: {"colour", "gcp_store"} <= beats, 20), f"heartbeats from {beats}"
            frames = [_frame(1, ()), _frame(2, (3, 11)), _frame(3, (5, 14))]
            sequence = frames[0][1]
            for i in range(30):
                bus.publish(keys.telemetry("lmuav-1"), TargetTelemetry(
                    vehicle="lmuav-1", t=99.0 + 0.2 * i, lon=TARGET[0], lat=TARGET[1], h=TARGET[2], yaw=35.0,
                    deployment_id="dep-1", latched=True, shown_sequence=sequence))
            for n, (matches, _) in enumerate(frames, start=1):
                bus.publish(keys.matches("obs-1"), matches)
                # one at a time: the colour service drops the oldest when behind
                wait_until(lambda n=n: len(decodes) >= n, 10, poll_s=0.02)
            assert got_cp.wait(20), f"no control point confirmed by 3 photos; got {confirmed}, decodes {decodes}"
        cp = confirmed[-1]
        assert cp.sequence == sequence and cp.confirmed and cp.gcp_id == "lmuav-1_dep-1"
        assert sorted(o.frame for o in cp.observations) == [f"frames/{i:04d}.jpg" for i in (1, 2, 3)]
        partial = {d.frame: d for d in decodes if d.status == "too_few_leds"}
        assert set(partial) == {"frames/0002.jpg", "frames/0003.jpg"}
        assert partial["frames/0002.jpg"].symbols[3] is None and partial["frames/0002.jpg"].symbols[4] == int(sequence[4])
        for proc in (colour, gcp):
            proc.send_signal(signal.SIGTERM)
        assert colour.wait(5) == 0 and gcp.wait(10) == 0
    finally:
        for proc in (colour, gcp):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    with GcpStore(db) as store:
        rows = store.conn.execute("SELECT frame, lon FROM observations WHERE frame != 'frames/0001.jpg' ORDER BY frame").fetchall()
        assert rows == [("frames/0002.jpg", None), ("frames/0003.jpg", None)]
        assert store.check() == []
