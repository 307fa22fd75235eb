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

from dataclasses import dataclass, field

import cv2
import numpy as np

from schemas.landing_platform import LandingProfile
from services.landing.profile import log_hu

OPENING_KERNEL = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
MAX_CAST = 10
NEUTRAL_CHROMA = 12


def ab_lookup_table(profile: LandingProfile) -> np.ndarray:
    """(65536,) uint8 indexed by (a8 << 8) | b8: 0 where no marker's Algorithm 1 test passes, else
    1 + the marker the colour is nearest to (Dc / Tl) among those whose tests pass."""
    a, b = np.meshgrid(np.arange(256) - 128.0, np.arange(256) - 128.0, indexing="ij")
    nearest = np.full((256, 256), np.inf)
    table = np.zeros((256, 256), np.uint8)
    for r, m in enumerate(profile.markers):
        da, db = np.abs(a - m.a), np.abs(b - m.b)
        dc = np.hypot(da, db)
        ok = (dc < m.threshold) & (da < m.threshold) & (db < m.threshold) & (dc / m.threshold < nearest)
        table[ok] = r + 1
        nearest[ok] = dc[ok] / m.threshold
    return table.ravel()


def cast_table(table: np.ndarray, cast: tuple[int, int]) -> np.ndarray:
    """The lookup table for a frame whose neutral is at ``cast``."""
    return table if cast == (0, 0) else np.roll(table.reshape(256, 256), cast, axis=(0, 1)).ravel()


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
    mask: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0), bool))
    """The region's pixels within its bounding box."""


@dataclass
class Segmentation:
    mask: np.ndarray
    """Foreground after opening (uint8 0/1)."""
    raw_pixels: int
    """Foreground pixels before opening."""
    regions: list[Region]
    raw: np.ndarray | None = None
    """Foreground before opening (uint8 0/1): where a larger level can look for markers."""
    cast: tuple[int, int] = (0, 0)
    """The neutral cast taken off (a*, b*)."""


def neutral_cast(lab: np.ndarray) -> tuple[int, int]:
    """Median (a*, b*) of the frame's near-grey, well-exposed pixels, clipped to +-MAX_CAST."""
    step = max(1, int(np.sqrt(lab.shape[0] * lab.shape[1] / 40000)))
    sub = lab[::step, ::step].reshape(-1, 3).astype(np.int16)
    a, b = sub[:, 1] - 128, sub[:, 2] - 128
    grey = (np.abs(a) < NEUTRAL_CHROMA) & (np.abs(b) < NEUTRAL_CHROMA) & (sub[:, 0] > 40) & (sub[:, 0] < 250)
    if grey.sum() < 0.05 * len(sub):
        return 0, 0
    return (int(np.clip(np.median(a[grey]), -MAX_CAST, MAX_CAST)), int(np.clip(np.median(b[grey]), -MAX_CAST, MAX_CAST)))


def segment(bgr: np.ndarray, profile: LandingProfile, table: np.ndarray, *, cast_correction: bool = True,
            max_regions: int = 400, cast: tuple[int, int] | None = None, origin: tuple[int, int] = (0, 0),
            table_shifted: bool = False) -> Segmentation:
    """Algorithm 1 for all markers, opening, 8-connected labelling and per-region features.

    ``cast`` given skips its estimation (a window of a frame takes the whole frame's cast); ``origin``
    is the crop's offset in the frame, added to the regions' centroids and boxes; ``table_shifted`` says
    the table already has the cast taken off (``cast_table``).
    """
    lab = cv2.cvtColor(bgr, cv2.COLOR_BGR2Lab)
    a8, b8 = lab[:, :, 1], lab[:, :, 2]
    if cast is None:
        cast = neutral_cast(lab) if cast_correction else (0, 0)
    if not table_shifted:
        table = cast_table(table, cast)
    # (b8 << 8) | a8 read in place: a* and b* are adjacent bytes of each Lab pixel (a little-endian uint16)
    ba = np.ndarray(a8.shape, "<u2", lab, offset=1, strides=(lab.strides[0], 3))
    classes = np.take(table.reshape(256, 256).T.ravel(), ba)
    raw = (classes != 0).view(np.uint8)
    raw_pixels = int(np.count_nonzero(raw))
    if raw_pixels == 0:
        return Segmentation(raw, 0, [], raw, cast)
    mask = cv2.morphologyEx(raw, cv2.MORPH_OPEN, OPENING_KERNEL)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= profile.min_region_px) + 1
    if len(keep) > max_regions:  # a pathological frame: keep the largest, the platform's markers are among them
        keep = keep[np.argsort(-stats[keep, cv2.CC_STAT_AREA])[:max_regions]]
    regions: list[Region] = []
    for i in keep:
        x, y, w, h, _ = stats[i]
        sub = labels[y:y + h, x:x + w] == i
        crop_classes = classes[y:y + h, x:x + w]
        present = crop_classes[sub]
        c_min, c_max = int(present.min()), int(present.max())
        if c_min == c_max:
            parts = [(sub, x, y)]
        else:  # a component of several colour classes: each class's 8-connected pieces are regions of their own
            parts = []
            for c in np.unique(present):
                piece = (sub & (crop_classes == c)).view(np.uint8)
                m, plabels, pstats, _ = cv2.connectedComponentsWithStats(piece, connectivity=8, ltype=cv2.CV_32S)
                for j in range(1, m):
                    px, py, pw, ph, parea = pstats[j]
                    if parea >= profile.min_region_px:
                        parts.append((plabels[py:py + ph, px:px + pw] == j, x + px, y + py))
        for part, px, py in parts:
            area = int(np.count_nonzero(part))
            if not profile.min_region_px <= area <= profile.max_region_px:
                continue
            ph, pw = part.shape
            regions.append(_region(part, px, py, a8[py:py + ph, px:px + pw], b8[py:py + ph, px:px + pw], cast, origin))
    return Segmentation(mask, raw_pixels, _drop_rims(regions), raw, cast)


MIN_SEED_PX = 4
"""Marker-colour specks of fewer lower-level pixels seed no window: a marker that can reach the region floor
(50 px) at the next level (at most 2.6 x the pixels) shows more, speckle of grass and noise fewer."""
WINDOW_TILE = 4
"""Windows are made of tiles of this many lower-level pixels a side, one tile of margin around a marker-colour
pixel (a marker's blurred rim and the opening's reach); tiles keep the box merging cheap."""
MAX_WINDOW_SHARE = 0.6
"""Windows covering more of the frame than this are replaced by the whole frame (one pass is cheaper)."""


def marker_windows(raw: np.ndarray, size: tuple[int, int]) -> list[tuple[int, int, int, int]] | None:
    """Disjoint boxes (x0, y0, x1, y1) of a larger level of ``size`` around a lower level's marker-colour
    pixels ``raw``, or None for the whole frame. A marker has colour pixels at the lower level when it
    has them at the larger one (the larger level only adds detail), so nothing outside the boxes can be one."""
    h0, w0 = raw.shape
    if np.count_nonzero(raw) > MAX_WINDOW_SHARE / 2 * raw.size:  # windows would cover the frame anyway
        return None
    n, labels, stats, _ = cv2.connectedComponentsWithStats(raw, connectivity=8, ltype=cv2.CV_32S)
    keep = np.zeros(n, np.uint8)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= MIN_SEED_PX
    t = WINDOW_TILE
    th, tw = -(-h0 // t), -(-w0 // t)
    padded = np.zeros((th * t, tw * t), np.uint8)
    padded[:h0, :w0] = keep[labels]
    tiles = cv2.dilate(padded.reshape(th, t, tw, t).max(axis=(1, 3)), np.ones((3, 3), np.uint8))
    if tiles.mean() > MAX_WINDOW_SHARE:
        return None
    _, _, stats, _ = cv2.connectedComponentsWithStats(tiles, connectivity=8, ltype=cv2.CV_32S)
    boxes = stats[1:, :4].astype(np.int64)
    boxes[:, 2:] += boxes[:, :2]
    merged = _merge_boxes(boxes, (th, tw))
    w, h = size
    sx, sy = t * w / w0, t * h / h0
    out = [(int(x0 * sx), int(y0 * sy), min(w, int(np.ceil(x1 * sx))), min(h, int(np.ceil(y1 * sy))))
           for x0, y0, x1, y1 in merged]
    if sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in out) > MAX_WINDOW_SHARE * w * h:
        return None
    return out


def _merge_boxes(boxes: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Merge overlapping boxes until none overlap (a region then lies in exactly one): the boxes are
    painted and the painted components' boxes taken, until that changes nothing."""
    canvas = np.zeros(shape, np.uint8)
    while len(boxes) > 1:
        canvas[:] = 0
        for x0, y0, x1, y1 in boxes:
            canvas[y0:y1, x0:x1] = 1
        n, _, stats, _ = cv2.connectedComponentsWithStats(canvas, connectivity=4, ltype=cv2.CV_32S)
        merged = stats[1:, :4].astype(np.int64)
        merged[:, 2:] += merged[:, :2]
        if len(merged) == len(boxes):
            return merged
        boxes = merged
    return boxes


def segment_windows(bgr: np.ndarray, windows: list[tuple[int, int, int, int]], profile: LandingProfile,
                    table: np.ndarray, cast: tuple[int, int], *, max_regions: int = 400) -> Segmentation:
    """``segment`` over disjoint windows of a frame with the frame's cast: the same regions as the whole
    frame where they lie inside the windows, for a fraction of the pixels."""
    h, w = bgr.shape[:2]
    raw = np.zeros((h, w), np.uint8)
    mask = np.zeros((h, w), np.uint8)
    regions: list[Region] = []
    raw_pixels = 0
    table = cast_table(table, cast)
    for x0, y0, x1, y1 in windows:
        seg = segment(bgr[y0:y1, x0:x1], profile, table, cast=cast, origin=(x0, y0), max_regions=max_regions,
                      table_shifted=True)
        raw[y0:y1, x0:x1] = seg.raw
        mask[y0:y1, x0:x1] = seg.mask
        raw_pixels += seg.raw_pixels
        regions.extend(seg.regions)
    if len(regions) > max_regions:
        regions = sorted(regions, key=lambda r: -r.area)[:max_regions]
    return Segmentation(mask, raw_pixels, _drop_rims(regions), raw, cast)



def _drop_rims(regions: list[Region]) -> list[Region]:
    """Drop a region whose centroid lies on the pixels of a larger one: the blurred rim of a marker, classed
    as another colour (e.g. M around LEB and RE), rings it and would lure EDSGA with a perfect position."""
    if len(regions) < 2:
        return regions
    c = np.array([r.centroid for r in regions])
    area = np.array([r.area for r in regions])
    box = np.array([r.bbox for r in regions], float)
    inside = ((c[:, None, 0] >= box[None, :, 0]) & (c[:, None, 0] < box[None, :, 2])
              & (c[:, None, 1] >= box[None, :, 1]) & (c[:, None, 1] < box[None, :, 3]) & (area[:, None] < area[None, :]))
    keep = []
    for i, r in enumerate(regions):
        on_other = False
        for j in np.flatnonzero(inside[i]):
            x0, y0 = regions[j].bbox[:2]
            if regions[j].mask[int(c[i, 1]) - y0, int(c[i, 0]) - x0]:
                on_other = True
                break
        if not on_other:
            keep.append(r)
    return keep


def _region(part: np.ndarray, x: int, y: int, a8: np.ndarray, b8: np.ndarray, cast: tuple[int, int],
            origin: tuple[int, int] = (0, 0)) -> Region:
    """Features of one region given as a boolean crop at (x, y) of a window at ``origin`` with the matching a*, b* crops."""
    x, y = x + origin[0], y + origin[1]
    part8 = part.view(np.uint8)
    mom = cv2.moments(part8, binaryImage=True)
    orient = 0.5 * np.degrees(np.arctan2(2 * mom["mu11"], mom["mu20"] - mom["mu02"]))
    h, w = part.shape
    return Region(
        area=float(mom["m00"]), centroid=(x + mom["m10"] / mom["m00"], y + mom["m01"] / mom["m00"]),
        orientation_deg=float(-orient), bbox=(int(x), int(y), int(x + w), int(y + h)),
        mean_a=cv2.mean(a8, part8)[0] - 128.0 - cast[0], mean_b=cv2.mean(b8, part8)[0] - 128.0 - cast[1],
        hu=log_hu(mom), mask=part,
    )
