"""The matcher ablation (paper Table 1) on a small simulated flight: real files, real spot detector, truth spots."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from rich.console import Console

from schemas.dataset import FlightTruth
from schemas.led_template import load_template
from schemas.messages import LightSpot, RoiResult
from services.matcher.ablation import CEILING, CONFIGS, PAPER_ACCURACY, ablation_rows, print_ablation
from services.matcher.synthetic import random_view


def test_ablation_rows_on_synthetic_frames() -> None:
    template = load_template()
    rng = np.random.default_rng(41)
    rois = []
    for k in range(12):
        view = random_view(template.xy_units(), rng, tilt_deg=(0, 25), n_extra=(0, 5))
        truth = FlightTruth(
            frame=f"frames/{k:04d}.jpg",
            vehicle="lmuav-1",
            in_view=True,
            center_px=tuple(view.center_px),
            leds_px=[tuple(p) for p in view.truth_px],
        )
        spots = [LightSpot(x=x, y=y, area=4.0, peak=250.0, mean=200.0, bbox=(0, 0, 1, 1)) for x, y in view.spots_px]
        rois.append((truth, RoiResult(observer="o", vehicle="lmuav-1", frame=truth.frame, t=0.0, status="ok", spots=spots)))
    rows = {r.method: r for r in ablation_rows(rois, template)}
    assert set(rows) == {CEILING, *CONFIGS}
    assert all(r.total == 12 * template.n_leds and r.frames == 12 for r in rows.values())
    assert rows[CEILING].accuracy == 1.0
    full = rows["ours (full)"]
    assert full.accuracy >= 0.98 and full.symmetric == 0 and full.center_median_px < 0.3
    for name, paper in PAPER_ACCURACY.items():
        assert rows[name].paper == paper and rows[name].accuracy <= full.accuracy


def test_print_ablation_on_a_simulated_flight(tmp_path: Path) -> None:
    out = tmp_path / "flight"
    subprocess.run(
        [sys.executable, "-m", "lmuav.cli", "sim", "flight", str(out), "--seed", "7", "--difficulty", "easy",
         "--scale", "0.5", "--range", "30,60", "--control-points", "2", "--frames-per-point", "1", "--quiet"],
        check=True,
        capture_output=True,
    )  # fmt: skip
    console = Console(record=True, width=200)
    rows = print_ablation(out, console)
    text = console.export_text()
    assert "Table 1. Graph matching ablation: spots the ROI detector finds" in text
    assert "truth LEDs + the simulator's distractors" in text
    truth_rows = {r.method: r for r in rows["truth"]}
    assert truth_rows["ours (full)"].frames >= 1
    assert truth_rows["ours (full)"].accuracy == 1.0
    detected = {r.method: r for r in rows["detected"]}
    ceiling = detected[CEILING]
    # at this small scale the detector merges LEDs, so no frame may reach 19 spots; the rows still agree
    assert all(r.frames == ceiling.frames and r.total == ceiling.total for r in detected.values())
