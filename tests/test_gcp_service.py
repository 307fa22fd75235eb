"""The GCP store as an OS process: over a real Zenoh router, and killed with SIGKILL mid-write."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from waiting import wait_until

from schemas import keys
from schemas.messages import ControlPoint, DecodeResult, TargetTelemetry
from schemas.optical_code import encode_position
from services.gcp_store.store import GcpStore
from services.runtime.bus import Bus

ROOT = Path(__file__).resolve().parents[1]


def test_service_stores_decodes_and_publishes_confirmed_points(router: str, tmp_path: Path) -> None:
    db = tmp_path / "g.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.gcp_store.service", "--db", str(db), "--station", "st1", "--min-agree", "3"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    got: list[ControlPoint] = []
    done = threading.Event()
    try:
        with Bus() as bus:
            def on_cp(_key: str, cp) -> None:
                got.append(cp)
                if cp.n_photos == 5:
                    done.set()

            bus.subscribe(keys.gcp_confirmed("st1"), on_cp)
            observed: list = []
            bus.subscribe(keys.gcp_observation("st1"), lambda k, m: observed.append(m))
            alive = threading.Event()
            bus.subscribe("system/gcp_store/heartbeat", lambda k, m: alive.set())
            assert alive.wait(20), "service sent no heartbeat"
            lon, lat, h = 114.35, 30.52, 70.0
            seq = encode_position(lon, lat, h)
            for i in range(20):
                bus.publish(keys.telemetry("lmuav-1"), TargetTelemetry(
                    vehicle="lmuav-1", t=1000 + 0.2 * i, lon=lon, lat=lat, h=h, deployment_id="dep-3", latched=True,
                    shown_sequence=seq))
            bus.session.put(keys.decode("obs-1"), b"not an envelope")
            # 2 symbols off, read surely, passing the check digit together (two shifts of 2 keep the sum mod 4;
            # a photo that failed its check digit would doubt every symbol)
            wrong = seq[:5] + str((int(seq[5]) + 2) % 4) + str((int(seq[6]) + 2) % 4) + seq[7:]
            for i in range(5):
                msg = DecodeResult(frame=f"frames/{i:04d}.jpg", vehicle="lmuav-1", status="decoded",
                                   sequence=wrong if i == 2 else seq, check_ok=True, accepted=i != 2,
                                   symbol_confidence=[0.95] * 19 if i == 2 else None,
                                   lon=lon, lat=lat, h=h, center_px=(100.0 + i, 50.0), observer="obs-1", t=1000.5 + i * 0.5)
                bus.publish(keys.decode("obs-1"), msg)
                bus.publish(keys.decode("obs-1"), msg)  # duplicated on the link
                time.sleep(0.05)
            assert done.wait(20), f"no confirmed control point with 5 photos; got {got}"
            # observations travel on their own key: they may arrive after the control point that followed them
            frames = {f"frames/{i:04d}.jpg" for i in range(5)}
            wait_until(lambda: {o.frame for o in observed} == frames, 10)
        cp = got[-1]
        assert cp.gcp_id == "lmuav-1_dep-3" and cp.sequence == seq and cp.confirmed
        assert [o.frame for o in cp.outliers] == ["frames/0002.jpg"] and cp.n_agree == 4
        assert "2 symbols differ (at 5,6)" in (cp.outliers[0].outlier_reason or "")
        assert {o.frame for o in observed} == frames
        assert all(o.gcp_id == "lmuav-1_dep-3" for o in observed)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert time.monotonic() - t0 < 2.0
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate()[0]
    assert "rejected a message on observer/obs-1/decode" in output
    with GcpStore(db) as store:
        assert store.counts()["decode_results"] == 5 and store.check() == []


WRITER = """
import random, sys
from services.gcp_store.evaluate import ErrorModel, inject_errors, synthetic_flight
from services.gcp_store.store import GcpStore
store = GcpStore(sys.argv[1])
for n in range(10_000):
    rng = random.Random(n)
    truth, times, tel = synthetic_flight(rng, n_points=6, photos_per_point=8, vehicle=f"v{n}")
    msgs = tel + inject_errors(truth, times, ErrorModel(), rng)
    rng.shuffle(msgs)
    store.ingest(msgs, f"w{n}", batch=150)
    print(n, flush=True)
"""


def test_kill_9_during_heavy_writes_leaves_a_consistent_store(tmp_path: Path) -> None:
    db = tmp_path / "g.sqlite"
    for kill_after_s in (1.5, 2.3):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(db)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        proc.stdout.readline()  # at least one flight committed
        time.sleep(kill_after_s)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        with GcpStore(db) as store:
            assert store.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            assert store.check() == []
            counts = store.counts()
            assert counts["confirmed"] > 0
            # every stored photo of a vehicle whose consensus ran belongs to one of its control points
            orphans = store.conn.execute(
                "SELECT COUNT(*) FROM observations o WHERE o.gcp_id IS NULL"
                " AND EXISTS (SELECT 1 FROM control_points c WHERE c.vehicle = o.vehicle)"
            ).fetchone()[0]
            assert orphans == 0
