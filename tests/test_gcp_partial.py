"""The store's consensus with partial readings: positions rest on photos that carry them, doubtful photos agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from lmuav.gcp_cli import app
from schemas.messages import DecodeResult, TargetTelemetry
from schemas.optical_code import encode_position, recover_position
from services.gcp_store.consensus import ConsensusConfig, PhotoVote, vote
from services.gcp_store.store import GcpStore
from tests.test_gcp_placement import CAMERA, _photo

LON, LAT, H = 114.35, 30.52, 70.0
SEQ = encode_position(LON, LAT, H)


def _partial(obs_id: int, hidden: tuple[int, ...]) -> PhotoVote:
    conf = tuple(0.0 if i in hidden else 0.95 for i in range(19))
    return PhotoVote(obs_id, f"p{obs_id}", SEQ, 0.35, conf)


def test_without_an_accepted_photo_the_code_cycle_needs_two_photos_that_carry_the_position():
    """The code cycle (about 10 m in longitude, inside the telemetry's tolerance) is the decoder's choice: one
    unaccepted photo's choice, joined by partial readings that carry no position, confirms nothing."""
    one = PhotoVote(0, "d", SEQ, 0.5, check_ok=True, lon=LON, lat=LAT, h=H)
    lonely = vote([one, _partial(1, (3, 8)), _partial(2, (5, 12))], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert not lonely.confirmed and "1 photo(s) with the voted code and position, 2 needed" in (lonely.reason or "")
    two = PhotoVote(3, "e", SEQ, 0.5, check_ok=True, lon=LON, lat=LAT, h=H)
    assert vote([one, two, _partial(1, (3, 8))], ConsensusConfig(), telemetry=(LON, LAT, H)).confirmed
    accepted = PhotoVote(0, "a", SEQ, 1.0, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H)
    assert vote([accepted, _partial(1, (3, 8)), _partial(2, (5, 12))], ConsensusConfig(), telemetry=(LON, LAT, H)).confirmed


def test_a_photo_that_failed_its_check_digit_doubts_its_symbols_whatever_its_confidences():
    off = "".join(str((int(c) + 1) % 4) if i in (4, 9) else c for i, c in enumerate(SEQ))
    accepted = [PhotoVote(i, f"a{i}", SEQ, 1.0, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H) for i in range(2)]
    sure_but_failed = PhotoVote(5, "f", off, 0.2, (0.97,) * 19, check_ok=False, lon=LON, lat=LAT, h=H)
    result = vote([*accepted, sure_but_failed], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert result.confirmed and 5 in result.inliers
    sure_and_passed = PhotoVote(5, "f", off, 0.5, (0.97,) * 19, check_ok=True, lon=LON, lat=LAT, h=H)
    result = vote([*accepted, sure_and_passed], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert result.confirmed and "2 symbols differ" in result.outliers[5]


def test_a_deployment_seen_only_in_partial_readings_is_listed_without_a_position(tmp_path: Path) -> None:
    telemetry = [TargetTelemetry(vehicle="v", t=100 + 0.2 * i, lon=LON, lat=LAT, h=H, deployment_id="dep-1",
                                 latched=True, shown_sequence=SEQ) for i in range(30)]
    symbols = [None if i in (3, 8) else int(c) for i, c in enumerate(SEQ)]
    partial = DecodeResult(frame="p", vehicle="v", status="too_few_leds", t=101.0, center_px=(11.0, 21.0),
                           symbols=symbols, symbol_confidence=[0.0 if s is None else 0.9 for s in symbols])
    db = tmp_path / "g.sqlite"
    with GcpStore(db) as store:
        store.ingest([*telemetry, partial], "test")
        (cp,) = store.control_points(confirmed_only=False)
        assert not cp.confirmed and cp.lon is None and cp.lat is None and cp.h is None
    runner = CliRunner()
    shown = runner.invoke(app, ["show", cp.gcp_id, "--db", str(db)])
    assert shown.exit_code == 0 and "no position" in shown.output
    exported = runner.invoke(app, ["export", "--format", "geojson", "--all", "--db", str(db)])
    assert "no control points to export" in str(exported.exception)


def test_an_unaccepted_photo_sure_of_its_code_cycle_places_the_vote_of_partial_readings(tmp_path: Path) -> None:
    """Through the store: the decoder's cycle posterior rides in the stored DecodeResult."""
    telemetry = [TargetTelemetry(vehicle="v", t=100 + 0.2 * i, lon=LON, lat=LAT, h=H, deployment_id="dep-1",
                                 latched=True, shown_sequence=SEQ) for i in range(30)]

    def partial(frame: str, hidden: tuple[int, ...], t: float) -> DecodeResult:
        symbols = [None if i in hidden else int(c) for i, c in enumerate(SEQ)]
        return DecodeResult(frame=frame, vehicle="v", status="too_few_leds", t=t, symbols=symbols,
                            symbol_confidence=[0.0 if s is None else 0.95 for s in symbols])

    for posterior, confirmed in ((0.6, False), (0.999, True), (None, False)):
        decoded = DecodeResult(frame="d", vehicle="v", status="decoded", sequence=SEQ, check_ok=True, accepted=False,
                               lon=LON, lat=LAT, h=H, t=101.0, symbol_confidence=[0.95] * 19, cycle_posterior=posterior)
        with GcpStore(tmp_path / f"{posterior}.sqlite") as store:
            store.ingest([*telemetry, decoded, partial("p", (3, 8), 102.0), partial("q", (5, 12), 103.0)], "test")
            (row,) = store.control_point_rows()
        assert row.confirmed is confirmed, row.reason
        if not confirmed:
            assert "sure of its code cycle" in (row.reason or "")


def test_a_wrong_partial_reading_that_flipped_symbols_is_left_out_of_a_re_vote():
    """Seen on the real chain: a wrong partial reading passed the colour stage's gates and, read surer than the
    others' doubtful colours, flipped two symbols of the vote. It differs from the voted code in eight, so the vote
    is taken again without it; a decoder-accepted photo is never left out."""
    doubtful = (7, 12)
    conf = tuple(0.2 if i in doubtful else 0.95 for i in range(19))
    right = [PhotoVote(i, f"r{i}", SEQ, 0.5, conf, check_ok=True, lon=LON, lat=LAT, h=H) for i in range(3)]
    off = (1, 3, 5, 7, 9, 12, 14, 16)
    wrong_seq = "".join(str((int(c) + 1) % 4) if i in off else c for i, c in enumerate(SEQ))
    wrong_conf = tuple(0.0 if i in (0, 2) else 0.97 for i in range(19))
    wrong = PhotoVote(9, "w", wrong_seq, 0.35, wrong_conf)
    # the rules alone (the joint posterior outweighs the wrong reading without a re-vote)
    once = vote([*right, wrong], ConsensusConfig(revote_without_outliers=False, max_posterior_error=0), telemetry=(LON, LAT, H))
    assert not once.confirmed and "2 symbols undecided" in (once.reason or "") and 9 in once.outliers
    assert once.sequence is not None and [i for i in range(19) if once.sequence[i] != SEQ[i]] == list(doubtful)
    revoted = vote([*right, wrong], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert revoted.confirmed and revoted.sequence == SEQ, revoted.reason
    assert revoted.inliers == [0, 1, 2] and "8 symbols differ" in revoted.outliers[9]
    assert "left out of the re-vote" in revoted.outliers[9]
    accepted_wrong = PhotoVote(9, "w", wrong_seq, 0.35, wrong_conf, accepted=True)
    refuted = vote([*right, accepted_wrong], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert not refuted.confirmed and "a decoder-accepted photo (w) reads another code" in (refuted.reason or "")


def test_of_two_photos_with_the_same_code_the_one_sure_of_its_code_cycle_places_the_point():
    """Hard tuning flight 161: two unaccepted photos read the right code, the first unsure of its code cycle (0.6)
    and a cycle off, the second sure (1.0), and two partial readings agree; the vote's position is the sure
    photo's (the first, of equal weight, had placed it, and one unsure photo confirms no position)."""
    other = recover_position(SEQ, LON + 1e-4, LAT, H, quotient_offset=(1, 0, 0))
    assert abs(other.lon - LON) > 1e-5
    unsure = PhotoVote(0, "u", SEQ, 0.5, check_ok=True, lon=other.lon, lat=other.lat, h=other.h, cycle_posterior=0.6)
    sure = PhotoVote(1, "s", SEQ, 0.5, check_ok=True, lon=LON, lat=LAT, h=H, cycle_posterior=1.0)
    result = vote([unsure, sure, _partial(2, (3, 8)), _partial(3, (5, 12))], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert result.confirmed, result.reason
    assert result.lon == LON and result.inliers == [1, 2, 3] and "other code cycle" in result.outliers[0]


def test_a_symbol_two_photos_surely_read_otherwise_than_an_accepted_photo_is_contested():
    """Hard tuning flight 167: an accepted photo read two symbols wrong by 2 (the check digit still passes); two
    partial readings surely read one of them right, outweighed by the accepted photo's share, and a photo that
    agreed with the other wrong symbol let the check digit pin the first: a wrong confirmed point without the rule."""
    a, b = 5, 9
    wrong = "".join(str((int(c) + 2) % 4) if i in (a, b) else c for i, c in enumerate(SEQ))
    accepted = PhotoVote(0, "acc", wrong, 1.0, (0.97,) * 19, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H)
    filled = PhotoVote(1, "fill", wrong, 0.35, tuple(0.0 if i == 3 else 0.85 for i in range(19)), lon=LON, lat=LAT, h=H)
    partials = [_partial(2, (b,)), _partial(3, (b, 12))]
    votes = [accepted, filled, *partials]
    unruled = ConsensusConfig(contested_by=0, max_rules_posterior_error=0.0)  # nor the joint posterior's veto
    assert vote(votes, unruled, telemetry=(LON, LAT, H)).confirmed  # the wrong point
    result = vote(votes, ConsensusConfig(), telemetry=(LON, LAT, H))
    assert not result.confirmed and f"symbol {a} contested: 2 photos surely read {SEQ[a]}" in (result.reason or "")


def test_one_accepted_photo_sure_of_its_code_confirms_with_a_backing_photo_unless_contested(tmp_path: Path) -> None:
    """k = 1 for a decoder-accepted photo whose estimated code error is at most ``sure_code_error`` (0.001), whose
    code the vote gives and which another photo backs (most of the symbols it reads agree): a lone photo confirms
    nothing (on the tuning flights 2 of 241 such photos were wrong). Through the store, the estimate rides in the
    stored DecodeResult; the photo was taken from 60 m (beyond ``sure_range_m`` or of unknown range it would not
    stand alone: test_gcp_range)."""
    view = _photo(np.random.default_rng(2), 60.0, np.zeros(3), 0.5)

    def accepted(code_error: float | None) -> PhotoVote:
        return PhotoVote(0, "a", SEQ, 1.0, (0.99,) * 19, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H,
                         cycle_posterior=1.0, code_error=code_error, view=view)

    backer = _partial(5, (3, 12))
    rules = ConsensusConfig(max_posterior_error=0.0)  # the joint posterior would confirm these two photos anyway
    assert vote([accepted(0.0004), backer], rules, telemetry=(LON, LAT, H)).confirmed
    alone = vote([accepted(0.0004)], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert not alone.confirmed and "19 symbols undecided" in (alone.reason or "")
    garbage = PhotoVote(6, "g", "".join(str((int(c) + 1) % 4) for c in SEQ), 0.35, (0.95,) * 19)
    assert not vote([accepted(0.0004), garbage], ConsensusConfig(), telemetry=(LON, LAT, H)).confirmed
    for unsure in (0.01, None):
        result = vote([accepted(unsure), backer], rules, telemetry=(LON, LAT, H))
        assert not result.confirmed and "2 symbols undecided" in (result.reason or "")
    off = "".join(str((int(c) + 1) % 4) if i == 7 else c for i, c in enumerate(SEQ))
    dissent = [PhotoVote(i, f"d{i}", off, 0.35, (0.95,) * 19) for i in (1, 2)]
    contested = vote([accepted(0.0004), backer, *dissent], rules, telemetry=(LON, LAT, H))
    assert not contested.confirmed and contested.sequence == SEQ and "symbol 7 contested" in (contested.reason or "")

    telemetry = [TargetTelemetry(vehicle="v", t=100 + 0.2 * i, lon=LON, lat=LAT, h=H, deployment_id="dep-1",
                                 latched=True, shown_sequence=SEQ) for i in range(30)]
    two_off = "".join(str((int(c) + 1) % 4) if i in (3, 12) else c for i, c in enumerate(SEQ))
    refused = DecodeResult(frame="r", vehicle="v", status="decoded", sequence=two_off, check_ok=None, accepted=False,
                           lon=LON, lat=LAT, h=H, t=101.2, symbol_confidence=[0.95] * 19, cycle_posterior=1.0)
    for code_error, confirmed in ((0.0004, True), (0.01, False)):
        decoded = DecodeResult(frame="d", vehicle="v", status="decoded", sequence=SEQ, check_ok=True, accepted=True,
                               lon=LON, lat=LAT, h=H, t=101.0, symbol_confidence=[0.99] * 19, cycle_posterior=1.0,
                               code_error=code_error, pose=view.pose, camera=CAMERA, center_px=(
                                   view.seen[0] * CAMERA.fx + CAMERA.cx, view.seen[1] * CAMERA.fy + CAMERA.cy))
        with GcpStore(tmp_path / f"{code_error}.sqlite") as store:
            store.set_consensus_config(rules)  # at 60 m the joint posterior confirms the unsure photo's code too
            store.ingest([*telemetry, decoded, refused], "test")
            (row,) = store.control_point_rows()
        assert row.confirmed is confirmed, row.reason
