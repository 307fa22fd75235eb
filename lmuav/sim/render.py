"""Image formation of one observer photo: real aerial photo as the ground, the LMUAV's dark airframe and
spinning propellers, the WS2812 LEDs as point sources through the optics and the sensor, and the nuisances.

Light is handled linearly (1.0 = sensor clipping). An LED is a point source at ~100 m, so its image is the
lens' point spread function (a Gaussian core plus a wide glare halo) scaled by its flux; each colour channel
clips on its own, so bright cores turn white while rims and halos keep the hue. The background far from
the target stays display-encoded (sRGB) for speed; the target region is rendered at full resolution in
linear light, with shot and read noise, and encoded with the same gamma.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from lmuav.geometry import body_to_enu, enu_to_geodetic, geodetic_to_enu, project_enu, rotation_cam_from_enu
from lmuav.sim.common import (
    DisplayNoise,
    GroundTexture,
    Sensor,
    add_sensor_noise,
    crop_camera,
    in_field_of_view,
    linear_to_srgb,
    project_in_view,
    render_ground,
    scale_camera,
    srgb_gain_lut,
    srgb_to_linear,
)
from lmuav.sim.presets import Difficulty, LensEffects
from lmuav.sim.scenario import ControlPoint, FlightPlan, Shot
from schemas.camera import CameraIntrinsics
from schemas.led_template import LedTemplate

# Camera response to the three WS2812 emitters (BGR, linear, after the camera's daylight white balance):
# red ~625 nm barely reaches green; green ~522 nm leaks into blue and red; blue ~470 nm leaks into green.
EMITTER_BGR = np.array(
    [
        [0.04, 0.10, 1.00],  # red
        [0.35, 1.00, 0.20],  # green
        [1.00, 0.30, 0.06],  # blue
    ],
    dtype=np.float32,
)
EMITTER_GAIN = np.array([1.0, 1.1, 0.9], dtype=np.float32)
SYMBOL_EMITTERS = {0: (0, 1, 2), 1: (0,), 2: (1,), 3: (2,)}  # white lights all three

ToCamera = Callable[[np.ndarray], np.ndarray]
"""Maps points in the target's local ENU (metres) to the camera's ENU."""

REFERENCE_FX_PX = 6000.0
"""Focal length (pixels) at which the difficulty presets' LED flux is given (the tele camera)."""
ARM_ANGLES_DEG = (45.0, -45.0, -135.0, 135.0)  # FR, RR, RL, FL from body +x, counter-clockwise
MOTOR_RADIUS_M = 0.55
PROP_RADIUS_M = 0.19


@dataclass(frozen=True)
class Part:
    """A flat piece of the airframe: outline in body metres (x right, y forward), height above the LED plane."""

    outline: np.ndarray
    z: float
    albedo_bgr: tuple[float, float, float]
    kind: str  # "opaque" or "prop"


def _circle(cx: float, cy: float, r: float, n: int = 24) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def _bar(p0, p1, width: float) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-d[1], d[0]]) * width / 2
    return np.array([p0 + n, p1 + n, p1 - n, p0 - n])


def airframe_parts() -> list[Part]:
    """A 1.1 m quad-X: carbon body and arms, grey motors, a light grey GNSS puck, a boom to the direction LED."""
    carbon = (0.045, 0.045, 0.05)
    parts = []
    for a in ARM_ANGLES_DEG:
        tip = MOTOR_RADIUS_M * np.array([math.cos(math.radians(a)), math.sin(math.radians(a))])
        parts.append(Part(_bar(0.05 * tip / MOTOR_RADIUS_M, tip, 0.032), 0.0, carbon, "opaque"))
    parts.append(Part(_bar((0.0, 0.1), (0.0, 0.33), 0.022), 0.0, carbon, "opaque"))
    body = np.array([[-0.09, -0.15], [0.09, -0.15], [0.11, -0.05], [0.11, 0.1], [0.07, 0.16], [-0.07, 0.16], [-0.11, 0.1], [-0.11, -0.05]])
    parts.append(Part(body, 0.05, (0.06, 0.06, 0.065), "opaque"))
    parts.append(Part(_circle(0.0, -0.06, 0.045), 0.12, (0.3, 0.31, 0.32), "opaque"))
    for a in ARM_ANGLES_DEG:
        c = MOTOR_RADIUS_M * np.array([math.cos(math.radians(a)), math.sin(math.radians(a))])
        parts.append(Part(_circle(c[0], c[1], 0.035, 16), 0.03, (0.12, 0.12, 0.13), "opaque"))
        parts.append(Part(_circle(c[0], c[1], PROP_RADIUS_M, 40), 0.06, (0.03, 0.03, 0.03), "prop"))
    return parts


PARTS = airframe_parts()


def motor_positions() -> np.ndarray:
    return np.array([MOTOR_RADIUS_M * np.array([math.cos(math.radians(a)), math.sin(math.radians(a))]) for a in ARM_ANGLES_DEG])


@dataclass(frozen=True)
class Conditions:
    """What is drawn anew for each photo: exposure, white-balance drift, veiling glare, the optics' blur and
    glare halo, LED brightness, in-camera sharpening and the nuisances."""

    exposure: float
    wb: np.ndarray
    """Per-channel gains (B, G, R) of the white-balance drift."""
    veil: float
    psf_px: float
    halo_ratio: float
    halo_frac: float
    flux100: float
    nav_lights: bool
    glints: int
    hidden_leds: int
    motion_blur_px: float
    sharpen: float
    blur_angle_deg: float


class FlightRenderer:
    """Renders the shots of one flight plan; per-LED brightness spread is a property of the hardware, fixed per flight."""

    def __init__(
        self,
        plan: FlightPlan,
        camera: CameraIntrinsics,
        template: LedTemplate,
        difficulty: Difficulty,
        textures: list[tuple[np.ndarray, float]],
        rng: np.random.Generator,
        scale: float,
        lens: LensEffects | None = None,
    ) -> None:
        self.plan, self.camera, self.template, self.difficulty = plan, camera, template, difficulty
        self.textures = textures
        self.scale = scale
        self.lens = lens or LensEffects(lateral_ca_px=0.0, vignetting=0.0)
        small = scale_camera(camera, 0.5)
        # vignetting of the half-resolution background, as an sRGB-domain factor (gamma 2.2) in 0..255
        falloff = self._vignette(small, 0, 0, small.width, small.height) ** (1 / 2.2)
        self.vignette_small = cv2.merge([np.round(falloff * 255).astype(np.uint8)] * 3)
        self.led_spread = np.exp(rng.normal(0.0, 0.12, (template.n_leds, 3))).astype(np.float32)
        self.sensor = Sensor(
            full_well_e=difficulty.full_well_e,
            jpeg_quality=int(rng.integers(difficulty.jpeg_quality[0], difficulty.jpeg_quality[1] + 1)),
        )
        # the background's noise is added after its sharpening: give it the sharpened noise level (x1.3)
        self.display_noise = DisplayNoise(rng, 1.3 * self.sensor.display_sigma(), (camera.height, camera.width))
        xy = template.xy_m()
        self.under_prop = np.array([np.min(np.linalg.norm(motor_positions() - p, axis=1)) < PROP_RADIUS_M for p in xy])
        self.led_radius_m = np.linalg.norm(xy, axis=1)

    # ------------------------------------------------------------------ geometry helpers

    def _local_to_camera(self, cp: ControlPoint, shot: Shot) -> ToCamera:
        """Affine map from the target's local ENU (metres) to the camera's ENU (exact: both are tangent frames)."""
        pose = shot.true_pose
        basis = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        geo = enu_to_geodetic(basis, cp.lon, cp.lat, cp.h)
        cam = geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], pose.lon, pose.lat, pose.h)
        origin = cam[0]
        axes = (cam[1:] - origin).T  # columns: images of local east, north, up
        return lambda pts: np.asarray(pts, float) @ axes.T + origin

    def _body_points(self, cp: ControlPoint, shot: Shot, xy: np.ndarray, z) -> np.ndarray:
        return body_to_enu(xy, cp.heading_deg, z, shot.target_pitch_deg, shot.target_roll_deg)

    # ------------------------------------------------------------------ main entry

    def render(self, shot: Shot, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        d, cam = self.difficulty, self.camera
        cp = self.plan.control_points[shot.cp]
        pose = shot.true_pose
        rot = rotation_cam_from_enu(pose.yaw, pose.pitch, pose.roll)
        to_cam = self._local_to_camera(cp, shot)

        c = self._conditions(shot, rng)
        # ground: the control point's aerial photo at the ground height under the target
        tex_img, tex_gsd = self.textures[cp.texture]
        cam_scene = shot.cam_enu
        texture = GroundTexture(
            image=tex_img,
            gsd_m=tex_gsd * cp.texture_gsd_m,
            centre_en=(cp.texture_centre_en[0] - cam_scene[0], cp.texture_centre_en[1] - cam_scene[1]),
            rotation_deg=cp.texture_rotation_deg,
        )
        ground_z = cp.ground_h - pose.h
        lut = srgb_gain_lut(c.exposure * c.wb, c.veil)
        kernel = _motion_kernel(c.motion_blur_px, c.blur_angle_deg)
        frame = self._background(rot, ground_z, texture, lut, _motion_kernel(c.motion_blur_px / 2, c.blur_angle_deg), c.sharpen)

        # LEDs: where they are and which can be seen
        led_local = self._body_points(cp, shot, self.template.xy_m(), self.template.led_height_m)
        led_cam = to_cam(led_local)
        led_px, inside = project_in_view(led_cam, rot, cam)
        origin_px, origin_inside = project_in_view(to_cam(np.zeros((1, 3))), rot, cam)
        range_m = float(np.linalg.norm(to_cam(np.zeros((1, 3)))[0]))
        hidden = self._hidden_leds(cp, shot, c.hidden_leds)
        visible = inside & ~hidden

        # the target region, rendered in linear light at full resolution
        roi = self._roi(to_cam, rot, c.psf_px * c.halo_ratio, c.motion_blur_px, led_px, visible)
        distractors: list[dict] = []
        frame = self.display_noise.apply(frame, rng)
        if roi is not None:
            x0, y0, x1, y1 = roi
            # the target region's ground again, at full resolution
            clean = cv2.LUT(render_ground(crop_camera(cam, *roi), rot, ground_z, texture, step=8), lut)
            if kernel is not None:
                clean = cv2.filter2D(clean, -1, kernel)
            frame[y0:y1, x0:x1] = self._render_target(
                clean, roi, cp, shot, to_cam, rot, led_px, visible, hidden, range_m, c, kernel, rng, distractors
            )

        center = origin_px[0] if origin_inside[0] else None
        truth = {
            "vehicle": "lmuav-1",
            "in_view": bool(visible.any()),
            "sequence": cp.sequence,
            "lon": cp.lon,
            "lat": cp.lat,
            "h": cp.h,
            "center_px": None if center is None else [round(float(center[0]), 3), round(float(center[1]), 3)],
            "leds_px": [
                [round(float(p[0]), 3), round(float(p[1]), 3)] if v else None for p, v in zip(led_px, visible, strict=True)
            ],
            "range_m": round(range_m, 3),
            "tags": {
                "terrain": self.plan.terrain_name,
                "difficulty": d.name,
                "control_point": cp.index,
                "placement": shot.placement,
                "strip_side": shot.strip_side,
                "visible_leds": int(visible.sum()),
                "off_nadir_deg": round(shot.off_nadir_deg, 2),
                "lmuav_agl_m": round(cp.agl_m, 2),
                "lmuav_tilt_deg": round(math.hypot(shot.target_pitch_deg, shot.target_roll_deg), 2),
                "gsd_cm": round(100 * range_m / cam.fx, 2),
                "led_spacing_px": round(self.template.unit_m * cam.fx / max(range_m, 1e-6), 2),
                "nav_lights": c.nav_lights,
                "glints": c.glints,
                "hidden_leds": int(hidden.sum()),
                "motion_blur_px": round(c.motion_blur_px, 2),
                "absent_colours": cp.absent_colours,
                "lacks_colours_by_design": cp.lacks_colours_by_design,
                "exposure": round(c.exposure, 3),
                "wb_drift": [round(float(v), 3) for v in c.wb[::-1]],
                "psf_sigma_px": round(c.psf_px, 3),
                "veiling_glare": round(c.veil, 4),
                "jpeg_quality": self.sensor.jpeg_quality,
                "noise_sigma_srgb": round(self.sensor.display_sigma(), 2),
                "sharpening": round(c.sharpen, 3),
            },
            "camera_true": pose.model_dump(),
            "target_yaw": round(cp.heading_deg, 3),
            "distractors_px": distractors,
        }
        return frame, truth

    # ------------------------------------------------------------------ pieces

    def _conditions(self, shot: Shot, rng: np.random.Generator) -> Conditions:
        d = self.difficulty
        exposure = float(math.exp(rng.normal(0.0, d.exposure_spread * 0.5)))
        wb = np.exp(rng.normal(0.0, d.wb_drift, 3)).astype(np.float32)
        veil = float(rng.uniform(*d.veiling_glare))
        # the optics' blur shrinks with the image scale, but not below half a pixel (pixel integration)
        psf = float(rng.uniform(*d.psf_sigma_px)) * max(self.scale, 0.5)
        halo_ratio = float(rng.uniform(2.5, 4.5))
        halo_frac = float(rng.uniform(0.08, 0.16))
        flux100 = float(rng.uniform(*d.led_flux))
        nav_lights = bool(rng.random() < d.p_nav_lights)
        glints = int(rng.integers(1, 5)) if rng.random() < d.p_glints else 0
        # hiding LEDs behind the hub needs an oblique view
        p_hidden = d.p_hidden_leds * min(1.0, 0.4 + shot.off_nadir_deg / 20)
        hidden = int(rng.integers(1, 4)) if rng.random() < p_hidden else 0
        motion = float(rng.uniform(3, 14) * self.scale) if rng.random() < d.p_motion_blur else 0.0
        return Conditions(
            exposure=exposure, wb=wb, veil=veil, psf_px=psf, halo_ratio=halo_ratio, halo_frac=halo_frac, flux100=flux100,
            nav_lights=nav_lights, glints=glints, hidden_leds=hidden, motion_blur_px=motion,
            sharpen=float(rng.uniform(0.2, 0.7)), blur_angle_deg=float(rng.uniform(0, 180)),
        )

    def _vignette(self, cam: CameraIntrinsics, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Relative illumination (linear) over the pixel box [x0:x1, y0:y1] of ``cam``."""
        u = (np.arange(x0, x1, dtype=np.float32) - cam.cx) / (cam.width / 2)
        v = (np.arange(y0, y1, dtype=np.float32) - cam.cy) / (cam.height / 2)
        rho2 = (u[None, :] ** 2 * cam.width**2 + v[:, None] ** 2 * cam.height**2) / (cam.width**2 + cam.height**2)
        return (1.0 - self.lens.vignetting * rho2).astype(np.float32)

    def _lateral_chromatic_aberration(self, lin: np.ndarray, roi: tuple[int, int, int, int]) -> np.ndarray:
        """Red imaged slightly larger than green, blue slightly smaller: across the small target region the
        radial offset is a shift, growing linearly from none at the principal point to the preset's value
        at the image corner."""
        cam = self.camera
        x0, y0, x1, y1 = roi
        corner = math.hypot(cam.width / 2, cam.height / 2)
        dx, dy = ((x0 + x1) / 2 - cam.cx) / corner, ((y0 + y1) / 2 - cam.cy) / corner
        ca = self.lens.lateral_ca_px * self.scale
        b, g, r = cv2.split(lin)
        return cv2.merge([_shift(b, -ca * dx, -ca * dy), g, _shift(r, ca * dx, ca * dy)])

    def _background(
        self, rot: np.ndarray, ground_z: float, texture: GroundTexture, lut: np.ndarray, kernel: np.ndarray | None, sharpen: float
    ) -> np.ndarray:
        """The whole frame's ground at half resolution (exposure, white balance, glare, motion blur), upscaled;
        ``kernel`` is the motion blur at half resolution."""
        cam = self.camera
        small_cam = scale_camera(cam, 0.5)
        small = cv2.LUT(render_ground(small_cam, rot, ground_z, texture), lut)
        if kernel is not None:
            small = cv2.filter2D(small, -1, kernel)
        if self.lens.vignetting > 0:
            small = cv2.multiply(small, self.vignette_small, scale=1 / 255)
        small = _unsharp(small, 0.5, sharpen)
        return cv2.resize(small, (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)


    def _hidden_leds(self, cp: ControlPoint, shot: Shot, count: int) -> np.ndarray:
        """At oblique views the hub (battery, computer, GNSS mast) hides the inner LEDs on its far side."""
        hidden = np.zeros(self.template.n_leds, bool)
        if count == 0:
            return hidden
        away = cp.enu[:2] - shot.cam_enu[:2]
        y = math.radians(cp.heading_deg)
        # horizontal direction away from the observer, in body x (right), y (forward)
        away_body = np.array([away[0] * math.cos(y) - away[1] * math.sin(y), away[0] * math.sin(y) + away[1] * math.cos(y)])
        away_body /= np.linalg.norm(away_body) + 1e-12
        xy = self.template.xy_m()
        far = xy @ away_body
        score = np.where(far > 0, self.led_radius_m - 0.5 * far, np.inf)
        for i in np.argsort(score)[:count]:
            if np.isfinite(score[i]):
                hidden[i] = True
        return hidden

    def _roi(
        self, to_cam: ToCamera, rot: np.ndarray, halo_px: float, blur_px: float, led_px: np.ndarray, visible: np.ndarray
    ) -> tuple[int, int, int, int] | None:
        """Pixel box around the target (airframe, glints near it, the glare halo), or None when outside."""
        ring = to_cam(np.column_stack([_circle(0.0, 0.0, 2.2, 32), np.zeros(32)]))
        px, _ = project_enu(ring, rot, self.camera)
        px = np.vstack([px[in_field_of_view(ring, rot, self.camera)], led_px[visible]])
        if len(px) == 0:
            return None
        margin = int(4 * halo_px + blur_px + 6)
        x0 = max(0, int(np.floor(px[:, 0].min())) - margin)
        y0 = max(0, int(np.floor(px[:, 1].min())) - margin)
        x1 = min(self.camera.width, int(np.ceil(px[:, 0].max())) + margin + 1)
        y1 = min(self.camera.height, int(np.ceil(px[:, 1].max())) + margin + 1)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        return x0, y0, x1, y1

    def _render_target(
        self,
        clean: np.ndarray,
        roi: tuple[int, int, int, int],
        cp: ControlPoint,
        shot: Shot,
        to_cam: ToCamera,
        rot: np.ndarray,
        led_px: np.ndarray,
        visible: np.ndarray,
        hidden: np.ndarray,
        range_m: float,
        c: Conditions,
        kernel: np.ndarray | None,
        rng: np.random.Generator,
        distractors: list[dict],
    ) -> np.ndarray:
        x0, y0, x1, y1 = roi
        lin = srgb_to_linear(clean)
        h, w = lin.shape[:2]
        # sunlit airframe: irradiance from the ground's brightness (town and dune ground reflects ~25 %), kept
        # within what exposure variation allows so that bright concrete does not make the airframe glow
        irradiance = float(np.clip(np.median(lin) / 0.25, 0.6 * c.exposure, 1.5 * c.exposure)) if lin.size else c.exposure
        opaque = np.zeros((h, w), np.float32)
        prop = np.zeros((h, w), np.float32)
        # what hides LEDs at an oblique view: the tall hub (battery, computer, mast) reaching over the far side
        blockers = []
        if hidden.any():
            xy = self.template.xy_m()[hidden]
            bulk = np.vstack([_circle(0.0, 0.0, 0.09, 16), *[_circle(*(1.1 * p), 0.04, 12) for p in xy]])
            hull = cv2.convexHull(bulk.astype(np.float32)).reshape(-1, 2).astype(float)
            blockers.append(Part(hull, 0.02, (0.05, 0.05, 0.055), "opaque"))
        for part in PARTS + blockers:
            pts = self._body_points(cp, shot, part.outline, part.z)
            px, depth = project_enu(to_cam(pts), rot, self.camera)
            if (depth <= 0).any():
                continue
            cov = _coverage(px - [x0, y0], (h, w))
            if part.kind == "prop":
                prop = np.maximum(prop, cov)
                continue
            colour = np.asarray(part.albedo_bgr, np.float32) * irradiance
            lin = lin * (1 - cov[..., None]) + cov[..., None] * colour
            opaque = np.maximum(opaque, cov)
        blade_dark = float(rng.uniform(0.15, 0.3))
        lin *= (1 - blade_dark * prop)[..., None]
        lin = cv2.GaussianBlur(lin, (0, 0), c.psf_px)
        opaque_b = cv2.GaussianBlur(opaque, (0, 0), c.psf_px)

        emissive = np.zeros_like(lin)
        # relative to the ground's pixel level (an extended source), a point source's energy grows with the
        # focal length in pixels squared (aperture area at a fixed f-number over pixel solid angle): a wide
        # lens or a smaller image (--scale) sees the LEDs dimmer
        flux_scale = c.flux100 * c.exposure * (100.0 / max(range_m, 1.0)) ** 2 * (self.camera.fx / REFERENCE_FX_PX) ** 2
        psf_px = (c.psf_px, c.psf_px * c.halo_ratio, c.halo_frac)
        # LED normal (body up) in camera ENU, for the emitters' angular falloff
        normal = to_cam(self._body_points(cp, shot, np.zeros((1, 2)), 1.0))[0] - to_cam(np.zeros((1, 3)))[0]
        led_cam = to_cam(self._body_points(cp, shot, self.template.xy_m(), self.template.led_height_m))
        symbols = [int(c) for c in cp.sequence]
        transmission = 1 - blade_dark * 0.8
        for i, (p, v) in enumerate(zip(led_px, visible, strict=True)):
            if not v:
                continue
            view = -led_cam[i] / np.linalg.norm(led_cam[i])
            cos_view = max(0.0, float(view @ normal))
            colour = sum(EMITTER_BGR[e] * EMITTER_GAIN[e] * self.led_spread[i, e] for e in SYMBOL_EMITTERS[symbols[i]])
            flux = flux_scale * cos_view**0.8 * (transmission if self.under_prop[i] else 1.0)
            _splat(emissive, p[0] - x0, p[1] - y0, colour * c.wb * flux, *psf_px)

        if c.nav_lights:
            # front arms: red left, green right (aviation); rear: white; seen from above only their upper glow
            colours = {0: EMITTER_BGR[1], 1: np.ones(3, np.float32), 2: np.ones(3, np.float32), 3: EMITTER_BGR[0]}
            tips = np.column_stack([motor_positions() * 1.04, np.full(4, -0.02)])
            px, depth = project_enu(to_cam(self._body_points(cp, shot, tips[:, :2], tips[:, 2])), rot, self.camera)
            for k in range(4):
                strength = float(rng.uniform(0.2, 1.0))
                if depth[k] > 0:
                    _splat(emissive, px[k, 0] - x0, px[k, 1] - y0, colours[k] * c.wb * flux_scale * strength, *psf_px)
                    distractors.append({"kind": "nav_light", "px": [round(float(px[k, 0]), 2), round(float(px[k, 1]), 2)]})
        if c.glints:
            centre = np.mean([p for p, v in zip(led_px, visible, strict=True) if v] or [[(x0 + x1) / 2, (y0 + y1) / 2]], axis=0)
            r_px = self.template.extent_radius_m() * self.camera.fx / max(range_m, 1.0)
            glints = np.zeros_like(lin)
            for _ in range(c.glints):
                a, r = rng.uniform(0, 2 * math.pi), rng.uniform(0.8, 3.0) * r_px
                gx, gy = centre[0] + r * math.cos(a), centre[1] + r * math.sin(a)
                tint = np.array([rng.uniform(0.8, 1.0), rng.uniform(0.85, 1.0), 1.0], np.float32)
                _splat(glints, gx - x0, gy - y0, tint * flux_scale * float(rng.uniform(0.3, 2.5)), *psf_px)
                distractors.append({"kind": "glint", "px": [round(gx, 2), round(gy, 2)]})
            emissive += glints * (1 - opaque_b)[..., None]

        total = lin + emissive
        if kernel is not None:
            total = cv2.filter2D(total, -1, kernel)
        if self.lens.lateral_ca_px > 0:
            total = self._lateral_chromatic_aberration(total, roi)
        if self.lens.vignetting > 0:
            total *= self._vignette(self.camera, *roi)[..., None]
        total = add_sensor_noise(total, rng, self.sensor)
        # like the camera: clipped, gamma-encoded, then sharpened (its noise too)
        return _unsharp(linear_to_srgb(total), max(0.5, self.scale), c.sharpen)


def _unsharp(img: np.ndarray, sigma: float, amount: float) -> np.ndarray:
    """In-camera sharpening: img + amount * (img - blur(img)) (uint8 saturates; float may overshoot)."""
    blurred = cv2.GaussianBlur(img, (0, 0), sigma)
    return cv2.addWeighted(img, 1.0 + amount, blurred, -amount, 0.0)


def _shift(channel: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(channel, m, channel.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _coverage(px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Anti-aliased coverage (0..1) of a polygon given in ROI pixels (centre of top-left pixel = (0, 0))."""
    mask = np.zeros(shape, np.uint8)
    shift = 3
    pts = np.round(px * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(mask, [pts], 255, lineType=cv2.LINE_AA, shift=shift)
    return mask.astype(np.float32) / 255.0


def _splat(img: np.ndarray, x: float, y: float, colour: np.ndarray, sigma: float, sigma_halo: float, halo_frac: float) -> None:
    """Add a point source of total energy ``colour`` (per channel) through the PSF: core + halo Gaussians."""
    h, w = img.shape[:2]
    r = int(math.ceil(4 * sigma_halo)) + 1
    xi, yi = int(round(x)), int(round(y))
    xa, xb, ya, yb = max(0, xi - r), min(w, xi + r + 1), max(0, yi - r), min(h, yi + r + 1)
    if xa >= xb or ya >= yb:
        return
    gx = np.arange(xa, xb, dtype=np.float32) - x
    gy = np.arange(ya, yb, dtype=np.float32) - y
    d2 = gy[:, None] ** 2 + gx[None, :] ** 2
    core = np.exp(-d2 / (2 * sigma**2)) / (2 * math.pi * sigma**2)
    halo = np.exp(-d2 / (2 * sigma_halo**2)) / (2 * math.pi * sigma_halo**2)
    profile = (1 - halo_frac) * core + halo_frac * halo
    img[ya:yb, xa:xb] += profile[..., None] * np.asarray(colour, np.float32)[None, None, :]


def _motion_kernel(length: float, angle_deg: float) -> np.ndarray | None:
    """A line of ``length`` pixels at that angle (None when shorter than a pixel and a half)."""
    if length < 1.5:
        return None
    n = int(math.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c = (n - 1) / 2
    a = math.radians(angle_deg)
    for s in np.linspace(-length / 2, length / 2, 4 * n):
        k[int(round(c + s * math.sin(a))), int(round(c + s * math.cos(a)))] += 1
    return k / k.sum()
