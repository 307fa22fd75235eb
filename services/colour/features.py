"""Colour descriptors of one LED spot (paper 2.4.3): ring mask by successive erosion, fall back to the
whole mask, then mean/median RGB, normalised chromaticity and HSV saturation/value.

The rim is preferred because a WS2812 spot's core saturates towards white while its rim keeps the hue.
Beyond the paper, the descriptors are taken of the light the LED *adds*: an LED's emission adds to
the ground behind it, so over bright ground a red rim is only a little redder than its surroundings.
The local background (median of a thin band just outside the spot) is subtracted first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

FEATURE_NAMES = (
    "mean_r", "mean_g", "mean_b",
    "median_r", "median_g", "median_b",
    "chroma_r", "chroma_g", "chroma_b",
    "saturation", "value",
    "spot_chroma_r", "spot_chroma_g", "spot_chroma_b",
)  # fmt: skip
N_FEATURES = len(FEATURE_NAMES)
CHROMA = slice(6, 9)
SATURATION = 9
VALUE = 10
SPOT_CHROMA = slice(11, 14)

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def percentile(values: np.ndarray, q: float) -> np.ndarray | float:
    """``np.percentile(values, q, axis=0)`` (its default linear method, bit for bit) without its set-up cost,
    which dominates at a spot's few dozen pixels."""
    n = values.shape[0]
    virtual = (n - 1) * (q / 100)
    lo = math.floor(virtual)
    hi = min(lo + 1, n - 1)
    part = np.partition(values, (lo, hi) if hi > lo else lo, axis=0)
    below, above = part[lo], part[hi]
    t = virtual - lo
    diff = above - below
    return above - diff * (1 - t) if t >= 0.5 else below + diff * t


def median(values: np.ndarray) -> np.ndarray:
    """``np.median(values, axis=0)``, bit for bit, at a fraction of its call cost."""
    n = values.shape[0]
    half = n // 2
    if n % 2:
        return np.partition(values, half, axis=0)[half]
    part = np.partition(values, (half - 1, half), axis=0)
    return (part[half - 1] + part[half]) / 2.0


@dataclass(frozen=True)
class FeatureConfig:
    ring_layers: int = 2
    """Erosions that separate the rim from the core."""
    min_ring_pixels: int = 4
    """Fewer rim pixels than this -> statistics over the whole mask (the paper's fallback)."""
    saturated_level: int = 250
    """A pixel with any channel at or above this is clipped; its hue is left out when enough others remain."""
    min_unsaturated_pixels: int = 3
    background_gap_px: int = 9
    """The background band starts this far outside the spot's mask..."""
    background_width_px: int = 4
    """...and is this wide."""
    background_percentile: float = 25.0
    """Of the band's pixels per channel; the glow of the LED and its neighbours only ever adds light."""
    subtract_background: bool = True
    linear: bool = True
    """Describe linear light (sRGB decoded): an LED adds light linearly, and the gamma curve squeezes a
    bright rim's chromaticity towards white (a green rim at 235/255/245 sRGB is 0.82/1.0/0.91 linear)."""
    mask: str = "node"
    """'node': the mask is re-cut around each matched node at a fraction of the LED spacing, so colours do not
    depend on how the detector drew its masks (merged halos, cores only); 'spot': the detector's own spot
    mask (the paper's segmented LED region)."""
    search_radius: float = 0.45
    """'node' mask: the spot is sought within this fraction of the LED spacing from the node..."""
    core_level: float = 0.4
    """...as the pixels more than this fraction of the way from the background to the peak."""
    inner_half_at_ends: bool = True
    """'node' mask: an LED at the outer end of a row of the array is read from the half of its spot that faces
    the array. What sits just beyond an arm's last LED (the airframe's navigation lights at the arm tips, a
    fraction of an LED spacing away) lies outward, and at long range it merges with the LED's spot."""
    end_cut_px: float = 0.5
    """The half kept reaches this far (pixels) past the LED's centre, outwards."""
    displaced_fraction: float = 0.04
    """'node' mask: a spot whose centroid lies more than this fraction of the LED spacing from its LED's projection
    under the matcher's homography..."""
    displaced_min_cos: float = 0.5
    """...within acos(this) of the outward direction from the array's centre is pulled by a light beside it on its
    arm (the airframe's navigation lights sit just beyond the arms' fourth LEDs, a quarter spacing out); it is
    read around the projection, from the half that faces away from the pull, up to ``displaced_cut_px`` past it."""
    displaced_cut_px: float = 0.0
    light_radius_m: float = 0.572
    """The airframe's navigation lights sit on its arms this far from the centre (at the motors: 0.55 m, plus 4 %),
    between an arm's fourth and fifth LED or just beyond its fourth; 0 turns ``light_side_reach`` off..."""
    light_side_reach: float = 1.0
    """...and an LED within this many LED spacings of one (under the matcher's homography) is read from the half of its
    spot that faces away from the light, up to ``end_cut_px`` past its centre: a light a quarter spacing from an LED
    merges with its spot at any range, and its colour (white at the rear, red and green at the front) buries the LED's."""


@dataclass(frozen=True)
class SpotColour:
    """The descriptor vector of one spot and where its pixels came from."""

    features: np.ndarray
    """(N_FEATURES,) in [0, 1], order FEATURE_NAMES."""
    n_pixels: int
    source: str
    """'ring' or 'mask' (fallback)."""
    saturated_fraction: float


class SpotPixelsError(ValueError):
    """A spot whose pixels cannot be read from the crop (``node``: its index, where several were read at once)."""

    def __init__(self, message: str, node: int | None = None) -> None:
        super().__init__(message)
        self.node = node


def ring_mask(mask: np.ndarray, layers: int, min_pixels: int) -> tuple[np.ndarray, str]:
    """The outer ``layers`` pixels of ``mask`` peeled by successive erosion, or the whole mask when too few."""
    mask = mask.astype(np.uint8)
    core = mask
    for _ in range(max(0, layers)):
        core = cv2.erode(core, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        if not core.any():
            break
    ring = (mask > 0) & (core == 0)
    if ring.sum() < min_pixels or not core.any():
        return mask > 0, "mask"
    return ring, "ring"


def spot_bgr_pixels(
    pixels: list[tuple[int, int]] | np.ndarray,
    crop: np.ndarray,
    crop_origin: tuple[int, int],
    config: FeatureConfig,
) -> tuple[np.ndarray, str, np.ndarray | None, np.ndarray]:
    """BGR values (n, 3) of the spot's ring (or mask) pixels inside ``crop``, the local background BGR, and
    the BGR values of all the spot's pixels (core included)."""
    pts = np.asarray(pixels, dtype=np.int64).reshape(-1, 2)
    if len(pts) == 0:
        raise SpotPixelsError("spot has no pixels")
    local = pts - np.asarray(crop_origin, dtype=np.int64)
    h, w = crop.shape[:2]
    inside = (local[:, 0] >= 0) & (local[:, 0] < w) & (local[:, 1] >= 0) & (local[:, 1] < h)
    if not inside.any():
        raise SpotPixelsError("spot pixels lie outside the ROI crop")
    local = local[inside]
    pad = 1 + config.background_gap_px + config.background_width_px
    x0, y0 = local.min(axis=0) - pad
    x1, y1 = local.max(axis=0) + 1 + pad
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    m[local[:, 1] - y0, local[:, 0] - x0] = 1
    ring, source = ring_mask(m, config.ring_layers, config.min_ring_pixels)
    ys, xs = np.nonzero(ring)
    ys, xs = ys + y0, xs + x0  # the ring lies within the spot's own (in-crop) pixels
    values = crop[ys, xs].reshape(-1, 3)
    whole = crop[local[:, 1], local[:, 0]].reshape(-1, 3)
    background = None
    if config.subtract_background:
        inner = cv2.dilate(m, _CROSS, iterations=config.background_gap_px)
        outer = cv2.dilate(inner, _CROSS, iterations=config.background_width_px)
        band_y, band_x = np.nonzero(outer > inner)
        band_x, band_y = band_x + x0, band_y + y0
        inside = (band_x >= 0) & (band_x < w) & (band_y >= 0) & (band_y < h)
        if inside.sum() >= 4:
            band = crop[band_y[inside], band_x[inside]].reshape(-1, 3)
            background = percentile(band, config.background_percentile)
    return values, source, background, whole


def node_pixels(
    crop: np.ndarray,
    crop_origin: tuple[int, int],
    xy: tuple[float, float],
    spacing_px: float,
    config: FeatureConfig,
    others: np.ndarray | None = None,
    outward: np.ndarray | None = None,
) -> np.ndarray:
    """A spot mask re-cut around one matched node: pixels within ``search_radius`` spacings that rise more than
    ``core_level`` of the way from the local background to the peak, and that are nearer this node than any of
    ``others`` (the other light spots, navigation lights and glints included); with ``outward`` (a unit vector)
    only the half of the spot that faces away from it. Full-image (x, y) pixels."""
    h, w = crop.shape[:2]
    cx, cy = xy[0] - crop_origin[0], xy[1] - crop_origin[1]
    radius = max(1.5, config.search_radius * spacing_px)
    inner = radius + config.background_gap_px
    outer = inner + config.background_width_px
    x0, x1 = max(0, int(np.floor(cx - outer))), min(w, int(np.ceil(cx + outer)) + 1)
    y0, y1 = max(0, int(np.floor(cy - outer))), min(h, int(np.ceil(cy + outer)) + 1)
    if x1 <= x0 or y1 <= y0:
        raise SpotPixelsError(f"node at ({xy[0]:.1f}, {xy[1]:.1f}) lies outside the ROI crop")
    value = crop[y0:y1, x0:x1].max(axis=2).astype(np.float64)
    ys, xs = np.ogrid[y0:y1, x0:x1]
    dist = np.hypot(xs - cx, ys - cy)
    inside = dist <= radius
    if others is not None and len(others):
        near = others[np.hypot(others[:, 0] - xy[0], others[:, 1] - xy[1]) < 2 * radius] - np.asarray(crop_origin)
        for ox, oy in near:
            inside &= dist <= np.hypot(xs - ox, ys - oy)
    if outward is not None:
        inside &= (xs - cx) * outward[0] + (ys - cy) * outward[1] <= config.end_cut_px
    if not inside.any():
        raise SpotPixelsError(f"node at ({xy[0]:.1f}, {xy[1]:.1f}) has no pixels in the ROI crop")
    band = (dist >= inner) & (dist <= outer)
    band_values = value[band]
    floor = float(percentile(band_values, config.background_percentile)) if len(band_values) >= 4 else float(value[inside].min())
    peak = float(value[inside].max())
    keep = inside & (value >= floor + config.core_level * (peak - floor))
    if not keep.any():
        keep = inside
    ky, kx = np.nonzero(keep)
    return np.column_stack([kx + (x0 + crop_origin[0]), ky + (y0 + crop_origin[1])])


def row_end_directions(nodes: np.ndarray, spacing_px: float) -> list[np.ndarray | None]:
    """For each node (n, 2) at the outer end of a row of nodes, the unit vector pointing out of the array
    (away from the nodes' centroid); None for the others. A node is an end when no other node lies more than
    half a spacing further out within one spacing of its outward line."""
    nodes = np.asarray(nodes, dtype=np.float64).reshape(-1, 2)
    centre = nodes.mean(axis=0)
    out: list[np.ndarray | None] = []
    for p in nodes:
        radial = p - centre
        norm = float(np.linalg.norm(radial))
        if norm < spacing_px:
            out.append(None)
            continue
        u = radial / norm
        rel = nodes - p
        along = rel @ u
        across = np.abs(rel @ np.array([-u[1], u[0]]))
        out.append(None if ((along > 0.5 * spacing_px) & (across < spacing_px)).any() else u)
    return out


def _levels_around(value: np.ndarray, crop_origin: tuple[int, int], nodes: np.ndarray, spacing_px: float, reach: float) -> np.ndarray:
    """(L, 17) ``value`` (one channel of the crop) at each node, then ``reach`` spacings away from it along 8 directions
    (0-180 deg) on one side and on the other."""
    pts = np.asarray(nodes, dtype=np.float64).reshape(-1, 2) - np.asarray(crop_origin, dtype=np.float64)
    angles = np.linspace(0.0, math.pi, 8, endpoint=False)
    step = reach * spacing_px * np.column_stack([np.cos(angles), np.sin(angles)])
    samples = np.concatenate([pts[:, None], pts[:, None] + step[None], pts[:, None] - step[None]], axis=1)  # (L, 17, 2)
    return cv2.remap(
        value, samples[..., 0].astype(np.float32), samples[..., 1].astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    ).astype(np.float64)


def light_streak(crop: np.ndarray, crop_origin: tuple[int, int], nodes: np.ndarray, spacing_px: float, reach: float = 0.5) -> float:
    """How far the LEDs' light is smeared along one image direction (motion blur), relative to half the LED spacing.

    For each of 8 directions, the level found ``reach`` spacings away from a node on *both* sides (the lesser of the
    two, above the crop's 25th percentile, as a fraction of the node's own level), median over the nodes; the score
    is the most lit direction less the median direction. A sharp LED's light has fallen to a few per cent there;
    where a streak reaches that far, adjacent LEDs along it add their light to each other's spots. Tuning flights
    (seeds 100-187): 0.22 at most without motion blur, 0.14-0.52 where the blur is longer than the spacing."""
    value = np.maximum(np.maximum(crop[..., 0], crop[..., 1]), crop[..., 2])
    floor = float(percentile(value[::3, ::3].reshape(-1), 25.0))
    level = _levels_around(value, crop_origin, nodes, spacing_px, reach) - floor
    own = level[:, 0]
    lit = own > 0
    if not lit.any():
        return 0.0
    both = np.minimum(level[lit, 1:9], level[lit, 9:]) / own[lit, None]
    profile = np.median(both, axis=0)
    return float(profile.max() - np.median(profile))


def halo_glow(crop: np.ndarray, crop_origin: tuple[int, int], nodes: np.ndarray, spacing_px: float, reach: float = 0.5) -> float:
    """White light (the least channel, linear, above the crop's 25th percentile; 1 = clipping) half an LED spacing from
    the LEDs on both sides, median over the LEDs and 8 directions: how much the LEDs' glare halos fill the gaps between
    them. The simulator's LEDs at 100-150 m are tens of times brighter than clipping, and a tenth of their light goes
    into a halo 2.5-4.5 times the core's width; where that fills the gaps, a green LED's rim carries as much of its
    white and red neighbours' light as of its own and reads white. Tuning flights (seeds 100-199, 4,163 white readings):
    wrong 2.5 % of the time below a glow of 0.2, 7.4 % at 0.2-0.35 (215 readings); held out, the error model with it
    predicts the other half's wrong symbols better (log loss 627.6 -> 613.7 over 17,467 symbols)."""
    value = srgb_to_linear(np.minimum(np.minimum(crop[..., 0], crop[..., 1]), crop[..., 2]))
    floor = float(percentile(value[::3, ::3].reshape(-1), 25.0))
    level = _levels_around(value.astype(np.float32), crop_origin, nodes, spacing_px, reach)
    return float(max(np.median(np.minimum(level[:, 1:9], level[:, 9:])) - floor, 0.0))


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """sRGB-encoded 0..255 -> linear light 0..1 (IEC 61966-2-1); 8-bit values through a lookup table."""
    a = np.asarray(srgb)
    if a.dtype == np.uint8:
        return _LINEAR[a]
    x = a.astype(np.float64) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float64))


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear light 0..1 (clipped) -> sRGB-encoded 0..255 as float, the inverse of ``srgb_to_linear``."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055) * 255


def _added_light(bgr: np.ndarray, background: np.ndarray | None, config: FeatureConfig) -> np.ndarray:
    """RGB (n, 3) the LED adds over ``background``, linear light where configured."""
    if config.linear:
        rgb = srgb_to_linear(bgr[:, ::-1])
        return rgb if background is None else np.clip(rgb - srgb_to_linear(np.asarray(background)[::-1]), 0.0, 1.0)
    rgb = bgr[:, ::-1].astype(np.float64) / 255.0
    return rgb if background is None else np.clip(rgb - np.asarray(background, np.float64)[::-1] / 255.0, 0.0, 1.0)


def colour_features(
    bgr: np.ndarray,
    config: FeatureConfig = FeatureConfig(),
    source: str = "mask",
    background: np.ndarray | None = None,
    whole: np.ndarray | None = None,
) -> SpotColour:
    """Descriptor of a set of BGR pixels (less ``background``); clipped-white pixels are left out when enough others remain.

    ``spot_chroma`` is the chromaticity of all the light the whole spot (``whole``, core and clipped pixels included;
    default the same pixels) adds: a white LED lights all three emitters, so even where its core clips every
    channel carries much light over the whole spot, while a single emitter's crosstalk into the other channels
    stays a fraction of its own (the simulator's WS2812 green: about 0.35)."""
    bgr = np.asarray(bgr, dtype=np.uint8).reshape(-1, 3)
    if len(bgr) == 0:
        raise SpotPixelsError("no pixels to describe")
    # a clipped channel hides how much light the LED adds in it, so such pixels would bias the hue
    saturated = (bgr >= config.saturated_level).any(axis=1)
    use = bgr[~saturated] if (~saturated).sum() >= config.min_unsaturated_pixels else bgr
    rgb = _added_light(use, background, config)
    mean = rgb.mean(axis=0)
    middle = median(rgb)
    chroma = mean / max(mean.sum(), 1e-9)
    peak = rgb.max(axis=1)
    sat = float(np.mean((peak - rgb.min(axis=1)) / np.maximum(peak, 1e-9)))
    val = float(peak.mean())
    added = _added_light(np.asarray(whole if whole is not None else bgr, np.uint8).reshape(-1, 3), background, config).sum(axis=0)
    spot_chroma = added / added.sum() if added.sum() > 0 else np.full(3, 1.0 / 3.0)
    feats = np.concatenate([mean, middle, chroma, [sat, val], spot_chroma])
    return SpotColour(feats, len(rgb), source, float(saturated.mean()))


def spot_colour(
    pixels: list[tuple[int, int]] | np.ndarray,
    crop: np.ndarray,
    crop_origin: tuple[int, int],
    config: FeatureConfig = FeatureConfig(),
) -> SpotColour:
    bgr, source, background, whole = spot_bgr_pixels(pixels, crop, crop_origin, config)
    return colour_features(bgr, config, source, background, whole)


def node_features(
    crop: np.ndarray,
    crop_origin: tuple[int, int],
    nodes: np.ndarray,
    spacing_px: float,
    config: FeatureConfig,
    spots: np.ndarray,
    outward: list[np.ndarray | None],
    cut_px: np.ndarray | None = None,
) -> np.ndarray:
    """(L, N_FEATURES) descriptors of L matched nodes at once, the same as ``node_pixels`` then ``spot_colour``
    per node (full-image (x, y) nodes and light-spot centroids ``spots``; a node's own spot is the one at its
    position). One window per node, all the same size since the radii depend only on the spacing, stacked so that
    every step is one array operation (and erosion and dilation one OpenCV call) for the whole frame: the
    per-node version spends most of its time in call overhead. Raises SpotPixelsError naming the first bad node.
    """
    nodes = np.asarray(nodes, dtype=np.float64).reshape(-1, 2)
    n_nodes = len(nodes)
    if n_nodes == 0:
        return np.zeros((0, N_FEATURES))
    h, w = crop.shape[:2]
    radius = max(1.5, config.search_radius * spacing_px)
    inner = radius + config.background_gap_px
    outer = inner + config.background_width_px
    centre = nodes - np.asarray(crop_origin, dtype=np.float64)
    cx, cy = centre[:, 0], centre[:, 1]
    x0, x1 = np.maximum(0, np.floor(cx - outer)), np.minimum(w, np.ceil(cx + outer) + 1)
    y0, y1 = np.maximum(0, np.floor(cy - outer)), np.minimum(h, np.ceil(cy + outer) + 1)
    for i in np.flatnonzero((x1 <= x0) | (y1 <= y0))[:1]:
        raise SpotPixelsError(f"node at ({nodes[i, 0]:.1f}, {nodes[i, 1]:.1f}) lies outside the ROI crop", int(i))
    half = int(math.ceil(outer)) + 1  # the window reaches past everything a node's pixels and their band touch
    size = 2 * half + 1
    pad = 2 * half + 1
    padded = np.zeros((h + 2 * pad, w + 2 * pad, 3), np.uint8)
    padded[pad : pad + h, pad : pad + w] = crop
    valid = np.zeros(padded.shape[:2], bool)
    valid[pad : pad + h, pad : pad + w] = True
    steps = np.arange(-half, half + 1)
    xs = np.rint(cx).astype(np.int64)[:, None] + steps  # (L, size) crop coordinates
    ys = np.rint(cy).astype(np.int64)[:, None] + steps
    starts = list(zip((ys[:, 0] + pad).tolist(), (xs[:, 0] + pad).tolist(), strict=True))
    window = np.stack([padded[y : y + size, x : x + size] for y, x in starts])  # (L, size, size, 3)
    in_crop = np.stack([valid[y : y + size, x : x + size] for y, x in starts])
    dx, dy = (xs - cx[:, None])[:, None, :], (ys - cy[:, None])[:, :, None]
    dist = np.sqrt(dx * dx + dy * dy)
    inside = (dist <= radius) & in_crop
    spots = np.asarray(spots, dtype=np.float64).reshape(-1, 2)
    if len(spots):
        gap = np.hypot(spots[None, :, 0] - nodes[:, None, 0], spots[None, :, 1] - nodes[:, None, 1])
        near = (gap > 1e-6) & (gap < 2 * radius)
        for k in range(int(near.sum(axis=1).max(initial=0))):
            # the k-th near spot of each node (nodes with fewer get one infinitely far away)
            has = near.sum(axis=1) > k
            pick = np.argmax(np.cumsum(near, axis=1) > k, axis=1)
            other = np.where(has[:, None], spots[pick] - np.asarray(crop_origin, dtype=np.float64), np.inf)
            ox, oy = other[:, 0], other[:, 1]
            with np.errstate(invalid="ignore"):
                inside &= dist <= np.hypot((xs - ox[:, None])[:, None, :], (ys - oy[:, None])[:, :, None])
    direction = np.array([(0.0, 0.0) if u is None else (float(u[0]), float(u[1])) for u in outward]).reshape(-1, 2)
    reach = np.full(n_nodes, config.end_cut_px) if cut_px is None else np.asarray(cut_px, dtype=np.float64)
    cut = dx * direction[:, 0, None, None] + dy * direction[:, 1, None, None] <= reach[:, None, None]
    inside &= np.where(np.array([u is not None for u in outward])[:, None, None], cut, True)
    empty = ~inside.reshape(n_nodes, -1).any(axis=1)
    for i in np.flatnonzero(empty)[:1]:
        raise SpotPixelsError(f"node at ({nodes[i, 0]:.1f}, {nodes[i, 1]:.1f}) has no pixels in the ROI crop", int(i))
    # the brightest channel (np.maximum twice: a reduction over an axis of 3 is slow)
    brightest = np.maximum(np.maximum(window[..., 0], window[..., 1]), window[..., 2])
    value = brightest.astype(np.float64)
    band = (dist >= inner) & (dist <= outer) & in_crop
    floor = _masked_percentile(brightest, band, config.background_percentile)
    few = _per_node(band).sum(axis=1) < 4
    floor = np.where(few, _per_node(np.where(inside, value, np.inf)).min(axis=1), floor)
    peak = _per_node(np.where(inside, value, -np.inf)).max(axis=1)
    keep = inside & (value >= (floor + config.core_level * (peak - floor))[:, None, None])
    keep = np.where(_per_node(keep).any(axis=1)[:, None, None], keep, inside)

    stacked = keep.reshape(n_nodes * size, size).astype(np.uint8)
    core = cv2.erode(stacked, _CROSS, iterations=max(0, config.ring_layers), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    core = core.reshape(n_nodes, size, size) > 0
    ring = keep & ~core
    use_ring = _per_node(core).any(axis=1) & (_per_node(ring).sum(axis=1) >= config.min_ring_pixels)
    described = np.where(use_ring[:, None, None], ring, keep)
    background = None
    if config.subtract_background:
        grown = cv2.dilate(stacked, _CROSS, iterations=config.background_gap_px)
        wider = cv2.dilate(grown, _CROSS, iterations=config.background_width_px)
        around = (wider > grown).reshape(n_nodes, size, size) & in_crop
        background = np.stack(
            [_masked_percentile(window[..., c], around, config.background_percentile) for c in range(3)], axis=1
        )  # (L, 3) BGR
        background[_per_node(around).sum(axis=1) < 4] = np.nan
    return _masked_colour_features(window, described, keep, background, config)


def _per_node(a: np.ndarray) -> np.ndarray:
    """(L, ...) -> (L, everything else): reductions over one axis are much faster than over several."""
    return a.reshape(len(a), -1)


def _segment_order(values: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """Order that sorts ``values`` (finite, >= 0) within each segment, segments ascending: one sort of
    segment + values / (2 max) (np.lexsort takes several times longer; ties closer than about 1e-14
    of the largest value may swap, which moves no median by more than that)."""
    top = float(values.max(initial=0.0))
    return np.argsort(segment + values * (0.5 / top) if top > 0 else segment, kind="stable")


def _masked_percentile(values: np.ndarray, mask: np.ndarray, q: float) -> np.ndarray:
    """Per row, ``percentile(values[i][mask[i]], q)`` of 8-bit ``values`` (rows without pixels: nan), exactly,
    from per-row histograms."""
    n_rows = len(values)
    idx = np.flatnonzero(mask.reshape(-1))
    row = idx // (mask.size // n_rows)
    counts = np.bincount(row * 256 + values.reshape(-1)[idx], minlength=n_rows * 256).reshape(n_rows, 256)
    cumulative = counts.cumsum(axis=1)
    n = cumulative[:, -1]
    virtual = (n - 1) * (q / 100)
    lo = np.floor(virtual).astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    # the k-th smallest (from 0) is the first level whose cumulative count exceeds k
    below = (cumulative <= lo[:, None]).sum(axis=1).astype(np.float64)
    above = (cumulative <= hi[:, None]).sum(axis=1).astype(np.float64)
    t = virtual - lo
    diff = above - below
    out = np.where(t >= 0.5, above - diff * (1 - t), below + diff * t)
    return np.where(n > 0, out, np.nan)


def _masked_colour_features(
    window: np.ndarray, described: np.ndarray, whole: np.ndarray, background: np.ndarray | None, config: FeatureConfig
) -> np.ndarray:
    """``colour_features`` of each node's ``described`` pixels (ring or mask, within ``whole``, its spot), less
    ``background``; computed over the spots' pixels only, gathered from all windows."""
    n_nodes = len(window)
    idx = np.flatnonzero(whole.reshape(-1))
    node = idx // (whole.size // n_nodes)
    bgr = window.reshape(-1, 3)[idx]
    described = described.reshape(-1)[idx]
    saturated = (bgr >= config.saturated_level).any(axis=1)
    unsaturated = described & ~saturated
    enough = np.bincount(node[unsaturated], minlength=n_nodes) >= config.min_unsaturated_pixels
    use = np.where(enough[node], unsaturated, described)
    rgb = srgb_to_linear(bgr[:, ::-1]) if config.linear else bgr[:, ::-1].astype(np.float64) / 255.0
    if background is not None:
        has = ~np.isnan(background[:, 0])
        bg_rgb = np.where(has[:, None], background, 0.0)[:, ::-1]
        bg_rgb = srgb_to_linear(bg_rgb) if config.linear else bg_rgb / 255.0
        rgb = np.where(has[node][:, None], np.clip(rgb - bg_rgb[node], 0.0, 1.0), rgb)
    used, used_rgb = node[use], rgb[use]
    count = np.bincount(used, minlength=n_nodes).astype(np.float64)

    def per_node(weights: np.ndarray, of: np.ndarray = used) -> np.ndarray:
        return np.bincount(of, weights=weights, minlength=n_nodes)

    mean = np.column_stack([per_node(used_rgb[:, c]) for c in range(3)]) / count[:, None]
    middle = np.column_stack([_segment_median(used_rgb[:, c], used, n_nodes) for c in range(3)])
    chroma = mean / np.maximum(mean.sum(axis=1), 1e-9)[:, None]
    peak = used_rgb.max(axis=1)
    sat = per_node((peak - used_rgb.min(axis=1)) / np.maximum(peak, 1e-9)) / count
    val = per_node(peak) / count
    added = np.column_stack([per_node(rgb[:, c], node) for c in range(3)])
    total = added.sum(axis=1)
    spot_chroma = np.where((total > 0)[:, None], added / np.where(total > 0, total, 1.0)[:, None], 1.0 / 3.0)
    return np.column_stack([mean, middle, chroma, sat, val, spot_chroma])


def _segment_median(values: np.ndarray, segment: np.ndarray, n_segments: int) -> np.ndarray:
    """``median`` of ``values`` within each segment (every segment non-empty)."""
    ordered = values[_segment_order(values, segment)]
    n = np.bincount(segment, minlength=n_segments)
    start = np.cumsum(n) - n
    half = n // 2
    upper = ordered[start + half]
    lower = ordered[start + np.maximum(half - 1, 0)]
    return np.where(n % 2 == 1, upper, (lower + upper) / 2.0)
