"""LED template files: the project's default equals the spec's, and broken files name file and problem."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from schemas.led_template import DEFAULT_TEMPLATE_PATH, TemplateError, load_template


def test_default_is_the_spec_template(shared_dir: Path) -> None:
    ours = json.loads(DEFAULT_TEMPLATE_PATH.read_text())
    spec = json.loads((shared_dir / "spec" / "led_template.json").read_text())
    assert ours == spec
    t = load_template(None)
    assert t.n_leds == 19 and t.leds[0].role == "direction" and t.lever_arm_m == (0.0, 0.0, 0.0)
    assert t.min_spacing_units() == pytest.approx(1.0, abs=1e-5)
    assert load_template("lmuav-x4-19") is t


def _variant(tmp_path: Path, change) -> Path:
    data = json.loads(DEFAULT_TEMPLATE_PATH.read_text())
    change(data)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(data))
    return path


def test_lever_arm_is_read(tmp_path: Path) -> None:
    path = _variant(tmp_path, lambda d: d.update(lever_arm_m=[0.0, 0.05, -0.12]))
    assert load_template(path).lever_arm_m == (0.0, 0.05, -0.12)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda d: d.update(lever_arm_m=[0, 120, 0]), "lever_arm_m"),
        (lambda d: d.update(lever_arm_m=[0, 0]), "lever_arm_m"),
        (lambda d: d["leds"][3].update(index=4), "indices must be 0..18"),
        (lambda d: d["leds"][0].update(role="data"), "index 0 must be the direction LED"),
        (lambda d: d["leds"][5].update(digit=7), "carries digit 7"),
        (lambda d: d["leds"][2].update(xy=d["leds"][1]["xy"]), "share a position"),
        (lambda d: d.update(unit_m=0), "unit_m"),
    ],
)
def test_broken_templates_name_file_and_problem(tmp_path: Path, change, words) -> None:
    path = _variant(tmp_path, change)
    with pytest.raises(TemplateError, match=words) as err:
        load_template(path)
    assert str(path) in str(err.value)


def test_missing_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(TemplateError, match="no such LED template file"):
        load_template(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(TemplateError, match="not a readable JSON file"):
        load_template(bad)
