"""The ROI and spot stage on a small simulated flight (real renderer, seed 5), scored by eval-spots."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lmuav.cli import app
from services.roi.evaluate import evaluate_spots


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "flight"
    cmd = [sys.executable, "-m", "lmuav.cli", "sim", "flight", str(out), "--seed", "5", "--difficulty", "easy",
           "--scale", "0.5", "--control-points", "3", "--frames-per-point", "2", "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return out


def test_roi_holds_the_array_and_most_leds_are_found(flight: Path) -> None:
    scores, summary = evaluate_spots(flight)
    overall = summary["all"]
    assert overall["frames"] == 6 and overall["errors"] == 0 and overall["no_target"] == 0
    assert overall["roi_complete_rate"] == 1.0
    assert overall["recall"] >= 0.8 and overall["precision"] >= 0.8
    assert overall["centroid_median_px"] <= 0.35
    assert any(name.startswith("range ") for name in summary)
    assert all(s.ms_decode > 0 and s.ms_roi_spots > 0 for s in scores)


def test_eval_spots_command_writes_scores(flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "scores.json"
    result = CliRunner().invoke(app, ["eval-spots", str(flight), "--out", str(out), "--limit", "2"])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert len(data["frames"]) == 2 and data["summary"]["all"]["frames"] == 2
    assert "recall" in result.output and "precision" in result.output


def test_eval_spots_without_truth_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / "dataset.json").write_text('{"kind": "lmuav-flight", "version": 1, "camera": {"width": 4, "height": 4, "fx": 1, "fy": 1, "cx": 2, "cy": 2}}')
    (tmp_path / "frames.jsonl").write_text("")
    (tmp_path / "telemetry.jsonl").write_text("")
    result = CliRunner().invoke(app, ["eval-spots", str(tmp_path)])
    assert result.exit_code != 0 and "no truth.jsonl" in str(result.exception)
