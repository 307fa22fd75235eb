"""The observer chain over the bus: the roi, matcher and colour services as separate OS processes.

``run_over_bus`` starts a private router on a free loopback port and the chain's services through
the launcher (plus the MCAP recorder when asked), replays the dataset onto the bus in time order
(telemetry up to each photo's time, then the photo) with a small window of frames in flight, and
collects the colour service's decode results. A frame whose result does not come back in time is
an ``error`` line; the run goes on.
"""

from __future__ import annotations

import io
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from rich.console import Console

from lmuav.datasets import FlightDataset
from lmuav.errors import UserError
from lmuav.launcher import ROUTER, Launcher, ServiceSpec, services_for_role, wait_for_endpoint
from lmuav.pipeline import camera_frame, dataset_template, dataset_vehicles, error_result
from schemas import keys
from schemas.messages import DecodeResult, Heartbeat
from services.frames.images import FrameImageError, read_image_bytes
from services.roi.prior import telemetry_from_record
from services.runtime.bus import ENV_ROUTER, Bus, client_config, router_endpoint

ROUTER_WAIT_S = 10.0
"""With --connect: how long to wait for the router to listen before opening the session."""

CHAIN = ("roi", "matcher", "colour")
RECORDER_DRAIN_S = 2.0
WINDOW = 2
"""Frames in flight at once: enough to keep every stage busy, few enough that no queue drops one."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def chain_specs(vehicles: list[str], record_dir: Path | None, error_model: Path | None = None) -> list[ServiceSpec]:
    """Router, then the observer role's roi/matcher/colour (and the recorder), targeted at ``vehicles``; the colour
    service reads ``error_model`` when given."""
    role = {s.name: s for s in services_for_role("observer")}
    specs = [ROUTER]
    for name in CHAIN:
        spec = role.get(name)
        if spec is None:
            raise UserError(f"the observer role of the launcher has no {name} service (lmuav/launcher.py ROLE_SERVICES)")
        if name == "roi":
            spec = spec._replace(args=(*spec.args, *[a for v in vehicles if v for a in ("--vehicle", v)]))
        if name == "colour" and error_model is not None:
            spec = spec._replace(args=(*spec.args, "--error-model", str(error_model.resolve())))
        specs.append(spec)
    if record_dir is not None:
        specs.append(ServiceSpec("recorder", "services.recorder.service", ("--out-dir", str(record_dir), "--exclude", "system/**")))
    return specs


class _Collector:
    def __init__(self) -> None:
        self.results: dict[str, list[DecodeResult]] = {}
        self.beats: set[str] = set()
        self.cond = threading.Condition()

    def on_decode(self, _key: str, result: DecodeResult) -> None:
        with self.cond:
            self.results.setdefault(result.frame, []).append(result)
            self.cond.notify_all()

    def on_beat(self, _key: str, beat: Heartbeat) -> None:
        with self.cond:
            self.beats.add(beat.service)
            self.cond.notify_all()

    def wait(self, predicate, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout_s)


def run_over_bus(
    dataset: FlightDataset,
    *,
    observer: str = "observer-1",
    console: Console | None = None,
    record_dir: Path | None = None,
    frame_timeout_s: float = 60.0,
    start_timeout_s: float = 60.0,
    connect: bool = False,
    error_model: Path | None = None,
) -> Iterator[list[DecodeResult]]:
    """Results of every frame in dataset order, computed by the services over a private bus.

    With ``connect`` the services already running on the configured router (``lmuav up --role observer``)
    are used instead of starting private ones (``error_model`` then does nothing: those services load their own).
    """
    vehicles = dataset_vehicles(dataset)
    n_leds = dataset_template(dataset).n_leds
    endpoint = router_endpoint() if connect else f"tcp/127.0.0.1:{_free_port()}"
    previous = os.environ.get(ENV_ROUTER)
    os.environ[ENV_ROUTER] = endpoint  # the services are children: they connect to this router
    log = io.StringIO()
    launcher = None if connect else Launcher(chain_specs(vehicles, record_dir, error_model), out=log)
    collector = _Collector()
    bus: Bus | None = None
    stop = threading.Event()
    try:
        if launcher is not None:
            launcher.start()
            threading.Thread(target=_watch, args=(launcher, stop), daemon=True).start()
        else:
            # `lmuav up` started a moment ago may not listen yet (CI: decode connected first and failed); without a
            # router at all the session's own error says so after these seconds
            wait_for_endpoint(endpoint, ROUTER_WAIT_S)
        bus = Bus(client_config(endpoint), name="decode")
        bus.subscribe(keys.decode(observer), collector.on_decode, DecodeResult)
        bus.subscribe("system/*/heartbeat", collector.on_beat, Heartbeat)
        wanted = set(CHAIN) | ({"recorder"} if record_dir else set())
        if not collector.wait(lambda: wanted <= collector.beats, start_timeout_s):
            missing = ", ".join(sorted(wanted - collector.beats))
            if connect:
                raise UserError(f"no heartbeat from {missing} on {endpoint} within {start_timeout_s:.0f} s; start them with `lmuav up --role observer`")
            raise UserError(f"services did not start within {start_timeout_s:.0f} s: {missing}; launcher said: {log.getvalue()[-400:]}")
        if console is not None:
            console.print(f"bus chain on {endpoint}: {', '.join(sorted(collector.beats & wanted))}")
        yield from _replay(dataset, bus, collector, observer, vehicles, n_leds, frame_timeout_s)
    finally:
        stop.set()
        if bus is not None:
            bus.close()
        if launcher is not None:
            if record_dir is not None:
                time.sleep(RECORDER_DRAIN_S)  # the recorder writes what is still on its way before it is stopped
            launcher.stop()
        if previous is None:
            os.environ.pop(ENV_ROUTER, None)
        else:
            os.environ[ENV_ROUTER] = previous


def _watch(launcher: Launcher, stop: threading.Event) -> None:
    """Restart a crashed service, as `lmuav up` would."""
    while not stop.wait(0.2):
        launcher.poll()


def _replay(
    dataset: FlightDataset,
    bus: Bus,
    collector: _Collector,
    observer: str,
    vehicles: list[str],
    n_leds: int,
    frame_timeout_s: float,
) -> Iterator[list[DecodeResult]]:
    telemetry = sorted(dataset.telemetry, key=lambda r: r.t)
    sent_telemetry = 0
    in_flight: list[tuple[int, str, float]] = []
    immediate: dict[int, list[DecodeResult]] = {}
    next_index = 0
    total = len(dataset.frames)

    def publish(index: int) -> None:
        nonlocal sent_telemetry
        record = dataset.frames[index]
        try:
            data, encoding = read_image_bytes(dataset.image_path(record.frame))
        except FrameImageError as exc:
            immediate[index] = [error_result(record.frame, v, str(exc), n_leds, index) for v in vehicles]
            return
        while sent_telemetry < len(telemetry) and telemetry[sent_telemetry].t <= record.t + 0.5:
            rec = telemetry[sent_telemetry]
            bus.publish(keys.telemetry(rec.vehicle), telemetry_from_record(rec))
            sent_telemetry += 1
        bus.publish(keys.frame(observer), camera_frame(dataset, index, data, encoding, observer))
        in_flight.append((index, record.frame, time.monotonic()))

    for done in range(total):
        while next_index < total and len(in_flight) < WINDOW:
            publish(next_index)
            next_index += 1
        if done in immediate:
            yield immediate.pop(done)
            continue
        index, name, sent_at = in_flight[0]
        assert index == done
        want = len(vehicles)
        collector.wait(lambda name=name, want=want: len(collector.results.get(name, [])) >= want, max(0.0, sent_at + frame_timeout_s - time.monotonic()))
        in_flight.pop(0)
        with collector.cond:
            got = collector.results.pop(name, [])
        by_vehicle = {r.vehicle: r for r in got}
        batch = []
        for v in vehicles:
            result = by_vehicle.get(v) or (got[0] if v == "" and got else None)
            if result is None:
                result = error_result(name, v, f"no decode result from the bus within {frame_timeout_s:.0f} s", n_leds, index)
            batch.append(result)
        yield batch
