"""Camera and difficulty presets of the flight simulator."""

from __future__ import annotations

from dataclasses import dataclass, replace

from lmuav.errors import UserError
from lmuav.sim.common import scale_camera
from schemas.camera import CameraIntrinsics

CAMERAS: dict[str, CameraIntrinsics] = {
    # 4000x3000 zoom camera of a mapping gimbal at ~2x (f ~ 6000 px, almost distortion free)
    "tele": CameraIntrinsics(
        width=4000, height=3000, fx=6000.0, fy=6000.0, cx=1999.5, cy=1499.5, dist=[-0.021, 0.048, 0.0001, -0.0002, 0.0]
    ),
    # 4000x3000 wide camera (24 mm equivalent, f ~ 2900 px) with the barrel distortion such lenses have
    "wide": CameraIntrinsics(
        width=4000, height=3000, fx=2900.0, fy=2900.0, cx=2004.0, cy=1496.0, dist=[-0.112, 0.094, 0.0004, -0.0003, -0.021]
    ),
}


@dataclass(frozen=True)
class LensEffects:
    lateral_ca_px: float
    """Lateral chromatic aberration at the image corner (red minus green, pixels at full resolution)."""
    vignetting: float
    """Fraction of light lost at the image corner (falls off with the squared distance from the centre)."""


LENSES = {"tele": LensEffects(lateral_ca_px=0.4, vignetting=0.2), "wide": LensEffects(lateral_ca_px=1.3, vignetting=0.4)}


def camera_preset(name: str, scale: float = 1.0) -> CameraIntrinsics:
    """A camera preset, optionally at a fraction of its resolution (same field of view, e.g. for tests)."""
    if name not in CAMERAS:
        raise UserError(f"unknown camera {name!r}; choose one of {', '.join(CAMERAS)}")
    if not 0.05 <= scale <= 1.0:
        raise UserError(f"--scale {scale} is outside 0.05..1")
    return CAMERAS[name] if scale == 1.0 else scale_camera(CAMERAS[name], scale)


@dataclass(frozen=True)
class Difficulty:
    """Observation geometry, error levels and the probability of each nuisance (per frame unless noted)."""

    name: str
    range_m: tuple[float, float]
    """Observer-to-target distance."""
    max_off_nadir_deg: float
    """Angle between the vertical and the observer-to-target line."""
    gimbal_pitch_deg: tuple[float, float]
    lmuav_agl_m: tuple[float, float]
    lmuav_tilt_deg: float
    """Standard deviation of the hovering LMUAV's pitch and roll (wind)."""
    telemetry_bias_m: float
    """Stationary standard deviation of the link position's drifting bias (horizontal; vertical x1.5)."""
    telemetry_noise_m: float
    telemetry_loss: float
    """Probability that a telemetry record is lost on the link."""
    rtk_sigma_m: float
    attitude_sigma_deg: float
    """Observer attitude error: per-flight bias and per-frame noise, each with this standard deviation."""
    psf_sigma_px: tuple[float, float]
    """Optical blur (Gaussian core) at full resolution."""
    led_flux: tuple[float, float]
    """Energy of an LED's spot at 100 m with the tele camera (f 6000 px), in units of the clipping level times
    a pixel; scales with (f / 6000 px)^2 for other focal lengths and image scales."""
    jpeg_quality: tuple[int, int]
    full_well_e: float
    """Sensor electrons at clipping after the ISO gain: fewer means more shot noise."""
    p_nav_lights: float
    p_glints: float
    p_hidden_leds: float
    p_motion_blur: float
    p_out_of_view: float
    p_missing_colours: float
    """Per control point: the position is chosen so that its code lacks one or two colours."""
    p_partial: float
    """The target sits so near the image edge that some LEDs fall outside."""
    wb_drift: float
    exposure_spread: float
    veiling_glare: tuple[float, float]


DIFFICULTIES: dict[str, Difficulty] = {
    "easy": Difficulty(
        name="easy",
        range_m=(30.0, 80.0),
        max_off_nadir_deg=15.0,
        gimbal_pitch_deg=(-90.0, -80.0),
        lmuav_agl_m=(30.0, 80.0),
        lmuav_tilt_deg=0.8,
        telemetry_bias_m=0.5,
        telemetry_noise_m=0.2,
        telemetry_loss=0.0,
        rtk_sigma_m=0.01,
        attitude_sigma_deg=0.2,
        psf_sigma_px=(0.9, 1.2),
        led_flux=(80.0, 110.0),
        jpeg_quality=(94, 96),
        full_well_e=9000.0,
        p_nav_lights=0.0,
        p_glints=0.0,
        p_hidden_leds=0.0,
        p_motion_blur=0.0,
        p_out_of_view=0.0,
        p_missing_colours=0.0,
        p_partial=0.0,
        wb_drift=0.02,
        exposure_spread=0.1,
        veiling_glare=(0.0, 0.005),
    ),
    "paper": Difficulty(
        name="paper",
        range_m=(30.0, 170.0),
        max_off_nadir_deg=25.0,
        gimbal_pitch_deg=(-90.0, -70.0),
        lmuav_agl_m=(30.0, 110.0),
        lmuav_tilt_deg=1.5,
        telemetry_bias_m=1.5,
        telemetry_noise_m=0.4,
        telemetry_loss=0.03,
        rtk_sigma_m=0.015,
        attitude_sigma_deg=0.5,
        psf_sigma_px=(0.9, 1.6),
        led_flux=(40.0, 120.0),
        jpeg_quality=(88, 94),
        full_well_e=6000.0,
        p_nav_lights=0.25,
        p_glints=0.3,
        p_hidden_leds=0.15,
        p_motion_blur=0.1,
        p_out_of_view=0.05,
        p_missing_colours=0.1,
        p_partial=0.05,
        wb_drift=0.05,
        exposure_spread=0.25,
        veiling_glare=(0.0, 0.02),
    ),
    "hard": Difficulty(
        name="hard",
        range_m=(40.0, 220.0),
        max_off_nadir_deg=35.0,
        gimbal_pitch_deg=(-90.0, -55.0),
        lmuav_agl_m=(30.0, 120.0),
        lmuav_tilt_deg=3.0,
        telemetry_bias_m=3.0,
        telemetry_noise_m=0.8,
        telemetry_loss=0.1,
        rtk_sigma_m=0.03,
        attitude_sigma_deg=1.0,
        psf_sigma_px=(1.0, 2.2),
        led_flux=(20.0, 150.0),
        jpeg_quality=(75, 90),
        full_well_e=2500.0,
        p_nav_lights=0.5,
        p_glints=0.6,
        p_hidden_leds=0.35,
        p_motion_blur=0.3,
        p_out_of_view=0.1,
        p_missing_colours=0.3,
        p_partial=0.1,
        wb_drift=0.1,
        exposure_spread=0.4,
        veiling_glare=(0.0, 0.05),
    ),
}


def difficulty_preset(name: str, range_m: tuple[float, float] | None = None) -> Difficulty:
    if name not in DIFFICULTIES:
        raise UserError(f"unknown difficulty {name!r}; choose one of {', '.join(DIFFICULTIES)}")
    preset = DIFFICULTIES[name]
    if range_m is not None:
        lo, hi = range_m
        if not 5.0 <= lo <= hi <= 1000.0:
            raise UserError(f"--range {lo}..{hi} m: need 5 <= min <= max <= 1000")
        preset = replace(preset, range_m=(lo, hi))
    return preset
