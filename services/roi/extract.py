"""extract_roi: one frame and one target's prior -> ROI box, crop and light spots (RoiResult)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.led_template import LedTemplate
from schemas.messages import CameraFrame, LightSpot, RoiResult, TargetTelemetry
from services.frames.images import FrameImageError, decode_region, image_size
from services.roi.projection import OutsideImage, Uncertainty, project_roi, template_shape
from services.roi.spots import Spot, SpotDetector, SpotScale, make_detector


@dataclass(frozen=True)
class RoiConfig:
    observer: str = "observer-1"
    prior_sigma_h_m: float = 1.5
    """Horizontal one-sigma error of the linked position when the telemetry gives no h_acc_m."""
    prior_sigma_v_m: float = 2.5
    """Vertical one-sigma error when the telemetry gives no v_acc_m."""
    sigma_k: float = 3.0
    """The ROI covers +-k sigma of every error."""
    margin_px: float = 4.0
    """Added around the projected box (plus one LED spacing, for the spots' halos)."""
    max_gap_s: float = 1.0
    """Telemetry farther from the photo time than this is no prior (see services.roi.prior)."""
    detector: str = "classical"
    detector_options: dict[str, Any] = field(default_factory=dict)


def uncertainty_for(frame: CameraFrame, prior: TargetTelemetry, config: RoiConfig) -> Uncertainty:
    """Prior and camera position errors combined, plus the distance the target may have moved since."""
    drift = abs(frame.t - prior.t) * (prior.speed_mps or 0.0)
    prior_h = prior.h_acc_m if prior.h_acc_m is not None else config.prior_sigma_h_m
    prior_v = prior.v_acc_m if prior.v_acc_m is not None else config.prior_sigma_v_m
    return Uncertainty(
        horizontal_m=math.sqrt(prior_h**2 + frame.pose_sigma_m**2 + drift**2),
        vertical_m=math.sqrt(prior_v**2 + frame.pose_sigma_m**2),
        attitude_deg=frame.attitude_sigma_deg,
        k=config.sigma_k,
    )


_DETECTORS: dict[tuple[str, str], SpotDetector] = {}


def _detector(config: RoiConfig) -> SpotDetector:
    key = (config.detector, repr(sorted(config.detector_options.items())))
    det = _DETECTORS.get(key)
    if det is None:
        det = _DETECTORS[key] = make_detector(config.detector, **config.detector_options)
    return det


def to_light_spots(spots: list[Spot], x0: int, y0: int) -> list[LightSpot]:
    """Crop coordinates -> full-image LightSpots (built without re-validating thousands of pixels; every
    spot's pixels converted in one pass)."""
    if not spots:
        return []
    shifted = np.concatenate([spot.pixels for spot in spots]) + np.array([x0, y0], np.int32)
    pixels = list(zip(shifted[:, 0].tolist(), shifted[:, 1].tolist(), strict=True))
    ends = np.cumsum([len(spot.pixels) for spot in spots]).tolist()
    return [
        LightSpot.model_construct(
            x=spot.x + x0,
            y=spot.y + y0,
            area=float(spot.area),
            peak=spot.peak,
            mean=spot.mean,
            bbox=(spot.bbox[0] + x0, spot.bbox[1] + y0, spot.bbox[2] + x0, spot.bbox[3] + y0),
            pixels=pixels[end - len(spot.pixels) : end],
            score=spot.score,
        )
        for spot, end in zip(spots, ends, strict=True)
    ]


def extract_roi(
    frame: CameraFrame,
    prior: TargetTelemetry | None,
    template: LedTemplate,
    *,
    image: np.ndarray | None = None,
    config: RoiConfig | None = None,
    vehicle: str | None = None,
) -> RoiResult:
    """Coarse localisation and light spots of one target in one frame; never raises for bad input.

    ``image`` is the frame already decoded (BGR); ``vehicle`` names the target when there is no prior.
    """
    config = config or RoiConfig()
    started = time.perf_counter()
    ms: dict[str, float] = {}
    result = RoiResult(
        observer=config.observer,
        vehicle=prior.vehicle if prior is not None else (vehicle or ""),
        frame=frame.frame,
        index=frame.index,
        t=frame.t,
        status="no_target",
        prior=prior,
        pose=frame.pose,
        camera=frame.camera,
    )

    def done(status: str, reason: str | None = None) -> RoiResult:
        result.status = status  # type: ignore[assignment]
        result.reason = reason
        ms["total"] = (time.perf_counter() - started) * 1e3
        result.ms = ms
        return result

    if frame.pose is None:
        return done("error", f"{frame.frame}: no camera pose")
    if frame.camera is None:
        return done("error", f"{frame.frame}: no camera intrinsics")
    if prior is None:
        return done("no_target", "no prior: no telemetry of the target near the photo time")

    try:
        geometry = project_roi(prior, frame.pose, frame.camera, template, uncertainty_for(frame, prior, config), config.margin_px)
    except OutsideImage as exc:
        return done("no_target", str(exc))
    except (ValueError, ArithmeticError) as exc:  # e.g. a pose the projection cannot use
        return done("error", f"{frame.frame}: cannot project the prior: {exc}")
    t_proj = time.perf_counter()
    ms["project"] = (t_proj - started) * 1e3
    result.prior_center_px = geometry.center_px

    width, height = frame.camera.width, frame.camera.height
    # the halo of a spot on the box edge must be inside the crop too
    grow = math.ceil(geometry.spacing_px)
    x0, y0 = max(0, int(geometry.box[0]) - grow), max(0, int(geometry.box[1]) - grow)
    x1, y1 = min(width, int(geometry.box[2]) + grow), min(height, int(geometry.box[3]) + grow)
    origin, whole = (0, 0), True
    if image is None:
        # only the ROI's part of the photo is decoded where the format allows (JPEG)
        try:
            size = image_size(frame)
            if size is not None and size != (width, height):
                return done("error", f"{frame.frame}: image is {size[0]}x{size[1]} but the camera model is {width}x{height}")
            region = decode_region(frame, (x0, y0, x1, y1))
        except FrameImageError as exc:
            return done("error", str(exc))
        image, origin, whole = region.pixels, (region.x0, region.y0), region.whole
        ms["decode"] = (time.perf_counter() - t_proj) * 1e3
    if image.ndim != 3 or image.shape[2] != 3:
        return done("error", f"{frame.frame}: expected a BGR image, got an array of shape {image.shape}")
    if whole and image.shape[:2] != (height, width):
        return done("error", f"{frame.frame}: image is {image.shape[1]}x{image.shape[0]} but the camera model is {width}x{height}")
    result.roi = (float(x0), float(y0), float(x1), float(y1))
    t_spots = time.perf_counter()
    crop = image[y0 - origin[1]:y1 - origin[1], x0 - origin[0]:x1 - origin[0]]
    try:
        spots = _detector(config).detect(
            crop,
            SpotScale(
                spacing_px=geometry.min_spacing_px,
                array_radius_px=geometry.array_radius_px,
                hub_radius_px=geometry.array_radius_px * template_shape(template).hub_fraction,
                expected_spots=template.n_leds,
                prior_xy=(geometry.center_px[0] - x0, geometry.center_px[1] - y0),
                prior_sigma_px=geometry.sigma_px,
                led_offsets_px=None if geometry.leds_offset_px is None else tuple(map(tuple, geometry.leds_offset_px.tolist())),
                heading_known=prior.yaw is not None,
                image_bounds_px=(float(-x0), float(-y0), float(width - x0), float(height - y0)),
            ),
        )
    except ValueError as exc:  # a plugged-in segmenter's bad output
        return done("error", f"{frame.frame}: spot detector {config.detector}: {exc}")
    result.spots = to_light_spots(spots, x0, y0)
    if spots:
        # the colour stage reads the spots' pixels and their surroundings, not the whole search box
        pad = math.ceil(2 * geometry.min_spacing_px) + 4
        cx0 = max(0, min(s.bbox[0] for s in spots) - pad)
        cy0 = max(0, min(s.bbox[1] for s in spots) - pad)
        cx1 = min(x1 - x0, max(s.bbox[2] for s in spots) + pad)
        cy1 = min(y1 - y0, max(s.bbox[3] for s in spots) + pad)
        result.crop = np.ascontiguousarray(crop[cy0:cy1, cx0:cx1]).tobytes()
        result.crop_origin = (x0 + cx0, y0 + cy0)
        result.crop_width, result.crop_height = cx1 - cx0, cy1 - cy0
    ms["spots"] = (time.perf_counter() - t_spots) * 1e3
    if len(spots) < template.n_leds:
        return done("too_few_leds", f"{len(spots)} light spots in the ROI, the template has {template.n_leds} LEDs")
    return done("ok")
