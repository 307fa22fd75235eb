"""The sheet verification of a recognised group (services/landing/verify.py): the printed sheet's border and
the markers' cores where the group's view puts them."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from schemas.landing_platform import MARKER_CODES, PlatformError, SheetVerification, load_platform
from services.landing.detector import LandingDetector
from services.landing.profile import image_axes, load_profile
from services.landing.segment import Pixels
from services.landing.verify import PlatformVerifier, Verification, evidence_factor, group_views, project
from tests.test_landing_scenes import platform_scene

ASPHALT = (85, 88, 86)
WHITE_TARP = (238, 240, 238)


@pytest.fixture(scope="module")
def verifier() -> PlatformVerifier:
    return PlatformVerifier(load_platform(), load_profile("design"))


def _centroids(markers: dict[str, tuple[float, float]], codes=MARKER_CODES) -> dict[int, tuple[float, float]]:
    return {MARKER_CODES.index(c): markers[c] for c in codes}


def _on_tarp(img: np.ndarray, markers: dict[str, tuple[float, float]], px_per_mm: float, roof: bool = False,
             colour: tuple[int, int, int] = WHITE_TARP) -> np.ndarray:
    """The scene's markers lying on a white tarp (an ellipse) or a white car roof (a 1.7 x 1.3 m rectangle,
    turned) far larger than the sheet: the paper goes on past the sheet's border, as for print-coloured
    specks or stickers on pale ground."""
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2Lab).astype(int)
    paper = (lab[:, :, 0] > 200) & (np.abs(lab[:, :, 1] - 128) < 10) & (np.abs(lab[:, :, 2] - 128) < 10)
    out = img.copy()
    centre = np.mean([markers[c] for c in MARKER_CODES], axis=0)
    tarp = np.zeros(img.shape[:2], np.uint8)
    if roof:
        corners = cv2.boxPoints(((float(centre[0]), float(centre[1])), (1700 * px_per_mm / 2, 1300 * px_per_mm / 2), 65.0))
        cv2.fillPoly(tarp, [np.round(corners).astype(np.int32)], 1)
    else:
        cv2.ellipse(tarp, (round(centre[0]), round(centre[1])), (round(420 * px_per_mm), round(330 * px_per_mm)), 20, 0, 360, 1, -1)
    out[(tarp > 0) & ~_marker_mask(img)] = colour
    out[paper] = colour
    return out


def _marker_mask(img: np.ndarray) -> np.ndarray:
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2Lab).astype(int)
    return np.hypot(lab[:, :, 1] - 128, lab[:, :, 2] - 128) > 15


def test_the_printed_sheet_verifies(verifier: PlatformVerifier) -> None:
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT)
    v = verifier.verify(_centroids(markers), Pixels(img), (0, 0))
    assert v is not None and v.view == "affine"
    assert v.border > 0.9 and v.cores > 0.9
    assert v.factor == pytest.approx(1.0)
    assert verifier.accepts(v)
    v4 = verifier.verify(_centroids(markers, ("LEB", "LE", "N", "M")), Pixels(img), (0, 0))
    assert v4.factor == pytest.approx(1.0)


def test_a_marker_off_its_place_is_left_out(verifier: PlatformVerifier) -> None:
    """Glare or an occluder cuts a marker's region and moves its centroid: of five or six markers, the view of
    all but that one verifies the sheet."""
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT)
    moved = _centroids(markers)
    x, y = moved[MARKER_CODES.index("REB")]
    moved[MARKER_CODES.index("REB")] = (x + 60.0, y + 25.0)
    v = verifier.verify(moved, Pixels(img), (0, 0))
    assert v.view.endswith("without REB") and verifier.accepts(v)


@pytest.mark.parametrize(("roof", "colour"), [(False, WHITE_TARP), (True, (214, 216, 218))])
def test_specks_on_a_white_tarp_have_no_sheet_border(verifier: PlatformVerifier, roof: bool, colour) -> None:
    """The markers' colours where the design puts them, but on white ground that runs on past the sheet's
    outline (print-coloured clutter on a tarp, stickers on a silver car roof): no border outside."""
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT)
    tarp = _on_tarp(img, markers, 0.8, roof, colour)
    v = verifier.verify(_centroids(markers), Pixels(tarp), (0, 0))
    assert v.cores > 0.9
    assert v.border < 0.1
    assert not verifier.accepts(v)


def test_a_speck_of_the_wrong_shape_misses_its_core(verifier: PlatformVerifier) -> None:
    """Round specks of the markers' colours at the markers' centroids on the sheet: the cores of the long bars
    (LEB, REB, M) and of N's triangle, turned with the sheet, lie mostly off them."""
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT, angle_deg=30.0)
    specks = img.copy()
    specks[_marker_mask(img)] = (255, 255, 255)
    platform = load_platform()
    for m in platform.markers:
        x, y = markers[m.code]
        cv2.circle(specks, (round(x), round(y)), 5, m.print_srgb[::-1], -1)
    v = verifier.verify(_centroids(markers), Pixels(specks), (0, 0))
    good = verifier.verify(_centroids(markers), Pixels(img), (0, 0))
    assert v.cores < 0.6 < good.cores
    assert v.factor < good.factor


def test_points_out_of_view_are_no_evidence(verifier: PlatformVerifier) -> None:
    """A sheet half out of the frame is judged by the points in view; with every point out there is nothing to
    judge and the factor stays 1."""
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT, centre=(1180.0, 480.0))
    v = verifier.verify(_centroids(markers, ("LEB", "LE", "N", "M")), Pixels(img), (0, 0))
    assert v.factor == pytest.approx(1.0)
    far = {r: (x + 5000.0, y) for r, (x, y) in _centroids(markers).items()}
    v = verifier.verify(far, Pixels(img), (0, 0))
    assert (v.border, v.cores) == (None, None) and v.factor == 1.0


def test_a_completed_group_needs_the_border_in_full(verifier: PlatformVerifier) -> None:
    """A group with markers read from the pixels (Score.recovered) passes on the border alone: the recovered
    markers' cores were picked for their colour, so a weak border with good cores is enough only for a group
    whose markers were all segmented."""
    full = verifier.params.border_full
    weak = Verification(border=full - 0.05, cores=0.9, covered=3)
    weak.factor = evidence_factor(weak, verifier.params)
    assert weak.factor >= verifier.params.min_factor
    assert verifier.accepts(weak) and not verifier.accepts(weak, completed=True)
    shown = Verification(border=full, cores=0.9, covered=3)
    assert verifier.accepts(shown, completed=True)
    assert not verifier.accepts(Verification(border=None, cores=1.0), completed=True)


def test_the_factor_is_a_product_of_ramps() -> None:
    p = SheetVerification()
    assert evidence_factor(Verification(border=1.0, cores=1.0), p) == 1.0
    assert evidence_factor(Verification(None, None), p) == 1.0
    assert evidence_factor(Verification(border=0.0, cores=1.0), p) == pytest.approx(p.border_floor)
    half = (p.border_none + p.border_full) / 2
    assert evidence_factor(Verification(border=half, cores=None), p) == pytest.approx((1 + p.border_floor) / 2)
    assert evidence_factor(Verification(border=0.0, cores=0.0), p) == pytest.approx(p.border_floor * p.cores_floor)


def test_group_views_fit_the_markers_and_refuse_a_mirror() -> None:
    platform = load_platform()
    design = image_axes(platform.centroids_mm())
    a = np.array([[0.6, -0.3], [0.25, 0.55]])
    cents = {r: tuple(design[r] @ a.T + [500.0, 400.0]) for r in (0, 1, 4, 5)}
    views = list(group_views(cents, design))
    assert [name for name, _, _ in views] == ["affine", "homography"]  # LEB, LE, N, M: not LE, N, RE on a line
    for _, view, members in views:
        assert members == [0, 1, 4, 5]
        assert np.allclose(project(view, design[[2, 3]]), design[[2, 3]] @ a.T + [500.0, 400.0], atol=1.0)
    collinear = {r: tuple(design[r] @ a.T + [500.0, 400.0]) for r in (0, 1, 3, 4)}
    assert [name for name, _, _ in group_views(collinear, design)] == ["affine"]
    six = {r: tuple(design[r] @ a.T + [500.0, 400.0]) for r in range(6)}
    assert len([name for name, _, _ in group_views(six, design) if "without" in name]) == 12
    mirrored = {r: (-x + 1000.0, y) for r, (x, y) in cents.items()}
    assert list(group_views(mirrored, design)) == []
    assert list(group_views({0: (1.0, 2.0), 1: (3.0, 4.0)}, design)) == []


def test_the_detector_drops_a_group_without_its_sheet() -> None:
    detector = LandingDetector()  # the design profile (its sheet verification on by default)
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT)
    det = detector.detect(img)
    assert det.recognized and det.verification == pytest.approx(1.0)
    det = detector.detect(_on_tarp(img, markers, 0.8))
    assert not det.recognized and det.verification is not None and det.verification < 0.5


def test_the_check_is_profile_data(tmp_path) -> None:
    profile = load_profile("design")
    off = profile.model_copy(update={"sheet_verification": SheetVerification(enabled=False)})
    img, markers, _ = platform_scene(px_per_mm=0.8, background=ASPHALT)
    assert LandingDetector(off).detect(_on_tarp(img, markers, 0.8)).recognized
    data = json.loads(profile.model_dump_json())
    data["sheet_verification"] = {"min_facter": 0.3}
    bad = tmp_path / "typo.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(PlatformError, match="min_facter"):
        load_profile(str(bad))


def test_a_platform_hidden_by_an_occluder_is_not_reported(verifier: PlatformVerifier) -> None:
    """An occluder over the sheet leaves slivers of four markers and two whole ones: the found centroids still fit
    the sheet's view, but only two markers show half their printed area in their colour (the simulator's rule for a
    visible marker; a platform needs three), so the group is refused; with one more marker left whole, kept."""
    img, markers, _ = platform_scene(px_per_mm=0.8, angle_deg=0.0, background=ASPHALT)
    unit = 0.8 * load_platform().unit_a_mm

    def occluded(whole: tuple[str, ...]) -> Verification | None:
        out = img.copy()
        for code in MARKER_CODES:
            if code not in whole:  # an occluder's edge leaves a sliver of this marker on one side of its centroid
                x, y = markers[code]
                cv2.rectangle(out, (round(x - 0.1 * unit), round(y - 0.4 * unit)), (round(x + unit), round(y + 0.4 * unit)),
                              ASPHALT, -1)
        return verifier.verify(_centroids(markers), Pixels(out), (0, 0))

    hidden = occluded(("LEB", "REB"))
    assert hidden is not None and hidden.covered == 2 and not verifier.accepts(hidden)
    seen = occluded(("LEB", "REB", "M"))
    assert seen is not None and seen.covered >= 3 and verifier.accepts(seen)


def test_a_patch_of_a_markers_colour_is_no_printed_marker(verifier: PlatformVerifier) -> None:
    """An occluder of a colour REB admits lies over REB and the paper around it, and three other markers are
    hidden: REB's polygon is in its colour, but so is its paper ring, unchanged, so it is a flat patch and not a
    shown marker; two whole markers are no platform. The printed REB on its paper counts."""
    platform = load_platform()
    img, markers, _ = platform_scene(px_per_mm=0.8, angle_deg=0.0, background=ASPHALT)
    unit = 0.8 * platform.unit_a_mm
    nx, ny = markers["N"]  # one occluder over N, RE and M (the sheet unturned: image x is the sheet's, y its opposite)
    cv2.rectangle(img, (round(nx - 0.55 * unit), round(ny - 0.4 * unit)), (round(nx + 1.5 * unit), round(ny + 1.35 * unit)),
                  ASPHALT, -1)
    printed = verifier.verify(_centroids(markers), Pixels(img), (0, 0))
    assert printed is not None and printed.covered == 3 and verifier.accepts(printed)
    x, y = markers["REB"]
    patched = img.copy()
    colour = tuple(int(v) for v in platform.marker("REB").print_srgb[::-1])
    cv2.rectangle(patched, (round(x - 0.7 * unit), round(y - 0.35 * unit)), (round(x + 0.7 * unit), round(y + 0.35 * unit)),
                  colour, -1)
    patch = verifier.verify(_centroids(markers), Pixels(patched), (0, 0))
    assert patch is not None and patch.covered == 2 and not verifier.accepts(patch)

