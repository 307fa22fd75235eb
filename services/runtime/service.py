"""The run loop every service shares: signals, heartbeats, counters and a clean stop in under 2 s."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import NoReturn

from lmuav.errors import UserError
from schemas import keys
from schemas.messages import Heartbeat, LogLine
from services.runtime.bus import Bus

log = logging.getLogger("lmuav.service")

_LEVELS = ((logging.ERROR, "error"), (logging.WARNING, "warning"), (logging.INFO, "info"))


class BusLogHandler(logging.Handler):
    """Forwards this process's log records to ``system/<service>/log`` as LogLine, so recordings
    and viewers hold them; at most ``max_per_s`` lines a second (the rest are counted)."""

    def __init__(self, bus: Bus, service: str, level: int = logging.INFO, max_per_s: int = 20) -> None:
        super().__init__(level)
        self.bus, self.service, self.key = bus, service, keys.log(service)
        self.max_per_s = max_per_s
        self._window = (0.0, 0)
        self._busy = threading.local()
        self.setFormatter(logging.Formatter("%(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "on", False):  # a log line from inside publish: never recurse
            return
        now = time.monotonic()
        start, n = self._window
        if now - start >= 1.0:
            start, n = now, 0
        self._window = (start, n + 1)
        if n >= self.max_per_s:
            self.bus.count("log_lines_dropped")
            return
        level = next((name for number, name in _LEVELS if record.levelno >= number), "debug")
        self._busy.on = True
        try:
            line = LogLine(service=self.service, t=record.created, level=level,  # type: ignore[arg-type]
                           message=self.format(record)[:4000], key=getattr(record, "key", None))
            self.bus.publish(self.key, line, count=False)
        except Exception:  # the session is closing; logging must never fail the caller
            pass
        finally:
            self._busy.on = False


class ServiceRunner:
    """Owns a Bus, publishes a heartbeat every second, and stops on SIGINT/SIGTERM."""

    def __init__(self, name: str, role: str, bus: Bus, heartbeat_s: float = 1.0) -> None:
        try:
            keys.heartbeat(name)
        except ValueError as exc:  # a --name that cannot be a key
            raise UserError(str(exc)) from exc
        self.name, self.role, self.bus = name, role, bus
        self.heartbeat_s = heartbeat_s
        self.stop_event = threading.Event()
        self.started = time.monotonic()
        self.extra_counters: Callable[[], dict[str, int]] | None = None

    def install_signal_handlers(self) -> None:
        def handler(signum: int, _frame: object) -> None:
            self.stop_event.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def heartbeat(self, state: str = "running") -> Heartbeat:
        counters = dict(self.bus.counters)
        if self.extra_counters is not None:
            counters.update(self.extra_counters())
        return Heartbeat(
            service=self.name,
            role=self.role,
            host=socket.gethostname(),
            pid=os.getpid(),
            t=time.time(),
            uptime_s=time.monotonic() - self.started,
            state=state,  # type: ignore[arg-type]
            counters=counters,
        )

    def run(self, tick: Callable[[], None] | None = None, tick_s: float = 0.05) -> None:
        """Block until stopped, sending heartbeats and forwarding log lines (INFO and up) to the
        bus; ``tick`` runs every ``tick_s`` seconds if given."""
        key = keys.heartbeat(self.name)
        next_beat = 0.0
        forward = BusLogHandler(self.bus, self.name)
        logging.getLogger().addHandler(forward)
        try:
            while not self.stop_event.is_set():
                now = time.monotonic()
                if now >= next_beat:
                    self.bus.publish(key, self.heartbeat(), count=False)
                    next_beat = now + self.heartbeat_s
                if tick is not None:
                    tick()
                self.stop_event.wait(tick_s)
        finally:
            logging.getLogger().removeHandler(forward)
            with contextlib.suppress(Exception):  # the session may already be closing
                self.bus.publish(key, self.heartbeat("stopping"), count=False)


def compute_on_one_core() -> None:
    """OpenCV and the BLAS / OpenMP pools single-threaded for the rest of the process: where processes are the
    parallelism nested thread pools only fight over the cores, and a service's compute thread must leave a core to
    its bus and its output stream."""
    import cv2
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    cv2.setNumThreads(1)


def run_main(main: Callable[[], int | None]) -> NoReturn:
    """``python -m services.<name>.service``: a user mistake (bad option, config file, path) is one line on
    stderr and exit status 2, never a traceback."""
    try:
        code = main()
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    raise SystemExit(code or 0)
