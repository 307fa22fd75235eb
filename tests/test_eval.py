"""The scorer rules of shared/spec/results.md on hand-made truth and results."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lmuav.evaluate import evaluate, load_results, load_truth

SEQ = "0102231110210331322"
LEDS = [[100.0 + 10 * i, 200.0] for i in range(19)]  # smallest spacing 10 px -> tolerance 3.5 px


def _truth(frame: str, in_view: bool = True, range_m: float = 60.0, tags=None) -> dict:
    return {
        "frame": frame, "vehicle": "lmuav-1", "in_view": in_view, "sequence": SEQ if in_view else None,
        "lon": 113.9065789, "lat": 29.7940173, "h": 158.57, "center_px": [190.0, 200.0],
        "leds_px": LEDS if in_view else [None] * 19, "range_m": range_m, "tags": tags or {"terrain": "urban"},
    }  # fmt: skip


def _result(frame: str, status="decoded", sequence=SEQ, check_ok=True, accepted=True, nodes=None, lon=113.9065789) -> dict:
    decoded = status == "decoded"
    return {
        "frame": frame, "vehicle": "lmuav-1", "status": status, "leds_detected": 19 if decoded else 5,
        "roi": [0, 0, 10, 10], "nodes_px": nodes or (LEDS if decoded else [None] * 19),
        "sequence": sequence if decoded else None, "check_ok": check_ok if decoded else None,
        "accepted": accepted if decoded else False, "lon": lon if decoded else None,
        "lat": 29.7940173 if decoded else None, "h": 158.57 if decoded else None,
        "center_px": [190.0, 200.0] if decoded else None, "reason": None, "ms": 10.0,
    }  # fmt: skip


def _write(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.fixture
def scored(tmp_path: Path):
    wrong_low = SEQ[:-1] + "3"  # a low-order error that still fails the check (sum changes)
    wrong_pass = SEQ[0] + "2" + SEQ[2:6] + "1" + SEQ[7:]  # +1 and -1: passes mod 4
    assert wrong_pass[1:] != SEQ[1:]
    nodes = [list(p) for p in LEDS]
    nodes[3] = [nodes[3][0] + 3.0, nodes[3][1]]  # within 3.5 px: right
    nodes[4] = [nodes[4][0] + 4.0, nodes[4][1]]  # beyond: wrong
    truth = [_truth(f"f{i}") for i in range(8)] + [_truth("out", in_view=False)]
    truth[7] = _truth("f7", range_m=150.0, tags={"terrain": "hilly"})
    results = [
        _result("f0"),
        _result("f1", nodes=nodes),
        _result("f2", sequence=wrong_low, check_ok=False, accepted=False),
        _result("f3", sequence=wrong_pass, check_ok=True, accepted=False),
        _result("f4", check_ok=True, accepted=False),
        _result("f5", status="too_few_leds"),
        # f6: no line at all
        _result("f7", lon=113.9065789 + 1e-6),  # accepted, sequence right, position 10 cm off
        _result("out", status="no_target"),
    ]
    t = _write(tmp_path / "truth.jsonl", truth)
    r = _write(tmp_path / "results.jsonl", results)
    return evaluate(load_truth(t), load_results(r))


def test_tables_follow_the_scorer_rules(scored):
    c = scored["check_ok"]["counts"]
    assert c == {"N_all": 8, "N_valid": 6, "N_success": 4, "N_pass": 5, "N_correct_pass": 4}
    a = scored["accepted"]["counts"]
    assert a == {"N_all": 8, "N_valid": 6, "N_success": 4, "N_pass": 3, "N_correct_pass": 3}
    m = scored["check_ok"]["metrics"]
    assert m["R_valid"] == pytest.approx(6 / 8) and m["Acc_seq"] == pytest.approx(4 / 6)
    assert m["Acc_pass"] == pytest.approx(4 / 5) and m["Acc_final"] == pytest.approx(4 / 6)
    assert scored["accepted"]["metrics"]["Acc_pass"] == pytest.approx(1.0)
    assert scored["status_counts"] == {"decoded": 6, "too_few_leds": 1, "missing": 1}
    assert scored["out_of_view"] == {"n": 1, "decoded": 0, "accepted": 0}


def test_node_accuracy_and_position_errors(scored):
    assert scored["node_accuracy"] == pytest.approx((6 * 19 - 1) / (6 * 19))
    pe = scored["position_error"]["accepted"]
    assert pe["n"] == 3 and pe["median_m"] == pytest.approx(0.0, abs=1e-6)
    assert pe["max_m"] == pytest.approx(0.0967, abs=0.005)  # 1e-6 deg of longitude at 29.8 deg N


def test_breakdowns_by_range_and_condition(scored):
    assert set(scored["by_range"]) == {"50-80 m", "140-170 m"}
    assert scored["by_range"]["140-170 m"]["check_ok"]["counts"]["N_all"] == 1
    assert scored["by_condition"]["terrain"]["hilly"]["accepted"]["counts"]["N_correct_pass"] == 1
    assert scored["by_condition"]["terrain"]["urban"]["check_ok"]["counts"]["N_all"] == 7


def test_losses_count_every_in_view_frame_once(scored):
    assert scored["losses"]["frames"] == {
        "accepted right": 3,
        "no result line": 1,
        "not decoded: LEDs unmatched (spots, matcher)": 1,
        "right, refused: other": 1,
        "wrong, refused: check failed": 1,
        "wrong, refused: check passed": 1,
    }
    # f2's last digit and f3's digit 1 (its digit 6 is a 1 already)
    assert scored["losses"]["wrong_symbols_by_led"] == {"1": 1, "18": 1}


def test_losses_name_the_refusing_gates_and_hidden_leds(tmp_path: Path):
    hidden = [None, None, *LEDS[2:]]
    truth = [_truth("f0"), _truth("f1"), _truth("f2"), _truth("f3"), _truth("f4")]
    truth[3]["leds_px"] = hidden
    filled = _result("f1", check_ok=None, accepted=False)
    filled["reason"] = "code wrong with probability 0.0300 > 0.015 (least sure: symbol 4); LED match uncertain (0.70 < 0.80)"
    repaired = _result("f2", check_ok=False, accepted=False)
    repaired["reason"] = "check digit mismatch (shown 0, data give 1); symbol 0 (confidence 0.40) repaired from 0 to 1"
    wrong = _result("f4", sequence=SEQ[0] + "2" + SEQ[2:6] + "1" + SEQ[7:])
    rows = [_result("f0"), filled, repaired, _result("f3", status="too_few_leds"), wrong]
    metrics = evaluate(load_truth(_write(tmp_path / "t.jsonl", truth)), load_results(_write(tmp_path / "r.jsonl", rows)))
    assert metrics["losses"]["frames"] == {
        "ACCEPTED WRONG": 1,
        "accepted right": 1,
        "not decoded: >= 2 LEDs hidden": 1,
        "right, refused: LED match + code error (filled)": 1,
        "right, refused: check failed": 1,
    }


def test_eval_command_writes_metrics_and_plots(tmp_path: Path, scored):
    ds = tmp_path / "ds"
    ds.mkdir()
    _write(ds / "truth.jsonl", [_truth("f0"), _truth("f1", range_m=120.0)])
    _write(ds / "results.jsonl", [_result("f0"), _result("f1", check_ok=False, accepted=False)])
    proc = subprocess.run([sys.executable, "-m", "lmuav.cli", "eval", str(ds)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "Table 2" in proc.stdout and "Table 3" in proc.stdout and "84.44 %" in proc.stdout
    assert "where the in-view frames end" in proc.stdout and "wrong, refused" not in proc.stdout
    metrics = json.loads((ds / "eval" / "metrics.json").read_text())
    assert metrics["check_ok"]["counts"]["N_pass"] == 1
    for png in ("accuracy_vs_range.png", "accuracy_vs_condition.png"):
        assert (ds / "eval" / png).read_bytes()[:4] == b"\x89PNG"


def test_bad_results_file_is_one_clear_line(tmp_path: Path):
    ds = tmp_path / "ds"
    ds.mkdir()
    _write(ds / "truth.jsonl", [_truth("f0")])
    (ds / "results.jsonl").write_text('{"frame": "f0"}\n')
    proc = subprocess.run([sys.executable, "-m", "lmuav.cli", "eval", str(ds)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "results.jsonl:1" in proc.stderr and "Traceback" not in proc.stderr
