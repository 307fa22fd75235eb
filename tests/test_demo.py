"""`lmuav demo` end to end on a tiny flight: services as processes, an MCAP recording, Tables 2 and 3."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader


def test_demo_runs_the_chain_over_the_bus_and_prints_the_tables(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "lmuav.cli", "demo", "--out", str(out), "--control-points", "1", "--frames-per-point", "2", "--seed", "11"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    text = " ".join(proc.stdout.split())
    assert "Table 2" in text and "Table 3" in text and "84.44 %" in text and "71.05 %" in text
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(lines) == 2 and all(x["status"] != "error" for x in lines)
    mcaps = list((out / "recordings").glob("*.mcap"))
    assert len(mcaps) == 1
    with mcaps[0].open("rb") as fh:
        topics = {ch.topic for ch in make_reader(fh).get_summary().channels.values()}
    assert {"observer/observer-1/frame", "observer/observer-1/roi", "observer/observer-1/decode"} <= topics
    assert (out / "eval" / "metrics.json").exists()
    assert "control points in view" in text and (out / "gcp.sqlite").exists()
