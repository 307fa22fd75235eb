"""The observer's attitude bias learnt online by the colour service (``services.colour.service.FlightAttitude``): later
frames decoded with it, earlier ones sent again where it changes them, and the GCP store keeping each photo's latest."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
from colour_scenes import TARGET, make_matches, observer_pose
from waiting import wait_until

from lmuav.geometry import enu_to_geodetic
from schemas import keys
from schemas.camera import CameraPose
from schemas.led_template import load_template
from schemas.messages import DecodeResult, Heartbeat, NodeMatches
from services.colour.decode import DecodeConfig
from services.colour.service import FlightAttitude
from services.gcp_store.store import GcpStore
from services.runtime.bus import Bus

TEMPLATE = load_template()
PITCH_BIAS = 5.6
"""Degrees the observer's measured pitch reads too high: photos 40 m above the array at some headings fail the
position check with the bias unknown (1 deg prior), others pass and place their cycle beyond doubt."""


def _frames() -> list[NodeMatches]:
    """Seven photos of one hover (80 m up, then 40 m at several headings), as the biased observer records them."""
    poses = [observer_pose(TARGET)]
    for i, (east, north) in enumerate([(-10, -5), (8, -12), (15, 3), (-5, 12), (3, 17), (-15, 0)]):
        lon, lat, h = enu_to_geodetic(np.array([float(east), float(north), 40.0]), *TARGET)
        poses.append(CameraPose(lon=float(lon), lat=float(lat), h=float(h), yaw=20.0 + 40 * i, pitch=-90.0 + 3 * i, roll=0.0))
    out = []
    for i, pose in enumerate(poses):
        matches = make_matches(pose=pose, seed=max(i - 1, 0))[0]
        matches.roi.pose = pose.model_copy(update={"pitch": pose.pitch + PITCH_BIAS})
        matches.roi.frame, matches.roi.t = f"frames/{i:04d}.jpg", 2.0 * i
        out.append(matches)
    return out


def test_the_bias_learnt_from_sure_photos_accepts_refused_frames_and_revises_earlier_ones(tmp_path) -> None:
    frames = _frames()
    flight = FlightAttitude(TEMPLATE)
    sent = [flight.decode(m) for m in frames]
    first = [results[0] for results in sent]
    refused = [r.frame for r in first if not r.accepted]
    assert refused and all(r.status == "decoded" for r in first), [r.reason for r in first]
    # the fifth accepted photo brings the first fit: the refused frames come again, accepted with the bias known
    revised = [r for results in sent for r in results[1:]]
    assert sorted(r.frame for r in revised) == sorted(refused) and all(r.accepted for r in revised)
    assert flight.decode_config.verify.attitude_bias_cov is not None
    assert 4.0 < flight.decode_config.verify.attitude_bias_deg[1] < 5.8
    # later frames are decoded with the fitted bias at once
    one = next(m for m in frames if m.roi.frame == refused[0])
    again = one.model_copy(update={"roi": one.roi.model_copy(update={"frame": "frames/0100.jpg", "t": 20.0})})
    assert [r.accepted for r in flight.decode(again)] == [True]
    # another flight (a long gap): the bias is unknown again
    later = one.model_copy(update={"roi": one.roi.model_copy(update={"frame": "frames/0200.jpg", "t": 5000.0})})
    assert [r.accepted for r in flight.decode(later)] == [False]
    # the store keeps each photo's latest decode: one observation per photo, the revised ones accepted
    with GcpStore(tmp_path / "gcp.sqlite") as store:
        report = store.ingest([r for results in sent for r in results], "bus")
        assert report.counts["decode_updated"] == len(revised)
        n_obs, n_accepted = store.conn.execute("SELECT COUNT(*), SUM(accepted) FROM observations").fetchone()
        assert (n_obs, n_accepted) == (len(frames), len(frames))


def test_before_enough_sure_photos_nothing_is_revised() -> None:
    flight = FlightAttitude(TEMPLATE)
    sent = [flight.decode(m) for m in _frames()[:4]]
    assert all(len(results) == 1 for results in sent) and not all(results[0].accepted for results in sent)
    assert flight.decode_config == DecodeConfig()


def test_the_colour_service_sends_the_revised_results_and_counts_them(router: str) -> None:
    """The service as its own process on a real router: seven photos in, their results and the revised ones out."""
    proc = subprocess.Popen([sys.executable, "-m", "services.colour.service"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    results: list[DecodeResult] = []
    beats: list[Heartbeat] = []
    try:
        with Bus() as bus:
            bus.subscribe(keys.decode("obs-1"), lambda _k, m: results.append(m), DecodeResult)
            bus.subscribe(keys.heartbeat("colour"), lambda _k, m: beats.append(m), Heartbeat)
            assert wait_until(lambda: beats, 20), "no heartbeat from the colour service"
            for matches in _frames():
                bus.publish(keys.matches("obs-1"), matches)
                time.sleep(0.2)  # the worker drops the oldest of more than 8 waiting
            wait_until(lambda: beats[-1].counters.get("decode_revised") and len(results) >= 9, 60, poll_s=0.1)
            latest = {r.frame: r for r in results}
            assert len(latest) == 7 and all(r.accepted for r in latest.values()), [r.reason for r in latest.values()]
            assert len(results) - 7 == beats[-1].counters.get("decode_revised", 0) >= 2
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
