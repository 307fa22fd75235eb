"""Synthetic LED scenes for the colour/decode tests: a camera above the light-marker UAV, LEDs
drawn as spots with a saturated white core and a coloured rim, wrapped as NodeMatches."""

from __future__ import annotations

import numpy as np

from lmuav.geometry import body_to_enu, enu_to_geodetic, project_geodetic
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.led_template import LedTemplate, load_template
from schemas.messages import LightSpot, NodeMatches, RoiResult, TargetTelemetry
from schemas.optical_code import encode_position

RIM_BGR = {
    0: (235, 230, 225),  # white: all three emitters, slightly warm
    1: (40, 50, 235),  # red
    2: (90, 230, 40),  # green (camera crosstalk into blue)
    3: (235, 110, 20),  # blue
}

TARGET = (113.9065789, 29.7940173, 158.57)
CAMERA = CameraIntrinsics(width=4000, height=3000, fx=6000.0, fy=6000.0, cx=2000.0, cy=1500.0)


def observer_pose(target=TARGET, altitude_m: float = 80.0) -> CameraPose:
    lon, lat, h = enu_to_geodetic(np.array([3.0, -2.0, altitude_m]), *target)
    return CameraPose(lon=float(lon), lat=float(lat), h=float(h), yaw=20.0, pitch=-90.0, roll=0.0)


def render_spot(crop: np.ndarray, x: float, y: float, rim_bgr, radius: float, core: float, rng) -> list[tuple[int, int]]:
    """Draw one LED into ``crop`` (local coords) and return its mask pixels (local)."""
    pixels = []
    ri = int(np.ceil(radius))
    for dy in range(-ri, ri + 1):
        for dx in range(-ri, ri + 1):
            px, py = int(round(x)) + dx, int(round(y)) + dy
            d = np.hypot(px - x, py - y)
            if d > radius:
                continue
            if d <= core:
                val = np.array([255, 255, 255], float)
            else:
                val = np.asarray(rim_bgr, float) * (1.0 - 0.3 * (d - core) / max(radius - core, 1e-6))
            val = val + rng.normal(0, 4, 3)
            crop[py, px] = np.clip(val, 0, 255).astype(np.uint8)
            pixels.append((px, py))
    return pixels


def make_matches(
    sequence: str | None = None,
    *,
    template: LedTemplate | None = None,
    target=TARGET,
    prior_offset_m=(0.0, 0.0, 0.0),
    pose: CameraPose | None = None,
    yaw: float = 35.0,
    radius: float = 4.5,
    core: float = 2.0,
    rim_override: dict[int, tuple[int, int, int]] | None = None,
    led_rim: dict[int, tuple[int, int, int]] | None = None,
    brightness_spread: float = 0.1,
    centre_shift_px=(0.0, 0.0),
    hidden: tuple[int, ...] = (),
    seed: int = 0,
) -> tuple[NodeMatches, str]:
    """NodeMatches of a rendered scene showing ``sequence`` (default: the code of ``target``)."""
    rng = np.random.default_rng(seed)
    template = template or load_template()
    pose = pose or observer_pose(target)
    sequence = sequence or encode_position(*target)
    enu = body_to_enu(template.xy_m(), yaw)
    geo = enu_to_geodetic(enu, *target)
    px, _ = project_geodetic(geo[:, 0], geo[:, 1], geo[:, 2], pose, CAMERA)
    centre, _ = project_geodetic(*target, pose, CAMERA)
    x0, y0 = (np.floor(px.min(axis=0)) - 20).astype(int)
    x1, y1 = (np.ceil(px.max(axis=0)) + 20).astype(int)
    w, h = x1 - x0, y1 - y0
    crop = np.clip(rng.normal(60, 8, (h, w, 3)), 0, 255).astype(np.uint8)
    rims = {**RIM_BGR, **(rim_override or {})}
    spots: list[LightSpot] = []
    order = rng.permutation(template.n_leds)
    spot_of_led: list[int | None] = [None] * template.n_leds
    for led in order:
        if led in hidden:
            continue
        gain = 1.0 - brightness_spread * rng.random()
        base = (led_rim or {}).get(int(led), rims[int(sequence[led])])
        rim = tuple(np.asarray(base, float) * gain)
        local = render_spot(crop, px[led, 0] - x0, px[led, 1] - y0, rim, radius, core, rng)
        full = [(a + x0, b + y0) for a, b in local]
        xs, ys = zip(*full, strict=True)
        spot_of_led[led] = len(spots)
        spots.append(
            LightSpot(
                x=float(px[led, 0]), y=float(px[led, 1]), area=float(len(full)), peak=255.0, mean=200.0,
                bbox=(min(xs), min(ys), max(xs) + 1, max(ys) + 1), pixels=full,
            )
        )  # fmt: skip
    e, n, u = prior_offset_m
    prior_geo = enu_to_geodetic(np.array([e, n, u]), *target)
    prior = TargetTelemetry(vehicle="lmuav-1", t=0.0, lon=float(prior_geo[0]), lat=float(prior_geo[1]), h=float(prior_geo[2]), yaw=yaw)
    roi = RoiResult(
        observer="obs-1", vehicle="lmuav-1", frame="frames/0001.jpg", t=0.0, status="ok",
        roi=(float(x0), float(y0), float(x1), float(y1)), prior=prior, pose=pose, camera=CAMERA, spots=spots,
        crop=crop.tobytes(), crop_origin=(int(x0), int(y0)), crop_width=int(w), crop_height=int(h),
    )  # fmt: skip
    nodes = [None if i in hidden else (float(px[i, 0]), float(px[i, 1])) for i in range(template.n_leds)]
    cx, cy = centre[0] + np.asarray(centre_shift_px)
    matches = NodeMatches(
        roi=roi, status="ok", spot_of_led=spot_of_led, confidence=[1.0] * template.n_leds,
        nodes_px=nodes, center_px=(float(cx), float(cy)), method="synthetic",
    )  # fmt: skip
    return matches, sequence
