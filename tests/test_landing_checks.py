"""Landing recogniser checks beyond the published method: washed-out colours, paper around a region, the
rim merge, the group's affine view and the sheet check, the cast's histogram medians."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.landing_platform import MARKER_CODES, load_platform
from services.landing.detector import LandingDetector
from services.landing.profile import image_axes, load_profile
from services.landing.recognize import (
    SURE_SCORE,
    Geometry,
    Score,
    _prune,
    accepted,
    affine_view,
    colour_identities,
    identify,
    marker_cores,
    recognise,
    recover_from_pair,
    recover_markers,
    score_group,
)
from services.landing.segment import (
    MIN_PAPER_SHARE,
    Region,
    SheetCheck,
    ab_lookup_table,
    neutral_cast,
    segment,
    sheet_points,
)
from tests.test_landing_scenes import platform_scene

ASPHALT = (85, 88, 86)


@pytest.fixture(scope="module")
def detector() -> LandingDetector:
    return LandingDetector()


def _region(ab: tuple[float, float], hu, centroid=(100.0, 100.0), area: float = 120.0, paper: float = 1.0) -> Region:
    return Region(area=area, centroid=centroid, orientation_deg=0.0, bbox=(0, 0, 1, 1), mean_a=ab[0], mean_b=ab[1],
                  hu=np.asarray(hu), paper=paper)


def test_washed_out_colours_keep_their_marker() -> None:
    """A marker blurred into the paper or in deep shade keeps its hue at a fraction of its chroma: LE at 45 %
    is nearer REB's target than its own, LEB and RE at 30 % fall inside M's disc, yet each is identified."""
    profile = load_profile("design")
    regions = []
    for code, k in (("LE", 0.45), ("LEB", 0.3), ("RE", 0.3)):
        m = profile.marker(code)
        regions.append(_region((k * m.a, k * m.b), m.hu))
    ident = identify(regions, profile)
    for i, code in enumerate(("LE", "LEB", "RE")):
        assert ident.candidates[MARKER_CODES.index(code)] == [i], code
    # near-neutral (chroma under 8) and off-paper regions are nobody's
    grey = identify([_region((4.0, 3.0), profile.marker("M").hu)], profile)
    assert not any(grey.candidates)
    lost = identify([_region((profile.marker("RE").a, profile.marker("RE").b), profile.marker("RE").hu,
                             paper=MIN_PAPER_SHARE / 2)], profile)
    assert not any(lost.candidates)


def test_markers_have_paper_around_them_clutter_does_not(detector: LandingDetector) -> None:
    img, markers, _ = platform_scene(px_per_mm=1.0, background=ASPHALT, centre=(520, 480))
    leb = load_platform().markers[0].print_srgb[::-1]
    cv2.rectangle(img, (1100, 100), (1160, 122), leb, -1)  # a LEB-coloured object on the ground
    seg = segment(img, detector.profile, detector.table)
    near = {c: min(seg.regions, key=lambda r: np.hypot(r.centroid[0] - x, r.centroid[1] - y)) for c, (x, y) in markers.items()}
    for code, r in near.items():
        assert r.paper >= 0.8, (code, r.paper)
    clutter = min(seg.regions, key=lambda r: np.hypot(r.centroid[0] - 1130, r.centroid[1] - 111))
    assert clutter.paper < MIN_PAPER_SHARE


def test_a_washed_rim_merges_into_its_marker(detector: LandingDetector) -> None:
    """RE's core ringed by a rim of M's colour (the blurred edge) is one region with RE's colour."""
    platform = load_platform()
    img = np.full((200, 200, 3), 255, np.uint8)
    cv2.circle(img, (100, 100), 16, platform.marker("M").print_srgb[::-1], -1)
    cv2.circle(img, (100, 100), 9, platform.marker("RE").print_srgb[::-1], -1)
    seg = segment(img, detector.profile, detector.table, cast_correction=False)
    assert len(seg.regions) == 1
    r = seg.regions[0]
    assert r.area == pytest.approx(np.pi * 16.5 ** 2, rel=0.1)
    assert np.hypot(r.centroid[0] - 100, r.centroid[1] - 100) < 0.5
    assert np.hypot(r.mean_a - 48, r.mean_b - 6) < 8  # RE's ink, not the rim's mix
    assert identify(seg.regions, detector.profile).candidates[MARKER_CODES.index("RE")] == [0]


def test_a_group_needs_a_plausible_view() -> None:
    """Three markers at the design's positions score; mirrored (as no sheet seen from above can be) or with
    areas a hundredth of what their spread implies, they do not."""
    platform = load_platform()
    profile = load_profile("design")
    design = image_axes(platform.centroids_mm())
    geometry = Geometry(design, platform.areas_mm2(), platform.unit_a_mm)
    scale = 0.5  # px per mm

    def group(points: np.ndarray, area_factor: float) -> float:
        codes = (0, 1, 4)  # LEB, LE, N
        regions = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu,
                           centroid=tuple(points[r] * scale + 400), area=area_factor * scale**2 * platform.areas_mm2()[r])
                   for r in codes]
        return score_group(dict(zip(codes, range(3), strict=True)), regions, profile, geometry).score

    assert group(design, 1.0) == pytest.approx(0.5)
    assert group(design * [-1.0, 1.0], 1.0) == 0.0
    assert group(design, 0.01) == 0.0


def test_a_rectified_group_needs_less_relation_evidence() -> None:
    """Four true markers of a far, steep view may keep 78 % of their relations (score 0.52): accepted once their
    affine view has checked them and one of them lies wholly in paper, while the profile's P(B) minimum still
    stops groups read without a view, or whose best-surrounded member has ground around it (four clutter
    specks of a dev negative, 0.82-0.90 paper)."""
    profile = load_profile("design")
    assert profile.min_relation_score > 0.78
    four = {"score": 4 / 6 * 0.78, "p_a": 4 / 6, "p_b": 0.78, "satisfied": (0, 0, 0), "possible": (0, 0, 0)}
    assert accepted(Score(**four, rectified=True, best_paper=1.0), profile)
    assert not accepted(Score(**four, rectified=True, best_paper=0.9), profile)
    assert not accepted(Score(**four, rectified=True), profile)
    assert not accepted(Score(**four, best_paper=1.0), profile)
    assert not accepted(Score(**{**four, "p_b": 0.74, "score": 4 / 6 * 0.74}, rectified=True, best_paper=1.0), profile)
    assert accepted(Score(**{**four, "p_b": 0.9, "score": 0.6}, rectified=True, best_paper=0.9), profile)

    platform = load_platform()
    design = image_axes(platform.centroids_mm())
    geometry = Geometry(design, platform.areas_mm2(), platform.unit_a_mm)
    codes = (0, 1, 2, 4)  # LEB, LE, REB, N
    regions = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu,
                       centroid=tuple(design[r] * 0.5 + 400), area=0.25 * platform.areas_mm2()[r]) for r in codes]
    assert score_group(dict(zip(codes, range(4), strict=True)), regions, profile, geometry).rectified
    assert not score_group(dict(zip(codes[:3], range(3), strict=True)), regions, profile, geometry).rectified


def test_a_group_needs_one_member_in_paper() -> None:
    """Four markers at the design's places score while one of them has paper all round; with ground around every
    one (colour fringes along a dark ground target's edges, a dev negative: 0.27-0.49 paper) they do not. A
    member whose ring could not be read (0.5) leaves the question open."""
    platform = load_platform()
    profile = load_profile("design")
    design = image_axes(platform.centroids_mm())
    geometry = Geometry(design, platform.areas_mm2(), platform.unit_a_mm)
    codes = (0, 1, 2, 4)  # LEB, LE, REB, N

    def score(papers: tuple[float, ...]) -> float:
        regions = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu, paper=p,
                           centroid=tuple(design[r] * 0.5 + 400), area=0.25 * platform.areas_mm2()[r])
                   for r, p in zip(codes, papers, strict=True)]
        return score_group(dict(zip(codes, range(4), strict=True)), regions, profile, geometry).score

    assert score((0.3, 0.4, 0.45, 0.9)) > 0.5
    assert score((0.27, 0.43, 0.43, 0.49)) == 0.0
    assert score((0.5, 0.5, 0.5, 0.5)) > 0.5


def test_a_low_scoring_group_needs_paper_around_most_members() -> None:
    """Under SURE_SCORE, a group whose median member has ground beside it (print-coloured specks on the ground,
    one of them by a white patch) is no platform; a higher score, or half the rings paper, is."""
    profile = load_profile("design")
    four = {"p_a": 4 / 6, "p_b": 5 / 6, "satisfied": (0, 0, 0), "possible": (0, 0, 0), "best_paper": 0.9}
    low = 4 / 6 * 5 / 6
    assert low < SURE_SCORE
    assert not accepted(Score(score=low, **four, median_paper=0.45), profile)
    assert accepted(Score(score=low, **four, median_paper=0.55), profile)
    assert accepted(Score(score=low, **four), profile)  # no ring read
    assert accepted(Score(score=0.65, **{**four, "p_b": 0.975}, median_paper=0.45), profile)


def test_pruning_keeps_an_accepted_group_over_a_higher_unaccepted_one() -> None:
    """A group of five with one stray member (M): its P(B) under the profile's minimum scores 0.56, its four
    true markers, a rectified far view, 0.52 at P(B) 0.78; only the accepted four are a result (the higher
    score alone would keep five)."""
    profile = load_profile("design")

    def scored(group: dict[int, int]) -> Score:
        p_b = 2 / 3 if 5 in group else 0.78
        return Score(score=len(group) / 6 * p_b, p_a=len(group) / 6, p_b=p_b, satisfied=(0, 0, 0),
                     possible=(0, 0, 0), rectified=len(group) > 3, best_paper=1.0)

    def rank(s: Score) -> tuple[bool, float]:
        return accepted(s, profile), s.score

    five = {0: 0, 1: 1, 2: 2, 4: 3, 5: 4}
    group, score = _prune(dict(five), scored, rank)
    assert 5 not in group and accepted(score, profile)
    group, _ = _prune(dict(five), scored, lambda s: (False, s.score))  # the score alone, as the method
    assert group == five


def test_a_group_on_refused_regions_is_not_accepted() -> None:
    """Where the sheet verification refused a group, a level's recognition runs again with its regions refused:
    no group holding three of them (or all, for fewer) is accepted, while groups of other regions are."""
    platform = load_platform()
    profile = load_profile("design")
    design = image_axes(platform.centroids_mm())
    geometry = Geometry(design, platform.areas_mm2(), platform.unit_a_mm)
    codes = (0, 1, 2, 4, 5)
    found = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu,
                     centroid=tuple(design[r] * 0.5 + 400), area=0.25 * platform.areas_mm2()[r]) for r in codes]
    group, score, _ = recognise(list(found), profile, geometry)
    assert accepted(score, profile) and len(group) == 5
    _, score, _ = recognise(list(found), profile, geometry, [frozenset(range(5))])
    assert not accepted(score, profile)
    group, score, _ = recognise(list(found), profile, geometry, [frozenset({0, 1})])
    assert accepted(score, profile) and not {0, 1} <= set(group.values())
    group, score, _ = recognise(list(found), profile, geometry, [frozenset({7, 8, 9})])
    assert accepted(score, profile) and len(group) == 5


def test_a_lost_n_is_looked_for_where_the_view_puts_it() -> None:
    """Five markers without N are two colour identities (LE/REB, LEB/RE/M): they score where N's pixels lie at
    the place their view puts N (a far, steep view loses the thin N to the opening), not where the sheet is
    bare there."""
    platform = load_platform()
    profile = load_profile("design")
    img, markers, _ = platform_scene(px_per_mm=0.8)
    codes = (0, 1, 2, 3, 5)  # all but N
    washed = 0.6  # the small markers' chroma blurred into the paper
    regions = [_region((washed * profile.markers[r].a, washed * profile.markers[r].b), profile.markers[r].hu,
                       centroid=markers[MARKER_CODES[r]], area=0.64 * platform.areas_mm2()[r]) for r in codes]
    group = dict(zip(codes, range(5), strict=True))
    assert colour_identities(group, regions, profile) == 2

    def score(image: np.ndarray) -> float:
        geometry = Geometry(image_axes(platform.centroids_mm()), platform.areas_mm2(), platform.unit_a_mm,
                            sheet=SheetCheck(image, (0, 0), sheet_points(platform)), cores=marker_cores(platform))
        return score_group(group, regions, profile, geometry).score

    assert score(img) > 0.5
    x, y = markers["N"]
    bare = img.copy()
    cv2.circle(bare, (round(x), round(y)), 40, (235, 235, 235), -1)  # the sheet's paper where N was
    assert score(bare) == 0.0


def _geometry(image: np.ndarray) -> Geometry:
    """The design platform's geometry with ``image`` as the level to read (no cast)."""
    platform = load_platform()
    return Geometry(image_axes(platform.centroids_mm()), platform.areas_mm2(), platform.unit_a_mm,
                    sheet=SheetCheck(image, (0, 0), sheet_points(platform)), cores=marker_cores(platform))


def test_markers_the_opening_lost_are_read_from_the_pixels_where_the_view_puts_them() -> None:
    """Three markers found (LE, REB, M: two colour identities); the others are read from the level's pixels
    where the three's view puts them, so N makes the third identity; where the sheet is bare there, nothing."""
    platform = load_platform()
    profile = load_profile("design")
    scale = 0.3
    img, markers, _ = platform_scene(px_per_mm=scale)
    codes = (1, 2, 5)
    found = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu,
                     centroid=markers[MARKER_CODES[r]], area=scale**2 * platform.areas_mm2()[r]) for r in codes]

    def recovered(image: np.ndarray) -> tuple[dict[int, int] | None, list[Region]]:
        regions = list(found)
        return recover_markers(dict(zip(codes, range(3), strict=True)), regions, _geometry(image), profile), regions

    group, regions = recovered(img)
    assert group is not None and 4 in group and len(regions) == len(group)
    n = regions[group[4]]
    assert np.hypot(*(np.array(n.centroid) - markers["N"])) < 0.1 * scale * platform.unit_a_mm
    assert n.paper > 0.7 and n.area > 0.3 * scale**2 * platform.areas_mm2()[4]
    assert colour_identities(group, regions, profile) >= 3
    bare = img.copy()
    x, y = markers["N"]
    cv2.circle(bare, (round(x), round(y)), 12, (235, 235, 235), -1)
    group, regions = recovered(bare)
    assert group is None or 4 not in group


def test_recognise_counts_the_markers_it_read_from_the_pixels() -> None:
    """Three segmented markers completed to six from the pixels: the score says three were recovered (the
    sheet verification then asks such a group for the border in full); four segmented ones need none."""
    platform = load_platform()
    profile = load_profile("design")
    scale = 0.3
    img, markers, _ = platform_scene(px_per_mm=scale)

    def recognised(codes: tuple[int, ...]) -> tuple[dict[int, int], int]:
        found = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu,
                         centroid=markers[MARKER_CODES[r]], area=scale**2 * platform.areas_mm2()[r]) for r in codes]
        group, score, _ = recognise(found, profile, _geometry(img))
        return group, score.recovered

    group, recovered = recognised((1, 2, 5))
    assert len(group) == 6 and recovered == 3
    group, recovered = recognised((0, 1, 4, 5))
    assert len(group) == 4 and recovered == 0


def test_a_pair_is_completed_from_the_pixels_under_its_foreshortened_view() -> None:
    """Only REB and RE found in a steep view (the sheet squashed to half along a direction that is none of its
    axes): no similarity of the pair puts the others where they are, one of the foreshortened views does, and
    the markers read there are the platform's; where the sheet is bare around the pair, nothing."""
    platform = load_platform()
    profile = load_profile("design")
    scale, squash = 0.35, 0.5
    img, markers, _ = platform_scene(px_per_mm=scale, angle_deg=30.0)
    img = cv2.resize(img, (img.shape[1], round(img.shape[0] * squash)), interpolation=cv2.INTER_AREA)
    truth = {c: np.array([x, (y + 0.5) * squash - 0.5]) for c, (x, y) in markers.items()}
    codes = (2, 3)  # REB, RE
    found = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu,
                     centroid=tuple(truth[MARKER_CODES[r]]), area=squash * scale**2 * platform.areas_mm2()[r]) for r in codes]

    def completed(image: np.ndarray) -> tuple[dict[int, int] | None, list[Region]]:
        regions = list(found)
        return recover_from_pair(dict(zip(codes, range(2), strict=True)), regions, _geometry(image), profile), regions

    group, regions = completed(img)
    assert group is not None and len(group) >= 4
    for r, i in group.items():
        assert np.hypot(*(np.array(regions[i].centroid) - truth[MARKER_CODES[r]])) < 0.15 * scale * platform.unit_a_mm
    bare = img.copy()
    ys, xs = np.mgrid[:img.shape[0], :img.shape[1]]
    near_pair = np.min([np.hypot(xs - truth[c][0], ys - truth[c][1]) for c in ("REB", "RE")], axis=0) < 12
    ink = (img.max(axis=2).astype(int) - img.min(axis=2)) > 25
    bare[ink & ~near_pair] = (235, 235, 235)  # the other markers printed over with the sheet's paper
    group, _ = completed(bare)
    assert group is None


def test_specks_of_one_washed_colour_are_one_colour_identity() -> None:
    """Three pinkish specks at nearly one (a*, b*) read as LEB, RE and M (a dev negative of seed 159 that
    scored 0.6 with a blue speck as N) are one identity with N's two, too few; the printed colours are three."""
    profile = load_profile("design")
    hu = profile.markers[0].hu
    specks = [_region(ab, hu, paper=p) for ab, p in (((6, -7), 0.41), ((8, -7), 0.44), ((7, -27), 0.62), ((5, -7), 0.47))]
    group = {0: 0, 3: 1, 4: 2, 5: 3}  # LEB, RE, N, M
    assert colour_identities(group, specks, profile) < 3
    printed = [_region((profile.markers[r].a, profile.markers[r].b), profile.markers[r].hu) for r in group]
    assert colour_identities(dict(zip(group, range(4), strict=True)), printed, profile) >= 3


def test_markers_without_their_sheet_are_no_platform(detector: LandingDetector) -> None:
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT)
    assert detector.detect(img).recognized
    cents = np.array([markers[c] for c in MARKER_CODES])
    view = affine_view(cents, detector.geometry.centroids)
    lightness = 140.0  # about the markers' median 8-bit L
    assert SheetCheck(img, (0, 0), sheet_points(detector.platform)).share(*view, lightness) > 0.95
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2Lab)
    paper = (lab[:, :, 0] > 200) & (np.abs(lab[:, :, 1].astype(int) - 128) < 10) & (np.abs(lab[:, :, 2].astype(int) - 128) < 10)
    img[paper] = ASPHALT  # the six markers cut out and laid on the asphalt
    assert SheetCheck(img, (0, 0), sheet_points(detector.platform)).share(*view, lightness) < 0.05
    assert not detector.detect(img).recognized


def test_neutral_cast_is_the_median_of_grey_pixels() -> None:
    rng = np.random.default_rng(5)
    lab = np.empty((300, 400, 3), np.uint8)
    lab[:, :, 0] = rng.integers(60, 240, (300, 400))
    lab[:, :, 1] = np.clip(rng.normal(128 + 4, 3, (300, 400)), 0, 255)
    lab[:, :, 2] = np.clip(rng.normal(128 - 6, 3, (300, 400)), 0, 255)
    a = lab[:, :, 1].astype(int).ravel() - 128
    b = lab[:, :, 2].astype(int).ravel() - 128
    grey = (np.abs(a) < 12) & (np.abs(b) < 12)
    assert neutral_cast(lab) == (int(np.median(a[grey])), int(np.median(b[grey])))


def test_lookup_table_marks_neutral_colours(detector: LandingDetector) -> None:
    table = ab_lookup_table(detector.profile).reshape(256, 256)
    assert table[128, 128] == 7 and table[128 + 45, 128 - 35] == 1
