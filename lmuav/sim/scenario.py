"""The paper's experiment as a flight plan: a ~1 km^2 area, control points on the overlaps of adjacent flight
strips, the LMUAV flying to each and hovering, the observer photographing it from above, telemetry over the
link with its errors, and the observer's own measured pose.

Everything here is geometry and timing; image formation lives in render.py. The scene frame is ENU at the
area's origin (on the ground); geodetic positions come from lmuav.geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from lmuav.geometry import body_to_enu, camera_matrix, enu_to_geodetic, geodetic_to_enu, rotation_cam_from_enu
from lmuav.sim.common import project_in_view
from lmuav.sim.presets import Difficulty
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.led_template import LedTemplate
from schemas.optical_code import COLOUR_NAMES, DEFAULT_CODE, CodeConfig, encode_position, quantise

AREA_SIZE_M = 1000.0
N_STRIPS = 6
TELEMETRY_HZ = 5.0
T_EPOCH = 1765702800.0  # 2025-12-14 09:00 UTC; each seed adds up to six hours
FRAME_INTERVAL_S = 2.5
SETTLE_S = 4.0
CRUISE_MPS = 8.0
CLIMB_MPS = 3.0
BIAS_CORRELATION_S = 120.0


@dataclass(frozen=True)
class Terrain:
    lon: float
    lat: float
    ground_h: float
    """Ellipsoidal height of the ground at the area's origin."""
    relief_m: float
    aerial_sets: tuple[str, ...]


TERRAINS: dict[str, Terrain] = {
    # around the published experiment's site (Hubei, China); heights are ellipsoidal
    "urban": Terrain(114.3052, 30.5928, 12.0, 0.0, ("dji",)),
    "wilderness": Terrain(113.9065, 29.7940, 18.0, 3.0, ("copr",)),
    "hilly": Terrain(114.1210, 29.5215, 95.0, 45.0, ("copr", "dji")),
}


def rotation_to_angles(rotation: np.ndarray) -> tuple[float, float, float]:
    """Inverse of rotation_cam_from_enu: yaw in (-180, 180], pitch in [-90, 90], roll in (-180, 180]."""
    right, _, f = rotation
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, f[2]))))
    horiz = math.hypot(f[0], f[1])
    if horiz > 1e-9:
        yaw = math.degrees(math.atan2(f[0], f[1]))
    else:  # straight down or up: yaw is where the image top (-down) points
        up_img = -rotation[1]
        yaw = math.degrees(math.atan2(up_img[0], up_img[1])) if f[2] < 0 else math.degrees(math.atan2(-up_img[0], -up_img[1]))
    y = math.radians(yaw)
    r0 = np.array([math.cos(y), -math.sin(y), 0.0])
    d0 = np.cross(f, r0)
    roll = math.degrees(math.atan2(float(right @ d0), float(right @ r0)))
    return _wrap(yaw), pitch, _wrap(roll)


def _wrap(deg: float) -> float:
    w = (deg + 180.0) % 360.0 - 180.0
    return 180.0 if w == -180.0 else w


@dataclass
class ControlPoint:
    index: int
    enu: np.ndarray
    """Array origin in the scene frame (the encoded position)."""
    lon: float
    lat: float
    h: float
    heading_deg: float
    sequence: str
    ground_h: float
    agl_m: float
    strip_line: int
    lacks_colours_by_design: bool
    texture: int
    """Index into the terrain's aerial photos."""
    texture_gsd_m: float
    texture_rotation_deg: float
    texture_centre_en: tuple[float, float]
    t_arrive: float = 0.0
    t_leave: float = 0.0

    @property
    def absent_colours(self) -> list[str]:
        return [COLOUR_NAMES[c] for c in range(4) if str(c) not in self.sequence]


@dataclass
class Shot:
    """One photo: when, which control point, the true and the measured observer pose, and its geometry."""

    index: int
    t: float
    cp: int
    true_pose: CameraPose
    measured_pose: CameraPose
    cam_enu: np.ndarray
    target_pitch_deg: float
    target_roll_deg: float
    off_nadir_deg: float
    placement: str
    """'inside', 'partial' (near an edge) or 'outside' (target out of view)."""
    strip_side: str
    """Which of the two adjacent flight strips the photo was taken from ('right' or 'left' of the strip axis)."""


@dataclass
class FlightPlan:
    terrain_name: str
    terrain: Terrain
    origin: tuple[float, float, float]
    strip_azimuth_deg: float
    control_points: list[ControlPoint]
    shots: list[Shot]
    telemetry: list[dict]


def ground_height(terrain: Terrain, e: float, n: float, phases: np.ndarray) -> float:
    """Smooth rolling relief (ellipsoidal height) for the terrain; flat where relief is 0."""
    r = terrain.relief_m
    return float(
        terrain.ground_h
        + r * 0.6 * math.sin(2 * math.pi * e / 740.0 + phases[0]) * math.cos(2 * math.pi * n / 910.0 + phases[1])
        + r * 0.4 * math.sin(2 * math.pi * (e + 0.6 * n) / 430.0 + phases[2])
    )


def _digits(values: np.ndarray, n: int) -> np.ndarray:
    return np.stack([(values // 4**k) % 4 for k in range(n)], axis=-1)


def position_lacking_colours(
    lon: float,
    lat: float,
    h_range: tuple[float, float],
    window_m: float,
    allowed: set[int],
    rng: np.random.Generator,
    config: CodeConfig = DEFAULT_CODE,
) -> tuple[float, float, float] | None:
    """A position within ``window_m`` of (lon, lat) and height in h_range whose sequence (check digit included)
    uses only the ``allowed`` symbols; None if there is none."""
    allowed_arr = np.array(sorted(allowed))
    res = config.resolution
    m_per_deg_lat = 111_320.0
    windows = (
        window_m / (m_per_deg_lat * math.cos(math.radians(lat))) / res[0],
        window_m / m_per_deg_lat / res[1],
    )
    per_component = []
    for centre, half, n, modulus in zip((lon / res[0], lat / res[1]), windows, config.digits[:2], config.moduli[:2], strict=True):
        cand = np.arange(round(centre - half), round(centre + half) + 1, dtype=np.int64)
        per_component.append((cand, n, modulus))
    h_cand = np.arange(math.ceil(h_range[0] / res[2]), math.floor(h_range[1] / res[2]) + 1, dtype=np.int64)
    per_component.append((h_cand, config.digits[2], config.moduli[2]))
    kept = []
    for cand, n, modulus in per_component:
        dig = _digits(cand % modulus, n)
        ok = np.isin(dig, allowed_arr).all(axis=1)
        kept.append((cand[ok], dig[ok].sum(axis=1)))
    if any(len(c) == 0 for c, _ in kept):
        return None
    for _ in range(50):
        i0, i1 = rng.integers(len(kept[0][0])), rng.integers(len(kept[1][0]))
        partial = kept[0][1][i0] + kept[1][1][i1]
        ok_h = np.isin((partial + kept[2][1]) % 4, allowed_arr)
        if ok_h.any():
            choices = np.flatnonzero(ok_h)
            j = choices[rng.integers(len(choices))]
            return (
                float(kept[0][0][i0]) * res[0],
                float(kept[1][0][i1]) * res[1],
                float(kept[2][0][j]) * res[2],
            )
    return None


def _quantised(lon: float, lat: float, h: float, config: CodeConfig) -> tuple[float, float, float]:
    """The position exactly on the code's grid, so the LEDs show precisely where the array origin is."""
    ints = quantise(lon, lat, h, config)
    return tuple(round(L * r, 9) for L, r in zip(ints, config.resolution, strict=True))  # type: ignore[return-value]


def plan_flight(
    rng: np.random.Generator,
    terrain_name: str,
    difficulty: Difficulty,
    camera: CameraIntrinsics,
    template: LedTemplate,
    n_points: int,
    frames_per_point: int,
    n_textures: int,
    config: CodeConfig = DEFAULT_CODE,
) -> FlightPlan:
    terrain = TERRAINS[terrain_name]
    # shift the area by up to a few km per seed so that codes and quotients differ between datasets
    lon0 = terrain.lon + rng.uniform(-0.03, 0.03)
    lat0 = terrain.lat + rng.uniform(-0.03, 0.03)
    phases = rng.uniform(0, 2 * math.pi, 3)
    h0 = ground_height(terrain, 0.0, 0.0, phases)
    origin = (lon0, lat0, h0)

    az = rng.uniform(0.0, 180.0)
    along = np.array([math.sin(math.radians(az)), math.cos(math.radians(az))])
    cross = np.array([along[1], -along[0]])
    spacing = AREA_SIZE_M / N_STRIPS
    n_lines = N_STRIPS - 1

    cps: list[ControlPoint] = []
    per_line = [list(range(i, n_points, n_lines)) for i in range(n_lines)]
    order = []
    for line, members in enumerate(per_line):
        k = len(members)
        slots = [(-0.45 + (j + 0.5) * 0.9 / k + rng.uniform(-0.25, 0.25) * 0.9 / k) * AREA_SIZE_M for j in range(k)]
        if line % 2:
            slots.reverse()  # serpentine: the LMUAV flies back along every other line
        order += [(line, s) for s in slots]
    for idx, (line, s) in enumerate(order):
        c = (line - (n_lines - 1) / 2) * spacing + rng.uniform(-0.08, 0.08) * spacing
        en = s * along + c * cross
        g_h = ground_height(terrain, en[0], en[1], phases)
        agl = rng.uniform(*difficulty.lmuav_agl_m)
        lon, lat, h = enu_to_geodetic(np.array([en[0], en[1], g_h + agl - h0]), *origin)
        lacks = bool(rng.random() < difficulty.p_missing_colours)
        if lacks:
            if rng.random() < 0.7:
                missing = {int(rng.integers(4))}
            else:  # two colours; red+blue alone cannot carry a check digit (their digit sum is always even)
                pairs = [p for p in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)) if p != (0, 2)]
                missing = set(pairs[int(rng.integers(len(pairs)))])
            h_range = (g_h + difficulty.lmuav_agl_m[0], g_h + difficulty.lmuav_agl_m[1])
            alt = None
            for window_m in (6.0, 12.0, 25.0):  # the high latitude digits change every ~11 m: look further if needed
                alt = position_lacking_colours(lon, lat, h_range, window_m, set(range(4)) - missing, rng, config)
                if alt is not None:
                    break
            if alt is None:
                lacks = False
            else:
                lon, lat, h = alt
        lon, lat, h = _quantised(float(lon), float(lat), float(h), config)
        enu = geodetic_to_enu(lon, lat, h, *origin)
        heading = rng.uniform(-180.0, 180.0)
        cps.append(
            ControlPoint(
                index=idx,
                enu=enu,
                lon=lon,
                lat=lat,
                h=h,
                heading_deg=heading,
                sequence=encode_position(lon, lat, h, config),
                ground_h=g_h,
                agl_m=h - g_h,
                strip_line=line,
                lacks_colours_by_design=lacks,
                texture=int(rng.integers(n_textures)),
                texture_gsd_m=float(rng.uniform(0.85, 1.2)),
                texture_rotation_deg=float(rng.uniform(0, 360)),
                texture_centre_en=(float(enu[0] + rng.uniform(-25, 25)), float(enu[1] + rng.uniform(-25, 25))),
            )
        )

    # LMUAV timeline: home 40 m before the first point, straight legs, hover at each point
    t0 = T_EPOCH + float(rng.uniform(0, 6 * 3600))
    home = cps[0].enu + np.array([-40.0 * along[0], -40.0 * along[1], 0.0])
    home[2] = ground_height(terrain, home[0], home[1], phases) - h0 + 2.0
    waypoints = [(t0, home, cps[0].heading_deg)]
    t = t0 + 3.0
    waypoints.append((t, home.copy(), cps[0].heading_deg))
    hover_s = SETTLE_S + frames_per_point * FRAME_INTERVAL_S + 1.0
    prev = home
    for cp in cps:
        leg = cp.enu - prev
        t += max(np.hypot(leg[0], leg[1]) / CRUISE_MPS, abs(leg[2]) / CLIMB_MPS) + 2.0
        cp.t_arrive = t
        waypoints.append((t, cp.enu.copy(), cp.heading_deg))
        t += hover_s
        cp.t_leave = t
        waypoints.append((t, cp.enu.copy(), cp.heading_deg))
        prev = cp.enu
    t_end = t + 2.0

    telemetry = _telemetry(rng, waypoints, t0, t_end, origin, difficulty, template.lever_arm_m)
    shots = _shots(rng, cps, origin, camera, template, difficulty, frames_per_point, az)
    return FlightPlan(
        terrain_name=terrain_name,
        terrain=terrain,
        origin=origin,
        strip_azimuth_deg=az,
        control_points=cps,
        shots=shots,
        telemetry=telemetry,
    )


def _telemetry(
    rng: np.random.Generator,
    waypoints: list[tuple[float, np.ndarray, float]],
    t0: float,
    t_end: float,
    origin: tuple[float, float, float],
    difficulty: Difficulty,
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> list[dict]:
    """5 Hz link records: the GNSS antenna's true position (the array origin less the template's lever arm)
    + a drifting (Ornstein-Uhlenbeck) bias + white noise, some records lost."""
    times = np.arange(t0, t_end, 1.0 / TELEMETRY_HZ)
    wt = np.array([w[0] for w in waypoints])
    wp = np.array([w[1] for w in waypoints])
    pos = np.column_stack([np.interp(times, wt, wp[:, k]) for k in range(3)])
    # the heading the LMUAV holds (it turns to the next point's heading while flying there)
    seg = np.clip(np.searchsorted(wt, times, side="right"), 0, len(waypoints) - 1)
    heading = np.array([waypoints[i][2] for i in seg])
    lever = np.asarray(lever_arm_m, float)
    if lever.any():
        for yaw_deg in np.unique(heading):
            at = heading == yaw_deg
            pos[at] -= body_to_enu(lever[:2], float(yaw_deg), z_body=lever[2]).reshape(3)
    dt = 1.0 / TELEMETRY_HZ
    a = math.exp(-dt / BIAS_CORRELATION_S)
    sigma = difficulty.telemetry_bias_m * np.array([1.0, 1.0, 1.5])
    bias = np.empty_like(pos)
    bias[0] = rng.standard_normal(3) * sigma
    steps = rng.standard_normal(pos.shape) * sigma * math.sqrt(1 - a * a)
    for k in range(1, len(times)):
        bias[k] = a * bias[k - 1] + steps[k]
    noise = rng.standard_normal(pos.shape) * difficulty.telemetry_noise_m * np.array([1.0, 1.0, 1.5])
    measured = enu_to_geodetic(pos + bias + noise, *origin)
    yaw = heading + rng.standard_normal(len(times)) * 2.0
    kept = rng.random(len(times)) >= difficulty.telemetry_loss
    return [
        {
            "t": round(float(times[k]), 3),
            "vehicle": "lmuav-1",
            "lon": round(float(measured[k, 0]), 9),
            "lat": round(float(measured[k, 1]), 9),
            "h": round(float(measured[k, 2]), 3),
            "yaw": round(_wrap(float(yaw[k])), 2),
        }
        for k in range(len(times))
        if kept[k]
    ]


def _pose_from(enu: np.ndarray, yaw: float, pitch: float, roll: float, origin: tuple[float, float, float]) -> CameraPose:
    lon, lat, h = enu_to_geodetic(enu, *origin)
    return CameraPose(lon=float(lon), lat=float(lat), h=float(h), yaw=yaw, pitch=pitch, roll=roll)


def _shots(
    rng: np.random.Generator,
    cps: list[ControlPoint],
    origin: tuple[float, float, float],
    camera: CameraIntrinsics,
    template: LedTemplate,
    difficulty: Difficulty,
    per_point: int,
    strip_az: float,
) -> list[Shot]:
    """Observer poses: the target at a chosen image point, range and off-nadir angle within the preset; the photos
    of a control point come alternately from the two flight strips it lies between (cross-flight-line)."""
    cross = np.array([math.cos(math.radians(strip_az)), -math.sin(math.radians(strip_az))])
    K, dist = camera_matrix(camera), np.asarray(camera.dist, float)
    att_bias = rng.standard_normal(3) * difficulty.attitude_sigma_deg
    shots: list[Shot] = []
    radius_m = template.extent_radius_m() + 0.3
    for cp in cps:
        for k in range(per_point):
            t = cp.t_arrive + SETTLE_S + k * FRAME_INTERVAL_S + float(rng.uniform(-0.3, 0.3))
            u = rng.random()
            placement = (
                "outside"
                if u < difficulty.p_out_of_view
                else "partial"
                if u < difficulty.p_out_of_view + difficulty.p_partial
                else "inside"
            )
            for _ in range(500):
                rng_m = rng.uniform(*difficulty.range_m)
                r_px = radius_m * camera.fx / rng_m
                yaw = rng.uniform(-180.0, 180.0)
                pitch = rng.uniform(*difficulty.gimbal_pitch_deg)
                roll = rng.normal(0.0, 0.3)
                if placement == "inside":
                    m = r_px + 10
                    px = (rng.uniform(m, camera.width - 1 - m), rng.uniform(m, camera.height - 1 - m))
                elif placement == "partial":
                    side = rng.integers(4)
                    off = rng.uniform(-0.7, 0.3) * r_px  # centre just inside or just outside the edge
                    along_edge = rng.uniform(0.2, 0.8)
                    px = [
                        (off, along_edge * camera.height),
                        (camera.width - 1 - off, along_edge * camera.height),
                        (along_edge * camera.width, off),
                        (along_edge * camera.width, camera.height - 1 - off),
                    ][side]
                else:
                    gap = rng.uniform(2.0, 8.0) * r_px
                    px = (-gap if rng.random() < 0.5 else camera.width - 1 + gap, rng.uniform(0, camera.height))
                norm = cv2.undistortPoints(np.array([[px]], float), K, dist).reshape(2) if placement != "outside" else (
                    (np.array(px) - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
                )
                ray_cam = np.array([norm[0], norm[1], 1.0])
                rot = rotation_cam_from_enu(yaw, pitch, roll)
                ray = rot.T @ ray_cam
                ray /= np.linalg.norm(ray)
                if ray[2] >= -0.3:
                    continue
                off_nadir = math.degrees(math.acos(-ray[2]))
                if placement != "outside" and off_nadir > difficulty.max_off_nadir_deg:
                    continue
                cam_enu = cp.enu - rng_m * ray
                side = 1.0 if k % 2 == 0 else -1.0
                if side * float((cam_enu[:2] - cp.enu[:2]) @ cross) < 0:
                    continue  # on the other strip
                if placement == "outside" and project_in_view(rng_m * ray, rot, camera, margin_px=r_px)[1][0]:
                    continue  # a distorting lens can still show a point placed just past the edge
                break
            else:
                raise RuntimeError("could not place the observer; the difficulty preset is inconsistent")
            true_pose = _pose_from(cam_enu, *rotation_to_angles(rot), origin)
            # observer's own measurement: RTK position (cm) and gimbal attitude (bias + noise)
            pos_err = rng.standard_normal(3) * difficulty.rtk_sigma_m * np.array([1.0, 1.0, 2.0])
            att = np.array([yaw, pitch, roll]) + att_bias + rng.standard_normal(3) * difficulty.attitude_sigma_deg
            measured_rot = rotation_cam_from_enu(*att)
            measured = _pose_from(cam_enu + pos_err, *rotation_to_angles(measured_rot), origin)
            tilt = rng.standard_normal(2) * difficulty.lmuav_tilt_deg
            shots.append(
                Shot(
                    index=len(shots),
                    t=t,
                    cp=cp.index,
                    true_pose=true_pose,
                    measured_pose=measured,
                    cam_enu=cam_enu,
                    target_pitch_deg=float(tilt[0]),
                    target_roll_deg=float(tilt[1]),
                    off_nadir_deg=off_nadir,
                    placement=placement,
                    strip_side="right" if k % 2 == 0 else "left",
                )
            )
    return shots
