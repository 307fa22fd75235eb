"""GCP store: consensus vs single-photo decoding on simulated flights, and ingest throughput.

Consensus: the simulator's flight plan (``lmuav sim flight``'s geometry, timing and link
telemetry with its drifting bias, hard setting, no images rendered) gives the truth; decode
results come from that truth with colour errors injected at a hard rate (evaluate.ErrorModel
below), and the store groups them by hovers found in the telemetry, as for a batch
``lmuav gcp ingest results.jsonl --dataset``. Seeds >= 1000 (nothing was tuned on them).

    .venv/bin/python -m benchmarks.bench_gcp [--seeds 1000-1009] [--frames-per-point 6] [--n 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lmuav.sim.presets import camera_preset, difficulty_preset
from lmuav.sim.scenario import plan_flight
from schemas.base import Message
from schemas.dataset import FlightTruth
from schemas.led_template import load_template
from schemas.messages import TargetTelemetry
from services.gcp_store.evaluate import ErrorModel, evaluate, inject_errors, synthetic_flight
from services.gcp_store.sources import results_messages
from services.gcp_store.store import GcpStore

HARD = ErrorModel(p_no_decode=0.25, p_symbol=0.015, p_confusion=0.12, p_verify_miss=0.3)
"""Hard decoder errors: a quarter of the photos give no code, about 35 % of codes are wrong
(paper setting measured 24 %), and 30 % of the wrong codes that pass the check digit slip past
the other gates too."""

MEASURED_HARD = ErrorModel(
    p_no_decode=0.77, p_symbol=0.033, p_confusion=0.17, p_verify_miss=0.3, p_hidden=0.35, p_refused=0.0,
    right_confidence=(0.85, 1.0), p_confident_wrong=1 / 3,
)
"""The real image chain at the hard setting (``lmuav decode`` of 2026-12-14 20:20 on tuning flights
gcp_dev100 and gcp_dev160_hard, 99 photos of the target in view): 77 % give no code; of the 23
codes 8 had one LED hidden and its digit filled from the check digit, 13 were wrong (4 by three or
more symbols: colour confusion; 9 by one or two), 6 were accepted and all right (0 of the 2 wrong
codes passing the check digit were accepted: HARD's 30 % kept). Symbol confidences from the colour
stage's benchmark (docs/benchmarks.md, seed 1310): 2 of 6 wrong symbols at >= 0.8, right symbols'
1st percentile 0.87 (HARD: every wrong symbol below 0.8, a third of the right ones too). Far harsher than HARD."""

HARD_SURE = ErrorModel(
    p_no_decode=0.25, p_symbol=0.015, p_confusion=0.12, p_verify_miss=0.3,
    right_confidence=(0.85, 1.0), p_confident_wrong=1 / 3,
)
"""HARD's rates with the measured symbol confidences: a third of the wrong symbols look sure."""

STRESS = ErrorModel(p_no_decode=0.25, p_symbol=0.015, p_confusion=0.3, p_verify_miss=0.6)
"""Far past the target: 30 % colour confusions, 60 % of the wrong codes that pass the check digit accepted
(pairs of photos with the same confusion find the consensus's limits)."""

ERROR_MODELS = {"hard": HARD, "hard-sure": HARD_SURE, "measured": MEASURED_HARD, "stress": STRESS}


def planned_flight(seed: int, frames_per_point: int, difficulty: str = "hard"):
    """Truth, frame times and telemetry of a simulated flight, without rendering its images."""
    seq = np.random.SeedSequence(seed).spawn(3)[0]
    plan = plan_flight(
        np.random.default_rng(seq), "urban", difficulty_preset(difficulty), camera_preset("tele"), load_template(),
        23, frames_per_point, 4,
    )
    truth, times = [], {}
    for shot in plan.shots:
        cp = plan.control_points[shot.cp]
        frame = f"frames/{shot.index + 1:04d}.jpg"
        times[frame] = shot.t
        truth.append(FlightTruth(frame=frame, vehicle="lmuav-1", in_view=shot.placement != "outside",
                                 sequence=cp.sequence, lon=cp.lon, lat=cp.lat, h=cp.h, center_px=(2000.0, 1500.0)))
    telemetry = [
        TargetTelemetry(vehicle=r["vehicle"], t=r["t"], lon=r["lon"], lat=r["lat"], h=r["h"], yaw=r.get("yaw"))
        for r in plan.telemetry
    ]
    return truth, times, telemetry


def consensus_eval(
    seeds: list[int], frames_per_point: int, min_agree: int, tmp: Path, errors: ErrorModel = HARD,
    confidences: bool = True,
) -> None:
    """``confidences=False``: the decode results as a results.jsonl carries them (results.md has no symbol confidences)."""
    total: dict[str, int] = {}
    for seed in seeds:
        truth, times, telemetry = planned_flight(seed, frames_per_point)
        decodes = inject_errors(truth, times, errors, random.Random(seed))
        if not confidences:
            decodes = [d.model_copy(update={"symbol_confidence": None}) for d in decodes]
        with GcpStore(tmp / f"eval{seed}.sqlite", synchronous="NORMAL") as store:
            from services.gcp_store.consensus import ConsensusConfig

            store.set_consensus_config(ConsensusConfig(min_agree=min_agree))
            store.ingest(telemetry + decodes, "bench")
            ev = evaluate(store, truth)
        for k, v in ev.as_dict().items():
            if isinstance(v, int):
                total[k] = total.get(k, 0) + v
        print(f"seed {seed}: {ev.as_dict()} {ev.wrong}")
    n = total["truth_points"]
    print(f"\nseeds {seeds[0]}-{seeds[-1]}, {frames_per_point} photos per point, k={min_agree}, {errors},"
          f" {'with' if confidences else 'without'} symbol confidences: {n} control points")
    print(f"  consensus:    {total['consensus_confirmed_right']} right ({100 * total['consensus_confirmed_right'] / n:.1f} %),"
          f" {total['consensus_confirmed_wrong']} wrong, {total['consensus_unconfirmed']} unconfirmed")
    print(f"  single photo: {total['single_photo_right']} right ({100 * total['single_photo_right'] / n:.1f} %),"
          f" {total['single_photo_wrong']} wrong, {total['single_photo_none']} without an accepted photo")
    print(f"  accepted photos: {total['photos_accepted']}, wrong {total['photos_accepted_wrong']}")


def ingest_bench(n: int, repeats: int, tmp: Path) -> None:
    rng = random.Random(7)
    messages = []
    k = 0
    while sum(1 for m in messages if not isinstance(m, TargetTelemetry)) < n:
        truth, times, telemetry = synthetic_flight(rng, n_points=23, photos_per_point=8, vehicle=f"v{k}")
        messages += telemetry + inject_errors(truth, times, ErrorModel(p_no_decode=0.0), rng)
        k += 1
    telemetry = [m for m in messages if isinstance(m, TargetTelemetry)]
    decodes = [m for m in messages if not isinstance(m, TargetTelemetry)]
    # the batch path: a results.jsonl as `lmuav decode` writes it (one file for all vehicles, so frames get
    # the vehicle's name), parsed and validated line by line as `lmuav gcp ingest` does
    results = tmp / "results.jsonl"
    with results.open("w") as fh:
        for d in decodes:
            line = {**d.result_line(), "frame": f"{d.vehicle}/{d.frame}", "symbol_confidence": d.symbol_confidence}
            fh.write(json.dumps(line) + "\n")
    frame_times = {f"{d.vehicle}/{d.frame}": d.t for d in decodes}

    def timed(store: GcpStore, batch: Iterable[Message]) -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        store.ingest(batch, "bench", batch=1000)
        return len(decodes) / (time.perf_counter() - t0), len(decodes) / (time.process_time() - c0)

    print(f"ingest: {len(decodes)} decode results, {len(telemetry)} telemetry records, 1000 messages per transaction;"
          " obs/s wall (per CPU second), median of the runs; load average before:"
          f" {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    for sync in ("FULL", "NORMAL"):
        rows: dict[str, list[tuple[float, float]]] = {}
        for r in range(repeats):
            with GcpStore(tmp / f"obs_{sync}_{r}.sqlite", synchronous=sync) as store:
                store.ingest(telemetry, "bench", batch=5000)
                rows.setdefault("decode results alone (telemetry stored before)", []).append(timed(store, decodes))
            with GcpStore(tmp / f"file_{sync}_{r}.sqlite", synchronous=sync) as store:
                store.ingest(telemetry, "bench", batch=5000)
                lines = results_messages(results, frame_times, "", lambda _line: None)
                rows.setdefault("results.jsonl (parse + validate + store)", []).append(timed(store, lines))
            with GcpStore(tmp / f"ingest_{sync}_{r}.sqlite", synchronous=sync) as store:
                rows.setdefault("with telemetry, interleaved", []).append(timed(store, messages))
                rows.setdefault("replayed duplicates", []).append(timed(store, messages))
        for what, runs in rows.items():
            print(f"  synchronous={sync}, {what}: {statistics.median(w for w, _ in runs):.0f}"
                  f" ({statistics.median(c for _, c in runs):.0f}); runs {[round(w) for w, _ in runs]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="1000-1009")
    parser.add_argument("--frames-per-point", type=int, default=6)
    parser.add_argument("--min-agree", type=int, default=2)
    parser.add_argument("--errors", choices=tuple(ERROR_MODELS), default="hard",
                        help="decoder error model: hard (the target's), hard-sure (its rates, measured confidences),"
                        " measured (the real chain at hard) or stress (far harsher colour confusions)")
    parser.add_argument("--without-confidences", action="store_true",
                        help="decode results as results.jsonl carries them: no per-symbol confidences")
    parser.add_argument("--n", type=int, default=20000, help="decode results for the ingest benchmark")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", choices=("consensus", "ingest"), help="run one of the two parts")
    args = parser.parse_args(argv)
    a, _, b = args.seeds.partition("-")
    seeds = list(range(int(a), int(b or a) + 1))
    with tempfile.TemporaryDirectory() as tmp:
        if args.only != "ingest":
            consensus_eval(seeds, args.frames_per_point, args.min_agree, Path(tmp), ERROR_MODELS[args.errors],
                           confidences=not args.without_confidences)
        if args.only != "consensus":
            ingest_bench(args.n, args.repeats, Path(tmp))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
