"""Taking the airframe's navigation lights out of the arm-tip LEDs' light.

A navigation light sits a quarter LED spacing beyond an arm's fourth LED, about as bright as an LED; both clip
and merge into one blob, whose white (at the rear) or red / green (at the front) buries the tip's colour. Where
lights are seen, each light's amplitude is fitted, with its LED neighbours', in linear light on the blob's unclipped
pixels (a clipped one says only "at least full scale"), and the light's modelled share is subtracted from the crop
before the colours are read as usual. The point spread function (a Gaussian core plus a wide halo) is fitted to the
frame's inner LEDs, which no light touches.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from schemas.led_template import LedTemplate
from services.colour.features import linear_to_srgb, srgb_to_linear
from services.matcher import homography as hg


@dataclass(frozen=True)
class UnmixConfig:
    enabled: bool = True
    clip_level: int = 250
    """An sRGB channel value at or above this is clipped (censored: only a lower bound of the light there)."""
    sigmas_px: tuple[float, ...] = tuple(round(0.7 + 0.1 * k, 1) for k in range(16))
    """Core widths tried for the frame's point spread function..."""
    halo_ratios: tuple[float, ...] = (2.5, 3.5, 4.5)
    """...its halo's width over the core's..."""
    halo_fractions: tuple[float, ...] = (0.06, 0.12, 0.18)
    """...and the halo's share of the energy."""
    psf_leds: int = 6
    """Inner LEDs (within ``inner_radius`` of the array's extent, the centre LED left out) the PSF is fitted on."""
    inner_radius: float = 0.7
    psf_window_px: float = 2.5
    """An inner LED's pixels lie within max(this, ``psf_window_spacing`` LED spacings) of its spot's centroid."""
    psf_window_spacing: float = 0.5
    blob_window_sigmas: float = 3.0
    """A tip's blob: pixels within max(this many PSF core widths, ``blob_window_spacing`` spacings) of the point
    halfway between the tip and its light..."""
    blob_window_spacing: float = 0.9
    neighbour_reach: float = 1.8
    """...fitted with every LED within this many spacings of the light as a source of its own colour."""
    front_lights: bool = True
    """Take out the front (red and green) lights too, not only the white rear ones."""
    red_rgb: tuple[float, float, float] = (1.00, 0.10, 0.04)
    """Linear RGB of a red (front-left) and a green (front-right) light before the frame's white balance: a WS2812's
    emitters as the camera sees them (its green excites blue too)."""
    green_rgb: tuple[float, float, float] = (0.20, 1.00, 0.35)
    min_significance: float = 2.0
    """A light is taken out only where its fitted energy exceeds this many standard errors: a light the fit cannot tell
    from its tip (or one the detector saw where there is none) is left in."""
    subtract_within_halos: float = 4.0
    """The light's model is subtracted out to this many halo widths from it."""
    lit_arms: int = 2
    lit_significance: float = 4.0
    """The frame is unmixed only where at least ``lit_arms`` of its lights are fitted at more than
    ``lit_significance`` standard errors: an airframe's lights are on together, and ``lights_seen`` also fires on
    frames without them (tuning flights, frames it flags: the second-strongest light's significance has median 12-17
    with lights, 1.6-2.9 without), where a fitted "light" takes the tip's own light away."""


def psf(
    xs: np.ndarray, ys: np.ndarray, centre: np.ndarray, sigma: float | np.ndarray, halo_ratio: float | np.ndarray,
    halo_fraction: float | np.ndarray,
) -> np.ndarray:
    """A unit point source at ``centre`` through a Gaussian core plus a Gaussian halo, per pixel at (xs, ys) (the
    parameters may be arrays that broadcast against them)."""
    d2 = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2
    halo2 = (sigma * halo_ratio) ** 2
    core = np.exp(-d2 / (2 * sigma * sigma)) / (2 * np.pi * sigma * sigma)
    return (1 - halo_fraction) * core + halo_fraction * np.exp(-d2 / (2 * halo2)) / (2 * np.pi * halo2)


def _window(crop: np.ndarray, origin: tuple[int, int], centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full-image x, y and RGB (uint8) of the crop's pixels within ``radius`` of ``centre``."""
    h, w = crop.shape[:2]
    cx, cy = centre[0] - origin[0], centre[1] - origin[1]
    xa, xb = max(0, int(np.floor(cx - radius))), min(w, int(np.ceil(cx + radius)) + 1)
    ya, yb = max(0, int(np.floor(cy - radius))), min(h, int(np.ceil(cy + radius)) + 1)
    ys, xs = np.mgrid[ya:yb, xa:xb]
    keep = (xs - cx) ** 2 + (ys - cy) ** 2 <= radius * radius
    return (xs[keep] + origin[0]).astype(np.float64), (ys[keep] + origin[1]).astype(np.float64), crop[ys[keep], xs[keep]][:, ::-1]


def _single_source_errors(xs: np.ndarray, ys: np.ndarray, rgb: np.ndarray, centre: np.ndarray, pars: np.ndarray, clip: int) -> np.ndarray:
    """(len(pars),) squared residual of one source under each PSF of ``pars`` plus a constant per channel, fitted on
    the unclipped pixels; clipped pixels the fit puts below full scale count by their shortfall."""
    lin = srgb_to_linear(rgb)
    profiles = psf(xs[None], ys[None], centre, pars[:, :1], pars[:, 1:2], pars[:, 2:])  # (P, n)
    total = np.zeros(len(pars))
    for ch in range(3):
        ok = rgb[:, ch] < clip
        m = int(ok.sum())
        if m < 4:
            continue
        g, y = profiles[:, ok], lin[ok, ch]
        sx, sxx, sy, sxy = g.sum(axis=1), (g * g).sum(axis=1), y.sum(), g @ y
        det = m * sxx - sx * sx
        with np.errstate(divide="ignore", invalid="ignore"):  # a profile flat over the pixels explains nothing
            slope = (m * sxy - sx * sy) / det
            offset = (sxx * sy - sx * sxy) / det
            residual = y[None] - slope[:, None] * g - offset[:, None]
            short = np.minimum(slope[:, None] * profiles[:, ~ok] + offset[:, None] - 1.0, 0.0)
            total += (residual * residual).sum(axis=1) + (short * short).sum(axis=1)
    return np.where(np.isfinite(total), total, np.inf)


def fit_psf(crop: np.ndarray, origin: tuple[int, int], centres: list[np.ndarray], spacing_px: float, config: UnmixConfig) -> tuple[float, float, float]:
    """(core sigma, halo ratio, halo fraction) that best explain the spots at ``centres`` (grid search)."""
    pars = np.array(list(itertools.product(config.sigmas_px, config.halo_ratios, config.halo_fractions)))
    error = np.zeros(len(pars))
    for c in centres:
        window = _window(crop, origin, c, max(config.psf_window_px, config.psf_window_spacing * spacing_px))
        error += _single_source_errors(*window, c, pars, config.clip_level)
    best = pars[int(np.argmin(error))]
    return float(best[0]), float(best[1]), float(best[2])


def light_amplitude(
    xs: np.ndarray,
    ys: np.ndarray,
    rgb: np.ndarray,
    tip: np.ndarray,
    light: np.ndarray,
    light_rgb: np.ndarray,
    others: list[np.ndarray],
    pars: tuple[float, float, float],
    clip: int,
) -> tuple[float, float] | None:
    """The light's energy (times ``light_rgb``) in a blob of the tip LED, the light and ``others`` (each LED of its own
    colour) over a constant background, least squares over every unclipped pixel and channel, and its standard error
    (the residual's spread through the design's conditioning: large where the light's and the tip's profiles are
    alike over the pixels left). None: too few pixels, or a singular design."""
    lin = srgb_to_linear(rgb)
    n = len(xs)

    def per_channel(values: np.ndarray, ch: int) -> np.ndarray:
        column = np.zeros(3 * n)
        column[ch * n : (ch + 1) * n] = values
        return column

    sources = [psf(xs, ys, p, *pars) for p in [tip, *others]]
    columns = [np.concatenate([psf(xs, ys, light, *pars) * light_rgb[ch] for ch in range(3)])]
    columns += [per_channel(values, ch) for values in [*sources, np.ones(n)] for ch in range(3)]
    design = np.column_stack(columns)
    ok = rgb.T.reshape(-1) < clip
    if ok.sum() < design.shape[1] + 3:
        return None
    a, b = design[ok], lin.T.reshape(-1)[ok]
    try:  # normal equations: a few dozen columns, far quicker than an SVD
        inverse = np.linalg.inv(a.T @ a)
    except np.linalg.LinAlgError:
        return None
    solution = inverse @ (a.T @ b)
    residual = b - a @ solution
    variance = float(residual @ residual) / max(len(b) - design.shape[1], 1)
    return float(solution[0]), float(np.sqrt(max(variance * inverse[0, 0], 0.0)))


def navigation_lights(template: LedTemplate, light_radius_m: float, config: UnmixConfig = UnmixConfig()) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Each arm's light: the LED nearest it (the tip it buries), its place in template units and its linear RGB
    before white balance (white at the rear, red at the front left, green at the front right)."""
    xy = template.xy_units()
    ends: dict[str, np.ndarray] = {}
    for led in template.leds:
        if led.arm is not None and np.linalg.norm(led.xy) > np.linalg.norm(ends.get(led.arm, np.zeros(2))):
            ends[led.arm] = np.asarray(led.xy, dtype=np.float64)
    lights = []
    for end in ends.values():
        if end[1] >= 0 and not config.front_lights:
            continue
        place = end / np.linalg.norm(end) * light_radius_m / template.unit_m
        colour = np.ones(3) if end[1] < 0 else np.asarray(config.red_rgb if end[0] < 0 else config.green_rgb)
        lights.append((int(np.argmin(np.linalg.norm(xy - place, axis=1))), place, colour))
    return lights


def lights_removed(
    crop: np.ndarray,
    origin: tuple[int, int],
    homography: np.ndarray,
    template: LedTemplate,
    spot_xy: dict[int, np.ndarray],
    spacing_px: float,
    white_chroma: np.ndarray,
    light_radius_m: float,
    config: UnmixConfig = UnmixConfig(),
) -> np.ndarray | None:
    """The BGR crop less each navigation light's fitted light (clipped pixels kept as they are); None where too few
    lights are fitted clearly for the frame to be lit (``UnmixConfig.lit_arms``).

    ``spot_xy``: the matched LEDs' spot centroids by LED index; ``white_chroma``: the frame's white LEDs' linear
    chromaticity (a rear light is white, the front ones red at the left and green at the right, each seen through the
    frame's white balance); the lights sit at ``light_radius_m`` along each arm (under ``homography``)."""
    xy = template.xy_units()
    proj = hg.apply(homography, xy)
    radius = np.linalg.norm(xy, axis=1)
    inner = [i for i in sorted(spot_xy) if 0 < radius[i] < config.inner_radius * radius.max()][: config.psf_leds]
    pars = fit_psf(crop, origin, [spot_xy[i] for i in inner], spacing_px, config)
    balance = np.asarray(white_chroma, dtype=np.float64) * 3
    fitted = []
    for tip, place, colour in navigation_lights(template, light_radius_m, config):
        light = hg.apply(homography, place[None])[0]
        dist = np.linalg.norm(proj - light, axis=1)
        if tip not in spot_xy:
            continue
        colour = colour * balance
        colour = colour / colour.sum()
        others = [spot_xy.get(i, proj[i]) for i in range(len(xy)) if i != tip and dist[i] < config.neighbour_reach * spacing_px]
        reach = max(config.blob_window_sigmas * pars[0], config.blob_window_spacing * spacing_px)
        xs, ys, rgb = _window(crop, origin, (proj[tip] + light) / 2, reach)
        fit = light_amplitude(xs, ys, rgb, proj[tip], light, colour, others, pars, config.clip_level)
        if fit is not None:
            fitted.append((light, colour, *fit))
    if sum(amplitude > config.lit_significance * error for _l, _c, amplitude, error in fitted) < config.lit_arms:
        return None
    share = np.zeros(crop.shape, dtype=np.float64)
    for light, colour, amplitude, error in fitted:
        if amplitude <= config.min_significance * error:
            continue
        gx, gy, _ = _window(crop, origin, light, config.subtract_within_halos * pars[0] * pars[1])
        cols, rows = (gx - origin[0]).astype(int), (gy - origin[1]).astype(int)
        share[rows, cols] += amplitude * psf(gx, gy, light, *pars)[:, None] * colour[None, :]
    out = crop.copy()
    lit = share.any(axis=2)
    rgb = crop[lit][:, ::-1]
    lin = srgb_to_linear(rgb)
    out[lit] = np.round(linear_to_srgb(np.where(rgb >= config.clip_level, lin, np.maximum(lin - share[lit], 0.0)))[:, ::-1]).astype(np.uint8)
    return out

