"""Where a control point lies among its code's cycles, from every photo's view of the array together.

A code gives its position only modulo a cycle on each axis (longitude's is about 10 m); the decoder picks the
cycle from the link's prior and where the array appears in its one photo. At 170-220 m, an attitude error of
1.5 deg moves that view by 4.5-6 m, and the observer's gimbal carries a bias that is the same in every photo of a
flight (the hard simulator: 1 deg per axis of bias plus 1 deg of noise per frame), so one photo's cycle choice can
be wrong while it claims 0.999. Here:

- the observer's attitude bias is estimated (``fit_attitude_bias``) from the decoder-accepted photos whose own view
  places their cycle beyond doubt even with the bias unknown (short range), a Gaussian prior on the bias keeping a
  flight with few such photos near zero; its remaining uncertainty widens every view's error;
- every view's error is the attitude error carried through the projection (``view_chi2``: yaw, pitch and roll each
  move the array's image differently, by the photo's geometry), not one isotropic angle;
- a control point's cycle is the one the link's telemetry and all its photos' views support jointly
  (``place``), with its posterior; the consensus confirms only a decisive one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lmuav.geometry import attitude_chi2, attitude_jacobian, geodetic_to_enu, undistort_pixels
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.optical_code import DEFAULT_CODE, WGS84_A, WGS84_F, CodeConfig, CodeError, cycle_positions

Position = tuple[float, float, float]
WGS84_E2 = WGS84_F * (2 - WGS84_F)
"""WGS84's first eccentricity squared."""


@dataclass(frozen=True)
class PlacementConfig:
    attitude_noise_deg: float = 1.0
    """Per-photo attitude error of the observer, each of yaw, pitch and roll (the decoder's ``attitude_sigma_deg``)."""
    attitude_bias_deg: float = 1.0
    """Prior spread of the observer's attitude bias, the same in every photo of a flight, each angle."""
    centre_sigma_px: float = 1.0
    position_sigma_m: float = 0.05
    """Observer position (RTK)."""
    prior_sigma_m: tuple[float, float, float] = (3.0, 3.0, 5.0)
    """The link telemetry's error (east, north, up): its bias drifts by metres, so it counts once per point."""
    cycles_searched: int = 1
    """Neighbouring code cycles tried on each axis."""
    flight_gap_s: float = 900.0
    """An observer's photos this far apart in time belong to different flights, each with its own attitude bias (a
    landing, a new battery, the gimbal re-initialised)."""
    sure_log_odds: float = math.log(1e4)
    """A decoder-accepted photo helps estimate the bias when its view alone, with the bias unknown, prefers its
    cycle to every neighbouring one by this log-likelihood ratio."""
    outlier_chi2: float = 13.8
    """A photo whose view departs from the fitted bias by more (chi-square, 2 degrees of freedom: 0.1 %) is left
    out of the fit (a wrong code, a stray match)."""
    view_outlier_chi2: float = 25.0
    """A view's chi-square is capped here when weighing cycles: a photo whose array centre lies off every cycle
    (a stray match that still read the code) must not outweigh the others."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "prior_sigma_m", tuple(self.prior_sigma_m))  # a list when read back from JSON
        for name in ("attitude_noise_deg", "attitude_bias_deg", "centre_sigma_px", "position_sigma_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class View:
    """Where one photo saw the array: the observer's measured pose, and the array centre's ray (normalised image
    coordinates, distortion removed)."""

    pose: CameraPose
    seen: tuple[float, float]
    fx: float

    @staticmethod
    def of(pose: CameraPose | None, camera: CameraIntrinsics | None, center_px: tuple[float, float] | None) -> View | None:
        if pose is None or camera is None or center_px is None or not all(map(math.isfinite, center_px)):
            return None
        seen = undistort_pixels(center_px, camera).reshape(2)
        if not np.isfinite(seen).all():
            return None
        return View(pose, (float(seen[0]), float(seen[1])), camera.fx)


@dataclass(frozen=True)
class AttitudeBias:
    """The observer's estimated attitude bias (yaw, pitch, roll, degrees) and its covariance (deg^2)."""

    deg: tuple[float, float, float]
    cov: tuple[tuple[float, float, float], ...]
    n_photos: int
    """Photos the estimate rests on (0: the prior alone)."""

    @staticmethod
    def prior(config: PlacementConfig) -> AttitudeBias:
        s2 = config.attitude_bias_deg**2
        return AttitudeBias((0.0, 0.0, 0.0), ((s2, 0.0, 0.0), (0.0, s2, 0.0), (0.0, 0.0, s2)), 0)


def _projection(view: View, positions: np.ndarray, bias_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For positions (k, 3 lon/lat/h): the predicted normalised image points (k, 2) with the bias taken off the
    measured attitude, their derivatives by yaw, pitch and roll (k, 2, 3, per degree) and the ranges (k,)."""
    p = view.pose
    enu = geodetic_to_enu(positions[:, 0], positions[:, 1], positions[:, 2], p.lon, p.lat, p.h).reshape(-1, 3)
    return _projection_enu(view, enu, bias_deg)


def _projection_enu(view: View, enu: np.ndarray, bias_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_projection`` of positions given as (k, 3) ENU metres from the observer."""
    p = view.pose
    pred, jac = attitude_jacobian(enu, *(np.array([p.yaw, p.pitch, p.roll], float) - bias_deg))
    return pred, jac, np.linalg.norm(enu, axis=1)


def _centre_variance(view: View, rng: np.ndarray | float, config: PlacementConfig) -> np.ndarray | float:
    """The part of a view's residual variance (normalised image units squared) that is the same in every direction:
    the array centre's pixel error and the observer's position error at range ``rng``."""
    return (config.centre_sigma_px / view.fx) ** 2 + (config.position_sigma_m / rng) ** 2


def view_chi2(view: View, positions: np.ndarray, bias: AttitudeBias, config: PlacementConfig) -> np.ndarray:
    """Chi-square (k,) of each candidate array position against where the photo saw the array: the residual's
    covariance is the attitude noise and the bias's uncertainty carried through the projection, plus the centre's
    and the observer position's share."""
    return _chi2_of_projection(view, _projection(view, positions, np.asarray(bias.deg)), bias, config)


def _chi2_of_projection(
    view: View, projection: tuple[np.ndarray, np.ndarray, np.ndarray], bias: AttitudeBias, config: PlacementConfig
) -> np.ndarray:
    """``view_chi2`` from the candidates' ``_projection``."""
    pred, jac, rng = projection
    attitude = np.eye(3) * config.attitude_noise_deg**2 + np.asarray(bias.cov)
    iso = _centre_variance(view, rng, config)
    chi2, det = attitude_chi2(np.asarray(view.seen) - pred, jac, attitude, iso)
    # the normalising term of each candidate's Gaussian: the covariance barely differs between cycles metres apart
    return chi2 + np.log(det / det.min()) if np.isfinite(det).all() and det.min() > 0 else chi2


def cycle_candidates(sequence: str, near: Position, code: CodeConfig = DEFAULT_CODE, cycles: int = 1) -> np.ndarray:
    """(n, 3): the code's positions in every combination of cycles around ``near``, the nearest first."""
    axes = list(zip(*cycle_positions(sequence, near, code, cycles), strict=True))
    order = sorted(range(2 * cycles + 1), key=lambda d: abs(d - cycles))
    return np.array([[axes[0][i], axes[1][j], axes[2][k]] for i in order for j in order for k in order])


def _prior_chi2(positions: np.ndarray, prior: Position, config: PlacementConfig) -> np.ndarray:
    d = geodetic_to_enu(positions[:, 0], positions[:, 1], positions[:, 2], *prior).reshape(-1, 3)
    return ((d / np.asarray(config.prior_sigma_m)) ** 2).sum(axis=1)


@dataclass(frozen=True)
class Placement:
    position: Position
    posterior: float
    """Posterior of this cycle against the neighbouring ones, from the telemetry and every view together."""
    n_views: int


def place(
    sequence: str,
    views: list[View],
    bias: list[AttitudeBias],
    prior: Position | None,
    near: Position,
    config: PlacementConfig,
    code: CodeConfig = DEFAULT_CODE,
) -> Placement | None:
    """The code's cycle the telemetry (``prior``, counted once) and the photos' ``views`` (each with its observer's
    ``bias``) support jointly; ``near``: where to look for the cycles (None when the code has no position)."""
    try:
        candidates = cycle_candidates(sequence, near, code, config.cycles_searched)
    except CodeError:
        return None
    chi2 = _prior_chi2(candidates, prior, config) if prior is not None else np.zeros(len(candidates))
    for view, b in zip(views, bias, strict=True):
        chi2 = chi2 + np.minimum(view_chi2(view, candidates, b, config), config.view_outlier_chi2)
    if not np.isfinite(chi2).any():
        return None
    best = int(np.nanargmin(chi2))
    weights = np.exp(-(chi2 - chi2[best]) / 2)
    return Placement(tuple(float(v) for v in candidates[best]), float(1.0 / np.nansum(weights)), len(views))  # type: ignore[arg-type]


def fit_attitude_bias(samples: list[tuple[View, str, Position]], config: PlacementConfig, code: CodeConfig = DEFAULT_CODE) -> AttitudeBias:
    """The observer's attitude bias from decoder-accepted photos (view, code, decoded position).

    A photo is used when its view alone, with the bias unknown (its prior), prefers its decoded cycle to every
    neighbouring one by ``sure_log_odds``; then again with the bias fitted, so that photos the correction makes
    sure join. Maximum a posteriori (the bias prior as a Gaussian), each round linearised at the last estimate
    (the bias is a few degrees), photos beyond ``outlier_chi2`` of the fit left out."""
    estimate = AttitudeBias.prior(config)
    prior_info = np.eye(3) / config.attitude_bias_deg**2
    noise = np.eye(3) * config.attitude_noise_deg**2
    candidates = {}
    for i, (_view, sequence, position) in enumerate(samples):
        try:
            candidates[i] = cycle_candidates(sequence, position, code, 1)
        except CodeError:
            continue
    for _round in range(2):
        b0 = np.asarray(estimate.deg)
        terms = []  # (J, W, r at b0) of each photo sure of its cycle
        for i, cand in candidates.items():
            chi2 = view_chi2(samples[i][0], cand, estimate, config)
            if not (np.isfinite(chi2[0]) and (np.delete(chi2, 0) - chi2[0] >= 2 * config.sure_log_odds).all()):
                continue
            view = samples[i][0]
            pred, jac, rng = _projection(view, cand[:1], b0)
            iso = _centre_variance(view, rng[0], config)
            terms.append((jac[0], np.linalg.inv(jac[0] @ noise @ jac[0].T + np.eye(2) * iso), np.asarray(view.seen) - pred[0]))
        if not terms:
            return estimate
        # r(b) = seen - pred(attitude - b) ~ r0 + J (b - b0); minimise sum r' W r + b' P b, refitting without outliers
        used = terms
        for _refit in range(4):
            info = prior_info + sum(j.T @ w @ j for j, w, _ in used)
            grad = prior_info @ b0 + sum(j.T @ w @ r for j, w, r in used)
            bias = b0 - np.linalg.solve(info, grad)
            kept = [(j, w, r) for j, w, r in terms if (res := r + j @ (bias - b0)) @ w @ res <= config.outlier_chi2]
            if len(kept) == len(used):
                break
            used = kept or used
        estimate = AttitudeBias(
            tuple(float(v) for v in bias),  # type: ignore[arg-type]
            tuple(tuple(float(v) for v in row) for row in np.linalg.inv(info)),
            len(used),
        )
    return estimate


def fit_attitude_scatter(
    samples: list[tuple[View, Position]], bias: AttitudeBias, config: PlacementConfig, floor_deg: float = 0.3
) -> float:
    """The per-photo attitude error (deg, each angle) that best explains, with ``bias`` taken off, where photos of
    known position (view, position) saw the array: maximum likelihood over 0.05 deg steps from ``floor_deg`` to
    ``config.attitude_noise_deg`` (never more: beyond it the prior's value stands), each photo's chi-square capped at
    ``outlier_chi2`` (a wrong code, a stray match)."""
    if not samples:
        return config.attitude_noise_deg
    terms = []
    for view, position in samples:
        pred, jac, rng = _projection(view, np.asarray([position], float), np.asarray(bias.deg))
        iso = _centre_variance(view, rng, config)
        terms.append((np.asarray(view.seen) - pred, jac, iso))
    residual, jac, iso = (np.concatenate(t) for t in zip(*terms, strict=True))
    grid = np.arange(floor_deg, config.attitude_noise_deg + 1e-9, 0.05)
    cost = []
    for sigma in grid:
        chi2, det = attitude_chi2(residual, jac, np.eye(3) * sigma**2 + np.asarray(bias.cov), iso)
        cost.append(float(np.sum(np.minimum(chi2, config.outlier_chi2) + np.log(det))))
    return float(grid[int(np.argmin(cost))]) if np.isfinite(cost).any() else config.attitude_noise_deg


def metres_per_radian(at: Position) -> tuple[float, float]:
    """East and north metres per radian of longitude and latitude on the tangent plane at ``at`` (WGS84's radii of
    curvature at its height): within a millimetre over the tens of metres a code's cycles and a hover span."""
    lat = math.radians(at[1])
    w = 1.0 - WGS84_E2 * math.sin(lat) ** 2
    return (WGS84_A / math.sqrt(w) + at[2]) * math.cos(lat), WGS84_A * (1.0 - WGS84_E2) / w**1.5 + at[2]


def code_view_loglik(
    codes: np.ndarray,
    views: list[View],
    bias: list[AttitudeBias],
    prior: Position | None,
    near: Position,
    config: PlacementConfig,
    code: CodeConfig = DEFAULT_CODE,
) -> np.ndarray:
    """log P(views, telemetry | code) (m,) of each candidate code (``codes``: (m, n_symbols) symbol values, the check
    digit first), up to one constant: ``place``'s chi-square of every cycle around ``near``, marginalised over the
    cycles. The candidates lie metres apart and the observers a hundred or more away, so each lies at its offset from
    ``near`` in one tangent plane (millimetres off at 20 m) and pyproj runs once per view, not once per candidate."""
    codes = np.asarray(codes, dtype=np.int64)
    near_units = np.asarray(near, float) / np.asarray(code.resolution)
    spans = np.cumsum((1, *code.digits))
    k = config.cycles_searched
    units = []  # per axis (m, cycles): the candidate integers minus near's
    for a, modulus in enumerate(code.moduli):
        digits = codes[:, spans[a]:spans[a + 1]]
        low = digits @ (4 ** np.arange(digits.shape[1] - 1, -1, -1))
        quotient = np.round((near_units[a] - low) / modulus)
        units.append((quotient[:, None] + np.arange(-k, k + 1)) * modulus + low[:, None] - near_units[a])
    east_m, north_m = metres_per_radian(near)
    metres = (math.radians(code.resolution[0]) * east_m, math.radians(code.resolution[1]) * north_m, code.resolution[2])
    east, north, up = (u * m for u, m in zip(units, metres, strict=True))
    n = 2 * k + 1
    offsets = np.stack(np.broadcast_arrays(east[:, :, None, None], north[:, None, :, None], up[:, None, None, :]), axis=-1)
    offsets = offsets.reshape(-1, 3)  # (m * n^3, 3) ENU metres from near
    chi2 = np.zeros(len(offsets))
    if prior is not None:
        from_prior = geodetic_to_enu(*near, *prior).reshape(3) + offsets
        chi2 += ((from_prior / np.asarray(config.prior_sigma_m)) ** 2).sum(axis=1)
    for view, b in zip(views, bias, strict=True):
        p = view.pose
        enu = geodetic_to_enu(*near, p.lon, p.lat, p.h).reshape(3) + offsets
        projection = _projection_enu(view, enu, np.asarray(b.deg))
        chi2 += np.minimum(_chi2_of_projection(view, projection, b, config), config.view_outlier_chi2)
    chi2 = chi2.reshape(len(codes), n**3)
    best = chi2.min(axis=1, keepdims=True)
    return -best[:, 0] / 2 + np.log(np.exp(-(chi2 - best) / 2).sum(axis=1))
