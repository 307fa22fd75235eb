"""Homographies between the template (units) and the image (pixels): RANSAC, guided matching, symmetries."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from services.matcher.graphs import triangle_orientation


def apply(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = points @ h[:, :2].T + h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:3]


def jacobian(h: np.ndarray, point: np.ndarray) -> np.ndarray:
    """d(image px)/d(template units) of ``h`` at ``point``."""
    x, y = point
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    return np.array(
        [
            [(h[0, 0] - u * h[2, 0]) / w, (h[0, 1] - u * h[2, 1]) / w],
            [(h[1, 0] - v * h[2, 0]) / w, (h[1, 1] - v * h[2, 1]) / w],
        ]
    )


def preserves_orientation(h: np.ndarray, point: np.ndarray) -> bool:
    """True where template -> image is not mirrored as seen from above (det < 0 in y-down pixels)."""
    return float(np.linalg.det(jacobian(h, point))) < 0.0


def unit_px(h: np.ndarray, point: np.ndarray) -> float:
    """Smallest image length (px) of one template unit at ``point`` (the foreshortened direction)."""
    return _smaller_singular_value(jacobian(h, point))


def _smaller_singular_value(j: np.ndarray) -> float:
    frob = float(np.sum(j * j))
    det = float(j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0])
    return math.sqrt(max(0.5 * (frob - math.sqrt(max(frob * frob - 4.0 * det * det, 0.0))), 0.0))


def well_conditioned(h: np.ndarray | None) -> bool:
    return h is not None and bool(np.all(np.isfinite(h))) and abs(float(np.linalg.det(h))) > 1e-12


def spread_ratio(points: np.ndarray) -> float:
    """Second over first singular value of the centred points: ~0 for collinear sets."""
    if len(points) < 2:
        return 0.0
    c = points - points.mean(axis=0)
    sxx, syy, sxy = float(c[:, 0] @ c[:, 0]), float(c[:, 1] @ c[:, 1]), float(c[:, 0] @ c[:, 1])
    half_trace, root = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    big, small = half_trace + root, max(half_trace - root, 0.0)
    return math.sqrt(small / big) if big > 0 else 0.0


def _centre_scale(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Hartley normalisation: the centroid and the scale that makes the mean distance from it sqrt(2)."""
    c = points.mean(axis=0)
    d = points - c
    return c, math.sqrt(2.0) / max(float(np.mean(np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2))), 1e-12)


def fit_dlt(template_xy: np.ndarray, image_px: np.ndarray) -> np.ndarray | None:
    """Least-squares homography by the normalised DLT (fast; used inside guided matching)."""
    if len(template_xy) < 4 or spread_ratio(template_xy) < 0.05:
        return None
    cp, sp_ = _centre_scale(template_xy)
    cq, sq = _centre_scale(image_px)
    p = (template_xy - cp) * sp_
    q = (image_px - cq) * sq
    n = len(p)
    a = np.zeros((2 * n, 9))
    a[0::2, 0:2], a[0::2, 2] = p, 1.0
    a[0::2, 6:8], a[0::2, 8] = -q[:, :1] * p, -q[:, 0]
    a[1::2, 3:5], a[1::2, 5] = p, 1.0
    a[1::2, 6:8], a[1::2, 8] = -q[:, 1:] * p, -q[:, 1]
    h = np.linalg.svd(a)[2][-1].reshape(3, 3)
    ta = np.array([[sp_, 0.0, -sp_ * cp[0]], [0.0, sp_, -sp_ * cp[1]], [0.0, 0.0, 1.0]])
    tb_inv = np.array([[1.0 / sq, 0.0, cq[0]], [0.0, 1.0 / sq, cq[1]], [0.0, 0.0, 1.0]])
    h = tb_inv @ h @ ta
    if not well_conditioned(h) or abs(h[2, 2]) < 1e-12:
        return None
    return h / h[2, 2]


def fit(
    template_xy: np.ndarray, image_px: np.ndarray, *, ransac_px: float | None = None
) -> tuple[np.ndarray | None, np.ndarray]:
    """Homography template -> image from >= 4 pairs; with ``ransac_px`` robustly. Returns (H or None, inlier mask)."""
    n = len(template_xy)
    none = np.zeros(n, dtype=bool)
    if n < 4 or spread_ratio(template_xy) < 0.05:
        return None, none
    src = template_xy.reshape(-1, 1, 2).astype(np.float64)
    dst = image_px.reshape(-1, 1, 2).astype(np.float64)
    if ransac_px is None:
        h, _ = cv2.findHomography(src, dst, 0)
        mask = np.ones(n, dtype=bool)
    else:
        h, m = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px, maxIters=500, confidence=0.999)
        mask = m.ravel().astype(bool) if m is not None else none
        if mask.sum() < 4 or spread_ratio(template_xy[mask]) < 0.05:
            # a consensus on one line (e.g. the two diagonal arms) leaves H undetermined off it
            return None, none
    if not well_conditioned(h):
        return None, none
    return h / h[2, 2], mask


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
    keep = np.ones(len(src), dtype=bool)
    h = None
    for _ in range(rounds):
        h_new = fit_dlt(src[keep], dst[keep])
        if h_new is None:
            return h
        h = h_new
        r = np.linalg.norm(apply(h, src) - dst, axis=1)
        new_keep = r <= max(inlier_px, 3.0 * float(np.median(r)))
        if np.array_equal(new_keep, keep) or new_keep.sum() < 4:
            break
        keep = new_keep
    return h


def _assign(
    h: np.ndarray, template_xy: np.ndarray, spots_px: np.ndarray, gate_px: float
) -> np.ndarray | None:
    """One-to-one nearest assignment of projected template nodes to spots within the gate (-1: none)."""
    proj = apply(h, template_xy)
    if not np.all(np.isfinite(proj)):
        return None
    d = np.linalg.norm(proj[:, None] - spots_px[None], axis=2)
    cost = np.where(d <= gate_px, d, 1e6)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < 1e6
    out = np.full(len(template_xy), -1)
    out[rows[ok]] = cols[ok]
    return out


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
    ``polish`` ends with OpenCV's Levenberg-Marquardt fit of the reprojection error on
    all matches. Gates and thresholds are in image lengths of one template unit.
    """
    spot_of = None
    for _ in range(rounds):
        new = _assign(h, template_xy, spots_px, gate_units * unit_px(h, np.zeros(2)))
        if new is None:
            return None
        matched = new >= 0
        if spot_of is not None and np.array_equal(new, spot_of):
            break
        spot_of = new
        h_new = _trimmed_fit(
            template_xy[matched], spots_px[new[matched]], inlier_units * unit_px(h, np.zeros(2))
        )
        if h_new is None:
            break
        h = h_new
    spot_of = _assign(h, template_xy, spots_px, gate_units * unit_px(h, np.zeros(2)))
    if spot_of is None or not np.any(spot_of >= 0):
        return None
    matched = spot_of >= 0
    if polish and matched.sum() >= 4:
        h_lm, _ = fit(template_xy[matched], spots_px[spot_of[matched]])
        if h_lm is not None:
            h = h_lm
    proj = apply(h, template_xy)
    residual = np.full(len(template_xy), np.inf)
    residual[matched] = np.linalg.norm(proj[matched] - spots_px[spot_of[matched]], axis=1)
    return Guided(h, spot_of, residual, gate_units * unit_px(h, np.zeros(2)))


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
    rng = np.random.default_rng(len(idx))
    triples = idx[rng.integers(0, len(idx), size=(max_triples, 3))]
    triples = triples[
        (triples[:, 0] != triples[:, 1]) & (triples[:, 1] != triples[:, 2]) & (triples[:, 0] != triples[:, 2])
    ]
    st = triangle_orientation(template_xy, triples)
    t = template_xy
    area = np.abs(
        (t[triples[:, 1], 0] - t[triples[:, 0], 0]) * (t[triples[:, 2], 1] - t[triples[:, 0], 1])
        - (t[triples[:, 1], 1] - t[triples[:, 0], 1]) * (t[triples[:, 2], 0] - t[triples[:, 0], 0])
    )
    keep = area > 0.1
    if not np.any(keep):
        return 0.5
    so = triangle_orientation(spots_up, spot_of[triples[keep]])
    return float(np.mean(so == st[keep]))
