"""Shared fixtures: paths to ../shared, a fresh Zenoh router per test on a free loopback port, a small video clip."""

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
def video_clip(tmp_path: Path) -> Path:
    """A 64x48 MJPG clip at 10 fps: five flat frames of grey 0, 40, 80, 120, 160."""
    import cv2
    import numpy as np

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    return path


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
