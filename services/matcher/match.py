"""Which light spot is which LED: two-stage RRWM graph matching with RANSAC, and what we add to it.

The published method (section 2.4.2): fully connected template and observation graphs
normalised by their median pairwise distance, all template x spot candidates, a pairwise
affinity on edge lengths with conflicts for one-to-one matching, RRWM and Hungarian
discretisation; a RANSAC homography removes outliers; a second stage takes the direction
point found by the first, penalises candidates whose polar angle about the centre
relative to the direction point differs by tau or more (Eq. 6-8) and runs RRWM again.

Our full method adds, each switchable in ``MatchConfig``:
- symmetry hypotheses: the data LEDs are symmetric under a 180 deg turn and two mirrors,
  so a first-stage solution may be any of those; every symmetric alternative of the
  first-stage homography is verified by guided matching and scored;
- orientation: seen from above the array is never mirrored (signs of triangle areas /
  the homography's Jacobian), which removes the mirror alternatives;
- a rotation prior from the telemetry heading and the observer pose (edge directions in
  the affinity, and the hypotheses' score);
- the stage-2 centre and direction point taken from the verified homography, so they
  exist even when the direction LED is hidden and do not move with extra spots;
- extra spots and missing LEDs: a partial assignment with per-LED confidence;
- the homography refined on all inliers by guided matching, and the template origin's
  pixel (``center_px``) from it, to sub-pixel accuracy.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from schemas.led_template import LedTemplate
from schemas.messages import NodeMatches, RoiResult
from services.matcher import homography as hg
from services.matcher.graphs import (
    AffinityParams,
    Edges,
    Graph,
    angular_consistency,
    cross_squared_distances,
    median_nearest_distance,
    pairwise_affinity,
    relative_polar_angles,
    restrict_candidates,
    squared_distances,
    up_coordinates,
)
from services.matcher.prior import view_prior
from services.matcher.rrwm import hungarian, rrwm

T = TypeVar("T")


@dataclass(frozen=True)
class MatchConfig:
    """Matcher settings. The default is our full method; ``paper()`` gives the published configurations."""

    two_stage: bool = True
    """Second RRWM with the direction-point angular constraint (Eq. 6-8)."""
    ransac: bool = True
    """RANSAC homography after the last RRWM, outliers removed."""
    symmetry_hypotheses: bool = True
    """Verify the symmetric alternatives of the first-stage solution (beyond the paper)."""
    orientation: bool = True
    """Reject mirrored solutions (beyond the paper)."""
    heading_prior: bool = True
    """Use the telemetry heading as a rotation prior when the ROI carries it (beyond the paper)."""
    refine: bool = True
    """Guided matching with all inliers and a least-squares homography (beyond the paper)."""
    tau_deg: float = 20.0
    angle_penalty: float = 0.0
    """Factor on the affinities of candidates that violate Eq. 8 (0 discards them)."""
    sigma: float = 0.1
    sigma_rel: float = 0.08
    cutoff: float = 3.0
    neighbours: int | None = 6
    nearest_scale: bool = True
    """Normalise by the median nearest-neighbour distance, which extra spots hardly move (the paper: median pairwise)."""
    """Graph edges: each node to its k nearest neighbours; None = fully connected (the paper's)."""
    prior_sigma_deg: float = 25.0
    prior_max_deg: float = 60.0
    rrwm_alpha: float = 0.2
    rrwm_beta: float = 30.0
    rrwm_max_iter: int = 50
    rrwm_sk_iter: int = 20
    rrwm_tol: float = 1e-3
    """Stop when the L1 change of the assignment vector (it sums to 1) falls under this; 1e-6 in ``paper()``.
    At 1e-3 the Hungarian result has settled (same accuracy on the tuning seeds) after ~half the iterations."""
    ransac_units: float = 0.35
    """RANSAC reprojection threshold, in image lengths of one template unit."""
    usac: bool = True
    """OpenCV's USAC_FAST for the RANSAC steps (half the cost, ``homography.fit``); the paper's
    configurations use the classic RANSAC."""
    gate_units: float = 0.4
    """Guided matching gate, in (foreshortened) image lengths of one template unit."""
    min_spots: int = 4
    duplicate_px: float = 0.25
    """Spots whose centroids are closer than this are one spot."""
    collinear_ratio: float = 0.03
    rescue_units: float = 0.65
    """After refining, an LED left unmatched takes the nearest unused spot up to this many template units from its
    projection when that spot is clearly nearer to it than to any other LED's projection (0: off). On motion-blurred
    frames the streak centroids pull the homography, and the outer LED of an arm, extrapolated, falls just outside
    ``gate_units``."""
    declutter_units: float = 0.7
    """Spots closer than this many template units (predicted from the prior and pose, else the median
    nearest-neighbour distance) enter the graphs as one point; all take part in the final guided
    matching (0: off, the paper)."""

    @classmethod
    def paper(cls, *, two_stage: bool, ransac: bool) -> MatchConfig:
        """One of the four configurations of the paper's ablation (Table 1)."""
        return cls(
            two_stage=two_stage,
            ransac=ransac,
            symmetry_hypotheses=False,
            orientation=False,
            heading_prior=False,
            refine=False,
            sigma_rel=0.0,
            neighbours=None,
            nearest_scale=False,
            declutter_units=0.0,
            rrwm_tol=1e-6,
            usac=False,
        )

    @property
    def name(self) -> str:
        if self.symmetry_hypotheses or self.orientation or self.heading_prior or self.refine:
            return "full"
        return ("two-stage RRWM" if self.two_stage else "RRWM") + ("+RANSAC" if self.ransac else "")


@dataclass
class PointMatch:
    """Result of matching points to the template, in plain arrays."""

    status: str
    reason: str | None = None
    spot_of: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    """Template index -> spot index, -1 where unmatched."""
    confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    homography: np.ndarray | None = None
    """Template units -> pixels."""
    center_px: tuple[float, float] | None = None
    ms: dict[str, float] = field(default_factory=dict)


@dataclass
class _Hypothesis:
    guided: hg.Guided
    score: float
    tolerance_px: float


def match_points(
    spots_px: np.ndarray,
    template: LedTemplate,
    *,
    config: MatchConfig = MatchConfig(),
    rotation: float | None = None,
    weights: np.ndarray | None = None,
    unit_px: float | None = None,
) -> PointMatch:
    """Match (m, 2) clean pixel centroids to the template.

    ``rotation``, ``unit_px``: the priors of ``view_prior`` (the rotation of template directions
    into image up-coordinates, the image length of one template unit); ``weights``: how LED-like each spot is (e.g.
    its area). Spots of a tight cluster (a streak split in two, a glint beside an LED) enter
    the graphs as one point, their weighted mean.
    """
    ms: dict[str, float] = {}
    t0 = time.perf_counter()
    n = template.n_leds
    all_px = np.asarray(spots_px, float).reshape(-1, 2)
    m = len(all_px)
    if m < config.min_spots:
        return PointMatch("too_few_leds", f"{m} usable light spots, at least {config.min_spots} are needed")
    if hg.spread_ratio(all_px) < config.collinear_ratio:
        return PointMatch("too_few_leds", f"the {m} light spots lie on one line; they cannot be the LED array")
    if config.declutter_units > 0:
        keep, spots_px = _declutter(all_px, weights, config.declutter_units, unit_px)
    else:
        keep, spots_px = np.arange(m), all_px
    m = len(spots_px)
    txy = _template_xy(template)
    up = up_coordinates(spots_px)
    template_nn, observed_nn = _template_nearest(template), median_nearest_distance(up)
    if config.nearest_scale:
        g_t, g_o = Graph(txy, template_nn), Graph(up, observed_nn)
    else:
        g_t, g_o = Graph.of(txy), Graph.of(up)
    template_edges = _template_edges(template, g_t, config.neighbours)
    px_per_unit = observed_nn / template_nn
    if not config.heading_prior:
        rotation = None
    params = AffinityParams(
        sigma=config.sigma,
        sigma_rel=config.sigma_rel,
        cutoff=config.cutoff,
        rotation=rotation,
        rotation_sigma=math.radians(config.prior_sigma_deg),
        rotation_max=math.radians(config.prior_max_deg),
        neighbours=config.neighbours,
    )
    affinity = pairwise_affinity(g_t, g_o, params, template_edges=template_edges)
    ms["affinity"] = _lap(t0)

    def solve(k, allowed: np.ndarray | None = None, start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        soft = rrwm(
            k,
            n,
            m,
            alpha=config.rrwm_alpha,
            beta=config.rrwm_beta,
            max_iter=config.rrwm_max_iter,
            sk_iter=config.rrwm_sk_iter,
            tol=config.rrwm_tol,
            x0=start,
        )
        return hungarian(soft, allowed), soft

    t1 = time.perf_counter()
    spot_of, soft = solve(affinity)
    ms["stage1"] = _lap(t1)
    ransac_px = config.ransac_units * px_per_unit

    best: _Hypothesis | None = None
    hyp_probability = 1.0
    centre_t, centre_o = txy.mean(axis=0), up.mean(axis=0)
    direction_o = up[spot_of[0]] if spot_of[0] >= 0 else None
    if config.symmetry_hypotheses:
        t2 = time.perf_counter()
        best, hyp_probability = _verify_symmetries(
            spot_of, txy, spots_px, template, config, ransac_px, rotation
        )
        ms["hypotheses"] = _lap(t2)
        if best is not None:
            h = best.guided.homography
            centre_t = np.zeros(2)
            centre_o = up_coordinates(hg.apply(h, centre_t[None]))[0]
            direction_o = up_coordinates(hg.apply(h, txy[:1]))[0]

    if config.two_stage and direction_o is not None:
        t3 = time.perf_counter()
        phi_t = relative_polar_angles(txy, centre_t, txy[0])
        phi_o = relative_polar_angles(up, centre_o, direction_o)
        allowed = angular_consistency(phi_t, phi_o, math.radians(config.tau_deg))
        restricted = restrict_candidates(affinity, allowed, config.angle_penalty)
        # the paper restarts from uniform; ours warm-starts from the first stage's allowed mass
        start = soft * np.where(allowed, 1.0, config.angle_penalty) if config.symmetry_hypotheses else None
        if start is not None and start.sum() <= 0:
            start = None
        spot_of, soft = solve(restricted, allowed if config.angle_penalty == 0.0 else None, start)
        ms["stage2"] = _lap(t3)

    h = None
    if config.ransac:
        t4 = time.perf_counter()
        spot_of, h = _ransac_filter(
            spot_of,
            txy,
            spots_px,
            ransac_px,
            refill=not config.refine,
            gate_units=config.gate_units,
            usac=config.usac,
        )
        ms["ransac"] = _lap(t4)

    confidence = _soft_confidence(soft, spot_of)
    if config.refine:
        t5 = time.perf_counter()
        candidates = [best.guided] if best is not None else []
        if h is not None and (best is None or not np.array_equal(spot_of, best.guided.spot_of)):
            candidates.append(hg.guided_match(h, txy, spots_px, config.gate_units))
        kept = [
            g
            for g in candidates
            if g is not None
            and (not config.orientation or hg.preserves_orientation(g.homography))
        ]
        tolerance = best.tolerance_px if best is not None else (_inlier_tolerance(kept) if kept else 1.0)
        scored = [(_score(g, tolerance, config, rotation), g) for g in kept]
        if scored:
            _, guided = max(scored, key=lambda s: s[0])
            polished = hg.guided_match(guided.homography, txy, all_px, config.gate_units, rounds=2, polish=True)
            if polished is not None:
                guided = _refit_without_each_arm(polished, txy, all_px, _arm_groups(template), config, tolerance, rotation)
                if config.rescue_units > 0:
                    guided = _rescue_unmatched(guided, txy, all_px, config.rescue_units, config.gate_units)
                keep = np.arange(len(all_px))
            h, spot_of = guided.homography, guided.spot_of
            confidence = _geometric_confidence(guided, hyp_probability)
            if config.orientation:
                confidence *= _orientation_factor(txy, up_coordinates(all_px[keep]), spot_of)
        ms["refine"] = _lap(t5)

    spot_of = np.where(spot_of >= 0, keep[np.maximum(spot_of, 0)], -1)
    matched = int(np.sum(spot_of >= 0))
    if h is None and config.ransac and matched >= 4:
        h, _ = hg.fit(txy[spot_of >= 0], all_px[spot_of[spot_of >= 0]])
    center = None
    if h is not None:
        c = hg.apply(h, np.zeros((1, 2)))[0]
        center = (float(c[0]), float(c[1])) if np.all(np.isfinite(c)) else None
    ms["total"] = _lap(t0)
    confidence = np.where(spot_of >= 0, confidence, 0.0)
    reason = None if matched == n else f"{matched} of {n} LEDs matched"
    return PointMatch("ok", reason, spot_of, confidence, h, center, ms)


def _lap(t: float) -> float:
    return (time.perf_counter() - t) * 1e3


def _verify_symmetries(
    spot_of: np.ndarray,
    txy: np.ndarray,
    spots_px: np.ndarray,
    template: LedTemplate,
    config: MatchConfig,
    ransac_px: float,
    rotation: float | None,
) -> tuple[_Hypothesis | None, float]:
    """Score each symmetric alternative of the first-stage homography; the best and its posterior probability."""
    matched = spot_of >= 0
    h1, _ = hg.fit(txy[matched], spots_px[spot_of[matched]], ransac_px=ransac_px, usac=config.usac)
    if h1 is None:
        return None, 0.0
    found: list[hg.Guided] = []
    for sym in template_symmetries_of(template):
        s3 = np.eye(3)
        s3[:2, :2] = sym.matrix
        h = h1 @ s3
        if config.orientation and not hg.preserves_orientation(h):
            continue
        guided = hg.guided_match(h, txy, spots_px, config.gate_units, rounds=1)
        if guided is None or (
            config.orientation and not hg.preserves_orientation(guided.homography)
        ):
            continue
        found.append(guided)
    if not found:
        return None, 0.0
    tolerance = _inlier_tolerance(found)
    hyps = [_Hypothesis(g, _score(g, tolerance, config, rotation), tolerance) for g in found]
    scores = np.array([hyp.score for hyp in hyps])
    weights = np.exp((scores - scores.max()) / 0.25)
    best = int(np.argmax(scores))
    return hyps[best], float(weights[best] / weights.sum())


def _per_template(template: LedTemplate, what: tuple, build: Callable[[], T]) -> T:
    """``build()`` once per template object and ``what`` (the template is not modified while in use)."""
    key = (id(template), *what)
    cached = _TEMPLATE_CACHE.get(key)
    if cached is None or cached[0] is not template:
        cached = (template, build())
        _TEMPLATE_CACHE[key] = cached
    return cached[1]


_TEMPLATE_CACHE: dict[tuple, tuple[LedTemplate, Any]] = {}


def _template_xy(template: LedTemplate) -> np.ndarray:
    """``template.xy_units()``, read-only."""

    def build() -> np.ndarray:
        xy = template.xy_units()
        xy.flags.writeable = False
        return xy

    return _per_template(template, ("xy",), build)


def _template_nearest(template: LedTemplate) -> float:
    return _per_template(template, ("nearest",), lambda: median_nearest_distance(_template_xy(template)))


def _template_edges(template: LedTemplate, graph: Graph, neighbours: int | None) -> Edges:
    return _per_template(template, ("edges", graph.scale, neighbours), lambda: Edges.of(graph, neighbours))


def template_symmetries_of(template: LedTemplate) -> list[hg.Symmetry]:
    """The template's symmetries of its data LEDs (cached per template object)."""
    def build() -> list[hg.Symmetry]:
        data = np.array([led.role == "data" for led in template.leds])
        return hg.template_symmetries(_template_xy(template), data)

    return _per_template(template, ("symmetries",), build)


def _arm_groups(template: LedTemplate) -> list[np.ndarray]:
    """Template indices per arm (the direction LED and other arm-less LEDs each alone)."""

    def build() -> list[np.ndarray]:
        arms: dict[str, list[int]] = {}
        for led in template.leds:
            arms.setdefault(led.arm or f"#{led.index}", []).append(led.index)
        return [np.array(v) for v in arms.values()]

    return _per_template(template, ("arms",), build)


def _refit_without_each_arm(
    guided: hg.Guided,
    txy: np.ndarray,
    spots_px: np.ndarray,
    arms: list[np.ndarray],
    config: MatchConfig,
    tolerance_px: float,
    rotation: float | None,
) -> hg.Guided:
    """Where LEDs stay unmatched beside unused spots, one arm's matches (or two arms') may be shifted by a spacing
    (the homography then bends along them and keeps itself consistent; when both halves of one line are shifted
    outwards it only stretches): refit without each arm, and with the matches of each arm and each pair of arms
    moved one LED along the arm either way, and keep a refit that matches more LEDs and scores higher."""
    best = guided
    best_key = (int((guided.spot_of >= 0).sum()), _score(guided, tolerance_px, config, rotation))
    for _ in range(3):  # a shift can take more than one refit to undo
        matched = best.spot_of >= 0
        if matched.all() or matched.sum() >= len(spots_px):
            return best
        start = best
        for subset in _arm_subsets(arms, txy):
            shifts = [_shifted(start.spot_of, subset, k) for k in (1, -1)]
            for assignment in shifts if len(subset) > 1 else [_without(start.spot_of, subset), *shifts]:
                use = assignment >= 0
                if use.sum() < 6:
                    continue
                h = hg.fit_dlt(txy[use], spots_px[assignment[use]])
                if h is None or (config.orientation and not hg.preserves_orientation(h)):
                    continue
                refit = hg.guided_match(h, txy, spots_px, config.gate_units, rounds=2, polish=True)
                if refit is None or (config.orientation and not hg.preserves_orientation(refit.homography)):
                    continue
                key = (int((refit.spot_of >= 0).sum()), _score(refit, tolerance_px, config, rotation))
                if key[0] > best_key[0] and key[1] > best_key[1]:
                    best, best_key = refit, key
        if best is start:
            return best
    return best


def _arm_subsets(arms: list[np.ndarray], txy: np.ndarray) -> list[list[np.ndarray]]:
    """Each arm of more than one LED, then each pair of such arms, every arm ordered from the centre outwards."""
    long = [a[np.argsort(np.hypot(*txy[a].T))] for a in arms if len(a) > 1]
    return [[a] for a in long] + [list(pair) for pair in itertools.combinations(long, 2)]


def _without(spot_of: np.ndarray, subset: list[np.ndarray]) -> np.ndarray:
    out = spot_of.copy()
    out[np.concatenate(subset)] = -1
    return out


def _shifted(spot_of: np.ndarray, subset: list[np.ndarray], step: int) -> np.ndarray:
    """Each arm's spots given to the LED ``step`` further out (-1: further in); the LED left over unmatched."""
    out = spot_of.copy()
    for arm in subset:
        if step > 0:
            out[arm[1:]], out[arm[0]] = spot_of[arm[:-1]], -1
        else:
            out[arm[:-1]], out[arm[-1]] = spot_of[arm[1:]], -1
    return out


def _rescue_unmatched(
    guided: hg.Guided, txy: np.ndarray, spots_px: np.ndarray, rescue_units: float, gate_units: float
) -> hg.Guided:
    """Give each unmatched LED the nearest unused spot within ``rescue_units`` of its projection, where that spot is
    at most 0.6 times as far from it as from every other LED's projection (the homography is kept)."""
    spot_of = guided.spot_of
    missing = np.flatnonzero(spot_of < 0)
    if len(missing) == 0:
        return guided
    free = np.setdiff1d(np.arange(len(spots_px)), spot_of[spot_of >= 0])
    if len(free) == 0:
        return guided
    proj = hg.apply(guided.homography, txy)
    if not np.isfinite(proj).all():
        return guided
    unit = guided.gate_px / gate_units
    d = np.sqrt(cross_squared_distances(proj, spots_px[free]))  # (n LEDs, free spots)
    out, residual = spot_of.copy(), guided.residual_px.copy()
    for i in missing:
        k = int(d[i].argmin())
        r = float(d[i, k])
        others = np.delete(d[:, k], i)
        nearest_missing = missing[int(d[missing, k].argmin())]  # not a spot another unmatched LED lies nearer to
        if r <= rescue_units * unit and r <= 0.6 * float(others.min()) and nearest_missing == i:
            out[i], residual[i] = int(free[k]), r
    if np.array_equal(out, spot_of):
        return guided
    return hg.Guided(guided.homography, out, residual, guided.gate_px)


def _inlier_tolerance(guided: list[hg.Guided]) -> float:
    """Four times the median residual over all hypotheses' matches, at least 1 px: one scale for comparing them."""
    r = np.concatenate([g.residual_px[g.spot_of >= 0] for g in guided])
    return max(4.0 * statistics.median(r.tolist()), 1.0) if len(r) else 1.0


def _score(guided: hg.Guided, tolerance_px: float, config: MatchConfig, rotation: float | None) -> float:
    """Soft inlier count plus the log-likelihood of the rotation prior.

    Each match counts 1 - (r / tolerance)^2 (at least 0): a spot that merely falls inside
    the gate, like a glint near where a wrong hypothesis puts the direction LED, counts
    next to nothing.
    """
    ok = guided.spot_of >= 0
    r = guided.residual_px[ok]
    score = float(np.add.reduce(np.maximum(1.0 - (r / tolerance_px) ** 2, 0.0)))
    if rotation is not None:
        _, fwd_x, _, fwd_y = hg.origin_jacobian(guided.homography)  # the image of the template's forward axis
        seen = math.atan2(-fwd_y, fwd_x) - math.pi / 2
        err = math.remainder(seen - rotation, 2 * math.pi)
        score -= 0.5 * (err / math.radians(config.prior_sigma_deg)) ** 2
    return score


def _ransac_filter(
    spot_of: np.ndarray,
    txy: np.ndarray,
    spots_px: np.ndarray,
    ransac_px: float,
    *,
    refill: bool,
    gate_units: float,
    usac: bool,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Drop matches off the RANSAC homography; with ``refill`` give their nodes the nearest free spot in the gate."""
    matched = np.flatnonzero(spot_of >= 0)
    h, inl = hg.fit(txy[matched], spots_px[spot_of[matched]], ransac_px=ransac_px, usac=usac)
    if h is None:
        return spot_of, None
    out = spot_of.copy()
    out[matched[~inl]] = -1
    if refill:
        proj = hg.apply(h, txy)
        gate = gate_units * hg.unit_px(h, np.zeros(2))
        used = set(out[out >= 0].tolist())
        for i in np.flatnonzero(out < 0):
            d = np.linalg.norm(spots_px - proj[i], axis=1)
            d[list(used)] = np.inf
            j = int(np.argmin(d))
            if d[j] <= gate:
                out[i] = j
                used.add(j)
    return out, h


def _soft_confidence(soft: np.ndarray, spot_of: np.ndarray) -> np.ndarray:
    """The RRWM mass of each chosen candidate relative to its row."""
    rows = soft.sum(axis=1)
    conf = np.zeros(len(spot_of))
    ok = (spot_of >= 0) & (rows > 0)
    conf[ok] = soft[np.flatnonzero(ok), spot_of[ok]] / rows[ok]
    return conf


def _geometric_confidence(guided: hg.Guided, hyp_probability: float) -> np.ndarray:
    """Residual in half-gates through a Gaussian, times the probability of the chosen symmetry hypothesis."""
    r = guided.residual_px / (0.5 * guided.gate_px)
    return np.exp(-0.5 * r**2) * hyp_probability


def _orientation_factor(txy: np.ndarray, up: np.ndarray, spot_of: np.ndarray) -> float:
    return hg.orientation_agreement(txy, up, spot_of)


def _declutter(
    points: np.ndarray, weights: np.ndarray | None, units: float, unit_px: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Pair up mutual nearest neighbours closer than ``units`` template units (the predicted unit, else the
    median nearest-neighbour distance): a motion streak split in two, a glint beside an LED.

    Mutual nearest neighbours, not everything within the radius, so the pieces of streaks
    along an arm pair with their own LED's piece. Returns the heavier member of each pair
    (to map results back) and the pairs' weighted means; single spots stay as they are.
    """
    d2 = squared_distances(points)
    nearest = d2.argmin(axis=1)
    gap = np.sqrt(d2[np.arange(len(points)), nearest])
    typical = statistics.median(gap.tolist())
    # a wrong range in the prior must not merge real LEDs: trust the prediction up to twice the typical gap
    radius = units * (min(unit_px, 2.0 * typical) if unit_px is not None else typical)
    w = np.ones(len(points)) if weights is None else np.maximum(np.asarray(weights, float), 1e-9)
    idx = np.arange(len(points))
    paired = (nearest[nearest] == idx) & (gap < radius)
    light = paired & ((w < w[nearest]) | ((w == w[nearest]) & (idx > nearest)))
    heads = idx[~light]
    means = points[heads].copy()
    for k, h in enumerate(heads):
        if paired[h]:
            j = nearest[h]
            means[k] = (w[h] * points[h] + w[j] * points[j]) / (w[h] + w[j])
    return heads, means


def clean_spots(points: np.ndarray, duplicate_px: float) -> tuple[np.ndarray, list[str]]:
    """Indices of usable spots (finite, not a duplicate of an earlier kept one) and notes on what was dropped."""
    points = np.asarray(points, float).reshape(-1, 2)
    finite = np.all(np.isfinite(points), axis=1)
    notes = []
    if not finite.all():
        notes.append(f"{int((~finite).sum())} spots with a non-finite centroid ignored")
    candidates = np.flatnonzero(finite)
    p = points[candidates]
    close = np.triu(cross_squared_distances(p, p) < duplicate_px * duplicate_px, 1)
    keep = np.ones(len(candidates), dtype=bool)
    for i, j in zip(*np.nonzero(close), strict=True):  # rare: walk the close pairs in order
        if keep[i]:
            keep[j] = False
    duplicates = int((~keep).sum())
    if duplicates:
        notes.append(f"{duplicates} duplicate spots merged")
    return candidates[keep], notes


def match_roi(roi: RoiResult, template: LedTemplate, *, config: MatchConfig = MatchConfig()) -> NodeMatches:
    """Match the ROI's light spots to the template. Never raises for bad input: the status says what went wrong.

    An ROI with fewer spots than LEDs (status ``too_few_leds``) is still matched when it has
    ``min_spots``: the partial assignment, with its confidences, is the result (status ``ok``,
    the reason says how many LEDs were matched); the decoder decides what it can read.
    """
    t0 = time.perf_counter()
    n = template.n_leds
    empty = {"spot_of_led": [None] * n, "confidence": [0.0] * n, "nodes_px": [None] * n}
    if roi.status in ("no_target", "error") or (roi.status == "too_few_leds" and len(roi.spots) < config.min_spots):
        return NodeMatches(roi=roi, status=roi.status, reason=roi.reason, method=config.name, **empty)
    try:
        points = np.array([(s.x, s.y) for s in roi.spots], float).reshape(-1, 2)
        kept, notes = clean_spots(points, config.duplicate_px)
        prior = view_prior(roi, template)
        rotation = prior.rotation if config.heading_prior else None
        areas = np.array([s.area * s.score for s in roi.spots], float)
        result = match_points(
            points[kept], template, config=config, rotation=rotation, weights=areas[kept], unit_px=prior.unit_px
        )
    except Exception as exc:  # a matcher bug must not take the chain down; the status names it
        return NodeMatches(
            roi=roi,
            status="error",
            reason=f"matcher failed: {type(exc).__name__}: {exc}",
            method=config.name,
            **empty,
        )
    reason = "; ".join([r for r in [result.reason, *notes] if r]) or None
    if result.status != "ok":
        return NodeMatches(
            roi=roi, status=result.status, reason=reason, method=config.name, ms=result.ms, **empty
        )
    spot_of = [int(kept[j]) if j >= 0 else None for j in result.spot_of]
    nodes = [(float(points[j, 0]), float(points[j, 1])) if j is not None else None for j in spot_of]
    ms = dict(result.ms)
    ms["total"] = _lap(t0)
    return NodeMatches(
        roi=roi,
        status="ok",
        reason=reason,
        spot_of_led=spot_of,
        confidence=[float(c) for c in result.confidence],
        nodes_px=nodes,
        homography=result.homography.tolist() if result.homography is not None else None,
        center_px=result.center_px,
        method=config.name,
        ms=ms,
    )
