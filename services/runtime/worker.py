"""One worker thread behind a bounded queue, for services whose work is slower than Zenoh's callbacks.

Zenoh's callback thread must never block, so callbacks only ``offer`` work. When the worker falls
behind, the oldest waiting item is dropped (the newest photo matters most in flight) and counted.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any, Generic, Protocol, TypeVar

from schemas.base import Message
from services.runtime.bus import Bus, load_config
from services.runtime.service import ServiceRunner

T = TypeVar("T")

log = logging.getLogger("lmuav.worker")


class DropOldestWorker(Generic[T]):
    """Calls ``handle(key, item)`` in arrival order on its own thread."""

    def __init__(
        self,
        bus: Bus,
        handle: Callable[[str, T], None],
        name: str,
        max_queue: int = 8,
        dropped_counter: str = "dropped",
    ) -> None:
        self.bus, self.handle, self.dropped_counter = bus, handle, dropped_counter
        self.inbox: queue.Queue[tuple[str, T]] = queue.Queue(max_queue)
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def offer(self, key: str, item: T) -> None:
        while True:
            try:
                self.inbox.put_nowait((key, item))
                return
            except queue.Full:
                try:
                    self.inbox.get_nowait()
                    self.bus.count(self.dropped_counter)
                except queue.Empty:
                    pass

    def _run(self) -> None:
        while not self.stop_event.is_set():
            try:
                key, item = self.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handle(key, item)
            except Exception:  # one bad item must not end the service's work
                self.bus.count("handler_errors")
                log.exception("%s failed on %s", self.thread.name, key)

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(1.0)


class Startable(Protocol):
    def start(self) -> None: ...

    def stop(self) -> None: ...


Subscription = tuple[str, Callable[[str, Any], None], type[Message]]


def run_worker_service(
    name: str,
    role: str,
    config_path: str | None,
    build: Callable[[Bus], tuple[Startable, list[Subscription]]],
) -> int:
    """The whole life of a queue-driven service: open the bus, build the worker and its subscriptions,
    run until SIGINT/SIGTERM with heartbeats, then stop the worker and close the bus."""
    bus = Bus(load_config(config_path), name=name)
    runner = ServiceRunner(name, role, bus)
    runner.install_signal_handlers()
    worker, subscriptions = build(bus)
    worker.start()
    for key_expr, callback, message_type in subscriptions:
        bus.subscribe(key_expr, callback, message_type)
    try:
        runner.run()
    finally:
        worker.stop()
        bus.close()
    return 0
