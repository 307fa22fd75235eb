"""Homographies between the template (units) and the image (pixels): RANSAC, guided matching, symmetries."""

from __future__ import annotations

import functools
import math
import statistics
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from services.matcher.graphs import cross_squared_distances, triangle_orientation


def apply(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = points @ h[:, :2].T + h[:, 2]
    w = p[:, 2:3]
    if w.all():  # the usual case, without the cost of an errstate context
        return p[:, :2] / w
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / w


def jacobian(h: np.ndarray, point: np.ndarray) -> np.ndarray:
    """d(image px)/d(template units) of ``h`` at ``point``."""
    x, y = float(point[0]), float(point[1])
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = h.tolist()
    w = h20 * x + h21 * y + h22
    u = (h00 * x + h01 * y + h02) / w
    v = (h10 * x + h11 * y + h12) / w
    return np.array([[(h00 - u * h20) / w, (h01 - u * h21) / w], [(h10 - v * h20) / w, (h11 - v * h21) / w]])


def origin_jacobian(h: np.ndarray) -> tuple[float, float, float, float]:
    """``jacobian(h, 0)`` as plain floats (a, b, c, d) = [[a, b], [c, d]]: the hot path of guided matching."""
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = h.tolist()
    u, v = h02 / h22, h12 / h22
    return (h00 - u * h20) / h22, (h01 - u * h21) / h22, (h10 - v * h20) / h22, (h11 - v * h21) / h22


def preserves_orientation(h: np.ndarray, point: np.ndarray | None = None) -> bool:
    """True where template -> image is not mirrored as seen from above (det < 0 in y-down pixels);
    at the template origin unless ``point`` is given."""
    if point is None:
        a, b, c, d = origin_jacobian(h)
        return a * d - b * c < 0.0
    j = jacobian(h, point)
    return float(j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]) < 0.0


def unit_px(h: np.ndarray, point: np.ndarray) -> float:
    """Smallest image length (px) of one template unit at ``point`` (the foreshortened direction)."""
    j = jacobian(h, point)
    return _smaller_singular_value(float(j[0, 0]), float(j[0, 1]), float(j[1, 0]), float(j[1, 1]))


def _origin_unit_px(h: np.ndarray) -> float:
    return _smaller_singular_value(*origin_jacobian(h))


def _smaller_singular_value(a: float, b: float, c: float, d: float) -> float:
    frob = a * a + b * b + c * c + d * d
    det = a * d - b * c
    return math.sqrt(max(0.5 * (frob - math.sqrt(max(frob * frob - 4.0 * det * det, 0.0))), 0.0))


def well_conditioned(h: np.ndarray | None) -> bool:
    return h is not None and _well_conditioned(h.tolist())


def _well_conditioned(rows: list[list[float]]) -> bool:
    """Finite with |det| > 1e-12, on a 3 x 3 matrix as nested lists (no numpy calls: this runs per fit)."""
    (a, b, c), (d, e, f), (g, h, i) = rows
    if not all(math.isfinite(x) for x in (a, b, c, d, e, f, g, h, i)):
        return False
    return abs(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)) > 1e-12


def _spread(centred: np.ndarray) -> float:
    (sxx, sxy), (_, syy) = (centred.T @ centred).tolist()
    half_trace, root = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    big, small = half_trace + root, max(half_trace - root, 0.0)
    return math.sqrt(small / big) if big > 0 else 0.0


def spread_ratio(points: np.ndarray) -> float:
    """Second over first singular value of the centred points: ~0 for collinear sets."""
    if len(points) < 2:
        return 0.0
    return _spread(points - np.add.reduce(points, axis=0) / len(points))  # the mean, without its wrapper


def _lengths(d: np.ndarray) -> np.ndarray:
    """Row lengths of (n, 2) vectors; per coordinate, cheaper than a sum over an axis of 2 (same numbers)."""
    x, y = d[:, 0], d[:, 1]
    return np.sqrt(x * x + y * y)


def fit_dlt(template_xy: np.ndarray, image_px: np.ndarray) -> np.ndarray | None:
    """Least-squares homography by the normalised DLT (fast; used inside guided matching).

    Hartley normalisation (centroid at the origin, mean distance sqrt 2), then the null
    vector of the 2n x 9 system from the 9 x 9 normal matrix (well conditioned after the
    normalisation, and several times cheaper than the SVD of the system).
    """
    n = len(template_xy)
    if n < 4:
        return None
    add = np.add.reduce
    cp, cq = add(template_xy, axis=0) / n, add(image_px, axis=0) / n
    p, q = template_xy - cp, image_px - cq
    if _spread(p) < 0.05:
        return None
    sp_ = math.sqrt(2.0) * n / max(float(add(_lengths(p))), 1e-12)
    sq = math.sqrt(2.0) * n / max(float(add(_lengths(q))), 1e-12)
    p, q = p * sp_, q * sq
    # the rows (p, 1, 0, -q_x (p, 1)) and (0, p, 1, -q_y (p, 1)) of each pair as one (n, 2, 3, 3) array
    ph = np.empty((n, 3))
    ph[:, :2], ph[:, 2] = p, 1.0
    a = np.zeros((n, 2, 3, 3))
    a[:, 0, 0] = ph
    a[:, 1, 1] = ph
    np.multiply(-q[:, :, None], ph[:, None, :], out=a[:, :, 2])
    a = a.reshape(2 * n, 9)
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = np.linalg.eigh(a.T @ a)[1][:, 0].reshape(3, 3).tolist()
    # undo the normalisations: h = T_q^-1 h T_p, written out on plain floats
    h00, h01, h10, h11, h20, h21 = h00 * sp_, h01 * sp_, h10 * sp_, h11 * sp_, h20 * sp_, h21 * sp_
    cpx, cpy = cp.tolist()
    h02 -= h00 * cpx + h01 * cpy
    h12 -= h10 * cpx + h11 * cpy
    h22 -= h20 * cpx + h21 * cpy
    cqx, cqy = cq.tolist()
    rows = [
        [h00 / sq + cqx * h20, h01 / sq + cqx * h21, h02 / sq + cqx * h22],
        [h10 / sq + cqy * h20, h11 / sq + cqy * h21, h12 / sq + cqy * h22],
        [h20, h21, h22],
    ]
    if not _well_conditioned(rows) or abs(h22) < 1e-12:
        return None
    return np.array(rows) / h22


def fit(
    template_xy: np.ndarray, image_px: np.ndarray, *, ransac_px: float | None = None, usac: bool = False
) -> tuple[np.ndarray | None, np.ndarray]:
    """Homography template -> image from >= 4 pairs; with ``ransac_px`` robustly. Returns (H or None, inlier mask).

    ``usac``: OpenCV's USAC_FAST instead of the classic RANSAC, about four times cheaper at
    19 points (the classic one ends in a Levenberg-Marquardt step). USAC keeps only samples
    whose orientation the homography preserves, so it runs twice, on the pixels and on
    up-coordinates (x, -y), and the larger consensus wins: like the classic RANSAC it can
    return a mirrored homography (a first RRWM stage fooled by the mirror symmetry of edge
    lengths), whose symmetric alternatives the caller then verifies.
    """
    n = len(template_xy)
    none = np.zeros(n, dtype=bool)
    if n < 4 or spread_ratio(template_xy) < 0.05:
        return None, none
    src = template_xy.reshape(-1, 1, 2).astype(np.float64)
    dst = image_px.reshape(-1, 1, 2).astype(np.float64)
    if ransac_px is None:
        h, _ = cv2.findHomography(src, dst, 0)
        mask = np.ones(n, dtype=bool)
    elif usac:
        h, mask = None, none
        for flip in (_UP_TO_PX, None):
            target = dst if flip is None else dst * _FLIP_Y
            h_try, m = cv2.findHomography(src, target, cv2.USAC_FAST, ransac_px, maxIters=500, confidence=0.999)
            if h_try is not None and m is not None and int(m.sum()) > int(mask.sum()):
                h, mask = (h_try if flip is None else flip @ h_try), m.ravel().astype(bool)
        if h is None or mask.sum() < 4 or spread_ratio(template_xy[mask]) < 0.05:
            return None, none
    else:
        h, m = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px, maxIters=500, confidence=0.999)
        mask = m.ravel().astype(bool) if m is not None else none
        if mask.sum() < 4 or spread_ratio(template_xy[mask]) < 0.05:
            # a consensus on one line (e.g. the two diagonal arms) leaves H undetermined off it
            return None, none
    if not well_conditioned(h):
        return None, none
    return h / h[2, 2], mask


_FLIP_Y = np.array([1.0, -1.0])
_UP_TO_PX = np.diag([1.0, -1.0, 1.0])


@dataclass
class Guided:
    """Assignment of template nodes to spots by nearest projection under a homography."""

    homography: np.ndarray
    spot_of: np.ndarray
    """(n,) spot index per template node, -1 where none lies within the gate."""
    residual_px: np.ndarray
    """(n,) distance from the projection to the matched spot (inf where unmatched)."""
    gate_px: float


def _trimmed_fit(src: np.ndarray, dst: np.ndarray, inlier_px: float, rounds: int = 2) -> np.ndarray | None:
    keep = None  # all pairs, without copying them
    h = None
    for _ in range(rounds):
        h_new = fit_dlt(src, dst) if keep is None else fit_dlt(src[keep], dst[keep])
        if h_new is None:
            return h
        h = h_new
        r = _lengths(apply(h, src) - dst)
        new_keep = r <= max(inlier_px, 3.0 * statistics.median(r.tolist()))
        if (new_keep.all() if keep is None else (new_keep == keep).all()) or new_keep.sum() < 4:
            break
        keep = new_keep
    return h


def _assign(
    h: np.ndarray, template_xy: np.ndarray, spots_px: np.ndarray, gate_px: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """One-to-one nearest assignment of projected template nodes to spots within the gate (-1: none),
    and each node's distance to its spot (inf where none)."""
    proj = apply(h, template_xy)
    if not np.isfinite(proj).all():
        return None
    d2 = cross_squared_distances(proj, spots_px)
    nearest = d2.argmin(axis=1)
    rows = np.arange(len(template_xy))
    best = d2[rows, nearest]
    inside = best <= gate_px * gate_px
    if np.bincount(nearest[inside], minlength=1).max() <= 1:
        # every node's nearest spot is its own: that is the optimal assignment
        return np.where(inside, nearest, -1), np.where(inside, np.sqrt(best), np.inf)
    cost = np.where(d2 <= gate_px * gate_px, np.sqrt(d2), 1e6)
    r, c = linear_sum_assignment(cost)
    ok = cost[r, c] < 1e6
    out = np.full(len(template_xy), -1)
    out[r[ok]] = c[ok]
    matched = out >= 0
    dist = np.full(len(template_xy), np.inf)
    dist[matched] = np.sqrt(d2[rows[matched], out[matched]])
    return out, dist


def guided_match(
    h: np.ndarray,
    template_xy: np.ndarray,
    spots_px: np.ndarray,
    gate_units: float,
    *,
    inlier_units: float = 0.15,
    rounds: int = 3,
    polish: bool = False,
) -> Guided | None:
    """Project the template, assign spots one-to-one within the gate, refit H; repeat until stable.

    Each refit is a least-squares fit trimmed of the pairs off it by more than
    ``inlier_units`` (and three median residuals), so a few wrong assignments cannot bend H.
    ``polish`` ends with an untrimmed fit on all matches. Gates and thresholds are in image
    lengths of one template unit.
    """
    spot_of = None
    unit = _origin_unit_px(h)
    assigned = None  # the assignment under the current h, once made
    for _ in range(rounds):
        assigned = _assign(h, template_xy, spots_px, gate_units * unit)
        if assigned is None:
            return None
        new = assigned[0]
        if spot_of is not None and (new == spot_of).all():
            break
        spot_of = new
        matched = new >= 0
        h_new = _trimmed_fit(template_xy[matched], spots_px[new[matched]], inlier_units * unit)
        if h_new is None:
            break
        h, assigned = h_new, None
        unit = _origin_unit_px(h)
    if assigned is None:
        assigned = _assign(h, template_xy, spots_px, gate_units * unit)
    if assigned is None or not np.any(assigned[0] >= 0):
        return None
    spot_of, residual = assigned
    matched = spot_of >= 0
    if polish and matched.sum() >= 4:
        # the normalised DLT on all matches: at these sizes and noise as close to the reprojection-error
        # optimum (OpenCV's Levenberg-Marquardt) as makes no difference to center_px, at half the cost
        h_all = fit_dlt(template_xy[matched], spots_px[spot_of[matched]])
        if h_all is None:
            return Guided(h, spot_of, residual, gate_units * unit)
        h, unit = h_all, _origin_unit_px(h_all)
        d = apply(h, template_xy[matched]) - spots_px[spot_of[matched]]
        residual[matched] = _lengths(d)
    return Guided(h, spot_of, residual, gate_units * unit)


@dataclass(frozen=True)
class Symmetry:
    """A linear map of the plane that carries the data LEDs onto themselves."""

    matrix: np.ndarray
    permutation: np.ndarray
    """Template index -> the index at the mapped position, -1 where no LED lies there."""


def template_symmetries(template_xy: np.ndarray, data: np.ndarray, tol: float = 1e-3) -> list[Symmetry]:
    """The dihedral maps about the origin (rotations by 90 deg, mirrors) under which the data LEDs are symmetric."""
    out = []
    for k in range(4):
        c, s = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
        rot = np.array([[c, -s], [s, c]]).round(12)
        for mirror in (np.eye(2), np.diag([1.0, -1.0])):
            m = rot @ mirror
            mapped = template_xy @ m.T
            d = np.linalg.norm(mapped[:, None] - template_xy[None], axis=2)
            nearest = d.argmin(axis=1)
            hit = d[np.arange(len(d)), nearest] < tol
            if not np.all(hit[data]):
                continue
            out.append(Symmetry(m, np.where(hit, nearest, -1)))
    return out


def orientation_agreement(
    template_xy: np.ndarray, spots_up: np.ndarray, spot_of: np.ndarray, max_triples: int = 200
) -> float:
    """Fraction of matched triangles whose signed area has the template's sign (1 = not mirrored).

    Triangles are taken over consecutive triples of the matched nodes in a fixed
    pseudo-random order (deterministic); near-degenerate template triangles are skipped.
    """
    idx = np.flatnonzero(spot_of >= 0)
    if len(idx) < 3:
        return 0.5
    triples = idx[_triple_positions(len(idx), max_triples)]
    t = template_xy
    area = (t[triples[:, 1], 0] - t[triples[:, 0], 0]) * (t[triples[:, 2], 1] - t[triples[:, 0], 1]) - (
        t[triples[:, 1], 1] - t[triples[:, 0], 1]
    ) * (t[triples[:, 2], 0] - t[triples[:, 0], 0])
    keep = np.abs(area) > 0.1
    if not np.any(keep):
        return 0.5
    so = triangle_orientation(spots_up, spot_of[triples[keep]])
    return float(np.mean(so == np.sign(area[keep])))


@functools.lru_cache(maxsize=64)
def _triple_positions(n: int, count: int) -> np.ndarray:
    """The fixed pseudo-random triples of distinct positions 0..n-1 that ``orientation_agreement`` uses."""
    rng = np.random.default_rng(n)
    triples = rng.integers(0, n, size=(count, 3))
    distinct = (triples[:, 0] != triples[:, 1]) & (triples[:, 1] != triples[:, 2]) & (triples[:, 0] != triples[:, 2])
    out = triples[distinct]
    out.flags.writeable = False
    return out
