"""GCP store service (ground role): decode results and telemetry in, confirmed control points out.

Subscribes to ``observer/*/decode``, ``lmuav/*/telemetry`` and other stations'
``ground/*/gcp/observation``; Zenoh callbacks only queue the messages, the run loop writes them
to the store in one transaction per tick (so the SQLite connection stays on one thread). For
every control point whose content changed it publishes its photos' observations (with their
gcp id, outliers with the reason) on ``ground/<station>/gcp/observation`` and, once confirmed,
the control point on ``ground/<station>/gcp/confirmed``.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sqlite3
import time
from pathlib import Path

from lmuav.errors import UserError
from schemas import keys
from schemas.base import Message
from schemas.messages import DecodeResult, GcpObservation, TargetTelemetry
from services.gcp_store.consensus import ConsensusConfig
from services.gcp_store.location import DEFAULT_DB, default_db_path
from services.gcp_store.store import GcpStore, IngestReport
from services.runtime.bus import Bus, load_config
from services.runtime.service import ServiceRunner, run_main

log = logging.getLogger("lmuav.gcp_store.service")

MAX_BATCH = 5000
STORE_ERRORS = (sqlite3.Error, OSError, UserError)
"""A full disk, a locked or damaged file: logged and counted, the service keeps running."""


class GcpStoreService:
    """The bus side of the store: a queue filled by callbacks, drained by ``tick``."""

    def __init__(self, bus: Bus, store: GcpStore, station: str, min_interval_s: float = 0.2) -> None:
        self.bus, self.store, self.station = bus, store, station
        self.inbox: queue.SimpleQueue[Message] = queue.SimpleQueue()
        self.confirmed_key = keys.gcp_confirmed(station)
        self.observation_key = keys.gcp_observation(station)
        self.min_interval_s = min_interval_s
        self._last_write = 0.0

    def subscribe(self) -> None:
        self.bus.subscribe("observer/*/decode", self._on_message, DecodeResult)
        self.bus.subscribe("lmuav/*/telemetry", self._on_message, TargetTelemetry)
        self.bus.subscribe("ground/*/gcp/observation", self._on_observation, GcpObservation)

    def _on_message(self, _key: str, message: Message) -> None:
        self.inbox.put(message)

    def _on_observation(self, key: str, message: Message) -> None:
        if key != self.observation_key:  # our own, derived from decode results already stored
            self.inbox.put(message)

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._last_write < self.min_interval_s:
            return
        batch: list[Message] = []
        while len(batch) < MAX_BATCH:
            try:
                batch.append(self.inbox.get_nowait())
            except queue.Empty:
                break
        if not batch:
            return
        self._last_write = now
        try:
            report = self.store.ingest(batch, "bus", batch=MAX_BATCH)
        except STORE_ERRORS:  # the batch rolled back whole: store what can be stored, one message at a time
            report = IngestReport()
            for message in batch:
                try:
                    report.merge(self.store.ingest([message], "bus"))
                except STORE_ERRORS as exc:
                    log.error("GCP store %s: %s %s not stored: %s", self.store.path, type(message).__name__,
                              getattr(message, "frame", getattr(message, "t", "")), exc)
                    self.bus.count("gcp_not_stored")
        for what, n in report.counts.items():
            self.bus.count(f"gcp_{what}", n)
        for line in report.problems:
            log.warning("%s", line)
        for gcp_id in report.changed:
            cp = self.store.control_point(gcp_id)
            for obs in cp.observations + cp.outliers:
                self.bus.publish(self.observation_key, obs)
            if cp.confirmed:
                self.bus.publish(self.confirmed_key, cp)
                self.bus.count("gcp_published")

    def counters(self) -> dict[str, int]:
        n = self.store.counts()
        return {"gcp_control_points": n["control_points"], "gcp_confirmed": n["confirmed"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.gcp_store.service", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="Zenoh config file (JSON5); default: client of the loopback router")
    parser.add_argument("--db", type=Path, default=None, help=f"GCP store file (default ./{DEFAULT_DB} or $LMUAV_GCP_DB)")
    parser.add_argument("--station", default="ground", help="ground station id in the published key (default ground)")
    parser.add_argument("--min-agree", type=int, default=None, help="k: photos that must agree to confirm (default 2)")
    parser.add_argument("--name", default="gcp_store", help="service name in heartbeats")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        keys.gcp_confirmed(args.station)
        store = GcpStore(args.db or default_db_path())
        if args.min_agree is not None:
            store.set_consensus_config(ConsensusConfig(**{**store.consensus_config().__dict__, "min_agree": args.min_agree}))
        bus = Bus(load_config(args.config), name=args.name)
    except (UserError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    runner = ServiceRunner(args.name, "ground", bus)
    runner.install_signal_handlers()
    service = GcpStoreService(bus, store, args.station)
    runner.extra_counters = service.counters
    service.subscribe()
    log.info("storing into %s, publishing on %s", store.path, service.confirmed_key)
    try:
        runner.run(tick=service.tick)
        service.min_interval_s = 0.0
        service.tick()  # what arrived before the stop is stored, not lost
    finally:
        bus.close()
        store.close()
    return 0


if __name__ == "__main__":
    run_main(main)
