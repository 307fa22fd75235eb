"""Segmentation of far, steep and washed-out markers: the washed per-pixel table and the unopened half-size level."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.landing_platform import MARKER_CODES
from services.landing.detector import LandingDetector
from services.landing.profile import load_profile
from services.landing.recognize import affine_view
from services.landing.segment import (
    NEUTRAL_CLASS,
    SHEET_BRIGHTER,
    SHEET_MARGIN_MIN,
    WASH_MIN,
    WASHED_PIXEL_MIN,
    SheetCheck,
    ab_lookup_table,
    admissible_colours,
    segment,
    sheet_margin,
    sheet_points,
)
from tests.test_landing_scenes import platform_scene

PROFILE = load_profile("design")


def _colour_grid() -> np.ndarray:
    """Every (a*, b*) of OpenCV's 8-bit Lab, as table indices run."""
    a, b = np.meshgrid(np.arange(256) - 128.0, np.arange(256) - 128.0, indexing="ij")
    return np.column_stack([a.ravel(), b.ravel()])


def test_method_table_is_algorithm_1() -> None:
    """Each colour goes to the marker whose three tests of Algorithm 1 pass with the least Dc / Tl."""
    ab = _colour_grid()
    expected = np.zeros(len(ab), np.uint8)
    neutral = (np.abs(ab) < 12).all(axis=1)
    expected[neutral] = NEUTRAL_CLASS
    best = np.full(len(ab), np.inf)
    for r, m in enumerate(PROFILE.markers):
        da, db = np.abs(ab[:, 0] - m.a), np.abs(ab[:, 1] - m.b)
        dc = np.hypot(da, db)
        ok = (da < m.threshold) & (db < m.threshold) & (dc < m.threshold) & (dc / m.threshold < best)
        expected[ok], best[ok] = r + 1, dc[ok] / m.threshold
    assert np.array_equal(ab_lookup_table(PROFILE), expected)


def test_washed_table_admits_what_the_region_test_admits() -> None:
    """Per pixel, the washed table is ``admissible_colours``'s test of a region with paper around it."""
    ab = _colour_grid()
    dca, dcb, tl, admissible = admissible_colours(ab, np.ones(len(ab)), PROFILE)
    table = ab_lookup_table(PROFILE, WASH_MIN)
    marker = (table >= 1) & (table <= len(MARKER_CODES))
    assert np.array_equal(marker, admissible.any(axis=1))
    nearest = np.argmin(np.where(admissible, np.hypot(dca, dcb) / tl, np.inf), axis=1) + 1
    assert np.array_equal(table[marker], nearest[marker])


def test_washed_colour_keeps_its_marker() -> None:
    """A marker's colour at 40 % of its chroma (blurred into the paper, or under glare) is its own by the washed
    table, while the method gives it another marker (LEB and RE: M; LE: REB) or none (N); grey stays paper."""
    method, washed = ab_lookup_table(PROFILE), ab_lookup_table(PROFILE, WASHED_PIXEL_MIN)

    def index(a: float, b: float) -> int:
        return (int(round(a)) + 128) << 8 | (int(round(b)) + 128)

    for r, m in enumerate(PROFILE.markers):
        k = index(0.4 * m.a, 0.4 * m.b)
        assert washed[k] == r + 1, m.code
        if m.code not in ("REB", "M"):  # the method keeps these two
            assert method[k] != r + 1, m.code
    assert washed[index(0, 0)] == NEUTRAL_CLASS and washed[index(5, -4)] == NEUTRAL_CLASS


def _found(seg, markers: dict[str, tuple[float, float]], squash: float) -> int:
    centroids = np.array([r.centroid for r in seg.regions]).reshape(-1, 2)
    return sum(bool((np.hypot(*(centroids - (x, y * squash)).T) < 3).any()) for x, y in markers.values())


@pytest.mark.parametrize("glare", [0.0, 0.3])
def test_far_steep_view_keeps_its_markers_unopened(glare: float) -> None:
    """A sheet 150 px wide seen at 60 degrees (halved vertically) at the half-size level: its bars and nose are
    2-3 px across. The 3 x 3 opening and the method's discs keep few of the six; the washed table unopened all."""
    squash = 0.5
    img, markers, _ = platform_scene(width=1280, height=972, px_per_mm=0.12, centre=(640, 486), angle_deg=20.0)
    img = cv2.resize(img, (1280, round(972 * squash)), interpolation=cv2.INTER_AREA)
    img = np.clip(img * (1 - glare) + 255 * glare, 0, 255).astype(np.uint8)  # white light added: glare
    method = segment(img, PROFILE, ab_lookup_table(PROFILE), min_area=12, candidates_only=True)
    washed = segment(img, PROFILE, ab_lookup_table(PROFILE, WASHED_PIXEL_MIN), min_area=12, candidates_only=True,
                     opening=False)
    assert _found(method, markers, squash) <= 4
    assert _found(washed, markers, squash) == 6


def test_detector_reads_a_far_steep_glared_sheet_at_half_size() -> None:
    detector = LandingDetector("design")
    img, markers, _ = platform_scene(width=2560, height=3888, px_per_mm=0.24, centre=(1200, 1800), angle_deg=20.0)
    img = cv2.resize(img, (2560, 1944), interpolation=cv2.INTER_AREA)
    img = np.clip(img * 0.7 + 255 * 0.3, 0, 255).astype(np.uint8)
    det = detector.detect(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes())
    assert det.recognized and det.resolution == (1280, 972)
    found = [c for c, hit in det.markers.items() if hit is not None]
    assert len(found) == 6
    for code in found:
        x, y = markers[code]
        assert np.hypot(det.markers[code].centroid_px[0] - x, det.markers[code].centroid_px[1] - y / 2) < 4, code


def test_sheet_margin_keeps_the_papers_luminance_ratio() -> None:
    """25 units over the lightest markers (8-bit L 209) in full light; a fixed share of L* + 16 below that (one
    luminance ratio), never under the floor; never more than 25 over lighter (glared) markers."""
    assert sheet_margin(209.0) == pytest.approx(SHEET_BRIGHTER, abs=0.05)
    assert sheet_margin(250.0) == SHEET_BRIGHTER
    assert sheet_margin(160.0) == pytest.approx(0.1 * (160 + 40.8))
    assert sheet_margin(60.0) == SHEET_MARGIN_MIN
    lightness = np.linspace(0, 255, 256)
    assert (np.diff([sheet_margin(v) for v in lightness]) >= 0).all()


def _shaded(img: np.ndarray, light: float) -> np.ndarray:
    """The scene under ``light`` of the light (sRGB decoded, scaled, encoded): a hard shadow over it."""
    lin = (img / 255.0) ** 2.2 * light
    return np.clip(255 * lin ** (1 / 2.2), 0, 255).astype(np.uint8)


def test_shaded_sheet_is_paper_a_little_over_its_markers() -> None:
    """An eighth of the light (hard shadow): the sheet's paper reads about 8-bit L 106. Small markers blurred into
    it read nearly as light (the dev sets' shaded misses: markers 134, paper 150-160), so the paper stands 20
    over them: paper for the proportional margin, not for 25. Twelve over them (dark ground around dark
    clutter) is no paper, nor is the ground around the markers cut out of the sheet."""
    detector = LandingDetector("design")
    img, markers, _ = platform_scene(px_per_mm=0.8, background=(118, 124, 121))
    img = _shaded(img, 1 / 8)
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2Lab)
    paper_l = float(np.median(lab[:, :, 0][lab[:, :, 0] > 100]))
    assert 100 < paper_l < 112
    view = affine_view(np.array([markers[c] for c in MARKER_CODES]), detector.geometry.centroids)
    check = SheetCheck(img, (0, 0), sheet_points(detector.platform))
    assert check.share(*view, paper_l - 20) > 0.9
    assert sheet_margin(paper_l - 20) < 20 < SHEET_BRIGHTER
    assert check.share(*view, paper_l - 12) < 0.1
    cut = img.copy()
    cut[(lab[:, :, 0] > 100) & (np.abs(lab[:, :, 1].astype(int) - 128) < 10)] = (40, 44, 42)  # shaded asphalt
    assert SheetCheck(cut, (0, 0), sheet_points(detector.platform)).share(*view, paper_l - 20) < 0.05


def _smeared_glared_sheet() -> tuple[bytes, dict[str, tuple[float, float]]]:
    """A far sheet (0.25 px/mm) smeared by 30 px of horizontal motion blur under a quarter of white glare: the
    smear mixes each marker with the paper, several down to a fifth or a quarter of their chroma."""
    img, markers, _ = platform_scene(width=2560, height=1944, px_per_mm=0.25, centre=(1200, 900), angle_deg=20.0)
    streak = np.zeros((30, 30), np.float32)
    streak[15, :] = 1 / 30
    img = np.clip(cv2.filter2D(img, -1, streak) * 0.75 + 255 * 0.25, 0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes(), markers


def test_washed_retry_reads_a_smeared_sheet_the_levels_miss() -> None:
    """No level recognises the smeared sheet; the half-size level read again with colours washed to RETRY_PIXEL_MIN
    does, with the markers where they are."""
    data, markers = _smeared_glared_sheet()
    detector = LandingDetector("design")
    without = LandingDetector("design")
    without.retry_table = without.washed_table  # the retry reads what the half-size level read
    assert not without.detect(data).recognized
    det = detector.detect(data)
    assert det.recognized and det.resolution == (1280, 972) and det.levels_tried == 4
    found = [c for c, hit in det.markers.items() if hit is not None]
    assert len(found) >= 4
    for code in found:
        assert np.hypot(*np.subtract(det.markers[code].centroid_px, markers[code])) < 8, code


def test_washed_retry_runs_only_where_nothing_is_recognised(monkeypatch: pytest.MonkeyPatch) -> None:
    """Images a level recognises never pay for the retry (their results stay those of the levels)."""
    detector = LandingDetector("design")
    calls = []
    retry = detector._washed_retry
    monkeypatch.setattr(detector, "_washed_retry", lambda *args: calls.append(1) or retry(*args))
    img, _, _ = platform_scene(width=2560, height=1944, px_per_mm=0.5, centre=(1200, 900))
    assert detector.detect(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()).recognized
    assert not calls  # recognised on a level: the retry never runs
    assert detector.detect(_smeared_glared_sheet()[0]).recognized and calls == [1]
