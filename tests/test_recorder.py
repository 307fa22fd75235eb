"""Recorder service -> MCAP -> reader, schema check, rotation, and salvage after kill -9."""

from __future__ import annotations

import base64
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from lmuav import mcaplog
from schemas import keys
from schemas.messages import CameraFrame, TargetTelemetry
from services.recorder.recorder import Recorder
from services.runtime.bus import Bus


def _start_recorder(out: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.recorder.service", "--out-dir", str(out), *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def _wait_recording(bus: Bus, proc: subprocess.Popen[str]) -> None:
    """Until the recorder's heartbeat arrives (its subscription is declared before its first beat)."""
    seen = threading.Event()
    bus.subscribe(keys.heartbeat("recorder"), lambda _k, m: m.pid == proc.pid and seen.set())
    if not seen.wait(15):
        raise AssertionError(proc.stdout.read() if proc.poll() is not None else "recorder sent no heartbeat")
    time.sleep(0.3)  # the route from publisher to recorder through the router


def _telemetry(i: int) -> TargetTelemetry:
    return TargetTelemetry(vehicle="lmuav-1", t=1.7e9 + i, lon=114.3, lat=30.5, h=50.0 + i, yaw=float(i))


def test_recorder_round_trip_with_schema_check(router: str, tmp_path: Path) -> None:
    frames = [
        CameraFrame(vehicle="obs-1", frame=f"frames/{i:04d}.jpg", index=i, t=1.7e9 + i, encoding="jpeg",
                    image=bytes(range(256)) * (i + 1) * (400 if i == 4 else 1))
        for i in range(5)
    ]  # the last one is large enough to travel through shared memory, header apart
    with Bus() as bus:
        proc = _start_recorder(tmp_path, "--flush-s", "0.2")
        _wait_recording(bus, proc)
        for i in range(20):
            bus.publish(keys.telemetry("lmuav-1"), _telemetry(i))
            if i < len(frames):
                bus.publish(keys.frame("obs-1"), frames[i])
            bus.session.put(keys.telemetry("lmuav-1"), b"not an envelope")
            bus.session.put("somewhere/else", b"no schema for this key")
            time.sleep(0.01)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(5) == 0

    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    recorded = list(mcaplog.iter_recorded(files[0], topics=["lmuav/**", "observer/**"]))
    assert [m for k, _, m in recorded if k == keys.telemetry("lmuav-1")] == [_telemetry(i) for i in range(20)]
    assert [m for k, _, m in recorded if k == keys.frame("obs-1")] == frames
    times = [t for _, t, _ in recorded]
    assert times == sorted(times) and times[0] > 1.7e18

    with open(files[0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and all(c.compression == "zstd" for c in summary.chunk_indexes)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            mtype = mcaplog.message_type_for_schema(schema.name)
            assert mtype is not None and channel.topic.split("/")[0] in ("lmuav", "observer", "system")
            json_schema = json.loads(schema.data)
            assert json_schema == mtype.json_schema()
            jsonschema.validate(json.loads(message.data), json_schema)
            if mtype is CameraFrame:
                assert json_schema["properties"]["image"]["contentEncoding"] == "base64"
                body = json.loads(message.data)
                assert base64.b64decode(body["image"]) == frames[body["index"]].image
    info = mcaplog.info(files[0])
    assert info.complete and info.topics[keys.telemetry("lmuav-1")].count == 20
    assert "somewhere/else" not in info.topics


def test_kill_9_then_recover_keeps_all_but_the_last_second(router: str, tmp_path: Path) -> None:
    sent_at: list[float] = []
    with Bus() as bus:
        proc = _start_recorder(tmp_path)  # default flush every 0.5 s
        _wait_recording(bus, proc)
        t_end = time.monotonic() + 2.5
        i = 0
        # at least 2.5 s and 200 messages: on a loaded machine the 10 ms sleeps stretch (84 in the window, load 15)
        while time.monotonic() < t_end or i < 200:
            bus.publish(keys.telemetry("lmuav-1"), _telemetry(i))
            sent_at.append(time.monotonic())
            i += 1
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        proc.wait(5)
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    assert not mcaplog.info(files[0]).complete  # no summary: it really was cut off

    out = tmp_path / "recovered.mcap"
    result = subprocess.run(
        [sys.executable, "-m", "lmuav.cli", "mcap", "recover", str(files[0]), "--out", str(out)],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    heights = [m.h for k, _, m in mcaplog.iter_recorded(out) if k == keys.telemetry("lmuav-1")]
    must_have = sum(t < killed_at - 1.0 for t in sent_at)
    assert must_have > 100
    assert heights == [50.0 + j for j in range(len(heights))]  # a prefix, nothing out of order or doubled
    assert len(heights) >= must_have, f"{len(heights)} recovered, {must_have} sent more than 1 s before the kill"


def test_recorder_rotates_by_size_and_keeps_every_message(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path, max_bytes=4_000, flush_s=0.05)
    for i in range(300):
        recorder.offer(keys.telemetry("lmuav-1"), _telemetry(i).to_wire(), 0)
        if i % 20 == 0:
            time.sleep(0.06)
    recorder.close(timeout_s=5)
    assert len(recorder.files) >= 3
    heights = [m.h for path in recorder.files for _, _, m in mcaplog.iter_recorded(path)]
    assert heights == [50.0 + i for i in range(300)]
    assert all(mcaplog.info(path).complete for path in recorder.files)


def test_mcap_info_table_and_clear_errors(tmp_path: Path, lmuav_cli) -> None:
    path = tmp_path / "log.mcap"
    with mcaplog.McapLogWriter(path) as writer:
        for i in range(7):
            writer.write(keys.telemetry("lmuav-1"), _telemetry(i), 1_765_000_000 * 10**9 + i * 10**8)
    code, out, err = lmuav_cli("mcap", "info", str(path))
    assert code == 0, err
    assert "lmuav/lmuav-1/telemetry" in out and "lmuav.TargetTelemetry.v1" in out
    assert "7 messages" in out and "2025-12-06 05:46:40.000 UTC" in out and "(0.600 s)" in out
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    for args in (["info", str(text)], ["recover", str(text)], ["info", str(tmp_path / "missing.mcap")]):
        code, _, err = lmuav_cli("mcap", *args)
        assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error:"), err
    assert not (tmp_path / "notes.recovered.mcap").exists()


def test_recover_salvages_the_complete_messages_of_a_cut_off_chunk(tmp_path: Path) -> None:
    path = tmp_path / "one-chunk.mcap"
    with mcaplog.McapLogWriter(path) as writer:  # never flushed: all 3000 messages in one chunk
        for i in range(3000):
            writer.write(keys.telemetry("lmuav-1"), _telemetry(i), 10**18 + i)
    data = path.read_bytes()
    previous = 0
    for fraction in (0.15, 0.3, 0.6, 0.999):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        report = mcaplog.recover(cut, tmp_path / "out.mcap")
        heights = [m.h for _, _, m in mcaplog.iter_recorded(tmp_path / "out.mcap")]
        assert not report.complete and "truncated" in (report.problem or "")
        assert heights == [50.0 + i for i in range(len(heights))] and len(heights) == report.messages
        assert len(heights) >= previous
        previous = len(heights)
        assert heights, f"nothing salvaged from {fraction:.0%} of the file"
    assert previous == 3000


def test_a_recording_still_being_written_reads_up_to_its_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    writer = mcaplog.McapLogWriter(path)
    for i in range(10):
        writer.write(keys.telemetry("lmuav-1"), _telemetry(i), 10**18 + i)
    writer.flush()
    writer.write(keys.telemetry("lmuav-1"), _telemetry(10), 10**18 + 10)  # not flushed yet
    assert [m.h for _, _, m in mcaplog.iter_recorded(path)] == [50.0 + i for i in range(10)]
    writer.close()
    assert len(list(mcaplog.iter_recorded(path))) == 11


def test_a_damaged_chunk_is_skipped_and_the_chunks_after_it_salvaged(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    with mcaplog.McapLogWriter(path, chunk_size=2000) as writer:
        for i in range(300):
            writer.write(keys.telemetry("lmuav-1"), _telemetry(i), 10**18 + i)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 4
    bad = chunks[1]
    middle = bad.chunk_start_offset + bad.chunk_length // 2
    data[middle:middle + 32] = bytes(b ^ 0xA5 for b in data[middle:middle + 32])
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    info = mcaplog.info(damaged)
    assert not info.complete and "1 damaged chunk(s) skipped" in (info.problem or "")
    report = mcaplog.recover(damaged, tmp_path / "out.mcap")
    heights = [m.h for _, _, m in mcaplog.iter_recorded(tmp_path / "out.mcap")]
    assert len(heights) == report.messages
    lost = {50.0 + i for i in range(300)} - set(heights)
    assert 0 < len(lost) < 300 // len(chunks) * 2 and max(heights) == 50.0 + 299  # only that chunk is lost
    with pytest.raises(mcaplog.McapFileError, match="damaged MCAP file"):  # read through the index
        list(mcaplog.iter_recorded(damaged))
