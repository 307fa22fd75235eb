"""Small synthetic observer photos for the ROI and spot tests: a known pose, LEDs drawn as gaussian spots."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmuav.geometry import body_to_enu, enu_to_geodetic, pose_rotation, project_enu
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.led_template import LedTemplate, load_template
from schemas.messages import CameraFrame, TargetTelemetry
from services.frames.images import encode_jpeg

COLOURS_BGR = {0: (255, 255, 255), 1: (40, 40, 255), 2: (60, 255, 60), 3: (255, 80, 40)}
CAMERA_LON, CAMERA_LAT, CAMERA_H = 114.35, 30.52, 120.0


@dataclass
class Scene:
    frame: CameraFrame
    image: np.ndarray
    prior: TargetTelemetry
    leds_px: np.ndarray
    template: LedTemplate
    center_px: np.ndarray


def draw_spot(image: np.ndarray, x: float, y: float, sigma: float, colour: tuple[int, int, int], gain: float) -> None:
    r = int(4 * sigma + 3)
    x0, y0 = max(0, int(x) - r), max(0, int(y) - r)
    x1, y1 = min(image.shape[1], int(x) + r + 1), min(image.shape[0], int(y) + r + 1)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
    core = np.clip(g * gain, 0, 1)[..., None]
    rim = np.array(colour, float) * np.clip(g * gain * 1.6, 0, 1)[..., None]
    patch = image[y0:y1, x0:x1].astype(float)
    # saturated white core, colour towards the rim, added onto the background
    image[y0:y1, x0:x1] = np.clip(patch + rim + core * 255 * (g[..., None] > 0.6), 0, 255).astype(np.uint8)


def make_scene(
    *,
    range_m: float = 40.0,
    width: int = 640,
    height: int = 480,
    f: float = 1400.0,
    offset_px: tuple[float, float] = (0.0, 0.0),
    heading: float = 20.0,
    sigma_scale: float = 0.22,
    background: int = 60,
    noise: float = 3.0,
    glints: int = 0,
    seed: int = 0,
    dist: tuple[float, ...] = (-0.05, 0.01, 0.0, 0.0, 0.0),
    gain: float = 3.0,
    hidden: tuple[int, ...] = (),
) -> Scene:
    rng = np.random.default_rng(seed)
    template = load_template()
    camera = CameraIntrinsics(width=width, height=height, fx=f, fy=f, cx=width / 2 - 0.5, cy=height / 2 - 0.5, dist=list(dist))
    pose = CameraPose(lon=CAMERA_LON, lat=CAMERA_LAT, h=CAMERA_H, yaw=10.0, pitch=-90.0, roll=0.0)
    rotation = pose_rotation(pose)
    # target origin on the optical axis, shifted in the image by offset_px
    ray = np.linalg.solve(rotation, np.array([offset_px[0] / f, offset_px[1] / f, 1.0]))
    origin = ray / ray[2] * -range_m if ray[2] < 0 else ray * range_m
    leds_enu = origin + body_to_enu(template.xy_m(), heading)
    leds_px, _ = project_enu(leds_enu, rotation, camera)
    center_px = project_enu(origin, rotation, camera)[0][0]
    image = np.clip(rng.normal(background, noise, (height, width, 3)), 0, 255).astype(np.uint8)
    spacing_px = template.min_spacing_units() * template.unit_m * f / range_m
    sigma = float(np.clip(sigma_scale * spacing_px, 0.7, 1.6))  # LED images stay small at short range
    for i, (x, y) in enumerate(leds_px):
        if i in hidden:
            continue
        draw_spot(image, x, y, sigma, COLOURS_BGR[i % 4], gain)
    for _ in range(glints):
        gx, gy = rng.uniform(20, width - 20), rng.uniform(20, height - 20)
        draw_spot(image, gx, gy, 0.8, (255, 255, 255), 2.0)
    lon, lat, h = enu_to_geodetic(origin, CAMERA_LON, CAMERA_LAT, CAMERA_H)
    prior = TargetTelemetry(vehicle="lmuav-1", t=1000.0, lon=float(lon), lat=float(lat), h=float(h), yaw=heading)
    frame = CameraFrame(
        vehicle="observer-1",
        frame="frames/0001.jpg",
        t=1000.05,
        pose=pose,
        camera=camera,
        encoding="jpeg",
        image=encode_jpeg(image, 97),
        pose_sigma_m=0.05,
        attitude_sigma_deg=0.5,
    )
    return Scene(frame, image, prior, leds_px, template, center_px)


def write_dataset(root, scenes: list[Scene], *, telemetry_offset_s: float = 0.0) -> None:
    """A small lmuav-flight dataset (spec layout) of synthetic scenes, one frame each, with truth."""
    import json
    from pathlib import Path

    root = Path(root)
    (root / "frames").mkdir(parents=True, exist_ok=True)
    camera = scenes[0].frame.camera
    (root / "dataset.json").write_text(
        json.dumps({"kind": "lmuav-flight", "version": 1, "camera": camera.model_dump(mode="json"), "led_template": "lmuav-x4-19"})
    )
    frames, telemetry, truth = [], [], []
    for i, sc in enumerate(scenes):
        name = f"frames/{i:04d}.jpg"
        t = 1000.0 + i
        (root / name).write_bytes(sc.frame.image)
        frames.append({"frame": name, "t": t, "camera": sc.frame.pose.model_dump(mode="json")})
        p = sc.prior
        telemetry.append({"t": t + telemetry_offset_s, "vehicle": p.vehicle, "lon": p.lon, "lat": p.lat, "h": p.h, "yaw": p.yaw})
        centre = sc.center_px
        truth.append(
            {
                "frame": name, "vehicle": p.vehicle, "in_view": True, "center_px": [float(centre[0]), float(centre[1])],
                "leds_px": sc.leds_px.tolist(), "range_m": 40.0, "tags": {"terrain": "synthetic"},
            }
        )
    for fname, lines in (("frames.jsonl", frames), ("telemetry.jsonl", telemetry), ("truth.jsonl", truth)):
        (root / fname).write_text("".join(json.dumps(line) + "\n" for line in lines))
