"""ROI + light-spot time per frame of a simulated flight, and JPEG decoding measured apart.

    .venv/bin/python -m benchmarks roi -- --dataset /work/data/roi_paper_s1100 [--repeats 3]

For each in-view frame: the image is decoded (OpenCV, full size; also at 1/2 and 1/4 with
IMREAD_REDUCED_COLOR_* for comparison, which the detector cannot use since LEDs are a few
pixels wide; and only the ROI's region, as the chain decodes it), then ``extract_roi`` runs on the decoded array (``image=``) ``--repeats`` times.
Reported: medians of wall time and of thread CPU time (fairer on a loaded machine), by range bin,
with the ROI size in megapixels. One core: the process is pinned to CPU 0 where the OS allows.

    .venv/bin/python -m benchmarks roi -- --dataset DIR --against TREE [--repeats 3]

times this tree's ``extract_roi`` and TREE's (another checkout, e.g. a ``git worktree`` of an older commit)
side by side: two worker processes on CPU 0, frame by frame, alternating which goes first, each decoding the
frame itself (untimed); per frame the median thread CPU time of the repeats. Before/after from one run on
one machine state, with the load average at the start and the end.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from benchmarks.side_by_side import SideBySide
from lmuav.datasets import FlightDataset
from schemas.led_template import load_template
from services.frames.images import decode_region
from services.frames.sources import DatasetFrameSource
from services.roi import RoiConfig, extract_roi, select_prior
from services.roi.evaluate import range_bin
from services.roi.prior import telemetry_from_record


def _timed(fn, *args, **kwargs) -> tuple[float, float, object]:
    w0, c0 = time.perf_counter(), time.thread_time()
    out = fn(*args, **kwargs)
    return (time.perf_counter() - w0) * 1e3, (time.thread_time() - c0) * 1e3, out


_SIDE_WORKER = """
import os, statistics, sys, time
import cv2, numpy as np
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {0})
cv2.setNumThreads(1)
from lmuav.datasets import FlightDataset
from schemas.led_template import load_template
from services.frames.sources import DatasetFrameSource
from services.roi import RoiConfig, extract_roi, select_prior
from services.roi.prior import telemetry_from_record
dataset = FlightDataset.load(sys.argv[1])
template = load_template(dataset.manifest.led_template)
config = RoiConfig()
frames = {item.name: item.frame for item in DatasetFrameSource(dataset.root) if item.frame is not None}
for line in sys.stdin:
    name, vehicle, repeats = line.split()
    frame = frames[name]
    image = cv2.imdecode(np.frombuffer(frame.image, np.uint8), cv2.IMREAD_COLOR)
    prior = telemetry_from_record(select_prior(dataset.telemetry, frame.t, vehicle, config.max_gap_s).record)
    cpu = []
    for _ in range(int(repeats)):
        start = time.thread_time()
        extract_roi(frame, prior, template, image=image, config=config)
        cpu.append((time.thread_time() - start) * 1e3)
    print(statistics.median(cpu), flush=True)
"""


def side_by_side(dataset: FlightDataset, tree: Path, repeats: int, limit: int | None) -> None:
    """This tree's extract_roi against ``tree``'s on the same frames, alternating, in two worker processes."""
    pair = SideBySide(_SIDE_WORKER, tree, (str(dataset.root),))
    config = RoiConfig()
    jobs = [
        (t.frame, t.vehicle, range_bin(t.range_m)) for t in dataset.truth or []
        if t.in_view and select_prior(dataset.telemetry, _frame_time(dataset, t.frame), t.vehicle, config.max_gap_s).record is not None
    ][:limit]
    start_load = os.getloadavg()[0]
    ms: dict[str, list[float]] = {label: [] for label in pair.labels}
    for k, (frame, vehicle, _bin) in enumerate(jobs):
        for label, answer in zip(pair.labels, pair.ask_both(k, f"{frame} {vehicle} {repeats}"), strict=True):
            ms[label].append(float(answer))
    pair.close()
    this, other = ms.values()
    print(f"ROI + spots side by side, {dataset.root}, {len(jobs)} frames x {repeats} repeats, thread CPU ms median per frame, "
          f"one core; load {start_load:.1f} -> {os.getloadavg()[0]:.1f}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print("| range | frames | " + " | ".join(pair.labels) + " | ratio (median per frame) |")
    print("| --- | --- | --- | --- | --- |")
    for key in ["all"] + sorted({b for _f, _v, b in jobs}):
        sel = [i for i, job in enumerate(jobs) if key == "all" or job[2] == key]
        a, b = [this[i] for i in sel], [other[i] for i in sel]
        print(f"| {key} | {len(sel)} | {statistics.median(a):.2f} | {statistics.median(b):.2f} | x{statistics.median(x / y for x, y in zip(a, b, strict=True)):.2f} |")


def _frame_time(dataset: FlightDataset, name: str) -> float:
    return next(f.t for f in dataset.frames if f.frame == name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--against", type=Path, help="another checkout to time side by side with this one")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})
    cv2.setNumThreads(1)
    dataset = FlightDataset.load(args.dataset)
    if args.against is not None:
        side_by_side(dataset, args.against.resolve(), args.repeats, args.limit)
        return 0
    template = load_template(dataset.manifest.led_template)
    truth = {(t.frame, t.vehicle): t for t in dataset.truth or [] if t.in_view}
    config = RoiConfig()
    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    decode: dict[str, list[float]] = defaultdict(list)
    items = list(DatasetFrameSource(dataset.root))[: args.limit]
    for item in items:
        if item.frame is None:
            continue
        data = np.frombuffer(item.frame.image, np.uint8)
        for name, flag in (("full", cv2.IMREAD_COLOR), ("1/2", cv2.IMREAD_REDUCED_COLOR_2), ("1/4", cv2.IMREAD_REDUCED_COLOR_4)):
            wall, _, img = _timed(cv2.imdecode, data, flag)
            decode[name].append(wall)
            if name == "full":
                image = img
        for (frame, vehicle), t in truth.items():
            if frame != item.name:
                continue
            choice = select_prior(dataset.telemetry, item.frame.t, vehicle, config.max_gap_s)
            if choice.record is None:
                continue
            prior = telemetry_from_record(choice.record)
            walls, cpus = [], []
            for _ in range(args.repeats):
                wall, cpu, roi = _timed(extract_roi, item.frame, prior, template, image=image, config=config)
                walls.append(wall)
                cpus.append(cpu)
            mpx = 0.0 if roi.roi is None else (roi.roi[2] - roi.roi[0]) * (roi.roi[3] - roi.roi[1]) / 1e6
            if roi.roi is not None:  # what the chain decodes: only the ROI's MCUs (services.frames.images.decode_region)
                decode["ROI region"].append(_timed(decode_region, item.frame, tuple(int(v) for v in roi.roi))[0])
            for key in ("all", range_bin(t.range_m)):
                rows[key].append((statistics.median(walls), statistics.median(cpus), mpx))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; "
          f"dataset {args.dataset}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print("| frames | range | ROI Mpx median | ROI + spots wall ms median | p90 | thread CPU ms median |")
    print("| --- | --- | --- | --- | --- | --- |")
    for key in ["all"] + sorted(k for k in rows if k != "all"):
        r = np.array(rows[key])
        print(f"| {len(r)} | {key} | {np.median(r[:, 2]):.2f} | {np.median(r[:, 0]):.1f} | {np.percentile(r[:, 0], 90):.1f} | {np.median(r[:, 1]):.1f} |")
    print("| JPEG decode, 4000x3000 | OpenCV full | 1/2 | 1/4 | ROI region only (libjpeg-turbo cut, what the chain does) |")
    print("| --- | --- | --- | --- | --- |")
    medians = [statistics.median(decode[k]) if decode[k] else float("nan") for k in ("full", "1/2", "1/4", "ROI region")]
    print("| wall ms median | " + " | ".join(f"{m:.1f}" for m in medians) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
