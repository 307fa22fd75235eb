"""The LMUAV optical code (shared/spec/README.md): quantise, keep low-order base-4 digits,
add a mod-4 check digit, and recover the full position from a prior.

Used by both ends: the target UAV encodes what its LEDs show, the observer decodes.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

COLOUR_NAMES = ("white", "red", "green", "blue")
"""Symbol value -> colour: 0 white, 1 red, 2 green, 3 blue."""

WGS84_A = 6378137.0
WGS84_F = 1 / 298.257223563


class CodeError(ValueError):
    """Invalid input to the optical code (position, sequence, digits)."""


@dataclass(frozen=True)
class CodeConfig:
    digits: tuple[int, int, int] = (5, 6, 7)
    resolution: tuple[float, float, float] = (1e-7, 1e-7, 0.01)
    """Longitude and latitude in degrees, ellipsoidal height in metres."""
    height_range_m: tuple[float, float] = (-1000.0, 20000.0)
    """Heights the code accepts; outside it the position is refused rather than shown."""

    def __post_init__(self) -> None:
        if len(self.digits) != 3 or any(not isinstance(n, int) or n < 1 or n > 16 for n in self.digits):
            raise CodeError(f"digits must be three integers in 1..16, got {self.digits}")
        if len(self.resolution) != 3 or any(not (r > 0 and math.isfinite(r)) for r in self.resolution):
            raise CodeError(f"resolutions must be three positive numbers, got {self.resolution}")
        lo, hi = self.height_range_m
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise CodeError(f"height range must be two finite numbers low < high, got {self.height_range_m}")

    @property
    def n_data(self) -> int:
        return sum(self.digits)

    @property
    def n_symbols(self) -> int:
        return self.n_data + 1

    @property
    def moduli(self) -> tuple[int, int, int]:
        return tuple(4**n for n in self.digits)  # type: ignore[return-value]


DEFAULT_CODE = CodeConfig()


@dataclass(frozen=True)
class Recovery:
    """What recovery from a prior found, per component (lon, lat, h)."""

    low: tuple[int, int, int]
    quotient: tuple[int, int, int]
    integer: tuple[int, int, int]
    lon: float
    lat: float
    h: float
    check_ok: bool
    groups: tuple[str, str, str, str] = field(default=("", "", "", ""))


def quantise(lon: float, lat: float, h: float, config: CodeConfig = DEFAULT_CODE) -> tuple[int, int, int]:
    _check_position(lon, lat, h, config)
    return tuple(round(v / r) for v, r in zip((lon, lat, h), config.resolution, strict=True))  # type: ignore[return-value]


def to_base4(value: int, n: int) -> str:
    if value < 0 or value >= 4**n:
        raise CodeError(f"{value} does not fit in {n} base-4 digits")
    out = []
    for _ in range(n):
        out.append(str(value % 4))
        value //= 4
    return "".join(reversed(out))


def from_base4(digits: str) -> int:
    if not digits or any(c not in "0123" for c in digits):
        raise CodeError(f"{digits!r} is not a base-4 digit string")
    return int(digits, 4)


def check_digit(data_digits: str) -> int:
    return sum(int(c) for c in data_digits) % 4


@dataclass(frozen=True)
class Encoding:
    """Every intermediate of encoding one position, per component (lon, lat, h): L = q N + L'."""

    integer: tuple[int, int, int]
    low: tuple[int, int, int]
    quotient: tuple[int, int, int]
    sequence: str
    """Check digit first, then d1..d18."""


def encode_details(lon: float, lat: float, h: float, config: CodeConfig = DEFAULT_CODE) -> Encoding:
    ints = quantise(lon, lat, h, config)
    low = tuple(L % m for L, m in zip(ints, config.moduli, strict=True))
    quotient = tuple(L // m for L, m in zip(ints, config.moduli, strict=True))
    data = "".join(to_base4(v, n) for v, n in zip(low, config.digits, strict=True))
    return Encoding(
        integer=ints,
        low=low,  # type: ignore[arg-type]
        quotient=quotient,  # type: ignore[arg-type]
        sequence=str(check_digit(data)) + data,
    )


def encode_position(lon: float, lat: float, h: float, config: CodeConfig = DEFAULT_CODE) -> str:
    """The 19-symbol sequence (check digit first) the LEDs show for a position."""
    return encode_details(lon, lat, h, config).sequence


def symbols_of(sequence: str, config: CodeConfig = DEFAULT_CODE) -> list[int]:
    """Symbol values in LED order (index 0 the direction/check LED)."""
    validate_sequence(sequence, config)
    return [int(c) for c in sequence]


def sequence_of(symbols: list[int] | tuple[int, ...] | bytes, config: CodeConfig = DEFAULT_CODE) -> str:
    """Inverse of ``symbols_of``."""
    if any(not isinstance(v, int) or not 0 <= v <= 3 for v in symbols):
        raise CodeError(f"symbols must be integers 0..3, got {list(symbols)}")
    sequence = "".join(str(v) for v in symbols)
    validate_sequence(sequence, config)
    return sequence


_COLOUR_LETTERS = str.maketrans("WRGBwrgb", "01230123")


def parse_sequence(text: str, config: CodeConfig = DEFAULT_CODE) -> str:
    """A sequence as people type it (``0 10223 111021 0331322``, ``0-10223-...``, ``0,10223,...``, or the
    colours ``W R G B`` as ``lmuav code encode`` prints them) -> 19 plain digits."""
    sequence = re.sub(r"[\s_\-,.;:/|]", "", text).translate(_COLOUR_LETTERS)
    for i, c in enumerate(sequence):
        if c not in "0123":  # before the length: a stray character is the clearer message
            raise CodeError(f"sequence symbol {i} is {c!r}; symbols are 0 white, 1 red, 2 green, 3 blue")
    validate_sequence(sequence, config)
    return sequence


def split_sequence(sequence: str, config: CodeConfig = DEFAULT_CODE) -> tuple[str, str, str, str]:
    """`p S_lambda S_phi S_h` as the paper prints it."""
    validate_sequence(sequence, config)
    n1, n2, _ = config.digits
    data = sequence[1:]
    return sequence[0], data[:n1], data[n1:n1 + n2], data[n1 + n2:]


def group_sequence(sequence: str, config: CodeConfig = DEFAULT_CODE) -> str:
    return " ".join(split_sequence(sequence, config))


def validate_sequence(sequence: str, config: CodeConfig = DEFAULT_CODE) -> None:
    if not isinstance(sequence, str):
        raise CodeError(f"sequence must be a string, got {type(sequence).__name__}")
    if len(sequence) != config.n_symbols:
        raise CodeError(f"sequence has {len(sequence)} symbols, {config.n_symbols} expected (check digit first)")
    for i, c in enumerate(sequence):
        if c not in "0123":
            raise CodeError(
                f"sequence symbol {i} is {c!r}; symbols are 0 white, 1 red, 2 green, 3 blue"
            )


def sequence_check_ok(sequence: str, config: CodeConfig = DEFAULT_CODE) -> bool:
    validate_sequence(sequence, config)
    return int(sequence[0]) == check_digit(sequence[1:])


def low_order_values(sequence: str, config: CodeConfig = DEFAULT_CODE) -> tuple[int, int, int]:
    _, s_lon, s_lat, s_h = split_sequence(sequence, config)
    return from_base4(s_lon), from_base4(s_lat), from_base4(s_h)


def recover_position(
    sequence: str,
    prior_lon: float,
    prior_lat: float,
    prior_h: float,
    config: CodeConfig = DEFAULT_CODE,
    quotient_offset: tuple[int, int, int] = (0, 0, 0),
) -> Recovery:
    """Full position from the low-order digits and a prior: q = round((L0 - L') / N), L = q N + L'.

    ``quotient_offset`` shifts the quotient by whole cycles; a verifier uses it to try the
    neighbouring cycles when the prior may be off by more than half a cycle.
    """
    _check_position(prior_lon, prior_lat, prior_h, config, what="prior")
    low = low_order_values(sequence, config)
    prior_int = [v / r for v, r in zip((prior_lon, prior_lat, prior_h), config.resolution, strict=True)]
    quotients = tuple(
        round((L0 - Lp) / m) + dq for L0, Lp, m, dq in zip(prior_int, low, config.moduli, quotient_offset, strict=True)
    )
    ints = tuple(q * m + Lp for q, m, Lp in zip(quotients, config.moduli, low, strict=True))
    lon, lat, h = (L * r for L, r in zip(ints, config.resolution, strict=True))
    return Recovery(
        low=low,  # type: ignore[arg-type]
        quotient=quotients,  # type: ignore[arg-type]
        integer=ints,  # type: ignore[arg-type]
        lon=_round_to(lon, config.resolution[0]),
        lat=_round_to(lat, config.resolution[1]),
        h=_round_to(h, config.resolution[2]),
        check_ok=sequence_check_ok(sequence, config),
        groups=split_sequence(sequence, config),
    )


def cycle_positions(
    sequence: str, near: tuple[float, float, float], config: CodeConfig = DEFAULT_CODE, cycles: int = 1
) -> list[tuple[float, float, float]]:
    """(lon, lat, h) recovered around ``near`` with every axis's quotient shifted by -cycles .. cycles. Each axis's
    shift moves only that axis, so these 2 cycles + 1 recoveries give all (2 cycles + 1)^3 candidate positions."""
    return [
        (r.lon, r.lat, r.h)
        for r in (recover_position(sequence, *near, config=config, quotient_offset=(d, d, d)) for d in range(-cycles, cycles + 1))
    ]


def cycle_metres(lat_deg: float, config: CodeConfig = DEFAULT_CODE) -> tuple[float, float, float]:
    """Length in metres of one full code cycle (N * resolution) along lon, lat and h at a latitude."""
    if not math.isfinite(lat_deg) or abs(lat_deg) > 90:
        raise CodeError(f"latitude {lat_deg} is outside -90..90")
    phi = math.radians(lat_deg)
    e2 = WGS84_F * (2 - WGS84_F)
    w = math.sqrt(1 - e2 * math.sin(phi) ** 2)
    n_radius = WGS84_A / w  # prime vertical
    m_radius = WGS84_A * (1 - e2) / w**3  # meridian
    m_lon, m_lat, m_h = config.moduli
    r_lon, r_lat, r_h = config.resolution
    return (
        math.radians(m_lon * r_lon) * n_radius * math.cos(phi),
        math.radians(m_lat * r_lat) * m_radius,
        m_h * r_h,
    )


def half_cycle_tolerance_m(lat_deg: float, config: CodeConfig = DEFAULT_CODE) -> tuple[float, float, float]:
    """How far (metres) the prior may be from the truth along lon, lat, h for recovery to succeed."""
    return tuple(c / 2 for c in cycle_metres(lat_deg, config))  # type: ignore[return-value]


def colours_of(sequence: str) -> list[str]:
    return [COLOUR_NAMES[int(c)] for c in sequence]


def _round_to(value: float, resolution: float) -> float:
    decimals = max(0, -math.floor(math.log10(resolution)) + 1)
    return round(value, decimals)


def _check_position(lon: float, lat: float, h: float, config: CodeConfig, what: str = "position") -> None:
    for name, v in (("lon", lon), ("lat", lat), ("h", h)):
        if not isinstance(v, int | float) or not math.isfinite(v):
            raise CodeError(f"{what} {name} is {v!r}, not a finite number")
    if abs(lat) > 90:
        raise CodeError(f"{what} latitude {lat} is outside -90..90")
    if abs(lon) > 180:
        raise CodeError(f"{what} longitude {lon} is outside -180..180")
    lo, hi = config.height_range_m
    if not lo <= h <= hi:
        raise CodeError(f"{what} height {h} m is outside the representable range {lo}..{hi} m")
