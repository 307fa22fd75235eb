"""Landing recogniser: the single-decode JPEG path (stored 4:2:0 planes), windows packed into one mosaic,
clipped paper under a cast, steep-view hypotheses and the small-marker area threshold."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.landing_platform import load_platform
from services.frames.images import jpeg_ycc420_planes
from services.landing.detector import ImageSource, LandingDetector
from services.landing.profile import load_profile
from services.landing.recognize import (
    ANCHOR_CANDIDATES,
    SMALL_MARKER_PX,
    Geometry,
    Identification,
    accepted,
    hypothesis_groups,
    identify,
    recognise,
    score_group,
    small_marker_area_threshold,
)
from services.landing.segment import (
    NEUTRAL_CLASS,
    Pixels,
    Region,
    Ycc420Pixels,
    marker_windows,
    segment,
    segment_lab,
    segment_windows,
)
from tests.test_landing_scenes import platform_scene


@pytest.fixture(scope="module")
def detector() -> LandingDetector:
    return LandingDetector()


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
    assert ok
    return buf.tobytes()


def test_stored_planes_give_the_decoders_pixels() -> None:
    img, _, _ = platform_scene(width=2560, height=1944, px_per_mm=1.0, centre=(1000, 900))
    data = _jpeg(img)
    planes = jpeg_ycc420_planes(data)
    assert planes is not None and planes[0].shape == (1944, 2560) and planes[1].shape == (972, 1280)
    full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    native = Ycc420Pixels(*planes)
    whole = native.bgr_whole()
    assert np.abs(whole.astype(int) - full).max() <= 3
    # a window equals the same box of the whole conversion, at odd offsets too
    for box in ((0, 0, 64, 48), (333, 211, 901, 677), (2401, 1801, 2560, 1944)):
        x0, y0, x1, y1 = box
        assert np.array_equal(native.crop(*box), whole[y0:y1, x0:x1])
    xs, ys = np.array([5, 700, 2559]), np.array([3, 900, 1943])
    assert np.abs(native.at(xs, ys).reshape(-1, 3).astype(int) - full[ys, xs]).max() <= 6
    half = ImageSource(data, reduce=2).working()
    reduced = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
    assert half.shape == reduced.shape and np.abs(half.astype(int) - reduced).mean() < 0.5
    # not 4:2:0, truncated, not a JPEG: no planes (the recogniser decodes as before)
    grey = cv2.imencode(".jpg", img[:, :, 0])[1].tobytes()
    assert jpeg_ycc420_planes(grey) is None and jpeg_ycc420_planes(data[: len(data) // 2]) is None
    assert jpeg_ycc420_planes(b"\xff\xd8 nothing") is None


def test_jpeg_and_array_give_the_same_platform(detector: LandingDetector) -> None:
    img, markers, _ = platform_scene(width=2560, height=1944, px_per_mm=0.35, centre=(1500, 700), angle_deg=-20)
    from_jpeg = detector.detect(_jpeg(img))
    from_array = detector.detect(cv2.imdecode(np.frombuffer(_jpeg(img), np.uint8), cv2.IMREAD_COLOR))
    assert from_jpeg.recognized and from_array.recognized
    for code, (x, y) in markers.items():
        a, b = from_jpeg.markers[code], from_array.markers[code]
        assert a is not None and b is not None and np.hypot(a.centroid_px[0] - x, a.centroid_px[1] - y) < 4.0, code
        assert np.hypot(a.centroid_px[0] - b.centroid_px[0], a.centroid_px[1] - b.centroid_px[1]) < 1.5, code


def test_far_apart_windows_are_labelled_as_one_mosaic(detector: LandingDetector) -> None:
    """Two platforms in opposite corners: the mosaic finds both sets of regions where the whole frame does,
    in frame coordinates, and a window read from the stored planes gives the same regions as from pixels."""
    left, _, _ = platform_scene(width=2560, height=1944, px_per_mm=0.5, centre=(300, 250))
    right, _, _ = platform_scene(width=2560, height=1944, px_per_mm=0.5, centre=(2250, 1700), angle_deg=-70)
    sheet = (np.abs(left.astype(int) - (118, 124, 121)).max(axis=2) > 30)[:, :, None]
    img = np.where(sheet, left, right)
    profile, table = detector.profile, detector.table
    lower = segment(cv2.resize(img, (640, 486), interpolation=cv2.INTER_AREA), profile, table, seeds=True)
    windows = marker_windows(lower.seeds(), (2560, 1944))
    assert windows is not None and len(windows) >= 2
    whole = segment(img, profile, table, cast=lower.cast)
    mosaic = segment_windows(img, windows, profile, table, lower.cast)
    key = lambda seg: sorted((round(r.centroid[0], 2), round(r.centroid[1], 2), r.area, r.bbox) for r in seg.regions)  # noqa: E731
    assert len(whole.regions) >= 12 and key(mosaic) == key(whole)
    planes = jpeg_ycc420_planes(_jpeg(img))
    decoded = cv2.imdecode(np.frombuffer(_jpeg(img), np.uint8), cv2.IMREAD_COLOR)
    from_planes = segment_windows(Ycc420Pixels(*planes), windows, profile, table, lower.cast)
    from_pixels = segment_windows(Pixels(decoded), windows, profile, table, lower.cast)
    assert len(from_planes.regions) == len(from_pixels.regions)
    assert max(np.hypot(a.centroid[0] - b.centroid[0], a.centroid[1] - b.centroid[1])
               for a, b in zip(sorted(from_planes.regions, key=lambda r: r.centroid),
                               sorted(from_pixels.regions, key=lambda r: r.centroid), strict=True)) < 0.5


def test_clipped_white_paper_stays_paper_under_a_cast(detector: LandingDetector) -> None:
    """Taking a magenta-opposite cast off clipped white would move it onto M's disc (4 units from grey)."""
    lab = np.zeros((40, 40, 3), np.uint8)
    lab[:] = (255, 128, 128)  # clipped white, exactly neutral as stored
    lab[:, :20, 0] = 200  # the same colour, not clipped: there the cast comes off
    seg = segment_lab(lab, detector.profile, detector.table, (-8, 5), seeds=True)
    assert seg.classes is not None
    assert (seg.classes[:, 20:] == NEUTRAL_CLASS).all()
    assert (seg.classes[:, :20] == 6).all()  # (8, -5) after the cast: M


def test_small_markers_widen_only_their_area_pairs() -> None:
    profile = load_profile("design")
    big = small_marker_area_threshold(np.full(6, (2 * SMALL_MARKER_PX) ** 2), profile)
    assert np.allclose(big, profile.area_threshold)
    expected = np.full(6, 400.0)
    expected[0] = (SMALL_MARKER_PX / 2) ** 2  # LEB at half the size
    art = small_marker_area_threshold(expected, profile)
    assert np.allclose(art[:5], 2 * profile.area_threshold) and np.allclose(art[5:], profile.area_threshold)


def test_a_steep_view_is_found_among_strays_by_its_affine_hypothesis() -> None:
    """The sheet seen at about 66 deg (squashed to 0.4 across its eyes' line, turned), with a better-coloured
    stray of every marker nearby: a similarity from any anchor pair mispredicts the markers across the tilt,
    the loose group's affine view puts all six in place."""
    profile = load_profile("design")
    platform = load_platform()
    geometry = Geometry(platform.centroids_mm() * [1.0, -1.0], platform.areas_mm2(), platform.unit_a_mm)
    turn = np.radians(25.0)
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    view = rot @ np.diag([1.6, 0.64])
    cents = geometry.centroids @ view.T + [900.0, 600.0]
    areas = geometry.areas * float(np.linalg.det(view))

    def region(r: int, centroid: np.ndarray, area: float, shift_ab: float = 0.0) -> Region:
        m = profile.markers[r]
        return Region(area=float(area), centroid=(float(centroid[0]), float(centroid[1])), orientation_deg=0.0,
                      bbox=(0, 0, 1, 1), mean_a=m.a + shift_ab, mean_b=m.b, hu=np.asarray(m.hu), paper=0.9)

    true = [region(r, cents[r], areas[r], shift_ab=4.0) for r in range(6)]
    strays = [region(r, cents[r] + [700.0 + 90.0 * r, 500.0 * (-1) ** r], areas[r]) for r in range(6)]
    regions = true + strays
    ident = identify(regions, profile)
    assert all(ident.candidates[r][0] == 6 + r for r in range(6))  # the strays win on colour
    groups = hypothesis_groups(ident, regions, geometry.centroids, geometry.areas, geometry.unit)
    assert {r: r for r in range(6)} in groups
    assert isinstance(ident, Identification)


def test_three_markers_with_interchangeable_colours_are_no_platform() -> None:
    """LE and REB admit each other's colour: with N they are two colours' worth of evidence, not three."""
    profile = load_profile("design")
    platform = load_platform()
    geometry = Geometry(platform.centroids_mm() * [1.0, -1.0], platform.areas_mm2(), platform.unit_a_mm)
    cents = geometry.centroids * 0.5 + [400.0, 300.0]
    areas = geometry.areas * 0.25

    def region(r: int) -> Region:
        m = profile.markers[r]
        return Region(area=float(areas[r]), centroid=(float(cents[r, 0]), float(cents[r, 1])), orientation_deg=0.0,
                      bbox=(0, 0, 1, 1), mean_a=m.a, mean_b=m.b, hu=np.asarray(m.hu), paper=0.9)

    regions = [region(r) for r in range(6)]
    le, reb, n, leb = 1, 2, 4, 0
    assert score_group({le: le, reb: reb, n: n}, regions, profile, geometry).p_b == 0.0
    assert score_group({leb: leb, le: le, n: n}, regions, profile, geometry).score == pytest.approx(0.5)


def test_three_paper_surrounded_markers_of_the_magenta_family_are_found_behind_clutter() -> None:
    """A far view keeps LEB, RE and M (the magenta family, which the anchor pairs leave out), in paper, behind
    seven better-coloured strays of every marker on the ground: the anchors by D are all strays, and only the
    paper seeds over every marker pair form the platform's three."""
    profile = load_profile("design")
    platform = load_platform()
    geometry = Geometry(platform.centroids_mm() * [1.0, -1.0], platform.areas_mm2(), platform.unit_a_mm)
    cents = geometry.centroids * 0.1 + [400.0, 300.0]
    areas = geometry.areas * 0.01

    def region(r: int, centroid: np.ndarray, paper: float, shift_ab: float = 0.0) -> Region:
        m = profile.markers[r]
        return Region(area=float(areas[r]), centroid=(float(centroid[0]), float(centroid[1])), orientation_deg=0.0,
                      bbox=(0, 0, 1, 1), mean_a=m.a + shift_ab, mean_b=m.b, hu=np.asarray(m.hu), paper=paper)

    rng = np.random.default_rng(5)
    true = {r: region(r, cents[r], 1.0, shift_ab=5.0) for r in (0, 3, 5)}
    strays = [region(r, rng.uniform([800.0, 600.0], [1800.0, 1400.0]), 0.8) for r in range(6) for _ in range(7)]
    regions = strays + list(true.values())
    want = {r: len(strays) + k for k, r in enumerate(true)}
    ident = identify(regions, profile)
    assert all(want[r] not in ident.any_label(r)[:ANCHOR_CANDIDATES] for r in want)
    first = hypothesis_groups(ident, regions, geometry.centroids, geometry.areas, geometry.unit)
    assert not any(all(g.get(r) == i for r, i in want.items()) for g in first)
    group, score, _ = recognise(regions, profile, geometry)
    assert group == want and accepted(score, profile)
