"""Light-spot detector: split touching spots, saturated cores, halos, bright backgrounds, glints, plug-in segmenters."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from spot_scenes import COLOURS_BGR, draw_spot, make_scene

from services.roi import RoiConfig, SegmenterDetector, SpotScale, extract_roi, register_detector
from services.roi.spots import ClassicalSpotDetector, Spot, brightness, max_pool


def _canvas(value: int = 50, size: tuple[int, int] = (120, 160), noise: float = 2.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(rng.normal(value, noise, (*size, 3)), 0, 255).astype(np.uint8)


def _nearest(spots, x: float, y: float) -> float:
    return min(np.hypot(s.x - x, s.y - y) for s in spots)


def test_touching_saturated_spots_joined_by_a_halo_are_split() -> None:
    img = _canvas()
    # a wide glare halo over both, then two saturated LEDs 6 px apart
    yy, xx = np.mgrid[0:120, 0:160]
    halo = 90.0 * np.exp(-((xx - 80.0) ** 2 + (yy - 60.0) ** 2) / (2 * 6.0**2))
    img[:] = np.clip(img + halo[..., None], 0, 255).astype(np.uint8)
    for x in (77.0, 83.0):
        draw_spot(img, x, 60.3, 1.3, (255, 255, 255), 4.0)
    spots = ClassicalSpotDetector().detect(img, SpotScale(spacing_px=6.0))
    assert len(spots) == 2
    assert _nearest(spots, 77.0, 60.3) < 0.35 and _nearest(spots, 83.0, 60.3) < 0.35
    assert all(s.saturated > 0 and s.peak == 255 for s in spots)


def test_flat_saturated_core_with_colour_rim_has_one_centred_spot() -> None:
    img = _canvas()
    draw_spot(img, 70.4, 50.7, 2.5, (40, 40, 255), 12.0)  # red LED, big clipped core
    spots = ClassicalSpotDetector().detect(img, SpotScale(spacing_px=24.0))
    assert len(spots) == 1
    s = spots[0]
    assert np.hypot(s.x - 70.4, s.y - 50.7) < 0.2
    # the mask reaches the coloured rim (red above blue/green) that colour classification reads
    rim = [img[y, x] for x, y in s.pixels if img[y, x].min() < 250]
    assert rim and np.mean([p[2] - p[0] for p in rim]) > 40


def test_bright_background_and_gradient_give_no_false_spots() -> None:
    rows = np.linspace(150, 235, 120)[:, None, None]
    img = np.clip(np.repeat(np.repeat(rows, 160, axis=1), 3, axis=2) + np.random.default_rng(1).normal(0, 2.5, (120, 160, 3)), 0, 255).astype(np.uint8)
    assert ClassicalSpotDetector().detect(img, SpotScale(spacing_px=6.0)) == []
    draw_spot(img, 100.0, 90.0, 1.2, (255, 255, 255), 3.0)  # an LED on the bright part
    spots = ClassicalSpotDetector().detect(img, SpotScale(spacing_px=6.0))
    assert len(spots) == 1 and _nearest(spots, 100.0, 90.0) < 0.3


def test_dark_background_dim_blue_led_is_found() -> None:
    img = _canvas(value=8, noise=1.5)
    draw_spot(img, 40.0, 40.0, 1.0, (255, 255, 255), 3.0)
    draw_spot(img, 60.0, 40.0, 1.0, (160, 30, 10), 0.5)  # a dim blue LED
    spots = ClassicalSpotDetector().detect(img, SpotScale(spacing_px=8.0))
    assert len(spots) == 2 and _nearest(spots, 60.0, 40.0) < 0.4
    assert brightness(img)[40, 60] > 70


def test_glints_far_from_the_array_are_dropped_and_hidden_leds_are_too_few() -> None:
    scene = make_scene(range_m=40.0, f=1800.0, glints=0)
    for gx, gy in ((30.0, 30.0), (600.0, 440.0), (40.0, 430.0)):
        draw_spot(scene.image, gx, gy, 0.8, (255, 255, 255), 2.5)
    roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image)
    assert roi.status == "ok" and len(roi.spots) == 19
    # hide three LEDs: fewer spots than the template has LEDs -> too_few_leds, spots still passed on
    hidden = make_scene(range_m=40.0, f=1800.0, hidden=(2, 7, 12))
    roi = extract_roi(hidden.frame, hidden.prior, hidden.template, image=hidden.image)
    assert roi.status == "too_few_leds" and len(roi.spots) == 16 and "16 light spots" in roi.reason


def test_large_roi_is_searched_coarse_to_fine_with_the_same_result() -> None:
    scene = make_scene(range_m=25.0, f=2400.0, width=1400, height=1100, offset_px=(-250.0, 180.0), glints=6, seed=3)
    roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image, config=RoiConfig(prior_sigma_h_m=2.0))
    assert (roi.roi[2] - roi.roi[0]) * (roi.roi[3] - roi.roi[1]) > 250_000
    assert roi.status == "ok" and len(roi.spots) == 19
    spots = np.array([[s.x, s.y] for s in roi.spots])
    assert np.median(np.linalg.norm(scene.leds_px[:, None] - spots[None], axis=2).min(axis=1)) < 0.3


class ThresholdSegmenter:
    """A stand-in for a learned segmenter: labels connected near-white pixels (the LEDs' clipped cores)."""

    name = "threshold-test"

    def segment(self, crop_bgr: np.ndarray, scale: SpotScale) -> np.ndarray:
        import cv2

        _, labels = cv2.connectedComponents((crop_bgr.min(axis=2) > 240).astype(np.uint8))
        return labels


def test_a_segmenter_plugs_in_behind_the_detector_interface() -> None:
    register_detector("threshold-test", lambda: SegmenterDetector(ThresholdSegmenter()))
    scene = make_scene(range_m=40.0, f=3000.0)
    roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image, config=RoiConfig(detector="threshold-test"))
    assert roi.status == "ok" and len(roi.spots) == 19
    try:
        extract_roi(scene.frame, scene.prior, scene.template, image=scene.image, config=RoiConfig(detector="nope"))
    except ValueError as exc:
        assert "unknown spot detector 'nope'" in str(exc)


def test_a_clipped_row_of_merged_leds_is_split_and_a_body_light_is_not_an_led() -> None:
    img = _canvas(value=150, size=(80, 100))
    centres = [(40.0 + 3.2 * i, 30.0 + 3.2 * i) for i in range(4)]  # 4.5 px apart, diagonal
    for x, y in centres:
        draw_spot(img, x, y, 1.3, (255, 255, 255), 1.1)
    cv2_circle = __import__("cv2").circle
    cv2_circle(img, (20, 60), 9, (250, 252, 255), -1)  # a white body light, far wider than an LED
    spots = ClassicalSpotDetector().detect(img, SpotScale(spacing_px=4.5))
    # the clipped bar holds one seed per spacing; none of the spots is the body light
    assert len(spots) >= 3
    assert all(min(np.hypot(s.x - x, s.y - y) for x, y in centres) < 0.8 for s in spots)


def test_max_pool_keeps_each_blocks_maximum() -> None:
    img = np.random.default_rng(4).integers(0, 256, (31, 44, 3), dtype=np.uint8)
    pooled = max_pool(img, 3)
    expected = img[:30, :42].reshape(10, 3, 14, 3, 3).max(axis=(1, 3))
    assert pooled.shape == (10, 14, 3) and np.array_equal(pooled, expected)


def _array_radius_px(scene) -> float:
    return scene.template.extent_radius_m() * scene.frame.camera.fx / 40.0


def test_hub_light_and_clipped_ground_beside_the_array_are_not_leds() -> None:
    scene = make_scene(range_m=40.0, f=1800.0)
    radius = _array_radius_px(scene)
    cx, cy = scene.center_px
    hub = (cx + 0.05 * radius, cy - 0.04 * radius)
    beside = (cx + 1.3 * radius, cy + 0.2 * radius)  # inside the old 1.4-radii gate
    for x, y in (hub, beside):
        draw_spot(scene.image, x, y, 1.2, (255, 255, 255), 3.0)
    roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image)
    assert roi.status == "ok" and len(roi.spots) == 19
    assert min(np.hypot(s.x - hub[0], s.y - hub[1]) for s in roi.spots) > 3
    assert min(np.hypot(s.x - beside[0], s.y - beside[1]) for s in roi.spots) > 3


def test_a_dim_lamp_among_clipped_leds_is_dropped() -> None:
    scene = make_scene(range_m=40.0, f=1800.0)
    radius = _array_radius_px(scene)
    # between two arms, half way out (the point of that circle farthest from every LED): a lamp that does not clip
    ring = scene.center_px + 0.55 * radius * np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 72)), np.sin(np.linspace(0, 2 * np.pi, 72))])
    lamp = ring[np.argmax(np.linalg.norm(ring[:, None] - scene.leds_px[None], axis=2).min(axis=1))]
    yy, xx = np.mgrid[0 : scene.image.shape[0], 0 : scene.image.shape[1]]
    glow = 172.0 * np.exp(-((xx - lamp[0]) ** 2 + (yy - lamp[1]) ** 2) / (2 * 1.8**2))
    scene.image[:] = np.clip(scene.image + glow[..., None], 0, 255).astype(np.uint8)
    assert scene.image[int(lamp[1]), int(lamp[0])].max() < 240
    prior_xy = (scene.center_px[0], scene.center_px[1])
    scale = SpotScale(spacing_px=scene.template.min_spacing_units() * scene.template.unit_m * 1800.0 / 40.0,
                      array_radius_px=radius, hub_radius_px=0.27 * radius, expected_spots=19, prior_xy=prior_xy)
    lenient = ClassicalSpotDetector(clipped_array_fraction=2.0).detect(scene.image, scale)
    assert min(np.hypot(s.x - lamp[0], s.y - lamp[1]) for s in lenient) < 1.0  # the lamp is a spot ...
    spots = ClassicalSpotDetector().detect(scene.image, scale)
    assert len(spots) == 19 and min(np.hypot(s.x - lamp[0], s.y - lamp[1]) for s in spots) > 3  # ... but no LED


def test_an_led_at_an_arms_end_beside_a_bright_line_is_found() -> None:
    img = _canvas(value=90, size=(60, 90))
    img[:, 62:66] = 236  # a lane marking just past the arm's last LED
    centres = [(30.0 + 7.0 * i, 30.0) for i in range(4)]
    for x, y in centres:
        draw_spot(img, x, y, 1.4, (255, 255, 255), 3.0)
    spots = ClassicalSpotDetector().detect(img, SpotScale(spacing_px=7.0))
    assert all(_nearest(spots, x, y) < 0.5 for x, y in centres)


def test_coarse_search_prefers_the_clipped_array_to_denser_unclipped_texture() -> None:
    scene = make_scene(range_m=25.0, f=2400.0, width=1400, height=1100, offset_px=(-300.0, 200.0), seed=5)
    rng = np.random.default_rng(6)
    # a patch of bright but unclipped texture (a car park) where the prior points
    for _ in range(45):
        x, y = rng.uniform(650, 800), rng.uniform(480, 620)
        draw_spot(scene.image, x, y, 1.2, (140, 140, 150), 0.6)
    roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image, config=RoiConfig(prior_sigma_h_m=2.5))
    assert (roi.roi[2] - roi.roi[0]) * (roi.roi[3] - roi.roi[1]) > 250_000
    spots = np.array([[s.x, s.y] for s in roi.spots])
    assert roi.status == "ok" and len(spots) == 19
    assert np.linalg.norm(scene.leds_px[:, None] - spots[None], axis=2).min(axis=1).max() < 0.5


def test_a_sliver_of_an_roi_at_the_image_edge_gives_no_spots_and_no_error() -> None:
    rng = np.random.default_rng(7)
    scale = SpotScale(spacing_px=2.0, array_radius_px=11.0, expected_spots=19, prior_xy=(0.0, 0.0), prior_sigma_px=(5.0, 5.0))
    for shape in ((1, 1, 3), (1, 5000, 3), (2, 3000, 3), (4000, 2, 3)):
        assert ClassicalSpotDetector().detect(rng.integers(0, 256, shape, dtype=np.uint8), scale) == []


def test_the_template_fit_drops_a_nav_light_past_an_arm_and_recovers_a_dim_led() -> None:
    scene = make_scene(range_m=40.0, f=1800.0, hidden=(5,))
    leds = scene.leds_px
    dim, nav = leds[5], leds[5] + (leds[5] - leds[4])  # the FR arm's last LED, and a light one spacing past it
    draw_spot(scene.image, dim[0], dim[1], 1.2, (255, 255, 255), 0.3)  # unclipped, well below the other LEDs
    draw_spot(scene.image, nav[0], nav[1], 1.2, (40, 40, 255), 3.0)
    assert scene.image[int(dim[1]), int(dim[0])].max() < 230
    prior = scene.prior.model_copy(update={"yaw": scene.prior.yaw + 8.0})  # the linked heading is a little off

    def nearest(config: RoiConfig, point: np.ndarray) -> tuple[int, float]:
        roi = extract_roi(scene.frame, prior, scene.template, image=scene.image, config=config)
        return len(roi.spots), min(np.hypot(s.x - point[0], s.y - point[1]) for s in roi.spots)

    no_fit = RoiConfig(detector_options={"fit_min_fraction": 2.0, "array_candidates": 0})  # a fit is never trusted, no shape placed
    assert nearest(no_fit, nav)[1] < 0.5 and nearest(no_fit, dim)[1] > 3
    count, to_dim = nearest(RoiConfig(), dim)
    assert count == 19 and to_dim < 0.5 and nearest(RoiConfig(), nav)[1] > 3


def test_speed_shortcuts_agree_with_the_plain_computations() -> None:
    """The detector's shortcuts (rival LEDs only, a row-run test before the distance transform, a float32
    threshold for OpenCV's comparison, reused pooling buffers) give what the plain computations give."""
    import cv2

    from services.roi.spots import _at_least

    rng = np.random.default_rng(7)
    for trial in range(300):
        # nearest fitted LED per pixel, ties included (integer LED positions)
        fitted = rng.integers(0, 40, (rng.integers(2, 20), 2)).astype(float) + (rng.random((1, 2)) * 0.5 if trial % 2 else 0.0)
        boxes, pixels, own = [], [], []
        for _ in range(rng.integers(1, 6)):
            x0, y0 = rng.integers(0, 35, 2)
            pts = np.array([(x, y) for x in range(x0, x0 + rng.integers(1, 8)) for y in range(y0, y0 + rng.integers(1, 8))], np.int32)
            pixels.append(pts)
            boxes.append((pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max() + 1, pts[:, 1].max() + 1))
            own.append(rng.integers(0, len(fitted)))
        sizes, own_leds, flat = np.array([len(p) for p in pixels]), np.array(own), np.concatenate(pixels)
        dx, dy = flat[:, 0, None] - fitted[:, 0], flat[:, 1, None] - fitted[:, 1]
        plain = (dx * dx + dy * dy).argmin(axis=1) == np.repeat(own_leds, sizes)
        assert np.array_equal(ClassicalSpotDetector._nearest_is_own(flat, sizes, np.array(boxes, float), own_leds, fitted), plain)
        # a clipped bulk needs a long enough clipped run along a row
        mask = (rng.random((40, 50)) < rng.choice([0.6, 0.95, 0.99])).astype(np.uint8) * 255
        reach = float(rng.uniform(1, 10))
        if (cv2.distanceTransform(mask, cv2.DIST_L2, 5) > reach).any():
            assert cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_RECT, (2 * int(reach) + 1, 1))).any()
        # OpenCV's comparison as exact as numpy's
        image = (rng.random((20, 20)) * 50).astype(np.float32)
        threshold = float(image.ravel()[rng.integers(0, 400)]) + float(rng.choice([0.0, 1e-7, -1e-7, 3e-6]))
        assert np.array_equal(_at_least(image, threshold) > 0, image >= threshold)
    # max pooling into reused buffers: a smaller image after a larger one
    for size in ((61, 77), (30, 41)):
        img = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
        h, w = size[0] // 3 * 3, size[1] // 3 * 3
        expected = img[:h, :w].reshape(h // 3, 3, w // 3, 3, 3).max(axis=(1, 3))
        assert np.array_equal(max_pool(img, 3), expected)


def test_a_cluster_of_clipped_highlights_at_the_prior_loses_to_the_array_by_its_shape() -> None:
    scene = make_scene(range_m=25.0, f=2400.0, width=1400, height=1100, offset_px=(-250.0, 150.0), seed=8)
    # the link's position 4.5 m north of the target (2 sigma here): clipped white highlights where it points
    prior = scene.prior.model_copy(update={"lat": scene.prior.lat + 4.5 / 111_320.0})
    config = RoiConfig(prior_sigma_h_m=1.5)
    px, py = extract_roi(scene.frame, prior, scene.template, image=scene.image, config=config).prior_center_px
    for i in range(-2, 3):  # a 5 x 5 grid of lights wider apart than the LEDs
        for j in range(-2, 3):
            draw_spot(scene.image, px + 17.0 * i, py + 17.0 * j, 1.6, (255, 255, 255), 3.0)

    def found(roi) -> int:
        spots = np.array([[s.x, s.y] for s in roi.spots]).reshape(-1, 2)
        return int((np.linalg.norm(scene.leds_px[:, None] - spots[None], axis=2).min(axis=1) < 0.5).sum()) if len(spots) else 0

    roi = extract_roi(scene.frame, prior, scene.template, image=scene.image, config=config)
    assert roi.status == "ok" and len(roi.spots) == 19 and found(roi) == 19
    # without the template's shape (no trusted fit, no matched filter) the densest clipped cluster nearest the prior wins
    no_shape = RoiConfig(prior_sigma_h_m=1.5, detector_options={"fit_min_fraction": 2.0, "array_candidates": 0})
    assert found(extract_roi(scene.frame, prior, scene.template, image=scene.image, config=no_shape)) == 0


def test_coarse_clusters_with_colour_rims_rank_above_white_ones() -> None:
    image = _canvas(value=60, size=(300, 600), seed=4)
    rng = np.random.default_rng(5)
    for cx, colours in ((150.0, [(255, 255, 255)]), (450.0, [(40, 40, 255), (40, 255, 40), (255, 60, 40), (255, 255, 255)])):
        for k in range(12):  # two clusters of as many clipped lights, 300 px apart, the prior nearer the white one
            draw_spot(image, cx + rng.uniform(-30, 30), 150 + rng.uniform(-30, 30), 1.4, colours[k % len(colours)], 3.0)
    scale = SpotScale(spacing_px=8.0, array_radius_px=35.0, expected_spots=19, prior_xy=(270.0, 150.0), prior_sigma_px=(400.0, 400.0))
    ranked = [centre for centre, _cost, _density in ClassicalSpotDetector().candidate_centres(max_pool(image, 4), scale, 4, 2)]
    assert len(ranked) == 2 and abs(ranked[0][0] - 450.0) < 40 and abs(ranked[1][0] - 150.0) < 40
    # the candidates after the first (none here) with colour come first; the white cluster only after them, among
    # the few without clipped colour (a far array that does not clip)
    later = [centre for centre, _cost, _density in ClassicalSpotDetector(coarse_candidates=0).candidate_centres(max_pool(image, 4), scale, 4, 2)]
    assert len(later) == 2 and abs(later[0][0] - 450.0) < 40 and abs(later[1][0] - 150.0) < 40
    coloured_only = ClassicalSpotDetector(coarse_candidates=0, dim_candidates=0).candidate_centres(max_pool(image, 4), scale, 4, 2)
    assert [abs(centre[0] - 450.0) < 40 for centre, _cost, _density in coloured_only] == [True]
    white_first = ClassicalSpotDetector(colour_weight=0.0).candidate_centres(max_pool(image, 4), scale, 4, 1)
    assert abs(next(white_first)[0][0] - 150.0) < 40


def _streaked_scene(length_px: float, angle_deg: float, range_m: float = 36.0):
    """A scene whose LEDs are all drawn as the same motion streak (clipped capsules centred on the LEDs)."""
    from spot_scenes import COLOURS_BGR

    scene = make_scene(range_m=range_m, f=2400.0, hidden=tuple(range(19)))
    step = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    for i, (x, y) in enumerate(scene.leds_px):
        for t in np.linspace(-length_px / 2, length_px / 2, 13):
            draw_spot(scene.image, x + t * step[0], y + t * step[1], 1.1, COLOURS_BGR[i % 4], 2.5)
    return scene


def test_motion_blurred_leds_are_found_at_their_streaks_centres() -> None:
    for length, angle in ((12.0, 0.0), (10.0, 70.0), (6.0, 135.0)):
        scene = _streaked_scene(length, angle)
        spacing = float(np.linalg.norm(scene.leds_px[:, None] - scene.leds_px[None], axis=-1)[np.triu_indices(19, 1)].min())
        results = {}
        for name, options in (("streaks", {}), ("no streaks", {"streak_min_plateaus": 10**6})):
            roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image, config=RoiConfig(detector_options=options))
            found = np.array([[s.x, s.y] for s in roi.spots])
            d = np.linalg.norm(scene.leds_px[:, None] - found[None], axis=-1).min(axis=1)
            results[name] = (int((d <= 0.35 * spacing).sum()), len(found), float(np.median(d)))
        assert results["streaks"][:2] == (19, 19), (length, angle, spacing, results)
        if length > spacing:
            # without the streak, long streaks split in two and merged ones are cut at the wrong places
            assert results["streaks"][2] < 0.5 * results["no streaks"][2], results


def _cut_scene(offset_x: float, **options):
    """A scene whose array the image's left edge cuts: LEDs off the image are not drawn."""
    probe = make_scene(range_m=40.0, f=1800.0, offset_px=(offset_x, 0.0), hidden=tuple(range(19)))
    off_image = tuple(np.flatnonzero(probe.leds_px[:, 0] < 2).tolist())
    return make_scene(range_m=40.0, f=1800.0, offset_px=(offset_x, 0.0), hidden=off_image, **options), off_image


def test_an_array_cut_by_the_image_edge_is_fitted_by_its_leds_inside() -> None:
    scene, off_image = _cut_scene(-327.0)
    leds = scene.leds_px
    inside = np.setdiff1d(np.arange(19), off_image)
    assert len(inside) == 6  # fewer than a third of the template: the whole template's fit would not be trusted
    nav = leds[5] + (leds[5] - leds[4])  # a light one spacing past the FR arm's end, inside the array's disc
    draw_spot(scene.image, nav[0], nav[1], 1.2, (40, 40, 255), 3.0)

    def spots(config: RoiConfig):
        return extract_roi(scene.frame, scene.prior, scene.template, image=scene.image, config=config).spots

    found = spots(RoiConfig())
    assert len(found) == 6 and all(_nearest(found, x, y) < 0.6 for x, y in leds[inside])
    assert _nearest(found, nav[0], nav[1]) > 3
    # without a fit at the edge (it would need more LEDs than the image holds) the nav light stays
    unfitted = spots(RoiConfig(detector_options={"edge_min_pairs": 100}))
    assert _nearest(unfitted, nav[0], nav[1]) < 0.5


def test_unclipped_texture_where_the_array_is_off_the_image_gives_no_spots(monkeypatch) -> None:
    scene, _ = _cut_scene(-345.0)
    assert (scene.leds_px[:, 0] < 2).all()
    rng = np.random.default_rng(3)
    cy = float(scene.leds_px[:, 1].mean())
    for x, y in zip(rng.uniform(8, 90, 18), rng.uniform(cy - 50, cy + 50, 18), strict=True):
        draw_spot(scene.image, x, y, 1.2, (120, 120, 120), 0.3)  # LED-sized, well short of clipping
    assert scene.image.max() < 250

    def spots():
        return extract_roi(scene.frame, scene.prior, scene.template, image=scene.image, config=RoiConfig()).spots

    assert spots() == []
    monkeypatch.setattr(ClassicalSpotDetector, "_cut_array_check", staticmethod(lambda spots, paired, cut, scale: spots))
    assert len(spots()) >= 10  # what the check removed


def test_rows_of_merged_motion_streaks_are_placed_by_the_fitted_template() -> None:
    """Blur along an arm merges its LEDs' streaks into one clipped row; its extent depends on how bright the end
    LEDs are, which shifts and stretches the seeds cut from it. Spots cut from a row go where the template,
    fitted across the streak and by the single streaks, puts them (the plain split was off by ~1/3 spacing)."""
    from spot_scenes import COLOURS_BGR

    for arm, outer_gain in (((1, 2), 2.5), ((6, 7), 1.0)):
        scene = make_scene(range_m=36.0, f=2400.0, hidden=tuple(range(19)))
        leds = scene.leds_px
        spacing = float(np.linalg.norm(leds[:, None] - leds[None], axis=-1)[np.triu_indices(19, 1)].min())
        axis = (leds[arm[1]] - leds[arm[0]]) / np.linalg.norm(leds[arm[1]] - leds[arm[0]])
        outer = np.argsort(-np.linalg.norm(leds - leds.mean(axis=0), axis=1))[:4]
        for i, (x, y) in enumerate(leds):
            for t in np.linspace(-0.8 * spacing, 0.8 * spacing, 13):
                draw_spot(scene.image, x + t * axis[0], y + t * axis[1], 1.1, COLOURS_BGR[i % 4], outer_gain if i in outer else 2.5)
        roi = extract_roi(scene.frame, scene.prior, scene.template, image=scene.image)
        found = np.array([[s.x, s.y] for s in roi.spots])
        error = np.linalg.norm(leds[:, None] - found[None], axis=-1).min(axis=1)
        assert len(found) == 19 and error.max() <= 0.25 * spacing, (arm, np.round(np.sort(error)[-4:], 2))


def _spot(score: float) -> Spot:
    return Spot(x=0.0, y=0.0, area=1, peak=200.0, mean=200.0, bbox=(0, 0, 1, 1), pixels=np.zeros((1, 2), np.int32), score=score)


def test_recovered_leds_count_for_a_window_only_where_its_spots_are_on_the_shape_and_they_stand_out() -> None:
    """A dim, far array on bright ground: half its LEDs below the seed threshold, found by the template fit; they
    count towards the window's pairs (against clutter elsewhere in the ROI). Texture fitted by chance: not."""
    detector = ClassicalSpotDetector()
    seeded = [_spot(6.0) for _ in range(10)]
    recovered = [_spot(4.0) for _ in range(8)] + [_spot(2.0)]  # the last one barely above the noise
    ids = {id(s) for s in seeded}
    # the array: most of its 13 seeds on the fitted shape; all but the faint recovered one count
    assert detector._recovered_support(seeded + recovered, ids, 13, 9) == 8
    # ... never more than the LEDs left unpaired
    assert detector._recovered_support(seeded + recovered, ids, 13, 5) == 5
    # texture: 10 of its 40 seeds on a shape fitted by chance
    assert detector._recovered_support(seeded + recovered, ids, 40, 9) == 0



def _far_merged_array(seed: int = 1, glints: int = 0, gain: float = 90.0, noise: float = 4.0) -> tuple[np.ndarray, SpotScale, np.ndarray, np.ndarray]:
    """A far array (150 m, 4.5 px spacing) whose unclipped LEDs (psf 2.6 px, peak ``gain``) merge into bars along its
    arms, on a 400 x 400 photo (grey ground, ``noise`` sigma) with ``glints`` white dots: (image, the detector's scale,
    the LEDs' and the array's centre's pixels)."""
    from services.roi.extract import uncertainty_for
    from services.roi.projection import project_roi, template_shape

    scene = make_scene(range_m=150.0, f=5600.0, width=400, height=400, gain=0.0, background=110, noise=noise, seed=seed)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:400, 0:400]
    glow = np.zeros((400, 400, 3))
    for i, (x, y) in enumerate(scene.leds_px):
        colour = 0.3 * 255 + 0.7 * np.array(COLOURS_BGR[i % 4], float)  # a little pale: far colours wash out
        glow += gain * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 2.6**2))[..., None] * colour / 255.0
    for x, y in rng.uniform(20, 380, (glints, 2)):
        glow += 90.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.2**2))[..., None]
    image = np.clip(scene.image + glow, 0, 255).astype(np.uint8)
    geometry = project_roi(scene.prior, scene.frame.pose, scene.frame.camera, scene.template, uncertainty_for(scene.frame, scene.prior, RoiConfig()), 4.0)
    scale = SpotScale(
        spacing_px=geometry.min_spacing_px, array_radius_px=geometry.array_radius_px,
        hub_radius_px=geometry.array_radius_px * template_shape(scene.template).hub_fraction, expected_spots=19,
        prior_xy=tuple(geometry.center_px), prior_sigma_px=geometry.sigma_px, led_offsets_px=tuple(map(tuple, geometry.leds_offset_px.tolist())),
    )
    return image, scale, scene.leds_px, scene.center_px


def test_the_template_shape_as_a_matched_filter_finds_a_far_array_among_glints() -> None:
    image, scale, _, centre = _far_merged_array(glints=60)
    detector = ClassicalSpotDetector()
    found = list(detector.array_centres(max_pool(image, 2), scale, 2, []))
    assert found and np.hypot(*(np.array(found[0][0]) - centre)) < 0.3 * scale.array_radius_px
    assert all(score < found[0][2] for _, _, score in found[1:])
    searched = [found[0][0]]  # a centre already searched is not offered again
    assert all(np.hypot(*(np.array(c) - found[0][0])) > 1 for c, _, _ in detector.array_centres(max_pool(image, 2), scale, 2, searched))


def test_the_matched_filter_finds_a_far_array_too_dim_for_the_plain_contrast_on_it_smoothed() -> None:
    # soft LED images (psf 2.6 px at 4.5 px spacing) 30 grey levels above noisy ground: their peaks stand barely above
    # the filter's noise threshold, but smoothed at about half a spacing, the array stands out and the noise does not
    for seed in (1, 2, 3):
        image, scale, _, centre = _far_merged_array(seed=seed, glints=30, gain=30.0)
        assert not list(ClassicalSpotDetector(array_smooth_px=0.0).array_centres(max_pool(image, 2), scale, 2, []))
        found = list(ClassicalSpotDetector().array_centres(max_pool(image, 2), scale, 2, []))
        assert found and np.hypot(*(np.array(found[0][0]) - centre)) < 0.3 * scale.array_radius_px


def test_a_far_array_whose_leds_merge_into_bars_is_placed_whole_and_texture_is_not() -> None:
    image, scale, leds, centre = _far_merged_array()
    detector = ClassicalSpotDetector()
    x0, y0 = int(centre[0]) - 50, int(centre[1]) - 50
    window = image[y0 : y0 + 101, x0 : x0 + 101]
    placed = detector._shape_placement(detector._peaks(window, scale), scale, (centre[0] - x0 + 2.0, centre[1] - y0 - 2.0))
    assert placed is not None and placed[1] == 19
    spots = np.array([[s.x + x0, s.y + y0] for s in placed[0]])
    assert (np.linalg.norm(leds[:, None] - spots[None], axis=2).min(axis=1) < 1.0).sum() >= 17
    # ground with bright texture and no array: nothing is placed
    rng = np.random.default_rng(5)
    clutter = _canvas(110, (101, 101), 4.0, seed=5)
    for x, y in rng.uniform(5, 96, (40, 2)):
        draw_spot(clutter, x, y, 1.3, (255, 255, 255), 0.5)
    assert detector._shape_placement(detector._peaks(clutter, scale), scale, (50.0, 50.0)) is None


def test_at_the_matched_filters_centre_glints_around_the_array_do_not_refuse_its_recovered_leds() -> None:
    # a far array with ten glints in a ring just off its disc, in the window: the spots give a fit pairing about half
    # the LEDs, the rest recovered at their fitted places; counted against every seed in the window (the glints
    # too) the recovered LEDs are refused, counted against the seeds on the fitted disc they are the array's (the
    # placement on the contrast is left out here: no colour asked of it)
    detector = ClassicalSpotDetector(placement_coloured=100)
    for seed in (1, 3):
        image, scale, leds, centre = _far_merged_array(seed=seed)
        radius = scale.array_radius_px
        for a in 0.3 + 2 * np.pi * np.arange(10) / 10:
            draw_spot(image, centre[0] + 1.3 * radius * np.cos(a), centre[1] + 1.3 * radius * np.sin(a), 1.2, (255, 255, 255), 1.5)
        half = int(np.ceil(1.1 * radius + 2 * scale.spacing_px + 4))
        x0, y0 = int(centre[0]) - half, int(centre[1]) - half
        window = image[y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1]
        spots, paired, inside, _, on_disc = detector._window_spots(window, scale, 0, (False,) * 4, (centre[0] - x0, centre[1] - y0))
        assert paired < detector.config.shape_fraction * inside <= on_disc == 19
        found = np.array([[s.x + x0, s.y + y0] for s in spots])
        assert (np.linalg.norm(leds[:, None] - found[None], axis=2).min(axis=1) < 1.0).sum() >= 17
        # a cluster's window (no matched filter's centre): the seeds in all the window count, as before
        assert detector._window_spots(window, scale, 0, (False,) * 4, None)[4] == paired


def test_motion_streaks_into_the_empty_sectors_are_excused_and_even_light_is_not() -> None:
    # the placement's empty points (between the arms, past their ends) beside a far array blurred by 3 spacings: its
    # LEDs' streaks light those beside them along the blur, too bright for the plain check; under that streak the rest
    # are dark. Light spread evenly over them (texture, glare) is no streak's
    from services.roi.spots import ClassicalConfig, _empty_points, _streaked_dark

    _, scale, _, _ = _far_merged_array()
    template, spacing = np.asarray(scale.led_offsets_px, float), scale.spacing_px
    empty, beyond = _empty_points(template, spacing)
    config = ClassicalConfig()
    for angle in (45.0, 135.0):
        u = np.array([np.cos(np.radians(angle)), np.sin(np.radians(angle))])
        d = empty[:, None] - template[None]
        along, across = np.abs(d @ u), np.abs(d @ np.array([-u[1], u[0]]))
        light = (np.exp(-(across**2) / (2 * (0.25 * spacing) ** 2)) * (along <= 1.5 * spacing)).sum(axis=1)
        level = np.minimum(0.1 + 2.0 * light, 1.0)
        assert max(level[beyond].mean(), level[~beyond].mean()) > config.placement_max_empty
        assert _streaked_dark(template, empty, level, beyond, spacing, config.placement_streak_spacings) < 0.2
    for even in (0.45, 0.6):
        assert _streaked_dark(template, empty, np.full(len(empty), even), beyond, spacing, config.placement_streak_spacings) >= even


def test_a_cluster_window_without_a_trusted_fit_leaves_its_centre_to_the_shape_placement() -> None:
    # the cluster search's first window lands on the far array itself, where the merged bars give no trusted fit;
    # the matched filter's candidate at that very centre must still be searched, with the shape placed
    for seed in (2, 5):
        image, scale, leds, _ = _far_merged_array(seed=seed)
        detector = ClassicalSpotDetector()
        (centre, _, _), *_ = detector.array_centres(max_pool(image, 2), scale, 2, [])
        detector.candidate_centres = lambda *args, centre=centre, **kwargs: iter([(centre, 0.0, 0.0)])  # type: ignore[method-assign]
        spots = np.array([[s.x, s.y] for s in detector.detect(image, scale)])
        assert len(spots) == 19
        assert (np.linalg.norm(leds[:, None] - spots[None], axis=2).min(axis=1) < 1.0).sum() >= 17


def _far_bars(sigma: float, gain: float) -> tuple[np.ndarray, SpotScale, np.ndarray]:
    """A far array (150 m, 4.5 px spacing) of white LEDs drawn with ``sigma`` and ``gain`` on a 400 x 400 photo:
    (image, the detector's scale, the LEDs' pixels)."""
    from services.roi.extract import uncertainty_for
    from services.roi.projection import project_roi, template_shape

    scene = make_scene(range_m=150.0, f=5600.0, width=400, height=400, gain=0.0, background=110, noise=3.0, seed=3)
    image = scene.image.copy()
    for x, y in scene.leds_px:
        draw_spot(image, x, y, sigma, (255, 255, 255), gain)
    geometry = project_roi(scene.prior, scene.frame.pose, scene.frame.camera, scene.template, uncertainty_for(scene.frame, scene.prior, RoiConfig()), 4.0)
    scale = SpotScale(
        spacing_px=geometry.min_spacing_px, array_radius_px=geometry.array_radius_px,
        hub_radius_px=geometry.array_radius_px * template_shape(scene.template).hub_fraction, expected_spots=19,
        prior_xy=tuple(geometry.center_px), prior_sigma_px=geometry.sigma_px, led_offsets_px=tuple(map(tuple, geometry.leds_offset_px.tolist())),
    )
    return image, scale, scene.leds_px


def test_a_fit_to_merged_bars_off_by_an_led_per_arm_is_rescaled_to_the_bars_ends() -> None:
    # clipped LEDs merged into bars along the arms: a fit 13 % too small or 12 % too large puts the arms' LEDs up to
    # a spacing in or out; the bars' profiles put them back, and a right fit stays where it is
    image, scale, leds = _far_bars(sigma=1.8, gain=4.0)
    detector = ClassicalSpotDetector()
    peaks = detector._peaks(image, scale)
    spacing = peaks.spacing
    centre = leds.mean(axis=0)
    for size in (0.87, 1.0, 1.12):
        fitted = detector._fit_rows_to_contrast(peaks, centre + size * (leds - centre))
        error = np.linalg.norm(fitted - leds, axis=1)
        assert error.max() <= 0.2 * spacing, (size, round(float(error.max() / spacing), 2))
    # LEDs of their own, dark between them: a right fit is left exactly as it is
    image, scale, leds = _far_bars(sigma=0.8, gain=3.0)
    peaks = detector._peaks(image, scale)
    assert np.array_equal(detector._fit_rows_to_contrast(peaks, leds), leds)


def test_the_shape_is_placed_by_the_candidates_on_the_arrays_disc_not_the_windows_noise() -> None:
    # a far array with few maxima of its own (9: its LEDs merged into bars) in a window whose other candidates are
    # the ground's noise: counted over the whole window, the noise sets the contrast unit and the empty sectors'
    # halo fails the darkness check; on the array's disc the unit is the array's own
    image, scale, _, centre = _far_merged_array()
    detector = ClassicalSpotDetector()
    x0, y0 = int(centre[0]) - 50, int(centre[1]) - 50
    peaks = detector._peaks(image[y0 : y0 + 101, x0 : x0 + 101], scale)
    local = np.array([centre[0] - x0, centre[1] - y0])
    near = np.hypot(*(peaks.xy - local).T) <= 35.0
    keep = peaks.keep & ~near
    keep[np.flatnonzero(peaks.keep & near)[np.argsort(-peaks.strength[peaks.keep & near])][:9]] = True
    assert (keep & ~near).sum() >= 100  # the noise's candidates elsewhere in the window
    placed = detector._shape_placement(replace(peaks, keep=keep), scale, tuple(local))
    assert placed is not None and placed[1] == 19


def test_soft_bright_leds_wider_than_the_width_limit_are_found_by_a_second_look() -> None:
    # overexposed LEDs on bright ground (a roof at 40-140 m, psf ~2 px): clipped discs of 10 px at 10.8 px
    # spacing, wider at half maximum than 0.8 spacing + 4 px, which took every one of them for a body light
    import cv2

    scene = make_scene(range_m=40.0, f=3600.0, width=1200, height=900, background=175, hidden=tuple(range(19)))
    disc = np.zeros(scene.image.shape[:2], np.float32)
    colour = np.zeros(scene.image.shape, np.float32)
    for i, (x, y) in enumerate(scene.leds_px):
        one = np.zeros_like(disc)
        cv2.circle(one, (round(x * 8), round(y * 8)), 40, 1.0, -1, shift=3)
        disc = np.maximum(disc, one)
        colour += one[..., None] * np.array(COLOURS_BGR[i % 4], np.float32)
    light = 255 * 1.6 * cv2.GaussianBlur(disc, (0, 0), 1.5)[..., None] + 0.6 * cv2.GaussianBlur(colour, (0, 0), 2.5)
    image = np.clip(scene.image + light, 0, 255).astype(np.uint8)
    spacing = float(np.linalg.norm(scene.leds_px[:, None] - scene.leds_px[None], axis=-1)[np.triu_indices(19, 1)].min())

    def found(options: dict) -> tuple[int, int]:
        roi = extract_roi(scene.frame, scene.prior, scene.template, image=image, config=RoiConfig(detector_options=options))
        xy = np.array([[s.x, s.y] for s in roi.spots]).reshape(-1, 2)
        if not len(xy):
            return 0, 0
        return len(xy), int((np.linalg.norm(scene.leds_px[:, None] - xy[None], axis=-1).min(axis=1) <= 0.35 * spacing).sum())

    assert found({"wide_spot_spacings": 0.0})[1] < 4
    assert found({}) == (19, 19)
