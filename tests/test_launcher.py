"""`lmuav up` starts a role's services as OS processes, restarts a killed one, stops all on Ctrl-C."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from lmuav.errors import UserError
from lmuav.launcher import ROLE_SERVICES, ROUTER, Launcher, ServiceSpec, services_for_role, wait_for_endpoint
from schemas.messages import Heartbeat
from services.runtime.bus import Bus, client_config
from tests.conftest import free_port

LMUAV = [sys.executable, "-m", "lmuav.cli"]


def test_every_role_starts_the_router_first_and_names_are_unique() -> None:
    for role in (*ROLE_SERVICES, "all"):
        specs = services_for_role(role)
        assert specs[0] == ROUTER
        assert len({s.name for s in specs}) == len(specs)
    assert {s.name for s in services_for_role("all")} >= {s.name for r in ROLE_SERVICES.values() for s in r}
    with pytest.raises(UserError, match="unknown role"):
        services_for_role("tractor")


def test_unknown_role_service_or_config_is_one_line_error(tmp_path: Path, lmuav_cli) -> None:
    for args in (["--role", "tractor"], ["--role", "ground", "--only", "coffee"],
                 ["--role", "ground", "--config", str(tmp_path / "nope.json5")]):
        code, _, err = lmuav_cli("up", *args)
        assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error:"), err


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_up_restarts_a_killed_service_and_ctrl_c_stops_all(
    tmp_path: Path, lmuav_cli, monkeypatch: pytest.MonkeyPatch
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "LMUAV_ROUTER": endpoint}
    up = subprocess.Popen(
        [*LMUAV, "up", "--role", "ground", "--only", "recorder", "--log-dir", "logs"], cwd=tmp_path, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        assert wait_for_endpoint(endpoint, 15), "the launcher's router never listened"
        pids: dict[str, set[int]] = {"recorder": set(), "router": set()}
        changed = threading.Condition()

        def on_beat(_key: str, beat: Heartbeat) -> None:
            with changed:
                pids.setdefault(beat.service, set()).add(beat.pid)
                changed.notify_all()

        with Bus(client_config(endpoint)) as bus:
            bus.subscribe("system/*/heartbeat", on_beat, Heartbeat)
            with changed:
                assert changed.wait_for(lambda: pids["recorder"] and pids["router"], 15), pids
            first = next(iter(pids["recorder"]))
            os.kill(first, signal.SIGKILL)
            with changed:
                assert changed.wait_for(lambda: len(pids["recorder"]) == 2, 10), "recorder was not restarted"

            monkeypatch.setenv("LMUAV_ROUTER", endpoint)
            code, _, err = lmuav_cli("up", "--role", "ground")
            assert code == 2 and "already listens on" in err, err

            status = subprocess.run([*LMUAV, "status", "--wait", "1.5"], env=env, capture_output=True, text=True,
                                    timeout=60, cwd=tmp_path)
            assert status.returncode == 0, status.stderr
            assert "recorder" in status.stdout and "router" in status.stdout

        children = pids["recorder"] | pids["router"]
        t0 = time.monotonic()
        up.send_signal(signal.SIGINT)
        assert up.wait(10) == 0
        assert time.monotonic() - t0 < 5
        time.sleep(0.1)
        assert not any(_alive(p) for p in children)
        log = up.stdout.read()
        assert "recorder exited with code -9; restarting" in log
        assert list(tmp_path.glob("recordings/*.mcap"))
        assert "recording to recordings/" in (tmp_path / "logs" / "recorder.log").read_text()
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()


def test_a_crashing_service_is_restarted_with_doubling_backoff() -> None:
    out = io.StringIO()
    launcher = Launcher([ServiceSpec("crashy", "lmuav_no_such_module")], start_router=False, out=out,
                        backoff_initial_s=0.1)
    starts: list[float] = []
    launcher.start()
    child = launcher.children[0]
    seen = {child.proc.pid}
    starts.append(time.monotonic())
    deadline = time.monotonic() + 20
    while len(starts) < 4 and time.monotonic() < deadline:
        launcher.poll()
        if child.proc.pid not in seen:
            seen.add(child.proc.pid)
            starts.append(time.monotonic())
        time.sleep(0.01)
    launcher.stop()
    assert len(starts) == 4, out.getvalue()
    gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    # each gap is the crash time (interpreter start) plus a backoff of 0.1, 0.2, 0.4 s
    assert all(gap >= backoff for gap, backoff in zip(gaps, (0.1, 0.2, 0.4), strict=True)), gaps
    log = out.getvalue()
    waits = [log.index(f"restarting in {b} s") for b in ("0.1", "0.2", "0.4")]
    assert waits == sorted(waits) and child.restarts == 3
