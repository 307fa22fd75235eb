"""Bus benchmark: one-way latency and throughput of typed frames between two OS processes.

Payloads: 1 KB, 3 MB (a 4000x3000 JPEG) and 36 MB (the raw 4000x3000x3 frame), each as a
``CameraFrame`` published with ``Bus.publish`` in a child process and received, decoded and
validated by ``Bus.subscribe`` in this one. Latency is monotonic clock (system-wide on Linux)
from the start of ``publish`` to the subscriber's callback, so it includes encoding, transport and
decoding: what a service sees. Variants: router topology (both clients of a router process, the
lmuav default) or peer topology (subscriber listens, publisher connects), with Zenoh shared
memory on (lmuav default) or off in every session. Then the recorder: messages/s it writes to
MCAP, and the bus throughput of 1 KB messages with and without a recorder subscribed.

``python -m benchmarks bus [-- --quick]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from lmuav.launcher import wait_for_endpoint
from schemas import keys
from schemas.messages import CameraFrame, TargetTelemetry
from services.frames.images import decode_frame
from services.runtime.bus import ENV_SHM_MB, Bus
from services.runtime.frame_ring import FrameRing

SIZES = {"1 KB": 1_000, "3 MB": 3_000_000, "36 MB": 4000 * 3000 * 3}
KEY = keys.frame("bench")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(mode: str, endpoint: str, shm: bool, side: str) -> dict:
    """side: 'router', 'pub' or 'sub'. Peer topology: the subscriber listens, the publisher connects."""
    config: dict = {"scouting": {"multicast": {"enabled": False}}, "transport": {"shared_memory": {"enabled": shm}}}
    if side == "router":
        config.update(mode="router", listen={"endpoints": [endpoint]})
    elif mode == "router":
        config.update(mode="client", connect={"endpoints": [endpoint]})
    elif side == "sub":
        config.update(mode="peer", listen={"endpoints": [endpoint]})
    else:
        config.update(mode="peer", connect={"endpoints": [endpoint]})
    return config


def frame(size: int, index: int, phase: str, image: bytes) -> CameraFrame:
    raw = size == SIZES["36 MB"]
    return CameraFrame(
        vehicle="bench", frame=phase, index=index, t=time.monotonic(), encoding="bgr8" if raw else "jpeg",
        width=4000 if raw else None, height=3000 if raw else None, image=image,
    )


def ring_frame(ring: FrameRing, image: bytes, index: int, phase: str, in_place: bool) -> CameraFrame:
    """A raw frame through the shared-memory ring. ``in_place``: the pixels are written into the slot
    before the clock starts (a camera driver decoding into it); else the clock includes the copy in."""
    if in_place:
        slot = ring.acquire(len(image))
        slot.array[:] = np.frombuffer(image, np.uint8)
        t = time.monotonic()
        ref = ring.commit(slot)
    else:
        t = time.monotonic()
        ref = ring.put(image)
    return CameraFrame(vehicle="bench", frame=phase, index=index, t=t, encoding="bgr8", width=4000, height=3000, image=b"", shared=ref)


def publisher(spec: dict) -> None:
    """Child process: latency phase (paced), then throughput phase (back to back)."""
    bus = Bus(spec["config"], name="bench-pub")
    image = os.urandom(spec["size"])
    ring = FrameRing("bench", spec["size"], slots=8) if spec.get("ring") else None

    def make(i: int, phase: str) -> CameraFrame:
        if ring is not None:
            return ring_frame(ring, image, i, phase, spec["ring"] == "in place")
        return frame(spec["size"], i, phase, image)

    if not bus.wait_for_subscribers(KEY, 10):
        raise SystemExit("no subscriber matched within 10 s")
    for i in range(spec["lat_n"]):
        bus.publish(KEY, make(i, "lat"))
        time.sleep(spec["interval"])
    time.sleep(0.5)
    for i in range(spec["thr_n"]):
        bus.publish(KEY, make(i, "thr"))
    time.sleep(1.0)
    print(json.dumps(dict(bus.counters)), flush=True)
    bus.close()
    if ring is not None:
        ring.close()


def _start(args: list[str], env: dict | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, *args], env={**os.environ, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def start_router(endpoint: str, shm: bool) -> subprocess.Popen[str]:
    """The lmuav router service with this benchmark's config."""
    path = Path(tempfile.mkstemp(suffix=".json5", prefix="bench-router-")[1])
    path.write_text(json.dumps(zenoh_config("router", endpoint, shm, "router")))
    router = _start(["-m", "services.runtime.router", "--config", str(path)], {"LMUAV_ROUTER": endpoint})
    if not wait_for_endpoint(endpoint, 10):
        raise RuntimeError(f"router did not listen on {endpoint}")
    path.unlink()
    return router


def run_pair(mode: str, shm: bool, size: int, lat_n: int, thr_n: int, interval: float, ring: str = "") -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    env = {} if shm else {ENV_SHM_MB: "0"}
    router = None
    if mode == "router":
        router = start_router(endpoint, shm)
    lat: list[float] = []
    thr: list[float] = []
    lock = threading.Lock()
    shm_seen = [0]

    def on_frame(_key: str, msg: CameraFrame) -> None:
        if msg.shared is not None:
            decode_frame(msg)  # the pixels, in place: the frame has arrived once they can be read
        now = time.monotonic()
        with lock:
            (lat if msg.frame == "lat" else thr).append(now - msg.t if msg.frame == "lat" else now)

    bus = Bus(zenoh_config(mode, endpoint, shm, "sub"), name="bench-sub")
    bus.subscribe(KEY, on_frame, CameraFrame)
    if mode == "peer":
        wait_for_endpoint(endpoint, 10)
    spec = {"config": zenoh_config(mode, endpoint, shm, "pub"), "size": size, "lat_n": lat_n, "thr_n": thr_n,
            "interval": interval, "ring": ring}
    pub = _start(["-m", "benchmarks.bench_bus", "--child", json.dumps(spec)], env)
    out, err = pub.communicate(timeout=600)
    if pub.returncode != 0:
        raise RuntimeError(f"publisher failed: {err.strip().splitlines()[-1:]}")
    time.sleep(0.3)
    shm_seen[0] = bus.counters["received_shm"]
    bus.close()
    if router is not None:
        router.terminate()
        router.wait(5)
    counters = json.loads(out.strip().splitlines()[-1])
    with lock:
        thr_s = (thr[-1] - thr[0]) if len(thr) > 1 else float("nan")
        return {
            "lat_ms": [x * 1e3 for x in lat],
            "lat_n": lat_n,
            "thr_received": len(thr),
            "thr_n": thr_n,
            "msgs_per_s": (len(thr) - 1) / thr_s if len(thr) > 1 else float("nan"),
            "published_shm": counters.get("published_shm", 0),
            "received_shm": shm_seen[0],
        }


def codec_ms(size: int, n: int) -> float:
    """Encode + decode in one process: the Python copies every transfer pays."""
    image = os.urandom(size)
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        CameraFrame.from_wire(frame(size, i, "lat", image).to_wire())
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def recorder_rate(n: int, size: int) -> tuple[float, float]:
    """Messages/s and MB/s the recorder writes (decode, JSON with base64, zstd, fsync each 0.5 s)."""
    from services.recorder.recorder import Recorder

    with tempfile.TemporaryDirectory() as tmp:
        recorder = Recorder(tmp, max_backlog_bytes=1 << 34)
        if size <= 1000:
            payloads = [TargetTelemetry(vehicle="b", t=i, lon=114, lat=30, h=float(i)).to_wire() for i in range(n)]
        else:
            image = os.urandom(size)
            payloads = [frame(size, i, "rec", image).to_wire() for i in range(n)]
        key = keys.telemetry("b") if size <= 1000 else KEY
        t0 = time.perf_counter()
        for p in payloads:
            recorder.offer(key, p, 0)
        recorder.close(timeout_s=600)
        dt = time.perf_counter() - t0
        assert recorder.counters["recorded"] == n, recorder.counters
    return n / dt, n * len(payloads[0]) / dt / 1e6


def bus_rate_with_recorder(with_recorder: bool, n: int) -> float:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = start_router(endpoint, True)
    tmp = tempfile.TemporaryDirectory()
    rec = None
    if with_recorder:
        rec = _start(["-m", "services.recorder.service", "--out-dir", tmp.name], {"LMUAV_ROUTER": endpoint})
        time.sleep(2.0)
    result = run_on(endpoint, n)
    if rec is not None:
        rec.terminate()
        rec.wait(5)
    router.terminate()
    router.wait(5)
    tmp.cleanup()
    return result


def run_on(endpoint: str, n: int) -> float:
    arrivals: list[float] = []
    bus = Bus(zenoh_config("router", endpoint, True, "sub"), name="bench-sub")
    bus.subscribe(KEY, lambda _k, _m: arrivals.append(time.monotonic()), CameraFrame)
    spec = {"config": zenoh_config("router", endpoint, True, "pub"), "size": 1000, "lat_n": 0, "thr_n": n,
            "interval": 0}
    pub = _start(["-m", "benchmarks.bench_bus", "--child", json.dumps(spec)])
    pub.communicate(timeout=300)
    time.sleep(0.3)
    bus.close()
    return (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) if len(arrivals) > 1 else float("nan")


def _median_p90(values: list[float]) -> tuple[float, float]:
    if not values:
        return float("nan"), float("nan")
    ordered = sorted(values)
    return statistics.median(ordered), ordered[int(0.9 * (len(ordered) - 1))]


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return (f"{cpu}, {os.cpu_count()} cores, Linux {platform.release()}, Python {platform.python_version()}; "
            f"load average at start {load} (machine shared with other jobs)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks bus")
    parser.add_argument("--quick", action="store_true", help="fewer messages")
    parser.add_argument("--ring-only", action="store_true", help="only the raw frame through the shared-memory ring, beside Zenoh SHM")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        publisher(json.loads(args.child))
        return 0
    q = 4 if args.quick else 1
    plan = {"1 KB": (200 // q, 5000 // q, 0.005), "3 MB": (40 // q, 60 // q, 0.05), "36 MB": (20 // q, 12 // q, 0.25)}
    flags = " ".join(f for f, on in (("--quick", args.quick), ("--ring-only", args.ring_only)) if on)
    print(f"command: python -m benchmarks bus{' -- ' + flags if flags else ''}")
    print(f"machine: {_machine()}")
    print(f"date: {datetime.now(UTC):%Y-%m-%d %H:%M} UTC\n")
    print("| topology | SHM | payload | latency median ms | p90 ms | received (latency) | throughput msg/s | MB/s "
          "| received (throughput) | via SHM |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    combos = [(m, shm, label) for m in ("router", "peer") for shm in (True, False) for label in SIZES]
    for mode, shm, label in [("router", True, "36 MB")] if args.ring_only else combos:
        size = SIZES[label]
        lat_n, thr_n, interval = plan[label]
        r = run_pair(mode, shm, size, lat_n, thr_n, interval)
        med, p90 = _median_p90(r["lat_ms"])
        print(f"| {mode} | {'on' if shm else 'off'} | {label} | {med:.2f} | {p90:.2f} | {len(r['lat_ms'])}/{lat_n} "
              f"| {r['msgs_per_s']:.0f} | {r['msgs_per_s'] * size / 1e6:.0f} | {r['thr_received']}/{thr_n} "
              f"| {r['received_shm']} |", flush=True)
    print("\n| raw 36 MB frame, shared-memory frame ring (router) | latency median ms | p90 ms "
          "| received (latency) | throughput msg/s | received (throughput) |")
    print("|---|---|---|---|---|---|")
    lat_n, thr_n, interval = plan["36 MB"]
    for ring in ("in place", "copied in"):
        r = run_pair("router", True, SIZES["36 MB"], lat_n * 2, thr_n * 4, interval, ring)
        med, p90 = _median_p90(r["lat_ms"])
        print(f"| {ring} | {med:.2f} | {p90:.2f} | {len(r['lat_ms'])}/{lat_n * 2} | {r['msgs_per_s']:.0f} "
              f"| {r['thr_received']}/{thr_n * 4} |", flush=True)
    if args.ring_only:
        return 0
    print("\n| payload | encode+decode in one process, median ms |")
    print("|---|---|")
    for label, size in SIZES.items():
        print(f"| {label} | {codec_ms(size, 10 if size > 1e6 else 200):.2f} |", flush=True)
    print("\n| recorder input | messages/s written | MB/s of wire payload |")
    print("|---|---|---|")
    for label, n, size in (("TargetTelemetry (~300 B)", 20000 // q, 300), ("3 MB JPEG frame", 40 // q, SIZES["3 MB"])):
        rate, mbps = recorder_rate(n, size)
        print(f"| {label} | {rate:.0f} | {mbps:.1f} |", flush=True)
    n = 5000 // q
    without, with_rec = bus_rate_with_recorder(False, n), bus_rate_with_recorder(True, n)
    print("\n| 1 KB frames through the router | msg/s at a subscriber |")
    print("|---|---|")
    print(f"| no recorder | {without:.0f} |\n| recorder subscribed to ** | {with_rec:.0f} |")
    print(f"| ratio | {with_rec / without:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
