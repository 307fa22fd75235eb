"""The consensus's joint posterior over a deployment's code: exact over the check digit, partial readings completing
each other, refused photos counting as evidence, and the reading model's fit."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from schemas.optical_code import encode_position, sequence_check_ok
from services.gcp_store.consensus import Consensus, ConsensusConfig, PhotoVote, _thinly_read, vote
from services.gcp_store.posterior import (
    DEFAULT_READING_MODEL,
    KINDS,
    _log_code_sum,
    code_posterior,
    fit_reading_model,
    photo_kind,
)

LON, LAT, H = 114.35, 30.52, 70.0
SEQ = encode_position(LON, LAT, H)


def _changed(seq: str, at: tuple[int, ...], by: int = 1) -> str:
    return "".join(str((int(c) + by) % 4) if i in at else c for i, c in enumerate(seq))


def test_the_sum_over_codes_keeps_to_the_check_digit_exactly() -> None:
    factors = np.log(np.random.default_rng(3).random((5, 4)))
    brute = -np.inf
    for data in itertools.product(range(4), repeat=4):
        code = (sum(data) % 4, *data)
        brute = np.logaddexp(brute, sum(factors[i, v] for i, v in enumerate(code)))
    assert abs(float(_log_code_sum(factors)) - brute) < 1e-9


def test_partial_readings_and_a_refused_photo_complete_each_other() -> None:
    """No photo read the whole code right: two partial readings miss different symbols, and the only photo with a
    position failed its check digit (one symbol misread, repaired at another). The rules leave the code undecided;
    the joint posterior gives the right one, sure, placed by the refused photo (its decoder sure of the cycle)."""
    partials = [
        PhotoVote(1, "p1", SEQ, 0.35, tuple(0.0 if i in (3, 8) else 0.97 for i in range(19))),
        PhotoVote(2, "p2", SEQ, 0.35, tuple(0.0 if i in (5, 12) else 0.97 for i in range(19))),
    ]
    refused = PhotoVote(0, "r", _changed(SEQ, (3,)), 0.2, (0.9,) * 19, check_ok=False, lon=LON, lat=LAT, h=H,
                        cycle_posterior=0.999)
    photos = [refused, *partials]
    assert not vote(photos, ConsensusConfig(max_posterior_error=0), telemetry=(LON, LAT, H)).confirmed
    result = vote(photos, ConsensusConfig(), telemetry=(LON, LAT, H))
    assert result.confirmed and result.sequence == SEQ, result.reason
    assert (result.lon, result.lat, result.h) == (LON, LAT, H) and sorted(result.inliers) == [0, 1, 2]
    post = code_posterior(
        (*DEFAULT_READING_MODEL.photo_loglik(kind, p.sequence, p.symbol_confidence), DEFAULT_READING_MODEL.garbage[kind])
        for p, kind in zip(photos, ("check_failed", "partial", "partial"), strict=True)
    )
    assert post is not None and post.sequence == SEQ and post.p_wrong < 1e-3
    # without the photo carrying the position there is nothing to place the code
    alone = vote(partials, ConsensusConfig(), telemetry=(LON, LAT, H))
    assert not alone.confirmed and "joint posterior: no photo carries a position" in (alone.reason or "")


def test_the_posterior_confirms_nothing_unsure_unplaced_or_alone() -> None:
    conf = (0.99,) * 19
    one = PhotoVote(0, "a", SEQ, 0.5, conf, check_ok=True, lon=LON, lat=LAT, h=H, cycle_posterior=1.0)
    # one refused photo: it may be a wrong match (the garbage prior), and k = 2 photos must read the code
    single = vote([one], ConsensusConfig(), telemetry=(LON, LAT, H))
    assert not single.confirmed and "joint posterior" in (single.reason or "")
    # two refused photos that agree, sure of the cycle: confirmed, but not without telemetry to check the position
    two = [one, PhotoVote(1, "b", SEQ, 0.5, conf, check_ok=True, lon=LON, lat=LAT, h=H, cycle_posterior=1.0)]
    assert vote(two, ConsensusConfig(), telemetry=(LON, LAT, H)).confirmed
    blind = vote(two, ConsensusConfig(), telemetry=None)
    assert not blind.confirmed and "no telemetry" in (blind.reason or "")
    # two refused photos that read one symbol pair otherwise (each code passes its check): too close to call
    other = _changed(_changed(SEQ, (4,), 1), (9,), 3)
    split = [one, PhotoVote(1, "b", other, 0.5, conf, check_ok=True, lon=LON, lat=LAT, h=H, cycle_posterior=1.0)]
    undecided = vote(split, ConsensusConfig(), telemetry=(LON, LAT, H))
    assert not undecided.confirmed and "wrong with probability" in (undecided.reason or "")


def test_the_reading_model_is_fitted_by_kind_and_confidence() -> None:
    """Error rates per confidence bin never rise with confidence; photos far off their code count as garbage;
    the last rate (readings without confidences) is the kind's overall one."""
    rng = np.random.default_rng(5)
    photos = []
    for _ in range(300):
        conf = rng.uniform(0.3, 1.0, 19)
        wrong = rng.random(19) < 0.2 * (1.0 - conf)
        photos.append(("check_ok", "".join(str((int(c) + w) % 4) for c, w in zip(SEQ, wrong, strict=True)),
                       list(conf), SEQ))
    photos += [("check_ok", _changed(SEQ, tuple(range(10))), None, SEQ)] * 30
    far_off = sum(sum(a != b for a, b in zip(seq, SEQ, strict=True)) >= 4 for _, seq, _, _ in photos)
    model = fit_reading_model(photos)
    rates = model.symbol_error["check_ok"]
    assert set(model.symbol_error) == set(KINDS) and len(rates) == 8
    assert all(a >= b for a, b in zip(rates[:7], rates[1:7], strict=False))
    assert rates[0] > 0.1 > rates[6]
    assert far_off >= 30 and abs(model.garbage["check_ok"] - (far_off + 0.5) / 331) < 1e-3


def test_the_decoders_code_error_sorts_photos_into_kinds_that_weigh_differently() -> None:
    """A refused photo the decoder found likely right (code_error <= 0.1) is stronger evidence than one it doubted;
    an unknown code error (results.jsonl) counts as doubted."""
    assert photo_kind(True, True, True, 0.001) == "accepted"
    assert photo_kind(True, True, True, 0.01) == photo_kind(True, True, True, None) == "accepted_unsure"
    assert photo_kind(False, True, True, 0.05) == "check_ok_likely"
    assert photo_kind(False, True, True, 0.5) == photo_kind(False, True, True, None) == "check_ok"
    assert photo_kind(False, None, True, 0.05) == "filled_likely" and photo_kind(False, None, False, None) == "partial"
    assert photo_kind(False, False, True, 0.05) == "check_failed"
    conf = [0.995] * 19
    other = _changed(_changed(SEQ, (4,), 1), (9,), 3)

    def p_wrong(readers: str, dissent: str) -> float:
        m = DEFAULT_READING_MODEL
        photos = [(readers, SEQ), (readers, SEQ), (dissent, other)]
        post = code_posterior(((*m.photo_loglik(k, s, conf), m.garbage[k]) for k, s in photos), m.shared_by_led)
        assert post is not None and post.sequence == SEQ
        return post.p_wrong

    assert p_wrong("check_ok_likely", "check_ok") < 0.5 * p_wrong("check_ok", "check_ok_likely")


def test_a_failed_check_digits_repair_is_no_reading(tmp_path) -> None:
    """A photo whose check digit failed votes with the code as it read it: the decoder's repair (the likeliest change
    that restores the check) is undone, since photos that share a misreading are repaired alike."""
    from schemas.messages import DecodeResult
    from services.gcp_store.store import GcpStore, as_read

    read = _changed(SEQ, (13,), 3)  # LED 13 misread: the check fails
    repaired = _changed(read, (18,), 1)
    assert not sequence_check_ok(read) and sequence_check_ok(repaired)
    photo = DecodeResult(
        frame="f1", vehicle="v", status="decoded", sequence=repaired, check_ok=False, lon=LON, lat=LAT, h=H, t=1.0,
        read_sequence=read,
    )
    assert as_read(photo) == read and as_read(photo.model_copy(update={"check_ok": True})) == repaired
    # a results.jsonl line carries no read_sequence: the repair named in the decoder's reason is undone
    line = photo.model_copy(update={"read_sequence": None, "reason": (
        f"check digit mismatch (shown {read[0]}, data give 0); symbol 18 (confidence 0.91) repaired from {read[18]}"
        f" to {repaired[18]} by the check digit")})
    assert as_read(line) == read and as_read(line.model_copy(update={"reason": None})) == repaired
    with GcpStore(tmp_path / "gcp.sqlite") as store:
        store.ingest([photo], "test")
        assert store.conn.execute("SELECT sequence FROM observations").fetchone()[0] == read


def test_by_value_an_arm_tip_read_as_its_navigation_lights_colour_is_doubted_more() -> None:
    """LED 9 (rear right arm tip, beside the white navigation light): read white, its reading is far likelier wrong by
    value than by LED alone; read blue, likelier right. Other LEDs' readings keep about their LED's rate."""
    from services.gcp_store.posterior import DEFAULT_READING_MODEL as m

    def p_wrong(sequence: str, i: int, by_value: bool) -> float:
        table, _ = m.photo_loglik("check_ok", sequence, (0.95,) * 19, 150.0, by_value)
        return 1.0 - float(np.exp(table[i, ord(sequence[i]) - 48]))

    white, blue = "0" * 19, "0" * 9 + "3" + "0" * 9
    assert p_wrong(white, 9, True) > 2 * p_wrong(white, 9, False)
    assert p_wrong(blue, 9, True) < p_wrong(blue, 9, False) / 2
    assert p_wrong(white, 5, True) == pytest.approx(p_wrong(white, 5, False), rel=0.5)


def test_a_symbol_only_a_misreading_photo_read_against_another_is_not_confirmed_unverified() -> None:
    """Fresh hard flight 1842 h003 from results.jsonl: no photo accepted; two refused photos read LED 9 wrong alike,
    the nearer left LED 10 to its check digit, the farther (misreading LEDs 14 and 16 too) read LED 10 wrong with it,
    and a check-failed photo read LED 10 right. The joint posterior is sure of the wrong code; the one photo reading
    its LED 10, misreading others, against another photo's reading, is not enough. Read right by a photo that reads
    the whole code as it is, the same symbol stands."""
    wrong = "2211022211102021022"  # the truth reads 2 and 0 at 9 and 10
    lon = 114.3124562
    photos = [
        PhotoVote(0, "91 m", wrong, 0.35, tuple(0.0 if i == 10 else 1.0 for i in range(19)), lon=lon, lat=30.5842772, h=87.78),
        PhotoVote(1, "211 m", "2211020211102031122", 0.35, tuple(0.0 if i == 6 else 1.0 for i in range(19)),
                  lon=lon, lat=30.584482, h=90.5),
        PhotoVote(2, "128 m", "2211022210002021021", 0.2, check_ok=False, lon=lon, lat=30.5842752, h=87.76),
    ]
    at = (114.312466341, 30.584269001, 88.404)
    looser = ConsensusConfig(max_posterior_error=0.1)  # without views nor ranges 0.062 (with the views: 0.0035)
    unchecked = vote(photos, dataclasses.replace(looser, unverified_symbol_readers=0), telemetry=at)
    assert unchecked.confirmed and unchecked.sequence == wrong, unchecked.reason
    refused = vote(photos, looser, telemetry=at)
    assert not refused.confirmed and "symbol 10 is read as the code has it by 1 photo(s)" in (refused.reason or "")
    # read whole by a photo whose own check passed (refused for another reason), the same symbol stands; by a filled
    # one that results.jsonl alone describes, it does not: its check was spent on the fill and its known digits' 1.0
    # are the store's, not the decoder's (fresh11 1854 h006)
    clean = [photos[0], dataclasses.replace(photos[1], sequence=wrong, check_ok=True), photos[2]]
    assert vote(clean, looser, telemetry=at).confirmed
    filled = [photos[0], dataclasses.replace(photos[1], sequence=wrong), photos[2]]
    assert not vote(filled, looser, telemetry=at).confirmed
    measured = [photos[0], dataclasses.replace(photos[1], sequence=wrong, code_error=0.3), photos[2]]
    assert vote(measured, looser, telemetry=at).confirmed


def test_a_symbol_read_against_only_by_doubted_readings_or_by_a_photo_doubting_its_misreadings_stands() -> None:
    """Hard tuning flight s175 h012 (bus without partial readings): no photo accepted; a check-failed photo misreads
    symbol 13 surely, a refused one reads 13 right but symbols 6 and 18 wrong, each at 0.30. Each symbol the code has
    is read so by one photo against the other's reading; the refused photo's misreadings are ones it doubted, so it
    reads the code as it is wherever it was sure, and its doubted readings of 6 and 18 contradict nothing. Sure of
    them, it would misread others against the first photo's sure readings: not confirmed."""
    code = SEQ
    assert sequence_check_ok(code)
    at = (LON, LAT, H)
    sure = tuple(0.99 for _ in code)
    doubting = tuple(0.3 if i in (6, 18) else 0.99 for i in range(len(code)))
    photos = [
        PhotoVote(0, "119 m", _changed(code, (13,)), 0.2, sure, check_ok=False, lon=LON, lat=LAT, h=H),
        PhotoVote(1, "118 m", _changed(code, (6, 18)), 0.35, doubting, lon=LON, lat=LAT, h=H, code_error=0.3),
    ]
    looser = ConsensusConfig(max_posterior_error=0.1)
    unchecked = vote(photos, dataclasses.replace(looser, unverified_symbol_readers=0), telemetry=at)
    assert unchecked.confirmed and unchecked.sequence == code, unchecked.reason
    assert vote(photos, looser, telemetry=at).confirmed
    surer = [photos[0], dataclasses.replace(photos[1], symbol_confidence=sure)]
    surely = _thinly_read(Consensus(code, True, None, inliers=[0, 1]), surer, looser)
    assert surely is not None and "symbol 6 is read as the code has it by 1 photo(s)" in surely


def test_decoder_accepted_photos_reading_two_codes_are_not_settled_by_the_rules_majority() -> None:
    """Fresh hard flight 1867 h003 (bus): two decoder-accepted photos (46 and 118 m) read the arm tips 9 and 18 green
    as white alike, cancelling mod 4; a third accepted photo (138 m, surer) and a check-failed one read them right.
    The rules' majority of accepted weight gave the wrong code. Accepted photos that read two codes leave it to the
    joint posterior, which confirms no wrong code here."""
    wrong = _changed(SEQ, (9, 18), by=2)
    assert sequence_check_ok(wrong) and wrong != SEQ
    at = (LON, LAT, H)
    sure = (0.99,) * 19
    photos = [
        PhotoVote(0, "118 m", wrong, 1.0, sure, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H, code_error=0.005),
        PhotoVote(1, "46 m", wrong, 1.0, sure, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H, code_error=0.009),
        PhotoVote(2, "138 m", SEQ, 1.0, sure, accepted=True, check_ok=True, lon=LON, lat=LAT, h=H, code_error=0.0006),
        PhotoVote(3, "112 m", _changed(SEQ, (16,)), 0.2, sure, check_ok=False, lon=LON, lat=LAT, h=H),
    ]
    rules = vote(photos, ConsensusConfig(max_posterior_error=0), telemetry=at)
    assert not rules.confirmed and "decoder-accepted photos read two codes (138 m another, 2 this one)" in (rules.reason or "")
    result = vote(photos, ConsensusConfig(), telemetry=at)
    assert not (result.confirmed and result.sequence == wrong), result.reason
    # accepted photos that all read one code are confirmed by the rules as before
    agreeing = [photos[0], photos[1], dataclasses.replace(photos[2], sequence=wrong)]
    assert vote(agreeing, ConsensusConfig(max_posterior_error=0), telemetry=at).confirmed
