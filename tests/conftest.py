"""Shared fixtures: paths to ../shared, a fresh Zenoh router per test on a free loopback port."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")


def _rerun_analytics_off() -> None:
    """rerun reads $XDG_CONFIG_HOME/rerun/analytics.json; tests get one that opts out."""
    import json
    import tempfile

    cfg = Path(tempfile.mkdtemp(prefix="lmuav-test-xdg-"))
    (cfg / "rerun").mkdir()
    (cfg / "rerun" / "analytics.json").write_text(json.dumps({"analytics_enabled": False}))
    os.environ["XDG_CONFIG_HOME"] = str(cfg)


_rerun_analytics_off()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def shared_dir() -> Path:
    return SHARED


@pytest.fixture
def router(monkeypatch: pytest.MonkeyPatch):
    """A Zenoh router in this process on a free 127.0.0.1 port; LMUAV_ROUTER points child processes at it."""
    from services.runtime.bus import ENV_ROUTER, Bus, router_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv(ENV_ROUTER, endpoint)
    bus = Bus(router_config(endpoint), name="test-router")
    yield endpoint
    bus.close()


@pytest.fixture
def lmuav_cli(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch):
    """Run ``lmuav ARGS...`` in this process (no interpreter start): returns (exit code, stdout, stderr)."""
    import sys

    from lmuav.cli import main

    monkeypatch.setenv("COLUMNS", "200")

    def run(*args: str) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["lmuav", *args])
        capsys.readouterr()
        try:
            main()
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
        out, err = capsys.readouterr()
        return code, out, err

    return run
