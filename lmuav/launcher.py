"""`lmuav up` and `lmuav status`: start a host role's services as separate OS processes.

Every role first starts the bus router (``services.runtime.router``), waits until it accepts
connections, then starts the role's services as Zenoh clients of it. A service that exits is
restarted after a backoff that doubles on each quick crash (0.5 s up to 30 s) and resets once it
has stayed up for ``STABLE_S``. Ctrl-C (or SIGTERM) stops the services, then the router.

Each feature adds its service to ``ROLE_SERVICES`` (one line); the service module must follow
the convention of docs/architecture.md (``main(argv)``, ``--config``, exits within 2 s of SIGTERM).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Annotated, NamedTuple

import typer
import zenoh
from rich.console import Console
from rich.live import Live
from rich.table import Table

from lmuav.errors import UserError

if TYPE_CHECKING:  # the bus and the messages pull pydantic: imported where used, so `lmuav --help` is quick
    from schemas.messages import Heartbeat

log = logging.getLogger("lmuav.launcher")


class ServiceSpec(NamedTuple):
    name: str
    module: str
    """Run as ``python -m <module> [--config FILE] <args>``."""
    args: tuple[str, ...] = ()


ROUTER = ServiceSpec("router", "services.runtime.router")

ROLE_SERVICES: dict[str, list[ServiceSpec]] = {
    "lmuav": [
        ServiceSpec("telemetry", "services.telemetry.service"),
        ServiceSpec("landing", "services.landing.service"),
    ],
    "observer": [
        ServiceSpec("roi", "services.roi.service"),
        ServiceSpec("matcher", "services.matcher.service"),
        ServiceSpec("colour", "services.colour.service"),
    ],
    "ground": [
        ServiceSpec("recorder", "services.recorder.service"),
        ServiceSpec("gcp_store", "services.gcp_store.service"),
        ServiceSpec("viz", "services.viz.service", ("--serve",)),
    ],
}
"""Services per host role, in start order; the router is started before them for every role."""

ROLES: tuple[str, ...] = (*ROLE_SERVICES, "all")

BACKOFF_INITIAL_S = 0.5
BACKOFF_MAX_S = 30.0
STABLE_S = 10.0
STOP_GRACE_S = 3.0


def services_for_role(role: str) -> list[ServiceSpec]:
    """The router, then the role's services ('all': every role's, each name once)."""
    if role not in ROLES:
        raise UserError(f"unknown role {role!r}; choose one of {', '.join(ROLES)}")
    roles = list(ROLE_SERVICES) if role == "all" else [role]
    specs = [ROUTER]
    for r in roles:
        for spec in ROLE_SERVICES[r]:
            if all(s.name != spec.name for s in specs):
                specs.append(spec)
    return specs


def _config_endpoints(path: Path | None, section: str) -> list[str]:
    from services.runtime.bus import load_config, router_endpoint

    if path is None:
        return [router_endpoint()]
    try:
        endpoints = json.loads(load_config(path).get_json(f"{section}/endpoints"))  # get_json gives JSON text
    except zenoh.ZError:  # the file is valid but has no such section
        return []
    if isinstance(endpoints, dict):  # per-mode form {router: [...], peer: [...]}
        endpoints = [e for v in endpoints.values() for e in v]
    return list(endpoints or [])


def _tcp_address(endpoint: str) -> tuple[str, int] | None:
    proto, _, rest = endpoint.partition("/")
    if proto != "tcp":
        return None
    host, _, port = rest.split("#")[0].rpartition(":")
    return host.strip("[]"), int(port)


def wait_for_endpoint(endpoint: str, timeout_s: float) -> bool:
    """True once a TCP connect to ``endpoint`` succeeds (non-TCP endpoints: True at once)."""
    address = _tcp_address(endpoint)
    if address is None:
        return True
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(address, timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def _die_with_parent() -> None:
    """Children get SIGTERM if the launcher dies without stopping them (Linux prctl PR_SET_PDEATHSIG)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)


@dataclass
class Child:
    spec: ServiceSpec
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = BACKOFF_INITIAL_S
    restart_at: float | None = None
    pumps: list[threading.Thread] = field(default_factory=list)


class Launcher:
    """Starts, watches and stops one role's service processes."""

    def __init__(
        self,
        specs: list[ServiceSpec],
        config: Path | None = None,
        router_config: Path | None = None,
        start_router: bool = True,
        out: IO[str] | None = None,
        backoff_initial_s: float = BACKOFF_INITIAL_S,
        log_dir: Path | None = None,
    ) -> None:
        self.log_dir = log_dir
        if log_dir is not None:
            try:
                log_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise UserError(f"--log-dir {log_dir}: cannot create it ({exc.strerror})") from exc
        self.backoff_initial_s = backoff_initial_s
        # The venv's executables (rerun, ...) must be found even when the venv is not activated.
        bin_dir = str(Path(sys.executable).parent)
        path = os.environ.get("PATH", "")
        self.env = {**os.environ, "PATH": path if bin_dir in path.split(os.pathsep) else bin_dir + os.pathsep + path}
        self.config = config
        self.router_config = router_config
        self.out = out or sys.stderr
        self._out_lock = threading.Lock()
        self.stop_event = threading.Event()
        self.children: list[Child] = []
        for spec in specs:
            if spec.name == ROUTER.name and not start_router:
                continue
            cfg = router_config if spec.name == ROUTER.name else config
            argv = [sys.executable, "-m", spec.module]
            if cfg is not None:
                argv += ["--config", str(cfg)]
            self.children.append(Child(spec, argv + list(spec.args), backoff_s=backoff_initial_s))

    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            self.out.write(f"{name:>12} | {line}\n")
            self.out.flush()

    def _pump(self, name: str, stream: IO[bytes]) -> None:
        log_file = open(self.log_dir / f"{name}.log", "a", buffering=1) if self.log_dir else None  # noqa: SIM115
        try:
            for raw in iter(stream.readline, b""):
                line = raw.decode(errors="replace").rstrip()
                self.say(name, line)
                if log_file is not None:
                    log_file.write(line + "\n")
        finally:
            stream.close()
            if log_file is not None:
                log_file.close()

    def _spawn(self, child: Child) -> None:
        proc = subprocess.Popen(
            child.argv,
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops children in order
            preexec_fn=_die_with_parent,
        )
        assert proc.stdout is not None
        pump = threading.Thread(target=self._pump, args=(child.spec.name, proc.stdout), daemon=True)
        pump.start()
        child.proc, child.started_at, child.restart_at = proc, time.monotonic(), None
        child.pumps = [pump]
        self.say("launcher", f"started {child.spec.name} (pid {proc.pid}): {' '.join(child.argv[1:])}")

    def start(self) -> None:
        for child in self.children:
            self._spawn(child)
            if child.spec.name == ROUTER.name:
                endpoints = _config_endpoints(self.router_config, "listen")
                if endpoints and not wait_for_endpoint(endpoints[0], 10.0):
                    self.say("launcher", f"router not listening on {endpoints[0]} after 10 s; starting the rest")

    def poll(self) -> None:
        """Notice exited children and restart them when their backoff has passed."""
        now = time.monotonic()
        for child in self.children:
            if child.proc is not None and child.restart_at is None:
                code = child.proc.poll()
                if code is None:
                    if now - child.started_at >= STABLE_S:
                        child.backoff_s = self.backoff_initial_s
                    continue
                if now - child.started_at >= STABLE_S:
                    child.backoff_s = self.backoff_initial_s
                child.restart_at = now + child.backoff_s
                self.say("launcher", f"{child.spec.name} exited with code {code}; restarting in {child.backoff_s:.1f} s")
                child.backoff_s = min(child.backoff_s * 2, BACKOFF_MAX_S)
            elif child.restart_at is not None and now >= child.restart_at:
                child.restarts += 1
                self._spawn(child)

    def run(self) -> None:
        self.start()
        try:
            while not self.stop_event.wait(0.1):
                self.poll()
        finally:
            self.stop()

    def stop(self) -> None:
        """SIGTERM the services (then the router), SIGKILL what is left after the grace time."""
        services = [c for c in self.children if c.spec.name != ROUTER.name]
        routers = [c for c in self.children if c.spec.name == ROUTER.name]
        for group in (services, routers):
            running = [c for c in group if c.proc is not None and c.proc.poll() is None]
            for c in running:
                c.proc.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
            deadline = time.monotonic() + STOP_GRACE_S
            for c in running:
                assert c.proc is not None
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.say("launcher", f"{c.spec.name} ignored SIGTERM for {STOP_GRACE_S} s; killing it")
                    c.proc.kill()
                    c.proc.wait()
            for c in group:
                c.restart_at = None
                for pump in c.pumps:
                    pump.join(1.0)
        self.say("launcher", "all services stopped")


def up(
    role: str,
    config: Path | None,
    router_config: Path | None,
    start_router: bool = True,
    only: list[str] | None = None,
    log_dir: Path | None = None,
) -> None:
    from services.runtime.bus import load_config

    for path in (config, router_config):
        if path is not None:
            load_config(path)  # a bad file is refused here, not left to crash every service in turn
    if start_router:
        from services.runtime.net import endpoint_problem

        for endpoint in _config_endpoints(router_config, "listen"):
            problem = endpoint_problem(endpoint)
            if problem:  # never probe (or listen on) an address off loopback
                raise UserError(f"{router_config or 'LMUAV_ROUTER'}: {problem}")
            if _tcp_address(endpoint) is not None and wait_for_endpoint(endpoint, 0.2):
                raise UserError(
                    f"something already listens on {endpoint} (another `lmuav up`?); stop it, "
                    "or add --no-router to use that router"
                )
    specs = services_for_role(role)
    if only:
        unknown = sorted(set(only) - {s.name for s in specs})
        if unknown:
            raise UserError(
                f"--only {', '.join(unknown)}: not a service of role {role} ({', '.join(s.name for s in specs)})"
            )
        specs = [s for s in specs if s.name == ROUTER.name or s.name in only]
    launcher = Launcher(specs, config, router_config, start_router, log_dir=log_dir)

    def on_signal(_signum: int, _frame: object) -> None:
        launcher.stop_event.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    launcher.say("launcher", f"role {role}: {', '.join(c.spec.name for c in launcher.children)} (pid {os.getpid()})")
    launcher.run()


class HeartbeatBoard:
    """The latest heartbeat of every service instance (host, service, pid) heard on the bus."""

    def __init__(self) -> None:
        self._latest: dict[tuple[str, str, int], Heartbeat] = {}
        self._lock = threading.Lock()

    def on_beat(self, _key: str, beat: Heartbeat) -> None:
        with self._lock:
            self._latest[(beat.host, beat.service, beat.pid)] = beat

    def beats(self) -> list[Heartbeat]:
        with self._lock:
            return sorted(self._latest.values(), key=lambda b: (b.host, b.role, b.service, b.pid))

    def table(self) -> Table:
        now = time.time()
        table = Table(title=f"lmuav services ({time.strftime('%H:%M:%S')})")
        for col in ("service", "role", "host", "pid", "state", "uptime", "last seen", "counters"):
            # counters one per line and never cut: on a narrow terminal they are what gets truncated first
            table.add_column(col, justify="right" if col in ("pid", "uptime", "last seen") else "left",
                             overflow="fold" if col == "counters" else "ellipsis", no_wrap=col != "counters")
        for b in self.beats():
            counters = "\n".join(f"{k}={v}" for k, v in sorted(b.counters.items()))
            age = now - b.t
            table.add_row(
                b.service, b.role, b.host, str(b.pid),
                b.state if age < 3 else f"[red]silent[/] ({b.state})",
                _duration(b.uptime_s), f"{age:.1f} s ago", counters,
            )
        return table


def register(app: typer.Typer) -> None:
    @app.command("up")
    def up_command(
        role: Annotated[str, typer.Option("--role", help=f"host role: {' | '.join(ROLES)}")],
        config: Annotated[
            Path | None, typer.Option("--config", help="Zenoh client config for the services (JSON5)")
        ] = None,
        router_config: Annotated[
            Path | None,
            typer.Option("--router-config", help="Zenoh config of this host's router (default: loopback router)"),
        ] = None,
        no_router: Annotated[bool, typer.Option("--no-router", help="a router already runs on this host")] = False,
        only: Annotated[
            list[str] | None, typer.Option("--only", help="start just this service of the role (repeatable)")
        ] = None,
        log_dir: Annotated[
            Path | None, typer.Option("--log-dir", help="also append each service's output to DIR/<service>.log")
        ] = None,
    ) -> None:
        """Start a host role's services as separate processes; restart crashed ones; Ctrl-C stops all."""
        up(role, config, router_config, start_router=not no_router, only=only, log_dir=log_dir)

    @app.command("status")
    def status_command(
        config: Annotated[Path | None, typer.Option("--config", help="Zenoh client config (JSON5)")] = None,
        wait: Annotated[float, typer.Option("--wait", min=0.0, help="seconds to listen for heartbeats")] = 2.5,
        watch: Annotated[bool, typer.Option("--watch", help="keep the table live until Ctrl-C")] = False,
    ) -> None:
        """A table of every service heard on the bus, from their heartbeats."""
        from schemas.messages import Heartbeat
        from services.runtime.bus import Bus, load_config

        console = Console()
        if watch:
            board = HeartbeatBoard()
            with Bus(load_config(config), name="lmuav-status") as bus, Live(
                board.table(), console=console, refresh_per_second=2
            ) as live:
                bus.subscribe("system/*/heartbeat", board.on_beat, Heartbeat)
                with contextlib.suppress(KeyboardInterrupt):
                    while True:
                        time.sleep(0.5)
                        live.update(board.table())
            return
        board = HeartbeatBoard()
        with Bus(load_config(config), name="lmuav-status") as bus:
            bus.subscribe("system/*/heartbeat", board.on_beat, Heartbeat)
            time.sleep(wait)
        if not board.beats():
            console.print(f"no heartbeats within {wait:.1f} s (is `lmuav up` running?)")
            raise typer.Exit(1)
        console.print(board.table())


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"
