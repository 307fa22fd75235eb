"""Partial readings: a too_few_leds frame whose matched LEDs are sure sends the symbols it read (DecodeResult.symbols)."""

from __future__ import annotations

import cv2
import numpy as np
from colour_scenes import make_matches

from schemas.led_template import load_template
from schemas.results import DecodeResultLine
from services.colour import decode_matches
from services.colour.decode import DecodeConfig, layout_offset

TEMPLATE = load_template()


def test_two_hidden_leds_give_the_other_symbols_with_confidences_and_an_unchanged_line():
    matches, sequence = make_matches(hidden=(3, 11))
    result = decode_matches(matches, TEMPLATE)
    assert result.status == "too_few_leds" and result.sequence is None and not result.accepted
    assert result.check_ok is None and result.lon is None
    assert result.symbols == [None if i in (3, 11) else int(s) for i, s in enumerate(sequence)]
    conf = result.symbol_confidence
    assert conf is not None and len(conf) == 19 and conf[3] == conf[11] == 0.0
    assert all(0.8 <= c <= 1.0 for i, c in enumerate(conf) if i not in (3, 11))
    # results.md has no field for it: the line is the one a decoder without partial readings writes
    plain = decode_matches(matches, TEMPLATE, config=DecodeConfig(partial_min_leds=0))
    assert plain.symbols is None and plain.symbol_confidence is None
    line = result.result_line()
    assert set(line) == set(DecodeResultLine.model_fields)
    assert {k: v for k, v in line.items() if k != "ms"} == {k: v for k, v in plain.result_line().items() if k != "ms"}


def test_partial_confidence_is_the_full_reading_s_raised_to_the_calibrated_power():
    matches, _ = make_matches(hidden=(3, 11))
    raw = decode_matches(matches, TEMPLATE, config=DecodeConfig(partial_confidence_power=1.0)).symbol_confidence
    calibrated = decode_matches(matches, TEMPLATE).symbol_confidence
    assert raw is not None and calibrated is not None
    assert np.allclose(calibrated, np.asarray(raw) ** DecodeConfig().partial_confidence_power, atol=1e-3)


def test_too_few_matched_leds_send_no_partial_reading():
    hidden = tuple(range(1, 7))  # 13 of 19 matched, below partial_min_leds
    result = decode_matches(make_matches(hidden=hidden)[0], TEMPLATE)
    assert result.status == "too_few_leds" and result.symbols is None and result.symbol_confidence is None
    looser = decode_matches(make_matches(hidden=hidden)[0], TEMPLATE, config=DecodeConfig(partial_min_leds=13))
    assert looser.symbols is not None and sum(s is not None for s in looser.symbols) == 13


def test_a_layout_turned_against_the_link_s_yaw_sends_no_partial_reading():
    matches, _ = make_matches(hidden=(3, 11))
    turned = matches.roi.prior.model_copy(update={"yaw": matches.roi.prior.yaw + 20.0})
    rotation, residual = layout_offset(matches, TEMPLATE)
    assert abs(rotation) < 1.0 and residual < 0.05
    off = matches.model_copy(update={"roi": matches.roi.model_copy(update={"prior": turned})})
    assert abs(layout_offset(off, TEMPLATE)[0] + 20.0) < 1.0
    assert decode_matches(off, TEMPLATE).symbols is None
    no_yaw = matches.model_copy(update={"roi": matches.roi.model_copy(update={"prior": turned.model_copy(update={"yaw": None})})})
    assert decode_matches(no_yaw, TEMPLATE).symbols is None


def test_nodes_shifted_off_the_predicted_layout_send_no_partial_reading():
    matches, _ = make_matches(hidden=(3, 11))
    rng = np.random.default_rng(1)
    spacing = 9.0
    nodes = [None if p is None else (p[0] + rng.normal(0, 0.4 * spacing), p[1] + rng.normal(0, 0.4 * spacing)) for p in matches.nodes_px]
    shifted = matches.model_copy(update={"nodes_px": nodes})
    assert layout_offset(shifted, TEMPLATE)[1] > DecodeConfig().partial_max_residual
    assert decode_matches(shifted, TEMPLATE).symbols is None


def test_motion_blur_sends_no_partial_reading():
    matches, _ = make_matches(hidden=(3, 11), yaw=10.0)
    roi = matches.roi
    crop = np.frombuffer(roi.crop, np.uint8).reshape(roi.crop_height, roi.crop_width, 3)
    streak = np.zeros((15, 15), np.float32)
    streak[7, :] = 1.0 / 15
    blurred = matches.model_copy(update={"roi": roi.model_copy(update={"crop": cv2.filter2D(crop, -1, streak).tobytes()})})
    assert decode_matches(matches, TEMPLATE).symbols is not None
    result = decode_matches(blurred, TEMPLATE)
    assert result.status == "too_few_leds" and result.symbols is None


def test_a_bad_crop_leaves_the_too_few_leds_result_as_it_was():
    matches, _ = make_matches(hidden=(3, 11))
    broken = matches.model_copy(update={"roi": matches.roi.model_copy(update={"crop": b"\x00" * 10})})
    result = decode_matches(broken, TEMPLATE)
    assert result.status == "too_few_leds" and result.symbols is None and result.reason


def test_a_decode_reports_its_code_cycle_posterior_for_the_store():
    matches, _ = make_matches()
    sure = decode_matches(matches, TEMPLATE)
    assert sure.accepted and sure.cycle_posterior is not None and sure.cycle_posterior >= 0.99
    assert "cycle_posterior" not in sure.result_line()
