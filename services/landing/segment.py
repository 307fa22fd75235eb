"""Feature extraction: CIELAB segmentation (Algorithm 1), opening, 8-connected regions and their features.

Algorithm 1 only looks at a* and b*, so the per-pixel test is a 256 x 256 lookup table over
OpenCV's 8-bit Lab (a* + 128, b* + 128): one table lookup per pixel, no per-pixel Python.

The markers' colour discs overlap (LE and REB; M with the washed-out fringes of LEB and RE), so a
pixel that passes the tests of several markers is given to the one it is nearest to (distance over
Tl). A connected component of the opened foreground that holds several such colour classes is split
into the 8-connected pieces of each class, so the blurred rim of a marker (or a grey sheet with a
magenta cast) does not merge into a marker's region.

M's target lies only 3.6 units outside its own radius from grey, so a white-balance cast of a few
a* units would turn a whole grey scene into M. With ``cast_correction`` the frame's neutral cast (the
median a*, b* of its low-chroma pixels, at most MAX_CAST) is taken off before the tests: the table
is shifted by it, which costs nothing per pixel.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np

from schemas.landing_platform import LandingPlatform, LandingProfile
from services.landing import kernels
from services.landing.profile import signed_log

OPENING_KERNEL = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
PAPER_CHROMA = 12
"""|a*|, |b*| (after the cast) below which a pixel that no marker takes may be the sheet's white paper."""
MAX_CAST = 10
NEUTRAL_CHROMA = 12


NEUTRAL_CLASS = 7
"""Table value of a near-neutral colour that no marker's test takes (the sheet's paper, in ``paper_counts``)."""


def ab_lookup_table(profile: LandingProfile, wash_min: float = 1.0) -> np.ndarray:
    """(65536,) uint8 indexed by (a8 << 8) | b8: 1 + the marker the colour is nearest to (Dc / Tl) among
    those whose Algorithm 1 tests pass; where none passes, NEUTRAL_CLASS within PAPER_CHROMA of grey, else 0.

    With ``wash_min`` < 1 the tests are those of ``admissible_colours`` per pixel: each marker's target slides
    towards neutral by the colour's chroma scale k on it (clipped to ``wash_min``..1), its radius with it (down to
    WASH_RADIUS_MIN of Tl), and a colour within MIN_CHROMA of grey is no marker's (``WASHED_PIXEL_MIN``)."""
    a, b = np.meshgrid(np.arange(256) - 128.0, np.arange(256) - 128.0, indexing="ij")
    nearest = np.full((256, 256), np.inf)
    table = np.zeros((256, 256), np.uint8)
    table[(np.abs(a) < PAPER_CHROMA) & (np.abs(b) < PAPER_CHROMA)] = NEUTRAL_CLASS
    chromatic = np.hypot(a, b) >= MIN_CHROMA if wash_min < 1 else True
    for r, m in enumerate(profile.markers):
        k = np.clip((a * m.a + b * m.b) / (m.a ** 2 + m.b ** 2), wash_min, 1.0)
        radius = m.threshold * np.maximum(k, WASH_RADIUS_MIN) if wash_min < 1 else np.full_like(a, m.threshold)
        da, db = np.abs(a - k * m.a), np.abs(b - k * m.b)
        dc = np.hypot(da, db)
        ok = (dc < radius) & (da < radius) & (db < radius) & (dc / radius < nearest) & chromatic
        table[ok] = r + 1
        nearest[ok] = dc[ok] / radius[ok]
    return table.ravel()


WASHED_PIXEL_MIN = 0.3
"""The least chroma scale of a pixel that the half-size level's table (``ab_lookup_table``) gives a marker.
Beyond the method: a marker a few pixels across is blurred into the white sheet, and glare (added white light)
or hard shadow takes its chroma too, so Algorithm 1's fixed discs lose its pixels; its hue stays. Dev seeds
150-159: 756 -> 770 of 813 recognised, most of them far (> 8 m) and steep views."""


def cast_table(table: np.ndarray, cast: tuple[int, int]) -> np.ndarray:
    """The lookup table for a frame whose neutral is at ``cast``."""
    return table if cast == (0, 0) else np.roll(table.reshape(256, 256), cast, axis=(0, 1)).ravel()


MIN_PAPER_SHARE = 0.25
"""A region is a candidate only where at least this share of its surroundings looks like the sheet's paper
(``Region.paper``; 0.5 where unreadable). Beyond the method: clutter in the markers' colours lies on the ground."""
WASH_MIN = 0.25
"""The least chroma scale ``admissible_colours`` admits: a region down to a quarter of its marker's chroma, on its hue."""
WASH_RADIUS_MIN = 0.35
MIN_CHROMA = 8.0
"""A region this close to neutral (after the cast) is no marker's, however washed out."""


def admissible_colours(ab: np.ndarray, paper: np.ndarray, profile: LandingProfile,
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 2 per region (rows of mean a*, b*) and marker against the washed-out targets: |da|, |db|, the
    radius Tl, and whether the region may be that marker (the three tests, paper around it, some chroma).

    A marker seen small (blurred into the white paper), in shade or under glare keeps its hue but loses
    chroma, so its target slides towards neutral by the region's chroma scale k (its projection on the target,
    clipped to WASH_MIN..1) and the radius shrinks with it (down to WASH_RADIUS_MIN of Tl), which keeps the
    method's hue tolerance. k = 1 (a region at or beyond its target's chroma) is the method's test unchanged.
    Compiled (``kernels.colour_tests``): recognition asks this of a few regions at a time, many times a frame."""
    targets, radii, norms = _colour_targets(tuple((m.a, m.b, m.threshold) for m in profile.markers))
    ab = np.ascontiguousarray(ab, dtype=np.float64)
    return kernels.colour_tests(ab, ab @ targets.T, norms, targets, radii, np.asarray(paper, np.float64),
                                WASH_MIN, WASH_RADIUS_MIN, MIN_CHROMA, MIN_PAPER_SHARE)


@functools.cache
def _colour_targets(markers: tuple[tuple[float, float, float], ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The markers' (a*, b*) targets, radii Tl and the targets' squared lengths (read-only arrays)."""
    targets = np.array([(a, b) for a, b, _ in markers])
    arrays = targets, np.array([t for _, _, t in markers]), (targets ** 2).sum(1)
    for v in arrays:
        v.flags.writeable = False
    return arrays


@dataclass
class Region:
    """A connected foreground region with the features the recogniser uses (level pixels)."""

    area: float
    centroid: tuple[float, float]
    orientation_deg: float
    bbox: tuple[int, int, int, int]
    """x0, y0, x1, y1 (exclusive)."""
    mean_a: float
    mean_b: float
    hu: np.ndarray
    paper: float = 0.5
    """Share of the pixels around the region that look like the white sheet (``paper_counts``); 0.5 unknown."""
    lightness: float = 0.0
    """Mean 8-bit L of the region's pixels."""


@dataclass
class Segmentation:
    shape: tuple[int, int]
    """The level's (height, width)."""
    raw_pixels: int
    """Foreground pixels before opening."""
    regions: list[Region]
    raw: np.ndarray | None = None
    """Foreground before opening (uint8 0/1; by the seed table where one was given): where a larger level can look
    for markers (None from windows)."""
    cast: tuple[int, int] = (0, 0)
    """The neutral cast taken off (a*, b*)."""
    lab: np.ndarray | None = field(default=None, repr=False)
    classes: np.ndarray | None = field(default=None, repr=False)
    """The frame's 8-bit Lab and table classes, kept where a finer level may need ``seeds``."""

    def seeds(self) -> np.ndarray | None:
        """Marker-colour specks that touch paper-like pixels (``paper_seeds``), where a finer level can look."""
        if self.lab is None or self.classes is None or self.raw is None:
            return None
        return paper_seeds(self.raw, self.lab, self.classes)


def neutral_cast(lab: np.ndarray) -> tuple[int, int]:
    """Median (a*, b*) of the frame's near-grey, well-exposed pixels, clipped to +-MAX_CAST."""
    step = max(1, int(np.sqrt(lab.shape[0] * lab.shape[1] / 40000)))
    hist_a, hist_b, sampled = kernels.grey_histograms(lab, step, NEUTRAL_CHROMA, 40, 250)
    n = int(hist_a.sum())
    if n < 0.05 * sampled:
        return 0, 0
    # medians of 8-bit values from their histograms
    cast = [int(np.searchsorted(np.cumsum(hist), (n + 1) // 2)) - 128 for hist in (hist_a, hist_b)]
    return int(np.clip(cast[0], -MAX_CAST, MAX_CAST)), int(np.clip(cast[1], -MAX_CAST, MAX_CAST))


@functools.cache
def lab_table() -> np.ndarray:
    """OpenCV's 8-bit BGR -> Lab (``cv2.COLOR_BGR2Lab``) of every colour, (2^24, 3) indexed by b << 16 | g << 8 | r:
    the conversion is per pixel, so a lookup (``bgr_to_lab``) gives its values to the bit, in a quarter to a half
    of the conversion's time here (the 48 MB table is built once per process: 0.2 s of CPU)."""
    every = np.empty((256, 256, 256, 3), np.uint8)
    ramp = np.arange(256, dtype=np.uint8)
    every[..., 0], every[..., 1], every[..., 2] = ramp[:, None, None], ramp[None, :, None], ramp[None, None, :]
    table = cv2.cvtColor(every.reshape(4096, 4096, 3), cv2.COLOR_BGR2Lab).reshape(-1, 3)
    table.flags.writeable = False
    return table


def bgr_to_lab(bgr: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``cv2.cvtColor(bgr, cv2.COLOR_BGR2Lab)`` of an 8-bit BGR image (into ``out`` when given) by ``lab_table``."""
    if out is None:
        out = np.empty(bgr.shape, np.uint8)
    kernels.lab_lookup(bgr, lab_table(), out)
    return out


def segment(bgr: np.ndarray, profile: LandingProfile, table: np.ndarray, *, cast_correction: bool = True,
            cast: tuple[int, int] | None = None, **options) -> Segmentation:
    """Algorithm 1 for all markers, opening, 8-connected labelling and per-region features of a BGR image
    (``segment_lab``); ``cast`` given skips its estimation."""
    lab = bgr_to_lab(bgr)
    if cast is None:
        cast = neutral_cast(lab) if cast_correction else (0, 0)
    return segment_lab(lab, profile, table, cast, **options)


def segment_lab(lab: np.ndarray, profile: LandingProfile, table: np.ndarray, cast: tuple[int, int], *,
                max_regions: int = 3000, min_area: int | None = None, seeds: bool = False,
                candidates_only: bool = False, opening: bool = True, seed_table: np.ndarray | None = None,
                ) -> Segmentation:
    """``segment`` of an 8-bit Lab image with its cast. ``min_area`` replaces the profile's region floor (a
    level finer than the method's keeps the floor's size in the method's pixels); ``seeds`` keeps what
    ``Segmentation.seeds`` needs, classed by ``seed_table`` when given (a washed ``ab_lookup_table``: a finer
    level with that table looks where it finds colour); ``candidates_only`` drops regions that no marker's colour
    test admits or that lack paper around them (``admissible_colours``) before their moments are computed.
    ``opening=False`` labels the foreground unopened: at the half-size level, where the region floor is 12 px,
    the 3 x 3 opening deletes the bars and the nose of far and steep views (2-3 px across) and the paper ring
    test, the floor and the class-pure split already drop the specks it is there for."""
    # clipped pixels lost the cast with their clipped channels (overexposed white paper reads (0, 0)) and are
    # classed as they are: taking the cast off would move the paper onto a marker's disc (M's comes within 4
    # units of grey)
    clip_l = PAPER_CLIPPED if cast != (0, 0) else 256
    classes, raw, raw_pixels = kernels.classify(lab, cast_table(table, cast), table, clip_l, NEUTRAL_CLASS - 1)
    if raw_pixels == 0:
        return Segmentation(lab.shape[:2], 0, [], raw, cast)
    floor = profile.min_region_px if min_area is None else min_area
    mask = cv2.morphologyEx(raw, cv2.MORPH_OPEN, OPENING_KERNEL) if opening else raw
    regions = _regions(_class_pure_labels(mask, classes, lab, floor), lab, raw, classes, cast, profile.max_region_px,
                       profile if candidates_only else None)
    if len(regions) > max_regions:  # a pathological frame: keep the largest, the platform's markers are among them
        regions = sorted(regions, key=lambda r: -r.area)[:max_regions]
    if seeds and seed_table is not None:
        classes, raw, _ = kernels.classify(lab, cast_table(seed_table, cast), seed_table, clip_l, NEUTRAL_CLASS - 1)
    return Segmentation(lab.shape[:2], raw_pixels, regions, raw, cast, lab if seeds else None, classes if seeds else None)


def paper_seeds(raw: np.ndarray, lab: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """The marker-colour specks of at least MIN_SEED_PX pixels with at least one paper-like pixel around them
    (or none readable), as a uint8 mask: a marker too small for this level still shows a speck on the sheet,
    while most colour specks of vegetation and clutter lie on the ground."""
    n, labels = cv2.connectedComponents(raw, connectivity=8, ltype=cv2.CV_32S)
    counts, box, sums = kernels.label_stats(labels, classes, lab, n)
    area = counts.sum(axis=1)
    wanted = area >= MIN_SEED_PX
    mean_l = sums[:, 2] / np.maximum(area, 1)
    ids = np.flatnonzero(wanted[1:]) + 1
    paper, ring = paper_counts(labels, raw, lab, classes, mean_l, ids, box[ids])
    keep = wanted & ((paper >= SEED_PAPER_SHARE * ring) | (ring == 0))
    keep[0] = False
    return kernels.lookup(keep.view(np.uint8), labels)


class Labels(NamedTuple):
    """Class-pure labels (``_class_pure_labels``) and the features' sums of those of at least the floor."""

    image: np.ndarray
    """int32, 0 background."""
    n: int
    ids: np.ndarray
    boxes: np.ndarray
    """(len(ids), 4) x, y, w, h."""
    area: np.ndarray
    sums: np.ndarray
    """(len(ids), kernels.SUMS) sums of x, y, L, a, b."""


def _class_pure_labels(mask: np.ndarray, classes: np.ndarray, lab: np.ndarray, floor: int) -> Labels:
    """8-connected labels of the opened foreground where each label holds one colour class: a component
    of several classes is split into each class's 8-connected pieces, numbered after the components."""
    n, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    counts, box, sums = kernels.label_stats(labels, classes, lab, n)
    area = counts.sum(axis=1)
    big = np.flatnonzero(area[1:] >= floor) + 1
    n_classes = np.count_nonzero(counts[big, 1:], axis=1)
    pure, mixed = big[n_classes == 1], big[n_classes > 1]
    boxes = box[pure]
    boxes[:, 2:] -= boxes[:, :2]
    if not len(mixed):
        return Labels(labels, n, pure, boxes, area[pure], sums[pure])
    piece_area, piece_box, piece_sums = kernels.split_mixed(labels, classes, lab, mixed, counts, box, n)
    pieces = np.flatnonzero(piece_area >= floor)
    return Labels(labels, n + len(piece_area), np.concatenate([pure, pieces + n]),
                  np.concatenate([boxes, piece_box[pieces]]), np.concatenate([area[pure], piece_area[pieces]]),
                  np.concatenate([sums[pure], piece_sums[pieces]]))


def _regions(pure: Labels, lab: np.ndarray, raw: np.ndarray, classes: np.ndarray, cast: tuple[int, int], ceiling: int,
             candidates: LandingProfile | None = None) -> list[Region]:
    """Features of the regions ``pure.ids`` from pixel sums per label, no
    per-region image work: area, centroid, orientation, mean a*, b*, log-Hu moments (those of ``cv2.moments``
    of its mask), paper share. With a profile as ``candidates``, only the regions that its colour tests admit.

    A region whose centroid lies on another region's pixel is one marker with it: a blurred or washed-out
    marker's rim is classed as another colour (M around LEB and RE, REB around LE) and rings its core (or a
    small core sits in a large washed ring). The two are merged: pixels together, the colour of the more
    chromatic part (the marker's own ink)."""
    labels, n, ids, boxes = pure.image, pure.n, pure.ids, pure.boxes
    if not len(ids):
        return []
    wanted = np.zeros(n, bool)
    wanted[ids] = True
    area0 = np.zeros(n)
    area0[ids] = pure.area
    sums = np.zeros((n, kernels.SUMS))
    sums[ids] = pure.sums
    safe = np.maximum(area0, 1)
    cx0, cy0 = sums[:, 0] / safe, sums[:, 1] / safe
    mean_a = sums[:, 3] / safe - 128.0 - cast[0]
    mean_b = sums[:, 4] / safe - 128.0 - cast[1]
    l_sum0 = sums[:, 2]
    box = np.zeros((n, 4), np.int64)  # x0, y0, x1, y1
    box[ids, :2], box[ids, 2:] = boxes[:, :2], boxes[:, :2] + boxes[:, 2:]
    paper_n, ring_n = paper_counts(labels, raw, lab, classes, l_sum0 / safe, ids, box[ids])
    h, w = labels.shape
    on = labels[np.clip(cy0[ids].astype(int), 0, h - 1), np.clip(cx0[ids].astype(int), 0, w - 1)]
    host = np.arange(n)
    merged = wanted[on] & (on != ids) & (area0[ids] <= MERGE_AREA_RATIO * area0[on])
    host[ids[merged]] = on[merged]
    host = host[host]
    colour_of = np.arange(n)  # the label whose mean colour a host takes
    for i in ids[merged]:
        j = int(host[i])
        if j == i:
            continue
        if np.hypot(mean_a[i], mean_b[i]) > np.hypot(mean_a[colour_of[j]], mean_b[colour_of[j]]):
            colour_of[j] = i
        box[j, :2] = np.minimum(box[i, :2], box[j, :2])
        box[j, 2:] = np.maximum(box[i, 2:], box[j, 2:])
    area = np.bincount(host, area0, n)
    paper_n, ring_n = np.bincount(host, paper_n, n), np.bincount(host, ring_n, n)
    paper = np.where(ring_n > 0, paper_n / np.maximum(ring_n, 1), 0.5)
    final = ids[(host[ids] == ids) & (area[ids] <= ceiling)]
    if candidates is not None and len(final):
        ab = np.column_stack([mean_a[colour_of[final]], mean_b[colour_of[final]]])
        final = final[admissible_colours(ab, paper[final], candidates)[3].any(axis=1)]
    # the moments of the final regions only: most regions of a cluttered frame are no marker's colour
    safe = np.maximum(area, 1)
    moments = kernels.central_moments(labels, wanted, host, final, box[final], safe)
    cx, cy = moments[:, 0], moments[:, 1]
    mu = dict(zip(((2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3)), moments[:, 2:].T, strict=True))
    hu = _log_hu(area, mu)
    orient = -0.5 * np.degrees(np.arctan2(2 * mu[1, 1], mu[2, 0] - mu[0, 2]))
    lightness = np.bincount(host, l_sum0, n) / safe
    return [
        Region(area=float(area[i]), centroid=(float(cx[i]), float(cy[i])), orientation_deg=float(orient[i]), bbox=tuple(b),
               mean_a=float(mean_a[colour_of[i]]), mean_b=float(mean_b[colour_of[i]]), hu=hu[i], paper=float(paper[i]),
               lightness=float(lightness[i]))
        for i, b in zip(final.tolist(), box[final].tolist(), strict=True)
    ]


MERGE_AREA_RATIO = 4.0
"""A ring merges into the region under its centroid only up to this many times that region's area (a large
ground region around the sheet can have its centroid on a marker)."""
PAPER_RING = 5
PAPER_GAP = 1
"""The ring around a region that ``paper_counts`` reads: pixels within (PAPER_RING - 1) / 2 px of the region but
farther than (PAPER_GAP - 1) / 2 px from any marker-colour pixel (its blurred rim is neither marker nor paper)."""
_RING_KERNEL = cv2.getStructuringElement(cv2.MORPH_RECT, (PAPER_RING, PAPER_RING))
_GAP_KERNEL = cv2.getStructuringElement(cv2.MORPH_RECT, (PAPER_GAP, PAPER_GAP))
PAPER_BRIGHTER = 12
PAPER_CLIPPED = 245
"""8-bit L from which a neutral pixel is paper whatever it surrounds: overexposed, the sheet and its light
markers (LE, REB) all clip near white."""
"""8-bit L units (about 5 L*) by which paper outshines the region it surrounds."""


def paper_counts(labels: np.ndarray, raw: np.ndarray, lab: np.ndarray, classes: np.ndarray, mean_l: np.ndarray,
                 ids: np.ndarray | None = None, boxes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per label, how many pixels of its surrounding ring look like the platform's white sheet (near-neutral,
    NEUTRAL_CLASS after the cast, and brighter than the region itself), and how many the ring has. Every
    marker is printed on the sheet with paper around it, lit as the marker is, so this holds in any light;
    clutter on the ground rarely has it. With ``ids`` and their ``boxes`` (x0, y0, x1, y1), the counts of those
    labels (the others' may be 0), read in their boxes only where these cover little of the image."""
    rim = raw if PAPER_GAP == 1 else cv2.dilate(raw, _GAP_KERNEL)
    args = (lab, classes, mean_l, NEUTRAL_CLASS, float(PAPER_BRIGHTER), PAPER_CLIPPED)
    if ids is not None and boxes is not None:
        reach = (PAPER_RING - 1) // 2
        grown = (boxes[:, 2] - boxes[:, 0] + 2 * reach) * (boxes[:, 3] - boxes[:, 1] + 2 * reach)
        if grown.sum() <= BOX_RING_SHARE * labels.size:
            return kernels.ring_counts_in_boxes(labels, ids, boxes, reach, rim, *args)
    near = cv2.dilate(labels.astype(np.uint16 if len(mean_l) <= 1 << 16 else np.float32), _RING_KERNEL)
    return kernels.ring_counts(near, rim, *args)


BOX_RING_SHARE = 0.15
"""``paper_counts`` reads the labels' grown boxes (a 5 x 5 maximum per pixel off the rim) where these cover up to
this share of the image, else dilates the whole label image once."""


def _log_hu(m00: np.ndarray, mu: dict[tuple[int, int], np.ndarray]) -> np.ndarray:
    """(n, 7) Hu moments from central moments, scaled as ``log_hu``."""
    safe = np.maximum(m00, 1)
    eta = {pq: v / safe ** (1 + (pq[0] + pq[1]) / 2) for pq, v in mu.items()}
    n20, n11, n02 = eta[2, 0], eta[1, 1], eta[0, 2]
    n30, n21, n12, n03 = eta[3, 0], eta[2, 1], eta[1, 2], eta[0, 3]
    a, b = n30 + n12, n21 + n03
    h = np.stack([
        n20 + n02,
        (n20 - n02) ** 2 + 4 * n11 ** 2,
        (n30 - 3 * n12) ** 2 + (3 * n21 - n03) ** 2,
        a ** 2 + b ** 2,
        (n30 - 3 * n12) * a * (a ** 2 - 3 * b ** 2) + (3 * n21 - n03) * b * (3 * a ** 2 - b ** 2),
        (n20 - n02) * (a ** 2 - b ** 2) + 4 * n11 * a * b,
        (3 * n21 - n03) * a * (a ** 2 - 3 * b ** 2) - (n30 - 3 * n12) * b * (3 * a ** 2 - b ** 2),
    ], axis=1)
    return signed_log(h)


MIN_SEED_PX = 2
SEED_PAPER_SHARE = 0.25
"""Marker-colour specks of fewer lower-level pixels seed no window: a marker that can reach the region floor
at the finer level (a quarter of it here) shows more."""
WINDOW_TILE = 4
"""Windows are made of tiles of this many lower-level pixels a side, one tile of margin around a marker-colour
pixel (a marker's blurred rim and the opening's reach); tiles keep the box merging cheap."""
MAX_WINDOW_SHARE = 0.6
"""Windows covering more of the frame than this are replaced by the whole frame (one pass is cheaper)."""


def marker_windows(seeds: np.ndarray, size: tuple[int, int]) -> list[tuple[int, int, int, int]] | None:
    """Disjoint boxes (x0, y0, x1, y1) of a larger level of ``size`` around a lower level's seed pixels
    (``paper_seeds``), or None for the whole frame. A marker has colour pixels at the lower level when it
    has them at the larger one (the larger level only adds detail), so nothing outside the boxes can be one."""
    h0, w0 = seeds.shape
    if np.count_nonzero(seeds) > MAX_WINDOW_SHARE / 2 * seeds.size:  # windows would cover the frame anyway
        return None
    t = WINDOW_TILE
    th, tw = -(-h0 // t), -(-w0 // t)
    padded = np.zeros((th * t, tw * t), np.uint8)
    padded[:h0, :w0] = seeds
    # each tile's maximum: a t x t dilation anchored at its corner, read at the tile corners
    corners = cv2.dilate(padded, np.ones((t, t), np.uint8), anchor=(0, 0))[::t, ::t]
    tiles = cv2.dilate(np.ascontiguousarray(corners), np.ones((3, 3), np.uint8))
    if tiles.mean() > MAX_WINDOW_SHARE:
        return None
    _, _, stats, _ = cv2.connectedComponentsWithStats(tiles, connectivity=8, ltype=cv2.CV_32S)
    boxes = stats[1:, :4].astype(np.int64)
    boxes[:, 2:] += boxes[:, :2]
    merged = _merge_boxes(boxes, (th, tw))
    w, h = size
    sx, sy = t * w / w0, t * h / h0
    scaled = np.column_stack([merged[:, 0] * sx, merged[:, 1] * sy, np.ceil(merged[:, 2] * sx), np.ceil(merged[:, 3] * sy)])
    out = np.minimum(scaled.astype(np.int64), [w, h, w, h])  # truncated as int() truncates
    if ((out[:, 2] - out[:, 0]) * (out[:, 3] - out[:, 1])).sum() > MAX_WINDOW_SHARE * w * h:
        return None
    return [tuple(b) for b in out.tolist()]


def _merge_boxes(boxes: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Merge overlapping boxes until none overlap (a region then lies in exactly one): the boxes of the
    4-connected components of the painted boxes (boxes that overlap or share an edge), in the order OpenCV
    labels those (by first pixel in raster order), until that changes nothing."""
    while len(boxes) > 1:
        x0, y0, x1, y1 = (boxes[:, k] for k in range(4))
        component = kernels.touching_groups(np.ascontiguousarray(boxes, np.int64))
        n = int(component.max()) + 1
        order = np.argsort(component, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(component[order]) != 0])
        merged = np.stack([np.minimum.reduceat(x0[order], starts), np.minimum.reduceat(y0[order], starts),
                           np.maximum.reduceat(x1[order], starts), np.maximum.reduceat(y1[order], starts)], axis=1)
        first_pixel = np.minimum.reduceat((y0 * shape[1] + x0)[order], starts)
        merged = merged[np.argsort(first_pixel)]
        if n == len(boxes):
            return merged
        boxes = merged
    return boxes


class Pixels:
    """A level's BGR pixels read by box or by point: a decoded image."""

    def __init__(self, bgr: np.ndarray) -> None:
        self.bgr = bgr
        self.shape: tuple[int, int] = bgr.shape[:2]

    def crop(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        return self.bgr[y0:y1, x0:x1]

    def at(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """(n, 1, 3) BGR of the pixels (xs, ys)."""
        return self.bgr[ys, xs].reshape(-1, 1, 3)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(k, 1, 3) BGR of those of the (n, 2) integer points (x, y) that lie in the level, in their order."""
        return kernels.gather_inside(points, self.bgr)

    def lab(self, x0: int, y0: int, x1: int, y1: int, out: np.ndarray) -> None:
        """The box's 8-bit Lab (``cv2.COLOR_BGR2Lab`` of ``crop``) into ``out``."""
        bgr_to_lab(self.crop(x0, y0, x1, y1), out)


class Ycc420Pixels(Pixels):
    """The native pixels of a 4:2:0 JPEG from its stored planes (``jpeg_ycc420_planes``), converted to BGR
    only where read: chroma upsampled bilinearly with centred siting (libjpeg's fancy upsampling, within a
    unit of a full decode), so a window costs its own pixels, not a full-frame colour conversion."""

    def __init__(self, y: np.ndarray, cb: np.ndarray, cr: np.ndarray) -> None:
        self.y, self.cb, self.cr = y, cb, cr
        self.shape = y.shape

    def crop(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        ch, cw = self.cb.shape
        # one chroma sample of margin keeps the box's interpolation equal to a whole-plane upsampling's
        cx0, cy0 = max(0, x0 // 2 - 1), max(0, y0 // 2 - 1)
        cx1, cy1 = min(cw, -(-x1 // 2) + 1), min(ch, -(-y1 // 2) + 1)
        ox, oy = x0 - 2 * cx0, y0 - 2 * cy0
        size = (2 * (cx1 - cx0), 2 * (cy1 - cy0))
        up = [cv2.resize(p[cy0:cy1, cx0:cx1], size, interpolation=cv2.INTER_LINEAR)[oy:oy + y1 - y0, ox:ox + x1 - x0]
              for p in (self.cr, self.cb)]
        return cv2.cvtColor(cv2.merge([self.y[y0:y1, x0:x1], *up]), cv2.COLOR_YCrCb2BGR)

    def at(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        ycc = np.stack([self.y[ys, xs], self.cr[ys // 2, xs // 2], self.cb[ys // 2, xs // 2]], axis=-1)
        return cv2.cvtColor(ycc.reshape(-1, 1, 3), cv2.COLOR_YCrCb2BGR)

    def inside(self, points: np.ndarray) -> np.ndarray:
        h, w = self.shape
        xs, ys = points[:, 0], points[:, 1]
        keep = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        return self.at(xs[keep], ys[keep])

    def bgr_whole(self) -> np.ndarray:
        return self.crop(0, 0, self.shape[1], self.shape[0])

    def bgr_half(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The image at the chroma's resolution (what libjpeg's 1/2 decode gives): the stored chroma with the
        luma averaged 2 x 2; and, where the luma is twice the chroma's size and that halves exactly, at a quarter
        (``cv2.resize`` INTER_AREA of it), else None. OpenCV's vectorised calls: 2.6 ms at 2560 x 1944 against
        3.6 ms for one compiled pass."""
        (h, w), (ch, cw) = self.y.shape, self.cb.shape
        y = cv2.resize(self.y, (cw, ch), interpolation=cv2.INTER_AREA)
        half = cv2.cvtColor(cv2.merge([y, self.cr, self.cb]), cv2.COLOR_YCrCb2BGR)
        if (h, w) != (2 * ch, 2 * cw) or ch % 2 or cw % 2:
            return half, None
        return half, cv2.resize(half, (cw // 2, ch // 2), interpolation=cv2.INTER_AREA)


WINDOW_GAP = 8
"""Zero pixels between windows in ``segment_windows``'s mosaic: more than the opening's and the paper ring's
reach, so no region or ring crosses from one window to another."""


def segment_windows(pixels: Pixels | np.ndarray, windows: list[tuple[int, int, int, int]], profile: LandingProfile,
                    table: np.ndarray, cast: tuple[int, int], **options) -> Segmentation:
    """``segment`` over disjoint windows (x0, y0, x1, y1) of a level with the frame's cast: the same regions
    as the whole frame where they lie inside the windows, the rest of the frame counting as no marker
    colour. The windows are packed side by side, WINDOW_GAP apart, into one mosaic that is labelled once, so
    the work is the windows' own pixels (two far-apart windows cost no more than their area)."""
    if isinstance(pixels, np.ndarray):
        pixels = Pixels(pixels)
    if not windows:
        return Segmentation(pixels.shape, 0, [], None, cast)
    g = WINDOW_GAP
    sizes = np.array([(x1 - x0, y1 - y0) for x0, y0, x1, y1 in windows])
    row_width = max(int(sizes[:, 0].max()), int(np.sqrt((sizes + g).prod(axis=1).sum()) * 1.3))
    places: list[tuple[int, int]] = []  # shelf packing, tallest first
    x = y = shelf = 0
    order = np.argsort(-sizes[:, 1], kind="stable")
    for i in order:
        w, h = sizes[i]
        if x + w > row_width:
            x, y, shelf = 0, y + shelf + g, 0
        places.append((x + g, y + g))
        x, shelf = x + w + g, max(shelf, int(h))
    mosaic = np.zeros((y + shelf + 2 * g, row_width + 2 * g, 3), np.uint8)
    offset = np.zeros((len(windows), 2), np.int64)
    for i, (mx, my) in zip(order, places, strict=True):
        x0, y0, x1, y1 = windows[i]
        pixels.lab(x0, y0, x1, y1, mosaic[my:my + y1 - y0, mx:mx + x1 - x0])
        offset[i] = (x0 - mx, y0 - my)
    seg = segment_lab(mosaic, profile, table, cast, **options)
    if seg.regions:
        # the window whose mosaic place holds the region's box corner
        starts = np.array(places)
        ends = starts + sizes[order]
        corner = np.array([r.bbox[:2] for r in seg.regions])[:, None, :]
        inside = ((starts[None] <= corner) & (ends[None] > corner)).all(axis=2)
        for r, (dx, dy) in zip(seg.regions, offset[order[inside.argmax(axis=1)]].tolist(), strict=True):
            r.centroid = (r.centroid[0] + dx, r.centroid[1] + dy)
            r.bbox = (r.bbox[0] + dx, r.bbox[1] + dy, r.bbox[2] + dx, r.bbox[3] + dy)
    return Segmentation(pixels.shape, seg.raw_pixels, seg.regions, None, cast)


SHEET_GRID_MM = 30.0
SHEET_MARGIN_MM = 10.0
"""``SheetCheck`` samples the sheet on this grid, away from the markers by this margin (blur, misfit)."""


def sheet_points(platform: LandingPlatform) -> np.ndarray:
    """Points of the bare paper of the sheet, in zenithal image axes (mm, y down)."""
    half_w, half_h = platform.sheet_mm[0] / 2, platform.sheet_mm[1] / 2
    xs = np.arange(-half_w + SHEET_GRID_MM / 2, half_w, SHEET_GRID_MM)
    ys = np.arange(-half_h + SHEET_GRID_MM / 2, half_h, SHEET_GRID_MM)
    pts = np.array([(x, y) for y in ys for x in xs])
    clear = np.ones(len(pts), bool)
    for m in platform.markers:
        contour = m.polygon().astype(np.float32).reshape(-1, 1, 2)
        clear &= np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) < -SHEET_MARGIN_MM for x, y in pts])
    return pts[clear] * np.array([1.0, -1.0])


class SheetCheck:
    """Whether the paper of a hypothesised sheet is there: the bare-paper points of the design, taken into the
    level's image by a group's affine view, should mostly be near-neutral (after the cast) and brighter than
    the group's markers. Shadow and glare keep paper neutral; clutter groups put the points on the ground."""

    def __init__(self, image: Pixels | np.ndarray, cast: tuple[int, int], points: np.ndarray) -> None:
        self.pixels = Pixels(image) if isinstance(image, np.ndarray) else image
        self.cast, self.points = cast, points

    def share(self, lin: np.ndarray, shift: np.ndarray, lightness: float) -> float | None:
        """Share of the in-view points that look like paper; None when fewer than MIN_SHEET_POINTS are in view."""
        bgr = self.pixels.inside(np.rint(self.points @ lin.T + shift).astype(np.int64))
        if len(bgr) < MIN_SHEET_POINTS:
            return None
        paper = kernels.paper_points(bgr_to_lab(bgr), self.cast[0], self.cast[1], PAPER_CHROMA,
                                     lightness + sheet_margin(lightness), PAPER_CLIPPED)
        return paper / len(bgr)


MIN_SHEET_POINTS = 8
SHEET_BRIGHTER = 25
"""8-bit L units (about 10 L*) by which the paper outshines the median of a group's markers (the lightest,
LE and REB, print at L* 80-82 against the paper's 95-100), in full light."""
SHEET_MARGIN_SCALE = 0.1
SHEET_MARGIN_OFFSET = 40.8
"""``sheet_margin``'s proportional form: 0.1 (L + 40.8) is SHEET_BRIGHTER at the lightest markers' 8-bit L (209)."""
SHEET_MARGIN_MIN = 18
"""The least margin, whatever the markers' lightness: dark ground under dark clutter (8-bit L 30-60) is no sheet
(at 12 a tuning negative's clutter group in shadow, fp_neg 188/00069, passed)."""


def sheet_margin(lightness: float) -> float:
    """How much lighter (8-bit L) than a group's markers the sheet's paper must be. Light falling on sheet and markers
    alike scales both reflectances by one factor, so the paper keeps its luminance ratio to the markers; L* is a
    cube root of luminance (plus 16), so a fixed ratio is a fixed share of L* + 16: in shade (an eighth of the
    light) the paper is about 13 units over the lightest markers, not 25. Between SHEET_MARGIN_MIN and SHEET_BRIGHTER."""
    return min(SHEET_BRIGHTER, max(SHEET_MARGIN_MIN, SHEET_MARGIN_SCALE * (lightness + SHEET_MARGIN_OFFSET)))
