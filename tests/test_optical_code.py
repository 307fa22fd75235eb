"""The optical code against the spec's Table 4 vectors, property tests and the errors users see."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lmuav.errors import UserError
from schemas.optical_code import (
    DEFAULT_CODE,
    CodeConfig,
    CodeError,
    encode_details,
    encode_position,
    group_sequence,
    half_cycle_tolerance_m,
    parse_sequence,
    recover_position,
    sequence_check_ok,
    sequence_of,
    split_sequence,
    symbols_of,
    to_base4,
)

# (prior lon, lat, h), (L' lon, lat, h), (q lon, lat, h), recovered (lon, lat, h): shared/spec/README.md
TABLE4 = [
    ((113.9065568, 29.7940299, 158.13), (957, 1229, 15857), (1112368, 72739, 0), (113.9065789, 29.7940173, 158.57)),
    ((113.906561, 29.7940286, 40.33), (453, 1177, 3962), (1112368, 72739, 0), (113.9065285, 29.7940121, 39.62)),
]


def _sequence_from_low(low: tuple[int, int, int]) -> str:
    data = "".join(to_base4(v, n) for v, n in zip(low, DEFAULT_CODE.digits, strict=True))
    return str(sum(map(int, data)) % 4) + data


@pytest.mark.parametrize(("prior", "low", "quotient", "recovered"), TABLE4)
def test_table4_recovery(prior, low, quotient, recovered) -> None:
    rec = recover_position(_sequence_from_low(low), *prior)
    assert rec.low == low
    assert rec.quotient == quotient
    assert (rec.lon, rec.lat, rec.h) == pytest.approx(recovered, abs=1e-9)
    assert rec.check_ok


@pytest.mark.parametrize(("prior", "low", "quotient", "recovered"), TABLE4)
def test_table4_encoding_of_recovered_position(prior, low, quotient, recovered) -> None:
    enc = encode_details(*recovered)
    assert enc.low == low
    assert enc.quotient == quotient
    assert enc.sequence == _sequence_from_low(low)


@pytest.mark.parametrize(
    ("grouped", "ok"),
    [("0 10223 111021 0331322", True), ("3 11333 312200 1022201", True), ("0 10223 123021 0331322", False)],
)
def test_table4_check_digits(grouped: str, ok: bool) -> None:
    seq = parse_sequence(grouped)
    assert sequence_check_ok(seq) is ok
    assert group_sequence(seq) == grouped
    assert split_sequence(seq) == tuple(grouped.split())


def test_half_cycle_tolerance_at_30n() -> None:
    lon, lat, h = half_cycle_tolerance_m(30.0)
    assert lon == pytest.approx(4.9, abs=0.1)
    assert lat == pytest.approx(22.6, abs=0.15)
    assert h == pytest.approx(81.92)


def test_symbols_round_trip_and_colours() -> None:
    seq = encode_position(113.9065789, 29.7940173, 158.57)
    assert sequence_of(symbols_of(seq)) == seq
    assert len(seq) == 19


positions = st.tuples(
    st.floats(-179.9, 179.9), st.floats(-89.9, 89.9), st.floats(-900.0, 19000.0)
)
fractions = st.tuples(*(st.floats(-0.999, 0.999) for _ in range(3)))


@settings(max_examples=300, deadline=None)
@given(positions, fractions)
def test_recover_within_half_cycle(position, fraction) -> None:
    """Any prior within the half cycle (less one quantum for rounding) recovers the quantised truth."""
    enc = encode_details(*position)
    prior = [
        (L + f * (m / 2 - 1)) * r
        for L, f, m, r in zip(enc.integer, fraction, DEFAULT_CODE.moduli, DEFAULT_CODE.resolution, strict=True)
    ]
    prior[1] = max(-90.0, min(90.0, prior[1]))
    rec = recover_position(enc.sequence, *prior)
    assert rec.integer == enc.integer
    for got, true, r in zip((rec.lon, rec.lat, rec.h), position, DEFAULT_CODE.resolution, strict=True):
        assert abs(got - true) <= r / 2 + 1e-9 * max(1.0, abs(true))
    assert rec.check_ok


@settings(max_examples=100, deadline=None)
@given(positions, st.sampled_from([(4, 5, 6), (5, 6, 7), (6, 7, 8)]))
def test_configurable_digits_round_trip(position, digits) -> None:
    config = CodeConfig(digits=digits)
    seq = encode_position(*position, config=config)
    assert len(seq) == sum(digits) + 1
    rec = recover_position(seq, *position, config=config)
    assert rec.integer == encode_details(*position, config=config).integer


@settings(max_examples=100, deadline=None)
@given(positions, st.integers(1, 18), st.integers(1, 3))
def test_single_symbol_error_fails_the_check(position, index, delta) -> None:
    seq = encode_position(*position)
    bad = seq[:index] + str((int(seq[index]) + delta) % 4) + seq[index + 1:]
    assert not sequence_check_ok(bad)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        ((math.nan, 30.0, 10.0), "lon is nan"),
        ((114.0, math.inf, 10.0), "lat is inf"),
        ((114.0, 90.5, 10.0), "latitude 90.5 is outside -90..90"),
        ((114.0, -91.0, 10.0), "latitude -91.0"),
        ((181.0, 30.0, 10.0), "longitude 181.0"),
        ((114.0, 30.0, -5000.0), "height -5000.0 m is outside the representable range"),
        ((114.0, 30.0, 1e6), "outside the representable range"),
    ],
)
def test_bad_positions_are_refused(args, words) -> None:
    with pytest.raises(CodeError, match=words):
        encode_position(*args)


@pytest.mark.parametrize(
    ("sequence", "words"),
    [
        ("010223111021033132", "18 symbols, 19 expected"),
        ("01022311102103313220", "20 symbols"),
        ("", "0 symbols"),
        ("0102231110210331324", "symbol 18 is '4'"),
        ("01022311102103313a2", "symbol 17 is 'a'"),
    ],
)
def test_bad_sequences_are_refused(sequence, words) -> None:
    with pytest.raises(CodeError, match=words):
        recover_position(sequence, 114.0, 30.0, 10.0)


def test_bad_prior_and_config_are_refused() -> None:
    with pytest.raises(CodeError, match="prior lat"):
        recover_position("0102231110210331322", 114.0, math.nan, 10.0)
    with pytest.raises(CodeError, match="digits"):
        CodeConfig(digits=(5, 6))  # type: ignore[arg-type]
    with pytest.raises(CodeError, match="resolutions"):
        CodeConfig(resolution=(1e-7, 0.0, 0.01))
    with pytest.raises(CodeError, match="symbols must be integers"):
        sequence_of([0, 1, 4])


def _cli(*args: str):
    from typer.testing import CliRunner

    from lmuav.code_cli import app

    return CliRunner().invoke(app, list(args))


def test_cli_encode_and_decode() -> None:
    out = _cli("encode", "--json", "113.9065789", "29.7940173", "158.57")
    assert out.exit_code == 0, out.output
    enc = json.loads(out.output)
    assert enc["L_low"] == [957, 1229, 15857]
    dec = _cli("decode", *enc["grouped"].split(), "--prior", "113.9065568", "29.7940299", "158.13")
    assert dec.exit_code == 0, dec.output
    for words in ("p_dec = p_obs", "True", "1112368", "72739", "113.9065789° 29.7940173° 158.57m"):
        assert words in dec.output
    failed = _cli("decode", "0 10223 123021 0331322", "--prior", "113.9", "29.79", "158")
    assert failed.exit_code == 1
    assert "check digit mismatch" in failed.output
    nan = _cli("encode", "114", "95", "10")
    assert isinstance(nan.exception, UserError) and "latitude 95.0 is outside -90..90" in str(nan.exception)


def test_cli_user_error_is_one_line() -> None:
    bad = subprocess.run(
        [sys.executable, "-m", "lmuav.cli", "code", "decode", "0102231110210331x22", "--prior", "113.9", "29.79", "158"],
        capture_output=True, text=True, timeout=120,
    )
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == ["error: sequence symbol 16 is 'x'; symbols are 0 white, 1 red, 2 green, 3 blue"]


@pytest.mark.parametrize(
    ("typed", "words"),
    [
        ("2,32331,103031,3313301", None),
        ("G B G B B R R W B W B R B B R B B W R", None),
        ("2.32331.103031.3313301", None),
        ("9 32331 103031 3313301", "symbol 0 is '9'; symbols are 0 white"),
        ("2 3233x 103031 3313301", "symbol 5 is 'x'"),
        ("2 32331 103031", "12 symbols, 19 expected"),
    ],
)
def test_typed_sequences_take_separators_and_colour_letters(typed: str, words: str | None) -> None:
    if words is None:
        assert parse_sequence(typed) == "2323311030313313301"
    else:
        with pytest.raises(CodeError, match=words):
            parse_sequence(typed)
