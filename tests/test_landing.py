"""Landing-platform recognition: platform file, profiles, Algorithm 1 table, EDSGA, the recogniser on known
views and bad input, the simulator and the CLI (detect, eval, calibrate, print)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

import services.landing.detector as detector_module
from schemas.landing_platform import MARKER_CODES, PlatformError, load_platform
from schemas.results import LandingResultLine
from services.landing.detector import LandingDetector, level_sizes
from services.landing.profile import design_relations, load_profile, wrap_deg
from services.landing.recognize import edsga, identify, score_group
from services.landing.segment import (
    NEUTRAL_CLASS,
    PAPER_CHROMA,
    Region,
    ab_lookup_table,
    marker_windows,
    segment,
    segment_windows,
)
from tests.test_landing_scenes import platform_scene

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def detector() -> LandingDetector:
    return LandingDetector()


def test_platform_file_is_the_spec_and_consistent(shared_dir: Path) -> None:
    spec = load_platform(shared_dir / "spec" / "landing_platform.json")
    default = load_platform()
    assert spec.model_dump() == default.model_dump()
    for m in default.markers:
        assert np.allclose(m.polygon_centroid_mm(), m.centroid_mm, atol=0.01), m.code
        assert m.polygon_area_mm2() == pytest.approx(m.area_mm2, rel=0.005), m.code
    # the face unit a: LEB-LE, LE-N and N-M
    c = dict(zip(MARKER_CODES, default.centroids_mm(), strict=True))
    for p, q in (("LEB", "LE"), ("LE", "N"), ("N", "M")):
        assert np.linalg.norm(c[p] - c[q]) == pytest.approx(default.unit_a_mm, abs=0.05)


def test_bad_platform_file_names_file_and_problem(tmp_path: Path, shared_dir: Path) -> None:
    data = json.loads((shared_dir / "spec" / "landing_platform.json").read_text())
    data["markers"] = data["markers"][:5]
    bad = tmp_path / "five.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(PlatformError, match=r"five\.json.*LEB, LE, REB, RE, N, M"):
        load_platform(bad)
    with pytest.raises(PlatformError, match="no such landing platform file"):
        load_platform(tmp_path / "missing.json")


def test_design_relations_agree_with_the_papers_tables() -> None:
    """The relations computed from the design file meet every printed inequality of Tables 4-6 with room to
    spare, and Table 2 is the design's colour table."""
    design, paper = load_profile("design"), load_profile("paper")
    area, dist, ang = (np.asarray(v) for v in (design.area_ratio, design.distance_ratio, design.angle_deg))
    p_area, p_dist = np.asarray(paper.area_ratio), np.asarray(paper.distance_ratio)
    assert np.all(np.abs(area - p_area) <= 0.25 * p_area * paper.area_threshold)
    assert np.all(np.abs(dist - p_dist) <= 0.05 * p_dist * paper.distance_threshold)
    printed = np.asarray(paper.angle_deg[:9])
    assert np.all(np.abs(wrap_deg(ang[:9] - printed)) <= 0.05 * paper.angle_threshold_deg)
    assert printed.tolist() == [90, 63.43, 45, 26.18, 116.64, 90, 90, 45, 0]
    for d, p in zip(design.markers, paper.markers, strict=True):
        assert (d.a, d.b, d.threshold) == (p.a, p.b, p.threshold)
        # the two well-conditioned Hu moments of the design's rendered views match Table 3
        assert abs(d.hu[0] - p.hu[0]) < 0.15 and abs(d.hu[1] - p.hu[1]) < 0.8, d.code
    # 15 / 105 / 105 relations, each holding exactly for the zenithal design itself
    areas, dists, angles = design_relations(load_platform())
    assert (len(areas), len(dists), len(angles)) == (15, 105, 105)


def test_lookup_table_is_algorithm_1() -> None:
    profile = load_profile("design")
    table = ab_lookup_table(profile).reshape(256, 256)
    rng = np.random.default_rng(3)
    for a8, b8 in rng.integers(0, 256, (3000, 2)):
        a, b = a8 - 128.0, b8 - 128.0
        passing = [
            (np.hypot(a - m.a, b - m.b) / m.threshold, r + 1) for r, m in enumerate(profile.markers)
            if abs(a - m.a) < m.threshold and abs(b - m.b) < m.threshold and np.hypot(a - m.a, b - m.b) < m.threshold
        ]
        neutral = abs(a) < PAPER_CHROMA and abs(b) < PAPER_CHROMA
        assert table[a8, b8] == (min(passing)[1] if passing else NEUTRAL_CLASS if neutral else 0)
    assert table[128, 128] == NEUTRAL_CLASS  # grey is no marker (but may be the sheet)


def _region(code_index: int, centroid: tuple[float, float], area: float, profile) -> Region:
    m = profile.markers[code_index]
    return Region(area=area, centroid=centroid, orientation_deg=0.0, bbox=(0, 0, 1, 1), mean_a=m.a, mean_b=m.b,
                  hu=np.asarray(m.hu))


def test_edsga_recovers_the_platform_from_a_reflection_like_the_papers_fig_4() -> None:
    """LEB and M appear twice (a reflection far off, with better colour); EDSGA reassigns them."""
    profile = load_profile("design")
    platform = load_platform()
    cents = platform.centroids_mm() * [2.0, -2.0] + [600, 400]
    areas = platform.areas_mm2() * 4.0
    regions = [_region(r, tuple(cents[r]), areas[r], profile) for r in range(6)]
    for r in (0, 5):  # the reflection: exact colours, far away
        regions.append(_region(r, (cents[r][0] + 900, cents[r][1] + 500), areas[r], profile))
    # give the reflected regions the lower D by nudging the real ones' colour
    regions[0].mean_a += 6
    regions[5].mean_b += 5
    ident = identify(regions, profile)
    base = ident.base_group()
    assert base[0] == 6 and base[5] == 7
    group = edsga(ident, regions)
    assert group == {r: r for r in range(6)}
    assert score_group(group, regions, profile).score == pytest.approx(1.0)
    assert score_group(base, regions, profile).score < 0.7


@pytest.mark.parametrize(("px_per_mm", "angle"), [(0.4, 0.0), (1.2, 30.0), (2.5, -135.0)])
def test_recognises_a_straight_down_view(detector: LandingDetector, px_per_mm: float, angle: float) -> None:
    img, markers, want_angle = platform_scene(px_per_mm=px_per_mm, angle_deg=angle)
    det = detector.detect(img)
    assert det.recognized and det.score == pytest.approx(1.0)
    assert det.resolution == (640, 480) or px_per_mm < 0.5
    for code, (x, y) in markers.items():
        hit = det.markers[code]
        assert hit is not None and np.hypot(hit.centroid_px[0] - x, hit.centroid_px[1] - y) < 3.0, code
    assert np.hypot(det.center_px[0] - markers["N"][0], det.center_px[1] - markers["N"][1]) < 3.0
    assert abs(wrap_deg(det.angle_deg - want_angle)) < 2.0
    line = det.result_line("images/x.png")
    assert set(line.markers) == set(MARKER_CODES) and line.recognized


def test_multi_resolution_levels() -> None:
    assert level_sizes(2560, 1944) == [(640, 486), (1280, 972), (2560, 1944)]  # 4:2:0: half size holds the colour
    assert level_sizes(1920, 1080) == [(640, 360), (1920, 1080)]
    assert level_sizes(800, 600) == [(640, 480), (800, 600)]
    assert level_sizes(300, 200) == [(300, 200)]


def test_far_platform_needs_a_larger_level(detector: LandingDetector) -> None:
    img, _, _ = platform_scene(width=2560, height=1944, px_per_mm=0.22, centre=(1200, 900))
    det = detector.detect(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
    assert det.recognized and det.levels_tried >= 2 and det.resolution != (640, 486)


@pytest.mark.parametrize(("later_score", "want_first"), [(None, False), (0.52, True)])
def test_a_low_scoring_first_level_result_waits_for_the_next_level(
        detector: LandingDetector, monkeypatch: pytest.MonkeyPatch, later_score: float | None, want_first: bool) -> None:
    """A four-or-more group of the 640 level under COARSE_STOP_SCORE (here its score lowered to 0.55) does not end the
    retry: the half-size level's result replaces it where it scores higher (1.0), not where it scores lower."""
    img, _, _ = platform_scene(width=2560, height=1944, px_per_mm=0.9, centre=(1200, 900))
    jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    plain = detector.detect(jpeg)
    assert plain.recognized and plain.resolution == (640, 486) and plain.score >= detector_module.COARSE_STOP_SCORE
    real = detector_module.recognise
    levels: list[int] = []

    def lowered(regions, profile, geometry=None, refused=(), reseed=True):
        group, score, ident = real(regions, profile, geometry, refused, reseed)
        levels.append(geometry.sheet.pixels.shape[1])
        lower = 0.55 if len(levels) == 1 else later_score
        return group, score if lower is None else replace(score, score=lower), ident

    monkeypatch.setattr(detector_module, "recognise", lowered)
    det = detector.detect(jpeg)
    assert det.recognized and levels[:2] == [640, 1280]
    assert (det.resolution == (640, 486)) == want_first
    assert det.score == pytest.approx(0.55 if want_first else 1.0)


def _region_keys(seg) -> list[tuple[float, float, float]]:
    return sorted((round(r.centroid[0], 3), round(r.centroid[1], 3), r.area) for r in seg.regions)


def test_larger_level_in_windows_finds_the_whole_frames_regions(detector: LandingDetector) -> None:
    img, _, _ = platform_scene(width=2560, height=1944, px_per_mm=0.5, centre=(700, 1300))
    profile, table = detector.profile, detector.table
    lower = segment(cv2.resize(img, (640, 486), interpolation=cv2.INTER_AREA), profile, table, seeds=True)
    windows = marker_windows(lower.seeds(), (2560, 1944))
    assert windows is not None and sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in windows) < 0.2 * 2560 * 1944
    whole = segment(img, profile, table, cast=lower.cast)
    windowed = segment_windows(img, windows, profile, table, lower.cast)
    assert len(whole.regions) >= 6 and _region_keys(windowed) == _region_keys(whole)
    blank = np.zeros((486, 640), np.uint8)
    assert marker_windows(blank, (2560, 1944)) == []


def test_bad_input_gives_a_result_not_a_crash(detector: LandingDetector, tmp_path: Path) -> None:
    img, _, _ = platform_scene()
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    assert detector.detect(grey).recognized is False and detector.detect(grey).error is None
    assert detector.detect(cv2.imencode(".png", grey)[1].tobytes()).recognized is False
    tiny = detector.detect(np.zeros((4, 4, 3), np.uint8))
    assert tiny.recognized is False and "too small" in tiny.error
    corrupt = detector.detect(b"\xff\xd8\xff\xe0 this is not really a jpeg")
    assert corrupt.recognized is False and "decodable" in corrupt.error
    assert "empty" in detector.detect(b"").error
    # a PNG header that claims 30000 x 30000 px is refused before anything is decoded
    huge = b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\rIHDR" + (30000).to_bytes(4, "big") * 2 + b"\x08\x02\x00\x00\x00"
    assert "exceeds" in detector.detect(huge).error
    truncated = cv2.imencode(".jpg", img)[1].tobytes()[:5000]
    assert detector.detect(truncated).recognized is False
    # no marker colour at all, or a frame entirely of one marker's colour
    assert detector.detect(np.full((480, 640, 3), 128, np.uint8)).recognized is False
    mauve = np.full((480, 640, 3), (156, 131, 179), np.uint8)
    assert detector.detect(mauve).recognized is False
    assert detector.detect(np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)).recognized is False
    assert detector.detect(np.zeros((100, 100, 3), np.float32)).recognized is False


def _lmuav(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lmuav.cli", *args], capture_output=True, text=True, timeout=240,
                          cwd=cwd or ROOT)


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    from lmuav.sim.landing import simulate_landing

    out = tmp_path_factory.mktemp("landing") / "set"
    return simulate_landing(out, count=14, seed=7, difficulty_name="easy", scale=0.4, show_progress=False)


def test_simulator_writes_the_spec_layout_deterministically(small_set: Path, tmp_path: Path) -> None:
    from lmuav.datasets import LandingDataset
    from lmuav.sim.landing import simulate_landing

    ds = LandingDataset.load(small_set)
    assert ds.manifest.kind == "landing" and ds.manifest.camera.width == 1024
    assert len(ds.truth) == 14 and any(not t.visible for t in ds.truth) and any(t.visible for t in ds.truth)
    for t in ds.truth:
        assert (small_set / t.image).is_file()
        if t.visible:
            assert sum(p is not None for p in t.markers_px.values()) >= 3
            assert 0.6 <= t.distance_m <= 6.0 and 0 <= t.inclination_deg <= 30.0
            assert t.lighting in ("sunny", "cloudy", "shade", "indoor") and t.tags["difficulty"] == "easy"
    again = simulate_landing(tmp_path / "again", count=3, seed=7, difficulty_name="easy", scale=0.4, show_progress=False)
    first = (small_set / "truth.jsonl").read_text().splitlines()[:3]
    assert (again / "truth.jsonl").read_text().splitlines() == first
    assert (again / "images" / "00001.jpg").read_bytes() == (small_set / "images" / "00001.jpg").read_bytes()
    check = _lmuav("dataset", "check", str(small_set))
    assert check.returncode == 0, check.stdout + check.stderr


def test_cli_detect_and_eval(small_set: Path, tmp_path: Path) -> None:
    out = tmp_path / "results.jsonl"
    run = _lmuav("landing", "detect", str(small_set), "--out", str(out), "--quiet")
    assert run.returncode == 0, run.stderr
    lines = [LandingResultLine.model_validate_json(line) for line in out.read_text().splitlines()]
    assert len(lines) == 14 and all(line.image.startswith("images/") for line in lines)
    ev_dir = tmp_path / "eval"
    run = _lmuav("landing", "eval", str(small_set), "--results", str(out), "--out", str(ev_dir))
    assert run.returncode == 0, run.stderr
    summary = json.loads((ev_dir / "summary.json").read_text())
    assert summary["false_positives"] == 0
    assert summary["recognised_correctly"] >= 0.75 * summary["visible"], summary["failures"]
    for name in ("fig5_distance.png", "fig7_inclination.png", "fig9_lighting.png", "fig11_scores.png"):
        assert (ev_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # image files (one of them corrupt) give one line each and a warning, not a traceback
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    run = _lmuav("landing", "detect", str(small_set / "images" / "00000.jpg"), str(bad), "--quiet")
    assert run.returncode == 0 and "Traceback" not in run.stderr
    rows = [json.loads(line) for line in run.stdout.splitlines()]
    assert len(rows) == 2 and rows[1]["recognized"] is False and "decodable" in rows[1]["error"]
    assert "bad.jpg" in run.stderr
    missing = _lmuav("landing", "detect", str(tmp_path / "nope.jpg"))
    assert missing.returncode == 2 and "no such file" in missing.stderr and "Traceback" not in missing.stderr


def test_cli_calibrate_learns_a_usable_profile(small_set: Path, tmp_path: Path) -> None:
    prof = tmp_path / "mine.json"
    run = _lmuav("landing", "calibrate", str(small_set), "--out", str(prof), "--quiet")
    assert run.returncode == 0, run.stderr
    learned = load_profile(prof)
    design = load_profile("design")
    for m, d in zip(learned.markers, design.markers, strict=True):
        assert np.hypot(m.a - d.a, m.b - d.b) < d.threshold, m.code
        assert m.ab_cov is not None and m.hu_sigma is not None
    img, _, _ = platform_scene()
    assert LandingDetector(prof).detect(img).recognized


def test_cli_print_true_a3(tmp_path: Path) -> None:
    svg, pdf = tmp_path / "p.svg", tmp_path / "p.pdf"
    assert _lmuav("landing", "print", "--out", str(svg)).returncode == 0
    assert _lmuav("landing", "print", "--out", str(pdf)).returncode == 0
    head = svg.read_text()[:2000]
    assert re.search(r'width="1190\.55\d*pt" height="841\.88\d*pt"', head)
    text = svg.read_text()
    assert "165,89,179" in text and "45,-35" in text  # LEB's print and Lab values are on the sheet
    media = re.search(rb"/MediaBox \[ *0 0 ([\d.]+) ([\d.]+) *\]", pdf.read_bytes())
    assert media and abs(float(media.group(1)) - 1190.55) < 0.1 and abs(float(media.group(2)) - 841.89) < 0.1
    bad = _lmuav("landing", "print", "--out", str(tmp_path / "p.png"))
    assert bad.returncode == 2 and ".pdf or .svg" in bad.stderr
