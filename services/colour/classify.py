"""Per-frame colour classification of the matched LEDs.

Paper 2.4.3: K-Means of all LEDs of one frame into four clusters, clusters named by their
centres (white: bright and unsaturated, the others by dominant channel). Beyond the paper:

- **Hue plane.** Clustering runs on the chromaticity of the light each LED adds (features.py),
  as a point in the chromaticity plane around the frame's white point, its radius compressed
  so that any clearly coloured spot lies on the unit circle. A WS2812 spot that is diluted by
  blur or a bright background keeps its hue angle but loses radius, so in this plane the
  four colours form compact clusters: white near the centre, red, green and blue 120 deg apart.
- **Codes lacking colours.** About 1.7 % of random codes lack one of the four colours (the
  firmware may show fewer). K-Means centres closer than ``merge_distance`` merge, and the
  remaining clusters are named by a one-to-one assignment to the colours' hue directions, so
  a three-colour code is not forced into four colours.
- **Confidence.** Every symbol carries the margin between its own colour's centre and the
  nearest other colour's centre, lowered where the LED's own hue names another colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from services.colour.features import CHROMA, N_FEATURES, SATURATION, SPOT_CHROMA, VALUE, median

WHITE, RED, GREEN, BLUE = 0, 1, 2, 3
GREY = np.full(3, 1.0 / 3.0)
_PLANE = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, -2.0]]) / np.array([[np.sqrt(2.0)], [np.sqrt(6.0)]])
"""Orthonormal basis of the chromaticity plane r + g + b = 1."""
PURE_HUES_DEG = (30.0, 150.0, 270.0)
"""Hue angles of pure R, G, B in that plane (x = (r - g)/sqrt 2, y = (r + g - 2b)/sqrt 6)."""


@dataclass(frozen=True)
class ClassifyConfig:
    n_clusters: int = 4
    mode: str = "merge"
    """'merge': clusters in the hue plane, close ones merged, named one-to-one (codes lacking colours decode);
    'paper': exactly four clusters of the paper's descriptors, one per colour (white by brightness and
    saturation, the others by dominant channel)."""
    hues_deg: tuple[float, float, float] = (35.0, 169.0, 247.0)
    """Hue angles of the red, green and blue LEDs as a camera sees them in linear light (medians over the
    tuning flights): a WS2812's blue (about 465 nm) excites the green channel too and lands towards cyan, its
    green towards blue (pure primaries: PURE_HUES_DEG)."""
    colour_radius: float = 0.15
    """Chromaticity distance from the white point at which a spot counts as fully coloured."""
    coloured_whiteness: float = 0.5
    """A spot whose whiteness (least over largest channel of all the light it adds, features.py) is at most this
    counts as fully coloured, however white its rim looks: a far green LED's rim is nearly white in hue, but only
    a white LED carries much light in all three channels."""
    white_radius: float = 0.45
    """A cluster centre nearer the hue plane's centre than this (in units of colour_radius) is white."""
    white_shift: float = 0.05
    """Largest chromaticity offset of a white LED from grey (white-balance drift) used to find the white point. A
    camera's white balance scales each channel by a few per cent, which moves a white LED's rim chromaticity by 0.015
    (median) to 0.05 (99 %, tuning flights); a far green LED washed out by its clipped core and its neighbours' glow
    lies 0.02-0.12 from grey (median 0.06). With a wider search (0.09) such greens joined the white point, dragging
    it towards green and themselves into white (tuning flights: 301 -> 262 of 17,487 symbols wrong at 0.05)."""
    merge_distance: float = 0.35
    """K-Means centres closer than this in the hue plane are one colour."""
    min_spread: float = 0.25
    """Floor of the within-colour spread (hue-plane units) behind the symbol confidence."""
    doubtful_white_radius: float = 0.2
    """An LED named white is doubtful (its confidence at most ``doubtful_white_confidence``) when it lies farther than
    this from the hue plane's centre..."""
    doubtful_white_ratio: float = 2.0
    """...and than this times the frame's white LEDs' median radius (at least ``min_white_radius``)..."""
    min_white_radius: float = 0.05
    doubtful_white_gap_deg: float = 30.0
    """...within this angle of the hue of a colour the frame shows..."""
    doubtful_white_saturation: float = 0.1
    """...and its pixels' mean saturation exceeds the white LEDs' median by more than this."""
    doubtful_white_confidence: float = 0.5
    min_whites_compared: int = 3
    disagreement_factor: float = 0.3
    """Confidence multiplier of an LED whose own hue names another colour than its cluster."""
    green_from_hue: bool = True
    """An LED clustered white whose own hue names green is read green (confidence still lowered by
    ``disagreement_factor``): a far green LED washed out by blur and its clipped core can join the white cluster
    while its rim stays clearly green. On the tuning flights (seeds 100-199, 26 flights) such LEDs were green 23
    times and white 8 times; for the other colours the cluster was right as often as the hue."""
    n_init: int = 10
    random_state: int = 0


@dataclass(frozen=True)
class ColourLabels:
    symbols: np.ndarray
    """(n,) colour symbol per LED: 0 white, 1 red, 2 green, 3 blue."""
    confidence: np.ndarray
    """(n,) in [0, 1]."""
    hue_symbols: np.ndarray
    """(n,) the LED's own hue rule."""
    hue_agrees: np.ndarray
    """(n,) whether the LED's own hue names the colour of its cluster (before ``green_from_hue``)."""
    n_clusters: int
    colours_present: tuple[int, ...]
    radius: np.ndarray
    """(n,) how coloured the LED's light is: its distance from the hue plane's centre (1: fully coloured)."""
    nearest_hue: np.ndarray
    """(n,) the colour (1 red, 2 green, 3 blue) whose LED hue lies nearest the LED's own, white or not."""


def hue_plane(
    features: np.ndarray,
    white_point: np.ndarray,
    colour_radius: float,
    coloured_whiteness: float = 0.0,
    spot_white_point: np.ndarray = GREY,
) -> np.ndarray:
    """(n, 2): chromaticity relative to the white point, its radius the geometric mean of the rim's colourfulness and
    the whole spot's (from its whiteness after balancing by ``spot_white_point``), compressed to at most 1."""
    rel = (features[:, CHROMA] - white_point) @ _PLANE.T
    radius = np.linalg.norm(rel, axis=1, keepdims=True)
    colourful = radius / colour_radius
    if coloured_whiteness > 0:
        balanced = features[:, SPOT_CHROMA] / np.asarray(spot_white_point)
        whiteness = balanced.min(axis=1, keepdims=True) / np.maximum(balanced.max(axis=1, keepdims=True), 1e-12)
        # geometric mean: a rim tinted by a neighbour's glow over a white core, or a washed-out rim over a
        # single emitter's light, is pulled towards what the other measure says
        colourful = np.sqrt(colourful * (1.0 - whiteness) / (1.0 - coloured_whiteness))
    scale = np.minimum(colourful, 1.0) / np.maximum(radius, 1e-12)
    return rel * scale


def _hue_gaps(points: np.ndarray, config: ClassifyConfig) -> np.ndarray:
    """(n, 3) angular distance of each point's hue to the red, green and blue LED hues."""
    angles = np.arctan2(points[..., 1], points[..., 0])
    refs = np.radians(np.asarray(config.hues_deg))
    return np.abs(np.angle(np.exp(1j * (np.asarray(angles)[..., None] - refs))))


def name_points(points: np.ndarray, config: ClassifyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Colour of each (n, 2) hue-plane point, with a margin in [0, 1]: white inside ``white_radius``, else the
    nearest LED hue (margin: the lesser of the hue and the white-radius margins)."""
    radius = np.sqrt((points * points).sum(axis=1))
    gaps = _hue_gaps(points, config)
    nearest = gaps.argmin(axis=1)
    two = np.sort(gaps, axis=1)[:, :2]
    hue_margin = (two[:, 1] - two[:, 0]) / (two[:, 1] + two[:, 0] + 1e-9)
    white_margin = (radius - config.white_radius) / (1 - config.white_radius)
    white = radius < config.white_radius
    symbols = np.where(white, WHITE, nearest + 1)
    margins = np.where(
        white,
        (config.white_radius - radius) / config.white_radius,
        np.clip(np.minimum(hue_margin, white_margin), 0.0, 1.0),
    )
    return symbols, margins


def _name_clusters(centres: np.ndarray, config: ClassifyConfig) -> np.ndarray:
    """White for the centre nearest the middle (if near enough), the others by the nearest LED hue."""
    names = name_points(centres, config)[0]
    radius = np.linalg.norm(centres, axis=1)
    whites = np.flatnonzero(names == WHITE)
    if len(whites) > 1:  # only the least coloured is white; the others take their hue
        keep = whites[np.argmin(radius[whites])]
        for i in whites:
            if i != keep:
                names[i] = int(np.argmin(_hue_gaps(centres[i], config))) + 1
    return names


def _name_clusters_paper(centres: np.ndarray) -> np.ndarray:
    """Paper's rule: the brightest least-saturated centre is white, the others by dominant channel (one each)."""
    k = len(centres)
    whiteness = centres[:, VALUE] - centres[:, SATURATION]
    white = int(np.argmax(whiteness))
    names = np.full(k, -1)
    names[white] = WHITE
    rest = [i for i in range(k) if i != white]
    if rest:
        rows, cols = linear_sum_assignment(-centres[rest][:, CHROMA])
        for r, c in zip(rows, cols, strict=True):
            names[rest[r]] = c + 1
    return names


def _merge(space: np.ndarray, labels: np.ndarray, distance: float) -> np.ndarray:
    """Merge the two nearest clusters while their centres are closer than ``distance``."""
    labels = labels.copy()
    while labels.max() > 0:
        centres = np.array([space[labels == c].mean(axis=0) for c in range(labels.max() + 1)])
        d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
        np.fill_diagonal(d, np.inf)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] >= distance:
            break
        i, j = min(i, j), max(i, j)
        labels[labels == j] = i
        labels[labels > j] -= 1
    return labels


def kmeans(points: np.ndarray, k: int, *, n_init: int = 10, seed: int = 0, max_iter: int = 100) -> np.ndarray:
    """Labels of the best of ``n_init`` k-means runs (least inertia), all run at once; deterministic.

    The same algorithm as scikit-learn's ``KMeans`` (greedy k-means++ seeding, Lloyd iterations), written
    for a frame's 19-30 LEDs: sklearn's per-call set-up costs milliseconds there, this a few
    hundred microseconds (tests/test_colour.py compares both).
    """
    x = np.asarray(points, dtype=np.float64)
    n = len(x)
    rng = np.random.default_rng(seed)
    runs = np.arange(n_init)
    first = rng.integers(0, n, size=n_init)
    centres = np.empty((n_init, k, x.shape[1]))
    centres[:, 0] = x[first]
    nearest = ((x[None] - centres[:, :1]) ** 2).sum(axis=2)  # (runs, n) squared distance to the chosen centres
    trials = 2 + int(np.log(k))
    pair_d2 = ((x[:, None] - x[None]) ** 2).sum(axis=2)
    for c in range(1, k):
        # greedy k-means++ (as sklearn): draw candidates with probability proportional to the squared
        # distance from the chosen centres, keep the one that lowers the total the most
        cumulative = np.cumsum(nearest, axis=1)
        draw = rng.random((n_init, trials)) * cumulative[:, -1:]
        picks = np.minimum((cumulative[:, None, :] < draw[..., None]).sum(axis=2), n - 1)  # (runs, trials)
        potential = np.minimum(nearest[:, None, :], pair_d2[picks])  # (runs, trials, n)
        best = potential.sum(axis=2).argmin(axis=1)
        centres[:, c] = x[picks[runs, best]]
        nearest = potential[runs, best]
    labels = np.full((n_init, n), -1)
    for _ in range(max_iter):
        d2 = ((x[None, None] - centres[:, :, None]) ** 2).sum(axis=3)  # (runs, k, n)
        new = d2.argmin(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        onehot = labels[:, None, :] == np.arange(k)[None, :, None]  # (runs, k, n)
        counts = onehot.sum(axis=2)
        sums = onehot.astype(np.float64) @ x
        centres = np.where(counts[..., None] > 0, sums / np.maximum(counts, 1)[..., None], centres)
    inertia = ((x[None] - centres[runs[:, None], labels]) ** 2).sum(axis=(1, 2))
    return labels[int(np.argmin(inertia))]


def _kmeans(points: np.ndarray, k: int, config: ClassifyConfig) -> np.ndarray:
    k = min(k, len(np.unique(points.round(9), axis=0)))
    if k < 2:
        return np.zeros(len(points), dtype=int)
    return kmeans(points, k, n_init=config.n_init, seed=config.random_state)


def _doubtful_whites(
    space: np.ndarray, feats: np.ndarray, symbols: np.ndarray, present: tuple[int, ...], config: ClassifyConfig
) -> np.ndarray:
    """(n,) LEDs named white that stand out of the frame's white LEDs both in colourfulness and in per-pixel
    saturation: a far green or blue LED washed out by blur and its clipped core (its rim keeps some saturation
    while its mean colour is nearly white). On the tuning flights (seeds 100-141) a third of the coloured LEDs
    read white look so, and about 1 % of the white LEDs (tinted by a neighbour or a navigation light)."""
    whites = symbols == WHITE
    if whites.sum() < config.min_whites_compared:
        return np.zeros(len(space), dtype=bool)
    radius = np.sqrt((space * space).sum(axis=1))
    typical_radius = max(float(median(radius[whites][:, None])[0]), config.min_white_radius)
    typical_saturation = float(median(feats[whites][:, SATURATION : SATURATION + 1])[0])
    gaps = _hue_gaps(space, config)
    colours = [c - 1 for c in present if c != WHITE]
    towards = gaps[:, colours].min(axis=1) < np.radians(config.doubtful_white_gap_deg) if colours else np.zeros(len(space), bool)
    return (
        whites
        & towards
        & (radius > config.doubtful_white_radius)
        & (radius > config.doubtful_white_ratio * typical_radius)
        & (feats[:, SATURATION] > typical_saturation + config.doubtful_white_saturation)
    )


def classify_colours(features: np.ndarray, config: ClassifyConfig = ClassifyConfig()) -> ColourLabels:
    """Colour symbols and confidences for the (n, N_FEATURES) descriptors of one frame's LEDs."""
    feats = np.asarray(features, dtype=np.float64)
    if feats.ndim != 2 or feats.shape[1] != N_FEATURES or len(feats) == 0:
        raise ValueError(f"features must be (n, {N_FEATURES}) with n >= 1, got {feats.shape}")
    n = len(feats)
    # the frame's white point: its least coloured LEDs (white balance drifts between frames)
    white_point, spot_white_point = GREY, GREY
    for shift in (config.white_shift, config.white_shift / 2):
        whites = np.linalg.norm(feats[:, CHROMA] - white_point, axis=1) < shift
        if not whites.any():
            break
        white_point = median(feats[whites][:, CHROMA])
        spot_white_point = median(feats[whites][:, SPOT_CHROMA])
    plane = hue_plane(feats, white_point, config.colour_radius, config.coloured_whiteness, spot_white_point)
    hue_symbols, hue_margin = name_points(plane, config)

    if config.mode == "paper":
        space = (feats - feats.mean(axis=0)) / np.maximum(feats.std(axis=0), 1e-3)
        labels = _kmeans(space, config.n_clusters, config)
        centres = np.array([feats[labels == c].mean(axis=0) for c in range(labels.max() + 1)])
        symbols = _name_clusters_paper(centres)[labels]
    else:
        space = plane
        labels = _kmeans(space, config.n_clusters, config)
        labels = _merge(space, labels, config.merge_distance)
        centres = np.array([space[labels == c].mean(axis=0) for c in range(labels.max() + 1)])
        symbols = _name_clusters(centres, config)[labels]

    present = tuple(sorted(set(symbols.tolist())))
    # medians: a centre that averaged in its own doubtful members would lean towards them and vouch for them
    colour_centres = {c: median(space[symbols == c]) for c in present}
    confidence = np.ones(n)
    if len(present) > 1:
        # posterior of the LED's own colour under equal isotropic Gaussians around the colours' centres
        centre_of = np.array([colour_centres[c] for c in symbols])
        spread = max(float(np.sqrt(np.mean(np.sum((space - centre_of) ** 2, axis=1)))), config.min_spread)
        centres = np.array([colour_centres[c] for c in present])
        d2 = ((space[:, None] - centres[None]) ** 2).sum(axis=2)  # (n, colours present)
        own = d2[np.arange(n), np.searchsorted(np.array(present), symbols)]
        confidence = 1.0 / np.exp(-(d2 - own[:, None]) / (2 * spread**2)).sum(axis=1)
    agree = hue_symbols == symbols
    if config.green_from_hue and GREEN in present:
        washed = (symbols == WHITE) & (hue_symbols == GREEN)
        confidence[washed] = 1.0 - confidence[washed]  # the posterior of the other colours, green the nearest of them
        symbols = np.where(washed, GREEN, symbols)
    confidence = np.where(agree, confidence, confidence * config.disagreement_factor)
    doubtful = _doubtful_whites(space, feats, symbols, present, config)
    confidence = np.where(doubtful, np.minimum(confidence, config.doubtful_white_confidence), confidence)
    if len(present) == 1:  # no contrast within the frame: the hue rule's own margin
        confidence = np.where(agree, hue_margin, 0.0)
    return ColourLabels(
        symbols.astype(int), np.clip(confidence, 0.0, 1.0), hue_symbols, agree, int(labels.max() + 1), present,
        np.sqrt((plane * plane).sum(axis=1)), _hue_gaps(plane, config).argmin(axis=1) + 1,
    )
