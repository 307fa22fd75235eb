"""Navigation lights taken out of the arm tips' light (services/colour/unmix.py) on a synthetic frame rendered in
linear light: every LED and light through one core-plus-halo PSF, clipped and sRGB-encoded like a camera."""

from __future__ import annotations

import numpy as np

from schemas.led_template import load_template
from schemas.messages import LightSpot, NodeMatches, RoiResult
from services.colour.decode import DecodeConfig, _read_symbols
from services.colour.unmix import UnmixConfig, fit_psf, navigation_lights, psf

LINEAR_RGB = {0: (1.3, 1.5, 1.3), 1: (1.0, 0.10, 0.04), 2: (0.20, 1.00, 0.35), 3: (0.06, 0.30, 1.00)}
SEQUENCE = "0123012302230123021"  # LED 9 (the rear-right tip, beside a white light) green
SPACING_PX, ORIGIN = 5.0, np.array([100.0, 200.0])
PSF = (1.6, 3.5, 0.12)


def _frame(
    light_flux: float,
    spacing_px: float = SPACING_PX,
    spread: tuple[float, float, float] = PSF,
    seed: int = 3,
    lit_tips: tuple[int, ...] = (4, 9, 13, 18),
) -> tuple[NodeMatches, list[int | None]]:
    template = load_template()
    rng = np.random.default_rng(seed)
    xy = template.xy_units() * spacing_px + ORIGIN + 40.0
    h = w = int(2 * 40 + 2 * 4 * spacing_px)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    lin = np.full((h, w, 3), 0.04) + rng.normal(0, 0.003, (h, w, 3))
    for led, p in enumerate(xy):
        lin += 25.0 * psf(xs + ORIGIN[0], ys + ORIGIN[1], p, *spread)[..., None] * np.asarray(LINEAR_RGB[int(SEQUENCE[led])])
    for tip, place, colour in navigation_lights(template, DecodeConfig().features.light_radius_m):
        if tip not in lit_tips:
            continue
        p = place * spacing_px + ORIGIN + 40.0
        lin += light_flux * psf(xs + ORIGIN[0], ys + ORIGIN[1], p, *spread)[..., None] * colour
    x = np.clip(lin, 0, 1)
    srgb = np.round(np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055) * 255).astype(np.uint8)[..., ::-1]
    spots = [LightSpot(x=float(p[0]), y=float(p[1]), area=20.0, peak=255.0, mean=200.0, bbox=(0, 0, 1, 1)) for p in xy]
    # the lights pull the tips' spots outwards (what reliability.lights_seen looks for)
    for tip, place, _colour in navigation_lights(template, DecodeConfig().features.light_radius_m):
        pulled = xy[tip] + 0.3 * (place * spacing_px + ORIGIN + 40.0 - xy[tip])
        spots[tip] = spots[tip].model_copy(update={"x": float(pulled[0]), "y": float(pulled[1])})
    homography = [[spacing_px, 0.0, ORIGIN[0] + 40.0], [0.0, spacing_px, ORIGIN[1] + 40.0], [0.0, 0.0, 1.0]]
    roi = RoiResult(
        observer="obs-1", vehicle="lmuav-1", frame="frames/0001.jpg", t=0.0, status="ok",
        roi=(ORIGIN[0], ORIGIN[1], ORIGIN[0] + w, ORIGIN[1] + h), spots=spots, crop=srgb.tobytes(),
        crop_origin=(int(ORIGIN[0]), int(ORIGIN[1])), crop_width=w, crop_height=h,
    )  # fmt: skip
    spot_of_led: list[int | None] = list(range(template.n_leds))
    matches = NodeMatches(
        roi=roi, status="ok", spot_of_led=spot_of_led, confidence=[1.0] * template.n_leds,
        nodes_px=[(float(p[0]), float(p[1])) for p in xy], homography=homography, method="synthetic",
    )  # fmt: skip
    return matches, spot_of_led


def test_a_green_tip_merged_with_a_white_light_reads_green_once_the_light_is_taken_out():
    matches, spot_of_led = _frame(light_flux=50.0)
    template = load_template()
    plain = _read_symbols(matches, template, spot_of_led, DecodeConfig(unmix=UnmixConfig(enabled=False)))
    unmixed = _read_symbols(matches, template, spot_of_led, DecodeConfig())
    assert plain.symbols[9] == 0, "the plain reading buries the green tip in the light's white"
    assert unmixed.symbols[9] == 2
    # the fit cannot vouch for the tip more than the plain reading did where it leaves it as read
    for tip in (4, 13, 18):
        if unmixed.symbols[tip] == plain.symbols[tip]:
            assert unmixed.confidence[tip] <= plain.confidence[tip]


def test_one_light_alone_is_not_taken_for_a_lit_airframe():
    # the detector fires (every tip's spot pulled), but only the light beside LED 9 shines: an airframe's lights are
    # on together, so a frame with one clear light is read as it is
    matches, spot_of_led = _frame(light_flux=50.0, lit_tips=(9,))
    template = load_template()
    plain = _read_symbols(matches, template, spot_of_led, DecodeConfig(unmix=UnmixConfig(enabled=False)))
    assert _read_symbols(matches, template, spot_of_led, DecodeConfig()) == plain
    one_arm = _read_symbols(matches, template, spot_of_led, DecodeConfig(unmix=UnmixConfig(lit_arms=1)))
    assert (plain.symbols[9], one_arm.symbols[9]) == (0, 2), "a gate of one arm takes this light out"


def test_no_lights_seen_reads_as_before():
    matches, spot_of_led = _frame(light_flux=0.0)
    spots = [s.model_copy(update={"x": p[0], "y": p[1]}) for s, p in zip(matches.roi.spots, matches.nodes_px, strict=True)]
    matches = matches.model_copy(update={"roi": matches.roi.model_copy(update={"spots": spots})})
    template = load_template()
    plain = _read_symbols(matches, template, spot_of_led, DecodeConfig(unmix=UnmixConfig(enabled=False)))
    assert _read_symbols(matches, template, spot_of_led, DecodeConfig()) == plain


def test_the_psf_is_fitted_from_inner_leds():
    matches, _ = _frame(light_flux=0.0, spacing_px=8.0, spread=(1.2, 3.5, 0.12))
    crop = np.frombuffer(matches.roi.crop, np.uint8).reshape(matches.roi.crop_height, matches.roi.crop_width, 3)
    centres = [np.array(matches.nodes_px[i]) for i in (1, 2, 6, 7, 10, 11)]
    sigma, _ratio, _fraction = fit_psf(crop, matches.roi.crop_origin, centres, 8.0, UnmixConfig())
    assert abs(sigma - 1.2) <= 0.2
