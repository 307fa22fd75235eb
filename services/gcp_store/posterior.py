"""The joint posterior over a deployment's code from every photo's reading, full, partial or refused.

Each photo is independent evidence about the one code its hover showed. A photo's reading is either *sound*
(each symbol read wrong at a rate its kind and its confidence predict, a wrong symbol any of the three other
values) or *garbage* (the LEDs matched to the wrong spots: symbols unrelated to the code, uniform), with a prior
by kind. The code's prior is uniform over the codes that pass the mod-4 check digit. Then

    P(readings | code) = prod over photos of ((1 - g) prod over its read symbols P(read | true) + g 4^-n_read)

and the posterior of a code is that over its sum across every valid code. That sum expands over which photos are
garbage (2^n terms, ``MAX_PHOTOS`` photos at most), each a product over symbols tied by the check digit, which a
walk over the data symbols' sum mod 4 takes exactly. Partial readings of different photos complete each other; a
photo whose own check digit failed still counts, at its kind's (higher) error rates.

``ReadingModel``: the error rates, fitted on tuning flights by ``fit_reading_model`` (``python -m
benchmarks.bench_gcp_chain --fit-posterior``).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize

KINDS = ("accepted", "accepted_unsure", "check_ok_likely", "check_ok", "filled_likely", "filled", "check_failed", "partial")
"""accepted by the decoder, its estimated code error at most ``SURE_CODE_ERROR``, and above it (or unknown);
decoded, check digit right, refused, its code error at most ``LIKELY_CODE_ERROR``, and above it (or unknown); a
hidden digit filled from the check digit, refused, likewise; check digit failed (the sequence as read, the
decoder's repair undone: ``store.as_read``); a partial reading (too_few_leds)."""

SURE_CODE_ERROR = 0.005
LIKELY_CODE_ERROR = 0.1
"""The decoder's estimated code error (``DecodeResult.code_error``) splits its photos by how often their codes are
wrong: on the hard tuning flights (100, 160-176) accepted photos at most 0.005 had 2 of 284 codes wrong, above it 3
of 27; refused photos with the check digit right at most 0.1 had 6 of 50 wrong, above it 42 of 61; filled ones 5 of
31 and 56 of 71. Within a kind, symbol confidence alone did not tell these apart."""

CONFIDENCE_EDGES = (0.5, 0.8, 0.9, 0.95, 0.98, 0.99)
"""Bins of a symbol's confidence: [0, 0.5), [0.5, 0.8), ..., [0.99, 1]."""

MAX_PHOTOS = 8
"""The heaviest photos the posterior weighs (2^8 garbage assignments: 6 ms a vote); a hover photographed more often is
judged on these."""


def photo_kind(accepted: bool | None, check_ok: bool | None, placed: bool, code_error: float | None = None) -> str:
    """The photo's kind (``KINDS``) from what the store keeps of it; ``placed``: it carries a position (a partial
    reading does not); ``code_error``: the decoder's estimate that its code is wrong (None: unknown, results.jsonl)."""
    if accepted:
        return "accepted" if code_error is not None and code_error <= SURE_CODE_ERROR else "accepted_unsure"
    likely = code_error is not None and code_error <= LIKELY_CODE_ERROR
    if check_ok is None:
        return ("filled_likely" if likely else "filled") if placed else "partial"
    if check_ok:
        return "check_ok_likely" if likely else "check_ok"
    return "check_failed"


ACCEPTED_FLOOR = 0.01
"""The least error rate of a decoder-accepted photo's symbol. Its symbols are rarely wrong (5 of 3914 on the tuning
flights), but when they are, they are wrong together: an accepted code that is wrong is wrong in two symbols whose
errors keep the check digit (2 of 206 accepted photos), where independent errors at the fitted rate would make
that a hundred times rarer. At 0.01 a given pair of errors is about as likely as observed (cross-validated: 138 ->
137 points, none wrong at either)."""


SHARED_MISREADING = 0.0107
"""``ReadingModel.shared_misreading`` as measured on the hard tuning flights (``fit_shared_misreading``, 26 flights):
the rate at which an LED of a deployment looks like another colour to photos from beyond 200 m alike (those nearer see
it less: ``FOLLOW_BY_RANGE``), mostly the arm tips 4, 9, 18 beside the navigation lights. A single rate for photos at
every range (0.004, session 7) left two or three photos ten times too sure below 0.01 beyond 150 m and near ones'
dissent unheard."""

RANGE_EDGES_M = (100.0, 150.0, 200.0)
"""Bands of a photo's range (observer to array): [0, 100), [100, 150), [150, 200), [200, inf) metres."""


def range_band(range_m: float) -> int:
    """The index of ``range_m``'s band in ``RANGE_EDGES_M`` (infinity: the last)."""
    return int(np.searchsorted(RANGE_EDGES_M, range_m, "right"))


FOLLOW_BY_RANGE = (0.111, 0.491, 0.659, 1.0)
"""``ReadingModel.follow_by_range`` fitted on the hard tuning flights (``fit_shared_misreading``, 26 flights): of 4064
(point, LED) pairs read by two sound photos nearer than 100 m none read the same wrong value (22 flights), against
0.4 % of the pairs at 100-150 m and 0.7-1.1 % beyond 150 m, so near photos' readings of an LED are nearly independent
where far photos misread it alike. Two-fold fits: (0.166, 0.575, 0.821, 1) and (0.065, 0.429, 0.5, 1)."""

FOLLOW_UNKNOWN = 0.426
"""``ReadingModel.follow_unknown`` fitted on the same flights: two photos of unknown range share a misreading of an LED
at 0.0107 * 0.426^2 = 0.0019, the tuning pairs' excess over independent errors pooled over every range."""

RANGE_FACTOR = (0.452, 0.838, 0.974, 0.977)
"""``ReadingModel.range_factor`` fitted on the same flights (``fit_range_factor``): photos nearer than 100 m misread a
symbol at 0.45 of what their kind and confidence say (accepted ones: none of 4137 symbols, 22 flights)."""


@dataclass(frozen=True)
class ReadingModel:
    """How a photo of each kind reads a symbol: the error rate per confidence bin (``CONFIDENCE_EDGES``) and then
    one for a reading without confidences (results.jsonl), and the probability that the photo is garbage."""

    symbol_error: dict[str, tuple[float, ...]]
    garbage: dict[str, float]
    confusion: tuple[tuple[float, ...], ...] = ((0.0, 1 / 3, 1 / 3, 1 / 3),) * 4
    """confusion[read][true]: where a symbol read wrong truly came from (rows sum to 1, zero diagonal); pooled over
    kinds."""
    led_factor: tuple[float, ...] = ()
    """Per LED, how much more often than on average its symbol is read wrong (the arm tips beside the navigation
    lights: about 3 times); empty: 1 each. It scales the shared misreading (``shared_by_led``) and the symbol error
    rates (those of a reading ``by_value``: ``led_value_factor``)."""
    led_value_factor: tuple[tuple[float, ...], ...] = ()
    """Per LED and value read, how much more often than on average that reading is wrong: an arm tip beside a
    navigation light reads as the light's colour when it is not (LED 9, rear right, white: 26 % of its white readings
    wrong on the hard tuning flights against 2-5 % of its other values; LED 18, front left, red: 19 % of its red
    readings), so photos reading the light's colour there agree on it far less than on another value. Used where a
    reading is weighed ``by_value`` (``photo_loglik``); empty: ``led_factor`` for every value."""
    shared_misreading: float = 0.0
    """Probability that one LED of a deployment looks like another colour to the photos alike (a light beside it,
    the view of the hover), so that their readings of it err together rather than independently."""
    follow_by_range: tuple[float, ...] = ()
    """Per range band (``RANGE_EDGES_M``), the probability that a photo taken from there sees such a shared
    misreading (``fit_shared_misreading``); empty: 1, every photo alike."""
    follow_unknown: float = 1.0
    """... and a photo of unknown range (no view: results.jsonl without its dataset): the rate pooled over every
    range, so that two such photos share a misreading as often as two tuning photos did on average."""

    range_factor: tuple[float, ...] = ()
    """Per range band (``RANGE_EDGES_M``), how much more often than its kind and confidence say a photo's symbol is
    read wrong (``fit_range_factor``); empty, or a photo of unknown range: 1."""

    def follow(self, range_m: float | None) -> float:
        """How likely a photo taken from ``range_m`` metres (None: unknown) sees the deployment's shared misreading."""
        if range_m is None and self.follow_by_range:
            return self.follow_unknown
        return self._band_value(self.follow_by_range, range_m)

    @staticmethod
    def _band_value(values: tuple[float, ...], range_m: float | None) -> float:
        if range_m is None or not values or not math.isfinite(range_m):
            return 1.0
        return values[min(len(values) - 1, range_band(range_m))]

    def photo_loglik(
        self, kind: str, sequence: str, confidence: Sequence[float] | None, range_m: float | None = None,
        by_value: bool = False,
    ) -> tuple[np.ndarray, float]:
        """(log P(read | true) per symbol and true value [n_sym, 4], log P(readings | garbage)) of a photo taken from
        ``range_m`` metres (None: unknown); ``by_value``: each symbol's error rate by its LED and the value read
        (``led_value_factor``), else by its LED alone.

        A symbol with confidence 0 is no reading (an unmatched LED, a digit filled from the check digit)."""
        n = len(sequence)
        errors = np.asarray(self.symbol_error[kind], dtype=float)
        if confidence is None:
            read = np.ones(n, dtype=bool)
            e = np.full(n, errors[-1])
        else:
            conf = np.asarray(confidence, dtype=float)
            read = conf > 0.0
            e = errors[np.searchsorted(CONFIDENCE_EDGES, conf, side="right")]
        values = np.frombuffer(sequence.encode(), dtype=np.uint8) - 48
        if by_value and self.led_value_factor:
            e = np.minimum(0.75, e * self._value_factor[np.arange(n), values])
        elif self.led_factor:
            e = np.minimum(0.75, e * np.asarray(self.led_factor[:n]))
        e = np.minimum(0.75, e * self._band_value(self.range_factor, range_m))
        table = self._log_wrong[values] + np.log(e)[:, None]
        table[np.arange(n), values] = np.log1p(-e)
        table[~read] = 0.0
        n_read = int(read.sum())
        return table, n_read * math.log(0.25)

    @property
    def shared_by_led(self) -> tuple[float, ...] | float:
        """``shared_misreading`` per LED, in proportion to its ``led_factor``."""
        if not self.led_factor:
            return self.shared_misreading
        return tuple(min(0.5, self.shared_misreading * f) for f in self.led_factor)

    @functools.cached_property
    def _value_factor(self) -> np.ndarray:
        return np.asarray(self.led_value_factor, dtype=float)

    @functools.cached_property
    def _log_wrong(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.log(np.asarray(self.confusion, dtype=float))


DEFAULT_READING_MODEL = ReadingModel(
    # fitted on the hard tuning flights 100, 160-176, store8_s142-145, store9_s146-149 (26 flights, 306 points; the
    # chains of sessions 6-9; check-failed photos as read, their repairs undone), with the range bands' factors and
    # shared misreading: python -m benchmarks.bench_gcp_chain --fit-posterior --cache C D...
    symbol_error={
        "accepted": (0.0294, 0.0135, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01),
        "accepted_unsure": (0.1923, 0.0938, 0.0333, 0.0333, 0.01, 0.01, 0.01, 0.01),
        "check_ok_likely": (0.0648, 0.0648, 0.0648, 0.0373, 0.0138, 0.0138, 0.002, 0.0095),
        "check_ok": (0.375, 0.2448, 0.0991, 0.0777, 0.0174, 0.0159, 0.0159, 0.0685),
        "filled_likely": (0.5, 0.1875, 0.1875, 0.1591, 0.0109, 0.0054, 0.0029, 0.008),
        "filled": (0.4271, 0.3298, 0.2971, 0.2682, 0.0449, 0.0283, 0.0096, 0.0746),
        "check_failed": (0.5138, 0.303, 0.1863, 0.123, 0.0548, 0.0307, 0.0205, 0.0782),
        "partial": (0.3098, 0.1327, 0.0409, 0.0174, 0.0132, 0.0132, 0.0068, 0.0379),
    },
    garbage={
        "accepted": 0.005, "accepted_unsure": 0.0104, "check_ok_likely": 0.0211, "check_ok": 0.3011,
        "filled_likely": 0.0128, "filled": 0.2748, "check_failed": 0.2071, "partial": 0.1463,
    },
    confusion=(
        (0.0, 0.2007, 0.4572, 0.3421),
        (0.503, 0.0, 0.2727, 0.2242),
        (0.5442, 0.1088, 0.0, 0.3469),
        (0.5259, 0.0517, 0.4224, 0.0),
    ),
    led_factor=(
        0.229, 0.909, 1.17, 0.678, 1.955, 0.454, 0.469, 0.766, 0.753, 2.98,
        0.603, 0.926, 0.252, 1.21, 0.481, 0.984, 0.637, 0.678, 2.746,
    ),
    led_value_factor=(  # per LED, the value read white / red / green / blue (fitted with the rest; used by_value)
        (0.295, 0.139, 0.066, 0.398), (1.756, 0.657, 0.431, 0.86), (2.265, 0.947, 0.619, 0.81),
        (0.454, 0.87, 0.897, 0.451), (1.558, 1.203, 3.207, 1.579), (0.576, 0.444, 0.488, 0.256),
        (0.835, 0.494, 0.159, 0.435), (1.103, 0.701, 0.95, 0.384), (0.468, 0.777, 0.629, 1.197),
        (7.771, 2.04, 1.032, 0.783), (0.754, 0.323, 0.536, 0.726), (0.825, 1.057, 1.349, 0.512),
        (0.5, 0.052, 0.13, 0.849), (1.473, 1.063, 1.618, 0.618), (1.009, 0.279, 0.323, 0.313),
        (1.886, 0.708, 0.508, 0.83), (1.421, 0.329, 0.28, 0.542), (0.892, 0.743, 0.309, 0.825),
        (3.631, 5.66, 1.043, 0.656),
    ),
    shared_misreading=SHARED_MISREADING,
    follow_by_range=FOLLOW_BY_RANGE,
    follow_unknown=FOLLOW_UNKNOWN,
    range_factor=RANGE_FACTOR,
)


@dataclass(frozen=True)
class CodePosterior:
    sequence: str
    p_wrong: float
    """1 - the posterior probability of ``sequence``."""
    p_sound: list[float]
    """Per photo (in the order given), the posterior probability that its reading is sound given ``sequence``."""


def _logsumexp(a: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(a, axis=axis, keepdims=True)
    return np.squeeze(m, axis) + np.log(np.sum(np.exp(a - m), axis=axis))


_SHIFT = np.array([[(s - t) % 4 for t in range(4)] for s in range(4)])


def _log_code_sum(factors: np.ndarray) -> np.ndarray:
    """log of the sum over valid codes (symbol 0 = the data symbols' sum mod 4) of prod_i exp(factors[..., i, code_i])."""
    scale = factors.max(axis=-1)
    f = np.exp(factors - scale[..., None])
    acc = f[..., 1, :]  # acc[..., s]: the data symbols so far summing to s mod 4
    for i in range(2, factors.shape[-2]):
        acc = (acc[..., _SHIFT] * f[..., i, None, :]).sum(axis=-1)
    return np.log((acc * f[..., 0, :]).sum(axis=-1)) + scale.sum(axis=-1)


def _best_valid(factors: np.ndarray) -> tuple[int, ...]:
    """The likeliest code under per-symbol log factors [n_sym, 4] that passes the check digit (or one symbol off the
    per-symbol best, changed where it costs least)."""
    best = factors.argmax(axis=1)
    data_sum = int(best[1:].sum())
    if best[0] == data_sum % 4:
        return tuple(int(v) for v in best)
    index = np.arange(len(best))
    needed = (best[0] - (data_sum - best)) % 4  # the value each data symbol needs for the check to pass
    needed[0] = data_sum % 4
    i = int(np.argmax(factors[index, needed] - factors[index, best]))
    best[i] = needed[i]
    return tuple(int(v) for v in best)


def _with_shared_misreading(
    sound: np.ndarray, tables: np.ndarray, factors: np.ndarray, rho: np.ndarray, follow: np.ndarray
) -> np.ndarray:
    """Per garbage assignment (``sound``: rows of 1 where a photo is sound), symbol and true value, the photos' joint
    reading likelihood when with probability ``rho`` (per symbol) the LED looks like one of the other three values,
    and each sound photo then sees that value with its probability ``follow`` (its range's susceptibility) and the
    LED's own otherwise: (1 - rho) prod_p L_p(t) + rho mean over v != t of prod_p (f_p L_p(v) + (1 - f_p) L_p(t)).
    ``factors``: the independent term's log, sum_p log L_p(t). With every ``follow`` 1 the photos see the other
    value all alike."""
    if not rho.any():
        return factors
    # mix[p, i, t, v] = log(f_p L_p(i, v) + (1 - f_p) L_p(i, t)); an unread symbol (a row of zeros) gives 0
    if (follow >= 1.0).all():
        mix = np.broadcast_to(tables[:, :, None, :], (*tables.shape[:2], 4, 4))
    else:
        f = follow[:, None, None, None]
        mix = np.logaddexp(np.log(f) + tables[:, :, None, :], np.log1p(-np.minimum(f, 1.0 - 1e-12)) + tables[:, :, :, None])
    shared = np.einsum("an,nitv->aitv", sound, mix)
    off = ~np.eye(4, dtype=bool)
    shared = np.where(off, shared, -np.inf)
    with np.errstate(divide="ignore"):
        return np.logaddexp(
            np.log1p(-rho)[:, None] + factors,
            np.log(rho / 3.0)[:, None] + _logsumexp(shared, axis=-1),
        )


def code_posterior(
    readings: Iterable[tuple[np.ndarray, float, float]],
    shared_misreading: Sequence[float] | float = 0.0,
    view_loglik: Callable[[np.ndarray], np.ndarray] | None = None,
    follow: Sequence[float] | None = None,
) -> CodePosterior | None:
    """The likeliest code and its posterior from the photos' ``(log table, log garbage likelihood, garbage prior)``
    (``ReadingModel.photo_loglik`` and ``ReadingModel.garbage``); None without a photo. ``shared_misreading``:
    ``ReadingModel.shared_by_led``; ``follow``: per photo, how likely it sees a shared misreading
    (``ReadingModel.follow`` of its range; None: every photo 1). ``view_loglik``: log P(views | code) of candidate codes ((m, n_sym) symbol
    values -> (m,), up to a constant), the photos' views of the array (``placement.code_view_loglik``), weighed as
    ``_with_views`` says."""
    photos = list(readings)
    if not photos:
        return None
    tables = np.stack([t for t, _, _ in photos])
    n, n_sym = tables.shape[0], tables.shape[1]
    log_sound = np.log1p(-np.array([g for _, _, g in photos]))
    log_garbage = np.log(np.array([g for _, _, g in photos])) + np.array([u for _, u, _ in photos])
    sound = np.array(list(itertools.product((1, 0), repeat=n)), dtype=float)  # row 0: every photo sound
    rho = np.broadcast_to(np.asarray(shared_misreading, dtype=float), (n_sym,))
    follows = np.ones(n) if follow is None else np.asarray(follow, dtype=float)
    factors = _with_shared_misreading(sound, tables, np.einsum("an,nij->aij", sound, tables), rho, follows)
    prior = sound @ log_sound + (1 - sound) @ log_garbage
    log_evidence = float(_logsumexp(prior + _log_code_sum(factors), axis=0))
    # candidates: the best code with every photo sound, with each photo alone sound, and with each left out
    everyone = (1 << n) - 1  # the row of an assignment: bit n-1-j set where photo j is garbage
    rows = [0, *(everyone ^ (1 << (n - 1 - j)) for j in range(n)), *(1 << (n - 1 - j) for j in range(n))]
    best_code: tuple[int, ...] = ()
    best_terms = prior
    best_ll = -math.inf
    for row in dict.fromkeys(rows):
        code = _best_valid(factors[row])
        terms = prior + factors[:, np.arange(n_sym), code].sum(axis=1)
        ll = float(_logsumexp(terms, axis=0))
        if ll > best_ll:
            best_code, best_terms, best_ll = code, terms, ll
    p_wrong = max(0.0, -math.expm1(best_ll - log_evidence))
    if view_loglik is not None:
        best_code, best_terms, p_wrong = _with_views(
            factors, prior, log_evidence, [best_code, *(_best_valid(factors[row]) for row in dict.fromkeys(rows))],
            view_loglik,
        )
        best_ll = float(_logsumexp(best_terms, axis=0))
    p_sound = (np.exp(best_terms - best_ll)[:, None] * sound).sum(axis=0)
    return CodePosterior(
        sequence="".join(map(str, best_code)),
        p_wrong=p_wrong,
        p_sound=[float(p) for p in p_sound],
    )


_PAIRS = np.array([(i, j, d) for i, j in itertools.combinations(range(64), 2) for d in (1, 2, 3)], dtype=np.int64)
"""(symbol i, symbol j, step) of every two-symbol move that keeps the check digit: i the check digit and j a data
symbol moved alike, or two data symbols in opposite ways (codes of up to 64 symbols)."""

VIEW_CANDIDATES = 160
"""The candidates likeliest by their readings that are weighed with their views (about 10 ms a vote); the others are
left to the readings' remaining mass."""


def _two_symbol_neighbours(code: tuple[int, ...], n_sym: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every code that passes the check digit and differs from ``code`` (which does) in two symbols: the nearest
    valid codes. As (symbol i, its value, symbol j, its value) arrays."""
    pairs = _PAIRS[_PAIRS[:, 1] < n_sym]
    i, j, d = pairs.T
    base = np.asarray(code, dtype=np.int64)
    return i, (base[i] + d) % 4, j, (base[j] + np.where(i == 0, d, -d)) % 4


def _with_views(
    factors: np.ndarray,
    prior: np.ndarray,
    log_evidence: float,
    seeds: list[tuple[int, ...]],
    view_loglik: Callable[[np.ndarray], np.ndarray],
) -> tuple[tuple[int, ...], np.ndarray, float]:
    """The likeliest code by readings and views together, its terms per garbage assignment (readings only) and its
    probability of being wrong.

    The views' likelihood hangs on the position, which no walk over the symbols sums exactly, so it is weighed
    exactly on candidates: the ``seeds`` (the readings' likeliest codes) and every valid code two symbols from one
    (a misreading that keeps the check digit: two photos sharing one, or an accepted photo's pair of errors), the
    ``VIEW_CANDIDATES`` likeliest by their readings. The readings' remaining mass over all other codes
    counts at the best view likelihood among the candidates, so the views never make a code surer than its readings
    against codes they did not weigh."""
    n_sym = factors.shape[1]
    index = np.arange(n_sym)
    codes, log_reads = [], []
    for seed in dict.fromkeys(seeds):
        s = np.asarray(seed, dtype=np.int64)
        at_seed = factors[:, index, s]  # (assignments, n_sym)
        base = prior + at_seed.sum(axis=1)
        i, vi, j, vj = _two_symbol_neighbours(seed, n_sym)
        terms = base[:, None] + factors[:, i, vi] - at_seed[:, i] + factors[:, j, vj] - at_seed[:, j]
        moved = np.repeat(s[None, :], len(i), axis=0)
        moved[np.arange(len(i)), i] = vi
        moved[np.arange(len(i)), j] = vj
        codes += [s[None, :], moved]
        log_reads += [_logsumexp(base[:, None], axis=0), _logsumexp(terms, axis=0)]
    every = np.concatenate(codes)
    _, first = np.unique(every @ (4 ** np.arange(n_sym, dtype=np.int64)), return_index=True)  # a code as one integer
    cands, log_read = every[first], np.concatenate(log_reads)[first]
    kept = np.argsort(-log_read, kind="stable")[:VIEW_CANDIDATES]
    cands, log_read = cands[kept], log_read[kept]
    log_view = np.asarray(view_loglik(cands), dtype=float)
    log_view = np.where(np.isfinite(log_view), log_view, -np.inf)
    weighed = float(np.exp(_logsumexp(log_read, axis=0) - log_evidence))
    rest = log_evidence + math.log1p(-weighed) if weighed < 1.0 else -math.inf
    if not np.isfinite(log_view).any():  # no view places any candidate: the readings alone
        log_view = np.zeros(len(cands))
    joint = log_read + log_view
    best = int(np.argmax(joint))
    total = np.logaddexp(float(_logsumexp(joint, axis=0)), rest + float(log_view.max()))
    code = cands[best]
    terms = prior + factors[:, index, code].sum(axis=1)
    return tuple(int(v) for v in code), terms, max(0.0, -math.expm1(float(joint[best]) - total))


def sound_probability(reading: tuple[np.ndarray, float, float], sequence: str) -> float:
    """One photo's posterior probability that its reading is sound given the code ``sequence``, on its own
    (``reading``: ``(log table, log garbage likelihood, garbage prior)`` as for ``code_posterior``)."""
    table, garbage_ll, g = reading
    sound_ll = math.log1p(-g) + sum(table[i][ord(c) - 48] for i, c in enumerate(sequence))
    return 1.0 / (1.0 + math.exp(min(700.0, math.log(g) + garbage_ll - sound_ll)))


def fit_reading_model(
    photos: Iterable[tuple[str, str, Sequence[float] | None, str]],
    garbage_errors: int = 4,
    floor: float = 0.002,
    accepted_floor: float = ACCEPTED_FLOOR,
    shared_misreading: float = SHARED_MISREADING,
) -> ReadingModel:
    """Error rates from photos of known codes: ``(kind, sequence read, confidences or None, true sequence)``.

    A photo with ``garbage_errors`` or more symbols wrong counts as garbage; the others' symbols give each
    confidence bin's error rate (half a count of prior each way, at least ``floor``, never rising with confidence),
    and the last rate, for readings without confidences, is their overall one. Each LED's factor is its error rate
    over the overall one (one error and the mean rate's reads of prior), and each (LED, value read)'s its error rate
    over the overall one (one error and the LED's rate's reads of prior); ``shared_misreading`` is kept as given."""
    n_bins = len(CONFIDENCE_EDGES) + 1
    wrong = {k: np.zeros(n_bins + 1) for k in KINDS}
    read = {k: np.zeros(n_bins + 1) for k in KINDS}
    garbage = dict.fromkeys(KINDS, 0)
    total = dict.fromkeys(KINDS, 0)
    confusion = np.ones((4, 4)) - np.eye(4)  # one count of prior on each error
    led_wrong: Counter[int] = Counter()
    led_read: Counter[int] = Counter()
    value_wrong: Counter[tuple[int, int]] = Counter()
    value_read: Counter[tuple[int, int]] = Counter()
    for kind, sequence, confidence, truth in photos:
        conf = confidence if confidence is not None else (1.0,) * len(sequence)
        symbols = [(i, ch != truth[i]) for i, ch in enumerate(sequence) if conf[i] > 0.0]
        if not symbols:
            continue
        total[kind] += 1
        if sum(w for _, w in symbols) >= garbage_errors:
            garbage[kind] += 1
            continue
        for i, w in symbols:
            led_read[i] += 1
            led_wrong[i] += w
            value_read[i, ord(sequence[i]) - 48] += 1
            value_wrong[i, ord(sequence[i]) - 48] += w
            if w:
                confusion[ord(sequence[i]) - 48, ord(truth[i]) - 48] += 1
            for b in (sum(conf[i] >= edge for edge in CONFIDENCE_EDGES), n_bins):
                read[kind][b] += 1
                wrong[kind][b] += w
    rates = {}
    for kind in KINDS:
        r = np.maximum((wrong[kind] + 0.5) / (read[kind] + 1.0), accepted_floor if kind.startswith("accepted") else floor)
        binned = np.maximum.accumulate(r[:n_bins][::-1])[::-1]
        rates[kind] = tuple(round(float(v), 4) for v in (*binned, r[n_bins]))
    confusion /= confusion.sum(axis=1, keepdims=True)
    mean = sum(led_wrong.values()) / max(1, sum(led_read.values()))
    n_led = max(led_read, default=-1) + 1
    mean = max(mean, 1e-6)
    led_factor = tuple(round((led_wrong[i] + 1.0) / (led_read[i] + 1.0 / mean) / mean, 3) for i in range(n_led))
    led_value_factor = tuple(
        tuple(
            round((value_wrong[i, v] + 1.0) / (value_read[i, v] + 1.0 / (mean * led_factor[i])) / mean, 3)
            for v in range(4)
        )
        for i in range(n_led)
    )
    return ReadingModel(
        symbol_error=rates,
        garbage={k: round(max((garbage[k] + 0.5) / (total[k] + 1.0), 0.005), 4) for k in KINDS},
        confusion=tuple(tuple(round(float(v), 4) for v in row) for row in confusion),
        led_factor=led_factor,
        led_value_factor=led_value_factor,
        shared_misreading=shared_misreading,
    )


Photo = tuple[str, str, Sequence[float] | None, str]
"""(kind, sequence read, confidences or None, true sequence): a photo of a known code, ``fit_reading_model``'s input."""


def _judged(
    photo: Photo, model: ReadingModel, garbage_errors: int, range_m: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """A sound photo of a known code (fewer than ``garbage_errors`` of its read symbols wrong) as the fits count it:
    (read, wrong, values read, ``model``'s error rate) per symbol, the rate at ``range_m``; None for a garbage one."""
    kind, sequence, confidence, truth = photo
    read = np.array([c > 0.0 for c in confidence]) if confidence is not None else np.ones(len(sequence), bool)
    wrong = np.array([a != b for a, b in zip(sequence, truth, strict=True)]) & read
    if wrong.sum() >= garbage_errors:
        return None
    table, _ = model.photo_loglik(kind, sequence, confidence, range_m)
    values = np.frombuffer(sequence.encode(), dtype=np.uint8) - 48
    return read, wrong, values, 1.0 - np.exp(table[np.arange(len(sequence)), values])


def fit_shared_misreading(
    points: Iterable[Sequence[tuple[Photo, float]]], model: ReadingModel, garbage_errors: int = 4
) -> tuple[float, tuple[float, ...], float]:
    """``(shared_misreading, follow_by_range, follow_unknown)`` from control points of known codes: each point's photos with their
    ranges (metres). Every pair of a point's sound photos (fewer than ``garbage_errors`` symbols wrong) that both read
    an LED counts, by the two photos' range bands: how often they read the same wrong value, against how often
    ``model``'s independent errors would (each photo's error rate times the chance both pick the same wrong value).
    The excess of band pair (a, b) is ``shared_misreading * led_factor * follow_a * follow_b`` per pair and LED, fitted
    by Poisson maximum likelihood; the most susceptible band follows with probability 1, the others never more than a
    farther band. ``follow_unknown`` is the rate of every pair pooled, over the most susceptible band's."""
    n_band = len(RANGE_EDGES_M) + 1
    confusion = np.asarray(model.confusion, dtype=float)
    pick = confusion / confusion.sum(axis=0, keepdims=True)  # pick[v, t]: P(read v | true t, read wrong)
    same = (pick**2).sum(axis=0)  # P(two independent errors pick the same value | true t)
    led = np.asarray(model.led_factor) if model.led_factor else None
    observed = np.zeros((n_band, n_band))
    expected = np.zeros((n_band, n_band))
    exposure = np.zeros((n_band, n_band))
    for photos in points:
        sound = [
            (*judged, range_band(range_m))
            for photo, range_m in photos
            if (judged := _judged(photo, model, garbage_errors, range_m)) is not None
        ]
        if len(sound) < 2:
            continue
        t = np.frombuffer(photos[0][0][3].encode(), dtype=np.uint8) - 48  # the point's true code
        for (ra, wa, va, ea, ba), (rb, wb, vb, eb, bb) in itertools.combinations(sound, 2):
            both = ra & rb
            lo, hi = sorted((ba, bb))
            observed[lo, hi] += int((both & wa & wb & (va == vb)).sum())
            expected[lo, hi] += float((ea * eb * same[t])[both].sum())
            exposure[lo, hi] += float(led[: len(both)][both].sum() if led is not None else both.sum())
    cells = exposure > 0

    def loss(log_r: np.ndarray) -> float:
        r = np.exp(log_r)
        mu = expected + exposure * np.outer(r, r) + 1e-12
        return float(-(observed * np.log(mu) - mu)[cells].sum())

    start = np.full(n_band, math.log(math.sqrt(0.004)))
    fit = minimize(loss, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 4000})
    r = np.exp(np.clip(fit.x, -12.0, 0.0))
    r = np.maximum.accumulate(r)  # a farther photo is never less susceptible
    rho = float(r.max() ** 2)
    pooled = max(0.0, float(observed.sum() - expected.sum())) / max(float(exposure.sum()), 1.0)
    return round(rho, 5), tuple(round(float(v / r.max()), 3) for v in r), round(min(1.0, math.sqrt(pooled / rho)), 3)


def fit_range_factor(photos: Iterable[tuple[Photo, float]], model: ReadingModel, garbage_errors: int = 4) -> tuple[float, ...]:
    """``ReadingModel.range_factor`` from photos of known codes with their ranges (metres): per range band, the
    sound photos' wrong symbols over what ``model`` (without a range factor) expects of them, with one error of prior
    each way."""
    plain = replace(model, range_factor=())
    n_band = len(RANGE_EDGES_M) + 1
    observed = np.zeros(n_band)
    expected = np.zeros(n_band)
    for photo, range_m in photos:
        if (judged := _judged(photo, plain, garbage_errors)) is None:
            continue
        read, wrong, _values, error = judged
        band = range_band(range_m)
        observed[band] += wrong.sum()
        expected[band] += float(error[read].sum())
    return tuple(round(float(v), 3) for v in (observed + 1.0) / (expected + 1.0))
