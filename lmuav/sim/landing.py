"""`lmuav sim landing`: the landing platform seen by the LMUAV's downward camera, with ground truth.

Each image: a real aerial photo laid on the ground as texture (with colour clutter painted on it),
the printed A3 platform laid on that ground, both seen through the camera by ray casting
(lmuav.sim.common.ground_maps, lens distortion included), then light (sun and sky with hard
shadows, cloud, shade or indoor lamps, specular glare on the paper), occluders above the sheet,
exposure, a camera colour matrix with white-balance error, blur, noise, the sRGB tone curve and
JPEG. Truth follows shared/spec/dataset.md ("landing" layout) with every condition in ``tags``.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from lmuav.datasets import write_jsonl
from lmuav.errors import UserError
from lmuav.geometry import project_enu
from lmuav.sim.common import (
    DisplayNoise,
    GroundTexture,
    Sensor,
    aerial_dir,
    aerial_photos,
    ground_maps,
    linear_to_srgb,
    load_aerial,
    prepare_output,
    progress_bar,
    srgb_to_linear,
    write_image,
    write_json,
)
from schemas.camera import CameraIntrinsics
from schemas.dataset import LandingTruth
from schemas.landing_platform import MARKER_CODES, LandingPlatform, load_platform

LIGHTINGS = ("sunny", "cloudy", "shade", "indoor")

LANDING_CAMERA = CameraIntrinsics(
    # 4 MP (2560 x 1944) mode of a phone camera like the paper's Galaxy S6: 4.3 mm lens, ~55 deg horizontal view
    width=2560, height=1944, fx=2470.0, fy=2470.0, cx=1279.5, cy=971.5, dist=[0.045, -0.09, 0.0002, -0.0001, 0.02],
)


@dataclass(frozen=True)
class LandingDifficulty:
    name: str
    distance_m: tuple[float, float]
    inclination_deg: tuple[float, float]
    lighting_weights: tuple[float, float, float, float]
    """Probability of sunny, cloudy, shade, indoor."""
    p_negative: float
    clutter: tuple[int, int]
    """Number of coloured objects painted on the ground (marker-like colours among them)."""
    p_shadow: float
    """Sunny frames: a hard shadow edge crosses the view."""
    p_glare: float
    """Sunny and indoor frames: a specular highlight on the paper."""
    glare_gain: tuple[float, float]
    p_occluder: float
    max_occluded: int
    """Markers an occluder may hide (a positive keeps at least three markers visible)."""
    wb_error: float
    exposure_ev: float
    """Standard deviation of the auto-exposure error."""
    blur_px: tuple[float, float]
    p_motion_blur: float
    jpeg_quality: tuple[int, int]


DIFFICULTIES: dict[str, LandingDifficulty] = {
    "easy": LandingDifficulty(
        "easy", (0.6, 6.0), (0.0, 30.0), (0.25, 0.35, 0.2, 0.2), 0.2, (0, 3), 0.0, 0.0, (1.0, 1.0), 0.0, 0,
        0.02, 0.15, (0.4, 0.8), 0.0, (90, 95),
    ),
    "paper": LandingDifficulty(
        "paper", (0.6, 12.0), (0.0, 68.0), (0.35, 0.25, 0.2, 0.2), 0.2, (2, 8), 0.4, 0.3, (1.5, 4.0), 0.2, 2,
        0.03, 0.3, (0.5, 1.1), 0.05, (82, 95),
    ),
    "hard": LandingDifficulty(
        "hard", (0.6, 12.0), (0.0, 68.0), (0.4, 0.2, 0.2, 0.2), 0.2, (6, 20), 0.6, 0.5, (2.0, 6.0), 0.4, 3,
        0.05, 0.45, (0.5, 1.4), 0.12, (72, 92),
    ),
}

CLUTTER_PALETTE_SRGB: tuple[tuple[int, int, int], ...] = (
    (200, 40, 40), (40, 140, 60), (230, 200, 40), (240, 120, 30), (120, 60, 160), (60, 90, 200),
    (220, 90, 150), (150, 110, 80), (90, 170, 200), (250, 250, 245),
)
"""Common man-made colours on the ground besides the markers' own (toys, litter, paint, tarps)."""

SHEET_PX_PER_MM = (8.0, 4.0, 2.0, 1.0, 0.5, 0.25)
PAPER_REFLECTANCE = 0.85


def difficulty(name: str) -> LandingDifficulty:
    if name not in DIFFICULTIES:
        raise UserError(f"unknown difficulty {name!r}; choose one of {', '.join(DIFFICULTIES)}")
    return DIFFICULTIES[name]


@cache
def sheet_textures(platform_name: str) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """The printed sheet as sRGB (BGR) textures at several px/mm, with a marker-label texture (0 paper, r+1)."""
    platform = load_platform(platform_name)
    out = {}
    for ppm in SHEET_PX_PER_MM:
        w, h = round(platform.sheet_mm[0] * ppm), round(platform.sheet_mm[1] * ppm)
        img = np.empty((h, w, 3), np.uint8)
        img[:] = platform.background_srgb[::-1]
        labels = np.zeros((h, w), np.uint8)
        for r, m in enumerate(platform.markers):
            pts = (m.polygon() * [1, -1] + np.array(platform.sheet_mm) / 2) * ppm
            poly = [np.round(pts * 16).astype(np.int32)]
            cv2.fillPoly(img, poly, m.print_srgb[::-1], lineType=cv2.LINE_AA, shift=4)
            cv2.fillPoly(labels, poly, r + 1, shift=4)
        out[ppm] = (img, labels)
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _camera_pose(rng: np.random.Generator, cam: CameraIntrinsics, dist_m: float, incl_deg: float):
    """Camera centre relative to N (ENU metres) and R_cam_from_enu: N at a random pixel, any roll, no sky."""
    az = rng.uniform(0, 2 * math.pi)
    t = math.radians(incl_deg)
    centre = dist_m * np.array([math.sin(t) * math.cos(az), math.sin(t) * math.sin(az), math.cos(t)])
    to_n = _unit(-centre)
    corners = np.array([[0, 0], [cam.width, 0], [0, cam.height], [cam.width, cam.height], [cam.width / 2, 0],
                        [cam.width / 2, cam.height], [0, cam.height / 2], [cam.width, cam.height / 2]], float)
    corner_rays = np.column_stack([(corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy, np.ones(8)])
    corner_rays /= np.linalg.norm(corner_rays, axis=1, keepdims=True)
    for attempt in range(200):
        spread = 0.8 if attempt < 150 else 0.3
        u = cam.cx + rng.uniform(-spread, spread) * cam.width / 2
        v = cam.cy + rng.uniform(-spread, spread) * cam.height / 2
        ray = _unit(np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0]))
        roll = rng.uniform(0, 2 * math.pi)
        helper = np.array([math.cos(roll), math.sin(roll), 0.0])
        if abs(np.dot(helper, to_n)) > 0.95:
            continue
        right = _unit(np.cross(to_n, np.cross(helper, to_n)))
        down = np.cross(to_n, right)
        r0 = np.stack([right, down, to_n])
        rot = _rotation_taking(np.array([0.0, 0.0, 1.0]), ray) @ r0
        if (corner_rays @ rot)[:, 2].max() < -0.12:  # every border ray meets the ground well before the horizon
            return centre, rot
    raise RuntimeError("no camera orientation keeps the sky out of view")


def _ground_texture(rng: np.random.Generator, photos: list[tuple[Path, float]], indoor: bool, n_clutter: int,
                    platform: LandingPlatform) -> tuple[np.ndarray, float, list[str]]:
    """A crop of a real aerial photo used as ground material at a few mm per pixel, with clutter painted on."""
    path, _ = photos[int(rng.integers(len(photos)))]
    photo = load_aerial(path, 2)
    size = 1024
    y0 = int(rng.integers(0, photo.shape[0] - size))
    x0 = int(rng.integers(0, photo.shape[1] - size))
    tex = photo[y0:y0 + size, x0:x0 + size].copy()
    tex = np.rot90(tex, int(rng.integers(4))).copy()
    gsd_m = rng.uniform(0.004, 0.012)
    tags = [path.parent.name]
    if indoor:  # a floor: the photo's texture desaturated and tinted, with tile joints
        grey = cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY).astype(np.float32)
        tint = rng.uniform(0.92, 1.05, 3).astype(np.float32)
        tex = np.clip(grey[:, :, None] * 0.5 * tint + rng.uniform(60, 130), 0, 255).astype(np.uint8)
        tile_px = int(rng.uniform(0.3, 0.6) / gsd_m)
        for k in range(0, size, tile_px):
            cv2.line(tex, (k, 0), (k, size - 1), (60, 60, 60), 2)
            cv2.line(tex, (0, k), (size - 1, k), (60, 60, 60), 2)
        tags.append("floor")
    marker_colours = [m.print_srgb for m in platform.markers]
    for _ in range(n_clutter):
        like_marker = rng.random() < 0.5
        base = marker_colours[int(rng.integers(6))] if like_marker else CLUTTER_PALETTE_SRGB[int(rng.integers(10))]
        colour = np.clip(np.array(base[::-1]) + rng.normal(0, 12, 3), 0, 255)
        cx, cy = rng.uniform(0, size, 2)
        r_px = rng.uniform(0.02, 0.25) / gsd_m
        kind = rng.integers(3)
        if kind == 0:
            axes = (int(r_px), int(r_px * rng.uniform(0.3, 1.0)))
            cv2.ellipse(tex, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, colour.tolist(), -1, cv2.LINE_AA)
        else:
            n = 3 if kind == 1 else 4
            ang = np.sort(rng.uniform(0, 2 * math.pi, n))
            pts = np.column_stack([cx + r_px * np.cos(ang), cy + r_px * rng.uniform(0.4, 1.0) * np.sin(ang)])
            cv2.fillPoly(tex, [pts.astype(np.int32)], colour.tolist(), cv2.LINE_AA)
    return tex, gsd_m, tags


def render_one(index: int, seed: int, diff: LandingDifficulty, photos: list[tuple[Path, float]], platform: LandingPlatform,
               cam: CameraIntrinsics) -> tuple[np.ndarray, LandingTruth, int]:
    rng = np.random.default_rng([seed, index])
    lighting = LIGHTINGS[int(rng.choice(4, p=np.asarray(diff.lighting_weights) / sum(diff.lighting_weights)))]
    negative = rng.random() < diff.p_negative
    dist_m = float(rng.uniform(*diff.distance_m))
    incl = float(np.degrees(np.arccos(rng.uniform(math.cos(math.radians(diff.inclination_deg[1])),
                                                  math.cos(math.radians(diff.inclination_deg[0]))))))
    centre, rot = _camera_pose(rng, cam, dist_m, incl)
    heading = float(rng.uniform(0, 360))
    tex, gsd_m, ground_tags = _ground_texture(rng, photos, lighting == "indoor", int(rng.integers(diff.clutter[0], diff.clutter[1] + 1)), platform)
    ground = GroundTexture(tex, gsd_m, (float(-centre[0] + rng.uniform(-1, 1)), float(-centre[1] + rng.uniform(-1, 1))), float(rng.uniform(0, 360)))
    mx, my = ground_maps(cam, rot, -float(centre[2]), ground)
    bg = cv2.remap(ground.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    lin = srgb_to_linear(bg) * np.float32(rng.uniform(0.9, 1.6))
    h_img, w_img = cam.height, cam.width
    tags: dict = {"difficulty": diff.name, "ground": ground_tags, "heading_deg": round(heading, 2)}

    # the sheet, through the same ray casting as the ground
    pts_mm = np.array([m.polygon_centroid_mm() for m in platform.markers])
    hw, hh = platform.sheet_mm[0] / 2, platform.sheet_mm[1] / 2
    px_per_mm = cam.fx / (dist_m * 1000.0)
    ppm = min((p for p in SHEET_PX_PER_MM if p >= px_per_mm * 1.2), default=SHEET_PX_PER_MM[0])
    sheet_img, sheet_lab = sheet_textures(platform.name)[ppm]

    def sheet_to_enu(xy_mm: np.ndarray) -> np.ndarray:
        a = math.radians(heading)
        x, y = xy_mm[:, 0] / 1000, xy_mm[:, 1] / 1000
        e = x * math.cos(a) - y * math.sin(a) - centre[0]
        n = x * math.sin(a) + y * math.cos(a) - centre[1]
        return np.column_stack([e, n, np.full(len(x), -centre[2])])

    label_img = np.zeros((h_img, w_img), np.uint8)
    window = None
    if not negative:
        corners, _ = project_enu(sheet_to_enu(np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]])), rot, cam)
        x0, y0 = np.floor(np.nanmin(corners, 0)).astype(int) - 4
        x1, y1 = np.ceil(np.nanmax(corners, 0)).astype(int) + 4
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w_img), min(y1, h_img)
        if x1 > x0 and y1 > y0:
            window = (slice(y0, y1), slice(x0, x1))
            sheet_tex = GroundTexture(sheet_img, 0.001 / ppm, (float(-centre[0]), float(-centre[1])), heading)
            smx, smy = ground_maps(cam, rot, -float(centre[2]), sheet_tex)
            wmx, wmy = smx[window], smy[window]
            paper = cv2.remap(sheet_img, wmx, wmy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
            alpha = cv2.remap(np.full(sheet_img.shape[:2], 255, np.uint8), wmx, wmy, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32)[:, :, None] / 255
            label_img[window] = cv2.remap(sheet_lab, wmx, wmy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            lin[window] = lin[window] * (1 - alpha) + srgb_to_linear(paper) * np.float32(PAPER_REFLECTANCE) * alpha

    # light: sun + sky (hard shadows), cloud, shade, lamps
    if lighting == "sunny":
        sun = np.array([0.93, 0.98, 1.0], np.float32) * rng.uniform(2.2, 3.2)
        sky = np.array([1.0, 0.9, 0.8], np.float32) * rng.uniform(0.35, 0.6)
    elif lighting == "cloudy":
        sun = np.zeros(3, np.float32)
        sky = np.array([1.0, 0.97, 0.93], np.float32) * rng.uniform(1.2, 1.8)
    elif lighting == "shade":
        sun = np.zeros(3, np.float32)
        sky = np.array([1.0, 0.88, 0.76], np.float32) * rng.uniform(0.5, 0.9)
    else:
        warm = rng.uniform(0.55, 0.95)
        sun = np.zeros(3, np.float32)
        sky = np.array([warm, 0.5 * (1 + warm), 1.0], np.float32) * rng.uniform(0.8, 1.4)
    lit = np.ones((h_img, w_img), np.float32)
    if lighting == "sunny" and rng.random() < diff.p_shadow:
        # a shadow edge (building, tree, the vehicle itself) through a random point of the view
        p = rng.uniform([0, 0], [w_img, h_img])
        a = rng.uniform(0, 2 * math.pi)
        far = 4 * (w_img + h_img)
        wobble = [p + far * np.array([math.cos(a + s), math.sin(a + s)]) for s in np.linspace(-1.2, 1.2, 7)]
        poly = np.array([p - far * np.array([-math.sin(a), math.cos(a)]), *wobble, p + far * np.array([-math.sin(a), math.cos(a)])])
        cv2.fillPoly(lit, [poly.astype(np.int32)], 0.0)
        lit = cv2.GaussianBlur(lit, (0, 0), rng.uniform(0.8, 3.0))
        tags["shadow"] = True
    lin *= sky + lit[:, :, None] * sun if sun.any() else sky
    if window is not None and lighting in ("sunny", "indoor") and rng.random() < diff.p_glare:
        ys, xs = np.nonzero(label_img[window])
        if len(xs):
            k = int(rng.integers(len(xs)))
            gx, gy = xs[k] + window[1].start, ys[k] + window[0].start
            extent = max(window[1].stop - window[1].start, window[0].stop - window[0].start)
            sig = extent * rng.uniform(0.03, 0.1)
            yy, xx = np.ogrid[window[0], window[1]]
            blob = np.exp(-(((xx - gx) / sig) ** 2 + ((yy - gy) / (sig * rng.uniform(0.4, 1.0))) ** 2) / 2).astype(np.float32)
            tint = sun if sun.any() else sky
            lin[window] += blob[:, :, None] * tint * np.float32(rng.uniform(*diff.glare_gain))
            tags["glare"] = True

    # occluders above the sheet (grass, a leg of the vehicle, a stick): they hide markers for the truth
    occluded = np.zeros((h_img, w_img), bool)
    if rng.random() < diff.p_occluder and window is not None:
        for _ in range(int(rng.integers(1, 3))):
            ys, xs = np.nonzero(label_img[window])
            if not len(xs):
                break
            k = int(rng.integers(len(xs)))
            cx, cy = xs[k] + window[1].start, ys[k] + window[0].start
            r_px = (window[1].stop - window[1].start) * rng.uniform(0.05, 0.25)
            ang = np.sort(rng.uniform(0, 2 * math.pi, 5))
            poly = np.column_stack([cx + r_px * np.cos(ang), cy + r_px * rng.uniform(0.3, 1.0) * np.sin(ang)]).astype(np.int32)
            occ = np.zeros((h_img, w_img), np.uint8)
            cv2.fillPoly(occ, [poly], 1)
            colour = lin[min(max(int(cy) + int(r_px * 3), 0), h_img - 1), min(max(int(cx), 0), w_img - 1)] * rng.uniform(0.3, 1.0)
            lin[occ.astype(bool)] = colour
            occluded |= occ.astype(bool)
        tags["occluder"] = True

    # truth: a marker is visible when at least half of its projected area is in view and not occluded
    markers_px: dict[str, tuple[float, float] | None] = dict.fromkeys(MARKER_CODES)
    visible_count = 0
    if window is not None:
        cent_px, _ = project_enu(sheet_to_enu(pts_mm), rot, cam)
        counts = np.bincount(label_img[~occluded].ravel(), minlength=7)
        for r, m in enumerate(platform.markers):
            poly_px, _ = project_enu(sheet_to_enu(m.polygon()), rot, cam)
            expected = abs(cv2.contourArea(poly_px.astype(np.float32)))
            if expected > 0 and counts[r + 1] >= 0.5 * expected:
                markers_px[m.code] = (round(float(cent_px[r, 0]), 2), round(float(cent_px[r, 1]), 2))
                visible_count += 1
    visible = not negative and visible_count >= 3

    # camera: exposure, colour matrix with white balance error, blur, noise, tone curve
    lum = lin[::8, ::8].mean(axis=2)
    exposure = 0.18 / max(float(lum.mean()), 1e-4) * 2 ** rng.normal(0, diff.exposure_ev)
    wb = (np.mean(sky + sun) / (sky + sun)) * (1 + rng.normal(0, diff.wb_error, 3))
    sat = rng.uniform(0.9, 1.15)
    mix = np.full((3, 3), (1 - sat) / 3) + np.eye(3) * sat + rng.normal(0, 0.02, (3, 3))
    matrix = (mix * wb[None, :] * exposure).astype(np.float32)
    lin = cv2.transform(lin, matrix)
    blur = rng.uniform(*diff.blur_px)
    lin = cv2.GaussianBlur(lin, (0, 0), blur)
    if rng.random() < diff.p_motion_blur:
        length = int(rng.integers(5, 25))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2, :] = 1 / length
        kernel = cv2.warpAffine(kernel, cv2.getRotationMatrix2D((length / 2 - 0.5, length / 2 - 0.5), rng.uniform(0, 180), 1), (length, length))
        lin = cv2.filter2D(lin, -1, kernel / max(kernel.sum(), 1e-6))
        tags["motion_blur_px"] = length
    out = linear_to_srgb(lin)
    # in-camera sharpening (unsharp mask), as phone cameras apply before JPEG
    sharpen = rng.uniform(0.4, 1.0)
    out = cv2.addWeighted(out, 1 + sharpen, cv2.GaussianBlur(out, (0, 0), 1.2), -sharpen, 0)
    level = 0.2 if lighting != "shade" else 0.08
    noise = DisplayNoise(rng, Sensor().display_sigma(level) * (1.8 if lighting in ("shade", "indoor") else 1.0),
                         out.shape[:2], tile=257, margin=64)
    out = noise.apply(out, rng)
    quality = int(rng.integers(diff.jpeg_quality[0], diff.jpeg_quality[1] + 1))
    tags.update(jpeg_quality=quality, visible_markers=visible_count, blur_px=round(blur, 2), sharpen=round(sharpen, 2))

    if visible:
        origin_up, _ = project_enu(sheet_to_enu(np.array([[0.0, 0.0], [0.0, platform.unit_a_mm]])), rot, cam)
        angle = math.degrees(math.atan2(-(origin_up[1, 1] - origin_up[0, 1]), origin_up[1, 0] - origin_up[0, 0]))
        truth = LandingTruth(
            image="", visible=True, markers_px=markers_px,
            center_px=(round(float(origin_up[0, 0]), 2), round(float(origin_up[0, 1]), 2)),
            angle_deg=round(angle, 3), distance_m=round(dist_m, 4), inclination_deg=round(incl, 3), lighting=lighting, tags=tags,
        )
    else:
        if not negative:
            tags["platform_hidden"] = True
        truth = LandingTruth(image="", visible=False, markers_px=dict.fromkeys(MARKER_CODES), lighting=lighting, tags=tags)
    return out, truth, quality


def _render_to_file(args: tuple) -> dict:
    index, seed, diff, photos, platform, cam, out_dir = args
    img, truth, quality = render_one(index, seed, diff, photos, platform, cam)
    name = f"images/{index:05d}.jpg"
    write_image(out_dir / name, img, quality)
    truth.image = name
    return truth.model_dump(mode="json")


def simulate_landing(
    out: Path, count: int = 200, seed: int = 100, difficulty_name: str = "paper", *, aerial: Path | None = None,
    workers: int = 1, force: bool = False, scale: float = 1.0, show_progress: bool = True,
) -> Path:
    """Write a landing image set (dataset.json, images/, truth.jsonl) and return its folder."""
    if count < 1:
        raise UserError("--count must be at least 1")
    if not 0.1 <= scale <= 1.0:
        raise UserError(f"--scale {scale} is outside 0.1..1")
    diff = difficulty(difficulty_name)
    platform = load_platform()
    cam = LANDING_CAMERA
    if scale != 1.0:
        w, h = round(cam.width * scale), round(cam.height * scale)
        cam = cam.model_copy(update={"width": w, "height": h, "fx": cam.fx * w / cam.width, "fy": cam.fy * h / cam.height,
                                     "cx": (cam.cx + 0.5) * w / cam.width - 0.5, "cy": (cam.cy + 0.5) * h / cam.height - 0.5})
    photos = aerial_photos(aerial_dir(aerial))
    out = prepare_output(Path(out), "images", force)
    write_json(out / "dataset.json", {"kind": "landing", "version": 1, "platform": platform.name,
                                      "camera": cam.model_dump(mode="json"),
                                      "generator": {"tool": "lmuav sim landing", "seed": seed, "difficulty": diff.name, "count": count}})
    jobs = [(i, seed, diff, photos, platform, cam, out) for i in range(count)]
    lines = []
    with progress_bar(f"landing {diff.name}", count, show_progress) as advance:
        if workers > 1:
            with ProcessPoolExecutor(workers) as pool:
                for line in pool.map(_render_to_file, jobs, chunksize=4):
                    lines.append(line)
                    advance()
        else:
            for job in jobs:
                lines.append(_render_to_file(job))
                advance()
    write_jsonl(out / "truth.jsonl", lines)
    return out
