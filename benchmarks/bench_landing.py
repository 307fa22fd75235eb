"""Landing recogniser speed on one core at 2560 x 1944 (the paper: 0.5 s per image), from JPEG bytes and from
decoded arrays: JPEG bytes as the recogniser takes them (one decode to the stored 4:2:0 planes) against a full
OpenCV decode first (the plain way).
Times are the calling thread's CPU time (``time.thread_time``, OpenCV on one thread), which a loaded machine
inflates less than wall time.

    python -m benchmarks landing -- [--dataset DIR] [--count N] [--seed 1000] [--difficulty hard] [--against TREE]
                                    [--stages]

Without --dataset a set is simulated into a temporary folder (seed 1000 by default: no test or tuning used it).
With --against (a checkout of other code, e.g. a ``git worktree`` of an older commit) the recogniser of this
tree and of TREE run side by side in two worker processes, image by image, alternating which goes first, and
the load average is printed before and after: before/after figures from one run on the same machine state.
With --stages, where this tree's time goes: thread CPU per image of each stage the detector calls (timed where
``services.landing.detector`` calls them), and the rest (its own Python, results, the levels' sheet checks).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from benchmarks.side_by_side import SideBySide

if TYPE_CHECKING:
    from services.landing.detector import LandingDetector

STAGES = {
    "decode to planes": ("jpeg_ycc420_planes", None),
    "levels from planes (half, 640)": ("Ycc420Pixels", "bgr_half"),
    "segment, whole level": ("segment", None),
    "segment, windows": ("segment_windows", None),
    "paper seeds (640 level)": ("Segmentation", "seeds"),
    "window boxes": ("marker_windows", None),
    "recognise (all tries)": ("recognise", None),
    "sheet verification": ("PlatformVerifier", "check"),
}
"""Stages by the name under which ``services.landing.detector`` calls them (a function, or a class and method)."""


def stage_times(det: LandingDetector, blobs: list[bytes]) -> dict[str, list[float]]:
    """Thread CPU (ms) per image of each of STAGES and in total, the detector's calls wrapped with timers."""
    import services.landing.detector as detector_module

    spent = dict.fromkeys(STAGES, 0.0)
    restore = []

    def timed(stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            t0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[stage] += (time.thread_time() - t0) * 1000
        return call

    for stage, (name, method) in STAGES.items():
        owner = detector_module if method is None else getattr(detector_module, name)
        attr = name if method is None else method
        restore.append((owner, attr, getattr(owner, attr)))
        setattr(owner, attr, timed(stage, getattr(owner, attr)))
    per_image: dict[str, list[float]] = {k: [] for k in [*STAGES, "total"]}
    try:
        for blob in blobs:
            for k in spent:
                spent[k] = 0.0
            t0 = time.thread_time()
            det.detect(blob)
            per_image["total"].append((time.thread_time() - t0) * 1000)
            for k, v in spent.items():
                per_image[k].append(v)
    finally:
        for owner, attr, fn in restore:
            setattr(owner, attr, fn)
    return per_image


def _stats(ms: list[float]) -> str:
    ms = sorted(ms)
    p90 = ms[min(len(ms) - 1, int(0.9 * len(ms)))]
    return (f"median {statistics.median(ms):7.1f} ms  mean {statistics.fmean(ms):7.1f} ms  p90 {p90:7.1f} ms  "
            f"-> {1000 / statistics.fmean(ms):5.1f} images/s")


_WORKER = """
import sys, time, cv2
cv2.setNumThreads(1)
from services.landing.detector import LandingDetector
det = LandingDetector()
for line in sys.stdin:
    data = open(line.rstrip("\\n"), "rb").read()
    t0 = time.thread_time()
    d = det.detect(data)
    print((time.thread_time() - t0) * 1000, int(d.recognized), d.levels_tried, flush=True)
"""


def side_by_side(paths: list[Path], tree: Path) -> None:
    """This tree's recogniser against ``tree``'s on the same images, alternating, in two worker processes."""
    pair = SideBySide(_WORKER, tree)
    names = pair.labels
    pair.ask_both(0, str(paths[0]))  # warm both (imports, tables) on the first image
    print(f"landing side by side, {len(paths)} images, thread CPU per image, 1 thread; load {os.getloadavg()}")
    ms: dict[str, list[float]] = {n: [] for n in names}
    hits: dict[str, int] = dict.fromkeys(names, 0)
    for k, path in enumerate(paths):
        for name, answer in zip(names, pair.ask_both(k, str(path)), strict=True):
            t, recognised, _levels = answer.split()
            ms[name].append(float(t))
            hits[name] += recognised == "1"
    pair.close()
    for name in names:
        print(f"  {name:40s} {_stats(ms[name])}  recognised {hits[name]}")
    ratio = statistics.fmean(ms[names[1]]) / statistics.fmean(ms[names[0]])
    per_image = statistics.median(b / a for a, b in zip(ms[names[0]], ms[names[1]], strict=True))
    print(f"  speed-up of this tree: x{ratio:.2f} (means), x{per_image:.2f} (median per image); load {os.getloadavg()}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks landing")
    parser.add_argument("--dataset", type=Path, help="an existing landing set (default: simulate one)")
    parser.add_argument("--count", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--difficulty", default="hard")
    parser.add_argument("--against", type=Path, help="another checkout to time side by side with this one")
    parser.add_argument("--stages", action="store_true", help="thread CPU per image of each detector stage")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)  # one core, as the target says

    from lmuav.datasets import LandingDataset
    from lmuav.sim.landing import simulate_landing
    from services.landing.detector import LandingDetector

    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset or simulate_landing(Path(tmp) / "set", count=args.count, seed=args.seed,
                                                difficulty_name=args.difficulty, show_progress=False)
        ds = LandingDataset.load(root)
        names = ds.images[: args.count]
        blobs = [(ds.root / n).read_bytes() for n in names]
    if args.against is not None:
        side_by_side([ds.root / n for n in names], args.against.resolve())
        return 0
    visible = {t.image: t.visible for t in ds.truth or []}
    det = LandingDetector()
    det.detect(blobs[0])  # warm caches (profile, tables)
    if args.stages:
        per_image = stage_times(det, blobs)
        total = statistics.fmean(per_image["total"])
        print(f"landing stages, {len(blobs)} images from {root}, thread CPU per image, 1 thread; load {os.getloadavg()}")
        per_image["rest"] = [t - sum(v[i] for k, v in per_image.items() if k != "total")
                             for i, t in enumerate(per_image["total"])]
        for k, v in per_image.items():
            print(f"  {k:32s} mean {statistics.fmean(v):6.2f} ms  ({100 * statistics.fmean(v) / total:4.1f} %)  "
                  f"max {max(v):6.1f} ms")
        return 0

    runs: dict[str, list[float]] = {"jpeg bytes (planes decode)": [], "jpeg, full decode first": [], "decoded array": []}
    by_levels: dict[int, list[float]] = {}
    by_kind: dict[str, list[float]] = {"platform recognised": [], "platform missed": [], "no platform": []}
    for name, blob in zip(names, blobs, strict=True):
        t0 = time.thread_time()
        d = det.detect(blob)
        runs["jpeg bytes (planes decode)"].append((time.thread_time() - t0) * 1000)
        by_levels.setdefault(d.levels_tried, []).append(runs["jpeg bytes (planes decode)"][-1])
        kind = "no platform" if not visible.get(name, True) else ("platform recognised" if d.recognized else "platform missed")
        by_kind[kind].append(runs["jpeg bytes (planes decode)"][-1])
        t0 = time.thread_time()
        img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
        det.detect(img)
        runs["jpeg, full decode first"].append((time.thread_time() - t0) * 1000)
        t0 = time.thread_time()
        det.detect(img)
        runs["decoded array"].append((time.thread_time() - t0) * 1000)
    h, w = cv2.imdecode(np.frombuffer(blobs[0], np.uint8), cv2.IMREAD_REDUCED_COLOR_8).shape[:2]
    origin = f"{root}" if args.dataset else f"{root} (simulated: {args.difficulty}, seed {args.seed})"
    print(f"landing recogniser, {len(blobs)} images ~{w * 8}x{h * 8} from {origin}; "
          f"{platform.processor() or platform.machine()}, python {platform.python_version()}, opencv {cv2.__version__}, 1 thread")
    for k, v in runs.items():
        print(f"  {k:28s} {_stats(v)}")
    base = statistics.fmean(runs["jpeg, full decode first"])
    print(f"  planes decode speed-up over a full decode first: x{base / statistics.fmean(runs['jpeg bytes (planes decode)']):.2f}")
    for k, v in by_kind.items():
        if v:
            print(f"  {k:28s} n={len(v):4d} {_stats(v)}")
    for n, v in sorted(by_levels.items()):
        print(f"  {n} level(s) tried            n={len(v):4d} {_stats(v)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
