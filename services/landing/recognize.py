"""Recognition: marker identification by D(r) (Eq. 1-4), EDSGA grouping, and P(A)·P(B) (Eq. 5-7)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from schemas.landing_platform import MARKER_CODES, LandingProfile
from services.landing.profile import relation_values, wrap_deg
from services.landing.segment import Region

MAX_ALTERNATIVES = 16
"""Candidates per marker that EDSGA permutes (best D first); bounds the search on cluttered frames."""

@dataclass
class Identification:
    """Candidate regions of each marker, best (lowest D) first, and the D value of each."""

    candidates: list[list[int]]
    distance: np.ndarray
    """(regions, 6) D(r), inf where the region is no candidate of r."""

    def base_group(self) -> dict[int, int]:
        """G_B: marker index -> its lowest-D region, for each marker with a candidate."""
        return {r: c[0] for r, c in enumerate(self.candidates) if c}


def identify(regions: list[Region], profile: LandingProfile) -> Identification:
    """Each region gets the label r of minimal D(r) among the markers whose colour constraints (Eq. 2) it meets.

    D(r) of Eq. 4 normalises the colour distances by Tl(r), the largest value Eq. 2 admits, and
    D_Hu by its largest value over all admissible (region, marker) pairs of the frame, so the
    D values of different markers are comparable when a region is admissible for several.
    """
    n = len(regions)
    if n == 0:
        return Identification([[] for _ in MARKER_CODES], np.zeros((0, 6)))
    ab = np.array([(r.mean_a, r.mean_b) for r in regions])
    hu = np.array([r.hu for r in regions])
    ta = np.array([m.a for m in profile.markers])
    tb = np.array([m.b for m in profile.markers])
    tl = np.array([m.threshold for m in profile.markers])
    dca = np.abs(ab[:, :1] - ta)
    dcb = np.abs(ab[:, 1:] - tb)
    dc = np.hypot(dca, dcb)
    admissible = (dca < tl) & (dcb < tl) & (dc < tl)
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
    groups = [[base[r] for r in present]]
    for n_changed in range(1, max_changed + 1):
        for changed in itertools.combinations(range(tm), n_changed):
            options = [alternatives[present[c]] for c in changed]
            if not all(options):
                continue
            for choice in itertools.product(*options):
                g = [base[r] for r in present]
                for c, region in zip(changed, choice, strict=True):
                    g[c] = region
                if len(set(g)) == tm:
                    groups.append(g)
    cents = np.array([r.centroid for r in regions])
    pos = cents[np.array(groups)]
    i, j = np.triu_indices(tm, 1)
    total = np.hypot(*(pos[:, i] - pos[:, j]).transpose(2, 0, 1)).sum(1)
    chosen = groups[int(np.argmin(total))]
    return dict(zip(present, chosen, strict=True))


@dataclass
class Score:
    score: float
    p_a: float
    p_b: float
    satisfied: tuple[int, int, int]
    possible: tuple[int, int, int]


def accepted(score: Score, profile: LandingProfile) -> bool:
    """The decision: P(A)·P(B) reaches the threshold (0.5) and P(B) the profile's minimum."""
    return score.score >= profile.score_threshold - 1e-9 and score.p_b >= profile.min_relation_score - 1e-9


def score_group(group: dict[int, int], regions: list[Region], profile: LandingProfile) -> Score:
    """P(A) = tMR / tM (Eq. 5) with tM = 6, P(B) = mean of the area, distance and angle hit rates (Eq. 6)."""
    cents = np.full((6, 2), np.nan)
    areas = np.full(6, np.nan)
    for r, i in group.items():
        cents[r] = regions[i].centroid
        areas[r] = regions[i].area
    area_obs, dist_obs, ang_obs = relation_values(cents, areas)
    area_exp = np.asarray(profile.area_ratio)
    dist_exp = np.asarray(profile.distance_ratio)
    ang_exp = np.asarray(profile.angle_deg)
    area_ok = np.abs(area_obs - area_exp) <= area_exp * profile.area_threshold
    dist_ok = np.abs(dist_obs - dist_exp) <= dist_exp * profile.distance_threshold
    ang_ok = np.abs(wrap_deg(ang_obs - ang_exp)) <= profile.angle_threshold_deg
    area_pos, dist_pos, ang_pos = ~np.isnan(area_obs), ~np.isnan(dist_obs), ~np.isnan(ang_obs)
    rates = [ok[pos].mean() for ok, pos in ((area_ok, area_pos), (dist_ok, dist_pos), (ang_ok, ang_pos)) if pos.any()]
    p_b = float(np.mean(rates)) if rates else 0.0
    p_a = len(group) / 6.0
    return Score(
        score=p_a * p_b, p_a=p_a, p_b=p_b,
        satisfied=(int(area_ok.sum()), int(dist_ok.sum()), int(ang_ok.sum())),
        possible=(int(area_pos.sum()), int(dist_pos.sum()), int(ang_pos.sum())),
    )


ANCHOR_PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (1, 4), (4, 5), (2, 3), (3, 4), (0, 4), (2, 4), (1, 3), (0, 2))
"""Marker pairs whose candidates seed geometric hypotheses (LEB-LE, LE-N, N-M, REB-RE, RE-N, ...)."""
ANCHOR_CANDIDATES = 6
PREDICTION_TOLERANCE = 0.5
"""A candidate joins a hypothesis within this many platform units of its predicted position..."""
AREA_RANGE = (0.15, 4.0)
"""...and with an area within these factors of the area the hypothesis's scale predicts."""
MIN_HYPOTHESIS_MARKERS = 4


def hypothesis_groups(ident: Identification, regions: list[Region], design_img: np.ndarray,
                      design_area: np.ndarray, unit: float) -> list[dict[int, int]]:
    """Groups seeded from pairs of candidates of two markers: the similarity taking the two markers'
    design centroids onto the pair predicts where the others lie and how large they are, and each marker
    takes its nearest candidate that fits. Only groups of four or more markers are kept.

    This extends EDSGA for frames where colour clutter gives most markers a better-D stray region than
    the real one, so that G_B shares too few members with the platform for EDSGA to recover it.
    """
    cents = np.array([r.centroid for r in regions]) if regions else np.zeros((0, 2))
    areas = np.array([r.area for r in regions]) if regions else np.zeros(0)
    cand = [np.array(c, int) for c in ident.candidates]
    groups = []
    for r1, r2 in ANCHOR_PAIRS:
        c1, c2 = ident.candidates[r1][:ANCHOR_CANDIDATES], ident.candidates[r2][:ANCHOR_CANDIDATES]
        if not c1 or not c2:
            continue
        d_vec = design_img[r2] - design_img[r1]
        d_len = float(np.hypot(*d_vec))
        for i in c1:
            for j in c2:
                i_vec = cents[j] - cents[i]
                scale = float(np.hypot(*i_vec)) / d_len
                if scale <= 0:
                    continue
                lo, hi = AREA_RANGE
                if not (lo * scale**2 * design_area[r1] <= areas[i] <= hi * scale**2 * design_area[r1]
                        and lo * scale**2 * design_area[r2] <= areas[j] <= hi * scale**2 * design_area[r2]):
                    continue
                ang = np.arctan2(i_vec[1], i_vec[0]) - np.arctan2(d_vec[1], d_vec[0])
                rot = scale * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
                predicted = (design_img - design_img[r1]) @ rot.T + cents[i]
                group = {r1: i, r2: j}
                for r in range(6):
                    if r in group or not len(cand[r]):
                        continue
                    dist = np.hypot(*(cents[cand[r]] - predicted[r]).T)
                    fits = (dist <= PREDICTION_TOLERANCE * unit * scale) & (areas[cand[r]] >= lo * scale**2 * design_area[r]) \
                        & (areas[cand[r]] <= hi * scale**2 * design_area[r])
                    if fits.any():
                        k = int(cand[r][np.flatnonzero(fits)[np.argmin(dist[fits])]])
                        if k not in group.values():
                            group[r] = k
                if len(group) >= MIN_HYPOTHESIS_MARKERS:
                    groups.append(group)
    return groups


@dataclass
class Geometry:
    """The platform design in the recogniser's terms: zenithal centroids (image axes), areas, unit a."""

    centroids: np.ndarray
    areas: np.ndarray
    unit: float


def recognise(regions: list[Region], profile: LandingProfile, geometry: Geometry | None = None,
              ) -> tuple[dict[int, int], Score, Identification]:
    """Identification, EDSGA (and, when that fails and ``geometry`` is given, geometric hypotheses), then
    the markers finally recognised (tMR): a marker of the chosen group whose relations fail is a stray
    region of its colour, so it is left out while that raises P_d."""
    ident = identify(regions, profile)
    group = edsga(ident, regions)
    best = _prune(group, score_group(group, regions, profile), regions, profile)
    if geometry is not None and not accepted(best[1], profile):
        seen = {tuple(sorted(group.items()))}
        for g in hypothesis_groups(ident, regions, geometry.centroids, geometry.areas, geometry.unit):
            key = tuple(sorted(g.items()))
            if key in seen:
                continue
            seen.add(key)
            candidate = _prune(g, score_group(g, regions, profile), regions, profile)
            if (accepted(candidate[1], profile), candidate[1].score) > (accepted(best[1], profile), best[1].score):
                best = candidate
    return best[0], best[1], ident


def _prune(group: dict[int, int], score: Score, regions: list[Region], profile: LandingProfile,
           ) -> tuple[dict[int, int], Score]:
    while len(group) > 2:
        trials = []
        for r in group:
            reduced = {k: v for k, v in group.items() if k != r}
            trials.append((score_group(reduced, regions, profile), reduced))
        s, reduced = max(trials, key=lambda t: t[0].score)
        if s.score <= score.score:
            break
        group, score = reduced, s
    return group, score
