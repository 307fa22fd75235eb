"""Multi-photo consensus for one deployment: a confidence-weighted vote per symbol.

Every photo of one hover shows the same latched code, so independent colour errors in
different photos are outvoted symbol by symbol. A photo votes on a symbol only where it read
it (a symbol confidence of 0 is no reading: a partial decode votes on what it saw). The voted
code is confirmed only when every symbol's winning value is read by at least ``min_agree``
photos and carries a clear share of that symbol's weighted vote (one symbol may be pinned by
the check digit instead), the voted code passes its own check digit, at least ``min_agree``
photos agree with it (a symbol off, or a few the photo itself doubted; the same code cycle)
and carry enough of the group's weight, and its position lies where the deployment's own
telemetry put the vehicle. One agreeing photo must be accepted by the decoder, unless the
check digit verifies the vote unaided (no symbol filled from it), every symbol won clearly
and telemetry places it. A decoder-accepted photo sure of its code (``sure_code_error``) stands in for the
second photo on each symbol when another photo backs it; a lone photo never confirms by the rules. Photos that
disagree are kept but flagged as outliers with the reason; an unconfirmed vote is taken again without them
(``revote_without_outliers``).

Where photos carry their view of the array, the code's cycle (its position modulo ~10 m in longitude) is the one the
telemetry and all the agreeing photos' views support together (``placement.py``), not the decoders' own choices.
Where these rules leave the code unconfirmed, the joint posterior over it from every photo's reading
(``posterior.py``: accepted or refused, full or partial, its check digit failed or not) may confirm it, when the
code it gives is wrong with probability at most ``max_posterior_error`` and its position is placed as above.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from lmuav.placement import (
    AttitudeBias,
    Placement,
    PlacementConfig,
    View,
    code_view_loglik,
    metres_per_radian,
    place,
)
from schemas.optical_code import (
    DEFAULT_CODE,
    CodeConfig,
    check_digit,
    recover_position,
    sequence_check_ok,
)
from services.gcp_store.posterior import (
    DEFAULT_READING_MODEL,
    MAX_PHOTOS,
    CodePosterior,
    ReadingModel,
    code_posterior,
    photo_kind,
    sound_probability,
)


@dataclass(frozen=True)
class ConsensusConfig:
    min_agree: int = 2
    """k: photos that must read each symbol's voted value (and agree with the voted code) to confirm."""
    check_digit_fills: bool = True
    """One symbol the photos leave undecided may be set by the check digit (the others being decided)."""
    max_differing_symbols: int = 1
    """A photo this many symbols off the voted code still agrees (its pixel observation is kept)."""
    max_doubtful_symbols: int = 3
    """... or this many, where the photo itself doubted each of them (confidence below ``doubtful_confidence``):
    a few colours it flagged as unclear, where the codes of two control points differ in about 14 of 19."""
    doubtful_confidence: float = 0.8
    """The colour stage's own threshold: a symbol below it keeps the decoder from accepting the photo.
    A photo that failed its check digit doubts every symbol, whatever its confidences: it knows one is wrong, not
    which (on the real chain's hard tuning flights such photos' wrong symbols were often read at 0.9 and more)."""
    accepted_settles_doubt: bool = True
    """A symbol read by one decoder-accepted photo, and otherwise only by one photo that doubted it, is decided
    by the accepted photo: its check digit and projection verified the whole code, where the other photo's own
    confidence (or failed check digit) says its reading is unreliable. The other photo still has to agree with
    the voted code (``max_doubtful_symbols``) to count among the k."""
    contested_by: int = 2
    """A voted symbol that at least this many photos read as one other value, each sure of it (its symbol confidence
    not doubted; results.jsonl carries none), and no fewer than surely read the voted value, is contested and the code not confirmed (0: off). An accepted photo's
    code can be wrong by two symbols that keep the check digit (a colour read as another on two LEDs); on hard
    tuning flight 167 two partial readings read one of them right at 0.91 and 0.96, outweighed by the accepted
    photo, and the check digit then pinned the other wrong one. The rules leave such a code unconfirmed; the joint
    posterior, which weighs the dissent by its reading model (a misreading shared by photos included), may still
    confirm it (hard tuning flights: +1 point, gcp_dev100, none wrong; on 167 it gives p_wrong 0.81)."""
    sure_code_error: float = 0.001
    """A decoder-accepted photo whose estimated code error (``DecodeResult.code_error``) is at most this confirms its
    code without a second photo reading every symbol (k = 1) when the vote gives its very code, nothing contests it,
    no other decoder-accepted photo reads another code, and another photo of the deployment backs it: it reads at
    least three symbols (a partial reading, a refused or check-failed decode) and most of them as the sure photo does
    (0: off). A lone photo, however sure, confirms nothing by this rule (the joint posterior alone may confirm it). The
    estimate is the colour stage's, through the check digit; on the tuning flights (100, 160-172, s173-176) 2 of the
    241 such photos were wrong (a colour cast reading several LEDs as one other colour, cancelling in mod 4), and
    k = 1 added 5 right points in the bus variant, 7 without partial readings, none wrong (bus only: results.jsonl
    carries none)."""
    sure_range_m: float = 100.0
    """... and only when it was taken from nearer than this (its view's observer to the array; unknown: never): the
    code error is the decoder's, and beyond 100 m it is overconfident. Hard tuning flights (22, 258 points), accepted
    photos at most 0.001: wrong 0 of 171 nearer than 100 m, 1 of 72 at 100-150 m, 1 of 27 at 150-200 m (fresh hard
    flight 1816: a photo at 213 m, 0.0004, wrong with two others as far that shared its misreading)."""
    max_posterior_error: float = 0.005
    """Where the rules leave a code unconfirmed, the joint posterior over the code from all photos
    (``posterior.py``) confirms the code it gives when that code is wrong with at most this probability (0: off),
    ``min_agree`` photos read it soundly (each more likely sound than garbage given the code), its position is carried by an accepted photo, by ``min_agree`` photos or by one sure of its code cycle, and, without
    an accepted photo, lies where telemetry put the vehicle. Cross-validated on the hard tuning flights 100, 160-172
    (the reading model fitted on half the flights, tested on the other half; see docs/benchmarks.md)."""
    view_dispute_log_odds: float = 1.0
    """The rules' code is not confirmed where the photos' views of the array (each candidate code's position projected
    with the observer's pose and fitted attitude bias: ``placement.code_view_loglik``) favour another code by this
    log-likelihood ratio and the joint posterior of the readings with the views gives that code (0: off): two photos
    sharing a misreading of two symbols that cancel in mod 4 (hard flight 1798) pass every rule, but put the array
    metres from where the photos saw it."""
    view_dispute_p_wrong: float = 0.2
    """... nor where the readings with the views leave the rules' code wrong with more than this probability and
    more than the readings alone do (the views weigh the codes nearest the readings, ``posterior.VIEW_CANDIDATES``;
    a code beyond them counts at their best view, so a voted code the views refute loses to the unweighed rest).
    Hard tuning flights (258 points), natural / ``--shared-misreading`` wrong, results.jsonl and bus without partial
    readings: 0.5 207 and 224 right, 5 and 8 wrong; 0.2 206 and 224, 4 and 6; 0.1 204 and 221, 3 and 4."""
    max_rules_posterior_error: float = 0.02
    """Nor is the rules' code confirmed where the joint posterior (the readings, with the photos' views where they
    have them) leaves it wrong with more than this probability (0: off): photos from beyond 150 m misread an LED alike
    far more often than near ones (``posterior.FOLLOW_BY_RANGE``), so three far photos agreeing, one of them
    decoder-sure, can pass every rule with a code that nearer photos' readings refute (fresh hard flight 1816)."""
    max_unverified_posterior_error: float = 0.005
    """Where no agreeing photo was accepted by the decoder (the rules' unverified path: the check digit and the
    symbols' shares alone) and the photos carry views, the joint posterior with each reading's error rate by its LED
    and the value read (``ReadingModel.led_value_factor``) must leave the rules' code wrong with at most this (0:
    off): refused photos reading the arm tips beside the navigation lights as the lights' colours agree without
    being right (fresh hard flight 1830: four refused photos at 61-178 m read LED 18 red and LED 9 white, cancelling
    in mod 4; 0.02 by value, 0.0009 by LED alone). The hard tuning flights' unverified points, all right, are
    wrong with at most 0.0035 by value."""
    rebutted_posterior_error: float = 0.005
    """Where every rule passes but decoder-accepted photos read two codes (beyond the agreement rule), those reading
    another code at least half as many as those agreeing, the rules' code is confirmed only when the joint posterior
    with the photos' views gives it, wrong with at most this (0: never; without views never): two accepted photos
    misreading the arm tips 9 and 18 alike outvoted a third accepted one (fresh hard flight 1867 h003), where a far
    photo's shared misreading, decoder-accepted, beside nearer accepted ones reading right, is outvoted by the
    readings (``--far-misreading``, ``--shared-misreading``)."""
    unverified_symbol_readers: int = 2
    """Where no agreeing photo was accepted by the decoder, each symbol of the joint posterior's code must be read as
    the code has it by this many photos, or by one that no photo surely reads otherwise, or by one that reads the
    whole code as it is wherever it surely read (0: off; surely: confidence at least ``doubtful_confidence``): a
    symbol that only a photo misreading other symbols read, another photo against it, is the check digit's choice
    (fresh hard flight 1842 h003, results.jsonl: refused photos at 90 and 211 m read LED 9 red, the nearer one left
    LED 10 to its check digit, the 211 m one, misreading LEDs 14 and 16 too, read it red, a check-failed 128 m
    photo white, as it was). A reading the photo doubted is neither: hard tuning flight s175 h012, two photos each
    reading right what the other misread, one of them doubting both its misreadings (0.30)."""
    min_agree_share: float = 0.5
    """Share of the group's photo weight the agreeing photos must carry."""
    revote_without_outliers: bool = True
    """An unconfirmed vote is taken again without the photos that differ from its code beyond the agreement rule
    with readings no other photo shares (until the photos left out no longer change), unless one of them was
    accepted by the decoder: a lone wrong reading the colour stage's gates let through must not keep the others'
    code from confirming. A differing value another photo reads too is dissent, not noise: on the tuning seeds
    (hard-sure 147, stress 120, 136, 174) leaving such photos out let a wrong accepted photo confirm."""
    revote_agree_share: float = 0.75
    """A re-vote confirms only when its agreeing photos carry this share of the whole group's weight, the left-out
    photos included: where two photos share a colour confusion, the right photo must not be the one left out."""
    min_symbol_share: float = 0.6
    """Every symbol's winning value must carry this share of that symbol's vote."""
    min_accepted: int = 1
    """Agreeing photos the decoder itself accepted (check digit + projection verification); with
    fewer, the vote must pass its check digit unaided, win every symbol by ``unverified_symbol_share``
    and be placed by telemetry."""
    unverified_symbol_share: float = 0.75
    """Without a decoder-accepted photo, every symbol's winning value must carry this share of its vote:
    two photos with the same colour confusion can pass the check digit together (a confusion that
    shifts two symbols by 2 keeps the sum mod 4), where the decoder's confidence gates refused them."""
    min_cycle_posterior: float = 0.99
    """Without a decoder-accepted photo, the voted position needs ``min_agree`` photos that carry it, or one whose
    decoder was this sure of its code cycle (the colour stage's own threshold)."""
    position_tolerance_m: float = 0.05
    """Photos with the voted code whose position differs by more took another code cycle."""
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    """How the photos' views of the array and the telemetry place the code among its cycles (``placement.py``)."""
    min_placement_posterior: float = 0.99
    """Where photos carry their view of the array (the bus: observer pose, camera, array centre), the code cycle
    the telemetry and all the agreeing photos' views support jointly must have this posterior; the decoders' own
    cycle choices then only say which cycle to start from. On the hard tuning flights (100, 160-176) the joint
    placement of the points' right-code photos was decisive and right for every point, where one photo's decoder
    had chosen the wrong cycle in 7 of 466 photos (3 of them at posteriors 0.97-0.99)."""
    telemetry_horizontal_m: float = 15.0
    telemetry_vertical_m: float = 25.0
    """How far the voted position may lie from the telemetry's (link GNSS with a drifting bias of
    metres: about 5 sigma of the simulator's hard setting). It catches wrong high-order digits
    (latitude's first is 11 m, height's 41 m), not the low ones."""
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
        for name in ("min_agree_share", "min_symbol_share", "unverified_symbol_share", "revote_agree_share"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must lie in 0..1, got {v}")
        if self.min_accepted < 0:
            raise ValueError(f"min_accepted must be >= 0, got {self.min_accepted}")
        if isinstance(self.placement, dict):  # read back from the store's settings (JSON)
            object.__setattr__(self, "placement", PlacementConfig(**self.placement))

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
    check_ok: bool | None = None
    lon: float | None = None
    lat: float | None = None
    h: float | None = None
    cycle_posterior: float | None = None
    """The decoder's posterior of the code cycle behind the position (None: unknown, as in results.jsonl)."""
    code_error: float | None = None
    """The decoder's estimate of the probability that its code is wrong (None: unknown, as in results.jsonl)."""
    view: View | None = None
    """Where the photo saw the array (None: unknown, as in results.jsonl): it places the code among its cycles."""
    attitude_bias: AttitudeBias | None = None
    """Its observer's estimated attitude bias (``placement.fit_attitude_bias``; None: the prior alone)."""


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
    rebutted: bool = False
    """Every rule passed but decoder-accepted photos read two codes (``ConsensusConfig.rebutted_posterior_error``)."""

    @property
    def n_agree(self) -> int:
        return len(self.inliers)


Position = tuple[float, float, float]


def vote(
    photos: list[PhotoVote],
    config: ConsensusConfig,
    code: CodeConfig = DEFAULT_CODE,
    telemetry: Position | None = None,
    model: ReadingModel = DEFAULT_READING_MODEL,
) -> Consensus:
    """The deployment's code, position and inlier/outlier photos from all its photos.

    ``telemetry``: where the vehicle's own telemetry put it while the photos were taken (lon, lat, h).
    ``model``: how each kind of photo reads its symbols, for the joint posterior.
    Plain Python: a deployment has a handful of photos, where numpy's per-call cost dominated.
    """
    n_sym = code.n_symbols
    usable = [p for p in photos if len(p.sequence) == n_sym and p.weight > 0]
    usable_ids = {p.obs_id for p in usable}
    unusable = {p.obs_id: f"sequence of {len(p.sequence)} symbols" for p in photos if p.obs_id not in usable_ids}
    if not usable:
        return Consensus(None, False, "no photo with a full sequence", outliers=unusable)

    result, differing = _vote_round(usable, usable, unusable, config, code, telemetry, config.min_agree_share)
    tried: list[frozenset[int]] = [frozenset()]
    while config.revote_without_outliers and not result.confirmed and differing:
        # a photo far off the voted code (a wrong partial reading, a colour confusion) may have pulled a symbol
        # under its share or flipped it; the re-vote's tally leaves such photos out, every photo is still judged
        # against the code it gives, and its agreeing photos must carry ``revote_agree_share`` of all the weight
        if any(p.accepted for p in usable if p.obs_id in differing) or differing in tried:
            break
        tried.append(frozenset(differing))
        voters = [p for p in usable if p.obs_id not in differing]
        result, differing = _vote_round(
            voters, usable, unusable, config, code, telemetry, max(config.min_agree_share, config.revote_agree_share)
        )
    views = _view_loglik(usable, telemetry, config, code)
    joint_posterior = _JointPosterior(usable, model, telemetry, views)
    if result.rebutted and views is not None and _gives(joint_posterior.with_views, result.sequence, config.rebutted_posterior_error):
        result.confirmed, result.reason = True, None
    if result.confirmed and result.sequence is not None and views is not None and code.n_symbols >= 2:
        # without views the photos' ranges are unknown (results.jsonl alone) and the rules stand as they are: a joint
        # posterior for every confirmed vote would cost the ingest four fifths of its speed
        dispute = _dispute(result.sequence, joint_posterior, config) or _unverified_doubt(result, joint_posterior, config)
        if dispute is None:
            return result
        result.confirmed, result.reason = False, dispute
    if result.confirmed or not config.max_posterior_error or code.n_symbols < 2:
        return result
    joint = _posterior_vote(joint_posterior, unusable, config, code)
    if joint.confirmed and views is not None:
        joint.confirmed, joint.reason = (doubt := _unverified_doubt(joint, joint_posterior, config)) is None, doubt
    if joint.confirmed:
        joint.confirmed, joint.reason = (thin := _thinly_read(joint, usable, config)) is None, thin
    if joint.confirmed:
        return joint
    result.reason = f"{result.reason}; {joint.reason}"
    return result


@dataclass
class _JointPosterior:
    """The joint posterior of one deployment's photos, worked out once and only when asked: the rules' check
    (``_dispute``) and the posterior's own vote (``_posterior_vote``) weigh the same readings with the same views."""

    usable: list[PhotoVote]
    model: ReadingModel
    telemetry: Position | None
    views: Callable[[np.ndarray], np.ndarray] | None
    by_value: bool = False
    """Each reading's error rates by its LED and the value read (``ReadingModel.photo_loglik``), else by its LED."""

    @functools.cached_property
    def readings(self) -> dict[int, tuple]:
        """Each photo's reading (``ReadingModel.photo_loglik`` at its range, and its garbage prior)."""

        def reading(p: PhotoVote) -> tuple:
            kind = photo_kind(p.accepted, p.check_ok, p.lon is not None, p.code_error)
            conf = _confidences(p, len(p.sequence)) if p.symbol_confidence is not None else None
            loglik = self.model.photo_loglik(kind, p.sequence, conf, range_m(p, self.telemetry), self.by_value)
            return (*loglik, self.model.garbage[kind])

        return {p.obs_id: reading(p) for p in self.usable}

    @functools.cached_property
    def weighed(self) -> list[PhotoVote]:
        """The photos the posterior weighs: the ``MAX_PHOTOS`` heaviest."""
        return sorted(self.usable, key=lambda p: (-p.weight, p.obs_id))[:MAX_PHOTOS]

    def _code_posterior(self, views: Callable[[np.ndarray], np.ndarray] | None) -> CodePosterior | None:
        # each weighed photo sees the deployment's shared misreading by its range (``ReadingModel.follow``)
        follow = [self.model.follow(range_m(p, self.telemetry)) for p in self.weighed]
        return code_posterior([self.readings[p.obs_id] for p in self.weighed], self.model.shared_by_led, views, follow)

    @functools.cached_property
    def with_views(self) -> CodePosterior | None:
        """The code posterior with the photos' views (the readings alone where there are none)."""
        return self._code_posterior(self.views)

    @functools.cached_property
    def readings_alone(self) -> CodePosterior | None:
        return self.with_views if self.views is None else self._code_posterior(None)

    @functools.cached_property
    def by_value_with_views(self) -> CodePosterior | None:
        """``with_views`` with each reading's error rates by its LED and the value read (``_unverified_doubt`` asks for
        it on the rules' code and again on the posterior's own)."""
        return self.with_views if self.by_value else replace(self, by_value=True).with_views


def range_m(photo: PhotoVote, telemetry: Position | None) -> float | None:
    """The photo's range (metres from its observer to the array: the telemetry's position, else its own), None
    without a view."""
    at = telemetry or (None if photo.lon is None or photo.lat is None or photo.h is None else (photo.lon, photo.lat, photo.h))
    if photo.view is None or at is None:
        return None
    pose = photo.view.pose
    return math.dist(_enu_m(at, (pose.lon, pose.lat, pose.h)), (0.0, 0.0, 0.0))


def _dispute(sequence: str, joint: _JointPosterior, config: ConsensusConfig) -> str | None:
    """Why the joint posterior refutes the rules' code (None: it does not): with the photos' views of the array, it
    gives another code that the views alone favour by ``view_dispute_log_odds``, or leaves the code wrong with more
    than ``view_dispute_p_wrong`` and more than the readings alone do; or it leaves the code wrong with more than
    ``max_rules_posterior_error``."""
    views = joint.views
    with_views = views is not None and bool(config.view_dispute_log_odds)
    post = joint.with_views if with_views else joint.readings_alone
    if post is None:
        return None
    p_wrong = post.p_wrong if post.sequence == sequence else 1.0
    general = (
        f"the joint posterior{' with the views' if with_views else ''} leaves the voted code wrong with probability"
        f" {p_wrong:.2g} > {config.max_rules_posterior_error:g}" + (f" (it gives {post.sequence})" if post.sequence != sequence else "")
        if config.max_rules_posterior_error and p_wrong > config.max_rules_posterior_error else None
    )
    if not with_views:
        return general
    if post.sequence == sequence:
        if post.p_wrong <= config.view_dispute_p_wrong:
            return general
        alone = joint.readings_alone
        if alone is not None and alone.sequence == sequence and alone.p_wrong >= post.p_wrong:
            return general
        return (
            f"the readings with the photos' views leave the voted code wrong with probability {post.p_wrong:.2g}"
            f" (the readings alone {alone.p_wrong if alone is not None and alone.sequence == sequence else 1.0:.2g})"
        )
    own, other = views(np.array([[ord(c) - 48 for c in sequence], [ord(c) - 48 for c in post.sequence]]))  # type: ignore[misc]
    if not other - own >= config.view_dispute_log_odds:
        return general
    return (
        f"the photos' views favour {post.sequence} over the voted code {math.exp(min(50.0, other - own)):.3g} to 1, and"
        " the readings with the views give it"
    )


def _gives(post: CodePosterior | None, sequence: str | None, max_error: float) -> bool:
    """Whether the posterior ``post`` gives ``sequence``, wrong with at most ``max_error``."""
    return post is not None and post.sequence == sequence and post.p_wrong <= max_error


def _unverified_doubt(result: Consensus, joint: _JointPosterior, config: ConsensusConfig) -> str | None:
    """Why a code that no agreeing photo accepted by the decoder carries is not confirmed (None: it is, or some
    agreeing photo was accepted): the joint posterior with each reading's error rate by the value read leaves it wrong
    with more than ``max_unverified_posterior_error``."""
    if (
        not config.max_unverified_posterior_error
        or _accepted_agrees(result, joint.usable)
        or all(p.symbol_confidence is None for p in joint.usable)
    ):
        return None
    post = joint.by_value_with_views
    if post is None:
        return None
    p_wrong = post.p_wrong if post.sequence == result.sequence else 1.0
    if p_wrong <= config.max_unverified_posterior_error:
        return None
    return (
        "no agreeing photo accepted by the decoder, and the joint posterior by the values read leaves the voted code"
        f" wrong with probability {p_wrong:.2g} > {config.max_unverified_posterior_error:g}"
    )


def _accepted_agrees(result: Consensus, usable: list[PhotoVote]) -> bool:
    """Whether a photo the decoder accepted is among those agreeing with ``result``'s code (its inliers)."""
    inliers = set(result.inliers)
    return any(p.accepted for p in usable if p.obs_id in inliers)


def _thinly_read(result: Consensus, usable: list[PhotoVote], config: ConsensusConfig) -> str | None:
    """Why a code that no agreeing decoder-accepted photo carries is not confirmed (None: it is, or some agreeing
    photo was accepted): a symbol read as the code has it by fewer than ``unverified_symbol_readers`` photos, none of
    them reading the whole code as it is wherever it was sure, and otherwise by another photo sure of its reading."""
    code = result.sequence
    if not config.unverified_symbol_readers or code is None or _accepted_agrees(result, usable):
        return None
    # a filled photo known only from results.jsonl (no code error, its known digits given confidence 1.0 by the
    # store) reads a code its own check never tested, and nothing says where it was unsure: it cannot read the code
    # whole (fresh11 1854 h006: LEDs 3 and 4 misread alike, cancelling mod 4, beside a filled hidden LED 17)
    readings = [
        (p.sequence, _confidences(p, len(code)), not (p.check_ok is None and p.lon is not None and p.code_error is None))
        for p in usable
    ]
    for i, value in enumerate(code):
        agree = [(seq, conf, whole) for seq, conf, whole in readings if conf[i] > 0.0 and seq[i] == value]
        # a reading the photo doubted (confidence under ``doubtful_confidence``) neither contradicts the code nor makes
        # the photo a misreader: it flagged that colour as unclear itself
        against = sum(1 for seq, conf, _ in readings if conf[i] >= config.doubtful_confidence and seq[i] != value)
        exact = any(
            whole and all(c == v or r < config.doubtful_confidence for c, v, r in zip(seq, code, conf, strict=True))
            for seq, conf, whole in agree
        )
        if against and len(agree) < config.unverified_symbol_readers and not exact:
            return (
                f"no agreeing photo accepted by the decoder, and symbol {i} is read as the code has it by {len(agree)}"
                f" photo(s) that misread others, otherwise by {against}"
            )
    return None


def _posterior_vote(joint: _JointPosterior, unusable: dict[int, str], config: ConsensusConfig, code: CodeConfig) -> Consensus:
    """The code the joint posterior over all photos (and their views of the array) gives, confirmed when it is sure
    and placed."""
    usable, telemetry = joint.usable, joint.telemetry
    readings, weighed, post = joint.readings, joint.weighed, joint.with_views
    assert post is not None  # usable photos exist
    sequence = post.sequence
    outliers = dict(unusable)
    sound: list[PhotoVote] = []
    weighed_sound = {p.obs_id: ps for p, ps in zip(weighed, post.p_sound, strict=True)}
    for p in usable:
        p_sound = weighed_sound.get(p.obs_id)
        if p_sound is None:  # beyond the photos weighed: its own reading against the code
            p_sound = sound_probability(readings[p.obs_id], sequence)
        if p_sound >= 0.5:
            sound.append(p)
        else:
            outliers[p.obs_id] = f"reading unlikely under the joint posterior's code (sound with probability {p_sound:.2g})"
    # each placed photo's position for this code in its own code cycle (its decoder's choice, from its projection)
    moved = [
        p if p.sequence == sequence or p.lon is None or p.lat is None or p.h is None
        else replace(p, **dict(zip(("lon", "lat", "h"), _recover(sequence, [p], code) or (p.lon, p.lat, p.h), strict=True)))
        for p in sound
    ]
    position, same_cycle, placement = _position_of(sequence, moved, moved, telemetry, config, code)
    cycle_ids = {p.obs_id for p in same_cycle}
    if placement is None:
        for p in sound:
            if p.obs_id not in cycle_ids:
                outliers[p.obs_id] = "joint posterior's code, other code cycle (position differs)"
    inliers = [p for p in moved if p.obs_id not in outliers]
    placed = _placed(inliers)
    accepted = any(p.accepted for p, _ in placed)
    off = _offset_m(position, telemetry) if position is not None and telemetry is not None else None
    reason = None
    if post.p_wrong > config.max_posterior_error:
        reason = f"joint posterior: {sequence} wrong with probability {post.p_wrong:.2g} > {config.max_posterior_error:g}"
    elif rebutted := [p for p in usable if p.accepted and p.obs_id in outliers]:
        reason = f"joint posterior: a decoder-accepted photo ({rebutted[0].frame}) reads another code"
    elif len(inliers) < config.min_agree:
        reason = f"joint posterior: {len(inliers)} photo(s) read its code soundly, {config.min_agree} needed"
    elif position is None:
        reason = "joint posterior: no photo carries a position"
    elif placement is not None and placement.posterior < config.min_placement_posterior:
        reason = f"joint posterior: {_undecided(placement, config)}"
    elif placement is None and not accepted and len(placed) < config.min_agree and not any(
        (p.cycle_posterior or 0.0) >= config.min_cycle_posterior for p, _ in placed
    ):
        reason = (
            f"joint posterior: {len(placed)} photo(s) place its code, {config.min_agree} needed without a decoder-accepted"
            f" photo (or one sure of its code cycle: posterior {config.min_cycle_posterior})"
        )
    elif not accepted and off is None:
        reason = "joint posterior: no decoder-accepted photo and no telemetry to check the position"
    elif off is not None and (off[0] > config.telemetry_horizontal_m or abs(off[1]) > config.telemetry_vertical_m):
        reason = f"joint posterior: position lies {off[0]:.1f} m across and {abs(off[1]):.1f} m up/down from the telemetry's"
    lon, lat, h = position if position is not None else (None, None, None)
    return Consensus(
        sequence=sequence,
        confirmed=reason is None,
        reason=reason,
        lon=lon,
        lat=lat,
        h=h,
        spread_m=_spread_m([p for p in inliers if p.obs_id in cycle_ids], position) if position is not None else 0.0,
        inliers=[p.obs_id for p in inliers],
        outliers=outliers,
    )


def _view_loglik(
    photos: list[PhotoVote], telemetry: Position | None, config: ConsensusConfig, code: CodeConfig
) -> Callable[[np.ndarray], np.ndarray] | None:
    """log P(views, telemetry | code) of candidate codes from every photo that carries its view of the array, whatever
    it read (``placement.code_view_loglik``); None without a view or a place to look."""
    views = [p for p in photos if p.view is not None]
    near = telemetry or next((pos for _, pos in _placed(photos)), None)
    if not views or near is None:
        return None
    prior = AttitudeBias.prior(config.placement)
    bias = [p.attitude_bias or prior for p in views]
    return functools.partial(
        code_view_loglik, views=[p.view for p in views], bias=bias, prior=telemetry, near=near, config=config.placement, code=code
    )


def _vote_round(
    voters: list[PhotoVote],
    usable: list[PhotoVote],
    unusable: dict[int, str],
    config: ConsensusConfig,
    code: CodeConfig,
    telemetry: Position | None,
    min_agree_share: float,
) -> tuple[Consensus, frozenset[int]]:
    """One vote: the tally of ``voters``, every usable photo judged against the code it gives.

    Returns the consensus and the photos that differ from its code beyond the agreement rule with readings of
    their own (no other photo reads any of their differing values)."""
    n_sym = code.n_symbols
    outliers = dict(unusable)
    voter_ids = {p.obs_id for p in voters}
    confidences = {p.obs_id: _confidences(p, n_sym) for p in usable}
    doubts_all = {p.obs_id for p in usable if p.check_ok is False}
    tally = [[0.0] * 4 for _ in range(n_sym)]
    read_by: list[list[list[PhotoVote]]] = [[[] for _ in range(4)] for _ in range(n_sym)]
    for p in voters:
        for i, (c, conf) in enumerate(zip(p.sequence, confidences[p.obs_id], strict=True)):
            if conf > 0.0:
                v = ord(c) - 48
                tally[i][v] += p.weight * conf
                read_by[i][v].append(p)
    winners = [max(range(4), key=row.__getitem__) for row in tally]
    voted = "".join(map(str, winners))

    def backs(q: PhotoVote, code: str) -> bool:
        """``q`` reads at least three symbols and most of them as ``code`` has them: some evidence for the code (a
        garbage reading matches a quarter of its symbols, another control point's code about five of 19)."""
        read = [i for i, c in enumerate(confidences[q.obs_id]) if c > 0.0]
        return len(read) >= 3 and 2 * sum(q.sequence[i] != code[i] for i in read) < len(read)

    def backed(p: PhotoVote) -> bool:
        """Another photo backs ``p``'s code and no other decoder-accepted photo reads a code of its own."""
        others = [q for q in usable if q.obs_id != p.obs_id]
        return any(backs(q, p.sequence) for q in others) and not any(
            q.accepted and sum(a != b for a, b in zip(q.sequence, p.sequence, strict=True)) > config.max_differing_symbols
            for q in others
        )

    sure = [
        p for p in voters
        if p.accepted and p.code_error is not None and p.code_error <= config.sure_code_error and p.sequence == voted
        and (r := range_m(p, telemetry)) is not None and r < config.sure_range_m and backed(p)
    ]
    k = 1 if sure else config.min_agree

    def doubted(p: PhotoVote, i: int) -> bool:
        return p.obs_id in doubts_all or confidences[p.obs_id][i] < config.doubtful_confidence

    def share(i: int) -> float:
        total = sum(tally[i])
        return tally[i][winners[i]] / total if total > 0 else 0.0

    def support(i: int) -> int:
        return len(read_by[i][winners[i]])

    def settled_by_accepted(i: int) -> bool:
        """Read by one accepted photo and, against it, by one photo that doubted its reading."""
        w = winners[i]
        if not config.accepted_settles_doubt or len(read_by[i][w]) != 1 or not read_by[i][w][0].accepted:
            return False
        dissent = [p for v in range(4) if v != w for p in read_by[i][v]]
        return len(dissent) == 1 and doubted(dissent[0], i)

    weak = [
        i for i in range(n_sym)
        if (support(i) < k and not settled_by_accepted(i)) or share(i) < config.min_symbol_share
    ]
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

    def sure_readers(i: int) -> list[int]:
        """How many photos read symbol ``i`` as each value, each sure of it (a confidence of its own, not doubted)."""
        return [sum(1 for p in read_by[i][v] if p.symbol_confidence is not None and not doubted(p, i)) for v in range(4)]

    def sure_dissent(i: int) -> tuple[int, int]:
        """The most photos that surely read symbol ``i`` as one value other than the voted one, and that value."""
        counts = sure_readers(i)
        v = max((v for v in range(4) if v != winners[i]), key=counts.__getitem__)
        return counts[v], v

    contested = [
        i for i in range(n_sym)
        if config.contested_by and sure_dissent(i)[0] >= max(config.contested_by, sure_readers(i)[winners[i]])
    ]

    def differs(p: PhotoVote) -> list[int]:
        """The symbols where ``p`` reads the voted code otherwise, beyond the agreement rule (else none)."""
        read = confidences[p.obs_id]
        diff = [i for i, (a, b) in enumerate(zip(p.sequence, sequence, strict=True)) if a != b and read[i] > 0.0]
        doubts_diff = len(diff) <= config.max_doubtful_symbols and all(doubted(p, i) for i in diff)
        return diff if len(diff) > config.max_differing_symbols and not doubts_diff else []

    def lone(p: PhotoVote, diff: list[int]) -> bool:
        """No other photo reads any of ``p``'s differing values: two wrong readings that share one stay."""
        return not any(
            q.sequence[i] == p.sequence[i] and confidences[q.obs_id][i] > 0.0
            for q in usable if q.obs_id != p.obs_id for i in diff
        )

    agreeing: list[PhotoVote] = []
    differing: set[int] = set()
    rebutting: list[PhotoVote] = []
    for p in usable:
        if diff := differs(p):
            left_out = "" if p.obs_id in voter_ids else ", left out of the re-vote"
            outliers[p.obs_id] = f"{len(diff)} symbols differ (at {','.join(map(str, diff))}){left_out}"
            if lone(p, diff):
                differing.add(p.obs_id)
            if p.accepted:
                rebutting.append(p)
        else:
            agreeing.append(p)
    exact = [p for p in agreeing if p.sequence == sequence]
    position, same_cycle, placement = _position_of(sequence, exact, agreeing, telemetry, config, code)
    cycle_ids = {p.obs_id for p in same_cycle}
    if placement is None:
        for p in exact:
            if p.obs_id not in cycle_ids:
                outliers[p.obs_id] = "same code, other code cycle (position differs)"
    inliers = [p for p in agreeing if p.obs_id not in outliers]
    total_weight = sum(p.weight for p in usable)
    agree_weight = sum(p.weight for p in inliers)
    n_accepted = sum(1 for p in inliers if p.accepted)
    off = _offset_m(position, telemetry) if position is not None and telemetry is not None else None

    reason = None
    if len(weak) > 1 or (weak and not config.check_digit_fills):
        i = min(weak, key=lambda j: (support(j), shares[j]))
        reason = (
            f"{len(weak)} symbols undecided (symbol {i}: read by {support(i)} photo(s), {shares[i]:.2f} of the vote;"
            f" {k} photos and {config.min_symbol_share:.2f} needed)"
        )
    elif filled is not None and support(filled) < 1:
        reason = f"symbol {filled}: no photo reads the value its check digit implies"
    elif not sequence_check_ok(sequence, code):
        reason = "voted code fails its check digit"
    elif contested:
        n_dissent, value = sure_dissent(i := contested[0])
        reason = f"symbol {i} contested: {n_dissent} photos surely read {value}, the vote {winners[i]}"
    elif sure and sequence != voted:
        reason = f"symbol {filled} was set by the check digit beside a decoder-sure photo, which reads otherwise"
    elif len(inliers) < k:
        reason = f"{len(inliers)} of {len(usable)} photo(s) agree, {k} needed"
    elif agree_weight < min_agree_share * total_weight:
        reason = f"agreeing photos carry {agree_weight / total_weight:.2f} of the weight"
    elif n_accepted < config.min_accepted and (
        filled is not None or off is None or min(shares) < config.unverified_symbol_share
    ):
        i = min(range(n_sym), key=shares.__getitem__)
        why = (
            f"symbol {filled} was set by the check digit, which then checks nothing" if filled is not None
            else "and no telemetry to check the position" if off is None
            else f"or every symbol at {config.unverified_symbol_share:.2f} of its vote: symbol {i} has {shares[i]:.2f}"
        )
        reason = f"{n_accepted} agreeing photo(s) accepted by the decoder, {config.min_accepted} needed ({why})"
    elif position is None:
        reason = "no agreeing photo carries a position"
    elif placement is not None and placement.posterior < config.min_placement_posterior:
        reason = _undecided(placement, config)
    elif placement is None and n_accepted < config.min_accepted and len(placed := _placed(same_cycle)) < config.min_agree and not any(
        (p.cycle_posterior or 0.0) >= config.min_cycle_posterior for p, _ in placed
    ):
        # the code cycle (about 10 m in longitude, inside the telemetry's tolerance) is the decoder's choice; one
        # unaccepted photo's choice, among partial readings that carry no position, is not enough unless it was sure
        reason = (
            f"{len(placed)} photo(s) with the voted code and position, {config.min_agree} needed without a"
            f" decoder-accepted photo (or one sure of its code cycle: posterior {config.min_cycle_posterior})"
        )
    elif off is not None and (off[0] > config.telemetry_horizontal_m or abs(off[1]) > config.telemetry_vertical_m):
        reason = (
            f"voted position lies {off[0]:.1f} m across and {abs(off[1]):.1f} m {'above' if off[1] > 0 else 'below'}"
            " the telemetry's"
            f" ({config.telemetry_horizontal_m:g} and {config.telemetry_vertical_m:g} m allowed)"
        )
    rebutted = reason is None and bool(rebutting) and 2 * len(rebutting) >= n_accepted
    if rebutted:
        # decoder-accepted photos that read two codes, neither clearly more often: two arm tips beside the navigation
        # lights misread alike by two accepted photos outvoted a third accepted one reading them right (fresh 1867
        # h003); one accepted photo of another code among several agreeing ones (a latched code changing) is outvoted.
        # Only the joint posterior may settle it (``rebutted_posterior_error``)
        reason = f"decoder-accepted photos read two codes ({rebutting[0].frame} another, {n_accepted} this one)"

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
        rebutted=rebutted,
    ), frozenset(differing)


def _position_of(
    sequence: str,
    exact: list[PhotoVote],
    viewers: list[PhotoVote],
    telemetry: Position | None,
    config: ConsensusConfig,
    code: CodeConfig,
) -> tuple[Position | None, list[PhotoVote], Placement | None]:
    """The code's position, the ``exact`` photos (those whose position is this code's) that carry it, and the joint
    placement it comes from: the cycle the telemetry and the ``viewers``' views of the array support together where
    any photo carries a view; else the heaviest set of ``exact`` photos in one cycle (``_vote_position``)."""
    views = [p for p in viewers if p.view is not None]
    near = telemetry or next((pos for _, pos in _placed(exact) + _placed(viewers)), None)
    if views and near is not None:
        prior = AttitudeBias.prior(config.placement)
        placement = place(
            sequence, [p.view for p in views], [p.attitude_bias or prior for p in views],  # type: ignore[misc]
            telemetry, near, config.placement, code,
        )
        if placement is not None:
            at = placement.position
            same = [p for p in exact if p.lon is None or math.hypot(*_enu_m((p.lon, p.lat, p.h), at)) <= config.position_tolerance_m]  # type: ignore[arg-type]
            return at, same, placement
    position, same_cycle = _vote_position(exact, config.position_tolerance_m)
    if position is None and viewers:
        position = _recover(sequence, viewers, code)
    return position, same_cycle, None


def _undecided(placement: Placement, config: ConsensusConfig) -> str:
    return (
        f"code cycle undecided: the telemetry and {placement.n_views} photo view(s) give the likeliest a posterior of"
        f" {placement.posterior:.3f}, {config.min_placement_posterior} needed"
    )


def _confidences(photo: PhotoVote, n_sym: int) -> tuple[float, ...]:
    conf = photo.symbol_confidence
    if conf is None or len(conf) != n_sym:
        return (1.0,) * n_sym
    if math.isfinite(sum(conf)) and min(conf) >= 0.0 and max(conf) <= 1.0:  # the usual case, checked in C
        return conf
    return tuple(min(1.0, max(0.0, c)) if math.isfinite(c) else 0.0 for c in conf)


def _enu_m(p: Position, ref: Position) -> tuple[float, float, float]:
    """East, north, up metres of ``p`` from ``ref`` on the local tangent plane.

    The positions compared here lie metres apart at most (photos of one code, a code against its
    telemetry), where the plane's error is far below a millimetre; pyproj's exact transform cost
    more than the rest of the vote."""
    east_m, north_m = metres_per_radian(ref)
    return math.radians(p[0] - ref[0]) * east_m, math.radians(p[1] - ref[1]) * north_m, p[2] - ref[2]


def _offset_m(p: Position, ref: Position) -> tuple[float, float]:
    """(horizontal distance, height difference) in metres."""
    e, n, u = _enu_m(p, ref)
    return math.hypot(e, n), u


def _placed(photos: list[PhotoVote]) -> list[tuple[PhotoVote, Position]]:
    return [(p, (p.lon, p.lat, p.h)) for p in photos if p.lon is not None and p.lat is not None and p.h is not None]


def _median(values: list[float]) -> float:
    s = sorted(values)
    m = len(s) // 2
    return s[m] if len(s) % 2 else (s[m - 1] + s[m]) / 2


def _vote_position(photos: list[PhotoVote], tolerance_m: float) -> tuple[Position | None, list[PhotoVote]]:
    """The position carried by the heaviest set of photos that lie within ``tolerance_m`` of each other.

    Photos of one code differ in position only by whole code cycles (a wrong quotient), so
    the sets are metres apart; photos without a position join whichever set wins. A photo weighs its
    weight times its decoder's posterior of the code cycle, where known: of two photos with the same code, one
    sure of its cycle and one not, the sure one places the point (hard tuning flight 161, control point 4).
    """
    placed = _placed(photos)
    unplaced = [p for p in photos if p.lon is None or p.lat is None or p.h is None]
    if not placed:
        return None, list(photos)
    at: dict[Position, list[PhotoVote]] = {}  # photos of one code and cycle mostly carry the very same position
    for p, pos in placed:
        at.setdefault(pos, []).append(p)
    best: list[PhotoVote] = []
    best_weight = -1.0
    for centre in at:
        near = [q for pos, group in at.items() if math.hypot(*_enu_m(pos, centre)) <= tolerance_m for q in group]
        weight = sum(q.weight * (1.0 if q.cycle_posterior is None else q.cycle_posterior) for q in near)
        if weight > best_weight:
            best, best_weight = near, weight
    position = (
        _median([p.lon for p in best]),  # type: ignore[misc]
        _median([p.lat for p in best]),  # type: ignore[misc]
        _median([p.h for p in best]),  # type: ignore[misc]
    )
    return position, best + unplaced


def _recover(sequence: str, photos: list[PhotoVote], code: CodeConfig) -> Position | None:
    """The voted code's position when no photo read it exactly, with the photos' median position as prior."""
    placed = _placed(photos)
    if not placed:
        return None
    prior = [_median([pos[a] for _, pos in placed]) for a in range(3)]
    rec = recover_position(sequence, *prior, code)
    return rec.lon, rec.lat, rec.h


def _spread_m(photos: list[PhotoVote], position: Position) -> float:
    """RMS 3-D distance (metres) of the agreeing photos' positions from the consensus position."""
    placed = _placed(photos)
    if not placed:
        return 0.0
    return math.sqrt(sum(sum(c * c for c in _enu_m(pos, position)) for _, pos in placed) / len(placed))
