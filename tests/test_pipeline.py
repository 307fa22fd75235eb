"""`lmuav decode` on a small simulated flight: in-process workers and over the bus; bad frames become error lines."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from lmuav.datasets import FlightDataset
from schemas.results import DecodeResultLine

FIELDS = set(DecodeResultLine.model_fields)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("flight") / "ds"
    proc = subprocess.run(
        [sys.executable, "-m", "lmuav.cli", "sim", "flight", str(out), "--seed", "7", "--control-points", "2",
         "--frames-per-point", "2", "--scale", "0.5", "--quiet"],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return out


def _decode(dataset: Path, out: Path, *extra: str) -> tuple[subprocess.CompletedProcess, list[dict]]:
    proc = subprocess.run(
        [sys.executable, "-m", "lmuav.cli", "decode", str(dataset), "--out", str(out), *extra],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    lines = [json.loads(x) for x in out.read_text().splitlines()] if out.exists() else []
    return proc, lines


def _check_lines(dataset: Path, lines: list[dict]) -> None:
    ds = FlightDataset.load(dataset)
    vehicles = sorted({t.vehicle for t in ds.telemetry})
    assert [(x["frame"], x["vehicle"]) for x in lines] == [(f.frame, v) for f in ds.frames for v in vehicles]
    for x in lines:
        assert set(x) == FIELDS
        DecodeResultLine.model_validate(x)
        assert len(x["nodes_px"]) == 19 and x["ms"] >= 0
        if x["status"] != "decoded":
            assert x["sequence"] is None and not x["accepted"]
        if x["check_ok"] is False:
            assert not x["accepted"]


def test_in_process_workers_and_bus_give_spec_lines(flight: Path, tmp_path: Path) -> None:
    proc, lines = _decode(flight, tmp_path / "workers.jsonl", "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    _check_lines(flight, lines)
    truth = {(t.frame, t.vehicle): t for t in FlightDataset.load(flight).truth}
    for x in lines:
        if not truth[(x["frame"], x["vehicle"])].in_view:
            assert x["status"] == "no_target" and not x["accepted"]
    proc, bus_lines = _decode(flight, tmp_path / "bus.jsonl", "--bus")
    assert proc.returncode == 0, proc.stderr
    _check_lines(flight, bus_lines)
    assert [x["frame"] for x in bus_lines] == [x["frame"] for x in lines]
    assert {x["status"] for x in bus_lines} <= {"decoded", "too_few_leds", "no_target"}


def test_broken_frame_is_an_error_line_and_the_run_goes_on(flight: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(flight, broken)
    first = FlightDataset.load(broken).frames[0].frame
    data = (broken / first).read_bytes()
    (broken / first).write_bytes(data[: len(data) // 3])
    proc, lines = _decode(broken, tmp_path / "r.jsonl", "--workers", "1")
    assert proc.returncode == 1
    _check_lines(broken, lines)
    assert lines[0]["status"] == "error" and "truncated" in lines[0]["reason"]
    assert all(x["status"] != "error" for x in lines[1:])


def test_missing_dataset_is_one_clear_line(tmp_path: Path) -> None:
    proc, _ = _decode(tmp_path / "nope", tmp_path / "r.jsonl")
    assert proc.returncode == 2 and "not a dataset folder" in " ".join(proc.stderr.split())
    assert "Traceback" not in proc.stderr


def test_decode_connects_to_services_started_by_lmuav_up(flight: Path, tmp_path: Path, monkeypatch) -> None:
    from conftest import free_port

    monkeypatch.setenv("LMUAV_ROUTER", f"tcp/127.0.0.1:{free_port()}")
    up = subprocess.Popen([sys.executable, "-m", "lmuav.cli", "up", "--role", "observer"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc, lines = _decode(flight, tmp_path / "up.jsonl", "--bus", "--connect")
        assert proc.returncode == 0, proc.stderr
        _check_lines(flight, lines)
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(15)
    proc, _ = _decode(flight, tmp_path / "none.jsonl", "--connect")
    assert proc.returncode == 2 and "--connect goes with --bus" in proc.stderr


def test_a_revision_replaces_the_first_pass_lines_and_an_interrupted_run_keeps_them(tmp_path: Path) -> None:
    from lmuav.decode_cli import write_results
    from lmuav.pipeline import Revision, error_result

    def line(frame: str, reason: str):
        return error_result(frame, "lmuav-1", reason, 19)

    out = tmp_path / "results.jsonl"
    first = [[line("frames/0001.jpg", "first")], [line("frames/0002.jpg", "first")]]
    counts = write_results(out, [*first, Revision([[line("frames/0001.jpg", "final")], [line("frames/0002.jpg", "final")]])], 2, "t")
    assert [json.loads(x)["reason"] for x in out.read_text().splitlines()] == ["final", "final"]
    assert counts["error"] == 2 and list(tmp_path.iterdir()) == [out]

    def interrupted():
        yield first[0]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_results(out, interrupted(), 2, "t")
    assert [json.loads(x)["reason"] for x in out.read_text().splitlines()] == ["first"]
