"""A user mistake given to a finished command gives one readable error line, exit status 2, no traceback."""

from __future__ import annotations

import io
import socket
from pathlib import Path

import pytest

from lmuav.errors import UserError
from lmuav.launcher import _config_endpoints
from services.runtime.bus import BusConfigError, load_config
from tests.conftest import free_port


def _one_line_error(code: int, err: str) -> None:
    assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error:"), err
    assert "Traceback" not in err and ".rs:" not in err, err


@pytest.fixture
def bad_configs(tmp_path: Path) -> dict[str, Path]:
    configs = {
        "malformed": '{mode: "client", connect: {endpoints: [\n',
        "wrong type": '{"mode": 42}\n',
        "unknown field": '{mode: "client", bogus: 1}\n',
    }
    paths = {}
    for name, text in configs.items():
        paths[name] = tmp_path / f"{name.replace(' ', '_')}.json5"
        paths[name].write_text(text)
    (tmp_path / "a_dir.json5").mkdir()
    paths["directory"] = tmp_path / "a_dir.json5"
    return paths


def test_a_bad_zenoh_config_is_one_line_with_line_and_column(bad_configs: dict[str, Path]) -> None:
    expected = {"malformed": "line 2, column 1", "wrong type": "line 1, column 10", "unknown field": "bogus",
                "directory": "not found (a directory)"}
    for name, path in bad_configs.items():
        with pytest.raises(BusConfigError) as info:
            load_config(path)
        text = str(info.value)
        assert text.startswith(str(path)) and expected[name] in text and "\n" not in text, text
        assert ".rs:" not in text and "Message {" not in text, text


def test_up_refuses_a_bad_config_before_starting_anything(bad_configs: dict[str, Path], lmuav_cli) -> None:
    for option in ("--config", "--router-config"):
        for path in bad_configs.values():
            code, out, err = lmuav_cli("up", "--role", "ground", option, str(path))
            _one_line_error(code, err)
            assert "started" not in out + err


def test_up_refuses_a_router_config_whose_endpoint_is_busy(tmp_path: Path, lmuav_cli) -> None:
    port = free_port()
    config = tmp_path / "router.json5"
    config.write_text(f'{{mode: "router", listen: {{endpoints: ["tcp/127.0.0.1:{port}"]}}}}\n')
    assert _config_endpoints(config, "listen") == [f"tcp/127.0.0.1:{port}"]
    with socket.create_server(("127.0.0.1", port)):
        code, _, err = lmuav_cli("up", "--role", "ground", "--router-config", str(config))
    _one_line_error(code, err)
    assert f"tcp/127.0.0.1:{port}" in err and "already listens" in err


def test_led_commands_name_the_port_and_the_problem_in_plain_words(tmp_path: Path, lmuav_cli) -> None:
    regular = tmp_path / "notes.txt"
    regular.write_text("not a tty\n")
    for port, problem in ((tmp_path / "missing", "no such file or directory"), (tmp_path, "is a directory"),
                          (regular, "not a serial port")):
        code, _, err = lmuav_cli("led", "status", str(port))
        _one_line_error(code, err)
        assert err.strip() == f"error: cannot open {port}: {problem}", err


def test_status_table_shows_every_counter_on_a_narrow_terminal() -> None:
    import time

    from rich.console import Console

    from lmuav.launcher import HeartbeatBoard
    from schemas.messages import Heartbeat

    board = HeartbeatBoard()
    counters = {"gcp_control_points": 12, "gcp_rejected": 3, "received": 4567}
    board.on_beat("system/gcp_store/heartbeat", Heartbeat(service="gcp_store", role="ground", pid=42, t=time.time(),
                                                          uptime_s=5, counters=counters))
    console = Console(width=80, record=True, file=io.StringIO())
    console.print(board.table())
    text = console.export_text()
    assert "…" not in text
    column = "".join(line.rsplit("│", 2)[1].strip() for line in text.splitlines() if line.count("│") >= 3)
    assert all(f"{k}={v}" in column for k, v in counters.items()), text


def test_an_output_path_that_cannot_be_written_is_one_line(tmp_path: Path, lmuav_cli) -> None:
    from lmuav.mcaplog import McapLogWriter
    from schemas import keys
    from schemas.messages import TargetTelemetry

    log = tmp_path / "log.mcap"
    with McapLogWriter(log) as writer:
        writer.write(keys.telemetry("v"), TargetTelemetry(vehicle="v", t=1, lon=1, lat=2, h=3), 10**18)
    for out, why in ((tmp_path / "no" / "such" / "dir.out", "No such file or directory"), (tmp_path, "Is a directory")):
        for args in (["mcap", "recover", str(log), "--out", str(out)], ["replay", str(log), "--to-rerun", str(out)],
                     ["viz", "--save", str(out)]):
            code, _, err = lmuav_cli(*args)
            _one_line_error(code, err)
            assert f"{out}: cannot write ({why})" in err, (args, err)


def test_services_run_alone_give_one_line_for_a_bad_config(bad_configs: dict[str, Path], tmp_path: Path) -> None:
    import subprocess
    import sys

    for module in ("services.recorder.service", "services.viz.service", "services.runtime.router"):
        done = subprocess.run([sys.executable, "-m", module, "--config", str(bad_configs["malformed"])],
                              capture_output=True, text=True, timeout=30, cwd=tmp_path)
        assert done.returncode == 2 and done.stderr.startswith("error:"), (module, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1 and "line 2, column 1" in done.stderr, (module, done.stderr)
    assert not (tmp_path / "recordings").exists()


def test_a_bad_key_expression_is_one_line_naming_the_option(tmp_path: Path, lmuav_cli) -> None:
    from services.recorder.recorder import Recorder

    code, _, err = lmuav_cli("viz", "--save", str(tmp_path / "v.rrd"), "--keys", "a//b")
    _one_line_error(code, err)
    assert "--keys 'a//b' is not a valid Zenoh key expression" in err
    with pytest.raises(UserError, match="--exclude 'x//y' is not a valid Zenoh key expression"):
        Recorder(tmp_path, exclude=["x//y"])


def test_gcp_export_refuses_a_negative_accuracy(tmp_path: Path, lmuav_cli) -> None:
    code, _, err = lmuav_cli("gcp", "export", "--format", "pix4d", "--accuracy", "-1", "--db", str(tmp_path / "g"))
    assert code == 2 and "--accuracy" in err and not (tmp_path / "pix4d_gcps.csv").exists()


def test_endpoints_off_loopback_or_malformed_are_refused_before_any_connection(
    tmp_path: Path, lmuav_cli, monkeypatch: pytest.MonkeyPatch
) -> None:
    from services.runtime.bus import client_config, router_config
    from services.runtime.service import ServiceRunner

    for endpoint, words in (("tcp/10.1.1.1:7447", "10.1.1.1 is not a loopback address"),
                            ("tcp/0.0.0.0:7447", "0.0.0.0 is not a loopback address"),
                            ("garbage", "expected PROTOCOL/HOST:PORT")):
        for make in (router_config, client_config):
            with pytest.raises(BusConfigError, match=words):
                make(endpoint)
        monkeypatch.setenv("LMUAV_ROUTER", endpoint)
        code, _, err = lmuav_cli("up", "--role", "ground")
        _one_line_error(code, err)
        assert words in err and "already listens" not in err
    assert router_config("tcp/127.0.0.1:7447")["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    with pytest.raises(UserError, match="service id 'a/b'"):
        ServiceRunner("a/b", "ground", bus=None)  # type: ignore[arg-type]


def test_a_directory_given_for_a_file_is_named_as_such(tmp_path: Path, lmuav_cli) -> None:
    (tmp_path / "flight").mkdir()
    (tmp_path / "flight" / "results.jsonl").write_text("")
    for args, words in ((["mcap", "info", str(tmp_path)], "a directory, not a file"),
                        (["mcap", "recover", str(tmp_path)], "a directory, not a file"),
                        (["replay", str(tmp_path)], "a directory, not a file"),
                        (["gcp", "ingest", str(tmp_path / "flight"), "--db", str(tmp_path / "g.sqlite")],
                         f"did you mean {tmp_path / 'flight' / 'results.jsonl'}?")):
        code, _, err = lmuav_cli(*args)
        _one_line_error(code, err)
        assert words in err, err


def test_negative_waits_are_usage_errors(tmp_path: Path, lmuav_cli) -> None:
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")
    for args in (["replay", str(log), "--settle", "-1"], ["status", "--wait", "-1"]):
        code, _, err = lmuav_cli(*args)
        assert code == 2 and "Invalid value" in err and "Traceback" not in err, err
