"""Refitting the symbol error model: the fit recovers a known model, the JSON round-trips, a bad file is one clear error."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from benchmarks.bench_fit_symbol_errors import SymbolRows, fit_error_model
from benchmarks.bench_fit_symbol_errors import main as fit_main
from lmuav.errors import UserError
from services.colour.decode import DecodeConfig
from services.colour.reliability import FEATURES, N_COLOURS, SymbolErrorModel, symbol_error_features

KNOWN = SymbolErrorModel(
    intercept=(0.5, 1.5, -0.5, 1.0),
    confidence_slope=(-0.6, -1.4, -1.2, -1.3),
    log_spacing=-0.3,
    arm_tip=1.2,
    arm_tip_log_spacing=-0.6,
    hue_agrees=-0.5,
    weak_others=0.15,
    white_tip_beside_light=1.0,
    white_glow=3.0,
    white_radius=2.0,
    white_radius_green=3.0,
    streak=0.8,
    coloured_washout=1.5,
    washout_without_white=1.0,
    colours_missing=0.4,
    confusion=((0.0, 0.2, 0.6, 0.2), (0.4, 0.0, 0.4, 0.2), (0.5, 0.1, 0.0, 0.4), (0.3, 0.2, 0.5, 0.0)),
)


def simulated_rows(model: SymbolErrorModel, frames: int, seed: int) -> SymbolRows:
    """Frames of 19 symbols whose wrong readings are drawn from ``model`` (true colour from its confusion table)."""
    rng = np.random.default_rng(seed)
    parts = []
    for k in range(frames):
        read = rng.integers(0, N_COLOURS, 19) if rng.random() < 0.8 else rng.integers(1, N_COLOURS, 19)  # some lack white
        confidence = 1.0 - rng.beta(0.6, 3.0, 19)
        tip = np.isin(np.arange(19), (4, 5, 9, 13, 14, 18))
        features = symbol_error_features(
            read, confidence, rng.random(19) < 0.7, tip, float(rng.uniform(3.0, 40.0)), bool(rng.random() < 0.3), model,
            float(rng.uniform(0.0, 0.4)), rng.uniform(0.0, 1.0, 19), rng.integers(1, 4, 19), float(rng.uniform(0.0, 0.5)),
        )
        wrong = rng.random(19) < model.rates(features)
        true = read.copy()
        for i in np.flatnonzero(wrong):
            true[i] = rng.choice(N_COLOURS, p=model.confusion[read[i]])
        parts.append(SymbolRows(features, read, true, np.zeros(19, int), np.full(19, k)))
    return SymbolRows.concat(parts)


def test_fit_recovers_a_known_model() -> None:
    rows = simulated_rows(KNOWN, 2500, seed=7)
    assert 2000 < rows.wrong.sum() < 20000
    fitted = fit_error_model(rows, SymbolErrorModel(), c=1e4)
    error = np.abs(fitted.coefficients() - KNOWN.coefficients())
    assert error.max() < 0.35, dict(zip(FEATURES, error.round(3).tolist(), strict=True))
    assert np.abs(fitted.rates(rows.features) - KNOWN.rates(rows.features)).mean() < 0.01
    assert np.abs(np.asarray(fitted.confusion) - np.asarray(KNOWN.confusion)).max() < 0.05
    # what the fit leaves alone stays the base model's
    assert fitted.shared_light == SymbolErrorModel().shared_light


def test_colour_never_read_wrong_keeps_its_confusion_row() -> None:
    rows = simulated_rows(KNOWN, 300, seed=8)
    blue_right = (rows.read == 3) & rows.wrong
    rows.true[blue_right] = 3
    assert fit_error_model(rows, SymbolErrorModel()).confusion[3] == SymbolErrorModel().confusion[3]


def test_json_round_trip_and_partial_file(tmp_path: Path) -> None:
    path = tmp_path / "model.json"
    model = replace(KNOWN, shared_light=0.1)
    path.write_text(model.to_json())
    assert SymbolErrorModel.from_json(path) == model
    path.write_text(json.dumps({"kind": "lmuav-symbol-error-model", "arm_tip": 2.0}))
    assert SymbolErrorModel.from_json(path) == replace(SymbolErrorModel(), arm_tip=2.0)
    # what --error-model gives the decoder (lmuav decode and the colour service alike)
    assert DecodeConfig.with_error_model_file(path) == DecodeConfig(error_model=replace(SymbolErrorModel(), arm_tip=2.0))
    assert DecodeConfig.with_error_model_file(None) == DecodeConfig()


@pytest.mark.parametrize(
    ("text", "says"),
    [
        (None, "error model file not found"),
        ("{not json", "not valid JSON"),
        ('{"arm_tip": 1.0}', "not a symbol error model"),
        ('{"kind": "lmuav-symbol-error-model", "arm_tips": 1.0}', "unknown key 'arm_tips'"),
        ('{"kind": "lmuav-symbol-error-model", "intercept": [1, 2, 3]}', "key 'intercept': expected a list of 4"),
        ('{"kind": "lmuav-symbol-error-model", "log_spacing": "high"}', "key 'log_spacing': expected a finite number"),
    ],
)
def test_bad_model_file_is_one_clear_error(tmp_path: Path, text: str | None, says: str) -> None:
    path = tmp_path / "model.json"
    if text is not None:
        path.write_text(text)
    with pytest.raises(UserError, match=says) as caught:
        SymbolErrorModel.from_json(path)
    assert str(caught.value).startswith(str(path))


def test_decode_with_a_bad_error_model_exits_with_one_line(tmp_path: Path, lmuav_cli) -> None:
    bad = tmp_path / "model.json"
    bad.write_text("[]")
    code, _, err = lmuav_cli("decode", str(tmp_path), "--error-model", str(bad))
    assert code == 2
    assert err.strip().count("\n") == 0 and "not a symbol error model" in err


def test_fit_script_needs_flights_with_truth(tmp_path: Path) -> None:
    assert fit_main([]) == 0
    assert fit_main(["--flights", str(tmp_path)]) == 2


def test_colour_service_with_a_bad_error_model_exits_with_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "model.json"
    bad.write_text('{"kind": "lmuav-symbol-error-model", "log_spacing": "high"}')
    proc = subprocess.run([sys.executable, "-m", "services.colour.service", "--error-model", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "log_spacing" in proc.stderr and str(bad) in proc.stderr


def test_decode_over_the_bus_hands_the_error_model_to_the_colour_service(tmp_path: Path) -> None:
    from lmuav.bus_chain import chain_specs

    specs = {s.name: s for s in chain_specs(["lmuav-1"], None, tmp_path / "model.json")}
    assert specs["colour"].args[-2:] == ("--error-model", str((tmp_path / "model.json").resolve()))
    assert "--error-model" not in {s.name: s for s in chain_specs(["lmuav-1"], None)}["colour"].args
