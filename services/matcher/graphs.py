"""Template and observation graphs, the pairwise affinity matrix and the polar-angle constraint.

Observed points are handled in "up" coordinates (x, -y): seen from above, the LED array
maps into (x, -y) by an orientation-preserving transform, so signed angles and triangle
areas are comparable with the template's (x right, y forward).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


def up_coordinates(px: np.ndarray) -> np.ndarray:
    """Image pixels (x right, y down) -> (x, -y)."""
    return px * _FLIP_Y


_FLIP_Y = np.array([1.0, -1.0])


def median_pairwise_distance(points: np.ndarray) -> float:
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    return float(np.median(d[np.triu_indices(len(points), 1)]))


def cross_squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) squared distances between 2-D points; per coordinate, several times cheaper than a
    sum over a last axis of 2 (and the same numbers)."""
    d2 = a[:, 0:1] - b[:, 0]
    dy = a[:, 1:2] - b[:, 1]
    d2 *= d2
    dy *= dy
    d2 += dy
    return d2


def squared_distances(points: np.ndarray) -> np.ndarray:
    """(n, n) squared distances, inf on the diagonal."""
    d2 = cross_squared_distances(points, points)
    np.fill_diagonal(d2, np.inf)
    return d2


def median_nearest_distance(points: np.ndarray) -> float:
    return statistics.median(np.sqrt(squared_distances(points).min(axis=1)).tolist())


@dataclass(frozen=True)
class Graph:
    """2-D nodes with the length that normalises them."""

    points: np.ndarray
    """(n, 2) node coordinates as given."""
    scale: float
    """Median pairwise distance of ``points`` (the paper's), or their median nearest-neighbour distance."""

    @classmethod
    def of(cls, points: np.ndarray, *, nearest: bool = False) -> Graph:
        p = np.asarray(points, float)
        return cls(p, median_nearest_distance(p) if nearest else median_pairwise_distance(p))

    @property
    def normalised(self) -> np.ndarray:
        return self.points / self.scale

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class AffinityParams:
    sigma: float = 0.1
    """Gaussian width on edge-length differences, in normalised units."""
    sigma_rel: float = 0.0
    """Extra width proportional to the edge length (tolerates perspective foreshortening)."""
    cutoff: float = 3.0
    """Entries further than this many widths apart are zero (keeps K sparse)."""
    rotation: float | None = None
    """Predicted rotation (rad) from template to up coordinates: enables the edge-direction term."""
    rotation_sigma: float = np.radians(25.0)
    rotation_max: float = np.radians(60.0)
    neighbours: int | None = None
    """None: fully connected graphs (the paper); k: edges to each node's k nearest neighbours only."""


def graph_edges(points: np.ndarray, neighbours: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges (both directions) of the complete graph, or of the symmetric k-nearest-neighbour graph."""
    n = len(points)
    if neighbours is None or neighbours >= n - 1:
        return np.nonzero(~np.eye(n, dtype=bool))
    nearest = np.argpartition(squared_distances(points), neighbours, axis=1)[:, :neighbours]
    adj = np.zeros((n, n), dtype=bool)
    adj[np.repeat(np.arange(n), neighbours), nearest.ravel()] = True
    return np.nonzero(adj | adj.T)


@dataclass(frozen=True)
class Edges:
    """The directed edges of a graph with their normalised lengths and directions."""

    src: np.ndarray
    dst: np.ndarray
    length: np.ndarray
    angle: np.ndarray
    """Direction (rad) of each edge, src -> dst."""

    @classmethod
    def of(cls, graph: Graph, neighbours: int | None) -> Edges:
        p = graph.normalised
        src, dst = graph_edges(p, neighbours)
        d = p[dst] - p[src]
        return cls(src, dst, np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0]))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi] (rounding instead of np.mod, which is several times slower)."""
    return a - _TWO_PI * np.rint(np.asarray(a) * (1.0 / _TWO_PI))


_TWO_PI = 2.0 * np.pi


def _length_pairs(a: np.ndarray, b: np.ndarray, params: AffinityParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge pairs (e, f) with |z| <= cutoff, and their z, without forming the len(a) x len(b) table.

    |a - b| <= c (s + r (a + b) / 2) bounds b to an interval around each a; over the
    observed lengths sorted once, each template edge's partners are one contiguous run.
    """
    c, s, r = params.cutoff, params.sigma, params.sigma_rel
    half = 0.5 * c * r
    order = np.argsort(b)
    sorted_b = b[order]
    lower = (a * (1.0 - half) - c * s) / (1.0 + half)
    upper = (a * (1.0 + half) + c * s) / (1.0 - half) if half < 1.0 else np.full_like(a, np.inf)
    slack = 1e-9 * (1.0 + a)
    start = np.searchsorted(sorted_b, lower - slack, side="left")
    count = np.searchsorted(sorted_b, upper + slack, side="right") - start
    e = np.repeat(np.arange(len(a)), count)
    offset = np.arange(len(e)) - np.repeat(np.cumsum(count) - count - start, count)
    f = order[offset]
    ae, bf = a[e], b[f]
    z = (ae - bf) / (s + r * 0.5 * (ae + bf))
    near = np.abs(z) <= c
    if near.all():  # the usual case: the intervals are exact but for the slack
        return e, f, z
    return e[near], f[near], z[near]


def pairwise_affinity(
    template: Graph, observed: Graph, params: AffinityParams, *, template_edges: Edges | None = None
) -> sp.csr_matrix:
    """K over all template x observed candidates (row-major, candidate i*m+j).

    K[(i,j),(k,l)] = exp(-((d_T(i,k) - d_O(j,l)) / w)^2) for edges (i,k) and (j,l) of the two
    graphs (pairs that share a node are no edge: they conflict and stay zero, which
    enforces one-to-one matching), with
    w = sigma + sigma_rel * (d_T + d_O) / 2 on normalised lengths. With a predicted
    rotation the entry is further weighted by the agreement of the edge directions.
    Entries beyond the cut-off are dropped (K is sparse). ``template_edges``: the
    template's ``Edges.of(template, params.neighbours)``, when the caller keeps them.
    """
    n, m = len(template), len(observed)
    te = template_edges if template_edges is not None else Edges.of(template, params.neighbours)
    oe = Edges.of(observed, params.neighbours)
    e, f, z = _length_pairs(te.length, oe.length, params)
    if params.rotation is not None:
        dth = wrap_angle(oe.angle[f] - (te.angle + params.rotation)[e])
        keep = np.flatnonzero(np.abs(dth) <= params.rotation_max)
        e, f, z, dth = e[keep], f[keep], z[keep], dth[keep]
        vals = np.exp(-(z * z) - (0.5 / params.rotation_sigma**2) * (dth * dth))
    else:
        vals = np.exp(-(z * z))
    # candidate indices in int32 from the start (CSR's index type; half the memory traffic of int64)
    rows = (te.src * m).astype(np.int32)[e] + oe.src.astype(np.int32)[f]
    cols = (te.dst * m).astype(np.int32)[e] + oe.dst.astype(np.int32)[f]
    # a stable sort of small integers is a radix sort
    order = np.argsort(rows.astype(np.int16) if n * m <= np.iinfo(np.int16).max else rows, kind="stable")
    indptr = np.zeros(n * m + 1, dtype=np.int32)
    np.cumsum(np.bincount(rows, minlength=n * m), out=indptr[1:])
    return sp.csr_matrix((vals[order], cols[order], indptr), shape=(n * m, n * m))


def restrict_candidates(affinity: sp.csr_matrix, allowed: np.ndarray, penalty: float) -> sp.csr_matrix:
    """Scale every affinity entry touching a disallowed candidate by ``penalty`` (0 removes it)."""
    weight = np.where(allowed.ravel(), 1.0, penalty)
    data = affinity.data * np.repeat(weight, np.diff(affinity.indptr)) * weight[affinity.indices]
    return sp.csr_matrix((data, affinity.indices, affinity.indptr), shape=affinity.shape)


def relative_polar_angles(points: np.ndarray, centre: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Eq. 6-7: polar angle of each point about ``centre`` minus that of the direction point."""
    theta = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    theta_d = np.arctan2(direction[1] - centre[1], direction[0] - centre[0])
    return wrap_angle(theta - theta_d)


def angular_consistency(phi_template: np.ndarray, phi_observed: np.ndarray, tau: float) -> np.ndarray:
    """Eq. 8: (n, m) mask of candidates with |phi_T - phi_O| < tau (difference wrapped to (-pi, pi])."""
    return np.abs(wrap_angle(phi_template[:, None] - phi_observed[None, :])) < tau


def triangle_orientation(points: np.ndarray, triples: np.ndarray) -> np.ndarray:
    """Sign of the signed area of each triangle (rows of point indices)."""
    p, q, r = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    area = (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])
    return np.sign(area)
