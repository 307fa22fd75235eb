"""Photos' readings by range: far photos misread an LED alike (a shared misreading each photo sees by its range),
near ones nearly independently; the decoder's code error is trusted alone only near; the fits that measure both."""

from __future__ import annotations

import dataclasses

import numpy as np

from schemas.optical_code import recover_position
from services.gcp_store.consensus import ConsensusConfig, PhotoVote, range_m, vote
from services.gcp_store.posterior import (
    DEFAULT_READING_MODEL,
    RANGE_EDGES_M,
    code_posterior,
    fit_range_factor,
    fit_reading_model,
    fit_shared_misreading,
)
from tests.test_gcp_placement import LAT, LON, SEQ, TRUE, _photo

H = TRUE.h

TELEMETRY = (TRUE.lon + 1e-5, TRUE.lat - 1e-5, TRUE.h + 1.0)


def _shared(seq: str, step: int = 1) -> str:
    """``seq`` with LEDs 4 and 9 (the arm tips beside the navigation lights) moved by steps that cancel in mod 4."""
    return "".join(
        str((int(c) + step) % 4) if i == 4 else str((int(c) - step) % 4) if i == 9 else c for i, c in enumerate(seq)
    )


def _wrong_at(seq: str, at: int) -> str:
    return "".join(str((int(c) + 1) % 4) if i == at else c for i, c in enumerate(seq))


def test_far_photos_sharing_a_misreading_do_not_outvote_nearer_ones() -> None:
    """Fresh hard flight 1816's wrong point: three photos from 213-216 m read LEDs 4 and 9 wrong alike at 0.95-0.97
    (the code half a metre off, which the views cannot tell), one of them decoder-accepted at code error 0.0004; the
    two nearer photos (110 and 137 m) read those LEDs right but failed their check digits on another LED each. Every
    rule passes the far photos' code; the joint posterior, which lets far photos share a misreading that near ones
    see far less often, refutes it."""
    rng = np.random.default_rng(16)
    wrong = _shared(SEQ)
    w = recover_position(wrong, LON, LAT, H)
    conf = tuple(0.97 if i == 4 else 0.95 if i == 9 else 0.99 for i in range(len(SEQ)))
    far = [_photo(rng, r, np.zeros(3), 1.0) for r in (213.0, 215.0, 216.0)]
    near = [_photo(rng, r, np.zeros(3), 1.0) for r in (110.0, 137.0)]
    photos = [
        PhotoVote(0, "50", wrong, 1.0, conf, accepted=True, check_ok=True, lon=w.lon, lat=w.lat, h=w.h, cycle_posterior=0.999,
                  code_error=0.0004, view=far[0]),
        *(PhotoVote(i, f"f{i}", wrong, 0.5, conf, accepted=False, check_ok=True, lon=w.lon, lat=w.lat, h=w.h,
                    code_error=0.3, view=far[i]) for i in (1, 2)),
        *(PhotoVote(3 + i, f"n{i}", _wrong_at(SEQ, 13 + 2 * i), 0.2, (0.97,) * len(SEQ), accepted=False, check_ok=False,
                    view=near[i]) for i in (0, 1)),
    ]
    assert np.allclose([range_m(p, TELEMETRY) or 0.0 for p in photos], [213, 215, 216, 110, 137], atol=1.5)
    rules = vote(photos, ConsensusConfig(max_rules_posterior_error=0.0), telemetry=TELEMETRY)
    assert rules.confirmed and rules.sequence == wrong  # the rules alone: the far photos' code
    result = vote(photos, ConsensusConfig(), telemetry=TELEMETRY)
    assert not result.confirmed, result.reason
    assert result.reason is not None and "joint posterior" in result.reason
    # photos all as susceptible (the model before ranges): the far photos' agreement wins
    m = DEFAULT_READING_MODEL
    kinds = ("accepted", "check_ok", "check_ok", "check_failed", "check_failed")
    readings = [(*m.photo_loglik(k, p.sequence, p.symbol_confidence), m.garbage[k]) for k, p in zip(kinds, photos, strict=True)]
    alike = code_posterior(readings, m.shared_by_led)
    by_range = code_posterior(readings, m.shared_by_led, follow=[m.follow(range_m(p, TELEMETRY)) for p in photos])
    assert alike is not None and by_range is not None
    wrong_alike = alike.p_wrong if alike.sequence == wrong else 1.0
    wrong_by_range = by_range.p_wrong if by_range.sequence == wrong else 1.0
    assert wrong_by_range > 10 * wrong_alike and wrong_by_range > ConsensusConfig().max_rules_posterior_error


def test_a_decoder_sure_photo_stands_alone_only_near() -> None:
    """k = 1 for a decoder-sure photo (code error <= 0.001) backed by another photo: at 60 m, not at 180 m, where the
    decoder's code error is overconfident (tuning: sure photos wrong 0 of 171 nearer than 100 m, 1 of 27 at 150-200)."""
    rng = np.random.default_rng(4)
    partial = tuple(0.95 if i < 10 else 0.0 for i in range(len(SEQ)))
    config = ConsensusConfig(max_posterior_error=0.0)
    for distance, confirmed in ((60.0, True), (180.0, False)):
        views = [_photo(rng, distance, np.zeros(3), 0.5), _photo(rng, 70.0, np.zeros(3), 0.5)]
        photos = [
            PhotoVote(0, "sure", SEQ, 1.0, (0.99,) * len(SEQ), accepted=True, check_ok=True, lon=LON, lat=LAT, h=TRUE.h,
                      cycle_posterior=1.0, code_error=0.0004, view=views[0]),
            PhotoVote(1, "partial", SEQ, 0.35, partial, view=views[1]),
        ]
        result = vote(photos, config, telemetry=TELEMETRY)
        assert result.confirmed is confirmed, (distance, result.reason)


def _point_photos(rng: np.random.Generator, rho: float, follow: tuple[float, ...], error: float) -> list:
    """One simulated point's photos, two per range band, each ``check_ok`` with independent errors at ``error`` per
    symbol, and with probability ``rho`` per LED a shared misreading that each photo sees with its band's ``follow``."""
    ranges = [50.0, 60.0, 120.0, 130.0, 170.0, 180.0, 230.0, 240.0]
    shared = {i: (int(SEQ[i]) + int(rng.integers(1, 4))) % 4 for i in range(len(SEQ)) if rng.random() < rho}
    photos = []
    for k, r in enumerate(ranges):
        band = k // 2
        read = []
        for i, c in enumerate(SEQ):
            v = int(c)
            if i in shared and rng.random() < follow[band]:
                v = shared[i]
            elif rng.random() < error * (0.5 if band == 0 else 1.0):
                v = (v + int(rng.integers(1, 4))) % 4
            read.append(str(v))
        photos.append((("check_ok", "".join(read), [0.99] * len(SEQ), SEQ), r))
    return photos


def test_the_shared_misreading_and_range_factor_fits_recover_what_made_the_photos() -> None:
    """Photos simulated with a shared misreading of 3 % per LED that photos nearer than 100 m see at 0.1 and the others
    at 1, and near photos' independent errors half the others': the fits find the near band's follow low, the others'
    high, the shared rate near 3 %, and the near band's range factor below the far bands'."""
    rng = np.random.default_rng(7)
    points = [_point_photos(rng, 0.03, (0.1, 1.0, 1.0, 1.0), 0.02) for _ in range(200)]
    model = fit_reading_model(photo for point in points for photo, _ in point)
    factor = fit_range_factor((row for point in points for row in point), model)
    assert len(factor) == len(RANGE_EDGES_M) + 1 and factor[0] < 0.75 * min(factor[1:])
    rho, follow, unknown = fit_shared_misreading(points, model)
    assert 0.015 < rho < 0.06, rho
    assert follow[0] < 0.3 and min(follow[1:]) > 0.7, follow
    assert follow[0] < unknown < 1.0
    # no shared misreading at all: a rate near zero
    clean = [_point_photos(rng, 0.0, (1.0,) * 4, 0.02) for _ in range(200)]
    assert fit_shared_misreading(clean, fit_reading_model(p for point in clean for p, _ in point))[0] < 0.003


def test_decoder_accepted_photos_reading_two_codes_are_settled_by_the_joint_posterior_with_views() -> None:
    """Two near decoder-accepted photos (60 and 70 m) and a far one (215 m) that misreads LEDs 4 and 9 alike
    (``--far-misreading``): every rule passes the near photos' code, but the accepted photos read two codes. The rules
    leave that to the joint posterior with the views, which is sure of the near photos' code here; without views
    (results.jsonl alone) or with ``rebutted_posterior_error`` 0 nothing is confirmed."""
    rng = np.random.default_rng(8)
    wrong = _shared(SEQ)
    w = recover_position(wrong, LON, LAT, H)
    sure = (0.99,) * len(SEQ)
    views = [_photo(rng, r, np.zeros(3), 1.0) for r in (60.0, 70.0, 215.0)]
    photos = [
        *(PhotoVote(i, f"near{i}", SEQ, 1.0, sure, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H, cycle_posterior=1.0,
                    code_error=0.0004, view=views[i]) for i in (0, 1)),
        PhotoVote(2, "far", wrong, 1.0, sure, accepted=True, check_ok=True, lon=w.lon, lat=w.lat, h=w.h, cycle_posterior=1.0,
                  code_error=0.0004, view=views[2]),
    ]
    rules_only = ConsensusConfig(max_posterior_error=0.0)
    result = vote(photos, rules_only, telemetry=TELEMETRY)
    assert result.confirmed and result.sequence == SEQ, result.reason
    never = vote(photos, dataclasses.replace(rules_only, rebutted_posterior_error=0.0), telemetry=TELEMETRY)
    assert not never.confirmed and "decoder-accepted photos read two codes (far another, 2 this one)" in (never.reason or "")
    blind = vote([dataclasses.replace(p, view=None) for p in photos], rules_only, telemetry=TELEMETRY)
    assert not blind.confirmed and "read two codes" in (blind.reason or "")
