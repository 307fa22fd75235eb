"""`lmuav dataset check`: simulated datasets pass; broken ones fail naming the file, the line and the key."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from lmuav.dataset_check import check_dataset
from lmuav.sim.flight import simulate_flight


@pytest.fixture(scope="module")
def good_flight(tmp_path_factory) -> Path:
    from tests.conftest import SHARED

    out = tmp_path_factory.mktemp("check") / "good"
    simulate_flight(out, seed=21, control_points=2, frames_per_point=2, scale=0.1, aerial=SHARED / "data" / "aerial", show_progress=False)
    return out


@pytest.fixture
def flight(good_flight, tmp_path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(good_flight, dst)
    return dst


def _edit_line(path: Path, lineno: int, edit) -> None:
    lines = path.read_text().splitlines()
    rec = json.loads(lines[lineno - 1])
    edit(rec)
    lines[lineno - 1] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")


def _first_error(folder: Path) -> str:
    report = check_dataset(folder)
    assert not report.ok
    return str(report.errors[0])


def test_simulated_flight_passes(good_flight):
    report = check_dataset(good_flight)
    assert report.ok, [str(p) for p in report.problems]
    assert report.kind == "lmuav-flight"
    assert report.counts["frames"] == 4 and report.counts["truth"] == 4 and report.counts["telemetry"] > 100


def test_missing_key_names_file_line_and_key(flight):
    _edit_line(flight / "frames.jsonl", 2, lambda r: r["camera"].pop("pitch"))
    assert _first_error(flight) == "frames.jsonl:2: key 'camera.pitch': missing required key"


def test_bad_value_type(flight):
    _edit_line(flight / "telemetry.jsonl", 3, lambda r: r.update(lat="north"))
    msg = _first_error(flight)
    assert msg.startswith("telemetry.jsonl:3: key 'lat':") and "number" in msg


def test_nan_time(flight):
    path = flight / "frames.jsonl"
    lines = path.read_text().splitlines()
    lines[0] = lines[0].replace('"t":', '"t":NaN,"was":', 1)
    path.write_text("\n".join(lines) + "\n")
    assert _first_error(flight) == "frames.jsonl:1: key 't': must be a finite number"


def test_not_json(flight):
    with (flight / "telemetry.jsonl").open("a") as fh:
        fh.write("{not json\n")
    n = len((flight / "telemetry.jsonl").read_text().splitlines())
    assert _first_error(flight).startswith(f"telemetry.jsonl:{n}: not valid JSON")


def test_missing_image(flight):
    (flight / "frames" / "0003.jpg").unlink()
    assert _first_error(flight) == "frames.jsonl:3: key 'frame': 'frames/0003.jpg': file not found"


def test_image_size_must_match_camera(flight):
    cv2.imwrite(str(flight / "frames" / "0001.jpg"), np.zeros((10, 20, 3), np.uint8))
    assert "image is 20x10, camera says 400x300" in _first_error(flight)


def test_truth_sequence_must_encode_its_position(flight):
    def flip(rec):
        s = rec["sequence"]
        rec["sequence"] = s[0] + s[1:3][::-1] + s[3:] if s[1] != s[2] else s[0] + ("0" if s[1] != "0" else "1") * 2 + s[3:]

    _edit_line(flight / "truth.jsonl", 1, flip)
    msg = _first_error(flight)
    assert msg.startswith("truth.jsonl:1: key 'sequence':")


def test_truth_check_digit(flight):
    _edit_line(flight / "truth.jsonl", 2, lambda r: r.update(sequence=str((int(r["sequence"][0]) + 1) % 4) + r["sequence"][1:]))
    assert "check digit" in _first_error(flight)


def test_truth_led_count_and_pixels(flight):
    _edit_line(flight / "truth.jsonl", 1, lambda r: r["leds_px"].pop())
    _edit_line(flight / "truth.jsonl", 2, lambda r: r.update(center_px=[-40.0, 10.0]))
    errors = [str(p) for p in check_dataset(flight).errors]
    assert errors[0] == "truth.jsonl:1: key 'leds_px': has 18 entries, the template has 19 LEDs"
    assert errors[1].startswith("truth.jsonl:2: key 'center_px': pixel (-40.0, 10.0) lies outside")


def test_truth_frame_must_exist(flight):
    _edit_line(flight / "truth.jsonl", 4, lambda r: r.update(frame="frames/9999.jpg"))
    assert _first_error(flight) == "truth.jsonl:4: key 'frame': 'frames/9999.jpg' is not in frames.jsonl"


def test_truth_one_line_per_frame_and_vehicle(flight):
    lines = (flight / "truth.jsonl").read_text().splitlines()
    (flight / "truth.jsonl").write_text("\n".join([*lines, lines[1]]) + "\n")
    assert _first_error(flight) == f"truth.jsonl:{len(lines) + 1}: key 'frame': 'frames/0002.jpg' has a second line for vehicle 'lmuav-1'"


def test_manifest_problems(flight):
    manifest = json.loads((flight / "dataset.json").read_text())
    (flight / "dataset.json").write_text(json.dumps({**manifest, "kind": "lmuav-fligth"}))
    assert _first_error(flight) == "dataset.json: key 'kind': unknown kind 'lmuav-fligth'; expected one of lmuav-flight, landing"
    del manifest["camera"]["fx"]
    (flight / "dataset.json").write_text(json.dumps(manifest))
    assert _first_error(flight) == "dataset.json: key 'camera.fx': missing required key"
    manifest = json.loads((flight / "dataset.json").read_text())
    (flight / "dataset.json").write_text(json.dumps({**manifest, "camera": {**manifest["camera"], "fx": 1.0}, "led_template": "nope"}))
    assert _first_error(flight) == "dataset.json: key 'led_template': unknown template name 'nope' (known: lmuav-x4-19)"


def test_many_problems_are_all_reported(flight):
    for n in (1, 2, 3):
        _edit_line(flight / "frames.jsonl", n, lambda r: r.pop("t"))
    errors = check_dataset(flight).errors
    assert [str(e) for e in errors[:3]] == [f"frames.jsonl:{n}: key 't': missing required key" for n in (1, 2, 3)]


def _landing(tmp_path: Path) -> Path:
    root = tmp_path / "landing"
    (root / "images").mkdir(parents=True)
    cv2.imwrite(str(root / "images" / "0001.png"), np.full((48, 64, 3), 200, np.uint8))
    cv2.imwrite(str(root / "images" / "0002.png"), np.full((48, 64, 3), 90, np.uint8))
    (root / "dataset.json").write_text(json.dumps({"kind": "landing", "version": 1, "platform": "face-a3"}))
    truth = [
        {"image": "images/0001.png", "visible": True, "center_px": [30.0, 20.0],
         "markers_px": {"LEB": [20.0, 10.0], "LE": [21.0, 14.0], "REB": [40.0, 10.0], "RE": [40.0, 14.0], "N": [30.0, 22.0], "M": None},
         "angle_deg": 90.0, "distance_m": 3.0, "inclination_deg": 10.0, "lighting": "sunny"},
        {"image": "images/0002.png", "visible": False, "markers_px": {}, "lighting": "indoor"},
    ]
    (root / "truth.jsonl").write_text("".join(json.dumps(t) + "\n" for t in truth))
    return root


def test_landing_set_passes_and_fails(tmp_path):
    root = _landing(tmp_path)
    report = check_dataset(root)
    assert report.ok and report.kind == "landing", [str(p) for p in report.problems]
    _edit_line(root / "truth.jsonl", 1, lambda r: r["markers_px"].update(XX=[1.0, 1.0]))
    _edit_line(root / "truth.jsonl", 2, lambda r: r.update(markers_px={"N": [3.0, 4.0]}, lighting="dusk"))
    errors = [str(p) for p in check_dataset(root).errors]
    assert errors[0] == "truth.jsonl:1: key 'markers_px.XX': unknown marker; markers are LEB, LE, REB, RE, N, M"
    assert errors[1].startswith("truth.jsonl:2: key 'lighting':")


def test_cli_exit_codes(good_flight, flight):
    cmd = [sys.executable, "-m", "lmuav.cli", "dataset", "check"]
    ok = subprocess.run([*cmd, str(good_flight)], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "OK" in ok.stdout
    _edit_line(flight / "frames.jsonl", 2, lambda r: r["camera"].pop("yaw"))
    bad = subprocess.run([*cmd, str(flight)], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1
    assert "frames.jsonl:2: key 'camera.yaw': missing required key" in bad.stdout and "FAILED" in bad.stdout
    assert "Traceback" not in bad.stderr
    assert str(check_dataset(flight / "nowhere").errors[0]).endswith("nowhere: not a dataset folder")
