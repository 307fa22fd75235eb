"""The deploy/ configs: three host routers linked as in deploy/field route messages between hosts' clients."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from lmuav.launcher import wait_for_endpoint
from schemas import keys
from schemas.messages import TargetTelemetry
from services.runtime.bus import Bus, load_config
from tests.conftest import ROOT, free_port

DEPLOY = ROOT / "deploy"
HOSTS = ("lmuav", "observer", "ground")


def test_every_deploy_config_parses_and_stays_on_loopback() -> None:
    files = sorted(DEPLOY.glob("*/*.json5"))
    assert len(files) >= 8
    for path in files:
        zenoh.Config.from_file(str(path))
        text = path.read_text()
        addresses = re.findall(r"tcp/([0-9.]+):\d+", text)
        assert addresses and all(a.startswith("127.") for a in addresses), path
        assert re.search(r"multicast:\s*\{\s*enabled:\s*false", text), path


def _port_map() -> dict[str, str]:
    return {str(p): str(free_port()) for p in (7447, 7448, 7449)}


def _retarget(path: Path, ports: dict[str, str], out: Path) -> Path:
    text = re.sub(r"127\.0\.0\.1:(\d+)", lambda m: f"127.0.0.1:{ports[m.group(1)]}", path.read_text())
    target = out / path.name
    target.write_text(text)
    return target


def test_field_routers_carry_messages_between_hosts(tmp_path: Path) -> None:
    ports = _port_map()
    configs = {f.name: _retarget(f, ports, tmp_path) for f in (DEPLOY / "field").glob("*.json5")}
    routers = []
    try:
        for host in reversed(HOSTS):  # the ground router starts first and must wait for its peers
            routers.append(subprocess.Popen(
                [sys.executable, "-m", "services.runtime.router", "--config", str(configs[f"{host}-router.json5"]),
                 "--name", f"router-{host}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            ))
        for port in ports.values():
            assert wait_for_endpoint(f"tcp/127.0.0.1:{port}", 15)
        got: dict[str, list[float]] = {"observer": [], "ground": []}
        routers_seen: set[str] = set()
        done = threading.Event()
        buses = {h: Bus(load_config(configs[f"{h}-client.json5"]), name=h) for h in HOSTS}
        try:
            for host in ("observer", "ground"):
                buses[host].subscribe("lmuav/*/telemetry", lambda _k, m, host=host: got[host].append(m.h))
            buses["ground"].subscribe("system/*/heartbeat", lambda _k, m: routers_seen.add(m.service))
            deadline = time.monotonic() + 15
            i = 0
            while time.monotonic() < deadline and not done.is_set():
                buses["lmuav"].publish(keys.telemetry("lmuav-1"), TargetTelemetry(
                    vehicle="lmuav-1", t=float(i), lon=114, lat=30, h=float(i)))
                i += 1
                time.sleep(0.05)
                if len(got["observer"]) >= 5 and len(got["ground"]) >= 5 and len(routers_seen) == 3:
                    done.set()
            assert done.is_set(), (got, routers_seen)
            for values in got.values():
                assert values == sorted(values)
        finally:
            for bus in buses.values():
                bus.close()
    finally:
        for proc in routers:
            proc.send_signal(signal.SIGTERM)
        for proc in routers:
            assert proc.wait(5) == 0
