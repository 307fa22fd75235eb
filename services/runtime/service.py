"""The run loop every service shares: signals, heartbeats, counters and a clean stop in under 2 s."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable

from schemas import keys
from schemas.messages import Heartbeat
from services.runtime.bus import Bus

log = logging.getLogger("lmuav.service")


class ServiceRunner:
    """Owns a Bus, publishes a heartbeat every second, and stops on SIGINT/SIGTERM."""

    def __init__(self, name: str, role: str, bus: Bus, heartbeat_s: float = 1.0) -> None:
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
        """Block until stopped, sending heartbeats; ``tick`` runs every ``tick_s`` seconds if given."""
        key = keys.heartbeat(self.name)
        next_beat = 0.0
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
            with contextlib.suppress(Exception):  # the session may already be closing
                self.bus.publish(key, self.heartbeat("stopping"), count=False)
