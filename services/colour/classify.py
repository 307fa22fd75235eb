"""Per-frame colour classification of the matched LEDs.

Paper 2.4.3: K-Means of all LEDs of one frame into four clusters, clusters named by their
centres (white: bright and unsaturated, the others by dominant channel). Beyond the paper:

- A code need not show all four colours (about 1.7 % of random codes lack one, and the
  firmware may show fewer). Each K-Means centre is named by a hue rule relative to the
  frame's white point, and clusters that get the same name merge, so a three-colour code
  is not forced into four colours.
- Every symbol gets a confidence from the margin between its own colour's centre and the
  nearest other colour's centre, lowered where the LED's own hue disagrees with its cluster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from sklearn.cluster import KMeans

from services.colour.features import CHROMA, N_FEATURES, SATURATION, VALUE

WHITE, RED, GREEN, BLUE = 0, 1, 2, 3
_PRIMARY_DIRECTIONS = np.eye(3) - 1.0 / 3.0
"""Chromaticity directions from grey towards R, G and B (symbols 1, 2, 3)."""


@dataclass(frozen=True)
class ClassifyConfig:
    n_clusters: int = 4
    mode: str = "merge"
    """'merge': clusters named by hue and same-named clusters merged (codes lacking colours decode);
    'paper': exactly four clusters, one per colour (white by brightness and saturation, the rest by channel)."""
    white_saturation: float = 0.35
    """Rim saturation below which a spot is white."""
    white_chroma_radius: float = 0.08
    """Chromaticity distance from the white point below which a spot is white."""
    feature_weights: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 2.0, 2.0, 2.0, 1.5, 0.25)
    """Weight of each standardised feature in the K-Means space (chromaticity and saturation carry the colour)."""
    disagreement_factor: float = 0.3
    """Confidence multiplier of an LED whose own hue names another colour than its cluster."""
    n_init: int = 4
    random_state: int = 0


@dataclass(frozen=True)
class ColourLabels:
    symbols: np.ndarray
    """(n,) colour symbol per LED: 0 white, 1 red, 2 green, 3 blue."""
    confidence: np.ndarray
    """(n,) in [0, 1]."""
    hue_symbols: np.ndarray
    """(n,) the LED's own hue rule, for diagnosis."""
    n_clusters: int
    colours_present: tuple[int, ...]


def hue_symbol(features: np.ndarray, white_point: np.ndarray, config: ClassifyConfig) -> tuple[int, float]:
    """Colour of one descriptor by the hue rule, with a margin in [0, 1]."""
    chroma = features[CHROMA]
    sat = features[SATURATION]
    v = chroma - white_point
    radius = float(np.linalg.norm(v))
    if sat < config.white_saturation or radius < config.white_chroma_radius:
        margin = max(
            (config.white_saturation - sat) / config.white_saturation,
            (config.white_chroma_radius - radius) / config.white_chroma_radius,
        )
        return WHITE, float(np.clip(margin, 0.0, 1.0))
    proj = _PRIMARY_DIRECTIONS @ v
    order = np.argsort(proj)[::-1]
    hue_margin = (proj[order[0]] - proj[order[1]]) / (radius + 1e-9)
    white_margin = min(
        (sat - config.white_saturation) / (1 - config.white_saturation),
        (radius - config.white_chroma_radius) / config.white_chroma_radius,
    )
    return int(order[0]) + 1, float(np.clip(min(hue_margin, white_margin), 0.0, 1.0))


def _standardise(features: np.ndarray, weights: np.ndarray) -> np.ndarray:
    spread = features.std(axis=0)
    # a feature that does not vary within the frame must not be blown up to noise
    spread = np.maximum(spread, 0.02)
    return (features - features.mean(axis=0)) / spread * weights


def _name_clusters_paper(centres: np.ndarray) -> np.ndarray:
    """Paper's rule: the brightest least-saturated centre is white, the others by dominant channel (one each)."""
    k = len(centres)
    whiteness = centres[:, VALUE] - centres[:, SATURATION]
    white = int(np.argmax(whiteness))
    names = np.full(k, -1)
    names[white] = WHITE
    rest = [i for i in range(k) if i != white]
    if rest:
        chroma = centres[rest][:, CHROMA]
        rows, cols = linear_sum_assignment(-chroma)
        for r, c in zip(rows, cols, strict=True):
            names[rest[r]] = c + 1
    return names


def classify_colours(features: np.ndarray, config: ClassifyConfig = ClassifyConfig()) -> ColourLabels:
    """Colour symbols and confidences for the (n, N_FEATURES) descriptors of one frame's LEDs."""
    feats = np.asarray(features, dtype=np.float64)
    if feats.ndim != 2 or feats.shape[1] != N_FEATURES or len(feats) == 0:
        raise ValueError(f"features must be (n, {N_FEATURES}) with n >= 1, got {feats.shape}")
    n = len(feats)
    grey = np.full(3, 1.0 / 3.0)
    own = [hue_symbol(f, grey, config) for f in feats]
    # the frame's white point: the chromaticity of its white LEDs (white balance drifts between frames)
    whites = [i for i, (s, _) in enumerate(own) if s == WHITE]
    white_point = feats[whites][:, CHROMA].mean(axis=0) if whites else grey
    if whites:
        own = [hue_symbol(f, white_point, config) for f in feats]
    hue_symbols = np.array([s for s, _ in own])
    hue_margin = np.array([m for _, m in own])

    weights = np.asarray(config.feature_weights, dtype=np.float64)
    space = _standardise(feats, weights)
    k = min(config.n_clusters, n, len(np.unique(space.round(9), axis=0)))
    if k >= 2:
        km = KMeans(n_clusters=k, n_init=config.n_init, random_state=config.random_state).fit(space)
        cluster = km.labels_
    else:
        cluster = np.zeros(n, dtype=int)
    raw_centres = np.array([feats[cluster == c].mean(axis=0) for c in range(k)])
    if config.mode == "paper":
        names = _name_clusters_paper(raw_centres)
    else:
        names = np.array([hue_symbol(c, white_point, config)[0] for c in raw_centres])
    symbols = names[cluster]

    present = tuple(sorted(set(symbols.tolist())))
    centres = {c: space[symbols == c].mean(axis=0) for c in present}
    confidence = np.ones(n)
    if len(present) > 1:
        for i in range(n):
            d_own = np.linalg.norm(space[i] - centres[symbols[i]])
            d_other = min(np.linalg.norm(space[i] - centres[c]) for c in present if c != symbols[i])
            confidence[i] = max(0.0, (d_other - d_own) / (d_other + d_own + 1e-12))
    agree = hue_symbols == symbols
    confidence = np.where(agree, confidence, confidence * config.disagreement_factor)
    # a single-colour frame has no contrast to measure: its confidence is the hue rule's own
    if len(present) == 1:
        confidence = np.where(agree, hue_margin, 0.0)
    return ColourLabels(symbols.astype(int), np.clip(confidence, 0.0, 1.0), hue_symbols, k, present)
