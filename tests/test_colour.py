"""Colour features and per-frame classification on synthetic spot pixels (saturated core, coloured rim)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from colour_scenes import RIM_BGR, render_spot

from services.colour import ClassifyConfig, classify_colours, colour_features, ring_mask, spot_colour
from services.colour.features import (
    CHROMA,
    SATURATION,
    SPOT_CHROMA,
    FeatureConfig,
    light_streak,
    node_pixels,
    row_end_directions,
)


def _disc(radius: int) -> np.ndarray:
    ys, xs = np.mgrid[-radius - 2 : radius + 3, -radius - 2 : radius + 3]
    return (xs**2 + ys**2 <= radius * radius).astype(np.uint8)


def test_ring_mask_peels_the_rim_and_falls_back_for_tiny_spots():
    mask = _disc(5)
    ring, source = ring_mask(mask, layers=2, min_pixels=4)
    assert source == "ring"
    centre = mask.shape[0] // 2
    assert not ring[centre, centre], "the core is not part of the ring"
    assert ring[centre, centre + 5] and ring[centre, centre + 4]
    assert not (ring & (mask == 0)).any()
    tiny = np.zeros((5, 5), np.uint8)
    tiny[2, 2] = tiny[2, 3] = 1
    ring, source = ring_mask(tiny, layers=2, min_pixels=4)
    assert source == "mask" and ring.sum() == 2


def _spot_features(symbol: int, seed: int = 0, rim=None, radius=4.5, core=2.0):
    rng = np.random.default_rng(seed)
    crop = np.full((20, 20, 3), 50, np.uint8)
    pixels = render_spot(crop, 10.0, 10.0, rim or RIM_BGR[symbol], radius, core, rng)
    return spot_colour(pixels, crop, (0, 0))


def test_rim_keeps_the_hue_that_the_saturated_core_loses():
    red = _spot_features(1)
    assert red.source == "ring"
    assert red.features[CHROMA].argmax() == 0 and red.features[SATURATION] > 0.6
    # the same spot described by all its pixels is washed out towards white by the core
    rng = np.random.default_rng(0)
    crop = np.full((20, 20, 3), 50, np.uint8)
    pixels = render_spot(crop, 10.0, 10.0, RIM_BGR[1], 4.5, 2.0, rng)
    whole = colour_features(crop[[p[1] for p in pixels], [p[0] for p in pixels]], FeatureConfig(saturated_level=256))
    assert whole.features[SATURATION] < red.features[SATURATION]
    white = _spot_features(0)
    assert white.features[SATURATION] < 0.2


def test_spot_outside_the_crop_is_a_clear_error():
    crop = np.zeros((10, 10, 3), np.uint8)
    with pytest.raises(ValueError, match="outside the ROI crop"):
        spot_colour([(50, 50)], crop, (0, 0))


def _frame(symbols, seed=0, gain=(1.0, 1.0, 1.0)):
    rng = np.random.default_rng(seed)
    feats = []
    for i, s in enumerate(symbols):
        rim = tuple(np.clip(np.asarray(RIM_BGR[s], float) * np.asarray(gain) * (0.8 + 0.2 * rng.random()), 0, 255))
        feats.append(_spot_features(s, seed=seed * 100 + i, rim=rim).features)
    return np.array(feats)


@pytest.mark.parametrize("seed", range(5))
def test_four_colour_frame_is_classified(seed):
    symbols = np.random.default_rng(seed).integers(0, 4, 19)
    symbols[:4] = [0, 1, 2, 3]
    labels = classify_colours(_frame(symbols, seed))
    assert labels.symbols.tolist() == symbols.tolist()
    assert labels.confidence.min() > 0.5
    assert labels.colours_present == (0, 1, 2, 3)


def test_code_lacking_colours_decodes_where_the_papers_four_clusters_fail():
    symbols = np.array([0, 1, 2, 1, 0, 0, 2, 2, 1, 0, 1, 2, 0, 1, 1, 2, 0, 2, 1])  # no blue
    feats = _frame(symbols, seed=3)
    ours = classify_colours(feats)
    assert ours.symbols.tolist() == symbols.tolist()
    assert 3 not in ours.colours_present
    paper = classify_colours(feats, ClassifyConfig(mode="paper"))
    assert 3 in paper.symbols.tolist(), "the paper's one-cluster-per-colour rule invents a blue"
    two = np.array([0, 1] * 9 + [0])
    assert classify_colours(_frame(two, seed=4)).symbols.tolist() == two.tolist()
    single = np.zeros(19, int)
    labels = classify_colours(_frame(single, seed=5))
    assert labels.symbols.tolist() == single.tolist() and labels.colours_present == (0,)


def test_white_balance_drift_between_frames_is_absorbed():
    symbols = np.random.default_rng(9).integers(0, 4, 19)
    symbols[:4] = [0, 1, 2, 3]
    warm = classify_colours(_frame(symbols, seed=9, gain=(0.92, 1.0, 1.08)))  # BGR gains: less blue, more red (the simulator drifts up to 8 %)
    assert warm.symbols.tolist() == symbols.tolist()


def test_an_ambiguous_spot_gets_a_low_confidence():
    symbols = np.random.default_rng(2).integers(0, 4, 19)
    symbols[:4] = [0, 1, 2, 3]
    feats = _frame(symbols, seed=2)
    green, blue = np.flatnonzero(symbols == 2)[0], np.flatnonzero(symbols == 3)[0]
    feats[7] = (feats[green] + feats[blue]) / 2  # halfway between a green and a blue LED
    labels = classify_colours(feats)
    assert labels.confidence[7] < 0.95
    assert np.delete(labels.confidence, 7).min() > 0.99


def test_bad_feature_shape_is_refused():
    with pytest.raises(ValueError, match="features must be"):
        classify_colours(np.zeros((3, 4)))


def test_row_ends_point_out_of_the_array():
    spacing = 10.0
    arms = [np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0])]
    nodes = np.array([[0.0, 0.0]] + [a * spacing * k for a in arms for k in (1, 2, 3)]) + 100.0
    ends = row_end_directions(nodes, spacing)
    for i, d in enumerate(ends):
        if i in (3, 6, 9, 12):  # the third node of each arm
            assert d is not None and np.allclose(d, arms[(i - 3) // 3], atol=1e-9)
        else:
            assert d is None


def test_a_row_end_is_read_from_its_inner_half():
    """A red navigation light just beyond a white arm-end LED, merged with its spot, tints only the outer half."""
    crop = np.full((40, 40, 3), 60, np.uint8)
    ys, xs = np.mgrid[0:40, 0:40]
    white = 230 * np.exp(-((xs - 20.0) ** 2 + (ys - 20.0) ** 2) / (2 * 1.5**2))
    red = 230 * np.exp(-((xs - 23.0) ** 2 + (ys - 20.0) ** 2) / (2 * 1.5**2))
    crop = np.clip(crop + white[..., None] + red[..., None] * np.array([0.05, 0.1, 1.0]), 0, 255).astype(np.uint8)
    config = FeatureConfig()
    tinted = spot_colour(node_pixels(crop, (0, 0), (20.0, 20.0), 10.0, config), crop, (0, 0), config)
    inner = node_pixels(crop, (0, 0), (20.0, 20.0), 10.0, config, outward=np.array([1.0, 0.0]))
    assert inner[:, 0].max() <= 20
    clean = spot_colour(inner, crop, (0, 0), config)
    assert tinted.features[CHROMA][0] > 0.4 > clean.features[CHROMA][0]


def test_a_washed_out_rim_with_single_emitter_light_is_coloured():
    """A far green LED's rim can look as white as a white LED's; the light its whole spot adds cannot."""
    symbols = np.random.default_rng(4).integers(0, 4, 19)
    symbols[:4] = [0, 1, 2, 3]
    feats = _frame(symbols, seed=4)
    green = int(np.flatnonzero(symbols == 2)[-1])
    white = int(np.flatnonzero(symbols == 0)[0])
    feats[green, CHROMA] = feats[white, CHROMA] + np.array([-0.034, 0.044, -0.01])  # rim nearly white (seed 100 frame 5)
    feats[green, SPOT_CHROMA] = (0.2, 0.55, 0.25)  # but one emitter's light (with crosstalk) over the whole spot
    assert classify_colours(feats).symbols[green] == 2
    assert classify_colours(feats, ClassifyConfig(coloured_whiteness=0.0)).symbols[green] == 0


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    pairs = set(zip(a.tolist(), b.tolist(), strict=True))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


def _inertia(x: np.ndarray, labels: np.ndarray) -> float:
    return float(sum(((x[labels == c] - x[labels == c].mean(axis=0)) ** 2).sum() for c in np.unique(labels)))


def test_own_kmeans_equals_scikit_learn_on_frame_sized_problems():
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    from services.colour.classify import kmeans

    rng = np.random.default_rng(40)
    centres = np.array([[0.0, 0.0], [0.87, 0.5], [-0.87, 0.5], [0.0, -1.0]])
    ratios = []
    for trial in range(40):
        n = int(rng.integers(19, 31))
        clustered = trial % 2 == 1
        if clustered:  # four colours in the hue plane, with spread
            x = centres[rng.integers(0, 4, n)] + rng.normal(0, rng.uniform(0.03, 0.2), (n, 2))
        else:  # no structure at all: many local optima
            x = rng.uniform(-1, 1, (n, 2))
        ours = kmeans(x, 4, n_init=10, seed=0)
        with threadpool_limits(1):  # sklearn's OpenMP threads only wait on each other at this size
            theirs = KMeans(n_clusters=4, n_init=10, random_state=0).fit(x).labels_
        assert kmeans(x, 4, n_init=10, seed=0).tolist() == ours.tolist(), "deterministic"
        if clustered:
            assert _same_partition(ours, theirs)
        else:
            ratios.append(_inertia(x, ours) / _inertia(x, theirs))
    ratios = np.array(ratios)
    assert np.mean(ratios <= 1 + 1e-9) >= 0.75 and ratios.max() < 1.1


def test_all_nodes_at_once_equal_one_node_at_a_time():
    """node_features (the chain's) gives the descriptors of node_pixels + spot_colour per node, crop edges,
    neighbouring spots, saturated cores, row ends and glints included."""
    from services.colour.features import node_features

    rng = np.random.default_rng(11)
    for trial in range(6):
        crop = rng.integers(20, 90, (90, 120, 3)).astype(np.uint8)
        spacing = float(rng.uniform(5.0, 14.0))
        nodes = np.array([[x, y] for x in np.arange(6.5, 112.0, spacing) for y in (6.5, 45.0, 83.0)])
        nodes = nodes[: 6 + trial] + rng.uniform(-0.5, 0.5, (6 + trial, 2))
        for (x, y), sym in zip(nodes, rng.integers(0, 4, len(nodes)), strict=True):
            render_spot(crop, x, y, RIM_BGR[int(sym)], radius=0.35 * spacing, core=0.15 * spacing, rng=rng)
        glints = np.vstack([rng.uniform((0, 0), (120, 90), (3, 2)), nodes[1] + (0.3 * spacing, 0.1)])
        spots = np.vstack([nodes, glints]) + (500.0, 300.0)
        ends = [None] * len(nodes)
        ends[0], ends[-1] = np.array([-1.0, 0.0]), np.array([0.6, 0.8])
        config = FeatureConfig()
        together = node_features(crop, (500, 300), nodes + (500.0, 300.0), spacing, config, spots, ends)
        for i, p in enumerate(spots[: len(nodes)]):
            others = np.delete(spots, i, axis=0)
            pixels = node_pixels(crop, (500, 300), tuple(p), spacing, config, others, ends[i])
            alone = spot_colour(pixels, crop, (500, 300), config).features
            np.testing.assert_allclose(together[i], alone, rtol=1e-12, atol=1e-12)


def test_a_white_reading_that_leans_to_a_colour_and_is_saturated_is_doubtful():
    """A far green LED washed out to nearly white keeps a green lean and saturated rim pixels; the frame's white
    LEDs show neither, so its white reading gets a confidence below the decoder's threshold."""
    symbols = np.random.default_rng(3).integers(0, 4, 19)
    symbols[:4] = [0, 1, 2, 3]
    symbols[4:8] = 0
    feats = _frame(symbols, seed=3)
    white = classify_colours(feats)
    whites = np.flatnonzero(symbols == 0)
    green = int(np.flatnonzero(symbols == 2)[0])
    washed = feats.copy()
    washed[green, CHROMA] = 0.9 * feats[whites, CHROMA].mean(axis=0) + 0.1 * feats[green, CHROMA]
    washed[green, SPOT_CHROMA] = 0.9 * feats[whites, SPOT_CHROMA].mean(axis=0) + 0.1 * feats[green, SPOT_CHROMA]
    washed[green, SATURATION] = feats[whites, SATURATION].max() + 0.15
    labels = classify_colours(washed)
    assert labels.symbols[green] == 0 and labels.confidence[green] <= 0.5
    plain = washed.copy()
    plain[green, SATURATION] = np.median(feats[whites, SATURATION])  # saturated like the whites: no doubt
    assert classify_colours(plain).confidence[green] > 0.8
    assert white.symbols.tolist() == symbols.tolist()


def test_light_streak_measures_motion_blur_against_the_led_spacing():
    rng = np.random.default_rng(3)
    spacing = 8.0
    crop = np.clip(rng.normal(60, 6, (80, 120, 3)), 0, 255).astype(np.uint8)
    nodes = np.array([(30.0 + spacing * i, 40.0 + 0.5 * spacing * (i % 2)) for i in range(8)])
    for x, y in nodes:
        render_spot(crop, x, y, RIM_BGR[2], radius=3.0, core=1.5, rng=rng)
    crop = cv2.GaussianBlur(crop, (0, 0), 1.0)
    sharp = light_streak(crop, (0, 0), nodes, spacing)
    for angle in (0.0, 60.0, 135.0):
        kernel = np.zeros((15, 15), np.float32)
        c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
        for t in np.linspace(-6, 6, 49):
            kernel[int(round(7 + t * s)), int(round(7 + t * c))] = 1.0
        blurred = cv2.filter2D(crop, -1, kernel / kernel.sum())
        assert light_streak(blurred, (0, 0), nodes, spacing) > 0.25 > 0.1 > sharp, angle


def test_a_green_in_the_white_cluster_whose_own_hue_is_green_reads_green():
    """A far green LED washed out just enough for K-Means to put it with the white LEDs, while its own colour still
    lies outside the white radius along the green hue, is read green (with a low confidence, its cluster disagreeing)."""
    symbols = np.random.default_rng(3).integers(0, 4, 19)
    symbols[:4] = [0, 1, 2, 3]
    symbols[4:8] = 0
    feats = _frame(symbols, seed=3)
    whites = np.flatnonzero(symbols == 0)
    green = int(np.flatnonzero(symbols == 2)[0])
    for cols in (CHROMA, SPOT_CHROMA):
        feats[green, cols] = 0.85 * feats[whites, cols].mean(axis=0) + 0.15 * feats[green, cols]
    labels = classify_colours(feats)
    assert labels.symbols.tolist() == symbols.tolist()
    assert not labels.hue_agrees[green] and labels.confidence[green] < 0.3
    by_cluster = classify_colours(feats, ClassifyConfig(green_from_hue=False))
    assert by_cluster.symbols[green] == 0


def test_washed_out_greens_outnumbering_the_whites_do_not_become_the_white_point():
    """Six far greens whose rims lie 0.08 from the white LEDs' chromaticity (white balance moves a white by 0.05 at
    most): searched for within 0.09 of grey they would be the frame's white point, and read white."""
    symbols = np.random.default_rng(5).integers(0, 4, 19)
    symbols[:4] = [0, 1, 2, 3]
    symbols[4:12] = 2
    symbols[14:17] = 1
    feats = _frame(symbols, seed=5)
    whites = np.flatnonzero(symbols == 0)
    for cols in (CHROMA, SPOT_CHROMA):
        white = feats[whites][:, cols].mean(axis=0)
        for i in range(4, 10):
            towards = feats[i, cols] - white
            feats[i, cols] = white + 0.08 * towards / np.linalg.norm(towards)
    assert classify_colours(feats).symbols.tolist() == symbols.tolist()
    assert (classify_colours(feats, ClassifyConfig(white_shift=0.09)).symbols[4:10] == 0).all()
