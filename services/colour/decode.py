"""From matched LEDs to a verified position: colours -> 19 symbols -> check -> L' -> quotient -> coordinates.

Verification beyond the mod-4 check digit (which passes one random symbol error in four):

- **Projection**: the decoded position, projected into the photo with the observer's pose,
  must land on the matched array centre; the array's size in the image (PnP) must agree
  with the decoded range. Both are tested for the neighbouring code cycles too, so a prior
  that is off by more than half a cycle (the longitude cycle is about 10 m) still yields
  the right quotient, and a cycle choice the evidence cannot settle is not accepted.
- **Prior consistency**: the decoded position must lie within the link's plausible error of the prior.
- **Code error**: each symbol's confidence (the lesser of its colour's and its LED assignment's) becomes a
  measured error rate, and the check digit's filter over all symbols gives the probability that the code read is
  wrong (``reliability.py``); it must be at most ``max_code_error``. The matcher's per-node confidence falls with
  the node's residual, which on the tuning seeds predicts wrong symbols far more weakly than its value says while
  the spot is unambiguous under the refined homography; there it is mapped to the observed error rate (see
  ``assignment_confidence``), elsewhere the node's own confidence counts.

``accepted`` is true only when every test passes; ``check_ok`` is reported on its own.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lmuav.geometry import (
    attitude_chi2,
    attitude_jacobian,
    body_to_enu,
    camera_matrix,
    enu_to_geodetic,
    geodetic_to_enu,
    project_geodetic,
    undistort_pixels,
)
from schemas.led_template import LedTemplate
from schemas.messages import DecodeResult, LightSpot, NodeMatches, TargetTelemetry
from schemas.optical_code import (
    DEFAULT_CODE,
    CodeConfig,
    CodeError,
    check_digit,
    cycle_metres,
    cycle_positions,
)
from schemas.results import repair_note
from services.colour.classify import ClassifyConfig, classify_colours
from services.colour.features import (
    CHROMA,
    N_FEATURES,
    FeatureConfig,
    SpotPixelsError,
    halo_glow,
    light_streak,
    median,
    node_features,
    row_end_directions,
    spot_colour,
)
from services.colour.reliability import (
    SymbolErrorModel,
    arm_tips,
    code_error,
    light_groups,
    lights_seen,
    symbol_error_features,
    true_colour_blocks,
    true_colour_marginals,
)
from services.colour.unmix import UnmixConfig, lights_removed, navigation_lights
from services.matcher import homography as hg


@dataclass(frozen=True)
class VerifyConfig:
    attitude_sigma_deg: float = 1.0
    """Observer attitude error of one photo, each of yaw, pitch and roll (the simulator's and a typical gimbal IMU's:
    0.2-1 deg)."""
    attitude_bias_sigma_deg: float = 1.0
    """The observer's attitude bias, the same in every photo of a flight, each angle: one photo cannot tell it from its
    own error, so both widen the projection's (the hard simulator draws 1 deg of each; the GCP store estimates the
    bias per flight, ``lmuav.placement``). Each angle's error is carried through the photo's projection
    (``attitude_jacobian``): at a steep gimbal pitch, yaw and roll barely move the array's image, pitch fully."""
    attitude_bias_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The flight's attitude bias (yaw, pitch, roll) as fitted from its photos placed beyond doubt, taken off each
    photo's measured attitude (``lmuav.pipeline``: ``lmuav decode``'s second pass)."""
    attitude_bias_cov: tuple[tuple[float, float, float], ...] | None = None
    """That fit's remaining covariance (deg^2), in place of ``attitude_bias_sigma_deg``; None: the bias is unknown."""
    position_sigma_m: float = 0.05
    """Observer position uncertainty (RTK)."""
    centre_sigma_px: float = 1.0
    range_rel_sigma: float = 0.04
    """Relative uncertainty of the range measured from the array's size in the image."""
    gate_sigma: float = 4.0
    """Largest residual, in sigmas, that projection and range may show."""
    prior_sigma_m: tuple[float, float, float] = (3.0, 3.0, 5.0)
    """Expected error of the link's prior (east, north, up), used to weigh the code cycles."""
    prior_gate_m: tuple[float, float] = (15.0, 30.0)
    """Horizontal and vertical distance from the prior beyond which a decode is not believed."""
    cycles_searched: int = 1
    """Neighbouring code cycles tried on each axis."""
    min_cycle_posterior: float = 0.99
    likelihood_min_step_m: float = 1.0
    """Data digits that move the position by at least this much are weighed by where the position would then lie
    (``position_likelihoods``); 0 turns it off."""
    likelihood_near_sigmas: float = 1.0
    """...and digits stepping at least ``likelihood_near_step_m`` too where a step moves the array's image by at least this
    many sigmas of the attitude error (range times the photo's and the bias's attitude sigma): from 30-40 m the
    fitted 0.5 deg tells longitude's 0.61 m, latitude's 0.71 m and height's 0.64 m digits (LEDs 2, 8, 15). Paper tuning
    flights, cached ROI + matches: accepted 685 -> 689, all four within 37 m, none wrong (0.5 m everywhere: 696 with one
    more wrong, two greens read white at 141 m); 0 turns it off."""
    likelihood_near_step_m: float = 0.5
    likelihood_floor: float = 1e-3
    """Least relative likelihood of a digit's value from the position: the prior or the pose may be off beyond their
    sigmas, and the colour must still be able to outweigh them."""


@dataclass(frozen=True)
class DecodeConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    classify: ClassifyConfig = field(default_factory=ClassifyConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    error_model: SymbolErrorModel = field(default_factory=SymbolErrorModel)
    unmix: UnmixConfig = field(default_factory=UnmixConfig)
    """Where navigation lights are seen (``reliability.lights_seen``), the tips beside them are read again with each
    light's fitted share taken out of the crop (``unmix.lights_removed``). Tuning flights (cached ROI + matches; paper
    col11_tune_s110-s119, hard gcp_dev160-167_hard and gcpc_dev_s173-176): accepted right / wrong 301 / 0 -> 306 / 0
    paper, 202 / 2 -> 206 / 2 hard; and only where two lights are fitted clearly (``UnmixConfig.lit_arms``): 306 / 0
    and 206 / 2 -> 207 / 2, tips of flagged unlit frames read wrong 37 -> 36."""
    max_code_error: float = 0.02
    """Largest probability that the code read is wrong (``reliability.code_error``) of an accepted decode. Tuning flights
    (seeds 100-199; 18 paper and 17 hard flights, cached ROI + matches), each half decoded with the error model fitted on
    the other: 0.02 accepts 525 paper (1 wrong) and 284 hard (1 wrong) codes, 0.015 517 (1) and 273 (1), 0.03 542 (2)
    and 302 (3). The paper flights' wrong one (two whites read red at 33 m under 10 px motion blur, 0.003) passes every
    threshold; the hard one (161 m, two reds buried white by the navigation lights at the arm tips, a blue read red) is
    at 0.005."""
    consistent_fraction: float = 0.5
    """A matched spot lies on the refined homography when it is within this fraction of the LED spacing
    of its LED's projection and every other spot is at least 1/fraction times as far from it."""
    residual_weight: float = 0.2
    """On such a node, how much of the matcher's residual term lowers the symbol's confidence: on the
    tuning seeds (100, 101, 120) clear-coloured symbols there were wrong at about 0.2 x (1 - residual term)."""
    min_match_confidence: float = 0.8
    """Every LED's assignment confidence (``assignment_confidence``) must reach this: an LED given another LED's spot
    makes errors in pairs (two swapped LEDs shift the check sum by +d and -d and always pass), which the error model's
    independent symbols do not cover (on the tuning flights 8 of 17,487 symbols were below it)."""
    max_light_streak: float = 0.25
    """``features.light_streak`` (motion blur reaching half an LED spacing) beyond which a frame sends no partial reading:
    a streak that long mixes adjacent LEDs' light along it. A full decode's code error weighs the streak itself (an input
    of the error model); a surer code error that full decodes needed beyond it (0.01) refused right codes only (tuning
    flights 110-119 and the 17 hard gcp_dev160-172_hard, gcpc_dev_s173-176, cached ROI + matches: accepted 299 -> 301
    paper and 298 -> 300 hard codes without it, the wrong ones the same 0 and 3)."""
    position_rounds: int = 3
    """Rounds of weighing the high-order digits by the position they give (``position_likelihoods``), each around the
    digits the last one chose, until they stay; 0: none. A filled decode is weighed too, its hidden digit set by the
    check digit in each round (paper tuning flights, cached ROI + matches: accepted 681 -> 685, none wrong)."""
    fill_hidden_digit: bool = True
    """One hidden data LED is filled from the check digit (results.md); check_ok is then null."""
    accept_filled: bool = True
    """A filled decode has no check digit left, and projection cannot see errors in low-order digits (1e-7 deg is about
    a centimetre): it is accepted only where every symbol read is so sure that the code is right with
    ``max_code_error`` (``reliability.code_error``: any error makes it wrong)."""
    repair_failed_check: bool = True
    """When the check digit fails, the sequence reported is the one that changes the one or two symbols most probably
    wrong given the value the check then needs (``repair_candidates``): one wrong symbol always fails the mod-4 check.
    check_ok stays false (what was read failed) and the decode is never accepted: the check digit that would vouch
    for it has been used up."""
    repair_candidates: int = 8
    """Of this many likeliest repairs the first whose position passes the projection, range and prior checks is
    reported (the likeliest where none does): a wrong change of a high-order digit lands metres off the array. Paper
    tuning flights, cached ROI + matches: right codes 784 -> 793 of 841 (8 and 20 alike; 1: the likeliest alone)."""
    partial_min_leds: int = 14
    """A ``too_few_leds`` frame with at least this many LEDs matched sends a partial reading (``DecodeResult.symbols``,
    None for unmatched LEDs) for the GCP store to vote with; 0 sends none. A partial reading has no check digit, so
    the match itself must be sure: with fewer LEDs the matches on the hard tuning flights (seeds 100, 160-164) were
    mostly stray spots (of 92 frames with 4-13 matched, 9 had every node right), and the per-frame colour model
    (white point, K-Means of the hue plane, confidences from the colours' spread) needs spots of every colour."""
    partial_max_rotation_deg: float = 8.0
    """A partial reading's matched layout may be turned at most this much against the layout the link's yaw and the
    observer's pose predict (decoder-accepted frames on the tuning flights: 7.4 deg at most; matches shifted along
    the arms by one LED: 10-20 deg)."""
    partial_confidence_power: float = 4.0
    """A partial reading's symbol confidence is the full decode's raised to this power: without the check digit's
    filter its symbols are wrong more often at the same confidence (tuning flights, 475 symbols read: 1.6 % wrong at
    0.95-1, 26 % at 0.9-0.95, 53 % at 0.8-0.9, against 3 %, 15 %, 21 % in full decodes); c**4 gives 0.95, 0.73, 0.51."""
    partial_max_residual: float = 0.2
    """... and may depart from that predicted layout (after the best rotation, scale and shift) by at most this
    RMS fraction of the LED spacing (accepted frames: 0.16 at most)."""

    @classmethod
    def with_error_model_file(cls, path: str | Path | None) -> DecodeConfig:
        """The defaults with the symbol error model of ``path`` (``--error-model``; None: the built-in one). A bad
        file is a UserError naming it."""
        return cls(error_model=SymbolErrorModel.from_json(path)) if path else cls()


@dataclass(frozen=True)
class Verification:
    lon: float
    lat: float
    h: float
    quotient_offset: tuple[int, int, int]
    cycle_posterior: float
    projection_sigma: float | None
    reprojection_px: float | None
    range_sigma: float | None
    prior_offset_m: tuple[float, float]
    failures: tuple[str, ...]


def prior_origin(prior: TargetTelemetry, template: LedTemplate) -> tuple[float, float, float]:
    """The array origin's position from the antenna position the link sends, through the lever arm."""
    arm = np.asarray(template.lever_arm_m, dtype=float)
    if not arm.any() or prior.yaw is None:
        return prior.lon, prior.lat, prior.h
    enu = body_to_enu(arm[:2], prior.yaw, z_body=arm[2], pitch_deg=prior.pitch or 0.0, roll_deg=prior.roll or 0.0)
    lon, lat, h = enu_to_geodetic(enu[0], prior.lon, prior.lat, prior.h)
    return float(lon), float(lat), float(h)


def _observed_range(matches: NodeMatches, template: LedTemplate, camera_k: np.ndarray, dist: np.ndarray) -> float | None:
    """Camera-to-origin distance from the matched LEDs' layout (planar PnP)."""
    obj, img = [], []
    xy = template.xy_m()
    for i, p in enumerate(matches.nodes_px):
        if p is not None and i < len(xy):
            obj.append((xy[i, 0], xy[i, 1], 0.0))
            img.append(p)
    if len(obj) < 4:
        return None
    ok, _rvec, tvec = cv2.solvePnP(
        np.asarray(obj, np.float64), np.asarray(img, np.float64), camera_k, dist, flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        return None
    return float(np.linalg.norm(tvec))


def _position_chi2(
    lon: np.ndarray, lat: np.ndarray, h: np.ndarray, matches: NodeMatches, template: LedTemplate,
    prior: tuple[float, float, float], config: VerifyConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, list[str]]:
    """Chi-square of candidate array positions against the prior, the projection into the photo and the array's size
    in it; with the offsets from the prior (ENU, m), the projection and range residuals in sigmas (None without a pose,
    a camera or a matched centre) and why those could not be tested."""
    d_prior = geodetic_to_enu(lon, lat, h, *prior).reshape(-1, 3)
    chi2 = ((d_prior / np.asarray(config.prior_sigma_m)) ** 2).sum(axis=1)
    proj_chi = range_chi = None
    roi = matches.roi
    pose, camera = roi.pose, roi.camera
    failures: list[str] = []
    if pose is None or camera is None:
        failures.append("no observer pose or camera to verify the position against")
    elif matches.center_px is None:
        failures.append("no matched array centre to verify the position against")
    else:
        enu = geodetic_to_enu(lon, lat, h, pose.lon, pose.lat, pose.h).reshape(-1, 3)
        bias = config.attitude_bias_deg
        pred, jac = attitude_jacobian(enu, pose.yaw - bias[0], pose.pitch - bias[1], pose.roll - bias[2])
        k, dist = camera_matrix(camera), np.asarray(camera.dist, float)
        seen = undistort_pixels(matches.center_px, camera).reshape(2)
        rng = np.linalg.norm(enu, axis=1)
        unknown = np.eye(3) * config.attitude_bias_sigma_deg**2
        attitude = np.eye(3) * config.attitude_sigma_deg**2 + (unknown if config.attitude_bias_cov is None else np.asarray(config.attitude_bias_cov))
        iso = (config.position_sigma_m / rng) ** 2 + (config.centre_sigma_px / camera.fx) ** 2
        proj_chi = np.sqrt(attitude_chi2(pred - seen, jac, attitude, iso)[0])
        chi2 = chi2 + proj_chi**2
        observed = _observed_range(matches, template, k, dist)
        if observed is not None:
            range_chi = np.abs(observed - rng) / (config.range_rel_sigma * rng + config.position_sigma_m)
            chi2 = chi2 + range_chi**2
    return chi2, d_prior, proj_chi, range_chi, failures


def position_likelihoods(
    symbols: list[int],
    matches: NodeMatches,
    template: LedTemplate,
    prior: tuple[float, float, float],
    code: CodeConfig,
    config: VerifyConfig,
) -> dict[tuple[int, ...], np.ndarray]:
    """For the data LEDs of each axis whose digits move the position by at least ``likelihood_min_step_m``, the
    likelihood ((4,) per LED, jointly) of their values given where the position would then lie (prior, projection,
    array size: ``_position_chi2``, best over every combination of the axes' neighbouring code cycles), relative to the best and floored at
    ``likelihood_floor``.

    The high-order digits of each axis step by metres (latitude's first 11 m, height's first two 41 and 10 m) while the
    link's prior is good to a few metres: the colour of their LEDs (among them LED 13, beside the rear-left
    navigation light, the most often misread) is then known to the decoder beforehand. One axis's digits are weighed
    together: with one of them misread, another alone would move the position back towards the prior."""
    if not config.likelihood_min_step_m or matches.roi.pose is None or matches.roi.camera is None or matches.center_px is None:
        return {}
    cycle = cycle_metres(prior[1], code)
    least_step = config.likelihood_min_step_m
    if config.likelihood_near_sigmas > 0:
        pose = matches.roi.pose
        bias = config.attitude_bias_sigma_deg**2 if config.attitude_bias_cov is None else float(np.trace(config.attitude_bias_cov)) / 3
        reach = float(np.linalg.norm(geodetic_to_enu(*prior, pose.lon, pose.lat, pose.h))) * math.radians(math.sqrt(config.attitude_sigma_deg**2 + bias))
        least_step = min(least_step, max(config.likelihood_near_step_m, config.likelihood_near_sigmas * reach))
    axes: list[tuple[int, tuple[int, ...], np.ndarray]] = []  # (axis, LEDs, integer step of each one's digit)
    first = 1
    for axis, n in enumerate(code.digits):
        leds = [j for j in range(n) if cycle[axis] / 4 ** (j + 1) >= least_step]
        if leds:
            axes.append((axis, tuple(first + j for j in leds), np.array([4 ** (n - 1 - j) for j in leds], dtype=np.float64)))
        first += n
    if not axes:
        return {}
    s = config.cycles_searched
    cycles = np.array(cycle_positions("".join(str(v) for v in symbols), prior, code, s))
    # each axis's digits are tried in every combination of the three axes' cycles, not only in the others' best one: a
    # misread digit of one axis (height's 10 m) can move another's best cycle (longitude's is 10 m long), and the right
    # digits would then be judged in the wrong cycle (paper tuning flight 111 frame 16: a right latitude digit and a
    # right height digit moved to compensate for a misread one, the code then passing its check, accepted and wrong)
    offsets = np.array(list(itertools.product(range(2 * s + 1), repeat=3)))
    combos = cycles[offsets, [0, 1, 2]]  # (combinations, 3)
    points, sizes = [], []
    for axis, leds, steps in axes:
        values = np.array(list(itertools.product(range(4), repeat=len(leds))), dtype=np.float64)  # (4**k, k)
        move = ((values - [symbols[led] for led in leds]) @ steps) * code.resolution[axis]
        trial = np.repeat(combos[None], len(values), axis=0)  # (4**k, combinations, 3)
        trial[:, :, axis] += move[:, None]
        points.append(trial.reshape(-1, 3))
        sizes.append(len(values))
    chi2 = _position_chi2(*np.concatenate(points).T, matches, template, prior, config)[0]
    best = np.nanmin(chi2.reshape(-1, len(combos)), axis=1)
    out: dict[tuple[int, ...], np.ndarray] = {}
    start = 0
    for (_axis, leds, _steps), size in zip(axes, sizes, strict=True):
        part = best[start : start + size]
        start += size
        rel = np.exp(-(part - np.nanmin(part)) / 2) if np.isfinite(part).any() else np.ones(len(part))
        out[leds] = np.maximum(np.where(np.isfinite(rel), rel, 0.0), config.likelihood_floor).reshape((4,) * len(leds))
    return out


def verify_position(
    sequence: str,
    matches: NodeMatches,
    template: LedTemplate,
    prior: tuple[float, float, float],
    code: CodeConfig,
    config: VerifyConfig,
) -> Verification:
    """Recover the position over the neighbouring code cycles and weigh each against projection, range and prior."""
    roi = matches.roi
    s = config.cycles_searched
    offsets = list(itertools.product(range(-s, s + 1), repeat=3))
    cycles = np.array(cycle_positions(sequence, prior, code, s))
    lon, lat, h = (cycles[[o[axis] + s for o in offsets], axis] for axis in range(3))
    chi2, d_prior, proj_chi, range_chi, failures = _position_chi2(lon, lat, h, matches, template, prior, config)
    proj_sigma = range_sigma = reproj = None
    pose, camera = roi.pose, roi.camera
    best = int(np.nanargmin(chi2))
    weights = np.exp(-(chi2 - chi2[best]) / 2)
    posterior = float(1.0 / np.nansum(weights))
    if proj_chi is not None:
        proj_sigma = float(proj_chi[best])
        px, _ = project_geodetic(lon[best], lat[best], h[best], pose, camera)
        reproj = float(np.linalg.norm(px[0] - np.asarray(matches.center_px))) if np.isfinite(px).all() else None
        if not proj_sigma <= config.gate_sigma:
            failures.append(f"decoded position projects {reproj or float('nan'):.0f} px ({proj_sigma:.1f} sigma) from the array centre")
    if range_chi is not None:
        range_sigma = float(range_chi[best])
        if not range_sigma <= config.gate_sigma:
            failures.append(f"array size gives a range {range_sigma:.1f} sigma off the decoded one")
    horiz = float(np.hypot(*d_prior[best, :2]))
    vert = float(abs(d_prior[best, 2]))
    if horiz > config.prior_gate_m[0] or vert > config.prior_gate_m[1]:
        failures.append(f"decoded position is {horiz:.1f} m across and {vert:.1f} m up/down from the prior")
    if posterior < config.min_cycle_posterior:
        failures.append(f"code cycle ambiguous (posterior {posterior:.3f})")
    return Verification(
        lon=float(lon[best]),
        lat=float(lat[best]),
        h=float(h[best]),
        quotient_offset=offsets[best],
        cycle_posterior=posterior,
        projection_sigma=proj_sigma,
        reprojection_px=reproj,
        range_sigma=range_sigma,
        prior_offset_m=(horiz, vert),
        failures=tuple(failures),
    )


def assignment_confidence(matches: NodeMatches, template: LedTemplate, config: DecodeConfig) -> list[float]:
    """How sure each LED's reading is as far as its spot assignment goes (0..1, one per LED).

    The matcher's node confidence is the node's residual under the homography through a
    Gaussian, times frame-wide factors (symmetry hypothesis, orientation agreement). The
    frame-wide part is bounded below by the best node's confidence and is kept whole. The
    residual part, for a spot within ``consistent_fraction`` of the LED spacing of its LED's
    projection with no other spot nearer than 1/``consistent_fraction`` times its own
    distance (it cannot be another LED's), is mapped to how often such symbols are read
    wrong: ``1 - residual_weight * (1 - residual part)``. Other nodes keep the matcher's confidence.
    """
    n = template.n_leds
    conf = [float(c) for c in matches.confidence] + [1.0] * (n - len(matches.confidence))
    spots = matches.roi.spots
    if matches.homography is None or len(spots) < 2:
        return conf
    pred = hg.apply(np.asarray(matches.homography, float), template.xy_units())
    if not np.isfinite(pred).all():
        return conf
    spacing = node_spacing_px([tuple(p) for p in pred])
    pts = np.array([(s.x, s.y) for s in spots], float)
    matched = [i for i, j in enumerate(matches.spot_of_led[:n]) if j is not None and 0 <= j < len(spots)]
    frame_wide = max((conf[i] for i in matched), default=0.0)
    if frame_wide <= 0.0:
        return conf
    for i in matched:
        d = np.linalg.norm(pts - pred[i], axis=1)
        own = float(d[matches.spot_of_led[i]])
        d[matches.spot_of_led[i]] = np.inf
        if own <= config.consistent_fraction * min(spacing, float(d.min())):
            residual_part = min(conf[i] / frame_wide, 1.0)
            conf[i] = frame_wide * (1.0 - config.residual_weight * (1.0 - residual_part))
    return conf


def _disc_pixels(spot: LightSpot) -> np.ndarray:
    r = max(1.0, math.sqrt(max(spot.area, 1.0) / math.pi))
    ri = int(math.ceil(r))
    ys, xs = np.mgrid[-ri : ri + 1, -ri : ri + 1]
    keep = xs**2 + ys**2 <= r * r
    return np.column_stack([xs[keep] + round(spot.x), ys[keep] + round(spot.y)])


def node_spacing_px(nodes: list[tuple[float, float]]) -> float:
    """The LED spacing in the image: median distance from each matched node to its nearest neighbour."""
    pts = np.asarray(nodes, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return 4.0
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))


def _undisplaced_nodes(
    matches: NodeMatches,
    template: LedTemplate,
    indices: list[int],
    nodes: np.ndarray,
    ends: list[np.ndarray | None],
    centroids: np.ndarray,
    spacing: float,
    config: FeatureConfig,
) -> tuple[np.ndarray, list[np.ndarray | None], np.ndarray]:
    """Nodes whose spot centroid is pulled outwards away from the LED's projection under the homography
    (FeatureConfig.displaced_*) are re-centred on the projection and read from the half facing away from the pull
    (``centroids`` is updated in place so the node's own spot stays its own)."""
    proj = hg.apply(np.asarray(matches.homography, dtype=np.float64), np.array([template.leds[i].xy for i in indices], dtype=np.float64))
    pull = nodes - proj
    size = np.linalg.norm(pull, axis=1)
    outward = proj - proj.mean(axis=0)
    cos_out = (pull * outward).sum(axis=1) / np.maximum(size * np.linalg.norm(outward, axis=1), 1e-12)
    moved = (size > config.displaced_fraction * spacing) & (cos_out >= config.displaced_min_cos)
    ends = list(ends)
    for k in np.flatnonzero(moved):
        centroids[matches.spot_of_led[indices[k]]] = proj[k]
        ends[k] = pull[k] / size[k]
    return np.where(moved[:, None], proj, nodes), ends, np.where(moved, config.displaced_cut_px, config.end_cut_px)


def _away_from_lights(
    matches: NodeMatches,
    template: LedTemplate,
    nodes: np.ndarray,
    ends: list[np.ndarray | None],
    cut_px: np.ndarray,
    spacing: float,
    config: FeatureConfig,
) -> tuple[list[np.ndarray | None], np.ndarray]:
    """Nodes within ``light_side_reach`` spacings of a navigation light's projection (one per arm, at
    ``light_radius_m``, under the matcher's homography) are read from the half facing away from it."""
    tips: dict[str, np.ndarray] = {}
    for led in template.leds:
        if led.arm is not None and np.linalg.norm(led.xy) > np.linalg.norm(tips.get(led.arm, np.zeros(2))):
            tips[led.arm] = np.asarray(led.xy, dtype=np.float64)
    if not tips:
        return ends, cut_px
    units = np.array([t / np.linalg.norm(t) * (config.light_radius_m / template.unit_m) for t in tips.values()])
    lights = hg.apply(np.asarray(matches.homography, dtype=np.float64), units)
    toward = lights[None] - nodes[:, None]  # (L, lights, 2)
    dist = np.linalg.norm(toward, axis=2)
    nearest = dist.argmin(axis=1)
    ends, cut_px = list(ends), np.asarray(cut_px, dtype=np.float64).copy()
    for k in np.flatnonzero(dist[np.arange(len(nodes)), nearest] < config.light_side_reach * spacing):
        d = toward[k, nearest[k]]
        ends[k] = d / max(float(np.linalg.norm(d)), 1e-9)
        cut_px[k] = min(cut_px[k], config.end_cut_px)
    return ends, cut_px


def led_features(matches: NodeMatches, config: FeatureConfig, template: LedTemplate | None = None) -> tuple[list[int], np.ndarray]:
    """Template indices with a matched spot, and their colour descriptors (paper 2.4.3)."""
    roi = matches.roi
    if roi.crop is None or roi.crop_origin is None or not roi.crop_width or not roi.crop_height:
        raise SpotPixelsError("the ROI carries no crop to read colours from")
    need = roi.crop_width * roi.crop_height * 3
    if len(roi.crop) != need:
        raise SpotPixelsError(f"ROI crop holds {len(roi.crop)} bytes, {roi.crop_width}x{roi.crop_height}x3 = {need} expected")
    crop = np.frombuffer(roi.crop, np.uint8).reshape(roi.crop_height, roi.crop_width, 3)
    matched = []
    for led, spot_index in enumerate(matches.spot_of_led):
        if spot_index is None:
            continue
        if not 0 <= spot_index < len(roi.spots):
            raise SpotPixelsError(f"LED {led} is matched to spot {spot_index}, but the ROI has {len(roi.spots)} spots")
        matched.append((led, roi.spots[spot_index]))
    spacing = node_spacing_px([(s.x, s.y) for _, s in matched])
    centroids = np.array([(s.x, s.y) for s in roi.spots], dtype=np.float64).reshape(-1, 2)
    ends = row_end_directions(np.array([(s.x, s.y) for _, s in matched]), spacing) if config.inner_half_at_ends else [None] * len(matched)
    indices = [led for led, _ in matched]
    if config.mask == "node":
        nodes = np.array([(s.x, s.y) for _, s in matched], dtype=np.float64).reshape(-1, 2)
        cut_px = None
        if template is not None and matches.homography is not None and config.displaced_fraction > 0:
            nodes, ends, cut_px = _undisplaced_nodes(matches, template, indices, nodes, ends, centroids, spacing, config)
            if config.light_radius_m > 0:
                ends, cut_px = _away_from_lights(matches, template, nodes, ends, cut_px, spacing, config)
        try:
            feats = node_features(crop, roi.crop_origin, nodes, spacing, config, centroids, ends, cut_px)
        except SpotPixelsError as exc:
            raise SpotPixelsError(f"LED {indices[exc.node or 0]}: {exc}") from exc
        return indices, feats.reshape(-1, N_FEATURES)
    rows = []
    for led, spot in matched:
        try:
            rows.append(spot_colour(spot.pixels if spot.pixels else _disc_pixels(spot), crop, roi.crop_origin, config).features)
        except SpotPixelsError as exc:
            raise SpotPixelsError(f"LED {led}: {exc}") from exc
    return indices, np.asarray(rows, dtype=np.float64).reshape(-1, N_FEATURES)


def decode_matches(
    matches: NodeMatches,
    template: LedTemplate,
    *,
    code: CodeConfig = DEFAULT_CODE,
    config: DecodeConfig = DecodeConfig(),
) -> DecodeResult:
    """Read, check, recover and verify the code of one frame's matched LEDs. Never raises on bad input."""
    start = time.perf_counter()
    roi = matches.roi
    stage_ms = {**{f"roi.{k}": v for k, v in roi.ms.items()}, **{f"matcher.{k}": v for k, v in matches.ms.items()}}
    result = DecodeResult(
        frame=roi.frame,
        vehicle=roi.vehicle,
        observer=roi.observer,
        index=roi.index,
        t=roi.t,
        status="error",
        leds_detected=len(roi.spots),
        roi=roi.roi,
        nodes_px=list(matches.nodes_px) if matches.nodes_px else [None] * template.n_leds,
        center_px=matches.center_px,
        deployment_id=roi.prior.deployment_id if roi.prior else None,
        pose=roi.pose,
        camera=roi.camera,
    )
    try:
        _decode_into(result, matches, template, code, config)
    except (SpotPixelsError, CodeError, ValueError, cv2.error) as exc:
        result.status, result.accepted = "error", False
        result.reason = f"colour decoding failed: {exc}"
    colour_ms = (time.perf_counter() - start) * 1000
    stage_ms["colour"] = colour_ms
    result.stage_ms = stage_ms
    result.ms = _total_ms(roi.ms) + _total_ms(matches.ms) + colour_ms
    return result


def repair_candidates(symbols: list[int], truth: dict[int, np.ndarray], limit: int = 1) -> list[tuple[float, list[tuple[int, int]]]]:
    """The ``limit`` likeliest ways to make a failed check pass by changing one or two read symbols, best first: (odds,
    [(LED, new value), ...]). Each change "read this, was that" is as likely as ``truth`` (LED -> probability of each
    true colour: the error model's rate spread by how often a wrong reading of its colour came from each value,
    ``reliability.true_colour_blocks``) says against the value read, two changes as the product of theirs. For one
    changed symbol the check digit fixes the only value it could have had, for two the second's given the first's. A
    greenish white needing to be green outweighs a slightly less sure white needing to be red; two whites leaning
    hard towards blue and green outweigh one sure symbol."""
    leds = sorted(truth)
    odds = {i: truth[i] / max(float(truth[i][symbols[i]]), 1e-12) for i in leds}
    shift = (symbols[0] - sum(symbols[1:])) % 4  # what the changes must add to the data digits, less the check digit's

    def needed(led: int, rest: int) -> int:
        """The value of ``led`` that leaves the check passing when the other changes shift the sum by ``rest``."""
        return (symbols[0] - shift + rest) % 4 if led == 0 else (symbols[led] + shift - rest) % 4

    found: list[tuple[float, list[tuple[int, int]]]] = []
    for k, i in enumerate(leds):
        found.append((float(odds[i][needed(i, 0)]), [(i, needed(i, 0))]))
        for v in range(4):
            if v == symbols[i]:
                continue
            rest = (symbols[i] - v) % 4 if i == 0 else (v - symbols[i]) % 4
            for j in leds[k + 1 :]:
                w = needed(j, rest)
                if w != symbols[j]:
                    found.append((float(odds[i][v] * odds[j][w]), [(i, v), (j, w)]))
    found.sort(key=lambda c: -c[0])
    return found[: max(limit, 1)]


def _total_ms(ms: dict[str, float]) -> float:
    return float(ms["total"]) if "total" in ms else float(sum(ms.values()))


def layout_offset(matches: NodeMatches, template: LedTemplate) -> tuple[float, float] | None:
    """How the matched nodes depart from the LED layout the link's prior (position, yaw, attitude) and the observer's
    pose predict: (rotation in degrees, RMS residual in LED spacings) after the best similarity transform (the
    prior's position error moves and scales the layout, its yaw error turns it). None without a pose, a yaw or
    four nodes."""
    roi, prior = matches.roi, matches.roi.prior
    if roi.pose is None or roi.camera is None or prior is None or prior.yaw is None:
        return None
    index = [i for i, p in enumerate(matches.nodes_px[: template.n_leds]) if p is not None]
    if len(index) < 4:
        return None
    body = body_to_enu(template.xy_m()[index], prior.yaw, pitch_deg=prior.pitch or 0.0, roll_deg=prior.roll or 0.0)
    lon, lat, h = enu_to_geodetic(body, *prior_origin(prior, template)).T
    predicted, _ = project_geodetic(lon, lat, h, roi.pose, roi.camera)
    if not np.isfinite(predicted).all():
        return None
    seen = np.asarray([matches.nodes_px[i] for i in index], dtype=np.float64)
    a, b = predicted - predicted.mean(axis=0), seen - seen.mean(axis=0)
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    similarity = (np.conj(za) @ zb) / max(float(np.real(np.conj(za) @ za)), 1e-12)
    residual = float(np.sqrt(np.mean(np.abs(zb - similarity * za) ** 2)))
    return math.degrees(float(np.angle(similarity))), residual / node_spacing_px([tuple(p) for p in seen])


def _partial_reading_sure(matches: NodeMatches, template: LedTemplate, n_matched: int, config: DecodeConfig) -> bool:
    """Whether a too_few_leds frame's matches are sure enough to send their symbols without a check digit."""
    if not config.partial_min_leds or n_matched < config.partial_min_leds or matches.status != "ok":
        return False
    offset = layout_offset(matches, template)
    if offset is None or abs(offset[0]) > config.partial_max_rotation_deg or offset[1] > config.partial_max_residual:
        return False
    roi = matches.roi
    if roi.crop is None or roi.crop_origin is None or len(roi.crop) != (roi.crop_width or 0) * (roi.crop_height or 0) * 3:
        return False
    return _light_streak_of(matches, template.n_leds) <= config.max_light_streak


def _light_streak_of(matches: NodeMatches, n_leds: int) -> float:
    """``features.light_streak`` over the matched LEDs in the ROI's colour crop."""
    roi = matches.roi
    nodes = np.array([p for p in matches.nodes_px[:n_leds] if p is not None], dtype=np.float64)
    crop = np.frombuffer(roi.crop, np.uint8).reshape(roi.crop_height, roi.crop_width, 3)
    return light_streak(crop, roi.crop_origin, nodes, node_spacing_px([tuple(p) for p in nodes]))


@dataclass
class _Reading:
    """The symbols read off one frame's matched LEDs (0 with confidence 0 where an LED has no spot)."""

    indices: list[int]
    symbols: list[int]
    confidence: list[float]
    """The lesser of the colour's and the LED assignment's confidence."""
    colour_confidence: list[float]
    match_confidence: list[float]
    hue_agrees: list[bool]
    """Whether the LED's own hue names its cluster's colour (classify.ColourLabels.hue_agrees)."""
    radius: list[float]
    """How coloured the LED's light is (classify.ColourLabels.radius)."""
    nearest_hue: list[int]
    """The colour whose hue lies nearest the LED's (classify.ColourLabels.nearest_hue)."""


def _symbol_errors(
    matches: NodeMatches, template: LedTemplate, reading: _Reading, model: SymbolErrorModel, streak: float
) -> dict[int, float]:
    """Each read LED's probability of being wrong (reliability.SymbolErrorModel), by LED index (``streak``: the frame's
    ``features.light_streak``)."""
    rates = model.rates(_symbol_error_inputs(matches, template, reading, model, streak))
    return dict(zip(reading.indices, rates.tolist(), strict=True))


def symbol_error_rows(
    matches: NodeMatches, template: LedTemplate, config: DecodeConfig = DecodeConfig()
) -> tuple[list[int], list[int], np.ndarray]:
    """The LEDs read off one fully matched frame, the symbols read and the error model's inputs of each
    (``reliability.symbol_error_features``), exactly as ``decode_matches`` computes them: what a refit of the model
    (``benchmarks/bench_fit_symbol_errors.py``) learns from."""
    spot_of_led = (list(matches.spot_of_led) + [None] * template.n_leds)[: template.n_leds]
    reading = _read_symbols(matches, template, spot_of_led, config)
    features = _symbol_error_inputs(matches, template, reading, config.error_model, _light_streak_of(matches, template.n_leds))
    return reading.indices, [reading.symbols[i] for i in reading.indices], features


def _symbol_error_inputs(
    matches: NodeMatches, template: LedTemplate, reading: _Reading, model: SymbolErrorModel, streak: float
) -> np.ndarray:
    indices = reading.indices
    nodes = [tuple(matches.nodes_px[i]) for i in indices if i < len(matches.nodes_px) and matches.nodes_px[i] is not None]
    spacing = node_spacing_px(nodes)
    tips = arm_tips(template.xy_units(), model)
    predicted = _predicted_leds(matches, template)
    beside = predicted is not None and _lights_beside(matches, predicted, tips, spacing, model)
    roi = matches.roi
    crop = np.frombuffer(roi.crop, np.uint8).reshape(roi.crop_height, roi.crop_width, 3)
    glow = halo_glow(crop, roi.crop_origin, np.array(nodes, dtype=np.float64), spacing) if nodes else 0.0
    return symbol_error_features(
        np.array([reading.symbols[i] for i in indices]),
        np.array([reading.confidence[i] for i in indices]),
        np.array([reading.hue_agrees[i] for i in indices]),
        tips[indices],
        spacing,
        beside,
        model,
        glow,
        np.array([reading.radius[i] for i in indices]),
        np.array([reading.nearest_hue[i] for i in indices]),
        streak,
    )


def _read_symbols(matches: NodeMatches, template: LedTemplate, spot_of_led: list[int | None], config: DecodeConfig) -> _Reading:
    matches = matches.model_copy(update={"spot_of_led": spot_of_led})
    indices, feats = led_features(matches, config.features, template)
    reading = _reading_of(matches, template, indices, feats, config)
    if not config.unmix.enabled or config.features.light_radius_m <= 0:
        return reading
    predicted = _predicted_leds(matches, template)
    if predicted is None:
        return reading
    spacing = node_spacing_px([tuple(p) for p in predicted])
    tips = arm_tips(template.xy_units(), config.error_model)
    if not _lights_beside(matches, predicted, tips, spacing, config.error_model):
        return reading
    crop = np.frombuffer(matches.roi.crop, np.uint8).reshape(matches.roi.crop_height, matches.roi.crop_width, 3)
    spots = matches.roi.spots
    chroma = feats[:, CHROMA]
    whites = chroma[np.linalg.norm(chroma - 1 / 3, axis=1) < config.classify.white_shift]
    cleaned = lights_removed(
        crop,
        matches.roi.crop_origin,
        np.asarray(matches.homography, dtype=np.float64),
        template,
        {i: np.array([spots[spot_of_led[i]].x, spots[spot_of_led[i]].y]) for i in indices},
        spacing,
        median(whites) if len(whites) else np.full(3, 1 / 3),
        config.features.light_radius_m,
        config.unmix,
    )
    if cleaned is None:
        return reading
    unmixed = matches.model_copy(update={"roi": matches.roi.model_copy(update={"crop": cleaned.tobytes()})})
    new = _reading_of(unmixed, template, *led_features(unmixed, config.features, template), config)
    # only the tips beside the lights are read again (the other LEDs' readings and confidences stay the plain ones,
    # which the error model and the GCP store are fitted on); the fit cannot vouch for a tip it leaves as read, so
    # its confidence stays the plain reading's at most (a surer wrong tip accepted a wrong code on the hard flights)
    for tip, _place, _colour in navigation_lights(template, config.features.light_radius_m, config.unmix):
        if tip not in indices:
            continue
        if new.symbols[tip] == reading.symbols[tip]:
            new.confidence[tip] = min(new.confidence[tip], reading.confidence[tip])
            new.colour_confidence[tip] = min(new.colour_confidence[tip], reading.colour_confidence[tip])
        for values, unmixed_values in zip(_per_led_fields(reading), _per_led_fields(new), strict=True):
            values[tip] = unmixed_values[tip]
    return reading


def _per_led_fields(reading: _Reading) -> list[list]:
    """The reading's per-LED lists (the LED assignment's confidence left out: reading again does not move it)."""
    return [reading.symbols, reading.confidence, reading.colour_confidence, reading.hue_agrees, reading.radius, reading.nearest_hue]


def _predicted_leds(matches: NodeMatches, template: LedTemplate) -> np.ndarray | None:
    """The template's LEDs in the image under the frame's homography (None: no homography, or one sending some LED
    to infinity)."""
    if matches.homography is None:
        return None
    predicted = hg.apply(np.asarray(matches.homography, dtype=np.float64), template.xy_units())
    return predicted if np.isfinite(predicted).all() else None


def _lights_beside(
    matches: NodeMatches, predicted: np.ndarray, tips: np.ndarray, spacing: float, model: SymbolErrorModel
) -> bool:
    """``reliability.lights_seen`` of the frame's spots and LED assignment (``predicted``: ``_predicted_leds``)."""
    spots = np.array([(s.x, s.y) for s in matches.roi.spots], dtype=np.float64)
    return lights_seen(spots, list(matches.spot_of_led), predicted, tips, spacing, model)


def _reading_of(matches: NodeMatches, template: LedTemplate, indices: list[int], feats: np.ndarray, config: DecodeConfig) -> _Reading:
    n = template.n_leds
    labels = classify_colours(feats, config.classify)
    reading = _Reading(
        indices, [0] * n, [0.0] * n, [0.0] * n, assignment_confidence(matches, template, config), [False] * n, [0.0] * n, [1] * n
    )
    for k, (led, sym, conf, agrees) in enumerate(zip(indices, labels.symbols, labels.confidence, labels.hue_agrees, strict=True)):
        reading.symbols[led] = int(sym)
        reading.hue_agrees[led] = bool(agrees)
        reading.radius[led] = float(labels.radius[k])
        reading.nearest_hue[led] = int(labels.nearest_hue[k])
        reading.colour_confidence[led] = float(conf)
        reading.confidence[led] = float(min(conf, reading.match_confidence[led]))
    return reading


def _decode_into(
    result: DecodeResult, matches: NodeMatches, template: LedTemplate, code: CodeConfig, config: DecodeConfig
) -> None:
    roi = matches.roi
    if matches.status in ("no_target", "error"):
        result.status, result.reason = matches.status, matches.reason or roi.reason
        return
    n = template.n_leds
    if n != code.n_symbols:
        raise ValueError(f"template {template.name} has {n} LEDs but the code needs {code.n_symbols}")
    spot_of_led = list(matches.spot_of_led) + [None] * (n - len(matches.spot_of_led))
    hidden = [i for i, s in enumerate(spot_of_led[:n]) if s is None]
    fill = config.fill_hidden_digit and len(hidden) == 1 and hidden[0] != 0
    if hidden and not fill:
        result.status = "too_few_leds"
        result.reason = matches.reason or f"{len(hidden)} of {n} LEDs not matched (indices {hidden[:6]})"
        if _partial_reading_sure(matches, template, n - len(hidden), config):
            try:
                reading = _read_symbols(matches, template, spot_of_led[:n], config)
            except (SpotPixelsError, ValueError, cv2.error):  # no partial reading; the frame's line stays as it is
                return
            result.symbols = [s if led not in hidden else None for led, s in enumerate(reading.symbols)]
            result.symbol_confidence = [round(c**config.partial_confidence_power, 4) for c in reading.confidence]
        return
    reading = _read_symbols(matches, template, spot_of_led[:n], config)
    indices, symbols, confidence = reading.indices, reading.symbols, reading.confidence
    colour_conf, match_conf = reading.colour_confidence, reading.match_confidence
    read = list(symbols)
    streak = _light_streak_of(matches, n)
    errors = _symbol_errors(matches, template, reading, config.error_model, streak)
    groups = light_groups(template.xy_units(), config.error_model)
    # where a wrong white's true colour lies (not in the position's weighing: there a wrong lean would outvote the
    # position, where the plain confusion lets it decide)
    towards = {led: reading.nearest_hue[led] for led in indices}
    likelihood: dict[tuple[int, ...], np.ndarray] = {}
    notes: list[str] = []
    blocks = true_colour_blocks(read, errors, config.error_model, groups, likelihood)
    # each axis's digits are weighed with the others' as they stand, so a wrong digit of one axis (the projection's
    # errors are not independent per axis) can mislead another's: weighed again around the digits the position moved
    def filled(values: list[int]) -> list[int]:
        """``values`` with the hidden LED's digit set by the check digit (where one is filled)."""
        if fill:
            values[hidden[0]] = (values[0] - sum(values[1:]) + values[hidden[0]]) % 4
        return values

    for _ in range(config.position_rounds if roi.prior is not None else 0):
        likelihood = position_likelihoods(filled(symbols), matches, template, prior_origin(roi.prior, template), code, config.verify)
        blocks = true_colour_blocks(read, errors, config.error_model, groups, likelihood)
        best = list(read)
        for leds, joint in blocks:
            if any(led in lk for lk in likelihood for led in leds):
                for led, value in zip(leds, np.unravel_index(int(np.argmax(joint)), joint.shape), strict=True):
                    best[led] = int(value)
        if filled(best) == symbols:
            break
        symbols[:] = best
    moved = [led for led in indices if symbols[led] != read[led] and not (fill and led == hidden[0])]
    notes += [f"symbol {led} read {read[led]}, {symbols[led]} by the position it gives" for led in moved]
    truth = true_colour_marginals(blocks)
    for led in moved:
        confidence[led] = float(truth[led][symbols[led]])
    if fill:
        filled(symbols)
        confidence[hidden[0]] = min(confidence[i] for i in indices)
    sequence = "".join(str(s) for s in symbols)
    result.sequence = sequence
    result.symbol_confidence = [round(c, 4) for c in confidence]
    result.status = "decoded"
    result.check_ok = None if fill else symbols[0] == check_digit(sequence[1:])

    failures: list[str] = []
    if result.check_ok is False:
        failures.append(f"check digit mismatch (shown {symbols[0]}, data give {check_digit(sequence[1:])})")
        if config.repair_failed_check:
            leaning = true_colour_marginals(true_colour_blocks(read, errors, config.error_model, groups, likelihood, towards))
            candidates = repair_candidates(symbols, leaning, config.repair_candidates if roi.prior is not None else 1)
            change = candidates[0][1]
            if roi.prior is not None and len(candidates) > 1:
                # the likeliest repair whose position lands where the array is seen (a change of the check digit or of
                # a low-order digit does not move it: those keep their order)
                origin = prior_origin(roi.prior, template)

                def lands(trial: list[tuple[int, int]]) -> bool:
                    repaired = list(symbols)
                    for led, value in trial:
                        repaired[led] = value
                    return not verify_position("".join(map(str, repaired)), matches, template, origin, code, config.verify).failures

                change = next((trial for _odds, trial in candidates if lands(trial)), change)
            result.read_sequence = sequence
            for led, value in change:
                failures.append(repair_note(led, confidence[led], symbols[led], value))
                symbols[led] = value
            sequence = "".join(str(v) for v in symbols)
            result.sequence = sequence
    if fill and not config.accept_filled:
        failures.append(f"LED {hidden[0]} hidden: its digit was filled from the check digit, so nothing checks the code")
    unsure_match = min(indices, key=lambda i: match_conf[i])
    if match_conf[unsure_match] < config.min_match_confidence:
        failures.append(
            f"symbol {unsure_match} LED match uncertain (confidence {match_conf[unsure_match]:.2f} < {config.min_match_confidence:.2f})"
        )
    if result.check_ok is not False:
        result.code_error = round(
            code_error(symbols, errors, filled=fill, model=config.error_model, groups=groups, likelihood=likelihood, read=read,
                       towards=towards),
            6,
        )
        if result.code_error > config.max_code_error:
            weakest = min(truth, key=lambda i: truth[i][symbols[i]])
            doubt = "LED match uncertain" if match_conf[weakest] < colour_conf[weakest] else "colour unclear"
            failures.append(
                f"code wrong with probability {result.code_error:.4f} > {config.max_code_error} (least sure: symbol {weakest}, "
                f"{doubt}, confidence {confidence[weakest]:.2f})"
            )
    if roi.prior is None:
        failures.append("no telemetry prior to recover the position")
        result.reason = "; ".join(failures)
        return
    verification = verify_position(sequence, matches, template, prior_origin(roi.prior, template), code, config.verify)
    result.lon, result.lat, result.h = verification.lon, verification.lat, verification.h
    result.reprojection_px = verification.reprojection_px
    result.cycle_posterior = round(verification.cycle_posterior, 4)
    failures.extend(verification.failures)
    result.accepted = not failures and result.check_ok is not False
    if fill:
        notes.append(f"LED {hidden[0]} hidden, its digit filled from the check digit")
    if failures or notes:
        result.reason = "; ".join(failures + notes)
