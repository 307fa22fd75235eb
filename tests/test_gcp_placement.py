"""Placing a control point among its code's cycles: the observer's attitude bias fitted from the photos it places
beyond doubt, and the joint cycle of every photo's view; a point whose far photos claim another cycle is placed right
or left unconfirmed, never confirmed in the wrong cycle."""

from __future__ import annotations

import json
import math

import numpy as np

from lmuav.geometry import enu_to_geodetic, project_geodetic, rotation_cam_from_enu
from lmuav.placement import AttitudeBias, PlacementConfig, View, fit_attitude_bias, place
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.messages import DecodeResult, TargetTelemetry
from schemas.optical_code import encode_position, recover_position
from services.gcp_store.consensus import ConsensusConfig, PhotoVote, vote
from services.gcp_store.store import GcpStore

LON, LAT, H = 114.35, 30.52, 70.0
SEQ = encode_position(LON, LAT, H)
TRUE = recover_position(SEQ, LON, LAT, H)
CAMERA = CameraIntrinsics(width=4000, height=3000, fx=6000.0, fy=6000.0, cx=1999.5, cy=1499.5, dist=[0.0] * 5)


def _photo(
    rng: np.random.Generator, range_m: float, bias: np.ndarray, noise_deg: float, yaw: float | None = None
) -> View:
    """A photo of the array at (TRUE) from ``range_m`` at a steep gimbal pitch, its measured attitude off by the
    observer's bias plus noise; the array seen where the true pose puts it."""
    yaw, pitch = rng.uniform(-180, 180) if yaw is None else yaw, rng.uniform(-88, -60) if yaw is None else -60.0
    rot = rotation_cam_from_enu(yaw, pitch, 0.0)
    ray = rot.T @ np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), 1.0])
    enu = -range_m * ray / np.linalg.norm(ray)
    lon, lat, h = enu_to_geodetic(enu, TRUE.lon, TRUE.lat, TRUE.h)
    true_pose = CameraPose(lon=float(lon), lat=float(lat), h=float(h), yaw=yaw, pitch=pitch, roll=0.0)
    px, _ = project_geodetic(TRUE.lon, TRUE.lat, TRUE.h, true_pose, CAMERA)
    att = np.array([true_pose.yaw, true_pose.pitch, true_pose.roll]) + bias + rng.standard_normal(3) * noise_deg
    measured = true_pose.model_copy(update=dict(zip(("yaw", "pitch", "roll"), att.tolist(), strict=True)))
    view = View.of(measured, CAMERA, (float(px[0, 0]), float(px[0, 1])))
    assert view is not None
    return view


def test_the_observers_attitude_bias_is_fitted_from_its_near_photos() -> None:
    rng = np.random.default_rng(5)
    bias = np.array([0.3, -1.4, 0.6])
    views = [_photo(rng, rng.uniform(40, 90), bias, 1.0) for _ in range(30)]
    fitted = fit_attitude_bias([(v, SEQ, (TRUE.lon, TRUE.lat, TRUE.h)) for v in views], PlacementConfig())
    assert fitted.n_photos >= 25
    assert abs(fitted.deg[1] - bias[1]) < 3 * math.sqrt(fitted.cov[1][1]) + 0.05  # pitch: well seen from steep views
    assert math.sqrt(fitted.cov[1][1]) < 0.4
    # nothing to fit on: the prior
    assert fit_attitude_bias([], PlacementConfig()) == AttitudeBias.prior(PlacementConfig())


def test_far_photos_are_placed_by_their_views_together() -> None:
    """Looking east from 210 m at a pitch of -60 deg, a 2 deg pitch bias moves the view 8 m east; the telemetry is
    3 m east too. Without the bias the views pull the point a longitude cycle (10 m) east; with the bias fitted from
    near photos of the same observer they place it right."""
    rng = np.random.default_rng(11)
    bias = np.array([0.0, 2.0, 0.0])
    config = PlacementConfig()
    near = [_photo(rng, 60.0, bias, 1.0) for _ in range(20)]
    fitted = fit_attitude_bias([(v, SEQ, (TRUE.lon, TRUE.lat, TRUE.h)) for v in near], config)
    far = [_photo(rng, 210.0, bias, 0.3, yaw=90.0) for _ in range(3)]
    prior = tuple(float(v) for v in enu_to_geodetic(np.array([3.0, 0.0, 0.0]), TRUE.lon, TRUE.lat, TRUE.h))
    placed = place(SEQ, far, [fitted] * len(far), prior, prior, config)  # type: ignore[arg-type]
    assert placed is not None and placed.posterior > 0.99
    assert math.dist(placed.position[:2], (TRUE.lon, TRUE.lat)) < 1e-7
    unknown = place(SEQ, far, [AttitudeBias.prior(config)] * len(far), prior, prior, config)  # type: ignore[arg-type]
    assert unknown is not None
    assert math.dist(unknown.position[:2], (TRUE.lon, TRUE.lat)) > 1e-5 or unknown.posterior < 0.99


def test_the_consensus_is_not_fooled_by_photos_sure_of_the_wrong_cycle() -> None:
    """Two accepted far photos read the right code, but their decoders put it a longitude cycle east, each sure of
    it (0.999): the consensus places the point by their views, in the right cycle, or not at all."""
    rng = np.random.default_rng(2)
    east = recover_position(SEQ, TRUE.lon, TRUE.lat, TRUE.h, quotient_offset=(1, 0, 0))
    photos = [
        PhotoVote(
            obs_id=i, frame=f"f{i}", sequence=SEQ, weight=1.0, accepted=True, check_ok=True, lon=east.lon, lat=east.lat,
            h=east.h, cycle_posterior=0.999, code_error=0.002, view=_photo(rng, 120.0, np.zeros(3), 1.0),
        )
        for i in range(3)
    ]
    result = vote(photos, ConsensusConfig(), telemetry=(TRUE.lon, TRUE.lat, TRUE.h))
    assert result.confirmed
    assert abs(result.lon - TRUE.lon) < 1e-9 and result.n_agree == 3
    # without their views (results.jsonl), the decoders' cycle is all there is
    blind = vote([PhotoVote(**{**p.__dict__, "view": None}) for p in photos], ConsensusConfig(), telemetry=(TRUE.lon, TRUE.lat, TRUE.h))
    assert abs(blind.lon - east.lon) < 1e-9


def test_a_point_whose_views_leave_the_cycle_open_is_not_confirmed() -> None:
    """One far photo, a large attitude error unknown to the store, the telemetry half-way between two cycles."""
    rng = np.random.default_rng(4)
    view = _photo(rng, 220.0, np.zeros(3), 0.0)
    half = recover_position(SEQ, TRUE.lon, TRUE.lat, TRUE.h, quotient_offset=(1, 0, 0))
    midway = ((TRUE.lon + half.lon) / 2, TRUE.lat, TRUE.h)
    loose = ConsensusConfig(placement=PlacementConfig(attitude_noise_deg=3.0, attitude_bias_deg=3.0))
    photo = PhotoVote(obs_id=1, frame="f", sequence=SEQ, weight=1.0, accepted=True, check_ok=True, lon=TRUE.lon,
                      lat=TRUE.lat, h=TRUE.h, cycle_posterior=1.0, code_error=0.0001, view=view)
    backer = PhotoVote(obs_id=2, frame="g", sequence=SEQ, weight=0.35, symbol_confidence=(0.95,) * 19)
    result = vote([photo, backer], loose, telemetry=midway)
    assert not result.confirmed and "code cycle undecided" in (result.reason or "")
    assert vote([photo, backer], ConsensusConfig(), telemetry=midway).confirmed  # 1 deg: the view decides


def test_the_placement_settings_survive_the_stores_json() -> None:
    config = ConsensusConfig(placement=PlacementConfig(attitude_bias_deg=2.0, prior_sigma_m=(4.0, 4.0, 6.0)))
    from dataclasses import asdict

    back = ConsensusConfig(**json.loads(json.dumps(asdict(config))))
    assert back == config and hash(back.placement) == hash(config.placement)


def _decode(frame: str, t: float, view: View, at: tuple[float, float, float], cycle_posterior: float) -> DecodeResult:
    """An accepted decode of SEQ placed at ``at`` (the decoder's cycle choice), seen where ``view`` saw the array."""
    px = (view.seen[0] * CAMERA.fx + CAMERA.cx, view.seen[1] * CAMERA.fy + CAMERA.cy)  # no distortion
    return DecodeResult(
        frame=frame, vehicle="v", observer="obs", status="decoded", sequence=SEQ, check_ok=True, accepted=True,
        lon=at[0], lat=at[1], h=at[2], t=t, center_px=px, pose=view.pose, camera=CAMERA,
        symbol_confidence=[0.99] * 19, code_error=0.002, cycle_posterior=cycle_posterior,
    )


def test_the_store_fits_each_flights_bias_and_places_its_far_photos(tmp_path) -> None:
    """One observer, two flights an hour apart whose gimbal pitch biases differ (+2 and -2 deg). Each flight's near
    photos are placed right by their decoders; each flight's far point has two photos whose decoders chose the
    wrong longitude cycle at 0.999. Stored in the real SQLite store with the vehicle's telemetry, each far point is
    confirmed in its true cycle: the bias of its own flight (not a mix of both) corrects its views."""
    rng = np.random.default_rng(8)
    east = recover_position(SEQ, TRUE.lon, TRUE.lat, TRUE.h, quotient_offset=(1, 0, 0))
    messages: list = []
    for flight, pitch_bias in ((0, 2.0), (1, -2.0)):
        t0 = 1000.0 + 3600.0 * flight
        bias = np.array([0.0, pitch_bias, 0.0])
        for i in range(15):  # the near photos, one every 2 s, of a first hover
            messages.append(_decode(f"f{flight}n{i}", t0 + 2 * i, _photo(rng, 60.0, bias, 0.5), (TRUE.lon, TRUE.lat, TRUE.h), 1.0))
        for i in range(2):  # the far point, a minute later
            view = _photo(rng, 210.0, bias, 0.3, yaw=90.0 if pitch_bias > 0 else -90.0)
            messages.append(_decode(f"f{flight}far{i}", t0 + 90 + 2 * i, view, (east.lon, east.lat, east.h), 0.999))
        for k, (start, end) in enumerate(((t0 - 5, t0 + 35), (t0 + 85, t0 + 100))):
            messages += [
                TargetTelemetry(vehicle="v", t=start + 0.5 * j, lon=TRUE.lon, lat=TRUE.lat, h=TRUE.h,
                                deployment_id=f"d{flight}{k}", latched=True, shown_sequence=SEQ)
                for j in range(int((end - start) / 0.5))
            ]
    with GcpStore(tmp_path / "g.sqlite") as store:
        store.ingest(messages, "test")
        far = [cp for cp in store.control_points() if any("far" in o.frame for o in cp.observations)]
        assert store.check() == []
    assert len(far) == 2
    for cp in far:
        assert cp.confirmed and abs(cp.lon - TRUE.lon) < 1e-9, (cp.gcp_id, cp.lon, TRUE.lon, east.lon)


def test_an_observer_with_no_accepted_photo_yet_is_voted_with_the_prior_bias(tmp_path) -> None:
    """The first photos of a flight, all refused by the decoder but carrying their views: no attitude bias can be
    fitted yet, so the vote takes the prior (it crashed on the missing bias)."""
    rng = np.random.default_rng(3)
    refused = [
        _decode(f"r{i}", 10.0 + 2 * i, _photo(rng, 150.0, np.zeros(3), 0.5), (TRUE.lon, TRUE.lat, TRUE.h), 0.999)
        .model_copy(update={"accepted": False, "code_error": 0.2})
        for i in range(3)
    ]
    telemetry = [
        TargetTelemetry(vehicle="v", t=5.0 + 0.5 * j, lon=TRUE.lon, lat=TRUE.lat, h=TRUE.h, deployment_id="d",
                        latched=True, shown_sequence=SEQ)
        for j in range(30)
    ]
    with GcpStore(tmp_path / "g.sqlite") as store:
        store.ingest([*telemetry, *refused], "test")
        (row,) = store.control_point_rows()
        assert store.check() == []
    assert row.n_photos == 3 and row.sequence == SEQ


def _misread(seq: str, step: int) -> str:
    """``seq`` with longitude's two leading digits (symbols 1 and 2) moved by steps that cancel in mod 4."""
    return f"{seq[0]}{(int(seq[1]) + step) % 4}{(int(seq[2]) - step) % 4}{seq[3:]}"


def test_the_views_likelihood_of_each_code_is_the_placements() -> None:
    """``code_view_loglik`` (every candidate code at once, offsets in one tangent plane) against ``view_chi2`` and
    ``_prior_chi2`` summed per cycle for each code: the same marginal over cycles, and the code two metres off where the
    photos saw the array loses."""
    from lmuav.placement import _prior_chi2, code_view_loglik, cycle_candidates, view_chi2

    rng = np.random.default_rng(11)
    config = PlacementConfig()
    views = [_photo(rng, r, np.zeros(3), 1.0) for r in (93.0, 140.0, 180.0, 216.0)]
    prior = AttitudeBias.prior(config)
    telemetry = (TRUE.lon + 1e-5, TRUE.lat - 1e-5, TRUE.h + 1.0)
    codes = [SEQ, _misread(SEQ, 3), _misread(SEQ, 1)]
    got = code_view_loglik(
        np.array([[int(c) for c in s] for s in codes]), views, [prior] * len(views), telemetry, telemetry, config
    )
    for seq, value in zip(codes, got, strict=True):
        cand = cycle_candidates(seq, telemetry)
        chi2 = _prior_chi2(cand, telemetry, config) + sum(
            np.minimum(view_chi2(v, cand, prior, config), config.view_outlier_chi2) for v in views
        )
        expected = -chi2.min() / 2 + np.log(np.exp(-(chi2 - chi2.min()) / 2).sum())
        assert abs(value - expected) < 0.05, (seq, value, expected)
    assert got[0] - got[1] > 5.0 and got[0] - got[2] > 1.0  # 4.3 m and 1.8 m off in longitude


def test_two_photos_sharing_a_misreading_lose_to_where_the_photos_saw_the_array() -> None:
    """Hard flight 1798's wrong point: a decoder-sure photo at 93 m reads symbols 1 and 2 wrong (cancelling in mod 4;
    its code 1.8 m east of the array), a refused photo at 216 m with LED 1 hidden shares the misreading of symbol 2, so
    the check digit fills symbol 1 alike; two partial readings saw other symbols. Every rule passes the wrong code
    and the joint cycle placement is decisive; where the photos saw the array refutes the code."""
    rng = np.random.default_rng(3)
    wrong = _misread(SEQ, 1)
    w = recover_position(wrong, LON, LAT, H)
    views = [_photo(rng, r, np.zeros(3), 1.0) for r in (93.0, 216.0, 70.0, 110.0)]
    filled = tuple(0.0 if i == 1 else 0.95 for i in range(len(SEQ)))  # LED 1 hidden: no reading of its own
    partial = [tuple(0.95 if i >= 10 else 0.0 for i in range(len(SEQ))), tuple(0.95 if 3 <= i < 12 else 0.0 for i in range(len(SEQ)))]
    photos = [
        PhotoVote(1, "24", wrong, 1.0, (0.97,) * len(SEQ), accepted=True, check_ok=True, lon=w.lon, lat=w.lat, h=w.h,
                  cycle_posterior=0.999, code_error=0.0019, view=views[0]),
        PhotoVote(2, "23", wrong, 0.35, filled, accepted=False, check_ok=None, lon=w.lon, lat=w.lat, h=w.h,
                  cycle_posterior=0.9, code_error=0.19, view=views[1]),
        PhotoVote(3, "p1", SEQ, 0.35, partial[0], view=views[2]),
        PhotoVote(4, "p2", SEQ, 0.35, partial[1], view=views[3]),
    ]
    telemetry = (LON + 2e-5, LAT - 1e-5, H + 1.5)
    blind = vote(photos, ConsensusConfig(view_dispute_log_odds=0.0, max_rules_posterior_error=0.0), telemetry=telemetry)
    assert blind.confirmed and blind.sequence == wrong  # the rules alone: the wrong code
    seen = vote(photos, ConsensusConfig(), telemetry=telemetry)
    assert not seen.confirmed, seen.reason
    assert seen.reason is not None and seen.reason.startswith("the photos' views favour"), seen.reason
