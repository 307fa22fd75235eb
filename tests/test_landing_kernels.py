"""Landing's compiled loops against plain OpenCV / numpy references: class-pure labels numbered as OpenCV numbers
each class's pieces, the paper ring, region sums and central moments; recognition's relation hit rates and colour tests."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.landing_platform import load_platform
from services.landing import kernels
from services.landing.profile import image_axes, load_profile, relation_values, wrap_deg
from services.landing.segment import (
    MIN_CHROMA,
    MIN_PAPER_SHARE,
    NEUTRAL_CLASS,
    PAPER_BRIGHTER,
    PAPER_CLIPPED,
    WASH_MIN,
    WASH_RADIUS_MIN,
    Pixels,
    SheetCheck,
    Ycc420Pixels,
    _class_pure_labels,
    _merge_boxes,
    admissible_colours,
    bgr_to_lab,
    lab_table,
    paper_counts,
    sheet_margin,
)


def _scene(seed: int, shape: tuple[int, int] = (120, 160)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blobs of several colour classes that touch and overlap (mixed components), with Lab noise."""
    rng = np.random.default_rng(seed)
    classes = np.zeros(shape, np.uint8)
    for _ in range(40):
        c = int(rng.integers(1, 7))
        x, y = int(rng.integers(0, shape[1])), int(rng.integers(0, shape[0]))
        if rng.random() < 0.5:
            cv2.circle(classes, (x, y), int(rng.integers(2, 14)), c, -1)
        else:
            cv2.rectangle(classes, (x, y), (x + int(rng.integers(1, 25)), y + int(rng.integers(1, 9))), c, -1)
    speckle = rng.random(shape) < 0.03
    classes[speckle] = rng.integers(1, 7, int(speckle.sum()))
    neutral = (classes == 0) & (rng.random(shape) < 0.6)
    classes[neutral] = NEUTRAL_CLASS
    lab = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    mask = ((classes >= 1) & (classes < NEUTRAL_CLASS)).astype(np.uint8)
    return classes, lab, mask


def _reference_split(mask: np.ndarray, classes: np.ndarray, floor: int) -> tuple[np.ndarray, list[int], list[tuple]]:
    """Components of the mask, those holding several classes split into each class's pieces by OpenCV."""
    n, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    ids, boxes = [], []
    _, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    mixed = []
    for i in range(1, n):
        present = np.unique(classes[labels == i])
        if stats[i, cv2.CC_STAT_AREA] < floor:
            continue
        if len(present) == 1:
            ids.append(i)
            boxes.append(tuple(stats[i, :4]))
        else:
            mixed.append((i, present))
    next_id = n
    for i, present in mixed:
        x, y, w, h = stats[i, :4]
        sub = labels[y:y + h, x:x + w]
        own = sub == i
        for c in present:
            m, plabels, pstats, _ = cv2.connectedComponentsWithStats((own & (classes[y:y + h, x:x + w] == c)).view(np.uint8),
                                                                     connectivity=8, ltype=cv2.CV_32S)
            sel = plabels > 0
            sub[sel] = plabels[sel] + next_id - 1
            for k in range(1, m):
                if pstats[k, cv2.CC_STAT_AREA] >= floor:
                    ids.append(next_id + k - 1)
                    boxes.append((pstats[k, 0] + x, pstats[k, 1] + y, pstats[k, 2], pstats[k, 3]))
            next_id += m - 1
    return labels, ids, boxes


@pytest.mark.parametrize("seed", range(6))
def test_class_pure_labels_number_pieces_as_opencv(seed: int) -> None:
    classes, lab, mask = _scene(seed)
    floor = 1 + seed % 3 * 4
    ref_labels, ref_ids, ref_boxes = _reference_split(mask, classes, floor)
    got = _class_pure_labels(mask, classes, lab, floor)
    assert np.array_equal(got.image, ref_labels)
    assert got.ids.tolist() == ref_ids
    assert [tuple(b) for b in got.boxes.tolist()] == [tuple(int(v) for v in b) for b in ref_boxes]
    ys, xs = np.nonzero(got.image)
    rid = got.image[ys, xs]
    n = got.n
    assert np.array_equal(got.area, np.bincount(rid, minlength=n)[got.ids])
    for col, values in enumerate((xs, ys, lab[ys, xs, 0], lab[ys, xs, 1], lab[ys, xs, 2])):
        assert np.array_equal(got.sums[:, col], np.bincount(rid, values.astype(float), n)[got.ids])


def test_paper_ring_counts_match_a_dilation() -> None:
    classes, lab, mask = _scene(11)
    _, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    mean_l = np.random.default_rng(3).uniform(0, 255, int(labels.max()) + 1)
    paper, ring = paper_counts(labels, mask, lab, classes, mean_l)
    near = cv2.dilate(labels.astype(np.float32), np.ones((5, 5), np.uint8))
    where = (near > 0) & (mask == 0)
    owner = near[where].astype(np.int64)
    light = lab[:, :, 0][where]
    is_paper = (classes[where] == NEUTRAL_CLASS) & ((light > mean_l[owner] + PAPER_BRIGHTER) | (light >= PAPER_CLIPPED))
    assert np.array_equal(ring, np.bincount(owner, minlength=len(mean_l)))
    assert np.array_equal(paper, np.bincount(owner, is_paper, minlength=len(mean_l)))


def test_paper_ring_counts_in_boxes_are_the_dilations() -> None:
    classes, lab, mask = _scene(12)
    n, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    _, box, _ = kernels.label_stats(labels, classes, lab, n)
    mean_l = np.random.default_rng(4).uniform(0, 255, n)
    paper, ring = paper_counts(labels, mask, lab, classes, mean_l)
    ids = np.flatnonzero(np.random.default_rng(5).random(n) < 0.5)
    ids = ids[ids > 0]
    got_paper, got_ring = kernels.ring_counts_in_boxes(labels, ids, box[ids], 2, mask, lab, classes, mean_l,
                                                       NEUTRAL_CLASS, float(PAPER_BRIGHTER), PAPER_CLIPPED)
    assert np.array_equal(got_ring[ids], ring[ids]) and np.array_equal(got_paper[ids], paper[ids])
    assert ring[ids].sum() > 100


def test_central_moments_are_opencvs() -> None:
    classes, lab, mask = _scene(5)
    got = _class_pure_labels(mask, classes, lab, 30)
    n = got.n
    wanted = np.zeros(n, bool)
    wanted[got.ids] = True
    area = np.bincount(got.image.ravel(), minlength=n).astype(float)
    boxes = got.boxes.copy()
    boxes[:, 2:] += boxes[:, :2]
    out = kernels.central_moments(got.image, wanted, np.arange(n), got.ids, boxes, np.maximum(area, 1))
    for i in got.ids[:10]:
        m = cv2.moments((got.image == i).view(np.uint8), binaryImage=True)
        assert out[i, 0] == pytest.approx(m["m10"] / m["m00"])
        assert out[i, 2:].tolist() == pytest.approx([m[k] for k in ("mu20", "mu11", "mu02", "mu30", "mu21", "mu12", "mu03")],
                                                    rel=1e-9, abs=1e-6)
    # a few regions are read box by box, many over the whole image: the same sums in the same order
    few = kernels.central_moments(got.image, wanted, np.arange(n), got.ids[:3], boxes[:3], np.maximum(area, 1))
    assert np.array_equal(few[got.ids[:3]], out[got.ids[:3]])


@pytest.mark.parametrize("shape", [(64, 96), (68, 92), (66, 90), (63, 95)])
def test_half_size_bgr_from_planes_is_opencvs(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(7)
    h, w = shape
    y = rng.integers(0, 256, shape, dtype=np.uint8)
    cb, cr = (rng.integers(0, 256, (-(-h // 2), -(-w // 2)), dtype=np.uint8) for _ in range(2))
    half = cv2.resize(y, cb.shape[::-1], interpolation=cv2.INTER_AREA)
    expected = cv2.cvtColor(cv2.merge([half, cr, cb]), cv2.COLOR_YCrCb2BGR)
    got, quarter = Ycc420Pixels(y, cb, cr).bgr_half()
    assert np.array_equal(got, expected)
    if quarter is not None:
        assert np.array_equal(quarter, cv2.resize(expected, (w // 4, h // 4), interpolation=cv2.INTER_AREA))


def test_lab_table_is_opencvs_conversion() -> None:
    """Every colour's Lab from the table is OpenCV's, and lookups into windows of a mosaic equal the conversion."""
    table = lab_table()
    every = np.arange(1 << 24, dtype=np.uint32)
    colours = np.stack([every >> 16, (every >> 8) & 255, every & 255], axis=1).astype(np.uint8)
    rng = np.random.default_rng(3)
    shuffled = rng.permutation(1 << 24)[: 1 << 20]  # another layout and order than the table was built in
    assert np.array_equal(table[shuffled], cv2.cvtColor(colours[shuffled].reshape(512, 2048, 3), cv2.COLOR_BGR2Lab).reshape(-1, 3))
    image = rng.integers(0, 256, (61, 83, 3), dtype=np.uint8)
    assert np.array_equal(bgr_to_lab(image), cv2.cvtColor(image, cv2.COLOR_BGR2Lab))
    mosaic = np.zeros((70, 90, 3), np.uint8)
    bgr_to_lab(image[5:40, 7:50], mosaic[3:38, 20:63])
    assert np.array_equal(mosaic[3:38, 20:63], cv2.cvtColor(np.ascontiguousarray(image[5:40, 7:50]), cv2.COLOR_BGR2Lab))
    assert not mosaic[:3].any() and not mosaic[:, :20].any()


def _reference_share(bgr: np.ndarray, cast: tuple[int, int], points: np.ndarray, lin: np.ndarray, shift: np.ndarray,
                     lightness: float) -> float | None:
    h, w = bgr.shape[:2]
    px = np.rint(points @ lin.T + shift).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    if inside.sum() < 8:
        return None
    lab = cv2.cvtColor(bgr[px[inside, 1], px[inside, 0]].reshape(-1, 1, 3), cv2.COLOR_BGR2Lab).reshape(-1, 3).astype(np.int16)
    paper = ((np.abs(lab[:, 1] - 128 - cast[0]) < 12) & (np.abs(lab[:, 2] - 128 - cast[1]) < 12)
             & ((lab[:, 0] > lightness + sheet_margin(lightness)) | (lab[:, 0] >= PAPER_CLIPPED)))
    return float(paper.mean())


@pytest.mark.parametrize("seed", range(6))
def test_sheet_share_is_the_numpy_form(seed: int) -> None:
    rng = np.random.default_rng(seed)
    bgr = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    bgr[rng.random((90, 120)) < 0.5] = (235, 238, 240)  # paper-like
    points = rng.uniform(-60, 60, (80, 2))
    lin, shift = rng.uniform(-1.5, 1.5, (2, 2)), rng.uniform(0, 100, 2)
    cast, lightness = (int(rng.integers(-5, 6)), int(rng.integers(-5, 6))), float(rng.uniform(100, 220))
    y = rng.integers(0, 256, (90, 120), dtype=np.uint8)
    cb, cr = (rng.integers(0, 256, (45, 60), dtype=np.uint8) for _ in range(2))
    planes = Ycc420Pixels(y, cb, cr)
    for pixels, image in ((Pixels(bgr), bgr), (planes, planes.bgr_whole())):
        got = SheetCheck(pixels, cast, points).share(lin, shift, lightness)
        assert got == _reference_share(image, cast, points, lin, shift, lightness)


def _painted_merge(boxes: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The boxes of OpenCV's 4-connected components of the painted boxes, until that changes nothing."""
    canvas = np.zeros(shape, np.uint8)
    while len(boxes) > 1:
        canvas[:] = 0
        for x0, y0, x1, y1 in boxes:
            canvas[y0:y1, x0:x1] = 1
        _, _, stats, _ = cv2.connectedComponentsWithStats(canvas, connectivity=4, ltype=cv2.CV_32S)
        merged = stats[1:, :4].astype(np.int64)
        merged[:, 2:] += merged[:, :2]
        if len(merged) == len(boxes):
            return merged
        boxes = merged
    return boxes


@pytest.mark.parametrize("seed", range(40))
def test_window_boxes_merge_as_their_painting(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = (40, 50)
    k = int(rng.integers(1, 30))
    corner = np.column_stack([rng.integers(0, shape[1] - 1, k), rng.integers(0, shape[0] - 1, k)])
    size = rng.integers(1, 9, (k, 2))
    boxes = np.column_stack([corner, np.minimum(corner + size, (shape[1], shape[0]))]).astype(np.int64)
    assert np.array_equal(_merge_boxes(boxes, shape), _painted_merge(boxes, shape))


def _reference_hit_rate(cents: np.ndarray, areas: np.ndarray, profile, dt: float, agt: float, art: np.ndarray):
    """P(B)'s hit rate the numpy way: ``relation_values`` against the profile's tables."""
    area_obs, dist_obs, ang_obs = relation_values(cents, areas)
    area_ok = np.abs(area_obs - np.array(profile.area_ratio)) <= np.array(profile.area_ratio) * art
    dist_ok = np.abs(dist_obs - np.array(profile.distance_ratio)) <= np.array(profile.distance_ratio) * dt
    ang_ok = np.abs(wrap_deg(ang_obs - np.array(profile.angle_deg))) <= agt
    pos = [~np.isnan(v) for v in (area_obs, dist_obs, ang_obs)]
    rates = [ok[p].mean() for ok, p in zip((area_ok, dist_ok, ang_ok), pos, strict=True) if p.any()]
    return (float(np.mean(rates)) if rates else 0.0, [int(ok.sum()) for ok in (area_ok, dist_ok, ang_ok)],
            [int(p.sum()) for p in pos])


@pytest.mark.parametrize("seed", range(4))
def test_relation_hits_are_numpys(seed: int) -> None:
    profile = load_profile()
    rng = np.random.default_rng(seed)
    design = image_axes(load_platform().centroids_mm())
    for trial in range(300):
        # the design seen through a random affine view with centroid noise, or scattered points
        lin = rng.normal(0, 1, (2, 2)) + np.eye(2) * 2
        cents = design @ lin.T + rng.normal(0, 5 if trial % 2 else 60, (6, 2))
        if trial % 5 == 0:
            cents = np.round(cents / 40) * 40  # coincident centroids: zero distances, 0 / 0 ratios
        areas = rng.uniform(20, 3000, 6)
        missing = rng.random(6) < 0.4
        cents[missing], areas[missing] = np.nan, np.nan
        art = rng.uniform(0.3, 2.0, 15)
        dt, agt = (0.2, 12.0) if trial % 3 else (0.55, 40.0)
        rate, ok, read = kernels.relation_hits(cents, areas, *kernels.relation_tables(profile), art, dt, agt)
        assert (rate, ok.tolist(), read.tolist()) == _reference_hit_rate(cents, areas, profile, dt, agt, art)


def test_signed_degrees_is_pythons_modulo() -> None:
    """The relation angles' wrap without the float modulo: the same bits as ``(x + 180) % 360 - 180`` at the
    boundaries, across [-360, 360] (differences of two atan2 angles) and beyond (the modulo's fallback)."""
    rng = np.random.default_rng(0)
    edges = [0.0, -0.0, 180.0, -180.0, 360.0, -360.0, 540.0, -540.0, 720.0, 179.99999999999997, -180.00000000000003,
             539.9999999999999, -359.99999999999994, 1e-300, -1e-300, 1e300, -1e300, np.inf, -np.inf, np.nan]
    values = np.concatenate([edges, rng.uniform(-360, 360, 20000), rng.uniform(-5000, 5000, 2000),
                             np.nextafter(np.array([180.0, -180.0, 540.0, -540.0]), 0), rng.normal(0, 1e-3, 100)])
    for x in values.tolist():
        got, want = kernels._signed_degrees(x), (x + 180.0) % 360.0 - 180.0
        assert (np.isnan(got) and np.isnan(want)) or (got == want and np.signbit(got) == np.signbit(want)), x


def _reference_colours(ab: np.ndarray, paper: np.ndarray, profile):
    """Eq. 2 against the washed-out targets the numpy way."""
    targets = np.array([(m.a, m.b) for m in profile.markers])
    radii = np.array([m.threshold for m in profile.markers])
    k = np.clip(ab @ targets.T / (targets ** 2).sum(1), WASH_MIN, 1.0)
    target, tl = k[:, :, None] * targets[None], radii[None] * np.maximum(k, WASH_RADIUS_MIN)
    dca, dcb = np.abs(ab[:, None, 0] - target[:, :, 0]), np.abs(ab[:, None, 1] - target[:, :, 1])
    chromatic = np.hypot(ab[:, 0], ab[:, 1]) >= MIN_CHROMA
    admissible = (dca < tl) & (dcb < tl) & (np.hypot(dca, dcb) < tl) & ((paper >= MIN_PAPER_SHARE) & chromatic)[:, None]
    return dca, dcb, tl, admissible


def test_admissible_colours_are_numpys() -> None:
    profile = load_profile()
    rng = np.random.default_rng(9)
    for n in (0, 1, 2, 5, 40, 400):
        ab = rng.normal(0, 40, (n, 2))
        ab[: n // 2] = np.round(ab[: n // 2])
        paper = rng.random(n)
        for got, expected in zip(admissible_colours(ab, paper, profile), _reference_colours(ab, paper, profile), strict=True):
            assert got.dtype == expected.dtype and np.array_equal(got, expected)


def _reference_affine(cents: np.ndarray, design: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    present = ~np.isnan(cents[:, 0])
    if present.sum() < 3:
        return None
    coef, *_ = np.linalg.lstsq(np.column_stack([design[present], np.ones(present.sum())]), cents[present], rcond=None)
    lin, shift = coef[:2].T, coef[2]
    return None if np.linalg.det(lin) <= 1e-6 * float(np.abs(lin).max()) ** 2 else (lin, shift)


def test_affine_fit_is_numpys_lstsq() -> None:
    rng = np.random.default_rng(13)
    design = image_axes(load_platform().centroids_mm())
    fitted = 0
    for trial in range(2000):
        cents = design @ rng.normal(0, 1, (2, 2)).T + rng.normal(0, 300, 2) + rng.normal(0, 3, (6, 2))
        if trial % 5 == 0:
            cents[:, 1] = cents[:, 0] * 0.3  # collinear: degenerate
        if trial % 7 == 0:
            cents[1] = cents[0]
        cents[rng.random(6) < 0.3] = np.nan
        expected = _reference_affine(cents, design)
        fits, coef = kernels.affine_fit(cents, design)
        assert fits == (expected is not None)
        if fits:
            fitted += 1
            assert np.array_equal(coef[:2].T, expected[0]) and np.array_equal(coef[2], expected[1])
    assert fitted > 300


def _reference_fill(group: dict[int, int], cand: list[np.ndarray], cents: np.ndarray, areas: np.ndarray,
                    predicted: np.ndarray, tolerance: float, lo: np.ndarray, hi: np.ndarray) -> dict[int, int]:
    for r in range(6):
        if r in group or not len(cand[r]):
            continue
        c = cand[r]
        dist = np.hypot(*(cents[c] - predicted[r]).T)
        fits = (dist <= tolerance) & (areas[c] >= lo[r]) & (areas[c] <= hi[r])
        if fits.any():
            k = int(c[np.flatnonzero(fits)[np.argmin(dist[fits])]])
            if k not in group.values():
                group[r] = k
    return group


def test_fill_group_is_the_nearest_fitting_candidate() -> None:
    rng = np.random.default_rng(17)
    for _ in range(500):
        n = int(rng.integers(1, 30))
        cents = np.round(rng.uniform(0, 100, (n, 2)))  # ties in distance too
        areas = rng.uniform(10, 200, n)
        cand = [rng.permutation(n)[: int(rng.integers(0, n + 1))] for _ in range(6)]
        predicted = rng.uniform(0, 100, (6, 2))
        lo, hi = rng.uniform(0, 60, 6), rng.uniform(60, 250, 6)
        m = int(rng.integers(0, min(2, n) + 1))  # a seeding pair, or none (an affine view's refill)
        start = dict(zip(rng.permutation(6)[:m].tolist(), rng.permutation(n)[:m].tolist(), strict=True))
        group = np.array([start.get(r, -1) for r in range(6)])
        filled = kernels.fill_group(cents, areas, np.concatenate(cand).astype(np.int64),
                                    np.cumsum([0] + [len(c) for c in cand]), group, predicted, 30.0, lo, hi)
        expected = _reference_fill(dict(start), cand, cents, areas, predicted, 30.0, lo, hi)
        assert {r: int(k) for r, k in enumerate(filled) if k >= 0} == expected
