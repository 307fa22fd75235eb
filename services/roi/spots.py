"""Light-spot detection in an ROI crop, behind an interface so a learned segmenter can replace it.

The published pipeline segments LEDs with SAM3; its weights are not available here, so the
default detector is classical and built for the same hard cases:

- colour contrast: per pixel, the larger of how far any channel exceeds its local background (a
  grey opening wider than an LED image, narrower than a car) and how far the colourfulness
  (max - min channel) exceeds its own, so white, red, green and blue LEDs stand out on dark and
  bright ground alike, while roofs, sky, sun-lit ground and the broad glare halo do not;
- seeds are local maxima of that image smoothed at the spot scale, with a suppression radius tied
  to the projected LED spacing (scale-aware through the prior's range), above a noise (MAD) threshold
  and a fraction of the template's count of strongest peaks, curved in both directions (no edges);
  clipped rows of merged LEDs are split along their axis by the spacing;
- pixels go to the seed whose gaussian is highest there, and each spot's mask keeps only pixels
  above a fraction of its own peak, so a halo does not drag its centroid; spots wider than an LED
  image, or on the rim of a wide clipped body, are dropped, doubles merged;
- isolated glints far from the cluster the array forms are dropped (the array's radius in pixels
  is known from the prior's range), and so are spots beyond the array's disc, inside its hub (where the
  template has no LED) and, where the array clips, spots well short of clipping;
- the template's shape, as the prior projects it, is fitted to the spots (Hough votes over heading,
  scale and centre, affine refinement); where the fit is trusted, spots off every LED go (nav lights
  past an arm's end, glints between the arms), LEDs without a spot are searched for near their fitted
  position with a lower threshold (white on white, dim, merged), and a spot reaching into a neighbour
  LED's cell keeps only its own pixels;
- ROIs are searched coarse to fine: LED-like peaks on the crop max-pooled to ~2 px per LED spacing give
  candidate clusters, and the full detector runs only in a window around each, best first.

A learned segmenter implements ``MaskSegmenter`` (a label image per crop) and is wrapped by
``SegmenterDetector``; ``register_detector`` makes it selectable by name in ``RoiConfig``.
"""

from __future__ import annotations

import itertools
import math
import statistics
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import cv2
import numpy as np


@dataclass(frozen=True)
class SpotScale:
    """What the prior says about the spots' size in this crop (None: unknown)."""

    spacing_px: float | None = None
    """Smallest distance between two LED images, after foreshortening."""
    array_radius_px: float | None = None
    """Radius of the whole array's image."""
    hub_radius_px: float | None = None
    """No LED's image lies closer than this to the array's centre (the hub is there: body, status lights)."""
    expected_spots: int | None = None
    """How many LEDs the template has (to choose between candidate clusters)."""
    prior_xy: tuple[float, float] | None = None
    """The projected prior centre in crop pixels."""
    prior_sigma_px: tuple[float, float] | None = None
    """One-sigma uncertainty of that centre in x and y (pixels)."""
    led_offsets_px: tuple[tuple[float, float], ...] | None = None
    """The template's LEDs as the prior projects them, pixel offsets from the array's centre (the array's
    shape in this crop, up to the prior's position and heading error)."""
    heading_known: bool = True
    """Whether ``led_offsets_px`` are turned by a measured heading (else by heading 0: any turn is possible)."""
    image_bounds_px: tuple[float, float, float, float] | None = None
    """The whole image's extent (x0, y0, x1, y1) in crop pixels (None: unknown). An array cut by the image's
    edge is fitted by the LEDs that fall inside it."""


@dataclass
class Spot:
    """A light spot in crop pixel coordinates."""

    x: float
    y: float
    area: int
    peak: float
    mean: float
    bbox: tuple[int, int, int, int]
    pixels: np.ndarray
    """(N, 2) int32 (x, y) pixels of the mask."""
    score: float
    saturated: int = 0
    """Pixels at 255 in the brightest channel."""
    row_axis: tuple[float, float] | None = None
    """Where it grew from one of the seeds a clipped row of merged LEDs (or LED streaks) was cut into by the
    spacing, the row's unit axis: its position along the row is only as good as the row's clipped ends."""


class SpotDetector(Protocol):
    name: str

    def detect(self, crop_bgr: np.ndarray, scale: SpotScale) -> list[Spot]: ...


class MaskSegmenter(Protocol):
    """A learned instance segmenter (e.g. SAM with weights on disk): label image, 0 = background."""

    name: str

    def segment(self, crop_bgr: np.ndarray, scale: SpotScale) -> np.ndarray: ...


def _planes(image: np.ndarray) -> tuple[np.ndarray, ...]:
    """The colour planes, written into reused buffers (fresh ones cost ~10x the split in page faults)."""
    return tuple(cv2.split(image, [_BUFFERS.get(f"plane {i}", image.shape[:2], image.dtype) for i in range(image.shape[2])]))


def brightness(crop_bgr: np.ndarray) -> np.ndarray:
    """Per-pixel max over the colour channels (the V of HSV), uint8."""
    if crop_bgr.ndim == 2:
        return crop_bgr
    b, g, r = _planes(crop_bgr)
    return cv2.max(cv2.max(b, g, dst=_BUFFERS.get("plane max", b.shape, b.dtype)), r)


def brightness_and_chroma(crop_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel max over the colour channels and the colourfulness (max - min channel), uint8."""
    if crop_bgr.ndim == 2:
        return crop_bgr, np.zeros_like(crop_bgr)
    b, g, r = _planes(crop_bgr)
    value = cv2.max(cv2.max(b, g, dst=_BUFFERS.get("plane max", b.shape, b.dtype)), r)
    low = cv2.min(cv2.min(b, g, dst=_BUFFERS.get("plane min", b.shape, b.dtype)), r, dst=_BUFFERS.get("plane min", b.shape, b.dtype))
    return value, cv2.subtract(value, low)


def spots_from_labels(labels: np.ndarray, value: np.ndarray, weight: np.ndarray | None = None, floor: np.ndarray | None = None) -> list[Spot]:
    """One Spot per label > 0: weighted sub-pixel centroid, pixel list, area and intensity statistics.

    ``value`` is the brightness the statistics report; ``weight`` (default ``value``) weighs the
    centroid, minus the per-label ``floor`` (indexed by label) when given.
    """
    weight = value if weight is None else weight
    ys, xs = np.nonzero(labels)
    if len(xs) == 0:
        return []
    lab = labels[ys, xs]
    order = np.argsort(lab, kind="stable")
    ys, xs, lab = ys[order], xs[order], lab[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    ends = np.r_[starts[1:], len(lab)]
    spots: list[Spot] = []
    vals_all = value[ys, xs].astype(np.float32)
    w_all = weight[ys, xs].astype(np.float32)
    for s, e in zip(starts, ends, strict=True):
        px, py = xs[s:e], ys[s:e]
        vals = vals_all[s:e]
        w = w_all[s:e]
        if floor is not None:
            w = np.maximum(w - floor[lab[s]], 0.0)
        total = float(w.sum())
        if total <= 0:
            w = np.ones_like(w)
            total = float(len(w))
        spots.append(
            Spot(
                x=float((px * w).sum() / total),
                y=float((py * w).sum() / total),
                area=int(e - s),
                peak=float(vals.max()),
                mean=float(vals.mean()),
                bbox=(int(px.min()), int(py.min()), int(px.max()) + 1, int(py.max()) + 1),
                pixels=np.column_stack([px, py]).astype(np.int32),
                score=1.0,
                saturated=int((vals >= 255).sum()),
            )
        )
    return spots


def _points(mask: np.ndarray) -> np.ndarray:
    """(N, 2) float (x, y) of a mask's nonzero pixels (maxima are single pixels: no labelling needed)."""
    found = cv2.findNonZero(mask)
    return np.zeros((0, 2)) if found is None else found.reshape(-1, 2).astype(float)


class _Buffers(threading.local):
    """Work arrays reused from call to call (one set per thread). A fresh temporary of a megabyte or so
    gets new pages from the OS (glibc maps large blocks), and their first touch costs more than the
    arithmetic on them: on the benchmark VM a few hundred page faults, ~2 ms, per frame."""

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        """An uninitialised array of that shape, sharing memory with the last one of that name."""
        return self._reuse(name, shape, dtype, np.empty)

    def zeroed(self, name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        """An all-zero array of that shape; the caller sets back to zero whatever it writes into it."""
        return self._reuse(name, shape, dtype, np.zeros)

    def _reuse(self, name: str, shape: tuple[int, ...], dtype: Any, allocate: Any) -> np.ndarray:
        size = math.prod(shape)
        array = self.arrays.get(name)
        if array is None or array.size < size or array.dtype != dtype:
            array = self.arrays[name] = allocate(size, dtype)
        return array[:size].reshape(shape)


_BUFFERS = _Buffers()


def max_pool(image: np.ndarray, factor: int) -> np.ndarray:
    """Each ``factor`` x ``factor`` block's maximum (per channel); a partial last row or column of blocks is dropped."""
    h, w = image.shape[:2]
    if factor <= 1:
        return image
    height, width = h - h % factor, w - w % factor
    # rows first (every factor-th row, element-wise: contiguous runs; numpy's reduction over a block's rows
    # streams its factor-times smaller result through memory once per row, ~1.7x the time), then a horizontal
    # dilation of the factor-times smaller result sampled every factor-th column (a nearest-neighbour resize
    # by an integer factor takes column i * factor; numpy's strided copy of 3-byte pixels costs ~3x more)
    shape = (height // factor, width, *image.shape[2:])
    rows = np.maximum(image[0:height:factor, :width], image[1:height:factor, :width], out=_BUFFERS.get("pool rows", shape, image.dtype))
    for i in range(2, factor):
        np.maximum(rows, image[i:height:factor, :width], out=rows)
    pooled = cv2.dilate(rows, cv2.getStructuringElement(cv2.MORPH_RECT, (factor, 1)), dst=_BUFFERS.get("pool dilated", shape, image.dtype), anchor=(0, 0))
    return cv2.resize(pooled, (width // factor, height // factor), interpolation=cv2.INTER_NEAREST)


def _noise_threshold(contrast: np.ndarray, k: float) -> float:
    """Median plus ``k`` robust sigmas (MAD) of a uint8 contrast image, from a sample of about 10,000 pixels."""
    step = max(1, int(math.sqrt(contrast.size / 10_000)))
    # OpenCV's histogram (float32 counts, exact below 2**24) is ~2x numpy's bincount of a uint8 image
    hist = cv2.calcHist([contrast[::step, ::step]], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    half = 0.5 * hist.sum()
    med = int(np.searchsorted(np.cumsum(hist), half))
    # the histogram of |x - med|: fold the levels below the median onto those above
    dev = hist[med:].copy()
    dev[1 : med + 1] += hist[:med][::-1][: len(dev) - 1]
    mad = int(np.searchsorted(np.cumsum(dev), half))
    return med + k * (1.4826 * mad + 0.5)


def _odd(n: float) -> int:
    n = max(1, int(round(n)))
    return n if n % 2 else n + 1


@dataclass(frozen=True)
class ClassicalConfig:
    default_spacing_px: float = 8.0
    """Used when the prior gives no scale."""
    min_contrast: float = 12.0
    """A spot's peak must stand this far (0..255) above its local background."""
    noise_k: float = 7.0
    """... and this many robust sigmas of the crop's background-free noise."""
    rel_peak: float = 0.65
    """... and this fraction of the contrast of the template's count of strongest peaks (LEDs are near clipping)."""
    rel_mask: float = 0.25
    """A spot's mask keeps pixels above this fraction of its own contrast."""
    centroid_level: float = 0.5
    """The centroid weighs contrast above this fraction of the spot's peak (the core: the halo and
    a neighbour's rim would pull it)."""
    gate_slack: float = 1.4
    """Spots farther than this many array radii (plus two spacings) from the cluster are glints."""
    array_gate_radii: float = 1.15
    """Spots farther than this many array radii (plus 1 px) from the array's centre are dropped."""
    hub_fraction: float = 0.45
    """... and so are spots closer to the centre than this fraction of the hub radius (SpotScale)."""
    min_spots_to_trim: int = 8
    clipped_array_fraction: float = 0.8
    """When this fraction of the template's LEDs clip, spots peaking below ``clipped_array_peak`` are dropped."""
    clipped_array_peak: float = 245.0
    """The array's centre is estimated only from this many spots on."""
    max_spot_spacings: float = 0.8
    """A spot wider at half maximum than this many spacings (plus 4 px of blur) is not an LED
    (the body's lights and glare patches are) ..."""
    wide_spot_spacings: float = 1.2
    """... except where a window's spots give no trusted fit and about ``wide_min_fraction`` of the template's LEDs
    were dropped so: the window is then detected again with this limit, and that kept where its fit pairs more LEDs
    and ``confident_fraction`` of them (soft, overexposed LED images on bright ground, psf ~2 px, are wider than
    0.8 spacing + 4 px at 40-220 m: every LED of an array plain to see went as a body light; 0: no second look)."""
    wide_min_fraction: float = 0.3
    coarse_area_ratio: float = 2.0
    """Crops larger than this many candidate windows are searched coarse to fine: find the array's cluster
    on a max-pooled image, then detect spots at full resolution in a window around each candidate."""
    coarse_candidates: int = 4
    shape_candidates: int = 12
    """Candidates after the first ``coarse_candidates`` are searched too, but win only by their fitted shape:
    with ``shape_fraction`` of the template's LEDs on it (car highlights and glints are denser than the
    array when the prior is off by a few sigma, but not shaped like it)."""
    dim_candidates: int = 4
    """After those, this many more without clipped colour beside them (a far array that does not clip), again
    winning only by their shape."""
    shape_fraction: float = 0.6
    array_candidates: int = 3
    """Last, this many centres where the template's whole shape, as a matched filter on the pooled contrast, fits
    best (a far, dim array whose LEDs merge or do not clip leaves too few peaks of its own for the clusters above,
    and their mean-shift centre lands off the array), again winning only by their shape ..."""
    array_min_score: float = 0.8
    """... where the filter's response is at least this (per LED: 1 for an LED on every template position and
    nothing in the array's empty sectors; uniform texture scores about 0)."""
    array_noise_k: float = 4.0
    """The matched filter counts pooled contrast from this many robust sigmas of noise ..."""
    array_smooth_px: float = 1.0
    """... and, after its best centres on the pooled contrast as it is, those on it smoothed by a gaussian this wide
    (pooled pixels, about half a spacing): a soft LED image (psf ~2 px at 4 px spacing) is dim at its peak but wide,
    pixel noise is not (0: no smoothed pass)."""
    array_max_spacing_px: float = 9.0
    """Only for arrays whose LEDs lie closer than this (nearer ones are sharp LEDs of their own, and the prior's
    shape, placed whole, misses the perspective by pixels there; 18 px gained 3 of 826 hard tuning photos, blurred
    at 40-70 m, but searched every photo without the array at those ranges with it: `lmuav decode` 40 % slower)."""
    array_turns_deg: tuple[float, ...] = (-10.0, -5.0, 0.0, 5.0, 10.0)
    """The turns of the prior's shape it tries (with a measured heading)."""
    placement_fraction: float = 0.75
    """Where the spots of such a window give no trusted fit, the shape placed on its contrast counts when this
    fraction of its LEDs inside the window stand out by the window's threshold ..."""
    placement_max_empty: float = 0.35
    """... and the array's empty sectors and the ground past its arms' ends, on average, by at most this fraction of it,
    and this many of its LEDs show colour (``min_chroma``)."""
    placement_coloured: int = 3
    placement_streak_spacings: tuple[float, ...] = (1.0, 2.0, 3.0)
    """Where the empty sectors are too bright, the streak lengths (in spacings; at every 15 degrees of direction) whose
    light is excused from them: motion blur draws each LED as a streak into the sectors beside it (far arrays at 3-5
    px spacing blurred by 6-14 px: the placement's dark 0.35-0.65); the others must still be dark (``_streaked_dark``;
    (): no such excuse)."""
    placement_rel_level: float = 0.6
    """A placed LED gets a spot where its contrast reaches this fraction of the placed LEDs' median."""
    shape_prior_weight: float = 0.1
    """``prior_weight`` for those later candidates."""
    colour_weight: float = 2.0
    """How much more a clipped coarse peak with colour beside it counts towards a candidate cluster."""
    shape_min_colour: int = 1
    """Those later candidates need this many clipped coarse peaks with colour beside them (white highlights,
    glints and partly visible arrays at the image's edge would each cost a window in vain)."""
    window_radii: float = 1.1
    """A candidate window reaches this many array radii (plus three spacings) from the coarse centre."""
    confident_fraction: float = 0.75
    """A window whose clipped spots near its centre number this fraction of the template's LEDs ends the search."""
    extra_spot_cost: float = 0.3
    """How much a spot beyond the template's count (plus two) lowers a candidate window's score."""
    coarse_spacing_px: float = 2.0
    """The coarse search max-pools the crop so that LEDs are about this far apart (at least by 2)."""
    coarse_background_px: int = 5
    """Width of the coarse search's background opening, in pooled pixels (wider than a pooled LED)."""
    unclipped_weight: float = 0.5
    """How much a peak below the saturation level counts towards a candidate cluster (LEDs mostly clip)."""
    coarse_rel_peak: float = 0.5
    """Coarse peaks count towards a cluster from this fraction of the template's count of strongest peaks."""
    prior_weight: float = 0.5
    """Clusters are weighed by exp(-prior_weight * d^2 / (2 sigma^2)) of their distance from the projected prior."""
    background_spacings: float = 1.6
    """The local background is a grey opening this many LED spacings (plus 4 px) wide."""
    min_separation_spacings: float = 0.65
    """Spots closer than this many spacings are one LED seen twice: the weaker goes."""
    nms_spacings: float = 0.45
    """Peaks closer than this many spacings are one spot (non-maximum suppression window)."""
    min_blob_ratio: float = 0.4
    """The weaker curvature of a peak must be at least this fraction of the stronger (edges are ~0)."""
    saturation: int = 250
    """Brightness from which a pixel counts as clipped."""
    plateau_fraction: float = 0.92
    """... or this fraction of the ROI's brightest, when the LEDs do not clip (dim, far, bright ground)."""
    max_row_leds: int = 5
    """A plateau longer than this many spacings is no row of LEDs (the longest arm has 5)."""
    streak_min_plateaus: int = 3
    """Motion blur draws every LED as the same streak: it is measured from the LED-wide plateaus' elongation
    when at least this many of them (at long range neighbours' streaks merge, and few LEDs leave one of
    their own; more than the round plateaus are needed too) ..."""
    streak_spread: float = 1.35
    """... are alike in elongation (the longest at most this many times the shortest) ..."""
    streak_coherence: float = 0.9
    """... point the same way (mean resultant length of their doubled axis angles) ..."""
    streak_min_spacings: float = 0.5
    """... and are elongated by this many spacings at least (sharp LEDs are round)."""
    min_chroma: float = 40.0
    """Colourfulness (max - min channel) a coloured LED between white ones reaches at least."""
    fit_heading_deg: float = 15.0
    """The template fit turns the prior's projected shape by up to this much (all the way round without a heading)."""
    fit_scale_range: float = 0.15
    """... and scales it by up to this fraction either way."""
    fit_hypotheses: int = 6
    """How many of the best-voted (turn, centre) pairs the fit scores before refining the best."""
    fit_match_spacings: float = 0.45
    """A spot within this many spacings of a fitted LED is that LED."""
    fit_min_fraction: float = 0.32
    """The fit is trusted when this fraction of the template's LEDs has a spot ..."""
    edge_min_pairs: int = 4
    """Where the image's edge cuts the array, the fit needs at least this many spots and LEDs paired."""
    fit_max_residual_spacings: float = 0.2
    """... at a median distance of at most this many spacings from its fitted position."""
    recover_rel_peak: float = 0.35
    """A fitted LED without a spot gets one where the contrast near it reaches this fraction of the found LEDs' median."""
    row_along_weight: float = 0.2
    """A spot cut from a clipped row of merged LEDs (or, under motion blur, of merged streaks) weighs this much
    along its row in the template fit (across it, fully): a row's clipped extent depends on how bright its end
    LEDs are, which shifts and stretches its seeds along it; such spots are then placed at their fitted LEDs ..."""
    row_along_distance: float = 0.5
    """... and their distance to a fitted LED counts along the row by this factor."""
    recovered_min_on_shape: float = 0.6
    """LEDs found near their fitted place (``recover_rel_peak``) count towards a window's pairs only where this
    fraction of the window's spots lies on the fitted shape ..."""
    recovered_rel_strength: float = 0.6
    """... and each only when it stands out by this fraction of the seeded LEDs' median."""
    rows_scale_range: float = 0.15
    """A fit to spots cut from clipped rows is rescaled to the bars' profiles by up to this fraction either way
    (``_fit_rows_to_contrast``; 0: off) ..."""
    rows_min_gain: float = 0.02
    """... where that lowers their misfit (squared, over the profiles' variance) by this much ..."""
    rows_merged_ratio: float = 0.97
    """... and this many arms are merged bars: as bright between their fitted LEDs as this fraction of on them (where
    the fit is an LED off, on and between both sample the bar; LEDs of their own under a right fit dip between)."""
    rows_min_merged_arms: int = 3


Coarse = tuple[np.ndarray, np.ndarray, np.ndarray]
"""A pooled crop's brightness, colourfulness and their top-hat contrast (``_coarse_contrast``): the centre searches
take it computed once."""


@dataclass
class _Peaks:
    """LED candidates of one crop and the images they came from."""

    xy: np.ndarray
    strength: np.ndarray
    keep: np.ndarray
    smooth: np.ndarray
    contrast: np.ndarray
    value: np.ndarray
    threshold: float
    spacing: float
    chroma: np.ndarray
    """The window's colourfulness (max - min channel)."""
    row_axis: np.ndarray
    """(N, 2) per seed: the unit axis of the clipped row it was cut from, zero for none (``Spot.row_axis``)."""
    too_wide: int = 0
    """About how many LED images the width limit (``max_spot_spacings``) took out: seeds on bright bodies and the
    LEDs a plateau wider than an LED image but no longer than an arm would hold."""


@dataclass(frozen=True)
class _Rows:
    """Spots cut from clipped rows of merged LEDs are uncertain along their row (``axis``, per spot; zero for a
    spot of its own): the template fit weighs them there by ``along_weight`` and their distances to fitted
    LEDs count there by ``along_distance``."""

    axis: np.ndarray
    along_weight: float
    along_distance: float

    def distances(self, fitted: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """(len(fitted), len(xy)) distances, the row spots' component along their row scaled down."""
        dx = fitted[:, 0, None] - xy[:, 0]
        dy = fitted[:, 1, None] - xy[:, 1]
        along = dx * self.axis[:, 0] + dy * self.axis[:, 1]
        return np.sqrt(np.maximum(dx * dx + dy * dy - (1.0 - self.along_distance**2) * along * along, 0.0))

    def fit(self, src: np.ndarray, dst: np.ndarray, points: np.ndarray, spots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Least-squares turn, scale and shift src -> dst (the pairs' spots ``spots``), a row spot's residual
        weighed along its row by ``along_weight``. Returns the linear part and ``points`` mapped. Four
        parameters, not the affine six: a row's seeds are off alike along it, which an affine fit turns
        into stretch and shear."""
        u = self.axis[spots]
        # per pair the weight matrix I - (1 - w) u u^T (the identity for a spot of its own, u = 0)
        project = np.eye(2) - (1.0 - self.along_weight) * u[:, :, None] * u[:, None, :]
        jacobian = np.zeros((len(src), 2, 4))  # of (a x - b y + tx, b x + a y + ty)
        jacobian[:, 0, 0], jacobian[:, 0, 1], jacobian[:, 0, 2] = src[:, 0], -src[:, 1], 1.0
        jacobian[:, 1, 0], jacobian[:, 1, 1], jacobian[:, 1, 3] = src[:, 1], src[:, 0], 1.0
        weighted = np.einsum("nki,nkl->nil", jacobian, project)
        try:
            a, b, tx, ty = np.linalg.solve(np.einsum("nil,nlj->ij", weighted, jacobian), np.einsum("nil,nl->i", weighted, dst))
        except np.linalg.LinAlgError:
            return np.eye(2), points - src.mean(axis=0) + dst.mean(axis=0)
        linear = np.array([[a, -b], [b, a]])
        return linear, points @ linear.T + [tx, ty]


class ClassicalSpotDetector:
    name = "classical"

    def __init__(self, config: ClassicalConfig | None = None, **options: Any) -> None:
        self.config = config or ClassicalConfig(**options)
        self._wide: ClassicalSpotDetector | None = None
        """The same detector with ``wide_spot_spacings`` as its LEDs' width limit (made when first needed)."""

    def detect(self, crop_bgr: np.ndarray, scale: SpotScale) -> list[Spot]:
        h, w = crop_bgr.shape[:2]
        if min(h, w) < 3:
            return []  # a sliver of an ROI at the image's edge holds no LED image
        cfg = self.config
        spacing = self._spacing(scale)
        factor = max(2, int(round(spacing / cfg.coarse_spacing_px)))
        half = int(math.ceil(cfg.window_radii * (scale.array_radius_px or 0.0) + 2 * spacing + 4))
        if not scale.array_radius_px or h * w <= cfg.coarse_area_ratio * (2 * half + 1) ** 2 or min(h, w) < 3 * factor:
            edges = _image_edges(scale, 0, 0, w, h)
            spots, paired, _ = self._detect_window(crop_bgr, scale, edges=edges)
            return self._cut_array_check(spots, paired, any(edges), scale)
        # coarse: the array's cluster on a max-pooled image (pooling keeps an LED's peak, averaging would dim
        # the small ones), then the full detector only in a window around each candidate, best first
        small = max_pool(crop_bgr, factor)
        best: list[Spot] = []
        best_key = -math.inf
        best_paired = 0
        best_later = False
        want = scale.expected_spots or 0
        shaped = scale.led_offsets_px is not None and want > 0
        searched: list[tuple[float, float]] = []
        coarse = self._coarse_contrast(small)  # both searches read it
        count = cfg.shape_candidates if shaped else cfg.coarse_candidates
        candidates = ((c, False) for c in self.candidate_centres(small, scale, factor, count, coarse))
        if shaped:
            candidates = itertools.chain(candidates, ((c, True) for c in self.array_centres(small, scale, factor, searched, coarse)))
        to_filter = False
        for rank, (((cx, cy), prior_cost, _), by_shape) in enumerate(candidates):
            if to_filter and not by_shape:
                continue
            later = by_shape or rank >= cfg.coarse_candidates
            x0, y0 = max(0, int(cx) - half), max(0, int(cy) - half)
            x1, y1 = min(w, int(cx) + half + 1), min(h, int(cy) + half + 1)
            # a later candidate wins only by its shape: a window with fewer LED candidates than that needs is skipped
            need = math.ceil(cfg.shape_fraction * want) if later and not by_shape else 0
            place = (cx - x0, cy - y0) if by_shape else None
            spots, paired, inside = self._detect_window(crop_bgr[y0:y1, x0:x1], scale, need, _image_edges(scale, x0, y0, x1, y1), place)
            if by_shape or paired >= cfg.shape_fraction * inside:
                searched.append((cx, cy))
            shift = np.array([x0, y0], np.int32)
            for spot in spots:
                spot.x += x0
                spot.y += y0
                spot.bbox = (spot.bbox[0] + x0, spot.bbox[1] + y0, spot.bbox[2] + x0, spot.bbox[3] + y0)
                spot.pixels = spot.pixels + shift
            # LED-like spots (the window's spots are already trimmed to the array's disc), as many as the
            # template has LEDs: clipped ones count fully, others by half (LEDs mostly clip, ground texture
            # mostly does not); extra spots (nav lights, a glint) cost a little, a window full of texture more;
            # spots on the template's shape, as fitted, count again (car highlights and glints cluster too,
            # but not in the array's arms)
            n = len(spots)
            weights = np.sort([1.0 if sp.peak >= cfg.saturation else cfg.unclipped_weight for sp in spots])[::-1]
            led_like = float(weights[:want].sum()) if want else float(n)
            if want and 0 < inside < want and paired >= cfg.confident_fraction * inside:
                # an array cut by the image's edge, nearly all of its LEDs inside the image on the fitted shape,
                # counts as the whole array seen in that proportion (else clutter in the image beats it)
                led_like, paired = led_like * want / inside, paired * want / inside
            key = led_like + paired - cfg.extra_spot_cost * max(0, n - want - 2) * bool(want) - prior_cost
            if key > best_key and (not later or paired >= cfg.shape_fraction * want):
                best, best_key, best_paired, best_later = spots, key, paired, later
            # candidates come best first: a window with (nearly) every LED on the fitted shape ends the search, and
            # so does one with (nearly) every LED clipped and most on the shape (without the shape: clipped), and
            # after the first candidates, a shaped one
            confident = cfg.confident_fraction * want
            if want and (paired >= confident or (led_like >= confident and (paired >= cfg.shape_fraction * want or not shaped))):
                break
            if rank + 1 >= cfg.coarse_candidates and best_paired >= cfg.shape_fraction * want:
                if by_shape or not best_later or not shaped:
                    break
                # a later cluster's shape (clutter can pair as many LEDs by chance as a far array's spots do): the
                # matched filter's centres are still searched, the other clusters not
                to_filter = True
        return self._cut_array_check(best, best_paired, any(_image_edges(scale, 0, 0, w, h)), scale)

    @staticmethod
    def _cut_array_check(spots: list[Spot], paired: int, cut: bool, scale: SpotScale) -> list[Spot]:
        """No spots where the crop is cut by the image's edge, the template's shape could not be fitted to
        the spots, they number half the template's LEDs or more and none clips: the array is mostly off the
        image and what is left is ground texture (road markings, car highlights; on the tuning flights every
        such frame's spots were all false, while a few unclipped spots can be a dim, blurred array)."""
        if cut and not paired and 2 * len(spots) >= (scale.expected_spots or 0) and not any(s.saturated for s in spots):
            return []
        return spots

    def _spacing(self, scale: SpotScale) -> float:
        spacing = scale.spacing_px if scale.spacing_px and math.isfinite(scale.spacing_px) else self.config.default_spacing_px
        return float(min(max(spacing, 1.5), 200.0))

    def candidate_centres(
        self, small: np.ndarray, scale: SpotScale, factor: int, count: int, coarse: Coarse | None = None
    ) -> Iterator[tuple[tuple[float, float], float, float]]:
        """Centres (full-resolution crop pixels) of the densest clusters of LED-like peaks in a max-pooled
        crop, best first, each with its prior cost and its peak's density (weighted count of peaks around it);
        computed as they are asked for (the first window usually ends the search).

        LED-like: a maximum of the brightness or colourfulness top-hat (an opening a few pooled pixels wide
        removes roofs and the glare halo), above the noise and a fraction of the template's count of
        strongest peaks. A centre's score is how many such peaks lie within the array's radius (capped a
        little above the template's count: texture is no better for being denser), weighed by a gaussian
        around the projected prior.
        """
        cfg = self.config
        h, w = small.shape[:2]
        radius = float(scale.array_radius_px or 0.0) / factor
        spacing = self._spacing(scale) / factor
        value, chroma, contrast = coarse or self._coarse_contrast(small)
        threshold = max(cfg.min_contrast, _noise_threshold(contrast, cfg.noise_k))
        peaks = cv2.compare(contrast, cv2.dilate(contrast, np.ones((3, 3), np.uint8)), cv2.CMP_GE) & cv2.compare(
            contrast, threshold, cv2.CMP_GE
        )
        xy = _points(peaks)
        if len(xy) == 0:
            return
        # one peak per plateau of tied maxima (a clipped LED): a peak whose upper neighbour is one goes, then one
        # whose left neighbour is still one (looked up at the few peaks, not over the image)
        ix = xy.astype(int)
        px, py = ix[:, 0], ix[:, 1]
        below_peak = (py > 0) & (peaks[np.maximum(py - 1, 0), px] > 0)
        left = (px > 0) & (peaks[py, np.maximum(px - 1, 0)] > 0) & ~((px > 0) & (py > 0) & (peaks[np.maximum(py - 1, 0), np.maximum(px - 1, 0)] > 0))
        single = ~below_peak & ~left
        xy, ix = xy[single], ix[single]
        if len(xy) == 0:
            return
        strength = contrast[ix[:, 1], ix[:, 0]].astype(float)
        ranked = np.sort(strength)[::-1]
        ref = float(ranked[min(len(ranked), scale.expected_spots or 19) - 1])
        strong = strength >= cfg.coarse_rel_peak * ref
        xy, ix, strength = xy[strong], ix[strong], strength[strong]
        # LEDs are the most contrasted things around and mostly clip: those peaks weigh most
        # (the array's halo and its body raise the opening, so a clipped LED's top-hat may be modest)
        weight = np.where(value[ix[:, 1], ix[:, 0]] >= cfg.saturation, 1.0, cfg.unclipped_weight * np.minimum(strength / ref, 1.0) ** 2)
        # clipped peaks with colour beside them: the LEDs' cores clip white but their rims keep the colour (red,
        # green, blue), while car highlights, white roofs and glints are white all through
        clipped = value[ix[:, 1], ix[:, 0]] >= cfg.saturation
        coloured = clipped & (cv2.dilate(chroma, np.ones((3, 3), np.uint8))[ix[:, 1], ix[:, 0]] >= cfg.min_chroma)
        # each peak's weighted count of peaks within a square of the array's reach, from an integral image
        reach = radius + spacing
        half = int(math.ceil(reach))
        grid = _BUFFERS.zeroed("peak weights", (h, w), np.float64)
        try:
            grid[ix[:, 1], ix[:, 0]] = weight  # one peak per pixel
            total = cv2.integral(grid, sum=_BUFFERS.get("peak weights integral", (h + 1, w + 1), np.float64), sdepth=cv2.CV_64F)
        finally:
            grid[ix[:, 1], ix[:, 0]] = 0.0
        lo_x, hi_x = np.maximum(ix[:, 0] - half, 0), np.minimum(ix[:, 0] + half + 1, w)
        lo_y, hi_y = np.maximum(ix[:, 1] - half, 0), np.minimum(ix[:, 1] + half + 1, h)
        density = total[hi_y, hi_x] - total[lo_y, hi_x] - total[hi_y, lo_x] + total[lo_y, lo_x]
        # ... and of coloured ones (few: counted directly)
        cx, cy = ix[coloured, 0], ix[coloured, 1]
        colour = ((np.abs(ix[:, 0, None] - cx) <= half) & (np.abs(ix[:, 1, None] - cy) <= half)).sum(axis=1).astype(float)
        if scale.expected_spots:
            density = np.minimum(density, scale.expected_spots + 4)
            colour = np.minimum(colour, scale.expected_spots)
        px, py = scale.prior_xy or (w * factor / 2.0, h * factor / 2.0)
        sigma = scale.prior_sigma_px or (w * factor / 6.0, h * factor / 6.0)
        sx, sy = max(1.0, sigma[0]), max(1.0, sigma[1])
        full = (xy + 0.5) * factor
        prior_cost = 0.5 * ((full[:, 0] - px) / sx) ** 2 + 0.5 * ((full[:, 1] - py) / sy) ** 2
        peak_score = (density + cfg.colour_weight * colour) * np.exp(-cfg.prior_weight * prior_cost)
        # candidates: the best-scoring peaks, each then moved to its cluster's centre by weighted mean-shift
        # steps (the best peak may sit at the array's rim); after the first ``coarse_candidates`` the prior
        # weighs less (those must show the array's shape to win, and the prior may be off by a few sigma)
        found = 0
        taken = np.zeros(len(xy), bool)
        later_score = (density + cfg.colour_weight * colour) * np.exp(-cfg.shape_prior_weight * prior_cost)
        # ... and, last, clusters without clipped colour: a far array on bright ground does not clip at all
        first = min(count, cfg.coarse_candidates)
        phases = ((first, peak_score, 0), (count, later_score, cfg.shape_min_colour))
        if count > first:
            phases += ((-cfg.dim_candidates, later_score, 0),)  # negative: that many beyond those found so far
        for limit, ranking, min_colour in phases:
            limit = found - limit if limit < 0 else limit
            for i in np.argsort(-ranking, kind="stable").tolist() if found < limit else ():
                if found >= limit:
                    break
                if taken[i] or colour[i] < min_colour:
                    continue
                d2 = ((xy - xy[i]) ** 2).sum(axis=1)
                near = np.flatnonzero(d2 <= (2 * reach) ** 2)
                taken[near] = True
                local, local_weight = xy[near], weight[near]
                weighted = local * local_weight[:, None]
                centre, previous = xy[i], None
                for _ in range(3):
                    members = ((local - centre) ** 2).sum(axis=1) <= reach**2
                    if previous is not None and np.array_equal(members, previous):
                        break  # the same members give the same centre: converged
                    centre, previous = weighted[members].sum(axis=0) / local_weight[members].sum(), members
                cx, cy = (centre + 0.5) * factor
                cost = 0.5 * ((cx - px) / sx) ** 2 + 0.5 * ((cy - py) / sy) ** 2
                found += 1
                yield (float(cx), float(cy)), float(cost), float(density[i])

    def array_centres(
        self,
        small: np.ndarray,
        scale: SpotScale,
        factor: int,
        searched: list[tuple[float, float]],
        coarse: Coarse | None = None,
    ) -> Iterator[tuple[tuple[float, float], float, float]]:
        """Centres (full-resolution crop pixels) where the template's shape fits the pooled contrast best, as
        ``candidate_centres`` yields them (with the filter's response per LED in place of the density), skipping
        any near a centre already ``searched``; computed when first asked for.

        The filter is the prior's projected shape, pooled until LEDs are about a pixel apart: +1 on every LED
        (soft dots), and minus as much in all on the array's disc away from the LEDs, so that texture as dense
        as the array scores nothing and a lone bright blob little; it runs on the contrast above a low noise
        threshold, clipped (a dim LED counts as much as a clipped one), at a few turns of the prior's heading; first on
        the contrast as it is, then on it smoothed (``array_smooth_px``).
        """
        cfg = self.config
        spacing = self._spacing(scale)
        if scale.led_offsets_px is None or not scale.expected_spots or spacing > cfg.array_max_spacing_px:
            return
        _, _, contrast = coarse or self._coarse_contrast(small)
        px, py = scale.prior_xy or (small.shape[1] * factor / 2.0, small.shape[0] * factor / 2.0)
        sigma = scale.prior_sigma_px or (small.shape[1] * factor / 6.0, small.shape[0] * factor / 6.0)
        sx, sy = max(1.0, sigma[0]), max(1.0, sigma[1])
        near = 0.5 * spacing
        # the contrast as it is, then smoothed (a soft LED image is dim at its peak but wide, pixel noise is not): the
        # smoothed filter's centres come after the plain one's, which place the shape more exactly where both find it
        for smooth in (0.0, cfg.array_smooth_px) if cfg.array_smooth_px > 0 else (0.0,):
            found = self._array_response(contrast, scale, factor, smooth)
            if found is None:
                continue
            response, scale_px, r = found
            for _ in range(cfg.array_candidates):
                _, best, _, (x, y) = cv2.minMaxLoc(response)
                if best < cfg.array_min_score:
                    break
                response[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1] = -1.0
                cx, cy = (x + 0.5) * scale_px, (y + 0.5) * scale_px
                if any(math.hypot(cx - ax, cy - ay) <= near for ax, ay in searched):
                    continue
                yield (cx, cy), 0.5 * ((cx - px) / sx) ** 2 + 0.5 * ((cy - py) / sy) ** 2, float(best)

    def _array_response(self, contrast: np.ndarray, scale: SpotScale, factor: int, smooth: float) -> tuple[np.ndarray, int, int] | None:
        """``array_centres``' filter response per LED on the pooled ``contrast`` smoothed by a gaussian ``smooth`` pooled
        pixels wide (0: as it is), the response's pixel in crop pixels and the filter's reach in its pixels."""
        cfg = self.config
        if smooth > 0:
            contrast = cv2.GaussianBlur(contrast.astype(np.float32), (0, 0), smooth)
        threshold = max(0.5 * cfg.min_contrast, _noise_threshold(contrast, cfg.array_noise_k))
        extra = max(1, int(round(self._spacing(scale) / factor / 1.2)))
        pooled = max_pool(contrast, extra)
        level = cv2.subtract(pooled.astype(np.float32), threshold)
        level = cv2.min(cv2.max(level, 0.0), threshold)  # (contrast - threshold) / threshold clipped to [0, 1], times threshold
        scale_px = factor * extra
        template = np.asarray(scale.led_offsets_px, float) / scale_px
        reach = float(np.abs(template).max())
        r = int(math.ceil(reach + 2.5))
        padded = cv2.copyMakeBorder(level, r, r, r, r, cv2.BORDER_CONSTANT, value=0.0)
        turns = cfg.array_turns_deg if scale.heading_known else tuple(range(0, 360, 15))
        response = None
        for kernel in _array_kernels(template, r, turns):
            out = cv2.matchTemplate(padded, kernel, cv2.TM_CCORR)
            response = out if response is None else cv2.max(response, out, dst=response)
        if response is None:
            return None
        response /= float(threshold * len(template))
        return response, scale_px, r

    def _coarse_contrast(self, small: np.ndarray) -> Coarse:
        """A pooled crop's brightness, colourfulness and their top-hat contrast (an opening a few pooled pixels wide
        removes roofs and the glare halo)."""
        value, chroma = brightness_and_chroma(small)
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (self.config.coarse_background_px, self.config.coarse_background_px))
        return value, chroma, cv2.max(cv2.morphologyEx(value, cv2.MORPH_TOPHAT, kernel), cv2.morphologyEx(chroma, cv2.MORPH_TOPHAT, kernel))

    def _peaks(self, crop_bgr: np.ndarray, scale: SpotScale) -> _Peaks:
        """LED candidates: maxima of the colour contrast matched-filtered at the spot scale.

        Colour contrast is the largest amount by which any channel exceeds its local background
        (a grey opening wider than an LED image and narrower than a car): a white, red, green or blue
        LED stands out on dark and on bright ground alike, broad bright areas and the glare halo do not.
        """
        cfg = self.config
        spacing = self._spacing(scale)
        k_bg = _odd(min(max(cfg.background_spacings * spacing + 4, 7), 31))
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k_bg, k_bg))
        value, chroma = brightness_and_chroma(crop_bgr)
        # each channel above its opening (the top-hat), and a coloured LED on white ground, which barely exceeds
        # it in any channel, by its colourfulness above the colourfulness's opening
        contrast = cv2.max(
            brightness(cv2.morphologyEx(crop_bgr, cv2.MORPH_TOPHAT, kernel)), cv2.morphologyEx(chroma, cv2.MORPH_TOPHAT, kernel)
        )
        sigma = min(max(0.18 * spacing, 0.6), 1.5)
        smooth = cv2.GaussianBlur(contrast.astype(np.float32), (0, 0), sigma)
        nb = _odd(max(3.0, cfg.nms_spacings * spacing))
        local_max = cv2.dilate(smooth, cv2.getStructuringElement(cv2.MORPH_RECT, (nb, nb)))
        seeds = cv2.compare(smooth, local_max, cv2.CMP_GE) & cv2.compare(smooth, cfg.min_contrast, cv2.CMP_GE)
        seed_xy = _points(seeds)
        # the noise threshold, but never above a fraction of the template's count of strongest maxima: where
        # textured ground or the array's own glare fill much of a small window, its MAD is no noise level
        threshold = max(cfg.min_contrast, _noise_threshold(contrast, cfg.noise_k))
        if len(seed_xy):
            ix = seed_xy.astype(int)
            ranked = np.sort(smooth[ix[:, 1], ix[:, 0]])[::-1]
            cap = cfg.rel_peak * float(ranked[min(len(ranked), scale.expected_spots or 19) - 1])
            threshold = max(cfg.min_contrast, min(threshold, cap))
            seed_xy = seed_xy[smooth[ix[:, 1], ix[:, 0]] >= threshold]
        max_extent = cfg.max_spot_spacings * spacing + 4
        plateau_level = min(float(cfg.saturation), cfg.plateau_fraction * float(value.max()))
        seed_xy, from_plateau, row_axis, too_wide = self._plateau_seeds(value, contrast, seed_xy, spacing, max_extent, plateau_level, threshold)
        chroma_xy = self._chroma_seeds(chroma, smooth, seed_xy, spacing, sigma, nb, threshold)
        seed_xy = np.vstack([seed_xy, chroma_xy])
        from_plateau = np.concatenate([from_plateau, np.ones(len(chroma_xy), bool)])
        row_axis = np.vstack([row_axis, np.zeros((len(chroma_xy), 2))])
        seed_ix = np.rint(seed_xy).astype(int).reshape(-1, 2)
        strength = smooth[seed_ix[:, 1], seed_ix[:, 0]]
        keep = (from_plateau | self._is_blob(smooth, seed_ix)) & (strength >= threshold)
        on_body = self._on_bright_body(value, seed_ix, plateau_level, max_extent) & (chroma[seed_ix[:, 1], seed_ix[:, 0]] < cfg.min_chroma)
        too_wide += int((keep & on_body).sum())
        keep &= ~on_body
        if keep.any():
            # an LED is among the most contrasted things in the ROI: relative to the template's count of strongest peaks
            ranked = np.sort(strength[keep])[::-1]
            ref = float(ranked[min(len(ranked), scale.expected_spots or 19) - 1])
            keep &= strength >= cfg.rel_peak * ref
        return _Peaks(seed_xy, strength, keep, smooth, contrast, value, threshold, spacing, chroma, row_axis, too_wide)

    def _detect_window(
        self,
        crop_bgr: np.ndarray,
        scale: SpotScale,
        need: int = 0,
        edges: tuple[bool, bool, bool, bool] = (False,) * 4,
        place: tuple[float, float] | None = None,
    ) -> tuple[list[Spot], int, int]:
        """The spots of one window, how many of the template's LEDs a trusted fit of its shape paired
        with a spot (0: no trusted fit) and how many of them it puts inside the image (the template's count
        without a fit); none where it has fewer than ``need`` LED candidates (a fit pairs each LED with a
        spot, each spot grows from a candidate). ``edges``: which of the window's sides (left, top, right,
        bottom) are the image's edge. ``place``: where the template's shape matched the pooled contrast (window
        pixels), to place it on the contrast itself where the spots give no trusted fit (``_shape_placement``).
        Where the fit is not trusted because LED-like spots were too wide, the window is looked at again with
        ``wide_spot_spacings`` (``_window_spots``); the look kept counts its LEDs as ``_window_spots``' ``on_disc`` does."""
        cfg = self.config
        spots, paired, inside, wide, on_disc = self._window_spots(crop_bgr, scale, need, edges, place)
        if cfg.wide_spot_spacings <= cfg.max_spot_spacings or paired >= cfg.shape_fraction * inside:
            return spots, on_disc, inside
        if wide < cfg.wide_min_fraction * (scale.expected_spots or 0):
            return spots, on_disc, inside
        if self._wide is None:
            self._wide = ClassicalSpotDetector(replace(cfg, max_spot_spacings=cfg.wide_spot_spacings, wide_spot_spacings=0.0))
        again = self._wide._window_spots(crop_bgr, scale, need, edges, place)
        return (again[0], again[4], again[2]) if again[1] > paired and again[1] >= cfg.confident_fraction * again[2] else (spots, on_disc, inside)

    def _window_spots(
        self,
        crop_bgr: np.ndarray,
        scale: SpotScale,
        need: int,
        edges: tuple[bool, bool, bool, bool],
        place: tuple[float, float] | None,
    ) -> tuple[list[Spot], int, int, int, int]:
        """``_detect_window``'s spots, pairs and LEDs inside, with about how many LED images were dropped as wider than
        ``max_spot_spacings`` allows (``_Peaks.too_wide`` and the spots wider at half maximum), and the pairs again with
        the recovered LEDs' support judged against the seeds on the fitted array's disc only where ``place`` is given
        (the matched filter's centre, where the array's shape stood out: the seeds off its disc are the ground around
        it, not evidence against the fit; the pairs themselves decide the second look, ``_detect_window``)."""
        cfg = self.config
        wide = 0
        if crop_bgr.size == 0:
            return [], 0, scale.expected_spots or 0, wide, 0
        peaks = self._peaks(crop_bgr, scale)
        wide = peaks.too_wide
        if int(peaks.keep.sum()) < max(need, 1):
            return [], 0, scale.expected_spots or 0, wide, 0
        spacing = peaks.spacing
        smooth, contrast, value, seed_xy, seed_peak = peaks.smooth, peaks.contrast, peaks.value, peaks.xy, peaks.strength
        threshold = peaks.threshold
        max_extent = cfg.max_spot_spacings * spacing + 4
        low = max(0.5 * cfg.min_contrast, 0.4 * threshold)
        spot_sigma = min(max(0.3 * spacing, 1.0), 3.0)
        r = int(math.ceil(0.5 * max_extent + 2.0))
        h, w = smooth.shape
        log_peak = np.log(np.maximum(seed_peak, 1e-3)).astype(np.float32)
        kept = np.flatnonzero(peaks.keep)
        # peak-based split: a pixel goes to the seed (any, also a rejected one) whose gaussian is highest there;
        # only seeds near a kept one can take its pixels
        reach = 2 * r + 1
        near_kept = (np.abs(seed_xy[:, None, 0] - seed_xy[None, kept, 0]) <= reach) & (np.abs(seed_xy[:, None, 1] - seed_xy[None, kept, 1]) <= reach)
        competing = np.flatnonzero(near_kept.any(axis=1))
        # every competing seed's patch at once: (seed, row, column), then per pixel the highest score
        offsets = np.arange(-r, r + 2)
        corner = seed_xy[competing].astype(int)
        gx = np.broadcast_to((corner[:, 0, None] + offsets)[:, None, :], (len(competing), len(offsets), len(offsets)))
        gy = np.broadcast_to((corner[:, 1, None] + offsets)[:, :, None], gx.shape)
        inside = (gx >= 0) & (gx < w) & (gy >= 0) & (gy < h)
        # a pixel dimmer than every kept seed's mask floor is in no mask, whichever seed owns it: most of
        # each patch is background, left out before the distances and the sort
        floor = np.maximum(cfg.rel_mask * seed_peak, low).astype(np.float32)
        flat = gy * w + gx
        inside &= smooth.take(flat, mode="clip") >= floor[peaks.keep].min()  # (clipped: outside entries are dropped anyway)
        pixel = flat[inside]
        owner = np.broadcast_to(competing[:, None, None], gx.shape)[inside]
        d2 = ((gx[inside] - seed_xy[owner, 0]) ** 2 + (gy[inside] - seed_xy[owner, 1]) ** 2).astype(np.float32)
        score = log_peak[owner] - d2 / np.float32(2 * spot_sigma**2)
        # sorted by pixel, then by falling score (the score scaled into [0, 1) is subtracted from the pixel index)
        span = float(score.max() - score.min()) if len(score) else 0.0
        order = np.argsort(pixel + 0.999 * (score.max() - score) / max(span, 1e-6)) if len(score) else np.zeros(0, int)
        pixel, owner, d2 = pixel[order], owner[order], d2[order]
        best = np.concatenate([[True], pixel[1:] != pixel[:-1]])
        pixel, owner, d2 = pixel[best], owner[best], d2[best]
        # an LED image is small: only pixels within half the widest LED of the seed can be its own, and its
        # mask keeps only pixels above a fraction of its own peak
        ys, xs = np.divmod(pixel, w)
        sel = peaks.keep[owner] & (d2 <= r * r) & (smooth[ys, xs] >= floor[owner])
        ys, xs, lab = ys[sel], xs[sel], owner[sel]
        spots: list[Spot] = []
        if len(xs):
            order = np.argsort(lab, kind="stable")
            ys, xs, lab = ys[order], xs[order], lab[order]
            starts = np.flatnonzero(np.concatenate([[True], lab[1:] != lab[:-1]]))
            seeds = lab[starts]
            pk = seed_peak[lab]
            # the width at half maximum across the core's narrower axis (second moments; a disc of diameter
            # D has variance D^2 / 16): a body light or a glare patch is wide every way, while an LED at an
            # arm's end or beside a bright line is wide, if at all, only along it
            core = (smooth[ys, xs] >= 0.5 * pk).astype(np.float64)
            n_core = np.maximum(np.add.reduceat(core, starts), 1.0)
            mx, my = np.add.reduceat(core * xs, starts) / n_core, np.add.reduceat(core * ys, starts) / n_core
            vxx = np.add.reduceat(core * xs * xs, starts) / n_core - mx**2 + 1.0 / 12
            vyy = np.add.reduceat(core * ys * ys, starts) / n_core - my**2 + 1.0 / 12
            vxy = np.add.reduceat(core * xs * ys, starts) / n_core - mx * my
            minor = 0.5 * (vxx + vyy) - np.sqrt(np.maximum(0.25 * (vxx - vyy) ** 2 + vxy**2, 0.0))
            core_width = 4.0 * np.sqrt(np.maximum(minor, 0.0))
            weight = np.maximum(contrast[ys, xs].astype(np.float32) - cfg.centroid_level * pk, 0.0)
            total = np.add.reduceat(weight, starts)
            flat = total[np.searchsorted(starts, np.arange(len(lab)), side="right") - 1] <= 0
            weight[flat] = 1.0  # no pixel above the centroid level: the plain mean
            total = np.add.reduceat(weight, starts)
            cx = np.add.reduceat(xs * weight, starts) / total
            cy = np.add.reduceat(ys * weight, starts) / total
            vals = value[ys, xs]
            vmax = np.maximum.reduceat(vals, starts)
            vsum = np.add.reduceat(vals.astype(np.int64), starts)
            nsat = np.add.reduceat((vals >= 255).astype(np.int64), starts)
            xmin, xmax = np.minimum.reduceat(xs, starts), np.maximum.reduceat(xs, starts)
            ymin, ymax = np.minimum.reduceat(ys, starts), np.maximum.reduceat(ys, starts)
            ends = np.append(starts[1:], len(lab))
            pixels = np.column_stack([xs, ys]).astype(np.int32)
            # wider at half maximum than an LED image: a body light or a glare patch
            led = np.flatnonzero(core_width <= max_extent)
            wide += len(core_width) - len(led)
            columns = (
                cx[led], cy[led], starts[led], ends[led], vmax[led], vsum[led], xmin[led], ymin[led], xmax[led], ymax[led], nsat[led], peaks.row_axis[seeds[led]]
            )
            scores = (seed_peak[seeds[led]] / threshold).tolist()
            for (x, y, start, end, peak, total_value, x0, y0, x1, y1, n_saturated, (ux, uy)), score in zip(
                zip(*(c.tolist() for c in columns), strict=True), scores, strict=True
            ):
                n = end - start
                spots.append(
                    Spot(
                        x=x, y=y, area=n, peak=float(peak), mean=float(total_value) / n, bbox=(x0, y0, x1 + 1, y1 + 1),
                        pixels=pixels[start:end], score=score, saturated=n_saturated,
                        row_axis=(ux, uy) if ux or uy else None,
                    )
                )
        spots = suppress_doubles(spots, cfg.min_separation_spacings * spacing)
        if scale.array_radius_px:
            spots = gate_to_array(spots, cfg.gate_slack * scale.array_radius_px + 2 * spacing)
            fit = self._fit_to_template(spots, scale, spacing, edges, (w, h))
            if place is not None and (fit is None or fit[1] < cfg.shape_fraction * fit[2]):
                placed = self._shape_placement(peaks, scale, place)
                if placed is not None and placed[1] > (0 if fit is None else fit[1]):
                    return (*placed, wide, placed[1])
            if fit is None:
                return self._trim_to_array(spots, scale), 0, scale.expected_spots or 0, wide, 0
            fitted, paired, inside = fit
            if self._rows(spots) is not None:
                fitted = self._fit_rows_to_contrast(peaks, fitted)
            seeded = {id(s) for s in spots}
            recovered = self._recover_missing(spots, fitted, peaks, spacing)
            support = self._recovered_support(recovered, seeded, len(spots), inside - paired)
            on_disc = support if place is None else self._recovered_support(recovered, seeded, _on_disc(spots, fitted, 0.5 * spacing), inside - paired)
            return recovered, paired + support, inside, wide, paired + on_disc
        return spots, 0, scale.expected_spots or 0, wide, 0

    def _shape_placement(self, peaks: _Peaks, scale: SpotScale, centre: tuple[float, float]) -> tuple[list[Spot], int, int] | None:
        """The template's shape placed on the window's contrast itself, near ``centre``, where the spots give no
        trusted fit (a far array whose LEDs merge along its arms into bars, with a peak for few of them): the turn
        (about the prior's heading), scale and shift at which the LEDs' positions are most contrasted and the
        array's empty sectors least, coarse then fine; one spot per LED, at its fitted position. Returns (spots,
        LEDs standing out, LEDs inside the window), or None where the shape does not stand out."""
        cfg = self.config
        if scale.led_offsets_px is None:
            return None
        template = np.asarray(scale.led_offsets_px, float)
        spacing, threshold = peaks.spacing, peaks.threshold
        # contrast counts in units of half the median of the template's count of strongest candidates (a dim array's LEDs
        # stand far above a low noise threshold, and so does the ground's texture between its arms)
        # ... among the candidates on the array's disc about the centre: those at the window's edges come and go as the
        # window moves by a pixel, and the median of a far array's few strong and many weak candidates jumps with them
        reach = float(np.linalg.norm(template, axis=1).max()) + spacing
        local = peaks.keep & (((peaks.xy - np.asarray(centre)) ** 2).sum(axis=1) <= reach * reach)
        for kept in (peaks.keep, local):
            strength = np.sort(peaks.strength[kept])[::-1]
            if len(strength):
                threshold = max(threshold, 0.5 * float(np.median(strength[: len(template)])))
        empty, beyond = _empty_points(template, spacing)
        h, w = peaks.smooth.shape
        both = np.vstack([template, empty])
        n = len(template)
        clipped = np.minimum(peaks.smooth * np.float32(1.0 / threshold), np.float32(2.0))

        def score(turns: np.ndarray, sizes: np.ndarray, shifts: np.ndarray, coarse: bool) -> tuple[np.ndarray, np.ndarray]:
            # every (turn, size) x shift hypothesis: mean contrast (as multiples of the unit) on the LEDs less that in
            # the empty sectors (clipped); coarse: on the LEDs only, clipped, at the nearest pixel. Returns the scores
            # and the placements' linear parts
            c, s_ = sizes * np.cos(turns), sizes * np.sin(turns)
            linear = np.stack([np.stack([c, -s_], -1), np.stack([s_, c], -1)], -2)
            points = both
            placed = np.einsum("hij,nj->hni", linear, points)[:, None] + np.asarray(centre) + shifts[None, :, None, :]
            if coarse:
                ix, iy = np.rint(placed[..., 0]).astype(np.int64), np.rint(placed[..., 1]).astype(np.int64)
                valid = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
                level = np.where(valid, clipped[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)], 0.0)
            else:
                level = _sample(peaks.smooth, placed) / threshold
            return level[..., :n].mean(axis=-1) - np.minimum(level[..., n:], 1.0).mean(axis=-1), linear

        # the centre is the pooled filter's, good to a pooled pixel or two: shifts of up to 3/4 spacing, 7 x 7
        span = math.radians(cfg.fit_heading_deg if scale.heading_known else 180.0)
        step = math.radians(3.0) if scale.heading_known else math.radians(6.0)
        turns, sizes = (a.ravel() for a in np.meshgrid(np.arange(-span, span + 1e-9, step), 1.0 + np.arange(-0.1, 0.1 + 1e-9, 0.05)))
        reach = max(2.0, 0.2 * float(np.linalg.norm(template, axis=1).max()) + 1.0)
        grid = np.arange(-reach, reach + 1e-9, 1.0)
        shifts = np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2)
        coarse, _ = score(turns, sizes, shifts, True)
        best_hyp, best_shift = np.unravel_index(int(np.argmax(coarse)), coarse.shape)
        fine_turns, fine_sizes = (
            a.ravel() for a in np.meshgrid(turns[best_hyp] + np.radians([-1.5, 0.0, 1.5]), sizes[best_hyp] * (1.0 + np.array([-0.02, 0.0, 0.02])))
        )
        fine_grid = np.linspace(-0.125 * spacing, 0.125 * spacing, 5)
        fine_shifts = shifts[best_shift] + np.stack(np.meshgrid(fine_grid, fine_grid), -1).reshape(-1, 2)
        fine, linear = score(fine_turns, fine_sizes, fine_shifts, False)
        i, j = np.unravel_index(int(np.argmax(fine)), fine.shape)
        fitted = template @ linear[i].T + np.asarray(centre) + fine_shifts[j]
        inside = (fitted[:, 0] >= 0) & (fitted[:, 0] <= w - 1) & (fitted[:, 1] >= 0) & (fitted[:, 1] <= h - 1)
        level = _sample(peaks.smooth, fitted[None, None])[0, 0] / threshold
        placed_empty = empty @ linear[i].T + np.asarray(centre) + fine_shifts[j]
        empty_level = _sample(peaks.smooth, placed_empty[None, None])[0, 0] / threshold
        on = inside & (level >= 0.5)
        empty_level = np.minimum(empty_level, 1.0)
        dark = max(float(empty_level[beyond].mean()) if beyond.any() else 0.0, float(empty_level[~beyond].mean()) if (~beyond).any() else 0.0)
        if dark > cfg.placement_max_empty and cfg.placement_streak_spacings:
            dark = min(dark, _streaked_dark(fitted, placed_empty, empty_level, beyond, spacing, cfg.placement_streak_spacings))
        # and some LEDs keep their colour (red, green, blue), where road markings, kerbs and roof edges the shape
        # may lie along are white or grey
        chroma = np.sort(_sample(cv2.GaussianBlur(peaks.chroma.astype(np.float32), (0, 0), 1.0), fitted[None, None])[0, 0][inside])
        if on.sum() < cfg.placement_fraction * max(int(inside.sum()), 1) or dark > cfg.placement_max_empty or (
            len(chroma) < cfg.placement_coloured or chroma[-cfg.placement_coloured] < cfg.min_chroma
        ):
            return None
        # a spot for each LED as contrasted as the others: a hidden LED inside a bar still gets its neighbours' light,
        # about a third of a shown one's there
        radius = max(1.2, 0.3 * spacing)
        floor = max(0.5, cfg.placement_rel_level * float(np.median(level[inside]))) * threshold
        shown = inside & (level * threshold >= floor)
        spots = [sp for x, y in fitted[shown] if (sp := self._spot_near(float(x), float(y), peaks, radius, floor, at_led=True)) is not None]
        return spots, int(on.sum()), int(inside.sum())

    def _fit_rows_to_contrast(self, peaks: _Peaks, fitted: np.ndarray) -> np.ndarray:
        """A fit to spots cut from clipped rows of merged LEDs, rescaled about its centre to where the bars' ends put
        the LEDs. Along such a row the seeds say little, and the fit's scale can be off by an LED per arm (every
        arm's spots then sit a spacing in or out, the matcher assigns them all one LED off). A bar of clipped LED
        images is the union of discs: along each arm its profile is the largest of one LED's profile about each
        LED, and one LED's profile along an arm is the bar's cross-section across the arm most nearly
        perpendicular to it (under motion blur the streak lengthens both alike). The scale within
        ``rows_scale_range`` whose modelled profiles fit the window's contrast best is kept where it lowers the
        misfit by ``rows_min_gain``; only where ``rows_min_merged_arms`` arms are merged bars (between their LEDs as
        bright as on them: resolved LEDs, coloured ones dimmer than white, make the model wrong)."""
        cfg = self.config
        spacing = peaks.spacing
        centre = fitted.mean(axis=0)
        rel = fitted - centre
        radius = np.linalg.norm(rel, axis=1)
        angle = np.arctan2(rel[:, 1], rel[:, 0])
        arms: list[np.ndarray] = []
        taken = np.zeros(len(rel), bool)
        for k in np.argsort(-radius):  # an arm: the LEDs within 12 degrees of the direction of its outermost one
            if taken[k]:
                continue
            members = ~taken & (np.abs(np.angle(np.exp(1j * (angle - angle[k])))) < math.radians(12.0))
            taken |= members
            if members.sum() >= 3:
                arms.append(np.flatnonzero(members))
        if len(arms) < cfg.rows_min_merged_arms:
            return fitted
        cross = np.arange(0.0, 2.5 * spacing, 0.5)
        lines = []  # per arm: axis, across it, its LEDs' positions along it, the offset across it
        points = []  # per arm: on its LEDs, between them
        for arm in arms:
            u = rel[arm[np.argmax(radius[arm])]] / radius[arm].max()
            v = np.array([-u[1], u[0]])
            t = np.sort(rel[arm] @ u)
            off = float((rel[arm] @ v).mean())
            lines.append((u, v, t, off))
            points += [centre + t[:, None] * u + off * v, centre + (0.5 * (t[1:] + t[:-1]))[:, None] * u + off * v]
        levels = np.split(_sample(peaks.value, np.vstack(points)), np.cumsum([len(p) for p in points])[:-1])
        merged = sum(float(np.median(between)) >= cfg.rows_merged_ratio * float(np.median(on)) for on, between in zip(levels[::2], levels[1::2], strict=True))
        if merged < cfg.rows_min_merged_arms:
            return fitted
        sections = []
        for u, v, t, off in lines:
            middle = centre + 0.5 * (t[len(t) // 2] + t[(len(t) - 1) // 2]) * u + off * v
            sections.append(0.5 * (_sample(peaks.smooth, middle + cross[:, None] * v) + _sample(peaks.smooth, middle - cross[:, None] * v)).astype(float))
        sizes = 1.0 + np.arange(-cfg.rows_scale_range, cfg.rows_scale_range + 1e-9, 0.025)
        misfit = np.zeros(len(sizes))
        spread = 0.0
        for u, v, t, off in lines:
            along = np.arange(t.min() - spacing, (1.0 + cfg.rows_scale_range) * t.max() + 2.0 * spacing, 0.5)
            profile = _sample(peaks.smooth, centre + along[:, None] * u + off * v).astype(float)
            section = sections[int(np.argmax([abs(float(u[0] * w[1] - u[1] * w[0])) for w, *_ in lines]))]
            distance = np.abs(along[None, :, None] - sizes[:, None, None] * t[None, None, :])  # (size, sample, LED)
            model = np.interp(distance, cross, section, right=float(section[-1])).max(axis=-1)
            misfit += ((model - profile) ** 2).sum(axis=-1)
            spread += float(((profile - profile.mean()) ** 2).sum())
        if spread <= 0:
            return fitted
        misfit /= spread
        best = int(np.argmin(misfit))
        if misfit[best] > misfit[int(np.argmin(np.abs(sizes - 1.0)))] - cfg.rows_min_gain:
            return fitted
        return centre + rel * sizes[best]

    def _recovered_support(self, spots: list[Spot], seeded: set[int], seeds: int, room: int) -> int:
        """How many LEDs found by ``_recover_missing`` (the spots not in ``seeded``) count towards a window's
        pairs: a dim, far array on bright ground leaves many LEDs below the seed threshold, but their recovered
        spots stand out nearly as much as the seeded ones. Ground texture fitted by chance has most of its
        ``seeds`` off the shape, and its recovered spots are faint: there none counts."""
        cfg = self.config
        own = [s.score for s in spots if id(s) in seeded]
        if not own or len(own) < cfg.recovered_min_on_shape * seeds:
            return 0
        floor = cfg.recovered_rel_strength * statistics.median(own)
        return min(max(room, 0), sum(1 for s in spots if id(s) not in seeded and s.score >= floor))

    def _trim_to_array(self, spots: list[Spot], scale: SpotScale) -> list[Spot]:
        """Drop spots beyond the array's radius from its centre, or inside its hub, where no LED is, and
        dim ones where the array clips.

        The centre is the mean of the spots within the gate of their median (the template's arms balance
        about the centre); ground texture next to the array and the hub's lights are what this removes.
        """
        cfg = self.config
        if len(spots) < cfg.min_spots_to_trim:
            return spots
        xy = np.array([[s.x, s.y] for s in spots])
        gate = cfg.array_gate_radii * float(scale.array_radius_px or 0.0) + 1.0
        centre = self._array_centre(xy, gate)
        if centre is None:
            return spots
        distance = _distances(xy, centre[None])[:, 0]
        keep = distance <= gate
        if scale.hub_radius_px:
            keep &= distance >= cfg.hub_fraction * scale.hub_radius_px
        # where the array's LEDs clip, a spot well short of clipping is a lamp, the body or the ground
        clipped = np.array([s.saturated > 0 for s in spots])
        if scale.expected_spots and (clipped & keep).sum() >= cfg.clipped_array_fraction * scale.expected_spots:
            keep &= clipped | (np.array([s.peak for s in spots]) >= cfg.clipped_array_peak)
        return [s for s, k in zip(spots, keep, strict=True) if k]

    @staticmethod
    def _array_centre(xy: np.ndarray, gate: float) -> np.ndarray | None:
        """The mean of the spots within ``gate`` of their median, twice (the template's arms balance about the centre)."""
        centre = _median_rows(xy)
        for _ in range(2):
            members = _distances(xy, centre[None])[:, 0] <= gate
            if not members.any():
                return None
            centre = xy[members].mean(axis=0)
        return centre

    def _rows(self, spots: list[Spot]) -> _Rows | None:
        """The spots cut from clipped rows of merged LEDs, None where there are none."""
        if all(s.row_axis is None for s in spots):
            return None
        axis = np.array([s.row_axis or (0.0, 0.0) for s in spots], float)
        return _Rows(axis, self.config.row_along_weight, self.config.row_along_distance)

    def _fit_to_template(
        self,
        spots: list[Spot],
        scale: SpotScale,
        spacing: float,
        edges: tuple[bool, bool, bool, bool] = (False,) * 4,
        size: tuple[int, int] = (0, 0),
    ) -> tuple[np.ndarray, int, int] | None:
        """The template's LED positions fitted to the spots, how many have a spot and how many lie inside the
        image, or None when the fit is not to be trusted.

        The prior's projected shape about the spots' centre is refined by an affine least-squares fit to
        mutually nearest pairs (perspective, heading and range error); where that pairs fewer than 3/4 of
        the LEDs, the shape, turned within the heading's error and scaled within the range's, is placed
        by Hough votes first (``_vote_placement``). Trusted when a third of the
        LEDs have a spot and those sit close to the fit: only then may spots off every LED go and missing
        LEDs be searched for. Where the window's sides in ``edges`` are the image's edge (``size``: the
        window's width and height), the fractions are of the fitted LEDs inside the image: an array cut by
        the edge shows only those. Spots cut from clipped rows count only across their row (``_Rows``).
        """
        cfg = self.config
        cut = any(edges)
        if scale.led_offsets_px is None or len(spots) < (cfg.edge_min_pairs if cut else cfg.min_spots_to_trim):
            return None
        template = np.asarray(scale.led_offsets_px, float)
        xy = np.array([[s.x, s.y] for s in spots])
        centre = self._array_centre(xy, cfg.array_gate_radii * float(scale.array_radius_px or 0.0) + 1.0)
        if centre is None:
            return None
        tolerance = cfg.fit_match_spacings * spacing
        rows = self._rows(spots)

        def visible(fitted: np.ndarray) -> int:
            if not cut:
                return len(template)
            (left, top, right, bottom), (w, h) = edges, size
            x, y = fitted[:, 0], fitted[:, 1]
            inside = ~(left & (x < -0.5)) & ~(top & (y < -0.5)) & ~(right & (x > w - 0.5)) & ~(bottom & (y > h - 0.5))
            return int(inside.sum())

        def need(fitted: np.ndarray) -> float:
            n = visible(fitted)
            return max(min(6, n), cfg.edge_min_pairs if cut else 0, cfg.fit_min_fraction * n)

        # most frames: the prior's shape about the spots' centre converges at once with most LEDs paired
        refined = self._refine_fit(template, xy, template + centre, tolerance, need, rows)
        if refined is None or refined[2] < cfg.confident_fraction * visible(refined[1]):
            refined = self._refine_fit(template, xy, self._vote_placement(template, xy, centre, spacing, scale), tolerance, need, rows)
            if refined is None:
                return None
        linear, fitted, _ = refined
        small, large = _singular_values(linear)
        if small < 0.7 * (large if scale.heading_known else 1.0) or not 0.7 <= large <= 1.4:
            return None
        d = _distances(fitted, xy) if rows is None else rows.distances(fitted, xy)
        close = d.min(axis=1)
        found = close <= tolerance
        paired = int(found.sum())
        if paired < max(cfg.edge_min_pairs if cut else 0, cfg.fit_min_fraction * visible(fitted)) or (
            statistics.median(close[found].tolist()) > cfg.fit_max_residual_spacings * spacing
        ):
            return None
        return fitted, paired, visible(fitted)

    def _vote_placement(self, template: np.ndarray, xy: np.ndarray, centre: np.ndarray, spacing: float, scale: SpotScale) -> np.ndarray:
        """The template's LEDs placed where Hough votes put them: every (turn and scale, LED, spot) pairing
        votes for the array centre it implies; the right turn and centre collect a vote from most LEDs,
        wrong pairings scatter (nav lights and glints pull a mean). The best-voted placements are
        scored by a soft count of spots near their LEDs."""
        cfg = self.config
        reach = float(np.linalg.norm(template, axis=1).max())
        step = 0.3 * spacing / max(reach, 1.0)
        span = cfg.fit_heading_deg if scale.heading_known else 180.0
        # the prior's range error scales the shape (its vertical error is metres at tens of metres' range)
        angles = np.arange(-math.radians(span), math.radians(span) + 1e-9, step)
        sizes = 1.0 + np.arange(-cfg.fit_scale_range, cfg.fit_scale_range + 1e-9, step)
        turns, size = (a.ravel() for a in np.meshgrid(angles, sizes))
        c, s_ = size * np.cos(turns), size * np.sin(turns)
        turned = np.stack([c[:, None] * template[None, :, 0] - s_[:, None] * template[None, :, 1],
                           s_[:, None] * template[None, :, 0] + c[:, None] * template[None, :, 1]], axis=-1)
        cell = 0.5 * spacing
        bins = int(math.ceil(2 * reach / cell)) + 1
        origin = centre - reach
        gx = np.floor((xy[:, 0] - (turned[:, :, 0, None] + origin[0])) / cell).astype(np.int32)
        gy = np.floor((xy[:, 1] - (turned[:, :, 1, None] + origin[1])) / cell).astype(np.int32)
        inside = (gx >= 0) & (gx < bins) & (gy >= 0) & (gy < bins)
        flat = (np.arange(len(turns), dtype=np.int32)[:, None, None] * bins + gy) * bins + gx
        votes = np.bincount(flat[inside], minlength=len(turns) * bins * bins)
        top = np.zeros(cfg.fit_hypotheses, int)
        for k in range(cfg.fit_hypotheses):  # a few argmax passes beat a partition of the whole vote table
            top[k] = np.argmax(votes)
            votes[top[k]] = 0
        hyp_turn = top // (bins * bins)
        hyp_centre = origin + (np.column_stack([top % bins, (top // bins) % bins]) + 0.5) * cell
        predicted = turned[hyp_turn] + hyp_centre[:, None, :]
        dx = predicted[:, :, 0, None] - xy[:, 0]
        dy = predicted[:, :, 1, None] - xy[:, 1]
        d2 = (dx * dx + dy * dy).min(axis=-1)
        score = np.exp(-d2 / (2 * (0.3 * spacing) ** 2)).sum(axis=1)
        return predicted[int(np.argmax(score))]

    @staticmethod
    def _refine_fit(
        template: np.ndarray,
        xy: np.ndarray,
        fitted: np.ndarray,
        tolerance: float,
        need: Callable[[np.ndarray], float],
        rows: _Rows | None = None,
    ) -> tuple[np.ndarray, np.ndarray, int] | None:
        """Affine least-squares refinement on mutually nearest LED-spot pairs, three rounds: the linear part,
        the fitted LEDs and the number of pairs, or None when fewer than ``need(fitted LEDs)`` pair up.
        ``rows``: spots cut from rows of motion streaks, fitted by turn, scale and shift (None: an affine fit)."""
        leds = np.arange(len(template))
        linear = np.eye(2)
        count = 0
        previous = None
        for _ in range(3):
            d = _distances(fitted, xy) if rows is None else rows.distances(fitted, xy)
            nearest = d.argmin(axis=1)
            pair = (d[leds, nearest] <= tolerance) & (d[:, nearest].argmin(axis=0) == leds)
            count = int(pair.sum())
            if count < need(fitted):
                return None
            matched = np.where(pair, nearest, -1)
            if previous is not None and np.array_equal(matched, previous):
                break  # the same pairs give the same fit: converged
            previous = matched
            if rows is None:
                linear, fitted = _affine_fit(template[pair], xy[nearest[pair]], template)
            else:
                linear, fitted = rows.fit(template[pair], xy[nearest[pair]], template, nearest[pair])
        return linear, fitted, count

    def _recover_missing(self, spots: list[Spot], fitted: np.ndarray, peaks: _Peaks, spacing: float) -> list[Spot]:
        """Spots off every fitted LED go (nav lights past an arm's end, glints between the arms); a fitted LED
        without a spot gets one at the contrast maximum near it, if that stands out enough (an LED merged
        into its neighbour at long range, a white LED on a white roof, a saddle between two bright ones)."""
        cfg = self.config
        tolerance = cfg.fit_match_spacings * spacing
        xy = np.array([[s.x, s.y] for s in spots])
        rows = self._rows(spots)
        d = _distances(fitted, xy) if rows is None else rows.distances(fitted, xy)
        kept = [s for s, k in zip(spots, d.min(axis=0) <= tolerance, strict=True) if k]
        found = d.min(axis=1) <= tolerance
        contrast = peaks.contrast
        if kept:
            # only a spot that reaches half way to its LED's nearest fitted neighbour can overlap that one's cell
            centres = np.array([[sp.x, sp.y] for sp in kept])
            reach = np.array([max(sp.bbox[2] - sp.bbox[0], sp.bbox[3] - sp.bbox[1]) for sp in kept], float)
            gaps = _distances(fitted, fitted)
            np.fill_diagonal(gaps, np.inf)
            to_led = _distances(centres, fitted)
            own = to_led.argmin(axis=1)
            overlap = np.flatnonzero(to_led[np.arange(len(kept)), own] + reach >= 0.5 * gaps[own].min(axis=1))
            if len(overlap):
                # every overlapping spot's pixels at once: which fitted LED each is nearest
                sizes = np.array([len(kept[k].pixels) for k in overlap])
                pixels = np.concatenate([kept[k].pixels for k in overlap])
                mine = self._nearest_is_own(pixels, sizes, np.array([kept[k].bbox for k in overlap], float), own[overlap], fitted)
                starts = np.r_[0, np.cumsum(sizes)[:-1]]
                foreign = np.add.reduceat((~mine).astype(np.int32), starts)
                split = (foreign > 0) & (foreign < sizes)
                if split.any():
                    own_pixels = pixels[mine & np.repeat(split, sizes)]
                    self._keep_own_pixels([kept[k] for k in overlap[split].tolist()], own_pixels, (sizes - foreign)[split], contrast)
        if any(sp.row_axis is not None for sp in kept):
            # under motion blur, a spot cut from a row of merged streaks goes where the fit (weighed to the spots
            # of single streaks) puts its LED: the row's clipped ends shift and stretch all its seeds alike; one
            # whose LED already has another spot goes
            nearest = _distances(np.array([[sp.x, sp.y] for sp in kept]), fitted).argmin(axis=1).tolist()
            claimed = {j for sp, j in zip(kept, nearest, strict=True) if sp.row_axis is None}
            moved = []
            for sp, j in zip(kept, nearest, strict=True):
                if sp.row_axis is not None:
                    if j in claimed:
                        continue
                    claimed.add(j)
                    sp.x, sp.y = float(fitted[j, 0]), float(fitted[j, 1])
                moved.append(sp)
            kept = moved
            found = _distances(fitted, np.array([[sp.x, sp.y] for sp in kept])).min(axis=1) <= tolerance
        if found.all() or not kept:
            return kept
        floor = max(cfg.min_contrast, cfg.recover_rel_peak * statistics.median([s.score for s in kept]) * peaks.threshold)
        radius = max(1.5, 0.35 * spacing)
        for x, y in fitted[~found]:
            spot = self._spot_near(float(x), float(y), peaks, radius, floor)
            if spot is not None:
                kept.append(spot)
        return kept

    def _spot_near(self, x: float, y: float, peaks: _Peaks, radius: float, floor: float, at_led: bool = False) -> Spot | None:
        """A spot at the contrast maximum within ``radius`` of (x, y), None where that is below ``floor`` or (x, y)
        is off the window: its mask the disc's pixels above a fraction of that maximum, its centre the core's
        contrast centroid (``at_led``: (x, y) itself, where neighbours' light merges and would pull a centroid)."""
        cfg = self.config
        smooth, contrast, value = peaks.smooth, peaks.contrast, peaks.value
        h, w = smooth.shape
        cx, cy = int(round(x)), int(round(y))
        if not (0 <= cx < w and 0 <= cy < h):
            return None
        offsets = np.arange(-int(math.ceil(radius)), int(math.ceil(radius)) + 1)
        gx, gy = np.meshgrid(np.clip(cx + offsets, 0, w - 1), np.clip(cy + offsets, 0, h - 1))
        disc = (gx - x) ** 2 + (gy - y) ** 2 <= radius**2
        px, py = gx[disc], gy[disc]
        level = smooth[py, px]
        best = int(np.argmax(level))
        peak = float(level[best])
        if peak < floor:
            return None
        if at_led:
            sx, sy = x, y
        else:
            core = level >= 0.5 * peak
            weight = np.maximum(contrast[py, px].astype(np.float32) - cfg.centroid_level * peak, 0.0) * core
            total = float(weight.sum())
            sx, sy = (float((px * weight).sum() / total), float((py * weight).sum() / total)) if total > 0 else (float(px[best]), float(py[best]))
        mask = level >= cfg.rel_mask * peak
        vals = value[py[mask], px[mask]]
        return Spot(
            x=sx,
            y=sy,
            area=int(mask.sum()),
            peak=float(vals.max()),
            mean=float(vals.mean()),
            bbox=(int(px[mask].min()), int(py[mask].min()), int(px[mask].max()) + 1, int(py[mask].max()) + 1),
            pixels=np.column_stack([px[mask], py[mask]]).astype(np.int32),
            score=peak / peaks.threshold,
            saturated=int((vals >= 255).sum()),
        )

    @staticmethod
    def _nearest_is_own(pixels: np.ndarray, sizes: np.ndarray, boxes: np.ndarray, own: np.ndarray, fitted: np.ndarray) -> np.ndarray:
        """Per pixel (``sizes[i]`` of spot i, in order; spot i's box ``boxes[i]``), whether its nearest fitted LED
        (the first of equals, as argmin) is its spot's own LED ``own[i]``.

        Only rivals are measured: d2(p, j) - d2(p, own) is linear in p, so an LED farther than the own one from
        every corner of a spot's box is farther from each of its pixels, and most spots have one rival or none.
        """
        m = len(own)
        corner_x = boxes[:, [0, 2, 0, 2]] - [0, 1, 0, 1]
        corner_y = boxes[:, [1, 1, 3, 3]] - [0, 0, 1, 1]
        dx, dy = corner_x[:, :, None] - fitted[:, 0], corner_y[:, :, None] - fitted[:, 1]
        corner_d2 = dx * dx + dy * dy
        # margin: float rounding of the squared distances is ~1e-10 here
        candidate = (corner_d2 - corner_d2[np.arange(m), :, own][:, :, None]).min(axis=1) <= 1e-6
        candidate[np.arange(m), own] = True
        contested = candidate.sum(axis=1) > 1
        mine = np.ones(len(pixels), bool)
        if not contested.any():
            return mine
        candidate = candidate[contested]
        count = sizes[contested]
        # candidates in index order (argmin keeps the first of equals), padded by +inf distances
        order = np.argsort(~candidate, axis=1, kind="stable")[:, : int(candidate.sum(axis=1).max())]
        padding = ~np.take_along_axis(candidate, order, axis=1)
        row = np.repeat(np.arange(len(order)), count)
        in_contest = np.repeat(contested, sizes)
        leds = order[row]
        dx = pixels[in_contest, 0, None] - fitted[leds, 0]
        dy = pixels[in_contest, 1, None] - fitted[leds, 1]
        d2 = dx * dx + dy * dy
        d2[padding[row]] = np.inf
        mine[in_contest] = leds[np.arange(len(leds)), d2.argmin(axis=1)] == np.repeat(own[contested], count)
        return mine

    def _keep_own_pixels(self, spots: list[Spot], own_pixels: np.ndarray, counts: np.ndarray, contrast: np.ndarray) -> None:
        """Spots whose masks reach into a neighbouring fitted LED's cell (two LEDs merged at long range, a blur
        streak) keep only the pixels nearest their own LED (``own_pixels``: ``counts[i]`` of them for spot i, in
        order), and their centroids are taken from those."""
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        xs, ys = own_pixels[:, 0], own_pixels[:, 1]
        level = contrast[ys, xs].astype(np.float32)
        # the cut in double precision and then in single, as a Python float meets a float32 array
        cut = (self.config.centroid_level * np.maximum.reduceat(level, starts).astype(np.float64)).astype(np.float32)
        weight = np.maximum(level - np.repeat(cut, counts), 0.0)
        total = np.add.reduceat(weight, starts)
        usable = total > 0
        sx = np.divide(np.add.reduceat(xs * weight, starts), total, out=np.zeros(len(starts)), where=usable)
        sy = np.divide(np.add.reduceat(ys * weight, starts), total, out=np.zeros(len(starts)), where=usable)
        columns = (starts, starts + counts, usable, sx, sy, *(f.reduceat(c, starts) for f in (np.minimum, np.maximum) for c in (xs, ys)))
        for spot, (start, end, ok, x, y, x0, y0, x1, y1) in zip(spots, zip(*(c.tolist() for c in columns), strict=True), strict=True):
            if ok:
                spot.x, spot.y = x, y
                spot.pixels, spot.area = own_pixels[start:end], end - start
                spot.bbox = (x0, y0, x1 + 1, y1 + 1)

    def _plateau_seeds(
        self, value: np.ndarray, contrast: np.ndarray, seed_xy: np.ndarray, spacing: float, max_extent: float, level: float, threshold: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Seeds of clipped (or nearly clipped) plateaus, which have no single maximum.

        A plateau as narrow as an LED image and no longer than an arm is a row of merged LEDs (long
        range): one seed per spacing along its axis. A plateau wider than an LED (a body light, a glare
        patch) or longer than an arm (a bright edge) gets none, and the maxima inside it are dropped.
        Only pixels standing above their background count: clipped ground is no plateau.
        Returns (seeds, from_plateau flags, per seed the unit axis of the row it was cut from or zero, and about how
        many LEDs the plateaus wider than ``max_extent`` would hold).
        """
        sat = cv2.compare(value, level, cv2.CMP_GE) & cv2.compare(contrast, threshold, cv2.CMP_GE)
        labels, area, mx, my, width, length, angle = _shapes(sat)
        ix = np.rint(seed_xy).astype(int)
        inside = labels[ix[:, 1], ix[:, 0]] if len(ix) else np.zeros(0, int)
        plateau = area >= 3
        plateau[0] = False
        keep = ~plateau[inside]
        streak = self._streak(length - width, angle, plateau & (width <= max_extent), spacing)
        elongation = length - width
        if streak is not None:
            # motion blur: every LED is the same streak, and streaks of neighbours merge. Eroded along the
            # streak by a line no longer than it, each shrinks towards its LED's core about the same centre and
            # merged ones come apart (a plateau the erosion would erase stays as it is); what is left of the
            # streak is taken off each plateau's elongation along its axis
            kernel = _line_kernel(*streak)
            if len(kernel) > 1:
                cores = cv2.erode(sat, kernel)
                lost = np.ones(len(area), bool)
                lost[labels[cores > 0]] = False
                sat = cores | (sat & (lost & plateau)[labels].astype(np.uint8) * 255)
                labels, area, mx, my, width, length, angle = _shapes(sat)
                plateau = area >= 3
                plateau[0] = False
            elongation = length - width - (streak[0] - (len(kernel) - 1)) * np.abs(np.cos(angle - streak[1]))
        row = plateau & (width <= max_extent) & (elongation <= self.config.max_row_leds * spacing)
        wide = plateau & (width > max_extent) & (elongation <= self.config.max_row_leds * spacing)
        too_wide = int(np.sum(1 + np.rint(np.maximum(0.0, elongation[wide]) / spacing)))
        rows = np.flatnonzero(row)
        count_c = 1 + np.rint(np.maximum(0.0, elongation[rows]) / spacing).astype(int)
        step = np.where(count_c > 1, elongation[rows] / np.maximum(count_c - 1, 1), 0.0)
        comp = np.repeat(np.arange(len(rows)), count_c)
        pos = (np.arange(len(comp)) - np.repeat(np.cumsum(count_c) - count_c, count_c) - (count_c[comp] - 1) / 2) * step[comp]
        c = rows[comp]
        added = np.column_stack([mx[c] + np.cos(angle[c]) * pos, my[c] + np.sin(angle[c]) * pos])
        seeds = np.vstack([seed_xy[keep], added.reshape(-1, 2)])
        flags = np.concatenate([np.zeros(int(keep.sum()), bool), np.ones(len(added), bool)])
        row_axis = np.zeros((len(seeds), 2))
        cut = (count_c > 1)[comp]
        row_axis[int(keep.sum()):][cut] = np.column_stack([np.cos(angle[c]), np.sin(angle[c])])[cut]
        h, w = value.shape
        seeds[:, 0] = np.clip(seeds[:, 0], 0, w - 1)
        seeds[:, 1] = np.clip(seeds[:, 1], 0, h - 1)
        return seeds, flags, row_axis, too_wide

    def _streak(self, elongation: np.ndarray, angle: np.ndarray, candidate: np.ndarray, spacing: float) -> tuple[float, float] | None:
        """The motion streak every LED shares (elongation in pixels, axis angle), measured from the LED-wide
        plateaus (``candidate``): the largest group of alike elongations (an isolated LED's streak; merged
        neighbours are longer), where it has enough members pointing the same way; None where the plateaus
        are round or unlike (no blur: rows of merged LEDs along the arms, highlights)."""
        cfg = self.config
        ix = np.flatnonzero(candidate & (elongation >= cfg.streak_min_spacings * spacing))
        if len(ix) < cfg.streak_min_plateaus:
            return None
        ix = ix[np.argsort(elongation[ix], kind="stable")]
        e = elongation[ix]
        members = np.searchsorted(e, cfg.streak_spread * e, side="right") - np.arange(len(e))
        first = int(np.argmax(members))
        group = ix[first:first + int(members[first])]
        turn = np.exp(2j * angle[group]).mean()
        # where LEDs are sharp, most plateaus are round: a few alike ones are rows of two merged LEDs along an arm
        round_ = int((candidate & (elongation < 0.5 * cfg.streak_min_spacings * spacing)).sum())
        if len(group) < max(cfg.streak_min_plateaus, round_ + 1) or abs(turn) < cfg.streak_coherence:
            return None
        return float(np.median(elongation[group])), 0.5 * float(np.angle(turn))

    def _on_bright_body(self, value: np.ndarray, seed_ix: np.ndarray, level: float, max_extent: float) -> np.ndarray:
        """Seeds on the rim of a clipped object much wider than an LED image (a body light, a white car):
        the opening leaves contrast along such a rim, but no LED is there."""
        if len(seed_ix) == 0:
            return np.zeros(0, bool)
        clipped = cv2.compare(value, level, cv2.CMP_GE)
        # the bulk: clipped pixels farther than the widest LED image from any unclipped one. The distance is at
        # most the one along the row, so a bulk pixel sits in a clipped run of 2 floor(max_extent) + 1 pixels:
        # without such a run (an erosion along rows, far cheaper than the transform) there is none
        run = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * int(max_extent) + 1, 1))
        if not cv2.erode(clipped, run).any():
            return np.zeros(len(seed_ix), bool)
        bulk = cv2.compare(cv2.distanceTransform(clipped, cv2.DIST_L2, 5), max_extent, cv2.CMP_GT)
        if not bulk.any():
            return np.zeros(len(seed_ix), bool)
        near_bulk = cv2.compare(cv2.distanceTransform(cv2.bitwise_not(bulk), cv2.DIST_L2, 5), max_extent + 1.5, cv2.CMP_LE)
        return near_bulk[seed_ix[:, 1], seed_ix[:, 0]] > 0

    def _chroma_seeds(
        self, chroma: np.ndarray, contrast_smooth: np.ndarray, seed_xy: np.ndarray, spacing: float, sigma: float, nb: int, threshold: float
    ) -> np.ndarray:
        """Seeds of coloured LEDs that are no brightness maximum: a red or blue LED between two clipped
        white neighbours is a saddle of brightness but a peak of colourfulness (max - min channel)."""
        if not chroma.any():
            return np.zeros((0, 2))
        smooth = cv2.GaussianBlur(chroma.astype(np.float32), (0, 0), sigma)
        local_max = cv2.dilate(smooth, cv2.getStructuringElement(cv2.MORPH_RECT, (nb, nb)))
        peaks = cv2.compare(smooth, local_max, cv2.CMP_GE) & cv2.compare(smooth, self.config.min_chroma, cv2.CMP_GE)
        xy = _points(peaks & _at_least(contrast_smooth, threshold))
        if len(xy) == 0:
            return np.zeros((0, 2))
        if len(seed_xy):
            d = _distances(xy, seed_xy).min(axis=1)
            xy = xy[d >= 0.6 * spacing]
        ix = np.rint(xy).astype(int)
        return xy[self._is_blob(smooth, ix)] if len(xy) else xy

    def _is_blob(self, smooth: np.ndarray, seed_ix: np.ndarray) -> np.ndarray:
        """Peaks curved in every direction (Hessian eigenvalues both clearly negative): rejects seeds on
        bright edges and lines, whose curvature along the ridge is nearly zero."""
        h, w = smooth.shape
        x = np.clip(seed_ix[:, 0], 1, w - 2)
        y = np.clip(seed_ix[:, 1], 1, h - 2)
        c = smooth[y, x]
        dxx = smooth[y, x + 1] + smooth[y, x - 1] - 2 * c
        dyy = smooth[y + 1, x] + smooth[y - 1, x] - 2 * c
        dxy = 0.25 * (smooth[y + 1, x + 1] + smooth[y - 1, x - 1] - smooth[y + 1, x - 1] - smooth[y - 1, x + 1])
        half_trace = 0.5 * (dxx + dyy)
        root = np.sqrt(np.maximum(0.25 * (dxx - dyy) ** 2 + dxy**2, 0.0))
        strong, weak = half_trace - root, half_trace + root
        return (strong < 0) & (weak <= self.config.min_blob_ratio * strong)

def _empty_points(template: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points about the array where no LED is: the LEDs turned about the centre by 30, 45 and 60 degrees (between
    the arms) and pushed outwards by 1.5 spacings (past the arms' ends: a road marking or a roof's edge that an arm
    happens to lie on goes on), those farther than a spacing from every LED; and which are past the ends."""
    norm = np.maximum(np.linalg.norm(template, axis=1, keepdims=True), 1e-9)
    points = [template * (1.0 + 1.5 * spacing / norm)]
    for turn in (30.0, 45.0, 60.0):
        c, s = math.cos(math.radians(turn)), math.sin(math.radians(turn))
        points.append(template @ np.array([[c, s], [-s, c]]))
    candidates = np.vstack(points)
    far = _distances(candidates, template).min(axis=1) > spacing
    beyond = np.arange(len(candidates)) < len(template)
    return candidates[far], beyond[far]


def _streaked_dark(
    fitted: np.ndarray, empty: np.ndarray, level: np.ndarray, beyond: np.ndarray, spacing: float, lengths: tuple[float, ...]
) -> float:
    """``_shape_placement``'s darkness of the empty points (``level``, clipped at 1; ``beyond``: past the arms' ends)
    under the motion streak that leaves them darkest: a streak of a given length and direction lights the points within
    half its length (plus half a spacing) along it and half a spacing across it of an LED; those are excused where they
    are lit (mean level 0.5 or more: the streak is seen), and at least 40 % of the points, some of either kind, must be
    left. No streak that qualifies: 1 (not dark)."""
    d = empty[:, None, :] - fitted[None, :, :]
    best = 1.0
    for angle in np.radians(np.arange(0.0, 180.0, 15.0)):
        ux, uy = math.cos(angle), math.sin(angle)
        along, across = np.abs(d[..., 0] * ux + d[..., 1] * uy), np.abs(d[..., 1] * ux - d[..., 0] * uy)
        for length in lengths:
            lit = ((along <= (0.5 * length + 0.5) * spacing) & (across <= 0.5 * spacing)).any(axis=1)
            left = ~lit
            if not lit.any() or level[lit].mean() < 0.5 or left.sum() < 0.4 * len(level) or not (left & beyond).any() or not (left & ~beyond).any():
                continue
            best = min(best, max(float(level[left & beyond].mean()), float(level[left & ~beyond].mean())))
    return best


def _on_disc(spots: list[Spot], fitted: np.ndarray, margin: float) -> int:
    """How many ``spots`` lie on the fitted array's disc (its LEDs' reach from their mean, plus ``margin``)."""
    if not spots:
        return 0
    centre = fitted.mean(axis=0)
    reach = float(np.linalg.norm(fitted - centre, axis=1).max()) + margin
    xy = np.array([[s.x, s.y] for s in spots])
    return int((np.linalg.norm(xy - centre, axis=1) <= reach).sum())


def _sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float image at ``points`` (..., 2) (x, y); zero outside it."""
    h, w = image.shape
    x, y = points[..., 0], points[..., 1]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    valid = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    flat = image.ravel()
    i = y0 * w + x0
    top = flat[i] * (1 - fx) + flat[i + 1] * fx
    bottom = flat[i + w] * (1 - fx) + flat[i + w + 1] * fx
    return np.where(valid, top * (1 - fy) + bottom * fy, 0.0)


_ARRAY_KERNELS: dict[tuple[bytes, int, tuple[float, ...]], list[np.ndarray]] = {}


def _array_kernels(template: np.ndarray, r: int, turns_deg: tuple[float, ...]) -> list[np.ndarray]:
    """Matched filters of the template's shape (LED offsets in pooled pixels) turned by each of ``turns_deg``:
    (2r + 1)^2, +1 on soft dots at the LEDs (a gaussian of 0.5 px, capped at 1), and on the array's disc (2 px
    beyond its farthest LED) farther than 1.3 px from every LED minus as much in all as the dots weigh. Cached by shape (the prior's shape is the
    same from frame to frame of a flight within rounding)."""
    key = (np.round(template, 1).tobytes(), r, turns_deg)
    kernels = _ARRAY_KERNELS.get(key)
    if kernels is None:
        if len(_ARRAY_KERNELS) > 64:
            _ARRAY_KERNELS.clear()
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1].astype(float)
        reach = float(np.linalg.norm(template, axis=1).max()) + 2.0
        kernels = []
        for turn in turns_deg:
            c, s = math.cos(math.radians(turn)), math.sin(math.radians(turn))
            leds = template @ np.array([[c, s], [-s, c]])
            d2 = (xx[..., None] - leds[:, 0]) ** 2 + (yy[..., None] - leds[:, 1]) ** 2
            dots = np.minimum(np.exp(-d2 / (2 * 0.5**2)).sum(axis=-1), 1.0)
            empty = (d2.min(axis=-1) > 1.3**2) & (xx**2 + yy**2 <= reach**2)
            kernels.append((dots - dots.sum() / max(int(empty.sum()), 1) * empty).astype(np.float32))
        _ARRAY_KERNELS[key] = kernels
    return kernels


def _image_edges(scale: SpotScale, x0: int, y0: int, x1: int, y1: int) -> tuple[bool, bool, bool, bool]:
    """Which sides (left, top, right, bottom) of the crop's window [x0, x1) x [y0, y1) are the image's edge."""
    if scale.image_bounds_px is None:
        return (False,) * 4
    bx0, by0, bx1, by1 = scale.image_bounds_px
    return (x0 <= bx0, y0 <= by0, x1 >= bx1, y1 >= by1)


def _shapes(mask: np.ndarray) -> tuple[np.ndarray, ...]:
    """Connected components (8-connected) of a mask and, per label, area, centroid and the principal axes of
    the second moments: (labels, area, mean x, mean y, width, length, axis angle); label 0 is the background."""
    # the labels alone: OpenCV's statistics cost ~5x the labelling, and the areas are the pixel counts below
    n, labels = cv2.connectedComponents(mask, connectivity=8)
    found = cv2.findNonZero(mask)  # row-major like np.nonzero, several times faster
    xs, ys = found.reshape(-1, 2).T if found is not None else (np.zeros(0, np.int32), np.zeros(0, np.int32))
    lab = labels[ys, xs]
    area = np.bincount(lab, minlength=n)
    count = np.maximum(area, 1).astype(float)
    mx, my = np.bincount(lab, xs, n) / count, np.bincount(lab, ys, n) / count
    cxx = np.bincount(lab, xs.astype(float) ** 2, n) / count - mx**2 + 1.0 / 12
    cyy = np.bincount(lab, ys.astype(float) ** 2, n) / count - my**2 + 1.0 / 12
    cxy = np.bincount(lab, xs.astype(float) * ys, n) / count - mx * my
    # closed form for 2x2
    half_trace = 0.5 * (cxx + cyy)
    root = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy**2, 0.0))
    width = np.sqrt(12 * np.maximum(half_trace - root, 0.0))
    length = np.sqrt(12 * np.maximum(half_trace + root, 0.0))
    angle = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    return labels, area, mx, my, width, length, angle


def _line_kernel(length: float, angle: float) -> np.ndarray:
    """A structuring element: a centred digital line of at most ``length`` pixels (odd) along ``angle`` (radians)."""
    n = max(1, int(length))
    n -= 1 - n % 2  # odd, so that it has a centre, and not longer than the streak
    kernel = np.zeros((n, n), np.uint8)
    c, half = (n - 1) / 2, (n - 1) / 2
    dx, dy = half * math.cos(angle), half * math.sin(angle)
    cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1)
    return kernel


def _at_least(image: np.ndarray, threshold: float) -> np.ndarray:
    """``image >= threshold`` of a float32 image as an OpenCV mask, the comparison exact as numpy's: OpenCV rounds
    the threshold to single precision, so it is given the smallest float32 not below it."""
    level = np.float32(threshold)
    if level < threshold:
        level = np.nextafter(level, np.float32(np.inf))
    return cv2.compare(image, float(level), cv2.CMP_GE)


def _median_rows(xy: np.ndarray) -> np.ndarray:
    """``np.median(xy, axis=0)`` of a non-empty array, the same values without its overhead (a few dozen points)."""
    ordered = np.sort(xy, axis=0)
    mid = len(ordered) // 2
    return ordered[mid] if len(ordered) % 2 else (ordered[mid - 1] + ordered[mid]) / 2


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Euclidean distances between two sets of 2-D points."""
    dx = a[:, 0, None] - b[:, 0]
    dy = a[:, 1, None] - b[:, 1]
    return np.sqrt(dx * dx + dy * dy)


def _affine_fit(src: np.ndarray, dst: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares affine map src -> dst in closed form (no LAPACK call: its thread wake-ups cost
    milliseconds on a busy machine). Returns the linear part and ``points`` mapped."""
    src_mean, dst_mean = src.mean(axis=0), dst.mean(axis=0)
    s, t = src - src_mean, dst - dst_mean
    sxx, sxy, syy = float((s[:, 0] * s[:, 0]).sum()), float((s[:, 0] * s[:, 1]).sum()), float((s[:, 1] * s[:, 1]).sum())
    det = sxx * syy - sxy * sxy
    if abs(det) < 1e-9:
        linear = np.eye(2)
    else:
        inverse = np.array([[syy, -sxy], [-sxy, sxx]]) / det
        linear = (t.T @ s) @ inverse
    return linear, (points - src_mean) @ linear.T + dst_mean


def _singular_values(m: np.ndarray) -> tuple[float, float]:
    """Smaller and larger singular value of a 2x2 matrix, in closed form."""
    e, f = 0.5 * (m[0, 0] + m[1, 1]), 0.5 * (m[0, 0] - m[1, 1])
    g, h = 0.5 * (m[1, 0] + m[0, 1]), 0.5 * (m[1, 0] - m[0, 1])
    q, r = math.hypot(e, h), math.hypot(f, g)
    return abs(q - r), q + r


def suppress_doubles(spots: list[Spot], min_distance_px: float) -> list[Spot]:
    """Of spots closer than ``min_distance_px`` (a plateau seed and a peak on one LED), keep the strongest."""
    if len(spots) < 2:
        return spots
    xy = np.array([[s.x, s.y] for s in spots])
    close = _distances(xy, xy) < min_distance_px
    order = np.argsort([-s.score for s in spots], kind="stable").tolist()
    # a few dozen spots: plain Python sets beat a numpy call per spot
    neighbours: list[set[int]] = [set() for _ in spots]
    for i, j in zip(*(axis.tolist() for axis in np.nonzero(close)), strict=True):
        neighbours[i].add(j)
    kept: set[int] = set()
    for i in order:
        if kept.isdisjoint(neighbours[i]):
            kept.add(i)
    return [s for i, s in enumerate(spots) if i in kept]


def gate_to_array(spots: list[Spot], radius_px: float) -> list[Spot]:
    """Keep the spots within ``radius_px`` of the densest cluster's centre (the array), drop far glints."""
    if len(spots) < 3:
        return spots
    xy = np.array([[s.x, s.y] for s in spots])
    d = _distances(xy, xy)
    counts = (d <= radius_px).sum(axis=1)
    best = int(np.argmax(counts))
    members = d[best] <= radius_px
    centre = _median_rows(xy[members])
    keep = _distances(xy, centre[None])[:, 0] <= radius_px
    return [s for s, k in zip(spots, keep, strict=True) if k]


class SegmenterDetector:
    """Adapts a MaskSegmenter to the SpotDetector interface (centroids and statistics from its masks)."""

    def __init__(self, segmenter: MaskSegmenter) -> None:
        self.segmenter = segmenter
        self.name = segmenter.name

    def detect(self, crop_bgr: np.ndarray, scale: SpotScale) -> list[Spot]:
        labels = np.asarray(self.segmenter.segment(crop_bgr, scale))
        if labels.shape != crop_bgr.shape[:2]:
            raise ValueError(f"segmenter {self.name} returned a {labels.shape} label image for a {crop_bgr.shape[:2]} crop")
        return spots_from_labels(labels.astype(np.int32), brightness(crop_bgr))


@dataclass
class _Registry:
    factories: dict[str, Callable[..., SpotDetector]] = field(default_factory=dict)


_REGISTRY = _Registry({"classical": ClassicalSpotDetector})


def register_detector(name: str, factory: Callable[..., SpotDetector]) -> None:
    """Make a detector selectable as ``RoiConfig(detector=name)``."""
    _REGISTRY.factories[name] = factory


def detector_names() -> list[str]:
    return sorted(_REGISTRY.factories)


def make_detector(name: str, **options: Any) -> SpotDetector:
    try:
        factory = _REGISTRY.factories[name]
    except KeyError:
        raise ValueError(f"unknown spot detector {name!r} (known: {', '.join(detector_names())})") from None
    return factory(**options)
