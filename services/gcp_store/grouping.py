"""Which photos belong to one deployment (one hover of the light-marker UAV over one control point).

In order of preference:
1. the deployment id the decode result carries, or the one of the telemetry record nearest
   in time (the target's hover latch sets it; a change of the latched code inside one
   deployment splits it),
2. hover segments found in telemetry that has no deployment ids (a dataset's telemetry.jsonl):
   stretches where the smoothed 3-D speed stays below a threshold,
3. position clustering (single linkage) of the photos' prior positions, or of their decoded
   positions when there is no telemetry at all.
"""

from __future__ import annotations

import re
import statistics
from dataclasses import dataclass, field

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import pdist

from lmuav.geometry import geodetic_to_enu
from schemas.messages import TargetTelemetry


@dataclass(frozen=True)
class GroupingConfig:
    telemetry_max_gap_s: float = 2.0
    """A photo takes the deployment of the telemetry record nearest in time within this gap."""
    hover_speed_mps: float = 1.0
    hover_window_s: float = 4.0
    """Smoothing window: link positions carry metre-level noise at 5 Hz."""
    hover_min_duration_s: float = 3.0
    hover_merge_gap_s: float = 10.0
    hover_merge_distance_m: float = 8.0
    """Stills this close in time and place are one hover (a gust or a noise burst broke it)."""
    cluster_radius_m: float = 15.0
    """Single-linkage distance for photos that have neither a deployment id nor a hover."""


@dataclass(frozen=True)
class PhotoRef:
    obs_id: int
    t: float
    deployment_id: str | None
    lon: float | None
    lat: float | None
    h: float | None


@dataclass
class TelemetryTrack:
    """One vehicle's telemetry, sorted by time."""

    t: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    h: np.ndarray
    deployment_id: list[str | None]
    shown_sequence: list[str | None]
    _hovers: dict[GroupingConfig, list[tuple[float, float]]] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.t)

    def hovers(self, config: GroupingConfig) -> list[tuple[float, float]]:
        """Hover segments of the records without a deployment id; kept, since the store keeps a track
        while no telemetry arrives and regroups its photos at every update."""
        if config not in self._hovers:
            without_id = [i for i, d in enumerate(self.deployment_id) if not d]
            self._hovers[config] = hover_segments(_subtrack(self, without_id), config) if without_id else []
        return self._hovers[config]

    def extended(self, records: list[TargetTelemetry]) -> TelemetryTrack:
        """This track with later records appended (their times after its last, no two alike)."""
        return TelemetryTrack(
            np.concatenate([self.t, [r.t for r in records]]),
            np.concatenate([self.lon, [r.lon for r in records]]),
            np.concatenate([self.lat, [r.lat for r in records]]),
            np.concatenate([self.h, [r.h for r in records]]),
            self.deployment_id + [r.deployment_id for r in records],
            self.shown_sequence + [r.shown_sequence for r in records],
        )

    def position_of(self, records: list[int]) -> tuple[float, float, float] | None:
        """Median position of these records (None for none)."""
        if not records:
            return None
        return (
            statistics.median(self.lon[records].tolist()),
            statistics.median(self.lat[records].tolist()),
            statistics.median(self.h[records].tolist()),
        )

    def nearest(self, times: list[float], max_gap_s: float) -> np.ndarray:
        """Index of the record nearest in time to each of ``times``, -1 where none lies within ``max_gap_s``."""
        t = np.asarray(times, float)
        if len(self.t) == 0:
            return np.full(len(t), -1)
        i = np.clip(np.searchsorted(self.t, t), 1, max(1, len(self.t) - 1))
        before = np.clip(i - 1, 0, len(self.t) - 1)
        after = np.clip(i, 0, len(self.t) - 1)
        best = np.where(np.abs(self.t[after] - t) < np.abs(self.t[before] - t), after, before)
        return np.where(np.abs(self.t[best] - t) <= max_gap_s, best, -1)


@dataclass(frozen=True)
class Group:
    gcp_id: str
    kind: str
    """'deployment', 'hover' or 'cluster'."""
    deployment_id: str | None
    link_sequence: str | None
    """The code the telemetry says the LEDs showed (shown_sequence), when the link carries it."""


_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


def safe_label(text: str) -> str:
    """A control point label every export format takes: no whitespace, commas or quotes."""
    return _UNSAFE.sub("-", text).strip("-") or "gcp"


def hover_segments(track: TelemetryTrack, config: GroupingConfig) -> list[tuple[float, float]]:
    """(t_start, t_end) of every hover: the smoothed 3-D speed below ``hover_speed_mps``."""
    n = len(track)
    if n < 2:
        return []
    t = track.t
    enu = geodetic_to_enu(track.lon, track.lat, track.h, float(track.lon[0]), float(track.lat[0]), float(track.h[0]))
    enu = enu.reshape(-1, 3)
    half = config.hover_window_s / 2
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right")
    csum = np.vstack([np.zeros(3), np.cumsum(enu, axis=0)])
    mean = (csum[hi] - csum[lo]) / (hi - lo)[:, None]
    after = np.clip(np.searchsorted(t, t + half), 0, n - 1)
    before = np.clip(np.searchsorted(t, t - half), 0, n - 1)
    dt = t[after] - t[before]
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.where(dt > 0, np.linalg.norm(mean[after] - mean[before], axis=1) / dt, np.inf)
    still = speed < config.hover_speed_mps

    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    runs = zip(np.flatnonzero(edges == 1).tolist(), (np.flatnonzero(edges == -1) - 1).tolist(), strict=True)

    def centre(a: int, b: int) -> np.ndarray:
        return (csum[b + 1] - csum[a]) / (b + 1 - a)

    merged: list[list[int]] = []
    for a, b in runs:
        if merged:
            prev = merged[-1]
            gap = t[a] - t[prev[1]]
            if gap <= config.hover_merge_gap_s and (
                np.linalg.norm(centre(a, b) - centre(*prev)) <= config.hover_merge_distance_m
            ):
                prev[1] = b
                continue
        merged.append([a, b])
    return [
        (float(t[a]), float(t[b])) for a, b in merged if t[b] - t[a] >= config.hover_min_duration_s
    ]


def assign_groups(
    vehicle: str, photos: list[PhotoRef], track: TelemetryTrack, config: GroupingConfig
) -> dict[int, Group]:
    """obs_id -> its deployment group, for every photo of one vehicle."""
    groups: dict[int, Group] = {}
    by_deployment: dict[str, list[tuple[float, int, str | None]]] = {}
    pending: list[PhotoRef] = []
    for p, j in zip(photos, _nearest(track, photos, config), strict=True):
        deployment = p.deployment_id or (track.deployment_id[j] if j is not None else None)
        if deployment:
            shown = track.shown_sequence[j] if j is not None and track.deployment_id[j] == deployment else None
            by_deployment.setdefault(deployment, []).append((p.t, p.obs_id, shown))
        else:
            pending.append(p)

    for deployment, members in by_deployment.items():
        codes: list[str | None] = []
        for _, _, shown in sorted(members):
            if shown not in codes:
                codes.append(shown)
        named = [c for c in codes if c is not None]
        for _, obs_id, shown in members:
            code = shown if shown is not None else (named[0] if len(named) == 1 else None)
            suffix = f"_{codes.index(code) + 1}" if len(named) > 1 and code is not None else ""
            groups[obs_id] = Group(safe_label(f"{vehicle}_{deployment}{suffix}"), "deployment", deployment, code)

    if pending and len(track):
        segments = track.hovers(config)
        if segments:
            pad = config.hover_window_s  # the speed window blurs a hover's ends by up to one window
            starts = np.array([a for a, _ in segments]) - pad
            ends = np.array([b for _, b in segments]) + pad
            # the first hover whose padded span holds the photo (padding can make neighbours overlap)
            first = np.searchsorted(ends, [p.t for p in pending], side="left").tolist()
            rest = []
            for p, k in zip(pending, first, strict=True):
                if k < len(segments) and starts[k] <= p.t:
                    groups[p.obs_id] = Group(safe_label(f"{vehicle}_h{k + 1:03d}"), "hover", None, None)
                else:
                    rest.append(p)
            pending = rest

    if pending:
        groups.update(_cluster(vehicle, pending, track, config))
    return groups


def _nearest(track: TelemetryTrack, photos: list[PhotoRef], config: GroupingConfig) -> list[int | None]:
    return [None if j < 0 else int(j) for j in track.nearest([p.t for p in photos], config.telemetry_max_gap_s)]


def _subtrack(track: TelemetryTrack, idx: list[int]) -> TelemetryTrack:
    return TelemetryTrack(
        track.t[idx], track.lon[idx], track.lat[idx], track.h[idx],
        [track.deployment_id[i] for i in idx], [track.shown_sequence[i] for i in idx],
    )


def _cluster(vehicle: str, photos: list[PhotoRef], track: TelemetryTrack, config: GroupingConfig) -> dict[int, Group]:
    """Single-linkage clusters of the photos' prior positions (decoded positions without telemetry)."""
    positions: list[tuple[float, float]] = []
    located: list[PhotoRef] = []
    groups: dict[int, Group] = {}
    for p, j in zip(photos, _nearest(track, photos, config), strict=True):
        if j is not None:
            positions.append((float(track.lon[j]), float(track.lat[j])))
        elif p.lon is not None and p.lat is not None:
            positions.append((p.lon, p.lat))
        else:
            groups[p.obs_id] = Group(safe_label(f"{vehicle}_p{p.obs_id}"), "cluster", None, None)
            continue
        located.append(p)
    if not located:
        return groups
    lon = np.array([q[0] for q in positions])
    lat = np.array([q[1] for q in positions])
    enu = geodetic_to_enu(lon, lat, np.zeros_like(lon), float(lon[0]), float(lat[0]), 0.0).reshape(-1, 3)[:, :2]
    labels = (
        # condensed distances: an n x 2 array with n = 2 would be read as a distance matrix (and warned about)
        fcluster(linkage(pdist(enu), method="single"), t=config.cluster_radius_m, criterion="distance")
        if len(located) > 1
        else np.array([1])
    )
    first: dict[int, int] = {}
    for p, lab in zip(located, labels, strict=True):
        first[int(lab)] = min(first.get(int(lab), p.obs_id), p.obs_id)
    for p, lab in zip(located, labels, strict=True):
        groups[p.obs_id] = Group(safe_label(f"{vehicle}_c{first[int(lab)]}"), "cluster", None, None)
    return groups
