"""Recognition: marker identification by D(r) (Eq. 1-4), EDSGA grouping, and P(A)·P(B) (Eq. 5-7)."""

from __future__ import annotations

import itertools
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from schemas.landing_platform import MARKER_CODES, LandingPlatform, LandingProfile
from services.landing import kernels
from services.landing.profile import PAIRS, image_axes, log_hu
from services.landing.segment import (
    MAX_CAST,
    PAPER_BRIGHTER,
    PAPER_CHROMA,
    PAPER_CLIPPED,
    Region,
    SheetCheck,
    admissible_colours,
    bgr_to_lab,
)

MAX_ALTERNATIVES = 16
"""Candidates per marker that EDSGA permutes (best D first); bounds the search on cluttered frames."""
@dataclass
class Identification:
    """Candidate regions of each marker, best (lowest D) first, and the D value of each."""

    candidates: list[list[int]]
    distance: np.ndarray
    """(regions, 6) D(r), inf where the region is no candidate of r."""

    def any_label(self, r: int) -> list[int]:
        """Every region whose colour constraints admit marker r, lowest D(r) first, whatever its own label:
        a washed-out LE is often nearer REB's target, and RE or LEB nearer M's."""
        col = self.distance[:, r]
        order = np.argsort(col)
        return [int(i) for i in order[np.isfinite(col[order])]]

    def base_group(self) -> dict[int, int]:
        """G_B: marker index -> its lowest-D region, for each marker with a candidate."""
        return {r: c[0] for r, c in enumerate(self.candidates) if c}


def identify(regions: list[Region], profile: LandingProfile) -> Identification:
    """Each region gets the label r of minimal D(r) among the markers whose colour constraints (Eq. 2) it meets.

    D(r) of Eq. 4 normalises the colour distances by Tl(r), the largest value Eq. 2 admits, and
    D_Hu by its largest value over all admissible (region, marker) pairs of the frame, so the
    D values of different markers are comparable when a region is admissible for several. Eq. 2 is
    read against each marker's washed-out target (``washed_targets``).
    """
    n = len(regions)
    if n == 0:
        return Identification([[] for _ in MARKER_CODES], np.zeros((0, 6)))
    ab = np.array([(r.mean_a, r.mean_b) for r in regions])
    hu = np.array([r.hu for r in regions])
    dca, dcb, tl, admissible = admissible_colours(ab, np.array([r.paper for r in regions]), profile)
    ref = np.array([m.hu for m in profile.markers])
    sigma = np.array([m.hu_sigma if m.hu_sigma is not None else (1.0,) * 7 for m in profile.markers])
    dhu = np.sqrt((((hu[:, None, :] - ref[None]) / sigma[None]) ** 2).sum(-1))
    hu_scale = dhu[admissible].max() if admissible.any() else 1.0
    d = (dca / tl + dcb / tl) / 2 + dhu / max(hu_scale, 1e-9)
    d = np.where(admissible, d, np.inf)
    label = np.argmin(d, axis=1)
    best = d[np.arange(n), label]
    candidates: list[list[int]] = [[] for _ in MARKER_CODES]
    for i in np.argsort(best):
        if np.isfinite(best[i]):
            candidates[label[i]].append(int(i))
    return Identification(candidates, d)


def edsga(ident: Identification, regions: list[Region]) -> dict[int, int]:
    """Euclidean Distance Smart Geometric Analysis: among the groups that share at least tM/2 + 1
    members with G_B (the rest any other candidate of their marker, no region twice), the group with
    the smallest sum of centroid distances over all its pairs; it replaces G_B (reassignment)."""
    base = ident.base_group()
    present = sorted(base)
    tm = len(present)
    if tm < 2:
        return base
    max_changed = tm - (tm // 2 + 1)
    alternatives = {r: ident.candidates[r][1:MAX_ALTERNATIVES] for r in present}
    base_row = np.array([base[r] for r in present], np.int64)
    blocks = [base_row[None]]  # the groups in itertools' order, G_B first (argmin keeps the first of equals)
    for n_changed in range(1, max_changed + 1):
        for changed in itertools.combinations(range(tm), n_changed):
            options = [alternatives[present[c]] for c in changed]
            if not all(options):
                continue
            g = np.repeat(base_row[None], int(np.prod([len(o) for o in options])), axis=0)
            g[:, list(changed)] = np.array(list(itertools.product(*options)), np.int64).reshape(len(g), n_changed)
            ranked = np.sort(g, axis=1)
            blocks.append(g[(ranked[:, 1:] != ranked[:, :-1]).all(axis=1)])  # no region twice
    groups = np.concatenate(blocks)
    cents = np.array([r.centroid for r in regions])
    pos = cents[groups]
    i, j = np.triu_indices(tm, 1)
    total = np.hypot(*(pos[:, i] - pos[:, j]).transpose(2, 0, 1)).sum(1)
    chosen = groups[int(np.argmin(total))]
    return dict(zip(present, chosen.tolist(), strict=True))


@dataclass
class Score:
    score: float
    p_a: float
    p_b: float
    satisfied: tuple[int, int, int]
    possible: tuple[int, int, int]
    rectified: bool = False
    """P(B) was read through the group's plausible affine view (four markers or more, ``score_group``)."""
    best_paper: float | None = None
    """The largest share of paper around one of the group's members (``paper_shares``); None when none was read."""
    median_paper: float | None = None
    """The median share of paper around the group's members whose ring was read (``paper_shares``)."""
    relations: float = 0.0
    """P(B) of the relations as the method reads them, before the checks of ``score_group``."""
    recovered: int = 0
    """How many of the group's markers were read from the level's pixels (``recover_markers``,
    ``recover_from_pair``) rather than segmented: set by ``recognise`` on the group it returns."""
    refused: bool = False
    """The group stands on the regions of a group the sheet verification refused (``recognise``'s ``refused``)."""


RECTIFIED_MIN_RELATION_SCORE = 0.75
"""The P(B) minimum for a rectified group, when lower than the profile's: the profile's minimum (0.8) stops
six scattered clutter regions whose relations half hold, but a rectified group has already passed its view,
sheet and colour checks and the tighter RECTIFIED_* limits, and a steep, far view of four true markers loses
one relation in five to centroid noise (P(B) 0.78, score 0.52; beyond the method)."""


RECTIFIED_FLOOR_PAPER = 0.95
"""A rectified group admitted only by RECTIFIED_MIN_RELATION_SCORE (P(B) under the profile's minimum) needs a
member with this share of paper around it (``best_paper``): far views of the sheet keep at least one marker
wholly in paper (dev seeds 150-159: all 21 such groups at 1.0), while four clutter specks whose areas break
four of the six area relations but whose positions fit an affine view lie on the ground (0.82-0.90)."""


def accepted(score: Score, profile: LandingProfile) -> bool:
    """The decision: P(A)·P(B) reaches the threshold (0.5) and P(B) the profile's minimum (for a rectified
    group whose best-surrounded member lies in paper, RECTIFIED_FLOOR_PAPER, at most
    RECTIFIED_MIN_RELATION_SCORE); under SURE_SCORE, half the members' read rings must be paper
    (MIN_MEDIAN_PAPER)."""
    if score.refused:
        return False
    if (score.median_paper is not None and score.median_paper < MIN_MEDIAN_PAPER
            and score.score < SURE_SCORE - 1e-9):
        return False
    floor = profile.min_relation_score
    if score.rectified and score.best_paper is not None and score.best_paper >= RECTIFIED_FLOOR_PAPER:
        floor = min(floor, RECTIFIED_MIN_RELATION_SCORE)
    return score.score >= profile.score_threshold - 1e-9 and score.p_b >= floor - 1e-9


MIN_RECTIFIED_MARKERS = 3
RECTIFIED_DISTANCE_THRESHOLD = 0.2
RECTIFIED_ANGLE_THRESHOLD_DEG = 12.0
"""DT and AgT for the relations of a group of four or more markers seen through its best-fitting affine view:
the true platform's then hold to within perspective and centroid noise, a clutter group's do not."""


SMALL_MARKER_PX = 12.0
"""Below this square root of its expected area (level pixels) a marker's segmented area is mostly its blurred
outline: the saturated markers (LEB, RE, M) spread into the white paper by up to about a pixel all round and
the dark, thin nose shrinks, so a far or steep view at 5-9 px doubles or halves areas while the centroids
stay put. ``small_marker_area_threshold`` widens ArT for such pairs in proportion."""


def small_marker_area_threshold(expected_px: np.ndarray, profile: LandingProfile) -> np.ndarray:
    """ArT per area pair (PAIRS order) for markers of ``expected_px`` level pixels each (a group's affine
    view): the method's ArT, times SMALL_MARKER_PX over the square root of the pair's smaller marker's
    expected area where that is smaller. Used only for rectified groups of four or more markers, whose
    distances and angles still carry the geometry (a three-marker view fits exactly: areas are its check)."""
    i, j = np.array(PAIRS).T
    side = np.sqrt(np.maximum(np.minimum(expected_px[i], expected_px[j]), 1e-9))
    return profile.area_threshold * np.maximum(1.0, SMALL_MARKER_PX / side)


def _hit_rate(cents: np.ndarray, areas: np.ndarray, profile: LandingProfile, dt: float, agt: float,
              art: np.ndarray | None = None) -> tuple[float, tuple[int, int, int], tuple[int, int, int]]:
    """P(B) of six markers (NaN rows absent) over the profile's relations (``profile.relation_values`` read
    against its tables; compiled: ``kernels.relation_hits``), and per kind the relations that hold and those read."""
    rate, ok, read = kernels.relation_hits(cents, areas, *kernels.relation_tables(profile),
                                           np.full(15, profile.area_threshold) if art is None else art, dt, agt)
    return rate, tuple(ok.tolist()), tuple(read.tolist())


def affine_view(cents: np.ndarray, design: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The least-squares affine map (linear part, shift) design -> image of the markers present (NaN rows
    absent); None for fewer than three markers or a mirrored or degenerate fit (a printed sheet seen from
    above is never mirrored). Compiled: ``kernels.affine_fit``."""
    fits, coef = kernels.affine_fit(cents, design)
    return (coef[:2].T, coef[2]) if fits else None


AREA_SCALE_RANGE = (0.12, 2.5)
"""A group's markers, by median, cover this share of the area its affine view predicts (blur, the opening and
washing-out shrink small markers): beyond it the group's spread and its regions' sizes disagree."""


MIN_SHEET_SHARE = (0.75, 0.4)
"""Share of the bare-paper points of a group's view that must look like paper (``SheetCheck``), for three
markers (whose affine view fits exactly, so the sheet is their only check beyond the areas) and for more."""


def plausible_view(cents: np.ndarray, areas: np.ndarray, lightness: float, geometry: Geometry,
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """The group's affine view when the sheet could look like that: not mirrored, marker areas of the
    size its spread implies, and (with ``geometry.sheet``) paper where the view puts the bare sheet. Beyond
    the method, whose relations are all ratios (one group of specks over the whole frame passes them)."""
    view = affine_view(cents, geometry.centroids)
    if view is None:
        return None
    det = float(np.linalg.det(view[0]))
    present = ~np.isnan(areas)
    share = statistics.median((areas[present] / (det * geometry.areas[present])).tolist())  # numpy's median, without its overhead
    if not AREA_SCALE_RANGE[0] <= share <= AREA_SCALE_RANGE[1]:
        return None
    if geometry.sheet is not None:
        paper = geometry.sheet.share(*view, lightness)
        if paper is not None and paper < MIN_SHEET_SHARE[int(present.sum() > 3)]:
            return None
    return view


def colour_identities(group: dict[int, int], regions: list[Region], profile: LandingProfile) -> int:
    """How many of the group's members are told apart by colour: members two of which could as well be each
    other's marker (each region's colour admits the other's marker: LE and REB, or M and a washed-out LEB
    or RE) count as one, transitively."""
    markers, members = list(group), list(group.values())
    ab = np.array([(regions[i].mean_a, regions[i].mean_b) for i in members])
    admits = admissible_colours(ab, np.array([regions[i].paper for i in members]), profile)[3]
    root = list(range(len(members)))
    for p, q in itertools.combinations(range(len(members)), 2):
        if (admits[p, markers[q]] and admits[q, markers[p]]) or (
                (admits[p, markers[q]] or admits[q, markers[p]]) and np.hypot(*(ab[p] - ab[q])) <= SAME_COLOUR_AB):
            rp, rq = root[p], root[q]
            root = [rp if r == rq else r for r in root]
    return len(set(root))


SAME_COLOUR_AB = 4.0
"""(a*, b*) units within which two members, one of whose colours admits the other's marker, are one colour
identity even where the other's does not: three washed, pinkish specks of clutter at nearly the same colour
read as LEB, RE and M although they are one colour's worth of evidence."""
MIN_COLOUR_IDENTITIES = 3
"""A group of three or more markers needs this many colour identities (``colour_identities``): three
markers are the method's half and their affine view fits them exactly, and groups of the magenta family
(LEB, RE, M) with N or of LE with REB are two colours' worth of evidence, which clutter matches too often
(beyond the method)."""


UNREAD_PAPER = 0.5
"""``Region.paper`` where the segmentation could read no ring around the region."""
MIN_BEST_PAPER = 0.7
"""A group of three or more markers needs one member with at least this share of paper around it, unless no
member's ring could be read: a printed sheet has paper all round some of its markers (dev seeds 150-159: 0.84 or
more in all 726 recognised platforms), colour fringes along the edges of a dark ground target do not (0.49)."""


MIN_MEDIAN_PAPER = 0.5
SURE_SCORE = 0.6
"""A group scoring under SURE_SCORE needs paper on at least MIN_MEDIAN_PAPER of the ring around its median member
(rings read): the printed sheet is white around most of its markers (tuning positives, fp_dev seeds 163-166: 2126
true groups of three or more, median 0.52 or more, 99 % over 0.69), while print-coloured specks on the ground
whose view and sheet border pass the verification have paper beside one or two of them (tuning negatives: the
four such groups over score 0.35, 0.34-0.49)."""


def paper_shares(group: dict[int, int], regions: list[Region]) -> tuple[float, float] | None:
    """The largest and the median share of paper read around the group's members; None when no member's ring
    was read."""
    read = [regions[i].paper for i in group.values() if regions[i].paper != UNREAD_PAPER]
    return (max(read), statistics.median(read)) if read else None


CORE_SHRINK = 0.5
"""``marker_cores`` samples each marker's polygon shrunk by this factor towards its centroid: the core that
keeps the marker's colour when its blurred outline spreads into the paper."""
CORE_GRID_MM = 4.0
MIN_CORE_SHARE = 0.5
"""Share of a missing marker's in-view core points whose colour must admit it (``missing_identity``)."""


def marker_cores(platform: LandingPlatform, shrink: float = CORE_SHRINK) -> list[np.ndarray]:
    """Per marker (MARKER_CODES order), grid points of its polygon's core (the polygon shrunk by ``shrink``
    towards its centroid; 1: the whole polygon), zenithal image axes."""
    cores = []
    for m in platform.markers:
        poly = m.polygon()
        centre = np.asarray(m.polygon_centroid_mm())
        core = (centre + shrink * (poly - centre)).astype(np.float32).reshape(-1, 1, 2)
        lo, hi = core.reshape(-1, 2).min(0), core.reshape(-1, 2).max(0)
        xs = np.arange(lo[0], hi[0] + 1e-9, CORE_GRID_MM)
        ys = np.arange(lo[1], hi[1] + 1e-9, CORE_GRID_MM)
        pts = np.array([(x, y) for y in ys for x in xs] + [tuple(centre)])
        inside = np.array([cv2.pointPolygonTest(core, (float(x), float(y)), False) >= 0 for x, y in pts])
        cores.append(image_axes(pts[inside]))
    return cores


DISTINCT_CHROMA_SCALES = (1.0, 0.6, 0.4)


def distinct_markers(profile: LandingProfile) -> list[int]:
    """Markers whose printed colour, also washed out to DISTINCT_CHROMA_SCALES, admits no other marker and is
    admitted by no other's (in the design profile: N only; LE/REB and LEB/RE/M admit each other)."""
    targets = np.array([(m.a, m.b) for m in profile.markers])
    admits = np.zeros((6, 6), bool)
    for k in DISTINCT_CHROMA_SCALES:
        admits |= admissible_colours(k * targets, np.ones(6), profile)[3]
    mutual = admits | admits.T
    return [r for r in range(6) if mutual[r].sum() == 1 and mutual[r, r]]


def missing_identity(group: dict[int, int], view: tuple[np.ndarray, np.ndarray], geometry: Geometry,
                     profile: LandingProfile) -> bool:
    """Whether a marker of a colour of its own (``distinct_markers``) that the group lacks shows that colour
    where the group's view puts its core: most of the in-view core pixels (after the frame's cast) admit it and
    none of the group's markers. A far, steep view often loses the thin, dark N to the opening, and LE/REB and
    LEB/RE/M are two colour identities only; N's pixels at its place are the third (beyond the method)."""
    if geometry.sheet is None or geometry.cores is None:
        return False
    lin, shift = view
    h, w = geometry.sheet.pixels.shape
    for r in set(distinct_markers(profile)) - set(group):
        px = np.rint(geometry.cores[r] @ lin.T + shift).astype(np.int64)
        px = px[(px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)]
        if not len(px):
            continue
        lab = cv2.cvtColor(geometry.sheet.pixels.at(px[:, 0], px[:, 1]), cv2.COLOR_BGR2Lab).reshape(-1, 3).astype(float)
        ab = lab[:, 1:] - 128.0 - np.asarray(geometry.sheet.cast, float)
        admits = admissible_colours(ab, np.ones(len(ab)), profile)[3]
        own = admits[:, r] & ~admits[:, list(group)].any(axis=1)
        if own.mean() >= MIN_CORE_SHARE:
            return True
    return False


def group_arrays(group: dict[int, int], regions: list[Region]) -> tuple[np.ndarray, np.ndarray]:
    """The group's centroids (6 x 2) and areas (6), by marker; NaN for the markers it lacks."""
    cents = np.full((6, 2), np.nan)
    areas = np.full(6, np.nan)
    for r, i in group.items():
        cents[r] = regions[i].centroid
        areas[r] = regions[i].area
    return cents, areas


def score_group(group: dict[int, int], regions: list[Region], profile: LandingProfile,
                geometry: Geometry | None = None) -> Score:
    """P(A) = tMR / tM (Eq. 5) with tM = 6, P(B) = mean of the area, distance and angle hit rates (Eq. 6).

    With the platform's ``geometry``, a group of three or more markers must have a plausible view
    (``plausible_view``, else P(B) = 0), and one of four or more also has its relations read through that
    view, taken back to the zenithal design (with the tighter RECTIFIED_* limits); P(B) is the better of the
    two: Tables 4-6 describe the platform seen from straight above, and a steep view (60 deg) halves the
    distances along its tilt, which the method's limits cannot absorb."""
    cents, areas = group_arrays(group, regions)
    p_b, satisfied, possible = _hit_rate(cents, areas, profile, profile.distance_threshold,
                                         profile.angle_threshold_deg)
    relations = p_b
    rectified = False
    shares = paper_shares(group, regions)
    paper = None if shares is None else shares[0]
    checked = geometry is not None and len(group) >= 3
    identities = colour_identities(group, regions, profile) if checked else 0
    if checked and (identities < MIN_COLOUR_IDENTITIES - (len(group) > MIN_RECTIFIED_MARKERS)
                    or (paper is not None and paper < MIN_BEST_PAPER)):
        p_b = 0.0
    elif checked:
        view = plausible_view(cents, areas, statistics.median([regions[i].lightness for i in group.values()]), geometry)
        if view is not None and identities < MIN_COLOUR_IDENTITIES and not missing_identity(group, view, geometry, profile):
            view = None
        if view is None:
            p_b = 0.0
        elif len(group) >= MIN_RECTIFIED_MARKERS:
            lin, shift = view
            back = (cents - shift) @ np.linalg.inv(lin).T
            art = small_marker_area_threshold(np.linalg.det(lin) * geometry.areas, profile) if len(group) > 3 else None
            p_rect, sat_rect, pos_rect = _hit_rate(back, areas / np.linalg.det(lin), profile,
                                                   RECTIFIED_DISTANCE_THRESHOLD, RECTIFIED_ANGLE_THRESHOLD_DEG, art)
            rectified = len(group) > MIN_RECTIFIED_MARKERS
            if p_rect > p_b:
                p_b, satisfied, possible = p_rect, sat_rect, pos_rect
    p_a = len(group) / 6.0
    return Score(score=p_a * p_b, p_a=p_a, p_b=p_b, satisfied=satisfied, possible=possible, rectified=rectified,
                 best_paper=paper, median_paper=None if shares is None or not checked else shares[1], relations=relations)


ANCHOR_PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (1, 4), (4, 5), (2, 3), (3, 4), (0, 4), (2, 4), (1, 3), (0, 2),
                                             (1, 2), (1, 5), (2, 5))
"""Marker pairs whose candidates seed geometric hypotheses (LEB-LE, LE-N, N-M, REB-RE, RE-N, ...: in clutter the
two markers ranked best by D may be any two, but not two of the magenta family LEB, RE, M, whose washed-out
colours admit each other and seed hypotheses in any pinkish clutter)."""
ANCHOR_CANDIDATES = 6
PAPER_ANCHORS = 3
ANCHOR_PAPER = 0.9
"""Beyond each marker's ANCHOR_CANDIDATES best by D, its PAPER_ANCHORS next best with this share of paper around
them also seed hypotheses: in clutter of the markers' colours (hundreds of regions) a far marker's D ranks it
tenth or twentieth, while the paper all round it sets it apart from the clutter on the ground."""
PREDICTION_TOLERANCE = 0.5
"""A candidate joins a hypothesis within this many platform units of its predicted position..."""
AREA_RANGE = (0.15, 4.0)
"""...and with an area within these factors of the area the hypothesis's scale predicts."""
MIN_HYPOTHESIS_MARKERS = 3


def hypothesis_groups(ident: Identification, regions: list[Region], design_img: np.ndarray,
                      design_area: np.ndarray, unit: float, partial: list[dict[int, int]] | None = None,
                      anchors: list[list[int]] | None = None, pairs: Sequence[tuple[int, int]] = ANCHOR_PAIRS,
                      tried: list[list[int]] | None = None) -> list[dict[int, int]]:
    """Groups seeded from pairs of candidates of two markers: the similarity taking the two markers'
    design centroids onto the pair predicts where the others lie and how large they are, and each marker
    takes its nearest candidate that fits. Only groups of three or more markers are kept.

    A steep view foreshortens the sheet along its tilt (by half at 60 deg), which a similarity cannot
    predict: each pair also seeds a loose group (STEEP_* tolerances) whose least-squares affine view then
    predicts every marker again, tightly (AFFINE_TOLERANCE); that refined group is kept too when it has four
    markers or more, and a refined group of three is added to ``partial`` (when given) for ``recover_markers``.

    This extends EDSGA for frames where colour clutter gives most markers a better-D stray region than
    the real one, so that G_B shares too few members with the platform for EDSGA to recover it. A region
    may stand for any marker its colour admits (``Identification.any_label``), not only its own label.
    ``anchors`` (per marker) and ``pairs`` replace the seeds: by default each marker's best candidates by D
    and its next best in paper (``first_anchors``), over ANCHOR_PAIRS; a pair of ANCHOR_PAIRS whose two regions
    are both among ``tried`` (per marker) is skipped, its groups found before.
    """
    cents = np.array([r.centroid for r in regions]) if regions else np.zeros((0, 2))
    areas = np.array([r.area for r in regions]) if regions else np.zeros(0)
    any_label = [ident.any_label(r) for r in range(6)]
    cand = np.array([i for c in any_label for i in c], np.int64)  # each marker's, from starts[r] on
    starts = np.cumsum([0] + [len(c) for c in any_label])
    if anchors is None:
        anchors = first_anchors(any_label, regions)
    tried_sets = None if tried is None else [set(t) for t in tried]

    def fill(group: dict[int, int], predicted: np.ndarray, tolerance_px: float, area_lo: np.ndarray,
             area_hi: np.ndarray) -> dict[int, int]:
        """Each marker missing from ``group`` takes its nearest fitting candidate (``kernels.fill_group``)."""
        filled = kernels.fill_group(cents, areas, cand, starts, np.array([group.get(r, -1) for r in range(6)]),
                                    predicted, tolerance_px, area_lo, area_hi)
        group.update((r, int(k)) for r, k in enumerate(filled.tolist()) if k >= 0 and r not in group)
        return group

    groups = []
    for r1, r2 in pairs:
        c1, c2 = anchors[r1], anchors[r2]
        if not c1 or not c2:
            continue
        d_vec = design_img[r2] - design_img[r1]
        d_len = float(np.hypot(*d_vec))
        skip = tried_sets is not None and (r1, r2) in ANCHOR_PAIRS
        for i in c1:
            for j in c2:
                if skip and i in tried_sets[r1] and j in tried_sets[r2]:
                    continue
                i_vec = cents[j] - cents[i]
                scale = float(np.hypot(*i_vec)) / d_len
                if scale <= 0:
                    continue
                lo, hi = AREA_RANGE
                steep_hi = STEEP_AREA_RANGE[1]
                if not (lo * scale**2 * design_area[r1] <= areas[i] <= steep_hi * scale**2 * design_area[r1]
                        and lo * scale**2 * design_area[r2] <= areas[j] <= steep_hi * scale**2 * design_area[r2]):
                    continue
                ang = np.arctan2(i_vec[1], i_vec[0]) - np.arctan2(d_vec[1], d_vec[0])
                rot = scale * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
                predicted = (design_img - design_img[r1]) @ rot.T + cents[i]
                expected = scale**2 * design_area
                if areas[i] <= hi * expected[r1] and areas[j] <= hi * expected[r2]:
                    group = fill({r1: i, r2: j}, predicted, PREDICTION_TOLERANCE * unit * scale, lo * expected, hi * expected)
                    if len(group) >= MIN_HYPOTHESIS_MARKERS:
                        groups.append(group)
                loose = fill({r1: i, r2: j}, predicted, STEEP_TOLERANCE * unit * scale,
                             STEEP_AREA_RANGE[0] * expected, STEEP_AREA_RANGE[1] * expected)
                if len(loose) < MIN_HYPOTHESIS_MARKERS:
                    continue
                pos = np.full((6, 2), np.nan)
                for r, k in loose.items():
                    pos[r] = cents[k]
                view = affine_view(pos, design_img)
                if view is None:
                    continue
                lin, shift = view
                det = float(np.linalg.det(lin))
                refined = fill({}, design_img @ lin.T + shift, AFFINE_TOLERANCE * unit * np.sqrt(det),
                               AREA_SCALE_RANGE[0] * det * design_area, STEEP_AREA_RANGE[1] * det * design_area)
                if len(refined) > MIN_HYPOTHESIS_MARKERS:  # three markers fit any affine view exactly
                    groups.append(refined)
                elif partial is not None and len(refined) == MIN_HYPOTHESIS_MARKERS and refined not in partial:
                    partial.append(refined)
    return groups


SEED_PAPER = 0.9
PAPER_SEEDS = 4
SEED_PAIRS = tuple(itertools.combinations(range(6), 2))
"""Where no hypothesis is accepted, each marker's PAPER_SEEDS candidates of lowest D with SEED_PAPER of paper around
them (``paper_anchors``) seed hypotheses again, over every pair of markers: in clutter of the markers' colours a far,
steep view's markers lie in paper but rank 10th to 70th by D, so the first pass pairs at most PAPER_ANCHORS of them
per marker, with the clutter ranked best, and the markers segmented may be of the magenta family only (LEB, RE,
M), whose pairs ANCHOR_PAIRS leaves out. Only the finest level read whole (``recognise``'s ``reseed``: the half-size
level of a large image), where far markers are segmented, and only without an accepted group pays for it: the
native level's windows of a cluttered frame cost 5 % more time on the hard set 1514 (side by side, means) for one
tuning image gained there (beyond the method)."""


def first_anchors(any_label: list[list[int]], regions: list[Region]) -> list[list[int]]:
    """Per marker, the regions that seed ``hypothesis_groups`` by default: its ANCHOR_CANDIDATES best candidates
    by D (``any_label``: each marker's, best first), then its PAPER_ANCHORS next best with ANCHOR_PAPER of paper."""
    return [c[:ANCHOR_CANDIDATES] + [i for i in c[ANCHOR_CANDIDATES:] if regions[i].paper >= ANCHOR_PAPER][:PAPER_ANCHORS]
            for c in any_label]


def paper_anchors(any_label: list[list[int]], regions: list[Region]) -> list[list[int]]:
    """Per marker, the regions that seed ``hypothesis_groups`` again: its PAPER_SEEDS candidates of lowest D
    (``any_label``: each marker's, best first) with SEED_PAPER of paper around them."""
    return [[i for i in c if regions[i].paper >= SEED_PAPER][:PAPER_SEEDS] for c in any_label]


STEEP_TOLERANCE = 1.0
STEEP_AREA_RANGE = (0.1, 8.0)
"""The loose group of a steep view: candidates within a platform unit of the similarity's prediction, areas
within these factors of its scale's (a similarity from a foreshortened pair underestimates the scale)."""
AFFINE_TOLERANCE = 0.3
"""Platform units (at the affine view's mean scale) within which a refined group's markers lie."""


@dataclass
class Geometry:
    """The platform design in the recogniser's terms: zenithal centroids (image axes), areas, unit a."""

    centroids: np.ndarray
    areas: np.ndarray
    unit: float
    sheet: SheetCheck | None = None
    """The level's image, to look for the sheet's paper around a group."""
    cores: list[np.ndarray] | None = None
    """Each marker's core points (``marker_cores``), to look for a missing marker's colour."""


def recognise(regions: list[Region], profile: LandingProfile, geometry: Geometry | None = None,
              refused: Sequence[frozenset[int]] = (), reseed: bool = True,
              ) -> tuple[dict[int, int], Score, Identification]:
    """Identification, EDSGA (and, when that fails or scores under CONFIDENT_SCORE and ``geometry`` is given,
    geometric hypotheses, seeded again from ``paper_anchors`` where none is accepted), then
    the markers finally recognised (tMR): a marker of the chosen group whose relations fail is a stray
    region of its colour, so it is left out while that raises P_d.

    ``refused``: the segmented regions of groups the sheet verification refused on this level; a group holding
    all of one's, or three of them, is never accepted (``Score.refused``), so the next best group and the
    completions from pixels get their turn (beyond the method). ``reseed``: whether hypotheses are seeded again
    from ``paper_anchors`` where none is accepted."""
    ident = identify(regions, profile)
    segmented = len(regions)  # recovered markers' regions are appended after these
    group = edsga(ident, regions)
    scores: dict[tuple[tuple[int, int], ...], Score] = {}  # pruning and hypotheses meet the same subgroups

    def scored(g: dict[int, int]) -> Score:
        key = tuple(sorted(g.items()))
        if key not in scores:
            s = score_group(g, regions, profile, geometry)
            members = set(g.values())
            if any(len(members & r) >= min(3, len(r)) for r in refused):
                s = replace(s, refused=True)
            scores[key] = s
        return scores[key]

    def rank(s: Score) -> tuple[bool, float]:
        return accepted(s, profile), s.score

    def better(best: tuple[dict[int, int], Score], g: dict[int, int]) -> tuple[dict[int, int], Score]:
        """``g`` pruned where it outranks ``best``; ``best`` on a tie."""
        candidate = _prune(g, scored, rank)
        return candidate if rank(candidate[1]) > rank(best[1]) else best

    best = _prune(group, scored, rank)
    partial: list[dict[int, int]] = []  # refined three-marker hypotheses, for recover_markers
    # EDSGA's shortest total distance can swap a marker for a fragment of its blurred rim lying nearer the
    # others; G_B itself stays in the running, the better score decides (beyond the method)
    base_group = ident.base_group()
    if base_group != group:
        best = better(best, base_group)
    seen = {tuple(sorted(group.items()))}

    def hypotheses(**seeds: object) -> tuple[dict[int, int], Score]:
        found = best
        for g in hypothesis_groups(ident, regions, geometry.centroids, geometry.areas, geometry.unit, partial, **seeds):
            key = tuple(sorted(g.items()))
            if key not in seen:
                seen.add(key)
                found = better(found, g)
        return found

    if geometry is not None and (not accepted(best[1], profile) or best[1].score < CONFIDENT_SCORE):
        best = hypotheses()
        if reseed and not accepted(best[1], profile):
            any_label = [ident.any_label(r) for r in range(6)]
            best = hypotheses(anchors=paper_anchors(any_label, regions), pairs=SEED_PAIRS,
                              tried=first_anchors(any_label, regions))
    if geometry is not None and geometry.sheet is not None and geometry.cores is not None and not accepted(best[1], profile):
        for g in recovery_candidates(scores) + partial[:RECOVERY_PARTIAL]:
            # a refined three-marker hypothesis that cannot be completed still competes as it is
            best = better(best, recover_markers(g, regions, geometry, profile) or g)
        if not accepted(best[1], profile):
            for pair in recovery_pairs(ident, regions, geometry):
                g = recover_from_pair(pair, regions, geometry, profile)
                if g is None:
                    continue
                best = better(best, recover_markers(g, regions, geometry, profile) or g)
                if accepted(best[1], profile):
                    break
    recovered = sum(i >= segmented for i in best[0].values())
    return best[0], replace(best[1], recovered=recovered) if recovered else best[1], ident


CONFIDENT_SCORE = 0.8
"""An accepted EDSGA group scoring under this is compared with the geometric hypotheses too: a wrong group of
four strays can pass at 0.56 where the platform's five markers score 0.83 (the result stays accepted either way,
so this changes which group is reported, never whether one is)."""


def _prune(group: dict[int, int], scored: Callable[[dict[int, int]], Score],
           rank: Callable[[Score], tuple[bool, float]]) -> tuple[dict[int, int], Score]:
    """Markers left out one at a time while that raises the group's ``rank`` (accepted first, then P_d): a
    group of five whose stray member's relations pull P(B) under the profile's minimum scores more than its
    accepted four (0.56 at P(B) 0.67 against 0.50 at 1.0), and only the four are a result."""
    score = scored(group)
    while len(group) > 2:
        trials = []
        for r in group:
            reduced = {k: v for k, v in group.items() if k != r}
            trials.append((scored(reduced), reduced))
        s, reduced = max(trials, key=lambda t: rank(t[0]))
        if rank(s) <= rank(score):
            break
        group, score = reduced, s
    return group, score


RECOVERY_GROUPS = 3
RECOVERY_PARTIAL = 8
"""How many of a level's scored groups, and of its refined three-marker hypotheses (in the order found),
``recognise`` tries to complete from pixels (``recover_markers``) when none is accepted."""
RECOVERY_MAX_AREA_PX = 400.0
"""A missing marker expected larger than this (level pixels) is not looked for: the opening keeps markers that
size, so a missing one is hidden or off the sheet."""
RECOVERY_MIN_PX = 3
RECOVERY_RING = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 5))


def recovery_candidates(scores: dict[tuple[tuple[int, int], ...], Score]) -> list[dict[int, int]]:
    """The groups of three markers or more, short of six, whose relations (as the method reads them) hold best,
    the larger group first among equals."""
    ranked = sorted((k for k, s in scores.items() if 3 <= len(k) < 6 and s.relations > 0),
                    key=lambda k: (scores[k].relations, len(k)), reverse=True)
    return [dict(k) for k in ranked[:RECOVERY_GROUPS]]


def recover_markers(group: dict[int, int], regions: list[Region], geometry: Geometry, profile: LandingProfile,
                    ) -> dict[int, int] | None:
    """The group completed with the markers it lacks, each read from the level's pixels where the group's
    plausible view puts it: the pixels (after the cast) whose colour admits the marker, without the opening,
    and their 8-connected piece nearest the predicted centroid, within AFFINE_TOLERANCE and of an area the
    view allows. Such a region is appended to ``regions``. None when the group has no plausible view or no
    marker was found. The 3 x 3 opening removes a far, steep view's thin markers (N most of all: a triangle
    whose tip and sides are a pixel or two wide), although their colour is there (beyond the method)."""
    cents, areas = group_arrays(group, regions)
    view = plausible_view(cents, areas, statistics.median([regions[i].lightness for i in group.values()]), geometry)
    if view is None:
        return None
    lin, shift = view
    det = float(np.linalg.det(lin))
    tolerance = max(2.0, AFFINE_TOLERANCE * geometry.unit * np.sqrt(det))
    scale = np.sqrt(det)
    sheet = geometry.sheet
    h, w = sheet.pixels.shape
    completed = dict(group)
    for r in range(6):
        expected = det * geometry.areas[r]
        if r in group or expected > RECOVERY_MAX_AREA_PX:
            continue
        centre = geometry.centroids[r] @ lin.T + shift
        reach = tolerance + scale * float(np.abs(geometry.cores[r] - geometry.centroids[r]).max()) / CORE_SHRINK
        x0, y0 = max(0, int(centre[0] - reach)), max(0, int(centre[1] - reach))
        x1, y1 = min(w, int(np.ceil(centre[0] + reach)) + 1), min(h, int(np.ceil(centre[1] + reach)) + 1)
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        region = _recovered_region(sheet, (x0, y0, x1, y1), r, centre, tolerance, expected, profile)
        if region is not None:
            regions.append(region)
            completed[r] = len(regions) - 1
    return completed if len(completed) > len(group) else None


def _recovered_region(sheet: SheetCheck, box: tuple[int, int, int, int], r: int, centre: np.ndarray, tolerance: float,
                      expected: float, profile: LandingProfile) -> Region | None:
    x0, y0, x1, y1 = box
    crop = _ColourCrop(sheet, box, profile)
    n, labels, stats, cents = crop.pieces(r)
    if n < 2:
        return None
    d = np.hypot(cents[1:, 0] + x0 - centre[0], cents[1:, 1] + y0 - centre[1])
    area = stats[1:, cv2.CC_STAT_AREA].astype(float)
    fits = _fits_view(d, area, tolerance, expected)
    if not fits.any():
        return None
    return crop.region(labels, stats, int(np.flatnonzero(fits)[np.argmin(d[fits])]) + 1)


def _fits_view(d: np.ndarray, area: np.ndarray, tolerance: np.ndarray | float, expected: np.ndarray | float,
               ) -> np.ndarray:
    """Which pieces a view admits as a missing marker (broadcast): within ``tolerance`` of the predicted centroid
    (``d``) and of an area between the view's shrunk and steep limits of the ``expected`` one."""
    return ((d <= tolerance) & (area >= np.maximum(RECOVERY_MIN_PX, AREA_SCALE_RANGE[0] * expected))
            & (area <= STEEP_AREA_RANGE[1] * expected))


_ADMISSION_GRIDS: dict[tuple[tuple[float, float, float], ...], np.ndarray] = {}


def _admission_grid(profile: LandingProfile) -> np.ndarray:
    """(256 + 2 MAX_CAST) squared uint8 over a*, b* from -128 - MAX_CAST: bit r set where the colour admits marker r
    with paper around it (``admissible_colours``, which reads only the markers' targets and radii); built once
    per set of targets."""
    key = tuple((m.a, m.b, m.threshold) for m in profile.markers)
    if key not in _ADMISSION_GRIDS:
        v = np.arange(-128.0 - MAX_CAST, 128.0 + MAX_CAST)
        a, b = np.meshgrid(v, v, indexing="ij")
        admits = admissible_colours(np.column_stack([a.ravel(), b.ravel()]), np.ones(a.size), profile)[3]
        bits = (admits.astype(np.uint8) << np.arange(6, dtype=np.uint8)).sum(axis=1).astype(np.uint8)
        _ADMISSION_GRIDS[key] = bits.reshape(a.shape)
    return _ADMISSION_GRIDS[key]


def _admission_table(cast: tuple[int, int], profile: LandingProfile) -> np.ndarray:
    """(256, 256) uint8 indexed by OpenCV's 8-bit (a*, b*): the markers each colour admits after the frame's cast
    (``_admission_grid`` shifted by it)."""
    grid = _admission_grid(profile)
    ca, cb = MAX_CAST - cast[0], MAX_CAST - cast[1]
    return grid[ca:ca + 256, cb:cb + 256]


class _ColourCrop:
    """A box of the level's pixels in Lab after the frame's cast, and which markers each pixel's colour admits
    (``admissible_colours`` with paper around it, the test the regions pass), for reading markers that the
    opening removed."""

    def __init__(self, sheet: SheetCheck, box: tuple[int, int, int, int], profile: LandingProfile) -> None:
        x0, y0, x1, y1 = box
        self.origin = np.array([x0, y0], float)
        self.lab = bgr_to_lab(sheet.pixels.crop(x0, y0, x1, y1))
        self.bits = _admission_table(sheet.cast, profile)[self.lab[:, :, 1], self.lab[:, :, 2]]
        self.cast = np.asarray(sheet.cast, float)

    def pieces(self, r: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """The 8-connected pieces of the pixels whose colour admits marker r (``cv2.connectedComponentsWithStats``)."""
        return cv2.connectedComponentsWithStats((self.bits >> r) & 1, connectivity=8)

    def region(self, labels: np.ndarray, stats: np.ndarray, k: int) -> Region:
        """Piece k of ``labels`` as a region (level pixels), with its paper ring."""
        x0, y0 = (int(v) for v in self.origin)
        piece = (labels == k).astype(np.uint8)
        m = cv2.moments(piece, binaryImage=True)
        sel = piece.astype(bool)
        mean_ab = self.lab[sel][:, 1:].mean(axis=0) - 128.0 - self.cast
        lightness = float(self.lab[sel][:, 0].mean())
        ring = cv2.dilate(piece, RECOVERY_RING).astype(bool) & (self.bits == 0)
        ring_lab = self.lab[ring].astype(float)
        paper = ((np.abs(ring_lab[:, 1:] - 128.0 - self.cast) < PAPER_CHROMA).all(axis=1)
                 & ((ring_lab[:, 0] > lightness + PAPER_BRIGHTER) | (ring_lab[:, 0] >= PAPER_CLIPPED)))
        bx, by, bw, bh = stats[k, :4]
        return Region(area=float(m["m00"]), centroid=(m["m10"] / m["m00"] + x0, m["m01"] / m["m00"] + y0),
                      orientation_deg=float(-0.5 * np.degrees(np.arctan2(2 * m["mu11"], m["mu20"] - m["mu02"]))),
                      bbox=(int(bx + x0), int(by + y0), int(bx + bw + x0), int(by + bh + y0)),
                      mean_a=float(mean_ab[0]), mean_b=float(mean_ab[1]), hu=log_hu(m),
                      paper=float(paper.mean()) if ring.any() else UNREAD_PAPER, lightness=lightness)


RECOVERY_PAIRS = 4
"""How many candidate pairs ``recognise`` tries to complete from pixels (``recover_from_pair``) when no group
of three or more is accepted."""
PAIR_TILT_DEG = tuple(range(0, 180, 15))
PAIR_FORESHORTENING = (1.0, 0.85, 0.7, 0.55, 0.4)
"""The views ``recover_from_pair`` tries: the sheet foreshortened by each factor (the cosine of the inclination,
0 to 66 deg) along each direction, then turned and scaled onto the pair."""
MAX_PAIR_BOX_PX = 400
"""A pair whose views spread the missing markers over a box wider than this (level pixels) is not completed: its
markers are large enough for the opening to keep them."""


def recovery_pairs(ident: Identification, regions: list[Region], geometry: Geometry) -> list[dict[int, int]]:
    """Candidate pairs of markers (ANCHOR_PAIRS, each marker's ANCHOR_CANDIDATES best) that may be two markers
    of the sheet: both with paper around them (MIN_BEST_PAPER, or no ring read), and areas that one view of the
    sheet explains (each marker's area over its design area at the pair's scale within the foreshortened
    ranges, the two within AREA_RANGE of each other); the best-surrounded pairs first, then the lowest D, each
    two regions once (as the markers of their lowest D)."""
    k_min = min(PAIR_FORESHORTENING)
    lo, hi = AREA_SCALE_RANGE[0] * k_min, AREA_SCALE_RANGE[1] / k_min
    ranked: dict[tuple[int, int], tuple[tuple[float, float], dict[int, int]]] = {}
    anchors = [ident.any_label(r)[:ANCHOR_CANDIDATES] for r in range(6)]
    for r1, r2 in ANCHOR_PAIRS:
        d_design = float(np.hypot(*(geometry.centroids[r2] - geometry.centroids[r1])))
        for i in anchors[r1]:
            for j in anchors[r2]:
                if i == j:
                    continue
                paper = min(regions[i].paper, regions[j].paper)
                if paper < MIN_BEST_PAPER and paper != UNREAD_PAPER:
                    continue
                scale2 = (np.hypot(*np.subtract(regions[j].centroid, regions[i].centroid)) / d_design) ** 2
                q1 = regions[i].area / max(scale2 * geometry.areas[r1], 1e-9)
                q2 = regions[j].area / max(scale2 * geometry.areas[r2], 1e-9)
                if not (lo <= q1 <= hi and lo <= q2 <= hi and 1 / AREA_RANGE[1] <= q1 / q2 <= AREA_RANGE[1]):
                    continue
                key = (paper, -float(ident.distance[i, r1] + ident.distance[j, r2]))
                both = (min(i, j), max(i, j))  # two regions stand for one pair of markers: the lowest D's
                if both not in ranked or key > ranked[both][0]:
                    ranked[both] = (key, {r1: i, r2: j})
    return [g for _, g in sorted(ranked.values(), key=lambda t: t[0], reverse=True)[:RECOVERY_PAIRS]]


def _pair_views(pair: dict[int, int], regions: list[Region], design: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The affine views (n, 2, 2) and shifts (n, 2) that take the pair's design centroids onto its regions'
    with the sheet foreshortened by each PAIR_FORESHORTENING factor along each PAIR_TILT_DEG direction."""
    (r1, i), (r2, j) = pair.items()
    c1, c2 = np.array(regions[i].centroid), np.array(regions[j].centroid)
    theta = np.radians(np.array(PAIR_TILT_DEG, float))
    k = np.array(PAIR_FORESHORTENING, float)
    theta, k = (v.ravel() for v in np.meshgrid(theta, k))
    u = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    squash = np.eye(2)[None] - (1 - k)[:, None, None] * u[:, :, None] * u[:, None, :]
    v = squash @ (design[r2] - design[r1])
    target = c2 - c1
    scale = np.hypot(*target) / np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-12)
    turn = np.arctan2(target[1], target[0]) - np.arctan2(v[:, 1], v[:, 0])
    rot = np.stack([np.stack([np.cos(turn), -np.sin(turn)], 1), np.stack([np.sin(turn), np.cos(turn)], 1)], 1)
    lin = scale[:, None, None] * rot @ squash
    return lin, c1 - lin @ design[r1]


def recover_from_pair(pair: dict[int, int], regions: list[Region], geometry: Geometry, profile: LandingProfile,
                      ) -> dict[int, int] | None:
    """The pair with the markers read from the level's pixels under its best view: a pair fixes four of an
    affine view's six parameters, the sheet's foreshortening (direction and factor) the other two, so each of
    ``_pair_views`` predicts the missing markers, and the view under which most of them have an 8-connected
    piece of their colour (no opening) within AFFINE_TOLERANCE and of the area it allows gives them (fewest
    misses, then the nearest). Such pieces are appended to ``regions``; ``recover_markers`` then reads the rest
    through the affine view of three or more. None when no view finds one. The 3 x 3 opening removes the thin
    bars and the nose of a far, steep view, and glare whitens others, which often leaves two (beyond the method)."""
    sheet = geometry.sheet
    h, w = sheet.pixels.shape
    lin, shift = _pair_views(pair, regions, geometry.centroids)
    det = np.linalg.det(lin)
    missing = [r for r in range(6) if r not in pair]
    expected = det[:, None] * geometry.areas[missing][None]
    pred = np.einsum("vij,mj->vmi", lin, geometry.centroids[missing]) + shift[:, None]
    tolerance = np.maximum(2.0, AFFINE_TOLERANCE * geometry.unit * np.sqrt(det))
    usable = expected <= RECOVERY_MAX_AREA_PX
    if not usable.any():
        return None
    reach = tolerance[:, None, None] + np.zeros_like(pred)
    lo = np.floor((pred - reach)[usable].min(axis=0)).astype(int)
    hi = np.ceil((pred + reach)[usable].max(axis=0)).astype(int) + 1
    x0, y0 = max(0, lo[0]), max(0, lo[1])
    x1, y1 = min(w, hi[0]), min(h, hi[1])
    if x1 - x0 < 2 or y1 - y0 < 2 or max(x1 - x0, y1 - y0) > MAX_PAIR_BOX_PX:
        return None
    crop = _ColourCrop(sheet, (x0, y0, x1, y1), profile)
    own = [np.rint(np.array(regions[i].centroid) - crop.origin).astype(int) for i in pair.values()]
    found = {}
    for m, r in enumerate(missing):
        n, labels, stats, cents = crop.pieces(r)
        keep = stats[:, cv2.CC_STAT_AREA] >= RECOVERY_MIN_PX
        keep[0] = False
        for x, y in own:  # the pair's own regions are no other marker
            if 0 <= x < labels.shape[1] and 0 <= y < labels.shape[0]:
                keep[labels[y, x]] = False
        if keep.any():
            found[m] = (labels, stats, np.flatnonzero(keep), cents[keep] + crop.origin,
                        stats[keep, cv2.CC_STAT_AREA].astype(float))
    if not found:
        return None
    hits = np.zeros(len(lin), int)
    closeness = np.zeros(len(lin))
    nearest = np.full((len(lin), len(missing)), -1)
    for m, (_, _, ids, cents, area) in found.items():
        d = np.hypot(*(cents[None] - pred[:, m, None]).transpose(2, 0, 1))
        fits = _fits_view(d, area[None], tolerance[:, None], expected[:, m, None]) & usable[:, m, None]
        d = np.where(fits, d, np.inf)
        k = d.argmin(axis=1)
        ok = np.isfinite(d[np.arange(len(lin)), k])
        hits += ok
        closeness += np.where(ok, 1 - d[np.arange(len(lin)), k] / tolerance, 0)
        nearest[:, m] = np.where(ok, ids[k], -1)
    v = int(np.lexsort((-closeness, -hits))[0])
    if hits[v] == 0:
        return None
    completed = dict(pair)
    for m, r in enumerate(missing):
        if nearest[v, m] >= 0:
            labels, stats = found[m][0], found[m][1]
            regions.append(crop.region(labels, stats, int(nearest[v, m])))
            completed[r] = len(regions) - 1
    return completed
