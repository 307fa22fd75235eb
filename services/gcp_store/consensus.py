"""Multi-photo consensus for one deployment: a confidence-weighted vote per symbol.

Every photo of one hover shows the same latched code, so independent colour errors in
different photos are outvoted symbol by symbol. The voted code is confirmed only when every
symbol's winning value is read by at least ``min_agree`` photos and carries a clear share of
that symbol's weighted vote, the voted code passes its own check digit, and the photos that
agree with it (at most ``max_differing_symbols`` symbols off, and the same code cycle) carry
enough of the group's weight. Photos that disagree are kept but flagged as outliers with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lmuav.geometry import geodetic_to_enu
from schemas.optical_code import DEFAULT_CODE, CodeConfig, check_digit, recover_position, sequence_check_ok


@dataclass(frozen=True)
class ConsensusConfig:
    min_agree: int = 2
    """k: photos that must read each symbol's voted value (and agree with the voted code) to confirm."""
    check_digit_fills: bool = True
    """One symbol the photos leave undecided may be set by the check digit (the others being decided)."""
    max_differing_symbols: int = 1
    """A photo this many symbols off the voted code still agrees (its pixel observation is kept)."""
    min_agree_share: float = 0.5
    """Share of the group's photo weight the agreeing photos must carry."""
    min_symbol_share: float = 0.6
    """Every symbol's winning value must carry this share of that symbol's vote."""
    min_accepted: int = 1
    """Agreeing photos the decoder itself accepted (check digit + projection verification)."""
    position_tolerance_m: float = 0.05
    """Photos with the voted code whose position differs by more took another code cycle."""
    weight_accepted: float = 1.0
    weight_check_ok: float = 0.5
    """Decoded, check digit right, but not accepted by the decoder's other gates."""
    weight_check_unknown: float = 0.35
    """Decoded with one digit filled from the check digit (check_ok null)."""
    weight_check_failed: float = 0.2
    """Check digit wrong: at least one symbol is wrong, most of the others still count."""

    def __post_init__(self) -> None:
        if self.min_agree < 1:
            raise ValueError(f"min_agree must be at least 1, got {self.min_agree}")
        for name in ("min_agree_share", "min_symbol_share"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must lie in 0..1, got {v}")
        if self.min_accepted < 0:
            raise ValueError(f"min_accepted must be >= 0, got {self.min_accepted}")

    def photo_weight(self, accepted: bool | None, check_ok: bool | None) -> float:
        if accepted:
            return self.weight_accepted
        if check_ok is True:
            return self.weight_check_ok
        if check_ok is None:
            return self.weight_check_unknown
        return self.weight_check_failed


@dataclass(frozen=True)
class PhotoVote:
    """One photo's reading of the deployment's code."""

    obs_id: int
    frame: str
    sequence: str
    weight: float
    symbol_confidence: tuple[float, ...] | None = None
    accepted: bool | None = None
    lon: float | None = None
    lat: float | None = None
    h: float | None = None


@dataclass
class Consensus:
    sequence: str | None
    confirmed: bool
    reason: str | None
    lon: float | None = None
    lat: float | None = None
    h: float | None = None
    spread_m: float = 0.0
    symbol_share: list[float] = field(default_factory=list)
    inliers: list[int] = field(default_factory=list)
    outliers: dict[int, str] = field(default_factory=dict)
    """obs_id -> why the photo is an outlier."""

    @property
    def n_agree(self) -> int:
        return len(self.inliers)


def vote(photos: list[PhotoVote], config: ConsensusConfig, code: CodeConfig = DEFAULT_CODE) -> Consensus:
    """The deployment's code, position and inlier/outlier photos from all its photos."""
    n_sym = code.n_symbols
    usable = [p for p in photos if len(p.sequence) == n_sym and p.weight > 0]
    usable_ids = {p.obs_id for p in usable}
    outliers = {p.obs_id: f"sequence of {len(p.sequence)} symbols" for p in photos if p.obs_id not in usable_ids}
    if not usable:
        return Consensus(None, False, "no photo with a full sequence", outliers=outliers)

    readings = np.array([[int(c) for c in p.sequence] for p in usable])
    weights = np.array([[p.weight * c for c in _confidences(p, n_sym)] for p in usable])
    tally = np.zeros((n_sym, 4))
    for value in range(4):
        tally[:, value] = np.where(readings == value, weights, 0.0).sum(axis=0)
    winners = [int(w) for w in tally.argmax(axis=1)]
    totals = tally.sum(axis=1)

    def share(i: int) -> float:
        return float(tally[i, winners[i]] / totals[i]) if totals[i] > 0 else 0.0

    def support(i: int) -> int:
        return int(np.count_nonzero(readings[:, i] == winners[i]))

    weak = [i for i in range(n_sym) if support(i) < config.min_agree or share(i) < config.min_symbol_share]
    filled = None
    if len(weak) == 1 and config.check_digit_fills:
        # the other symbols are decided, so the check digit pins the undecided one
        i = weak[0]
        data = [w for j, w in enumerate(winners) if j != 0]
        winners[i] = check_digit("".join(map(str, data))) if i == 0 else (
            winners[0] - (sum(data) - winners[i])
        ) % 4
        filled = i
    sequence = "".join(map(str, winners))
    shares = [share(i) for i in range(n_sym)]

    agreeing: list[PhotoVote] = []
    for p in usable:
        diff = [i for i, (a, b) in enumerate(zip(p.sequence, sequence, strict=True)) if a != b]
        if len(diff) > config.max_differing_symbols:
            outliers[p.obs_id] = f"{len(diff)} symbols differ (at {','.join(map(str, diff))})"
        else:
            agreeing.append(p)
    exact = [p for p in agreeing if p.sequence == sequence]
    position, same_cycle = _vote_position(exact, config.position_tolerance_m)
    cycle_ids = {p.obs_id for p in same_cycle}
    for p in exact:
        if p.obs_id not in cycle_ids:
            outliers[p.obs_id] = "same code, other code cycle (position differs)"
    if position is None and agreeing:
        position = _recover(sequence, agreeing, code)
    inliers = [p for p in agreeing if p.obs_id not in outliers]
    total_weight = sum(p.weight for p in usable)
    agree_weight = sum(p.weight for p in inliers)
    n_accepted = sum(1 for p in inliers if p.accepted)

    reason = None
    if len(weak) > 1 or (weak and not config.check_digit_fills):
        i = min(weak, key=lambda j: (support(j), shares[j]))
        reason = (
            f"{len(weak)} symbols undecided (symbol {i}: read by {support(i)} photo(s), {shares[i]:.2f} of the vote;"
            f" {config.min_agree} photos and {config.min_symbol_share:.2f} needed)"
        )
    elif filled is not None and support(filled) < 1:
        reason = f"symbol {filled}: no photo reads the value its check digit implies"
    elif not sequence_check_ok(sequence, code):
        reason = "voted code fails its check digit"
    elif len(inliers) < config.min_agree:
        reason = f"{len(inliers)} of {len(usable)} photo(s) agree, {config.min_agree} needed"
    elif agree_weight < config.min_agree_share * total_weight:
        reason = f"agreeing photos carry {agree_weight / total_weight:.2f} of the weight"
    elif n_accepted < config.min_accepted:
        reason = f"{n_accepted} agreeing photo(s) accepted by the decoder, {config.min_accepted} needed"
    elif position is None:
        reason = "no agreeing photo carries a position"

    lon, lat, h = position if position is not None else (None, None, None)
    spread = _spread_m([p for p in inliers if p.obs_id in cycle_ids], position) if position is not None else 0.0
    return Consensus(
        sequence=sequence,
        confirmed=reason is None,
        reason=reason,
        lon=lon,
        lat=lat,
        h=h,
        spread_m=spread,
        symbol_share=shares,
        inliers=[p.obs_id for p in inliers],
        outliers=outliers,
    )


def _confidences(photo: PhotoVote, n_sym: int) -> tuple[float, ...]:
    conf = photo.symbol_confidence
    if conf is None or len(conf) != n_sym:
        return (1.0,) * n_sym
    arr = np.asarray(conf, float)
    return tuple(np.clip(np.where(np.isfinite(arr), arr, 0.0), 0.0, 1.0))


def _vote_position(
    photos: list[PhotoVote], tolerance_m: float
) -> tuple[tuple[float, float, float] | None, list[PhotoVote]]:
    """The position carried by the heaviest set of photos that lie within ``tolerance_m`` of each other.

    Photos of one code differ in position only by whole code cycles (a wrong quotient), so
    the sets are metres apart; photos without a position join whichever set wins.
    """
    placed = [p for p in photos if p.lon is not None and p.lat is not None and p.h is not None]
    unplaced = [p for p in photos if p.lon is None or p.lat is None or p.h is None]
    if not placed:
        return None, list(photos)
    ref = placed[0]
    enu = geodetic_to_enu(
        [p.lon for p in placed], [p.lat for p in placed], [p.h for p in placed], ref.lon, ref.lat, ref.h
    ).reshape(-1, 3)
    near = np.linalg.norm(enu[:, None, :] - enu[None, :, :], axis=2) <= tolerance_m
    weight = near @ np.array([p.weight for p in placed])
    chosen = [placed[j] for j in np.flatnonzero(near[int(np.argmax(weight))])]
    position = (
        float(np.median([p.lon for p in chosen])),
        float(np.median([p.lat for p in chosen])),
        float(np.median([p.h for p in chosen])),
    )
    return position, chosen + unplaced


def _recover(sequence: str, photos: list[PhotoVote], code: CodeConfig) -> tuple[float, float, float] | None:
    """The voted code's position when no photo read it exactly, with the photos' median position as prior."""
    placed = [p for p in photos if p.lon is not None and p.lat is not None and p.h is not None]
    if not placed:
        return None
    prior = [float(np.median([getattr(p, a) for p in placed])) for a in ("lon", "lat", "h")]
    rec = recover_position(sequence, *prior, code)
    return rec.lon, rec.lat, rec.h


def _spread_m(photos: list[PhotoVote], position: tuple[float, float, float]) -> float:
    """RMS 3-D distance (metres) of the agreeing photos' positions from the consensus position."""
    placed = [p for p in photos if p.lon is not None and p.lat is not None and p.h is not None]
    if not placed:
        return 0.0
    enu = geodetic_to_enu(
        [p.lon for p in placed], [p.lat for p in placed], [p.h for p in placed], *position
    ).reshape(-1, 3)
    return float(np.sqrt(np.mean(np.sum(enu**2, axis=1))))
