"""Per-symbol error rates and the probability that a code passing its check digit is wrong."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from schemas.led_template import load_template
from services.colour.reliability import (
    SymbolErrorModel,
    arm_tips,
    code_error,
    light_groups,
    lights_seen,
    symbol_error_features,
    true_colour_blocks,
    true_colour_marginals,
)

MODEL = SymbolErrorModel()


def symbol_error_rates(*inputs: object) -> np.ndarray:
    """(n,) P(wrong) of each read symbol, as the decoder computes it: the model over its feature rows."""
    return MODEL.rates(symbol_error_features(*inputs, model=MODEL))


def _brute_force(symbols: list[int], errors: dict[int, float], pair: tuple[int, int] | None = None) -> float:
    """P(wrong | the true code passes the check), by enumerating every true code (check digit first). The two LEDs of
    ``pair`` (both read white) err jointly: given the more doubtful one wrong, the other is wrong with ``shared_light``."""
    confusion, shared = np.asarray(MODEL.confusion), MODEL.shared_light
    leds = sorted(errors)
    right = passing = 0.0
    for truth in itertools.product(range(4), repeat=len(leds)):
        code = dict(zip(leds, truth, strict=True))
        if code[0] != sum(v for k, v in code.items() if k != 0) % 4:
            continue
        p = 1.0
        for led in leds:
            if pair is None or led not in pair:
                read, e = symbols[led], errors[led]
                p *= 1 - e if code[led] == read else e * confusion[read, code[led]]
        if pair is not None:
            first, other = sorted(pair, key=lambda led: -errors[led])
            first_wrong, other_wrong = code[first] != 0, code[other] != 0
            other_rate = shared + (1 - shared) * errors[other] if first_wrong else errors[other]
            p *= (errors[first] * confusion[0, code[first]] if first_wrong else 1 - errors[first]) * (
                other_rate * confusion[0, code[other]] if other_wrong else 1 - other_rate
            )
        passing += p
        right += p if all(code[k] == symbols[k] for k in leds) else 0.0
    return 1 - right / passing


def test_code_error_is_the_posterior_over_every_true_code_that_passes_the_check():
    rng = np.random.default_rng(3)
    for _ in range(20):
        data = rng.integers(0, 4, 5).tolist()
        symbols = [sum(data) % 4, *data]
        errors = {i: float(e) for i, e in enumerate(rng.uniform(0.001, 0.4, 6))}
        assert code_error(symbols, errors) == pytest.approx(_brute_force(symbols, errors), rel=1e-9, abs=1e-12)


def test_one_doubtful_symbol_is_vouched_for_by_the_check_but_two_that_cancel_are_not():
    symbols = [0] * 19  # all white; a white read wrong was mostly a green (shift 2)
    sure = {i: 0.001 for i in range(19)}
    one = code_error(symbols, {**sure, 4: 0.3})
    two = code_error(symbols, {**sure, 4: 0.3, 11: 0.3})
    assert one < 0.005 < 0.05 < two
    # the same two doubtful symbols whose likely errors do not cancel (red read as white, shift 1, twice = 2)
    reds = [1] * 19
    reds[0] = sum(reds[1:]) % 4
    assert code_error(reds, {**sure, 4: 0.3, 11: 0.3}) < two


def test_white_tips_beside_one_light_err_jointly():
    assert light_groups(load_template("lmuav-x4-19").xy_units()) == [(4, 5), (13, 14)]
    rng = np.random.default_rng(5)
    for _ in range(10):
        data = rng.integers(0, 4, 5).tolist()
        data[2] = data[3] = 0
        symbols = [sum(data) % 4, *data]
        errors = {i: float(e) for i, e in enumerate(rng.uniform(0.001, 0.4, 6))}
        joint = code_error(symbols, errors, groups=[(3, 4)])
        assert joint == pytest.approx(_brute_force(symbols, errors, (3, 4)), rel=1e-9, abs=1e-12)
    # fresh flight 2039 frame 1: two greens beside the rear-left light read white, one doubtful; passes alone, not jointly
    symbols = [0] * 19
    errors = {**{i: 0.0003 for i in range(19)}, 13: 0.0138, 14: 0.2087}
    alone = code_error(symbols, errors)
    jointly = code_error(symbols, errors, groups=[(13, 14)])
    assert alone < 0.02 < jointly
    # no joint error unless every LED of the group reads white
    symbols[13] = 2
    assert code_error(symbols, errors, groups=[(13, 14)]) == pytest.approx(code_error(symbols, errors))


def test_a_filled_code_is_right_only_if_every_symbol_read_is():
    errors = {i: 0.01 for i in range(1, 19) if i != 7}
    assert code_error([0] * 19, errors, filled=True) == pytest.approx(1 - 0.99**17)


def test_error_rates_fall_with_confidence_and_are_highest_for_white_readings_that_lean_towards_a_colour():
    conf = np.array([0.5, 0.9, 0.99, 0.999])
    for colour in range(4):
        rates = symbol_error_rates(np.full(4, colour), conf, np.ones(4, bool), np.zeros(4, bool), 6.0)
        assert (np.diff(rates) < 0).all()
    by_colour = symbol_error_rates(np.arange(4), np.full(4, 0.99), np.ones(4, bool), np.zeros(4, bool), 6.0)
    assert by_colour[2] == by_colour.min()
    leaning = MODEL.rates(symbol_error_features(np.zeros(3, int), np.full(3, 0.99), np.ones(3, bool), np.zeros(3, bool), 6.0,
                                                model=MODEL, radius=np.array([0.0, 0.35, 0.35]), nearest_hue=np.array([2, 3, 2])))  # fmt: skip
    whites = symbol_error_rates(np.zeros(3, int), np.full(3, 0.99), np.ones(3, bool), np.zeros(3, bool), 6.0)
    assert leaning[0] == whites[0] and leaning[1] > whites.max(), "a white that leans towards a colour is doubtful"
    assert leaning[2] > 3 * leaning[1], "far greens wash out to white most"
    tip = symbol_error_rates(np.zeros(2, int), np.full(2, 0.99), np.ones(2, bool), np.array([False, True]), 6.0)
    beside = symbol_error_rates(np.zeros(2, int), np.full(2, 0.99), np.ones(2, bool), np.array([False, True]), 6.0, True)
    assert tip[1] > tip[0] and beside[1] > tip[1] and beside[0] == tip[0]
    far = symbol_error_rates(np.zeros(1, int), np.full(1, 0.99), np.ones(1, bool), np.ones(1, bool), 20.0)
    assert far[0] < tip[1], "an arm tip at long range (small spacing) is misread more often"
    glow = MODEL.rates(symbol_error_features(np.arange(4), np.full(4, 0.99), np.ones(4, bool), np.zeros(4, bool), 6.0,
                                             model=MODEL, glow=0.3))  # fmt: skip
    assert glow[0] > by_colour[0] and (glow[1:] == by_colour[1:]).all(), "the halos' glow makes whites doubtful, not colours"


def test_lights_beside_the_arm_tips_are_seen_from_a_pulled_or_an_extra_spot():
    template = load_template()
    xy = template.xy_units() * 6.0 + 100.0  # LED spacing 6 px
    tips = arm_tips(template.xy_units())
    assert sorted(np.flatnonzero(tips).tolist()) == [4, 5, 9, 13, 14, 18]
    spot_of_led: list[int | None] = list(range(19))
    assert not lights_seen(xy, spot_of_led, xy, tips, 6.0)
    outward = (xy[9] - xy.mean(axis=0)) / np.linalg.norm(xy[9] - xy.mean(axis=0))
    pulled = xy.copy()
    pulled[9] += 0.15 * 6.0 * outward
    assert lights_seen(pulled, spot_of_led, xy, tips, 6.0)
    extra = np.vstack([xy, xy[13] + 0.3 * 6.0 * (xy[13] - xy.mean(axis=0)) / np.linalg.norm(xy[13] - xy.mean(axis=0))])
    assert lights_seen(extra, spot_of_led, xy, tips, 6.0)
    inside = np.vstack([xy, xy[13] - 0.3 * 6.0 * (xy[13] - xy.mean(axis=0)) / np.linalg.norm(xy[13] - xy.mean(axis=0))])
    assert not lights_seen(inside, spot_of_led, xy, tips, 6.0)


def test_other_evidence_on_some_symbols_weighs_the_code_jointly():
    rng = np.random.default_rng(11)
    confusion = np.asarray(MODEL.confusion)
    for _ in range(10):
        data = rng.integers(0, 4, 5).tolist()
        read = [sum(data) % 4, *data]
        errors = {i: float(e) for i, e in enumerate(rng.uniform(0.001, 0.4, 6))}
        weight = rng.uniform(0.001, 1.0, (4, 4))
        # the code taken: LED 2 (and 3) as the evidence's best joint value where that keeps the check passing
        chosen = list(read)
        chosen[2], chosen[3] = np.unravel_index(int(np.argmax(weight)), weight.shape)
        chosen[1] = (chosen[1] + (read[2] + read[3] - chosen[2] - chosen[3])) % 4
        right = passing = 0.0
        for truth in itertools.product(range(4), repeat=6):
            if truth[0] != sum(truth[1:]) % 4:
                continue
            p = weight[truth[2], truth[3]]
            for led in range(6):
                p *= 1 - errors[led] if truth[led] == read[led] else errors[led] * confusion[read[led], truth[led]]
            passing += p
            right += p * (list(truth) == [int(c) for c in chosen])
        got = code_error([int(c) for c in chosen], errors, likelihood={(2, 3): weight}, read=read)
        assert got == pytest.approx(1 - right / passing, rel=1e-9, abs=1e-12)


def test_a_wrong_white_is_mostly_the_colour_it_leans_towards():
    errors = {1: 0.3, 2: 0.3}
    plain = true_colour_marginals(true_colour_blocks([0, 0, 0], errors, MODEL))
    leaning = true_colour_marginals(true_colour_blocks([0, 0, 0], errors, MODEL, towards={1: 3, 2: 2}))
    assert plain[1][2] > plain[1][3], "unleaning, a wrong white is most often a washed-out green"
    assert leaning[1][3] == pytest.approx(0.3 * (MODEL.white_towards + (1 - MODEL.white_towards) * MODEL.confusion[0][3]))
    assert leaning[1][3] > leaning[1][2] and leaning[2][2] > plain[2][2]
    assert leaning[1][0] == plain[1][0] == pytest.approx(0.7), "the lean moves where the error goes, not how likely it is"


def test_far_washed_out_streaked_readings_and_readings_lacking_a_colour_are_doubtful():
    def rates(symbols: list[int], spacing: float = 6.0, **kw: object) -> np.ndarray:
        n = len(symbols)
        return MODEL.rates(symbol_error_features(np.array(symbols), np.full(n, 0.99), np.ones(n, bool), np.zeros(n, bool), spacing,
                                                 model=MODEL, **kw))  # fmt: skip

    code = [0, 1, 2, 3, 0, 1, 2, 3]
    near, far = rates(code, 8.0), rates(code, 3.5)
    assert (far > 1.5 * near).all(), "the same reading is less sure at a third of the LED spacing (hard tuning flights: 1.5 -> 12.8 % wrong)"
    assert (rates(code, streak=0.4) > rates(code)).all(), "motion blur mixes adjacent LEDs"
    washed = rates(code, radius=np.array([0.0, 1.0, 0.5, 1.0, 0.0, 1.0, 1.0, 1.0]))
    assert washed[2] > rates(code)[2] and washed[1] == rates(code)[1], "a colour read off a nearly white rim is doubtful"
    no_white = [1, 1, 2, 3, 2, 1, 2, 3]
    radius = np.array([1.0, 1.0, 0.5, 1.0, 0.5, 1.0, 1.0, 1.0])
    assert rates(no_white, radius=radius)[4] > rates([0, *no_white[1:]], radius=radius)[4], "whites with no white cluster take a hue"
    assert (rates([1, 1, 2, 2, 1, 1, 2, 2]) > rates([1, 1, 2, 3, 1, 1, 2, 3])[[0, 1, 2, 2, 4, 5, 6, 6]]).all(), "lacking colours"
