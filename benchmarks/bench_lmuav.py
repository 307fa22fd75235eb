"""Light-marker UAV side: optical code speed, LED link latency against the firmware in simavr, hover-latch
accuracy on scripted flights (seeds >= 1000, nothing was tuned on them), firmware size.

    .venv/bin/python -m benchmarks.bench_lmuav [--seeds 1000-1019] [--links 200]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lmuav.geometry import geodetic_to_enu
from schemas.led_link import Mode, show_frame
from schemas.optical_code import encode_position, recover_position, symbols_of
from services.telemetry.core import TelemetryConfig, TelemetryCore
from services.telemetry.led_driver import LedLink, Pattern
from services.telemetry.plan import fly, load_plan

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from firmware_sim import FIRMWARE, PtyFirmware, build, run_script  # noqa: E402

ORIGIN = {"lon": 113.9065568, "lat": 29.7940299, "h": 150.0}


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def bench_code(n: int = 20000) -> None:
    rng = np.random.default_rng(1000)
    pts = np.column_stack([rng.uniform(-179, 179, n), rng.uniform(-85, 85, n), rng.uniform(-100, 5000, n)])
    t0 = time.perf_counter()
    seqs = [encode_position(*p) for p in pts]
    t1 = time.perf_counter()
    for s, p in zip(seqs, pts, strict=True):
        recover_position(s, *p)
    t2 = time.perf_counter()
    print(f"optical code: encode {(t1 - t0) / n * 1e6:.1f} us, recover {(t2 - t1) / n * 1e6:.1f} us per position (n={n})")


def bench_firmware(links: int) -> None:
    out = build()
    size = re.search(r"flash .*\(static\)", out)
    print(f"firmware size: {size.group(0) if size else '?'}")
    frame = show_frame(1, Mode.CODE, 100, symbols_of(encode_position(113.9, 29.79, 150)))
    sim = run_script([("run", 5), ("send", frame), ("run", 10)])
    bytes_us = len(frame) * 10 / 117647 * 1e6
    print(f"simavr: frame of {len(frame)} bytes takes {bytes_us:.0f} us on the wire; the LEDs latch "
          f"{sim.leds[1].t_us - 5000:.0f} us after its first byte (simulated time, incl. 570 us of WS2812 data)")
    fw = PtyFirmware()
    try:
        link = LedLink(fw.path)
        codes = [encode_position(113.9 + i * 1e-6, 29.79, 150) for i in range(links)]
        rtt = []
        for c in codes:
            t = time.perf_counter()
            link.show(Pattern(Mode.CODE, 80, c))
            rtt.append((time.perf_counter() - t) * 1e3)
        link.close()
    finally:
        fw.stop()
    q = statistics.quantiles(rtt, n=20)
    print(f"host show() -> ack through a pty to simavr in real time: median {statistics.median(rtt):.2f} ms, "
          f"p95 {q[18]:.2f} ms (n={links})")


def bench_latch(seeds: list[int]) -> None:
    errors_h, errors_v, delays, extra, false_jumps = [], [], [], 0, 0
    for seed in seeds:
        rng = np.random.default_rng(seed)
        hovers = [np.zeros(3)]
        legs: list[dict] = [{"hover_s": 6}]
        for _ in range(4):
            goal = hovers[-1] + np.array([*rng.uniform(-40, 40, 2), rng.uniform(-10, 10)])
            hovers.append(goal)
            legs += [{"to": dict(zip("enu", goal.tolist(), strict=True)), "speed_mps": float(rng.uniform(2, 8))},
                     {"hover_s": float(rng.uniform(5, 10))}]
        plan = {"version": 1, "origin": ORIGIN, "rate_hz": 10, "seed": seed, "legs": legs,
                "noise_m": {"horizontal": 0.015, "vertical": 0.025}}
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "p.json"
            path.write_text(json.dumps(plan))
            samples = fly(load_plan(path), 0.0)
        core = TelemetryCore(TelemetryConfig("bench"))
        latched: dict[str, tuple[float, np.ndarray]] = {}
        for s in samples:
            core.update(s, now=s.t)
            if core.deployment_id and core.deployment_id not in latched:
                pos = core.wanted.position
                latched[core.deployment_id] = (s.t, geodetic_to_enu(*pos, ORIGIN["lon"], ORIGIN["lat"], ORIGIN["h"]))
        extra += abs(len(latched) - len(hovers))
        false_jumps += core.counters["jumps_refused"]
        for (_, enu), truth in zip(latched.values(), hovers, strict=False):
            errors_h.append(float(np.linalg.norm(enu[:2] - truth[:2])) * 100)
            errors_v.append(abs(float(enu[2] - truth[2])) * 100)
        delays.append(next(iter(latched.values()))[0])  # the first hover starts at t = 0
    print(f"hover latch over {len(seeds)} flights (seeds {seeds[0]}-{seeds[-1]}), 5 hovers each, GNSS noise "
          f"1.5 cm h / 2.5 cm v: latched-point error horizontal median {statistics.median(errors_h):.2f} cm "
          f"(max {max(errors_h):.2f}), vertical median {statistics.median(errors_v):.2f} cm (max {max(errors_v):.2f}); "
          f"first latch {statistics.median(delays):.1f} s after the hover began; missed or extra deployments: {extra}; "
          f"good positions refused as jumps: {false_jumps}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_lmuav")
    p.add_argument("--seeds", default="1000-1019")
    p.add_argument("--links", type=int, default=200)
    args = p.parse_args(argv)
    print(f"machine: {subprocess.run(['uname', '-srm'], capture_output=True, text=True).stdout.strip()}, "
          f"firmware in {FIRMWARE}")
    bench_code()
    bench_firmware(args.links)
    bench_latch(_seeds(args.seeds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
