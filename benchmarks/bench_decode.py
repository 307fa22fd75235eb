"""Observer chain throughput on 4000x3000 JPEGs, decoding included: `python -m benchmarks decode [-- --dataset DIR]`.

Measures on one dataset (default: a fresh simulated flight, seed 150, paper setting):
- JPEG decoding of a full frame alone (cv2.imdecode), median ms;
- the chain per frame on one core (read + decode JPEG + ROI + matcher + colour), median ms and per-stage medians;
- the colour stage (decode_matches) alone, median ms;
- frames/s of `lmuav decode` with 1 and 2 worker processes (end to end, results written).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from lmuav.datasets import FlightDataset
from lmuav.pipeline import Chain, camera_frame
from services.colour import decode_matches
from services.matcher.match import match_roi
from services.roi import extract_roi, select_prior
from services.roi.prior import telemetry_from_record


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks decode")
    parser.add_argument("--dataset", type=Path, help="flight dataset (default: simulate 12 frames, seed 150)")
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    tmp = None
    dataset = args.dataset
    if dataset is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-decode-")
        dataset = Path(tmp.name) / "ds"
        subprocess.run(
            [sys.executable, "-m", "lmuav.cli", "sim", "flight", str(dataset), "--seed", "150",
             "--control-points", str(max(1, args.frames // 2)), "--frames-per-point", "2", "--quiet"],
            check=True,
        )  # fmt: skip
    ds = FlightDataset.load(dataset, with_truth=False)
    frames = ds.frames[: args.frames]
    jpeg_ms = []
    for rec in frames:
        data = np.frombuffer(ds.image_path(rec.frame).read_bytes(), np.uint8)
        t0 = time.perf_counter()
        cv2.imdecode(data, cv2.IMREAD_COLOR)
        jpeg_ms.append((time.perf_counter() - t0) * 1e3)
    chain = Chain(ds)
    frame_ms, colour_ms, stages = [], [], {}
    for i in range(len(frames)):
        t0 = time.perf_counter()
        results = chain.process(i)
        frame_ms.append((time.perf_counter() - t0) * 1e3)
        for r in results:
            for k, v in r.stage_ms.items():
                stages.setdefault(k, []).append(v)
    # the colour stage alone, on the matches of the frames that reached it
    for i, rec in enumerate(frames):
        prior = select_prior(ds.telemetry, rec.t, chain.vehicles[0], 1.0).record
        if prior is None:
            continue
        data = ds.image_path(rec.frame).read_bytes()
        frame = camera_frame(ds, i, data, "jpeg", "bench")
        roi = extract_roi(frame, telemetry_from_record(prior), chain.template)
        matches = match_roi(roi, chain.template)
        if matches.status != "ok":
            continue
        if decode_matches(matches, chain.template, code=chain.code).sequence is None:
            continue  # stopped before the colours (too few LEDs): not a colour-stage timing
        for _ in range(5):
            t0 = time.perf_counter()
            decode_matches(matches, chain.template, code=chain.code)
            colour_ms.append((time.perf_counter() - t0) * 1e3)
    throughput = {}
    for workers in (1, 2):
        out = Path(tempfile.mkdtemp(prefix="bench-decode-out-")) / "r.jsonl"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "lmuav.cli", "decode", str(dataset), "--out", str(out), "--workers", str(workers)],
                       check=False, capture_output=True)  # fmt: skip
        throughput[workers] = len(ds.frames) / (time.perf_counter() - t0)
    figures = {
        "frames": len(frames),
        "image": f"{ds.manifest.camera.width}x{ds.manifest.camera.height}",
        "jpeg_decode_ms_median": _median(jpeg_ms),
        "chain_ms_per_frame_median_1core": _median(frame_ms),
        "stage_ms_median": {k: round(_median(v), 2) for k, v in sorted(stages.items())},
        "colour_ms_median": _median(colour_ms),
        "colour_samples": len(colour_ms),
        "decode_cli_frames_per_s": {f"{k}_workers": round(v, 2) for k, v in throughput.items()},
        "decode_cli_frames": len(ds.frames),
    }
    print(json.dumps(figures, indent=2))
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
