"""The flight simulator: rendered spots agree with the truth, the pose convention holds in the image,
datasets are deterministic per seed and pass `dataset check`."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from lmuav.datasets import FlightDataset
from lmuav.geometry import project_geodetic
from lmuav.sim.common import aerial_photos, load_aerial, srgb_to_linear
from lmuav.sim.flight import simulate_flight
from lmuav.sim.presets import camera_preset, difficulty_preset
from lmuav.sim.render import FlightRenderer
from lmuav.sim.scenario import plan_flight
from schemas.camera import CameraPose
from schemas.led_template import load_template
from schemas.optical_code import encode_position


@pytest.fixture(scope="module")
def easy_flight(tmp_path_factory, request) -> Path:
    """Near, clean views at half resolution: every LED a separate spot."""
    from tests.conftest import SHARED

    out = tmp_path_factory.mktemp("flight") / "easy"
    simulate_flight(
        out, seed=7, control_points=3, frames_per_point=2, terrain="urban", difficulty="easy", scale=0.5,
        range_m=(30.0, 45.0), aerial=SHARED / "data" / "aerial", show_progress=False,
    )
    return out


def _spot_colour(img: np.ndarray, x: int, y: int) -> str:
    """Colour of the light a spot adds to the local background, from its unsaturated pixels (linear light)."""
    win = srgb_to_linear(img[y - 7:y + 8, x - 7:x + 8]).astype(float)
    yy, xx = np.mgrid[-7:8, -7:8]
    ring = (np.hypot(xx, yy) >= 6) & (np.hypot(xx, yy) <= 7.5)
    background = np.median(win[ring], axis=0)
    near = np.hypot(xx, yy) <= 4.5  # LEDs are >= 8 px apart at 45 m and f 3000 px
    excess = (win - background)[near & (win.max(axis=2) < 0.85)]
    excess = excess[excess.max(axis=1) > 0.05]
    assert len(excess) >= 2, "spot has no unsaturated rim"
    b, g, r = np.clip(excess.sum(axis=0), 1e-6, None)
    if min(b, g, r) / max(b, g, r) > 0.55:
        return "white"
    return ("blue", "green", "red")[int(np.argmax([b, g, r]))]


def test_truth_pixels_lie_on_spots_of_the_right_colour(easy_flight):
    ds = FlightDataset.load(easy_flight)
    names = {0: "white", 1: "red", 2: "green", 3: "blue"}
    checked = 0
    for truth in ds.truth:
        img = cv2.imread(str(ds.image_path(truth.frame)))
        for i, pt in enumerate(truth.leds_px):
            if pt is None:
                continue
            x, y = round(pt[0]), round(pt[1])
            core = img[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3)
            assert core.max() >= 230, f"{truth.frame} LED {i}: no bright spot at {pt}"
            want, seen = names[int(truth.sequence[i])], _spot_colour(img, x, y)
            assert seen == want, f"{truth.frame} LED {i} at {pt}: spot looks {seen}, code says {want}"
            checked += 1
    assert checked >= 5 * 19


def test_truth_agrees_with_geometry_and_code(easy_flight):
    ds = FlightDataset.load(easy_flight)
    lines = [json.loads(line) for line in (easy_flight / "truth.jsonl").read_text().splitlines()]
    tmpl = load_template()
    assert len(ds.truth) == len(ds.frames) == 6
    by_cp: dict[int, set[str]] = {}
    for t, raw in zip(ds.truth, lines, strict=True):
        assert t.sequence == encode_position(t.lon, t.lat, t.h)
        assert len(t.leds_px) == tmpl.n_leds and t.in_view
        # the origin pixel is the projection of the encoded position from the true pose
        px, _ = project_geodetic(t.lon, t.lat, t.h, CameraPose(**raw["camera_true"]), ds.manifest.camera)
        assert np.allclose(px[0], t.center_px, atol=1e-2)
        by_cp.setdefault(t.tags["control_point"], set()).add(t.sequence)
    assert all(len(s) == 1 for s in by_cp.values())  # one code per hover
    # the measured pose differs from the true one (observer errors), but only a little
    for f, raw in zip(ds.frames, lines, strict=True):
        true = raw["camera_true"]
        assert f.camera.yaw != true["yaw"]
        assert abs(f.camera.h - true["h"]) < 0.2
    # telemetry at 5 Hz, metre-level off the truth
    ts = np.array([r.t for r in ds.telemetry])
    assert np.median(np.diff(ts)) == pytest.approx(0.2, abs=1e-3)


def test_pose_convention_in_rendered_frame(shared_dir):
    """Camera straight down, yaw 0, the LMUAV heading north: the direction LED (template +y) is above the centre
    of the image and the front-right arm (template +x, +y) up and to the right."""
    cam = camera_preset("tele", 0.5).model_copy(update={"dist": [0.0] * 5})
    tmpl, diff = load_template(), difficulty_preset("easy")
    rng = np.random.default_rng(3)
    photos = aerial_photos(shared_dir / "data" / "aerial", ("dji",))
    plan = plan_flight(rng, "urban", diff, cam, tmpl, 1, 1, len(photos))
    cp, shot = plan.control_points[0], plan.shots[0]
    cp.heading_deg = 0.0
    shot.target_pitch_deg = shot.target_roll_deg = 0.0
    shot.cam_enu = cp.enu + np.array([0.0, 0.0, 60.0])
    shot.true_pose = CameraPose(lon=cp.lon, lat=cp.lat, h=cp.h + 60.0, yaw=0.0, pitch=-90.0, roll=0.0)
    renderer = FlightRenderer(plan, cam, tmpl, diff, [(load_aerial(p, 4), g * 4) for p, g in photos], rng, 0.5)
    img, truth = renderer.render(shot, np.random.default_rng(4))
    f = cam.fx / 60.0
    for i, (x, y) in enumerate(tmpl.xy_m()):
        expect = (cam.cx + f * x, cam.cy - f * y)
        assert truth["leds_px"][i] == pytest.approx(expect, abs=0.05)
        assert img[round(expect[1]), round(expect[0])].max() >= 230
    assert truth["leds_px"][0][1] < cam.cy  # direction LED to the north = image top


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_deterministic_per_seed(tmp_path, shared_dir):
    kw = dict(control_points=2, frames_per_point=1, difficulty="hard", scale=0.2, aerial=shared_dir / "data" / "aerial", show_progress=False)
    simulate_flight(tmp_path / "a", seed=11, **kw)
    simulate_flight(tmp_path / "b", seed=11, **kw)
    simulate_flight(tmp_path / "c", seed=12, **kw)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")


def test_cli_writes_a_dataset_that_passes_check(tmp_path, shared_dir):
    out = tmp_path / "flight"
    env_cmd = [sys.executable, "-m", "lmuav.cli"]
    run = subprocess.run(
        [*env_cmd, "sim", "flight", str(out), "--seed", "13", "--control-points", "2", "--frames-per-point", "2",
         "--terrain", "hilly", "--camera", "wide", "--difficulty", "paper", "--scale", "0.25",
         "--aerial", str(shared_dir / "data" / "aerial"), "--preview"],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "frames" in run.stdout
    preview = cv2.imread(str(out / "preview.png"))
    assert preview is not None and preview.shape[0] >= 240
    check = subprocess.run([*env_cmd, "dataset", "check", str(out)], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    assert "OK" in check.stdout
    again = subprocess.run([*env_cmd, "sim", "flight", str(out), "--seed", "13"], capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "not empty" in again.stderr and "Traceback" not in again.stderr
