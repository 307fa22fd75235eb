"""Ground-station viz service: every bus message -> rerun (a viewer, a local server or an .rrd file).

Zenoh calls back on its own threads; rerun's time cursor is per thread, so callbacks only queue
messages and one thread logs them in order.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import re
import shutil
import socket
import subprocess
import sys
import time
from typing import NoReturn

import rerun as rr

from lmuav.errors import UserError
from schemas.base import Message
from services.runtime.bus import Bus, load_config, parse_key_expr
from services.runtime.service import ServiceRunner, run_main
from services.viz.rerun_log import RerunLogger

log = logging.getLogger("lmuav.viz")

APPLICATION_ID = "lmuav"


def free_local_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_local_server(port: int | None = None) -> tuple[subprocess.Popen, str]:
    """A rerun gRPC server bound to 127.0.0.1 (the SDK's own serve_grpc binds every interface)."""
    exe = shutil.which("rerun")
    if exe is None:
        raise UserError("the 'rerun' executable (from rerun-sdk) is not on PATH; activate .venv")
    port = port or free_local_port()
    proc = subprocess.Popen(
        [exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc, f"rerun+http://127.0.0.1:{port}/proxy"
        if proc.poll() is not None:
            raise UserError(f"rerun server exited with status {proc.returncode}")
        time.sleep(0.1)
    proc.terminate()
    raise UserError(f"rerun server did not listen on 127.0.0.1:{port} within 10 s")


def save_to(rec: rr.RecordingStream, path: str) -> None:
    """Send the recording to an .rrd file; a path that cannot be written is a UserError naming it."""
    try:
        rec.save(path)
    except (RuntimeError, OSError) as exc:  # rerun: "Failed to create file: <why> (os error N), path: ..."
        why = re.search(r"Failed to create file: (.*?)(?: \(os error \d+\))?, path:", str(exc))
        raise UserError(f"{path}: cannot write ({why[1] if why else exc})") from exc


def open_recording(connect: str | None = None, serve: bool = False, save: str | None = None) -> tuple[rr.RecordingStream, subprocess.Popen | None]:
    """A recording stream with exactly one sink; never spawns a viewer."""
    rec = rr.RecordingStream(APPLICATION_ID)
    server = None
    if save:
        save_to(rec, save)
    elif serve:
        server, url = start_local_server()
        rec.connect_grpc(url)
        log.info("rerun server on %s (open it with: rerun %s)", url, url)
    else:
        rec.connect_grpc(connect or "rerun+http://127.0.0.1:9876/proxy")
    return rec, server


class VizBridge:
    """Queue of (key, message) filled from bus callbacks and drained into a RerunLogger."""

    def __init__(self, logger: RerunLogger, maxsize: int = 512) -> None:
        self.logger = logger
        self.queue: queue.Queue[tuple[str, Message]] = queue.Queue(maxsize=maxsize)
        self.dropped = 0

    def offer(self, key: str, message: Message) -> None:
        try:
            self.queue.put_nowait((key, message))
        except queue.Full:
            self.dropped += 1

    def drain(self) -> int:
        n = 0
        while True:
            try:
                key, message = self.queue.get_nowait()
            except queue.Empty:
                return n
            try:
                self.logger.log_message(key, message)
            except Exception as exc:  # a bad message must not stop the viewer feed
                self.logger.counts["log_errors"] += 1
                log.warning("could not log %s: %s", key, exc)
            n += 1


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m services.viz.service", description="stream the bus to rerun")
    parser.add_argument("--config", help="Zenoh config file")
    sink = parser.add_mutually_exclusive_group()
    sink.add_argument("--connect", help="rerun gRPC URL of a running viewer")
    sink.add_argument("--serve", action="store_true", help="host a rerun server on 127.0.0.1")
    sink.add_argument("--save", help="write an .rrd file")
    parser.add_argument("--keys", default="**", help="key expression to visualise")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not run_viz(args.config, args.connect, args.serve, args.save, args.keys):
        exit_now()


def run_viz(config: str | None, connect: str | None, serve: bool, save: str | None, keys: str = "**") -> bool:
    """Stream until stopped; False when the viewer could not be reached at the end (see exit_now)."""
    delivered = True
    bus_config = load_config(config)  # a bad config or key fails before a viewer connection waits to flush
    parse_key_expr(keys, "--keys")
    rec, server = open_recording(connect, serve, save)
    bridge = VizBridge(RerunLogger(rec))
    bus = Bus(bus_config, name="viz")
    runner = ServiceRunner("viz", "ground", bus)
    runner.extra_counters = lambda: {"viz_dropped": bridge.dropped, **{f"viz_{k}": v for k, v in bridge.logger.counts.items()}}
    runner.install_signal_handlers()
    try:
        bus.subscribe(keys, bridge.offer)  # inside: a bad --keys still stops the rerun server started above
        runner.run(tick=bridge.drain, tick_s=0.02)
    finally:
        bus.close()
        bridge.drain()
        try:  # bounded: a viewer that is gone must not hold the exit past the services' 2 s
            rec.flush(timeout_sec=1.0)
            rec.disconnect()
        except RuntimeError as exc:
            log.warning("rerun: not everything reached the viewer: %s", exc)
            delivered = False
        if server is not None:
            server.terminate()
            server.wait(timeout=5)
    return delivered


def exit_now() -> NoReturn:
    """Leave without the rerun SDK's shutdown, which waits 5 s more for a gRPC viewer that is not there."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    run_main(main)
