"""Verification of a recognised group against the printed platform (beyond the method).

The method's relations are ratios between centroids and areas: four specks of print-like colours whose
centroids fit an affine view of the face pass them, and so do the sheet, colour and paper checks of
``recognize`` when the specks lie on light ground (a white tarp, pale concrete, a car roof). The printed
platform is more than six centroids: an A3 sheet with a straight border against the ground, and markers of
known shapes at known places. The group's view (design -> native image, from the markers found) predicts
both, and the native pixels there are read:

- the border: going outward across the sheet's predicted outline, paper gives way to darker or coloured
  ground in a step (looked for within a few centimetres of the outline: the view's misfit); light ground
  around print-coloured specks has no such step along most of the outline;
- the markers' shapes: the core of each found marker (its polygon shrunk by half towards its centroid)
  should carry that marker's colour; a clutter speck whose centroid fits has the wrong shape, size or
  orientation, so most of the predicted core lies off it;
- the platform's visibility: three markers with half of their whole polygon in their colour and bare paper
  around them (``Verification.covered``): a patch of one colour lying over the sheet (an occluder, or ground seen
  through, that a marker's colour test admits) fills a hidden marker's polygon, but its paper ring too.

Each cue is a share of the points in view; ``evidence_factor`` turns them into one number in 0..1 (the
product of one linear ramp per cue: 1 at full agreement, falling to the cue's floor), and a recognised group
is kept where it reaches the profile's ``SheetVerification.min_factor``. The affine view of the markers is
tried first; where it fails, their homography (a near, steep view's perspective moves the outline by
centimetres) and, for five or six markers, the views of all but one (glare or an occluder cuts a marker's
region and moves its centroid), and the best factor counts.

Also measured on the dev sets and left out: the share of paper-like bare-sheet points (the recogniser's
``SheetCheck`` reads it already; shadows and occluders push true sheets as low as clutter on light ground) and
bare paper at a missing marker's place (glare washes a true marker out to near-white paper).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from schemas.landing_platform import MARKER_CODES, LandingPlatform, LandingProfile, SheetVerification
from services.landing import kernels
from services.landing.profile import image_axes
from services.landing.recognize import marker_cores
from services.landing.segment import Pixels, admissible_colours

BORDER_STEP_MM = 10.0
"""Spacing of the border profiles along the sheet's outline."""
PROFILE_STEP_MM = 4.0
"""Spacing of the samples along a border profile."""
MIN_STEP_PX = 3.0
"""The border's step is read between samples at least this many native pixels apart (blur spreads it)."""
CHROMA_WEIGHT = 2.0
"""Paperness: 8-bit L less this many times the chroma (a*b* units): white paper highest, colour and dark low."""


class MarkerPlace(Protocol):
    centroid_px: tuple[float, float]


@dataclass(frozen=True)
class DesignPoints:
    """The design's sample points, zenithal image axes (mm, y down): the border profiles (``border``:
    (offsets, perimeter points, 2), the outline's points moved along its outward normal by each of
    ``offsets_mm``) and each marker's core (MARKER_CODES order), all of them stacked in ``stacked``."""

    border: np.ndarray
    offsets_mm: np.ndarray
    sides: np.ndarray
    """The sheet side (0-3) of each border profile."""
    cores: list[np.ndarray]
    stacked: np.ndarray
    core_rows: list[slice]
    polygon_rows: list[slice]
    """Each marker's whole printed polygon (``marker_cores`` unshrunk) in ``stacked``, after the cores."""
    ring_rows: list[slice]
    """Each marker's paper ring (``marker_rings``) in ``stacked``, after the polygons."""


def design_points(platform: LandingPlatform, params: SheetVerification) -> DesignPoints:
    half_w, half_h = platform.sheet_mm[0] / 2, platform.sheet_mm[1] / 2
    perimeter: list[tuple[float, float, float, float]] = []  # a point of the outline and its outward normal
    for x in np.arange(-half_w + BORDER_STEP_MM / 2, half_w, BORDER_STEP_MM):
        perimeter += [(x, half_h, 0.0, 1.0), (x, -half_h, 0.0, -1.0)]
    for y in np.arange(-half_h + BORDER_STEP_MM / 2, half_h, BORDER_STEP_MM):
        perimeter += [(half_w, y, 1.0, 0.0), (-half_w, y, -1.0, 0.0)]
    p = np.array(perimeter)
    sides = np.where(p[:, 3] > 0, 0, np.where(p[:, 3] < 0, 1, np.where(p[:, 2] > 0, 2, 3)))
    reach = params.border_search_mm + PROFILE_STEP_MM
    offsets = np.arange(-reach, reach + 1e-9, PROFILE_STEP_MM)
    border = np.stack([image_axes(p[:, :2] + o * p[:, 2:]) for o in offsets])
    cores = marker_cores(platform)
    polygons = marker_cores(platform, shrink=1.0)
    rings = marker_rings(platform)
    start = border.shape[0] * border.shape[1]
    rows = []
    for c in cores + polygons + rings:
        rows.append(slice(start, start + len(c)))
        start += len(c)
    n = len(cores)
    return DesignPoints(border, offsets, sides, cores, np.concatenate([border.reshape(-1, 2), *cores, *polygons, *rings]),
                        rows[:n], rows[n:2 * n], rows[2 * n:])


RING_MM = (8.0, 20.0)
"""``marker_rings``: the band outside each marker's printed polygon, millimetres from its outline, that is bare
paper on the sheet (its points keep RING_MM[0] from every marker: N and M, the closest two, are 18 mm apart)."""
RING_GRID_MM = 4.0
MAX_RING_SHARE = 0.5
FLAT_DELTA_E = 12.0
"""A marker is not covered where its ring (``marker_rings``) has MAX_RING_SHARE of its in-view points in the
marker's colour and its median colour lies within FLAT_DELTA_E (CIELAB) of the median of the polygon's points in
that colour: the colour goes on past the printed outline unchanged, a flat patch over the sheet (an occluder, or
ground seen through, of a colour the marker admits) rather than a printed marker on paper. Pale paper under a
cast passes a washed-out marker's colour test too, but differs from the marker in lightness."""


def marker_rings(platform: LandingPlatform) -> list[np.ndarray]:
    """Per marker (MARKER_CODES order), grid points of the paper around it: RING_MM from its polygon's outline,
    outside every marker's polygon by RING_MM[0] (zenithal image axes)."""
    polygons = [np.asarray(m.polygon(), np.float32).reshape(-1, 1, 2) for m in platform.markers]
    rings = []
    for poly in polygons:
        lo = poly.reshape(-1, 2).min(0) - RING_MM[1]
        hi = poly.reshape(-1, 2).max(0) + RING_MM[1]
        pts = np.array([(x, y) for y in np.arange(lo[1], hi[1] + 1e-9, RING_GRID_MM)
                        for x in np.arange(lo[0], hi[0] + 1e-9, RING_GRID_MM)])
        own = -np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in pts])
        clear = np.array([min(-cv2.pointPolygonTest(q, (float(x), float(y)), True) for q in polygons) for x, y in pts])
        rings.append(image_axes(pts[(own >= RING_MM[0]) & (own <= RING_MM[1]) & (clear >= RING_MM[0])]))
    return rings


@dataclass
class Verification:
    """What the native pixels at the group's predicted sheet show; a share is None where too few of its
    points are in view (no evidence either way)."""

    border: float | None
    """Share of the in-view border profiles with a step from paper to darker or coloured ground, going outward
    within ``border_search_mm`` of the predicted outline."""
    cores: float | None
    """Mean over the found markers with enough core points in view of the share of those of the marker's colour."""
    covered: int | None = None
    """How many of the six markers have at least ``covered_share`` of their whole predicted polygon (points off the
    image count as hidden) in their colour: the simulator's truth calls a marker visible where half its printed
    area is in view and unoccluded, and a platform where three markers are. A marker whose colour goes on past its
    outline into its paper ring unchanged (``MAX_RING_SHARE``, ``FLAT_DELTA_E``) is a flat patch over the sheet and
    does not count. None where no polygon is in view. Fewer than ``min_covered_markers`` make the factor 0."""
    factor: float = 1.0
    view: str = "affine"
    """The view that gave the factor: affine or homography, of all the markers or all but one."""


class PlatformVerifier:
    """Checks recognised groups of one platform and profile; stateless per image."""

    def __init__(self, platform: LandingPlatform, profile: LandingProfile) -> None:
        self.params = profile.sheet_verification
        self.profile = profile
        self.points = design_points(platform, self.params)
        self.design = image_axes(platform.centroids_mm())

    def check(self, markers: Mapping[str, MarkerPlace | None], pixels: Pixels, cast: tuple[int, int]) -> Verification | None:
        """``verify`` of a recogniser's result: its markers' native centroids (MARKER_CODES keys)."""
        return self.verify({MARKER_CODES.index(c): h.centroid_px for c, h in markers.items() if h is not None}, pixels, cast)

    def accepts(self, check: Verification | None, completed: bool = False) -> bool:
        """Whether a recognised group stays recognised: the check is off, could not fit a view, or reaches
        the profile's ``min_factor``. A ``completed`` group (``Score.recovered``: a marker read from the pixels
        where the view of the others puts it) must also show the border in full (``border_full``): its recovered
        pieces were picked for their colour at the predicted places, so their cores and visibility confirm the
        view by construction and only the border is independent evidence (dev seeds 150-166: completed true
        groups 0.60 or more, the two completed clutter groups on the tuning negatives 0.36 and 0.51)."""
        if not self.params.enabled or check is None:
            return True
        if completed and (check.border is None or check.border < self.params.border_full - 1e-9):
            return False
        return check.factor >= self.params.min_factor - 1e-9

    def verify(self, centroids_px: dict[int, tuple[float, float]], pixels: Pixels,
               cast: tuple[int, int]) -> Verification | None:
        """The group's verification from its markers' native centroids (marker index -> px), the native
        pixels and the frame's neutral cast; None when no view can be fitted (under three markers, or a
        mirrored or degenerate fit)."""
        best = None
        for name, view, members in group_views(centroids_px, self.design):
            if name.startswith("none"):
                continue
            v = self._read(view, members, pixels, cast)
            v.view = name
            if best is None or v.factor > best.factor:
                best = v
            if best.factor >= self.params.min_factor:
                break
        return best

    def _read(self, view: np.ndarray, members: list[int], pixels: Pixels, cast: tuple[int, int]) -> Verification:
        p, pts = self.params, self.points
        h, w = pixels.shape
        px = project(view, pts.stacked)
        seen = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        lab = np.zeros((len(px), 3))
        if seen.any():  # one colour conversion for all the points
            lab[seen] = cv2.cvtColor(pixels.at(px[seen, 0], px[seen, 1]), cv2.COLOR_BGR2Lab).reshape(-1, 3)
        lab[:, 1:] -= 128.0 + np.asarray(cast, float)
        start = pts.core_rows[0].start
        admits = admissible_colours(lab[start:, 1:], np.ones(len(lab) - start), self.profile)[3]
        shares = []
        for r in members:
            rows = pts.core_rows[r]
            ok = seen[rows]
            if ok.sum() >= p.min_core_points:
                shares.append(float(admits[rows.start - start:rows.stop - start, r][ok].mean()))
        covered = None
        if seen[pts.polygon_rows[0].start:pts.ring_rows[0].start].any():
            covered = sum(bool((admits[rows.start - start:rows.stop - start, r] & seen[rows]).mean() >= p.covered_share)
                          and not _flat(lab, admits[:, r], seen, rows, ring, start, p.min_core_points)
                          for r, (rows, ring) in enumerate(zip(pts.polygon_rows, pts.ring_rows, strict=True)))
        v = Verification(self._border(lab, seen, px), float(np.mean(shares)) if shares else None, covered)
        v.factor = evidence_factor(v, p) if covered is None or covered >= p.min_covered_markers else 0.0
        return v

    def _border(self, lab: np.ndarray, seen: np.ndarray, px: np.ndarray) -> float | None:
        """Per border profile, the largest drop of paperness going outward between two samples a step apart
        (at least MIN_STEP_PX native pixels: the blurred edge's width) centred within ``border_search_mm``
        of the outline, and where it lies. A profile shows the border where that drop reaches
        ``border_contrast``, or half of it at the place where the drops of its side mostly lie (a straight
        edge: paper on a pale floor steps down a little, but all along one line; the steps of textured
        ground lie anywhere). The share of the in-view profiles that show it."""
        p, pts = self.params, self.points
        k, n = pts.border.shape[:2]
        lab, seen, px = lab[:k * n], seen[:k * n], px[:k * n]
        value = (lab[:, 0] - CHROMA_WEIGHT * np.hypot(lab[:, 1], lab[:, 2])).reshape(k, n)
        ok = seen.reshape(k, n)
        sample_px = float(np.median(np.hypot(*(px[n:2 * n] - px[:n]).T)))
        gap = max(1, int(np.ceil(MIN_STEP_PX / max(sample_px, 1e-9))))
        if gap >= k:
            return None
        centre = (pts.offsets_mm[:-gap] + pts.offsets_mm[gap:]) / 2
        near = np.abs(centre) <= p.border_search_mm + 1e-9
        profiles = (ok[:-gap] & ok[gap:])[near].all(axis=0)
        if not near.any() or profiles.sum() < p.min_points:
            return None
        drop = (value[:-gap] - value[gap:])[near][:, profiles]
        strongest = drop.max(axis=0)
        at = drop.argmax(axis=0)
        sides = pts.sides[profiles]
        shown = strongest >= p.border_contrast
        weak = strongest >= p.border_contrast / 2
        for side in np.unique(sides):
            on = (sides == side) & weak
            if on.sum() >= 3:
                line = np.median(at[on])
                shown |= on & (np.abs(at - line) <= gap)
        return float(shown.mean())


def _flat(lab: np.ndarray, admits: np.ndarray, seen: np.ndarray, polygon: slice, ring: slice, start: int,
          min_points: int) -> bool:
    """Whether a marker's colour goes on past its outline unchanged (MAX_RING_SHARE, FLAT_DELTA_E): ``lab`` (8-bit L,
    a* and b* after the cast) and ``seen`` of all the points, ``admits`` (the marker's colour test) from row
    ``start`` on."""
    inside = seen[polygon] & admits[polygon.start - start:polygon.stop - start]
    around = seen[ring]
    if inside.sum() < min_points or around.sum() < min_points:
        return False
    if admits[ring.start - start:ring.stop - start][around].mean() < MAX_RING_SHARE:
        return False
    step = np.median(lab[polygon][inside], axis=0) - np.median(lab[ring][around], axis=0)
    return bool(np.hypot(step[0] / 2.55, np.hypot(step[1], step[2])) < FLAT_DELTA_E)


def evidence_factor(v: Verification, p: SheetVerification) -> float:
    """The product of the cues' factors: each is 1 at or above its ``*_full`` share and falls linearly to its
    floor at its ``*_none`` share (below it, the floor); a cue without evidence (None) is 1."""

    def ramp(share: float | None, none: float, full: float, floor: float) -> float:
        if share is None:
            return 1.0
        t = float(np.clip((share - none) / max(full - none, 1e-9), 0.0, 1.0))
        return floor + (1.0 - floor) * t

    return (ramp(v.border, p.border_none, p.border_full, p.border_floor)
            * ramp(v.cores, p.cores_none, p.cores_full, p.cores_floor))


def group_views(centroids_px: dict[int, tuple[float, float]], design: np.ndarray,
                ) -> Iterator[tuple[str, np.ndarray, list[int]]]:
    """(name, 3 x 3 design -> image map, the markers it was fitted to) from the markers found, lazily: the
    least-squares affine map of all of them, their homography (four markers or more), then, for five or six,
    the same of each subset that leaves one marker out (a marker whose region glare or an occluder cut has
    its centroid centimetres off). Nothing for under three markers or a mirrored or degenerate affine fit
    of all (a printed sheet seen from above is never mirrored)."""
    idx = sorted(centroids_px)
    if len(idx) < 3:
        return
    fits = _fits(idx, centroids_px, design)
    first = next(fits)
    if first[0] != "affine":
        return
    yield first
    yield from fits
    if len(idx) >= 5:
        for r in idx:
            for name, view, members in _fits([k for k in idx if k != r], centroids_px, design):
                yield f"{name} without {MARKER_CODES[r]}", view, members


def _fits(idx: list[int], centroids_px: dict[int, tuple[float, float]], design: np.ndarray,
          ) -> Iterator[tuple[str, np.ndarray, list[int]]]:
    """The affine map of the markers ``idx`` (unless mirrored or degenerate), then their homography (least
    squares from five or six; exact from four not holding LE, N and RE, which lie on one line) unless it
    mirrors the sheet; a sentinel ("none", ...) first where neither exists."""
    src = design[idx].astype(np.float64)
    dst = np.array([centroids_px[r] for r in idx], np.float64)
    cents = np.full((len(design), 2), np.nan)
    cents[idx] = dst
    fits, coef = kernels.affine_fit(cents, design.astype(np.float64))  # the recogniser's fit and mirror test
    affine = np.vstack([coef.T, [0.0, 0.0, 1.0]])
    if fits:
        yield "affine", affine, idx
    else:
        yield "none", affine, idx
    if len(idx) >= 5 or (len(idx) == 4 and not {1, 3, 4} <= set(idx)):
        h, _ = cv2.findHomography(src, dst, 0)
        if h is not None and abs(h[2, 2]) > 1e-12 and _unfolded(h / h[2, 2], design):
            yield "homography", h / h[2, 2], idx


def _unfolded(h: np.ndarray, design: np.ndarray) -> bool:
    """Whether ``h`` keeps the markers in front of the camera and the sheet unmirrored: w > 0 at every design
    centroid and a positive determinant (the Jacobian there is det(h) / w^3)."""
    w = np.column_stack([design, np.ones(len(design))]) @ h[2]
    return bool((w > 0).all() and np.linalg.det(h) > 0)


def project(view: np.ndarray, pts_mm: np.ndarray) -> np.ndarray:
    """Design points (image axes, mm) -> integer native pixels through ``view``; points beyond a homography's
    horizon come out at (-1, -1), off the image."""
    q = np.column_stack([pts_mm, np.ones(len(pts_mm))]) @ view.T
    ahead = q[:, 2] > 1e-9
    return np.where(ahead[:, None], np.rint(q[:, :2] / np.where(ahead, q[:, 2], 1.0)[:, None]), -1).astype(np.int64)
