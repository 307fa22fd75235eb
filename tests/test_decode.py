"""Decode, recovery and verification of synthetic NodeMatches."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from colour_scenes import RIM_BGR, TARGET, make_matches, observer_pose

from lmuav.geometry import geodetic_to_enu
from schemas.led_template import load_template
from schemas.optical_code import DEFAULT_CODE, encode_position, half_cycle_tolerance_m, recover_position
from services.colour import classify_colours, decode_matches
from services.colour.decode import (
    DecodeConfig,
    VerifyConfig,
    led_features,
    position_likelihoods,
    prior_origin,
    repair_candidates,
)
from services.colour.features import CHROMA, FeatureConfig

TEMPLATE = load_template()


def _error_m(result, target=TARGET) -> float:
    return float(np.linalg.norm(geodetic_to_enu(result.lon, result.lat, result.h, *target)))


def test_clean_frame_decodes_to_the_encoded_position_and_is_accepted():
    matches, sequence = make_matches(prior_offset_m=(1.5, -2.0, 3.0))
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "decoded" and result.sequence == sequence
    assert result.check_ok is True and result.accepted is True and result.reason is None
    assert _error_m(result) < 0.01
    assert result.reprojection_px < 5
    line = result.result_line()
    assert set(line) == {
        "frame", "vehicle", "status", "leds_detected", "roi", "nodes_px", "sequence", "check_ok",
        "accepted", "lon", "lat", "h", "center_px", "reason", "ms",
    }  # fmt: skip
    assert len(line["nodes_px"]) == 19 and line["ms"] > 0


def test_projection_picks_the_cycle_when_the_prior_is_off_by_more_than_half_a_cycle():
    half_lon = half_cycle_tolerance_m(TARGET[1])[0]
    offset = (1.3 * half_lon, 0.5, 0.0)
    matches, sequence = make_matches(prior_offset_m=offset)
    naive = recover_position(sequence, matches.roi.prior.lon, matches.roi.prior.lat, matches.roi.prior.h)
    assert abs(naive.lon - TARGET[0]) > 5e-5, "the plain prior rule lands in the wrong cycle"
    result = decode_matches(matches, TEMPLATE)
    assert result.accepted, result.reason
    assert _error_m(result) < 0.01


def _misread(led: int):
    """A scene whose LED ``led`` has its rim painted one colour on: its check digit fails."""
    matches, sequence = make_matches()
    wrong = (int(sequence[led]) + 1) % 4
    spot = matches.roi.spots[matches.spot_of_led[led]]
    crop = np.frombuffer(matches.roi.crop, np.uint8).reshape(matches.roi.crop_height, matches.roi.crop_width, 3).copy()
    ox, oy = matches.roi.crop_origin
    for x, y in spot.pixels:
        if tuple(crop[y - oy, x - ox]) != (255, 255, 255):
            crop[y - oy, x - ox] = RIM_BGR[wrong]
    matches.roi.crop = crop.tobytes()
    return matches, wrong


def test_check_digit_failure_is_reported_and_never_accepted():
    matches, wrong = _misread(5)
    as_read = decode_matches(matches, TEMPLATE, config=DecodeConfig(repair_failed_check=False))
    assert as_read.status == "decoded" and as_read.sequence[5] == str(wrong)
    assert as_read.check_ok is False and as_read.accepted is False
    assert "check digit" in as_read.reason
    # a confidently wrong symbol: the repair changes another one, and the result stays refused
    result = decode_matches(matches, TEMPLATE)
    assert result.check_ok is False and result.accepted is False and "repaired" in result.reason
    assert sum(a != b for a, b in zip(result.sequence, as_read.sequence, strict=True)) == 1
    assert sum(map(int, result.sequence[1:])) % 4 == int(result.sequence[0])


def test_failed_check_without_a_prior_is_repaired_by_the_colours_alone():
    # no telemetry: no position to choose among repairs by, and nothing to recover the position with
    matches, _ = _misread(5)
    matches.roi.prior = None
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "decoded" and result.check_ok is False and result.accepted is False
    assert "repaired" in result.reason and "no telemetry prior" in result.reason
    assert sum(map(int, result.sequence[1:])) % 4 == int(result.sequence[0])


def test_failed_check_repairs_the_least_sure_symbol_but_never_accepts_it():
    _, sequence = make_matches()
    true, wrong = int(sequence[5]), (int(sequence[5]) + 2) % 4
    # LED 5's rim between its own colour and another: read as the other, with a low confidence
    rim = tuple(int(0.6 * w + 0.4 * t) for w, t in zip(RIM_BGR[wrong], RIM_BGR[true], strict=True))
    matches, _ = make_matches(led_rim={5: rim})
    as_read = decode_matches(matches, TEMPLATE, config=DecodeConfig(repair_failed_check=False))
    assert as_read.sequence[5] == str(wrong) and as_read.check_ok is False
    assert min(as_read.symbol_confidence) == as_read.symbol_confidence[5] < 0.8
    result = decode_matches(matches, TEMPLATE)
    assert result.sequence == sequence, "the check digit restores the doubtful symbol"
    assert result.check_ok is False and result.accepted is False
    assert f"symbol 5 (confidence {as_read.symbol_confidence[5]:.2f}) repaired from {wrong} to {true}" in result.reason
    assert result.read_sequence == as_read.sequence and as_read.read_sequence is None, "the code as read is kept"
    assert _error_m(result) < 0.01, "the position is recovered from the repaired code"


def test_error_that_passes_mod4_is_caught_by_projection_and_range():
    true_seq = encode_position(*TARGET)
    # top height digit +1 and top latitude digit -1: the check digit still passes
    seq = list(true_seq)
    seq[12] = str((int(seq[12]) + 1) % 4)
    seq[6] = str((int(seq[6]) - 1) % 4)
    wrong = "".join(seq)
    assert sum(map(int, wrong[1:])) % 4 == int(wrong[0])
    matches, _ = make_matches(wrong)
    matches_true, _ = make_matches(true_seq)
    matches.center_px, matches.nodes_px = matches_true.center_px, matches_true.nodes_px
    as_read = decode_matches(matches, TEMPLATE, config=DecodeConfig(position_rounds=0))
    assert as_read.sequence == wrong and as_read.check_ok is True
    # with the position's weighing too (which may move a digit of the wrong code, then repaired back): never accepted
    for result in (as_read, decode_matches(matches, TEMPLATE)):
        assert result.accepted is False
        assert "projects" in result.reason or "range" in result.reason or "prior" in result.reason


def test_one_hidden_data_led_is_filled_from_the_check_digit():
    matches, sequence = make_matches(hidden=(9,))
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "decoded" and result.sequence == sequence
    assert result.check_ok is None
    assert result.nodes_px[9] is None
    # no check digit left: any symbol error makes the code wrong, so every symbol read must be sure
    assert 0 < result.code_error <= DecodeConfig().max_code_error
    assert result.accepted is True and "filled" in result.reason
    distrusting = decode_matches(matches, TEMPLATE, config=DecodeConfig(accept_filled=False))
    assert distrusting.accepted is False and "filled from the check digit" in distrusting.reason
    strict = decode_matches(matches, TEMPLATE, config=DecodeConfig(max_code_error=result.code_error / 2))
    assert strict.accepted is False and "code wrong with probability" in strict.reason
    unfilled = decode_matches(matches, TEMPLATE, config=DecodeConfig(fill_hidden_digit=False))
    assert unfilled.status == "too_few_leds" and unfilled.accepted is False


def test_a_filled_code_weighs_its_high_order_digits_by_the_position_they_give():
    _, sequence = make_matches(prior_offset_m=(1.0, -1.5, 2.0))
    true, wrong = int(sequence[13]), (int(sequence[13]) + 2) % 4
    # LED 13 (height's 10.24 m digit) read surely as another colour, LED 5 hidden and filled from the check digit
    matches, _ = make_matches(prior_offset_m=(1.0, -1.5, 2.0), led_rim={13: _mix(wrong, true, 0.7)}, hidden=(5,))
    colour_only = decode_matches(matches, TEMPLATE, config=DecodeConfig(position_rounds=0))
    weighed = decode_matches(matches, TEMPLATE)
    assert colour_only.check_ok is None and weighed.check_ok is None and weighed.sequence == colour_only.sequence != sequence
    # the colour alone claims the code right; the position the digits give says otherwise
    assert colour_only.code_error < DecodeConfig().max_code_error < weighed.code_error
    assert weighed.accepted is False and "code wrong with probability" in weighed.reason
    # a filled code the position agrees with stays accepted
    clean, _ = make_matches(prior_offset_m=(1.0, -1.5, 2.0), hidden=(5,))
    result = decode_matches(clean, TEMPLATE)
    assert result.sequence == sequence and result.accepted is True, result.reason


def test_hidden_check_led_or_two_hidden_leds_are_too_few():
    for hidden in ((0,), (3, 11)):
        matches, _ = make_matches(hidden=hidden)
        result = decode_matches(matches, TEMPLATE)
        assert result.status == "too_few_leds" and result.sequence is None and not result.accepted


def test_motion_blur_longer_than_the_led_spacing_raises_the_code_error_through_the_error_model():
    matches, sequence = make_matches(yaw=10.0)
    roi = matches.roi
    crop = np.frombuffer(roi.crop, np.uint8).reshape(roi.crop_height, roi.crop_width, 3)
    streak = np.zeros((15, 15), np.float32)
    streak[7, :] = 1.0 / 15  # a horizontal streak of 15 px: the LED spacing is 9 px here
    blurred = cv2.filter2D(crop, -1, streak)
    blurred_matches = matches.model_copy(update={"roi": roi.model_copy(update={"crop": blurred.tobytes()})})
    sharp, result = decode_matches(matches, TEMPLATE), decode_matches(blurred_matches, TEMPLATE)
    assert sharp.accepted and result.sequence == sequence and result.accepted, result.reason
    assert result.code_error > 100 * sharp.code_error
    # the streak is the error model's input: without it the blurred frame's code error is lower
    unstreaked = DecodeConfig(error_model=replace(DecodeConfig().error_model, streak=0.0))
    assert decode_matches(blurred_matches, TEMPLATE, config=unstreaked).code_error < result.code_error
    # and no surer limit of its own: a streaked code whose error is 1-2 % (a model weighing the streak more) is accepted
    heavier = DecodeConfig(error_model=replace(DecodeConfig().error_model, streak=3.75))
    doubtful = decode_matches(blurred_matches, TEMPLATE, config=heavier)
    assert 0.01 < doubtful.code_error < heavier.max_code_error and doubtful.accepted, doubtful.reason


def test_one_doubtful_symbol_the_check_digit_vouches_for_is_accepted():
    """A white LED tinted green (confidence 0.5) in an otherwise clear code that passes its check: for the code to be
    wrong another symbol would have to be wrong too, in a way that cancels in mod 4."""
    _, plain = make_matches(seed=1)
    digits = [int(c) for c in plain]
    digits[4] = 0
    digits[0] = sum(digits[1:]) % 4
    sequence = "".join(map(str, digits))
    matches, _ = make_matches(sequence, led_rim={4: (220, 230, 200)}, seed=1)
    result = decode_matches(matches, TEMPLATE)
    assert result.sequence == sequence and result.check_ok is True
    assert result.symbol_confidence[4] <= 0.6 and min(result.symbol_confidence[:4] + result.symbol_confidence[5:]) > 0.9
    assert result.accepted is True and result.code_error < 0.01
    strict = decode_matches(matches, TEMPLATE, config=DecodeConfig(max_code_error=result.code_error / 2))
    assert not strict.accepted and "least sure: symbol 4, colour unclear" in strict.reason


def test_a_symbol_read_against_the_check_digit_is_never_accepted():
    matches, _ = make_matches(led_rim={4: (195, 200, 60)}, seed=1)  # cyan: between green and blue
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "decoded" and not result.accepted and result.check_ok is False
    assert result.code_error is None and "symbol 4" in result.reason


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"crop": None}, "no crop"),
        ({"crop": b"\x00" * 10}, "bytes"),
    ],
)
def test_bad_roi_gives_status_error_with_a_reason(edit, message):
    matches, _ = make_matches()
    matches.roi = matches.roi.model_copy(update=edit)
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "error" and message in result.reason and not result.accepted


def test_bad_spot_index_and_upstream_status_pass_through():
    matches, _ = make_matches()
    matches.spot_of_led = [99] + matches.spot_of_led[1:]
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "error" and "spot 99" in result.reason
    matches, _ = make_matches()
    matches.status, matches.reason = "no_target", "no telemetry within 2 s"
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "no_target" and result.reason == "no telemetry within 2 s"


def test_missing_pose_decodes_but_is_not_accepted():
    matches, sequence = make_matches()
    matches.roi.pose = None
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "decoded" and result.sequence == sequence and result.check_ok
    assert not result.accepted and "pose" in result.reason


def _with_homography(matches):
    import cv2

    src = TEMPLATE.xy_units().astype(np.float64)
    dst = np.array([(s.x, s.y) for s in (matches.roi.spots[j] for j in matches.spot_of_led)], np.float64)
    h, _ = cv2.findHomography(src, dst, 0)
    matches.homography = h.tolist()
    return matches


def _shift_spot(matches, led: int, dx: float, dy: float = 0.0) -> None:
    j = matches.spot_of_led[led]
    spot = matches.roi.spots[j]
    matches.roi.spots[j] = spot.model_copy(update={"x": spot.x + dx, "y": spot.y + dy})


def test_residual_of_an_unambiguous_node_lowers_its_symbol_only_by_its_observed_error_rate():
    matches, sequence = make_matches()
    matches = _with_homography(matches)
    _shift_spot(matches, 7, 2.0)
    matches.confidence[7] = 0.6  # a large residual, but the spot is its LED's beyond doubt
    result = decode_matches(matches, TEMPLATE)
    assert result.sequence == sequence and result.accepted is True
    assert 0.8 <= result.symbol_confidence[7] <= 1 - 0.2 * 0.4 + 1e-9
    assert min(result.symbol_confidence[:7] + result.symbol_confidence[8:]) > result.symbol_confidence[7]


def test_node_confidence_counts_in_full_when_another_spot_competes_or_the_whole_frame_is_unsure():
    base, _ = make_matches()
    base = _with_homography(base)
    glinted = base.model_copy(deep=True)
    led = glinted.roi.spots[glinted.spot_of_led[7]]
    glint = led.model_copy(update={"x": led.x - 1.0, "y": led.y + 1.0})
    _shift_spot(glinted, 7, 2.0)
    glinted.confidence[7] = 0.6
    glinted.roi.spots = [*glinted.roi.spots, glint]
    result = decode_matches(glinted, TEMPLATE)
    assert not result.accepted and result.symbol_confidence[7] <= 0.6
    assert "symbol 7 LED match uncertain" in result.reason
    unsure = base.model_copy(deep=True)
    unsure.confidence = [0.6] * TEMPLATE.n_leds  # e.g. the symmetry hypothesis is doubtful
    result = decode_matches(unsure, TEMPLATE)
    assert not result.accepted and max(result.symbol_confidence) <= 0.6


def test_without_a_homography_the_matcher_confidence_is_the_bound():
    matches, _ = make_matches()
    matches.confidence[7] = 0.6
    result = decode_matches(matches, TEMPLATE)
    assert not result.accepted and result.symbol_confidence[7] <= 0.6


def test_a_spot_pulled_by_a_light_beside_it_is_read_around_its_projection():
    """A white navigation light a quarter spacing outside a green LED in the middle of an arm merges with its spot
    and pulls its centroid outwards; read around the LED's projection, from the half away from the pull, it stays green."""
    template = TEMPLATE
    sequence = "0" * 13 + "2" + "0" * 5
    matches, _ = make_matches(sequence, radius=3.5, core=1.0)
    roi = matches.roi
    crop = np.frombuffer(roi.crop, np.uint8).reshape(roi.crop_height, roi.crop_width, 3).copy()
    x0, y0 = roi.crop_origin
    led13 = roi.spots[matches.spot_of_led[13]]
    led12 = roi.spots[matches.spot_of_led[12]]
    out = np.array([led13.x - led12.x, led13.y - led12.y])
    nav = np.array([led13.x, led13.y]) + 0.3 * out
    ys, xs = np.mgrid[0 : crop.shape[0], 0 : crop.shape[1]]
    glow = 255 * np.exp(-((xs + x0 - nav[0]) ** 2 + (ys + y0 - nav[1]) ** 2) / (2 * 1.6**2))
    crop = np.clip(crop + glow[..., None], 0, 255).astype(np.uint8)
    xy = np.array([led.xy for led in template.leds], dtype=np.float64)
    px = np.array([(s.x, s.y) for s in (roi.spots[i] for i in matches.spot_of_led)], dtype=np.float64)
    homography, _ = cv2.findHomography(xy, px)
    spots = list(roi.spots)
    spots[matches.spot_of_led[13]] = led13.model_copy(update={"x": led13.x + 0.12 * out[0], "y": led13.y + 0.12 * out[1]})
    pulled = matches.model_copy(
        update={"roi": roi.model_copy(update={"crop": crop.tobytes(), "spots": spots}), "homography": homography.tolist()}
    )
    _, plain = led_features(pulled, FeatureConfig())
    indices, around = led_features(pulled, FeatureConfig(), template)
    k = indices.index(13)
    assert around[k, CHROMA][1] > plain[k, CHROMA][1] + 0.05
    assert classify_colours(around).symbols[k] == 2


def _likeliest_repair(symbols: list[int], truth) -> str:
    repaired = list(symbols)
    for led, value in repair_candidates(symbols, truth)[0][1]:
        repaired[led] = value
    return "".join(map(str, repaired))


def test_failed_check_is_repaired_where_a_misreading_most_probably_happened():
    from services.colour.reliability import SymbolErrorModel, true_colour_blocks, true_colour_marginals

    model = SymbolErrorModel()
    # check digit 0, data sum 2: the check fails by 2; LED 3 read white would have to be green, LED 9 read red blue
    symbols = [0] + [0] * 18
    symbols[9] = 1
    symbols[12] = 1  # data sum 2
    errors = {i: 1e-4 for i in range(19)}
    errors[3] = 0.05  # a wrong white was green 70 % of the time on the tuning flights
    errors[9] = 0.06  # a wrong red was blue 24 % of the time: less sure, yet the less likely explanation
    repaired = _likeliest_repair(symbols, true_colour_marginals(true_colour_blocks(symbols, errors, model)))
    assert repaired[3] == "2" and repaired[9] == "1", repaired
    assert sum(map(int, repaired[1:])) % 4 == int(repaired[0])
    # a much surer white gives way to the red
    errors[3], errors[9] = 0.01, 0.06
    repaired = _likeliest_repair(symbols, true_colour_marginals(true_colour_blocks(symbols, errors, model)))
    assert repaired[9] == "3" and repaired[3] == "0"
    # two whites leaning hard towards blue (+3 each: +2 mod 4, what the check needs) are likelier together than any
    # single sure symbol changed alone
    errors = {i: 1e-4 for i in range(19)}
    errors[5] = errors[6] = 0.6
    towards = {5: 3, 6: 3}
    truth = true_colour_marginals(true_colour_blocks(symbols, errors, model, towards=towards))
    repaired = _likeliest_repair(symbols, truth)
    assert (repaired[5], repaired[6]) == ("3", "3") and sum(a != str(b) for a, b in zip(repaired, symbols, strict=True)) == 2
    assert sum(map(int, repaired[1:])) % 4 == int(repaired[0])


def test_a_failed_check_is_repaired_by_the_likeliest_change_whose_position_lands_on_the_array():
    _, sequence = make_matches(prior_offset_m=(1.0, -1.5, 2.0))
    # LED 13 (height's 10.24 m digit) read two colours off with its rim mostly the wrong colour, LED 5 slightly doubtful:
    # without the position's weighing of the digits the likeliest repair changes a sure low-order LED instead
    true, wrong = int(sequence[13]), (int(sequence[13]) + 2) % 4
    five, five_wrong = int(sequence[5]), (int(sequence[5]) + 2) % 4
    matches, _ = make_matches(prior_offset_m=(1.0, -1.5, 2.0), led_rim={13: _mix(wrong, true, 0.7), 5: _mix(five_wrong, five, 0.3)})
    colour_only = DecodeConfig(position_rounds=0, repair_candidates=1)
    likeliest = decode_matches(matches, TEMPLATE, config=colour_only)
    assert likeliest.sequence != sequence and "projects" in likeliest.reason
    result = decode_matches(matches, TEMPLATE, config=replace(colour_only, repair_candidates=8))
    assert result.sequence == sequence and "symbol 13 (confidence" in result.reason and "projects" not in result.reason
    assert result.check_ok is False and result.accepted is False, "a repaired code is never accepted"
    assert _error_m(result) < 0.01
    # a change that does not move the position keeps the likeliest's order
    ranked = repair_candidates([int(c) for c in likeliest.sequence], {i: np.eye(4)[int(likeliest.sequence[i])] * 0.9 + 0.025 for i in range(19)}, 5)
    assert len(ranked) == 5 and [odds for odds, _ in ranked] == sorted((odds for odds, _ in ranked), reverse=True)


def _mix(a: int, b: int, share: float) -> tuple[int, int, int]:
    """A rim ``share`` of colour ``a``'s and the rest colour ``b``'s."""
    return tuple(int(share * p + (1 - share) * q) for p, q in zip(RIM_BGR[a], RIM_BGR[b], strict=True))


@pytest.mark.parametrize("led", [6, 12])
def test_a_top_digit_misread_by_half_a_cycle_is_read_by_the_position_it_gives(led):
    # latitude's top digit steps 11.4 m of a 45.5 m cycle, height's 41 m of 164 m: read two colours on, the code lands
    # half a cycle off, where the other axes' best cycles no longer hold; the position weighs each axis's digits in
    # every combination of the axes' cycles (with only the others' best cycle it did not read them back)
    pose = observer_pose(altitude_m=70.0)
    _, sequence = make_matches(pose=pose)
    true, wrong = int(sequence[led]), (int(sequence[led]) + 2) % 4
    matches, _ = make_matches(pose=pose, prior_offset_m=(0.0, 2.0, 1.0), led_rim={led: _mix(wrong, true, 0.6)})
    colour_only = decode_matches(matches, TEMPLATE, config=DecodeConfig(position_rounds=0, repair_failed_check=False))
    assert colour_only.sequence[led] == str(wrong) and colour_only.check_ok is False
    result = decode_matches(matches, TEMPLATE)
    assert result.sequence == sequence and result.check_ok is True and result.accepted is True, result.reason
    assert f"symbol {led} read {wrong}, {true} by the position it gives" in result.reason
    assert _error_m(result) < 0.01


def test_a_misread_high_order_digit_is_read_by_the_position_it_gives():
    _, sequence = make_matches(prior_offset_m=(1.0, -1.5, 2.0))
    # LED 13 carries the second height digit (10.24 m a step): its rim half-way to another colour reads as that one
    true, wrong = int(sequence[13]), (int(sequence[13]) + 2) % 4
    rim = tuple(int(0.6 * w + 0.4 * t) for w, t in zip(RIM_BGR[wrong], RIM_BGR[true], strict=True))
    matches, _ = make_matches(prior_offset_m=(1.0, -1.5, 2.0), led_rim={13: rim})
    colour_only = decode_matches(matches, TEMPLATE, config=DecodeConfig(verify=VerifyConfig(likelihood_min_step_m=0.0)))
    assert colour_only.check_ok is False and colour_only.accepted is False
    result = decode_matches(matches, TEMPLATE)
    assert result.sequence == sequence and result.check_ok is True, result.reason
    assert result.accepted is True and f"symbol 13 read {wrong}, {true} by the position it gives" in result.reason
    # its confidence is the posterior of the value the position chose, not the confidence of the colour it was read as
    assert 0.5 < result.symbol_confidence[13] < colour_only.symbol_confidence[13]
    assert _error_m(result) < 0.01
    # the position weighs only digits that move it by metres, and never outweighs a sure colour
    likelihood = position_likelihoods([int(c) for c in sequence], matches, TEMPLATE, prior_origin(matches.roi.prior, TEMPLATE),
                                      DEFAULT_CODE, VerifyConfig())  # fmt: skip
    assert set(likelihood) == {(1,), (6, 7), (12, 13, 14)}
    assert all(v.max() == 1.0 and v.min() >= VerifyConfig().likelihood_floor for v in likelihood.values())
    # from 25 m, with the flight's attitude known to half a degree, the 0.6-0.7 m digits move the image by a sigma
    near, _ = make_matches(pose=observer_pose(altitude_m=25.0), prior_offset_m=(1.0, -1.5, 2.0))
    fitted = VerifyConfig(attitude_sigma_deg=0.5, attitude_bias_cov=tuple(tuple(0.01 * (i == j) for j in range(3)) for i in range(3)))
    for config, keys in ((fitted, {(1, 2), (6, 7, 8), (12, 13, 14, 15)}), (replace(fitted, likelihood_near_sigmas=0.0), set(likelihood))):
        assert set(position_likelihoods([int(c) for c in sequence], near, TEMPLATE, prior_origin(near.roi.prior, TEMPLATE), DEFAULT_CODE,
                                        config)) == keys  # fmt: skip
