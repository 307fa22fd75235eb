"""LED template matching on synthetic views: template points under random camera homographies, noise, extra and hidden spots."""

from __future__ import annotations

import math

import numpy as np
import pygmtools
import pytest

from lmuav.geometry import body_to_enu, enu_to_geodetic, project_geodetic
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.led_template import load_template
from schemas.messages import LightSpot, RoiResult, TargetTelemetry
from services.matcher import MatchConfig, match_points, match_roi
from services.matcher import homography as hg
from services.matcher.graphs import (
    AffinityParams,
    Graph,
    angular_consistency,
    pairwise_affinity,
    relative_polar_angles,
)
from services.matcher.prior import ViewPrior, view_prior
from services.matcher.rrwm import hungarian, rrwm
from services.matcher.synthetic import random_view

TEMPLATE = load_template()
TXY = TEMPLATE.xy_units()


def _accuracy(result, view) -> float:
    visible = view.truth_spot_of >= 0
    return float(np.mean(result.spot_of[visible] == view.truth_spot_of[visible]))


def _roi(points, **extra) -> RoiResult:
    spots = [
        LightSpot(x=float(x), y=float(y), area=5.0, peak=250.0, mean=200.0, bbox=(0, 0, 1, 1))
        for x, y in points
    ]
    return RoiResult(
        observer="obs-1", vehicle="lmuav-1", frame="frames/0001.jpg", t=0.0, status="ok", spots=spots, **extra
    )


# --- RRWM against pygmtools -------------------------------------------------------------------


def _random_problem(rng: np.random.Generator, n1: int, n2: int) -> tuple[np.ndarray, np.ndarray]:
    p = rng.normal(size=(n1, 2))
    q = rng.normal(size=(n2, 2))
    common = min(n1, n2)
    perm = rng.permutation(n2)[:common]
    q[perm] = p[:common] @ np.array([[0.6, -0.8], [0.8, 0.6]]).T + rng.normal(scale=0.02, size=(common, 2))
    dt = np.linalg.norm(p[:, None] - p[None], axis=2)
    do = np.linalg.norm(q[:, None] - q[None], axis=2)
    k = np.exp(-((dt[:, None, :, None] - do[None, :, None, :]) ** 2) / 0.05)
    k[np.arange(n1), :, np.arange(n1), :] = 0.0
    k[:, np.arange(n2), :, np.arange(n2)] = 0.0
    return k.reshape(n1 * n2, n1 * n2), perm


def _to_pygm_order(k: np.ndarray, n1: int, n2: int) -> np.ndarray:
    """Our candidates are row-major (i*n2+j); pygmtools' are column-major (j*n1+i)."""
    return k.reshape(n1, n2, n1, n2).transpose(1, 0, 3, 2).reshape(n1 * n2, n1 * n2)


@pytest.mark.parametrize("n1,n2", [(8, 8), (10, 14), (12, 9)])
def test_rrwm_equals_pygmtools_iteration_for_iteration(n1: int, n2: int) -> None:
    pygmtools.set_backend("numpy")
    rng = np.random.default_rng(n1 * 100 + n2)
    for _ in range(5):
        k, _perm = _random_problem(rng, n1, n2)
        ours = rrwm(k, n1, n2, max_iter=7, tol=0.0)
        theirs = pygmtools.classic_solvers.rrwm(_to_pygm_order(k, n1, n2), n1, n2, max_iter=7)
        np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-12)


def test_rrwm_finds_the_same_assignment_as_pygmtools_and_the_truth() -> None:
    pygmtools.set_backend("numpy")
    rng = np.random.default_rng(7)
    agree = right = 0
    for _ in range(15):
        k, perm = _random_problem(rng, 10, 15)
        ours = hungarian(rrwm(k, 10, 15))
        theirs = hungarian(pygmtools.classic_solvers.rrwm(_to_pygm_order(k, 10, 15), 10, 15))
        agree += int(np.array_equal(ours, theirs))
        right += int(np.array_equal(ours, perm))
    assert agree == 15
    assert right >= 14


def test_sparse_affinity_equals_dense_definition() -> None:
    rng = np.random.default_rng(3)
    view = random_view(TXY, rng, n_extra=(4, 4))
    from services.matcher.graphs import up_coordinates

    g_t, g_o = Graph.of(TXY), Graph.of(up_coordinates(view.spots_px))
    params = AffinityParams(sigma=0.1, cutoff=3.0)
    k = pairwise_affinity(g_t, g_o, params).toarray()
    t, o = g_t.normalised, g_o.normalised
    dt = np.linalg.norm(t[:, None] - t[None], axis=2)
    do = np.linalg.norm(o[:, None] - o[None], axis=2)
    z = (dt[:, None, :, None] - do[None, :, None, :]) / 0.1
    dense = np.where(np.abs(z) <= 3.0, np.exp(-(z**2)), 0.0)
    n, m = len(t), len(o)
    dense[np.arange(n), :, np.arange(n), :] = 0.0
    dense[:, np.arange(m), :, np.arange(m)] = 0.0
    np.testing.assert_allclose(k, dense.reshape(n * m, n * m), atol=1e-12)


# --- geometry pieces ------------------------------------------------------------------------


def test_synthetic_views_are_seen_from_above_and_never_mirrored() -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        view = random_view(TXY, rng)
        assert hg.preserves_orientation(view.homography, np.zeros(2))
        assert not hg.preserves_orientation(view.homography @ np.diag([-1.0, 1.0, 1.0]), np.zeros(2))
        from services.matcher.graphs import up_coordinates

        assert hg.orientation_agreement(TXY, up_coordinates(view.spots_px), view.truth_spot_of) == 1.0


def test_usac_ransac_finds_plain_and_mirrored_homographies_with_their_outliers() -> None:
    """USAC only proposes orientation-preserving models; fit(usac=True) still finds the template -> pixel
    homography (which reverses orientation) and a mirrored one (a stage 1 fooled by the mirror symmetry)."""
    rng = np.random.default_rng(30)
    mirror = np.diag([-1.0, 1.0, 1.0])
    for _ in range(10):
        view = random_view(TXY, rng, tilt_deg=(0, 30), noise_px=0.3)
        visible = view.truth_spot_of >= 0
        src, dst = TXY[visible], view.spots_px[view.truth_spot_of[visible]].copy()
        wrong = rng.choice(len(dst), size=4, replace=False)
        dst[wrong] += rng.uniform(30, 60, (4, 2))
        threshold = 0.35 * hg.unit_px(view.homography, np.zeros(2))
        for truth, points in ((view.homography, src), (view.homography @ mirror, src @ mirror[:2, :2])):
            h, inliers = hg.fit(points, dst, ransac_px=threshold, usac=True)
            assert h is not None and not inliers[wrong].any() and inliers.sum() >= len(dst) - 4 - 1
            err = np.linalg.norm(hg.apply(h, points[inliers]) - hg.apply(truth, points[inliers]), axis=1)
            assert np.median(err) < 0.5


def test_template_symmetries_are_the_half_turn_and_the_diagonal_mirrors() -> None:
    data = np.array([led.role == "data" for led in TEMPLATE.leds])
    syms = hg.template_symmetries(TXY, data)
    mats = sorted(tuple(np.round(s.matrix.ravel()).astype(int)) for s in syms)
    assert mats == sorted([(1, 0, 0, 1), (-1, 0, 0, -1), (0, 1, 1, 0), (0, -1, -1, 0)])
    for s in syms:
        assert s.permutation[0] == (0 if np.allclose(s.matrix, np.eye(2)) else -1)


def test_polar_angle_constraint_keeps_the_true_candidates() -> None:
    rng = np.random.default_rng(5)
    view = random_view(TXY, rng, tilt_deg=(0, 20))
    from services.matcher.graphs import up_coordinates

    up = up_coordinates(view.spots_px)
    centre = up_coordinates(view.center_px[None])[0]
    direction = up[view.truth_spot_of[0]]
    allowed = angular_consistency(
        relative_polar_angles(TXY, np.zeros(2), TXY[0]),
        relative_polar_angles(up, centre, direction),
        math.radians(20),
    )
    assert allowed[np.arange(len(TXY)), view.truth_spot_of].all()
    assert allowed.mean() < 0.25


# --- the full method and the paper's configurations --------------------------------------------


def test_full_method_on_clean_similarity_views_is_exact() -> None:
    rng = np.random.default_rng(21)
    for _ in range(15):
        view = random_view(TXY, rng, tilt_deg=(0, 0), n_extra=(0, 0), noise_px=0.2)
        r = match_points(view.spots_px, TEMPLATE)
        assert r.status == "ok" and r.reason is None
        assert _accuracy(r, view) == 1.0
        assert math.dist(r.center_px, view.center_px) < 0.3
        assert np.all(r.confidence > 0.5)


def test_full_method_with_perspective_extra_and_hidden_spots() -> None:
    rng = np.random.default_rng(22)
    accs, errs = [], []
    for _ in range(40):
        view = random_view(TXY, rng, tilt_deg=(0, 30), n_extra=(0, 8), n_missing=(0, 3), noise_px=0.3)
        r = match_points(view.spots_px, TEMPLATE, rotation=view.rotation + math.radians(rng.normal(0, 5)))
        accs.append(_accuracy(r, view))
        errs.append(math.dist(r.center_px, view.center_px))
        hidden = view.truth_spot_of < 0
        assert np.all(r.spot_of[hidden] == -1) or _accuracy(r, view) < 1
    assert np.mean(accs) >= 0.995
    assert np.median(errs) < 0.3


def test_paper_baseline_is_clearly_worse_than_our_method_with_extra_spots() -> None:
    rng = np.random.default_rng(23)
    views = [random_view(TXY, rng, tilt_deg=(0, 30), n_extra=(2, 8)) for _ in range(25)]
    acc = {}
    for name, cfg in {
        "rrwm": MatchConfig.paper(two_stage=False, ransac=False),
        "full": MatchConfig(heading_prior=False),
    }.items():
        acc[name] = np.mean([_accuracy(match_points(v.spots_px, TEMPLATE, config=cfg), v) for v in views])
    assert acc["full"] >= 0.96
    assert acc["rrwm"] < acc["full"] - 0.05


def test_hidden_direction_led_is_ambiguous_without_the_heading_and_resolved_with_it() -> None:
    rng = np.random.default_rng(24)
    for _ in range(8):
        view = random_view(TXY, rng, tilt_deg=(0, 20), n_extra=(0, 2))
        keep = np.ones(len(view.spots_px), dtype=bool)
        keep[view.truth_spot_of[0]] = False
        spots = view.spots_px[keep]
        remap = np.cumsum(keep) - 1
        truth = np.where(view.truth_spot_of >= 0, remap[np.maximum(view.truth_spot_of, 0)], -1)
        truth[0] = -1
        blind = match_points(spots, TEMPLATE, rotation=None)
        assert blind.status == "ok"
        assert blind.confidence[1:].max() <= 0.55, "a half-turn ambiguity must not look certain"
        seeing = match_points(spots, TEMPLATE, rotation=view.rotation + math.radians(10))
        assert np.array_equal(seeing.spot_of[1:], truth[1:])
        assert seeing.confidence[1:].min() > 0.5


def test_predicted_rotation_from_heading_and_observer_pose() -> None:
    camera = CameraIntrinsics(width=4000, height=3000, fx=6000, fy=6000, cx=2000, cy=1500)
    pose = CameraPose(lon=114.0, lat=30.0, h=150.0, yaw=37.0, pitch=-80.0, roll=2.0)
    target_enu = np.array([3.0, 12.0, -100.0])
    lon, lat, h = enu_to_geodetic(target_enu, pose.lon, pose.lat, pose.h)
    for heading in (0.0, 75.0, 200.0, 310.0):
        prior = TargetTelemetry(vehicle="lmuav-1", t=0.0, lon=lon, lat=lat, h=h, yaw=heading)
        roi = _roi([], prior=prior, pose=pose, camera=camera)
        rotation, unit = view_prior(roi, TEMPLATE).rotation, view_prior(roi, TEMPLATE).unit_px
        leds = enu_to_geodetic(target_enu + body_to_enu(TEMPLATE.xy_m(), heading), pose.lon, pose.lat, pose.h)
        px, _ = project_geodetic(leds[:, 0], leds[:, 1], leds[:, 2], pose, camera)
        # direction of template +y seen in up-coordinates: LED 0 (0, 2.5) relative to the array centre
        centre_px, _ = project_geodetic(lon, lat, h, pose, camera)
        d = px[0] - centre_px[0]
        expected = math.atan2(-d[1], d[0]) - math.pi / 2
        assert abs(math.remainder(rotation - expected, 2 * math.pi)) < math.radians(1.0)
        # one unit along an arm (LED 1 -> LED 2) is at least the predicted foreshortened unit length
        assert 0.9 * unit <= math.dist(px[1], px[2]) <= unit / math.cos(math.radians(25))
    no_heading = view_prior(_roi([], prior=prior.model_copy(update={"yaw": None}), pose=pose, camera=camera), TEMPLATE)
    assert no_heading.rotation is None and no_heading.unit_px == pytest.approx(unit, rel=1e-9)
    assert view_prior(_roi([]), TEMPLATE) == ViewPrior(None, None)


# --- match_roi: the message, bad input ------------------------------------------------------


def test_match_roi_fills_the_message() -> None:
    rng = np.random.default_rng(25)
    view = random_view(TXY, rng, n_extra=(3, 3), n_missing=(2, 2))
    m = match_roi(_roi(view.spots_px), TEMPLATE)
    assert m.status == "ok" and m.method == "full"
    assert m.reason == "17 of 19 LEDs matched"
    assert len(m.spot_of_led) == len(m.confidence) == len(m.nodes_px) == TEMPLATE.n_leds
    for i, j in enumerate(m.spot_of_led):
        assert (j is None) == (view.truth_spot_of[i] < 0)
        if j is not None:
            assert j == view.truth_spot_of[i]
            assert m.nodes_px[i] == (m.roi.spots[j].x, m.roi.spots[j].y)
    h = np.array(m.homography)
    np.testing.assert_allclose(hg.apply(h, np.zeros((1, 2)))[0], m.center_px)
    assert math.dist(m.center_px, view.center_px) < 0.5
    assert m.ms["total"] > 0


@pytest.mark.parametrize(
    "points,status,words",
    [
        ([], "too_few_leds", "0 usable light spots"),
        ([(10.0, 10.0), (20.0, 12.0), (15.0, 30.0)], "too_few_leds", "3 usable light spots"),
        ([(10.0 + 3 * k, 20.0 + 2 * k) for k in range(19)], "too_few_leds", "lie on one line"),
        ([(10.0, 10.0)] * 19, "too_few_leds", "18 duplicate spots merged"),
        (
            [(math.nan, 1.0)] * 10 + [(5.0, math.inf)] * 10,
            "too_few_leds",
            "20 spots with a non-finite centroid ignored",
        ),
    ],
)
def test_bad_input_gets_a_clear_status(points, status: str, words: str) -> None:
    m = match_roi(_roi(points), TEMPLATE)
    assert m.status == status
    assert words in m.reason
    assert m.spot_of_led == [None] * TEMPLATE.n_leds and m.center_px is None


def test_nan_and_duplicate_spots_are_dropped_and_the_rest_matched() -> None:
    rng = np.random.default_rng(26)
    view = random_view(TXY, rng, n_extra=(0, 0))
    points = np.vstack([view.spots_px, [[math.nan, 3.0]], view.spots_px[:2]])
    m = match_roi(_roi(points), TEMPLATE)
    assert m.status == "ok"
    assert "1 spots with a non-finite centroid ignored" in m.reason and "2 duplicate spots merged" in m.reason
    assert m.spot_of_led == [int(j) for j in view.truth_spot_of]


def test_roi_without_target_passes_its_status_through() -> None:
    roi = RoiResult(observer="o", vehicle="v", frame="f", t=0.0, status="no_target", reason="no prior")
    m = match_roi(roi, TEMPLATE)
    assert (m.status, m.reason) == ("no_target", "no prior")


def test_glints_beside_leds_do_not_confuse_the_graphs_and_lose_the_final_choice() -> None:
    rng = np.random.default_rng(27)
    for _ in range(10):
        view = random_view(TXY, rng, tilt_deg=(0, 20), n_extra=(0, 0), noise_px=0.2)
        unit = hg.unit_px(view.homography, np.zeros(2))
        near = rng.choice(np.arange(1, len(TXY)), size=4, replace=False)
        glints = view.truth_px[near] + 0.25 * unit * np.column_stack([np.cos(a := rng.uniform(0, 6.3, 4)), np.sin(a)])
        spots = np.vstack([view.spots_px, glints])
        weights = np.r_[np.full(len(view.spots_px), 5.0), np.full(len(glints), 2.0)]
        r = match_points(spots, TEMPLATE, weights=weights)
        assert r.status == "ok"
        assert np.array_equal(r.spot_of, view.truth_spot_of)


def test_without_the_direction_led_baseline_rrwm_flips_the_array_and_the_heading_prior_does_not() -> None:
    """The symmetry failure: the data LEDs look the same turned by 180 deg; only LED 0 or the heading tell."""
    from services.matcher.match import template_symmetries_of

    half_turn = next(s for s in template_symmetries_of(TEMPLATE) if np.allclose(s.matrix, -np.eye(2)))
    rng = np.random.default_rng(29)
    flips = {"rrwm": 0, "full": 0}
    for _ in range(16):
        view = random_view(TXY, rng, tilt_deg=(0, 20), n_extra=(0, 0))
        keep = np.ones(len(view.spots_px), dtype=bool)
        keep[view.truth_spot_of[0]] = False
        remap = np.cumsum(keep) - 1
        truth = remap[view.truth_spot_of]
        turned = truth[np.maximum(half_turn.permutation, 0)]
        for name, cfg, rotation in (
            ("rrwm", MatchConfig.paper(two_stage=False, ransac=False), None),
            ("full", MatchConfig(), view.rotation + math.radians(rng.normal(0, 10))),
        ):
            r = match_points(view.spots_px[keep], TEMPLATE, config=cfg, rotation=rotation)
            flips[name] += int(np.sum(r.spot_of[1:] == turned[1:]) >= 17)
    assert flips["rrwm"] >= 4
    assert flips["full"] == 0


def test_motion_streaks_split_in_two_are_matched_as_one_led_each() -> None:
    rng = np.random.default_rng(28)
    for _ in range(6):
        view = random_view(TXY, rng, tilt_deg=(0, 15), n_extra=(0, 0), noise_px=0.2)
        unit = hg.unit_px(view.homography, np.zeros(2))
        streak = 0.4 * unit * np.array([math.cos(a := rng.uniform(0, math.pi)), math.sin(a)])
        halves = np.vstack([view.spots_px + streak / 2, view.spots_px - streak / 2])
        r = match_points(halves, TEMPLATE, unit_px=unit, rotation=view.rotation)
        assert r.status == "ok"
        n = len(view.spots_px)
        assert np.array_equal(r.spot_of % n, view.truth_spot_of)
        assert math.dist(r.center_px, view.center_px) < 0.25 * unit


def test_a_custom_template_with_four_fold_symmetry() -> None:
    """Four arms of four LEDs: the data LEDs are symmetric under quarter turns too; nothing assumes 19 LEDs."""
    from schemas.led_template import LedTemplate
    from services.matcher.match import template_symmetries_of

    leds = [led.model_dump() for led in TEMPLATE.leds if led.index not in (5, 14)]
    for k, led in enumerate(leds):
        led["index"], led["digit"] = k, (k if led["role"] == "data" else None)
    custom = LedTemplate.model_validate({**TEMPLATE.model_dump(), "name": "x4-17", "leds": leds})
    assert len(template_symmetries_of(custom)) == 8
    rng = np.random.default_rng(30)
    for _ in range(10):
        view = random_view(custom.xy_units(), rng, n_extra=(0, 4))
        r = match_points(view.spots_px, custom)
        assert np.array_equal(r.spot_of, view.truth_spot_of)


def test_an_arm_matched_one_spacing_off_is_refitted() -> None:
    """A homography fitted with one arm shifted by a spacing bends along that arm and keeps itself
    consistent; refitting without each arm in turn recovers the true assignment."""
    from services.matcher.match import MatchConfig as Config
    from services.matcher.match import _arm_groups, _refit_without_each_arm

    template = load_template()
    txy = template.xy_units()
    angle = math.radians(35.0)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    # 4.3 px per template unit, seen from above (image y down: the template's y flips)
    spots = (txy @ rot.T) * np.array([4.3, -4.3]) + np.array([2000.0, 2500.0])
    spots += np.random.default_rng(7).normal(0.0, 0.05, spots.shape)
    arm = [led.index for led in template.leds if led.arm == "RL"]
    wrong = np.arange(len(txy))
    wrong[arm[1:]] = arm[:-1]  # each LED of the arm takes the spot of its inner neighbour
    keep = np.ones(len(txy), bool)
    keep[arm[0]] = False
    bent = hg.fit_dlt(txy[keep], spots[wrong[keep]])
    start = hg.guided_match(bent, txy, spots, Config().gate_units, rounds=2, polish=True)
    assert start is not None and not np.array_equal(start.spot_of, np.arange(len(txy)))
    fixed = _refit_without_each_arm(start, txy, spots, _arm_groups(template), Config(), 1.0, None)
    assert np.array_equal(fixed.spot_of, np.arange(len(txy)))


def test_both_halves_of_a_line_matched_one_spacing_outwards_are_refitted() -> None:
    """Arms RR and FL lie on one line: both matched one LED outwards only stretch the homography along it (a
    consistent fit, so leaving out either arm keeps the other's shift); moving both arms' matches back recovers
    the true assignment (hard tuning flight 163, frame 0052)."""
    from services.matcher.match import MatchConfig as Config
    from services.matcher.match import _arm_groups, _refit_without_each_arm

    template = load_template()
    txy = template.xy_units()
    spots = _top_view(angle_deg=35.0, unit_px=9.0) + np.random.default_rng(8).normal(0.0, 0.05, txy.shape)
    wrong = np.arange(len(txy))
    keep = np.ones(len(txy), bool)
    for name in ("RR", "FL"):
        arm = [led.index for led in template.leds if led.arm == name]
        wrong[arm[1:]] = arm[:-1]  # each LED of the arm takes the spot of its inner neighbour
        keep[arm[0]] = False
    stretched = hg.fit_dlt(txy[keep], spots[wrong[keep]])
    start = hg.guided_match(stretched, txy, spots, Config().gate_units, rounds=2, polish=True)
    assert start is not None and int((start.spot_of >= 0).sum()) < len(txy)
    fixed = _refit_without_each_arm(start, txy, spots, _arm_groups(template), Config(), 1.0, None)
    assert np.array_equal(fixed.spot_of, np.arange(len(txy)))


def _top_view(angle_deg: float = 35.0, unit_px: float = 9.0) -> np.ndarray:
    """The template's LEDs seen from straight above: rotated, ``unit_px`` per unit, image y down."""
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return (TXY @ rot.T) * np.array([unit_px, -unit_px]) + np.array([2000.0, 2500.0])


def test_an_outer_led_pulled_past_the_gate_is_rescued_and_a_spot_between_two_leds_is_not() -> None:
    """A blur streak merged with a light at the arm's tip pulls the outer LED's spot beyond the guided gate
    (0.4 units); the rescue takes it (0.5 units off, far from every other LED) with a low confidence. A
    spot as near to a matched LED as to the unmatched one is left alone."""
    unit = 9.0
    spots = _top_view(unit_px=unit)
    outer = 9  # arm RR's outer LED
    outward = (spots[outer] - spots[outer - 1]) / np.linalg.norm(spots[outer] - spots[outer - 1])
    pulled = spots.copy()
    pulled[outer] += 0.5 * unit * outward
    assert match_points(pulled, TEMPLATE, config=MatchConfig(rescue_units=0.0), unit_px=unit).spot_of[outer] == -1
    r = match_points(pulled, TEMPLATE, unit_px=unit)
    assert np.array_equal(r.spot_of, np.arange(len(TXY)))
    assert r.confidence[outer] < 0.5 < r.confidence[outer - 1]

    between = spots.copy()
    between[outer] = (spots[outer] + spots[outer - 1]) / 2
    r = match_points(between, TEMPLATE, unit_px=unit)
    assert r.spot_of[outer] == -1 and r.spot_of[outer - 1] in (outer - 1, outer)
