"""Flight simulator render speed: a 60-frame, 4000x3000 paper-difficulty flight, with 1 and 2 worker processes.

Reports wall time, seconds per frame, CPU seconds per frame (what an idle machine's wall time would
approach per core) and the load average while it ran (the machine may be shared), and
prints a markdown row for docs/benchmarks.md.

``python -m benchmarks sim [-- --frames 60 --repeats 1 --workers 1,2]``
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

from lmuav.sim.flight import simulate_flight


def _cpu_seconds() -> float:
    """User + system CPU of this process and its finished children (the render workers)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench sim")
    ap.add_argument("--frames", type=int, default=60, help="frames (2 per control point)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--quick", action="store_true", help="12 frames, one repeat")
    args = ap.parse_args(argv)
    frames = 12 if args.quick else args.frames
    points = max(1, frames // 2)
    rows = []
    for workers in (int(w) for w in args.workers.split(",")):
        walls, loads, cpus = [], [], []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                start, cpu0 = time.perf_counter(), _cpu_seconds()
                summary = simulate_flight(
                    Path(tmp) / "flight", seed=args.seed, control_points=points, frames_per_point=2,
                    difficulty="paper", show_progress=False, workers=workers,
                )
                walls.append(time.perf_counter() - start)
                cpus.append(_cpu_seconds() - cpu0)
                loads.append(os.getloadavg()[0])
        wall = statistics.median(walls)
        cpu = statistics.median(cpus) / summary.frames
        rows.append((workers, summary.frames, wall, wall / summary.frames, cpu, statistics.median(loads)))
    date = datetime.now(UTC).strftime("%Y-%m-%d")
    machine = f"{platform.node()} {os.cpu_count()} cores"
    print("| workers | frames | wall s (median) | wall s/frame | CPU s/frame | load avg (1 min) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for w, n, wall, per, cpu, load in rows:
        print(f"| {w} | {n} | {wall:.1f} | {per:.2f} | {cpu:.2f} | {load:.1f} |")
    print(f"\n`python -m benchmarks sim -- --frames {frames}`, seed {args.seed}, {machine}, {date}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
