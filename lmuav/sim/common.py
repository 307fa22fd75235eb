"""Pieces both simulators use: real aerial photos as ground, a ground plane seen by a camera, the sensor
(linear light, noise, gamma, JPEG), output folders and a progress bar.

Image convention: BGR like OpenCV. "Linear" images are float32 scene-referred intensities where 1.0 is the
sensor's clipping level; "display" images are sRGB-encoded uint8.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cv2
import numpy as np
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from lmuav.errors import UserError
from lmuav.geometry import camera_matrix, project_enu
from schemas.camera import CameraIntrinsics

ENV_AERIAL = "LMUAV_AERIAL"
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_AERIAL_DIR = REPO_ROOT.parent / "shared" / "data" / "aerial"

AERIAL_SETS: dict[str, tuple[str, float]] = {
    # folder: (what it shows, ground sampling distance of its photos in metres per pixel)
    "copr": ("sand dunes and scrub (Coal Oil Point Reserve, balloon survey)", 0.025),
    "dji": ("city streets, roofs and cars (Minsk, DJI Mavic Pro at ~100 m)", 0.033),
}


# ---------------------------------------------------------------- aerial photos


def aerial_dir(path: str | Path | None = None) -> Path:
    """The folder of real aerial photos: the argument, else $LMUAV_AERIAL, else ../shared/data/aerial."""
    root = Path(path or os.environ.get(ENV_AERIAL) or DEFAULT_AERIAL_DIR)
    if not root.is_dir():
        raise UserError(f"{root}: aerial photo folder not found (give --aerial DIR or set {ENV_AERIAL})")
    return root


def aerial_photos(root: Path, sets: tuple[str, ...] = tuple(AERIAL_SETS)) -> list[tuple[Path, float]]:
    """(photo, ground sampling distance in m/px) for every JPEG of the named sets, sorted (deterministic)."""
    out = []
    for name in sets:
        gsd = AERIAL_SETS[name][1] if name in AERIAL_SETS else 0.03
        folder = root / name
        if folder.is_dir():
            out += [(p, gsd) for p in sorted(folder.iterdir()) if p.suffix.lower() in (".jpg", ".jpeg", ".png")]
    if not out:
        raise UserError(f"{root}: no aerial photos in {', '.join(sets)}")
    return out


@cache
def load_aerial(path: Path, reduce: int = 1) -> np.ndarray:
    """Decode a photo once per process (BGR uint8); reduce 2, 4 or 8 decodes at that fraction of the size."""
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
    img = cv2.imread(str(path), flag[reduce])
    if img is None:
        raise UserError(f"{path}: cannot decode aerial photo")
    return img


# ---------------------------------------------------------------- ground plane seen by a camera


def scale_camera(camera: CameraIntrinsics, scale: float) -> CameraIntrinsics:
    """The same camera at a fraction of its resolution (same field of view; pixel centres stay consistent)."""
    w, h = max(1, round(camera.width * scale)), max(1, round(camera.height * scale))
    sx, sy = w / camera.width, h / camera.height
    return camera.model_copy(
        update={"width": w, "height": h, "fx": camera.fx * sx, "fy": camera.fy * sy,
                "cx": (camera.cx + 0.5) * sx - 0.5, "cy": (camera.cy + 0.5) * sy - 0.5}
    )


def crop_camera(camera: CameraIntrinsics, x0: int, y0: int, x1: int, y1: int) -> CameraIntrinsics:
    """The camera whose image is the crop [x0:x1, y0:y1] of this one's."""
    return camera.model_copy(update={"width": x1 - x0, "height": y1 - y0, "cx": camera.cx - x0, "cy": camera.cy - y0})




@dataclass(frozen=True)
class GroundTexture:
    """A photo laid flat on the ground: its centre at ``centre_en`` (metres, the camera's ENU frame),
    its image +x axis at ``rotation_deg`` counter-clockwise from east, ``gsd_m`` metres per pixel."""

    image: np.ndarray
    gsd_m: float
    centre_en: tuple[float, float]
    rotation_deg: float


@cache
def _fov_radius(key: tuple) -> float:
    """Largest normalised image radius (x/z, y/z) that the image's border reaches, with a small margin."""
    w, h, fx, fy, cx, cy, *dist = key
    border = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [w / 2, 0], [w / 2, h - 1], [0, h / 2], [w - 1, h / 2]], float)
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    norm = cv2.undistortPoints(border.reshape(-1, 1, 2), k, np.asarray(dist, float)).reshape(-1, 2)
    return float(np.linalg.norm(norm, axis=1).max()) * 1.05


def in_field_of_view(points_enu, rotation: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Points in front of the camera whose direction lies within the image's field of view (plus 5 %)."""
    cam = np.atleast_2d(np.asarray(points_enu, float)) @ rotation.T
    key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, *camera.dist)
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.hypot(cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2])
    return (cam[:, 2] > 1e-6) & (radius <= _fov_radius(key))


def project_in_view(
    points_enu, rotation: np.ndarray, camera: CameraIntrinsics, margin_px: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """lmuav.geometry.project_enu plus which points really land in the image (within ``margin_px`` of it).

    A polynomial distortion model folds points far outside the field of view back into the image; those
    are rejected by their undistorted radius, so a wide lens never "sees" what is behind its edge."""
    pts = np.atleast_2d(np.asarray(points_enu, float))
    px, _ = project_enu(pts, rotation, camera)
    ok = in_field_of_view(pts, rotation, camera) & np.isfinite(px).all(axis=1)
    x, y = np.nan_to_num(px[:, 0], nan=-1e9), np.nan_to_num(px[:, 1], nan=-1e9)
    m = margin_px + 0.5
    ok &= (x >= -m) & (y >= -m) & (x <= camera.width - 1 + m) & (y <= camera.height - 1 + m)
    return px, ok


def ground_maps(
    camera: CameraIntrinsics,
    rotation: np.ndarray,
    ground_z: float,
    texture: GroundTexture,
    step: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (full image size) that look up, for each pixel, the texture point its ray hits on the
    horizontal plane z = ground_z (camera at the origin of ENU). Lens distortion is included; rays are traced
    on a coarse grid of ``step`` pixels and interpolated. Rays that miss the ground look far away."""
    w, h = camera.width, camera.height
    # cv2.resize by an integer factor ``step`` puts input node k at output pixel k*step + (step-1)/2; the
    # nodes start one step before the image so that interpolation (not border replication) covers every pixel
    offset = (step - 1) / 2 - step
    gx = offset + step * np.arange(math.ceil(w / step) + 2, dtype=np.float64)
    gy = offset + step * np.arange(math.ceil(h / step) + 2, dtype=np.float64)
    uu, vv = np.meshgrid(gx, gy)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).reshape(-1, 1, 2)
    norm = cv2.undistortPoints(pts, camera_matrix(camera), np.asarray(camera.dist, float)).reshape(-1, 2)
    rays = np.column_stack([norm, np.ones(len(norm))]) @ rotation  # R^T applied to row vectors
    down = rays[:, 2] < -1e-6
    t = np.where(down, ground_z / np.where(down, rays[:, 2], -1.0), 1e6)
    east, north = rays[:, 0] * t, rays[:, 1] * t
    a = np.radians(texture.rotation_deg)
    de, dn = east - texture.centre_en[0], north - texture.centre_en[1]
    th, tw = texture.image.shape[:2]
    # texture x along the rotated east axis, texture y (down) along the rotated south axis
    tx = (np.cos(a) * de + np.sin(a) * dn) / texture.gsd_m + tw / 2
    ty = (np.sin(a) * de - np.cos(a) * dn) / texture.gsd_m + th / 2
    tx = tx.reshape(len(gy), len(gx)).astype(np.float32)
    ty = ty.reshape(len(gy), len(gx)).astype(np.float32)
    size = (len(gx) * step, len(gy) * step)
    mx = cv2.resize(tx, size, interpolation=cv2.INTER_LINEAR)[step:step + h, step:step + w]
    my = cv2.resize(ty, size, interpolation=cv2.INTER_LINEAR)[step:step + h, step:step + w]
    return mx, my


def render_ground(
    camera: CameraIntrinsics, rotation: np.ndarray, ground_z: float, texture: GroundTexture, step: int = 16
) -> np.ndarray:
    """Display-encoded (uint8 BGR) image of the textured ground plane; the texture repeats mirrored."""
    mx, my = ground_maps(camera, rotation, ground_z, texture, step)
    return cv2.remap(texture.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)


# ---------------------------------------------------------------- sensor: linear light, noise, gamma, JPEG

_SRGB_TO_LINEAR = np.array(
    [c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4 for c in np.arange(256) / 255.0], dtype=np.float32
)
_LINEAR_LUT_SIZE = 4096
_LINEAR_TO_SRGB = np.array(
    [
        255.0 * (12.92 * x if x <= 0.0031308 else 1.055 * x ** (1 / 2.4) - 0.055)
        for x in np.arange(_LINEAR_LUT_SIZE) / (_LINEAR_LUT_SIZE - 1)
    ]
).round().clip(0, 255).astype(np.uint8)


def srgb_to_linear(img: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> float32 linear in 0..1."""
    return _SRGB_TO_LINEAR[img]


def linear_to_srgb(lin: np.ndarray) -> np.ndarray:
    """float linear (clipped to 0..1, the sensor's saturation) -> uint8 sRGB."""
    idx = np.clip(lin, 0.0, 1.0) * (_LINEAR_LUT_SIZE - 1) + 0.5
    return _LINEAR_TO_SRGB[idx.astype(np.uint16)]


def srgb_gain_lut(gains_bgr, offset: float = 0.0) -> np.ndarray:
    """A cv2.LUT table (256x1x3) that applies per-channel linear gains and a veiling offset to sRGB data:
    out = sRGB(clip(lin * gain + offset)). Exposure, white-balance drift and veiling glare in one pass."""
    lin = _SRGB_TO_LINEAR[:, None] * np.asarray(gains_bgr, np.float32)[None, :] + offset
    return linear_to_srgb(lin).reshape(256, 1, 3)


@dataclass(frozen=True)
class Sensor:
    """Photon and read noise of a small-pixel CMOS sensor, in electrons at the clipping level."""

    full_well_e: float = 6000.0
    read_noise_e: float = 4.0
    jpeg_quality: int = 92

    def display_sigma(self, level: float = 0.18) -> float:
        """Noise standard deviation in sRGB code values at a linear level (gamma roughly equalises it)."""
        sigma_lin = np.sqrt(level * self.full_well_e + self.read_noise_e**2) / self.full_well_e
        eps = 1e-3
        slope = (float(linear_to_srgb(np.float32(level + eps))) - float(linear_to_srgb(np.float32(level - eps)))) / (2 * eps)
        return float(sigma_lin * slope)


def add_sensor_noise(lin: np.ndarray, rng: np.random.Generator, sensor: Sensor) -> np.ndarray:
    """Shot noise (Poisson, as Gaussian) plus read noise on linear intensities; returns a new float32 array."""
    electrons = np.clip(lin, 0.0, None) * sensor.full_well_e
    sigma = np.sqrt(electrons + sensor.read_noise_e**2)
    noisy = electrons + sigma * rng.standard_normal(lin.shape, dtype=np.float32)
    return (noisy / sensor.full_well_e).astype(np.float32)


class DisplayNoise:
    """Cheap full-frame noise for display-encoded images: a pre-drawn Gaussian field (a tile repeated over the
    frame size plus a margin), cut at a random offset each frame. Used where the image stays in sRGB (the
    background away from the target); sRGB's gamma roughly equalises shot noise, so one sigma fits all levels."""

    def __init__(self, rng: np.random.Generator, sigma: float, shape: tuple[int, int], tile: int = 1031, margin: int = 256) -> None:
        cell = (rng.standard_normal((tile, tile, 3)) * sigma).round().clip(-127, 127).astype(np.int8)
        h, w = shape[0] + margin, shape[1] + margin
        self.field = np.tile(cell, (h // tile + 1, w // tile + 1, 1))[:h, :w]
        self.margin = margin

    def apply(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        h, w = img.shape[:2]
        oy, ox = (int(v) for v in rng.integers(0, self.margin, 2))
        return cv2.add(img, self.field[oy:oy + h, ox:ox + w], dtype=cv2.CV_8U)


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def write_image(path: Path, img: np.ndarray, quality: int = 92) -> None:
    """JPEG for .jpg/.jpeg (at ``quality``), PNG otherwise."""
    if path.suffix.lower() in (".jpg", ".jpeg"):
        path.write_bytes(encode_jpeg(img, quality))
        return
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    path.write_bytes(buf.tobytes())


# ---------------------------------------------------------------- output folder, manifest, progress


def prepare_output(out: Path, subdir: str, overwrite: bool) -> Path:
    """Create OUT/ and OUT/<subdir>/; refuse a non-empty OUT unless ``overwrite`` (then it is emptied)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"{out}: folder is not empty (use --force to replace its contents)")
        for child in out.iterdir():
            shutil.rmtree(child) if child.is_dir() else child.unlink()
    (out / subdir).mkdir(parents=True, exist_ok=True)
    return out


FLIGHT_SOURCES = (
    "lmuav/sim", "lmuav/geometry.py", "schemas/camera.py", "schemas/dataset.py", "schemas/led_template.py",
    "schemas/led_template_default.json", "schemas/optical_code.py",
)


def source_version(paths: tuple[str, ...] = FLIGHT_SOURCES) -> str | None:
    """The simulator's git commit (with "+dirty" when ``paths`` have uncommitted changes), so a dataset says
    what made it: the same seed gives the same dataset only with the same code."""

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=5)

    try:
        head = git("rev-parse", "--short", "HEAD")
        if head.returncode != 0:
            return None
        dirty = git("status", "--porcelain", "--", *paths).stdout.strip()
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")


@contextmanager
def progress_bar(description: str, total: int, enabled: bool = True) -> Iterator[Callable[[], None]]:
    """A rich progress bar; yields advance() to call once per finished item."""
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, disable=not enabled, transient=False) as progress:
        task = progress.add_task(description, total=total)
        yield lambda: progress.advance(task)
