"""GCP consensus from the real image chain: the decode results as the bus carries them vs as results.jsonl does.

``python -m benchmarks.bench_gcp_chain DATASET... [--workers N] [--cache DIR]`` runs the observer chain in-process
(``lmuav.pipeline.decode_flight``) over each simulated flight and stores its DecodeResult messages three ways,
each in a fresh store with the dataset's telemetry, scored against truth.jsonl (``services.gcp_store.evaluate``):

- ``results.jsonl``: the spec's fields only (no symbol confidences, no partial readings), written to a results.jsonl
  and read back as ``lmuav gcp ingest results.jsonl --dataset`` reads it (the photos' views from frames.jsonl);
- ``bus, no partial``: the messages with their symbol confidences, partial readings removed;
- ``bus, rules only``: the ``bus`` messages below, voted without the joint posterior (``ConsensusConfig.max_posterior_error`` 0);
- ``bus``: the messages as the colour service publishes them (partial readings of too_few_leds frames included).

``--cache DIR`` keeps each flight's DecodeResults in ``DIR/<flight>.jsonl`` and reads them back on the next run,
so store changes are compared on the very same chain output (and in minutes less). ``--losses`` adds where the
in-view photos are lost (``photo_loss``: each DecodeResult's nodes and code against truth.jsonl).

``--fit-posterior`` fits the consensus's reading model (``services.gcp_store.posterior``) on the flights' in-view
photos, its range bands' error factors and shared misreading included (``fitted_model``), and prints it, then cross-validates it: the flights split in two (alternately), each half's points voted
with the model fitted on the other half, "bus" variant.

``--wrong-cycle-beyond M`` is the stress test of the code-cycle placement: every decode with a position whose photo
was taken from farther than M metres (truth.jsonl's range) is moved one longitude cycle (9.8 m) east or west, at
random (seeded), with its decoder claiming a cycle posterior of 0.999, as an overconfident decoder would at long
range; no point may then be confirmed wrong.

``--shared-misreading`` is the stress test of hard flight 1798's wrong point (``shared_misreading``): at each point an
accepted photo reads two symbols wrong, cancelling in mod 4, and a refused photo with a hidden LED shares the
misreading; only the other photos' readings and the photos' views of the array can tell. No point may be confirmed
wrong.

``--far-misreading M`` is the stress test of fresh hard flight 1816's wrong point (``far_misreading``): at each point
with two or more decoded photos taken from beyond M metres, all of them read LEDs 4 and 9 (a 5-LED and a 4-LED arm's
tip, beside the navigation lights) wrong by steps that cancel in mod 4, each at confidence 0.95-0.97, the first of
them accepted at code error 0.0004; the nearer photos keep their own readings. The code moves by about as little
as 1816's (0.5 m), which the views cannot tell, so only nearer photos' readings can; no point may be confirmed wrong.

``--nav-misreading M`` is the stress test of fresh hard flight 1830's wrong point (``nav_misreading``): at each point
with two or more decoded photos from beyond M metres, no photo is accepted and those far ones read LED 18 (beside the
red navigation light) and LED 9 (beside a white one) wrong by steps that cancel in mod 4, LED 18 surely, LED 9
doubtfully, but for one of them that reads LED 9 right (its check digit failing). Only nearer photos, that one's
reading and the model of how the arm tips are misread can tell; no point may be confirmed wrong.

``--colour-service`` compares, "bus" variant, how the attitude bias is learnt: the chain's first pass (the bias
unknown, as the colour service without its fit: ``--no-fit-attitude``), the colour service's online fit
(``services.colour.service.FlightAttitude`` fed the first pass's matches in order, each photo's latest result kept,
as the GCP store keeps it) and ``lmuav decode``'s two passes; with the accepted photos and the colour CPU time.

``--calibration`` checks that the joint posterior's estimated probability of a wrong code is honest: with the model
fitted on the other half of the flights, every pair and every triple of each point's in-view photos, and all of
them (the heaviest ``MAX_PHOTOS``), binned by the estimate, predicted against observed wrong codes.
"""

from __future__ import annotations

import argparse
import itertools
import math
import multiprocessing as mp
import tempfile
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pydantic_core
from rich.console import Console
from rich.table import Table

from lmuav import pipeline
from lmuav.datasets import FlightDataset
from lmuav.evaluate import NODE_TOLERANCE
from lmuav.pipeline import ChainConfig, decode_flight
from schemas.dataset import FlightTruth
from schemas.messages import DecodeResult
from schemas.optical_code import recover_position
from services.colour.decode import decode_matches
from services.colour.service import FlightAttitude
from services.gcp_store.consensus import ConsensusConfig
from services.gcp_store.evaluate import Evaluation, evaluate
from services.gcp_store.posterior import (
    DEFAULT_READING_MODEL,
    MAX_PHOTOS,
    Photo,
    ReadingModel,
    code_posterior,
    fit_range_factor,
    fit_reading_model,
    fit_shared_misreading,
    photo_kind,
)
from services.gcp_store.sources import dataset_messages, dataset_poses, results_messages
from services.gcp_store.store import GcpStore, IngestReport

VARIANTS = ("results.jsonl", "bus, no partial", "bus, rules only", "bus")


def as_variant(result: DecodeResult, variant: str) -> DecodeResult:
    """A bus variant's message (``results.jsonl`` goes through the file itself: ``consensus_variants``)."""
    if variant == "bus, no partial":
        return result.model_copy(update={"symbols": None}) if result.symbols is not None else result
    return result


LOSSES = (
    "no spots on the target (< 4 LEDs matched right)",
    ">= 2 visible LEDs off their LED or a hidden LED given a spot",
    ">= 2 visible LEDs unmatched, the others right",
    ">= 2 LEDs hidden, every visible one matched right",
    "decoded, nodes right, colours wrong",
    "right code, refused by the decoder",
    "accepted, right",
    "accepted, wrong",
)


def photo_loss(result: DecodeResult, truth: FlightTruth) -> str:
    """Where one in-view photo is lost (one of ``LOSSES``), judged by its nodes against the truth LEDs (a node is
    right within ``NODE_TOLERANCE`` of the frame's LED spacing) and its code against the shown one."""
    tol = max(1.0, NODE_TOLERANCE * float(truth.tags.get("led_spacing_px", 0.0)))
    right = off = unmatched = 0
    for i, led in enumerate(truth.leds_px):
        node = result.nodes_px[i] if i < len(result.nodes_px) else None
        if led is None:
            off += node is not None
        elif node is None:
            unmatched += 1
        elif math.dist(node, led) <= tol:
            right += 1
        else:
            off += 1
    if result.accepted:
        return LOSSES[6] if result.sequence == truth.sequence else LOSSES[7]
    if right < 4:
        return LOSSES[0]
    if result.status == "decoded" and result.sequence == truth.sequence:
        return LOSSES[5]
    if off >= 2:
        return LOSSES[1]
    if unmatched >= 2:
        return LOSSES[2]
    if result.status != "decoded":
        return LOSSES[3]
    return LOSSES[4]


def consensus_variants(
    dataset: FlightDataset,
    results: list[DecodeResult],
    tmp: Path,
    variants: tuple[str, ...] = VARIANTS,
    model: ReadingModel = DEFAULT_READING_MODEL,
) -> dict[str, Evaluation]:
    """Each variant of the results stored with the dataset's telemetry and scored against its truth."""
    out = {}
    for variant in variants:
        path = tmp / f"{dataset.root.name}-{VARIANTS.index(variant)}.sqlite"
        path.unlink(missing_ok=True)
        with GcpStore(path, synchronous="NORMAL", reading_model=model) as store:
            if variant == "bus, rules only":
                store.set_consensus_config(ConsensusConfig(max_posterior_error=0.0))
            store.ingest(list(dataset_messages(dataset)), f"dataset:{dataset.root}")
            if variant == "results.jsonl":  # as ``lmuav gcp ingest results.jsonl --dataset`` reads it
                lines = tmp / f"{dataset.root.name}-results.jsonl"
                lines.write_text("".join(pydantic_core.to_json(r.result_line()).decode() + "\n" for r in results))
                times, poses, camera = dataset_poses(dataset)
                observer = results[0].observer if results else ""
                store.ingest(list(results_messages(lines, times, observer, print, poses, camera)), "results.jsonl")
            else:
                store.ingest([as_variant(r, variant) for r in results], "chain")
            out[variant] = evaluate(store, dataset.truth)
    return out


def ranged_readings(results: list[DecodeResult], truth: list[FlightTruth]) -> list[tuple[Photo, float]]:
    """Each in-view photo's reading as the store keeps it (``GcpStore.observation_row``) with its true code
    (``fit_reading_model``'s input), and its range."""
    by_frame = {(r.vehicle, r.frame): r for r in results}
    rows = []
    for rec in truth:
        r = by_frame.get((rec.vehicle, rec.frame))
        if not rec.in_view or not rec.sequence or r is None:
            continue
        row = GcpStore.observation_row(r, 0, "", "fit", IngestReport())
        if row is not None:
            confidence = pydantic_core.from_json(row[7]) if row[7] else None
            kind = photo_kind(bool(row[8]), None if row[9] is None else bool(row[9]), row[10] is not None, r.code_error)
            rows.append(((kind, row[6], confidence, rec.sequence), rec.range_m if rec.range_m is not None else math.inf))
    return rows


def fitted_model(flights: list[tuple[FlightDataset, list[DecodeResult]]]) -> ReadingModel:
    """The reading model fitted on ``flights``' in-view photos, its shared misreading by range included."""
    ranged = [(ds.root.name, row) for ds, results in flights for row in ranged_readings(results, ds.truth or [])]
    model = fit_reading_model(photo for _, (photo, _) in ranged)
    points: dict[tuple[str, str], list[tuple[Photo, float]]] = {}
    for flight, row in ranged:
        points.setdefault((flight, row[0][3]), []).append(row)
    model = replace(model, range_factor=fit_range_factor((row for _, row in ranged), model))
    rho, follow, unknown = fit_shared_misreading(points.values(), model)
    return replace(model, shared_misreading=rho, follow_by_range=follow, follow_unknown=unknown)


CALIBRATION_EDGES = (0.0, 1e-4, 1e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, 0.3, 1.0)


def posterior_calibration(flights: list[tuple[FlightDataset, list[DecodeResult]]], console: Console) -> None:
    """Predicted against observed wrong codes of the joint posterior, two-fold cross-validated (``--calibration``)."""
    sizes = ("2 photos", "3 photos", "all photos")
    tally = {size: [[0, 0.0, 0] for _ in CALIBRATION_EDGES[1:]] for size in sizes}  # n, predicted, observed
    for fold in (0, 1):
        model = fitted_model([f for i, f in enumerate(flights) if i % 2 != fold])
        for i, (ds, results) in enumerate(flights):
            if i % 2 != fold:
                continue
            points: dict[str, list[tuple]] = {}
            for (kind, sequence, confidence, truth), range_m in ranged_readings(results, ds.truth or []):
                points.setdefault(truth, []).append(
                    ((*model.photo_loglik(kind, sequence, confidence, range_m), model.garbage[kind]), model.follow(range_m))
                )
            for truth, readings in points.items():
                subsets = {
                    "2 photos": itertools.combinations(readings, 2),
                    "3 photos": itertools.combinations(readings, 3),
                    "all photos": [readings[:MAX_PHOTOS]],
                }
                for size, chosen in subsets.items():
                    for subset in chosen:
                        post = code_posterior([r for r, _ in subset], model.shared_by_led, follow=[f for _, f in subset])
                        if post is None:
                            continue
                        b = min(len(CALIBRATION_EDGES) - 2, max(0, np.searchsorted(CALIBRATION_EDGES, post.p_wrong, "right") - 1))
                        cell = tally[size][b]
                        cell[0] += 1
                        cell[1] += post.p_wrong
                        cell[2] += post.sequence != truth
    table = Table(title="joint posterior, cross-validated: estimated wrong probability against wrong codes")
    for column in ("estimate", *(f"{s}: n / predicted / wrong" for s in sizes)):
        table.add_column(column, justify="right")
    for b, (lo, hi) in enumerate(itertools.pairwise(CALIBRATION_EDGES)):
        table.add_row(f"{lo:g} - {hi:g}", *(f"{t[b][0]} / {t[b][1]:.2f} / {t[b][2]}" for t in tally.values()))
    console.print(table)


def fit_posterior(flights: list[tuple[FlightDataset, list[DecodeResult]]], console: Console) -> None:
    """The reading model on all flights, then two-fold cross-validated counts of control points."""
    model = fitted_model(flights)
    print(model)  # plain: pasted as services.gcp_store.posterior.DEFAULT_READING_MODEL
    totals = [0, 0, 0]
    with tempfile.TemporaryDirectory() as tmp:
        for fold in (0, 1):
            train = [f for i, f in enumerate(flights) if i % 2 != fold]
            fitted = fitted_model(train)
            for i, (ds, results) in enumerate(flights):
                if i % 2 == fold:
                    e = consensus_variants(ds, results, Path(tmp), ("bus",), fitted)["bus"]
                    for j, k in enumerate((e.confirmed_right, e.confirmed_wrong, e.unconfirmed)):
                        totals[j] += k
                    for line in e.wrong:
                        console.print(f"[red]{ds.root.name} cross-validated: wrong {line}[/]")
    console.print(f"cross-validated (bus): right / wrong / none = {' / '.join(map(str, totals))}")


def in_wrong_cycles(
    results: list[DecodeResult], truth: list[FlightTruth], beyond_m: float, rng: np.random.Generator
) -> tuple[list[DecodeResult], int]:
    """``results`` with every positioned decode photographed from beyond ``beyond_m`` moved one longitude cycle east or
    west and its cycle posterior set to 0.999 (``--wrong-cycle-beyond``), and how many were moved."""
    far = {(t.vehicle, t.frame) for t in truth if t.range_m is not None and t.range_m > beyond_m}
    out, moved = [], 0
    for r in results:
        if r.sequence and r.lon is not None and r.lat is not None and r.h is not None and (r.vehicle, r.frame) in far:
            shifted = recover_position(r.sequence, r.lon, r.lat, r.h, quotient_offset=(int(rng.choice((-1, 1))), 0, 0))
            r = r.model_copy(update={"lon": shifted.lon, "cycle_posterior": 0.999})
            moved += 1
        out.append(r)
    return out, moved


def _position_of(sequence: str | None, result: DecodeResult) -> dict:
    """The position ``sequence`` gives in ``result``'s own code cycle, as DecodeResult fields (none without one)."""
    if sequence is None or result.lon is None or result.lat is None or result.h is None:
        return {}
    moved = recover_position(sequence, result.lon, result.lat, result.h)
    return {"lon": moved.lon, "lat": moved.lat, "h": moved.h}


def shared_misreading(
    results: list[DecodeResult], truth: list[FlightTruth], rng: np.random.Generator
) -> tuple[list[DecodeResult], int]:
    """``results`` with, at every control point that has a decoder-accepted photo and another decoded one, the shared
    misreading of hard flight 1798 (``--shared-misreading``): the first accepted photo reads longitude's two leading
    digits (symbols 1 and 2) wrong by steps that cancel in mod 4, at code error 0.0019, its position that code's in its
    own cycle; the next decoded photo shares the misreading of symbol 2 with LED 1 hidden, so the check digit fills
    symbol 1 with the same wrong value (refused, code error 0.19). Their views of the array stay as they were; and how
    many points were changed."""
    shown = {(t.vehicle, t.frame): t.sequence for t in truth if t.in_view and t.sequence}
    by_point: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(results):
        if (seq := shown.get((r.vehicle, r.frame))) is not None and r.status == "decoded" and r.sequence and r.lon is not None:
            by_point.setdefault((r.vehicle, seq), []).append(i)
    out = list(results)
    changed = 0
    for (_vehicle, seq), indices in by_point.items():
        first = next((i for i in indices if results[i].accepted and results[i].sequence == seq), None)
        other = next((i for i in indices if i != first and not results[i].accepted), None)
        if first is None or other is None:
            continue
        step = int(rng.integers(1, 4))
        wrong = f"{seq[0]}{(int(seq[1]) + step) % 4}{(int(seq[2]) - step) % 4}{seq[3:]}"
        a = results[first]
        out[first] = a.model_copy(update={"sequence": wrong, **_position_of(wrong, a), "code_error": 0.0019})
        b = results[other]
        read = [int(c) for c in b.sequence]  # type: ignore[union-attr]
        read[2] = int(wrong[2])
        read[1] = (read[0] - sum(read[2:])) % 4  # the hidden LED 1 filled from the check digit
        b_seq = "".join(map(str, read))
        nodes = list(b.nodes_px)
        if len(nodes) > 1:
            nodes[1] = None
        out[other] = b.model_copy(update={
            "sequence": b_seq, "read_sequence": None, "check_ok": None, "accepted": False, "code_error": 0.19,
            "nodes_px": nodes, **_position_of(b_seq, b),
        })
        changed += 1
    return out, changed


FAR_MISREAD_LEDS = (4, 9)
"""The LEDs hard flight 1816's far photos misread alike (the arm tips beside the navigation lights)."""


Point = tuple[str, str]
"""(vehicle, the code it showed): one control point of a flight's truth."""


def _stressed_points(
    results: list[DecodeResult], truth: list[FlightTruth], leds: tuple[int, int], beyond_m: float
) -> tuple[dict[Point, list[int]], int, dict[Point, list[int]]]:
    """The control points with two or more decoded photos taken from beyond ``beyond_m`` (truth.jsonl's range) that
    read both ``leds``, each with those photos; how many of those points no nearer photo, decoded or partial, reads
    both of; and every decoded photo per point."""
    shown = {(t.vehicle, t.frame): (t.sequence, t.range_m) for t in truth if t.in_view and t.sequence}
    a, b = leds
    far: dict[Point, list[int]] = {}
    near: set[Point] = set()
    decoded: dict[Point, list[int]] = {}
    for i, r in enumerate(results):
        seq, range_m = shown.get((r.vehicle, r.frame), (None, None))
        if seq is None or range_m is None or not r.sequence or r.status not in ("decoded", "too_few_leds"):
            continue
        conf = r.symbol_confidence
        reads_both = conf is None or (len(conf) > b and conf[a] > 0.0 and conf[b] > 0.0)
        if r.status == "decoded":
            decoded.setdefault((r.vehicle, seq), []).append(i)
        if reads_both and range_m <= beyond_m:
            near.add((r.vehicle, seq))
        elif reads_both and r.status == "decoded":
            far.setdefault((r.vehicle, seq), []).append(i)
    stressed = {point: indices for point, indices in far.items() if len(indices) >= 2}
    return stressed, sum(point not in near for point in stressed), decoded


def _read_as(s: str | None, wrong: dict[int, str]) -> str | None:
    """``s`` with the symbols ``wrong`` names read as it gives them."""
    return "".join(wrong.get(i, c) for i, c in enumerate(s)) if s else s


def far_misreading(
    results: list[DecodeResult], truth: list[FlightTruth], beyond_m: float, rng: np.random.Generator
) -> tuple[list[DecodeResult], int, int]:
    """``results`` with, at every control point that has two or more decoded photos taken from beyond ``beyond_m``
    (truth.jsonl's range) that read both of ``FAR_MISREAD_LEDS``, the shared far misreading of fresh hard flight 1816
    (``--far-misreading``): every such photo reads the first LED ``step`` up and the second ``step`` down (the check
    digit still passes or fails as before) at confidence 0.97 and 0.95, its position that code's in its own cycle, the
    first of them accepted at code error 0.0004 (the others keep their status); and how many points were changed, and
    how many of them no nearer decoded photo reads both LEDs of (no reading can tell those)."""
    a, b = FAR_MISREAD_LEDS
    stressed, untellable, _decoded = _stressed_points(results, truth, FAR_MISREAD_LEDS, beyond_m)
    out = list(results)
    for (_vehicle, seq), indices in stressed.items():
        step = int(rng.integers(1, 4))
        wrong = {a: str((int(seq[a]) + step) % 4), b: str((int(seq[b]) - step) % 4)}
        first = next((i for i in indices if results[i].accepted), indices[0])
        for i in indices:
            r = results[i]
            update: dict = {"sequence": _read_as(r.sequence, wrong), "read_sequence": _read_as(r.read_sequence, wrong)}
            if r.symbol_confidence is not None:
                conf = list(r.symbol_confidence)
                conf[a], conf[b] = 0.97, 0.95
                update["symbol_confidence"] = conf
            update |= _position_of(update["sequence"], r)
            if i == first:
                update |= {"accepted": True, "check_ok": True, "code_error": 0.0004, "reason": None}
            out[i] = r.model_copy(update=update)
    return out, len(stressed), untellable


NAV_MISREAD_LEDS = (9, 18)
"""The LEDs fresh hard flight 1830's refused photos misread alike: the rear right and front left arm tips, beside the
white and the red navigation light."""


def nav_misreading(
    results: list[DecodeResult], truth: list[FlightTruth], beyond_m: float, rng: np.random.Generator
) -> tuple[list[DecodeResult], int, int]:
    """``results`` with, at every control point that has two or more decoded photos taken from beyond ``beyond_m``
    (truth.jsonl's range) reading both of ``NAV_MISREAD_LEDS``, fresh hard flight 1830's misreading
    (``--nav-misreading``): no photo of the point accepted (an accepted one refused at code error 0.12), each of those
    far photos reading LED 18 ``step`` up at confidence 0.93-0.99 and LED 9 ``step`` down at 0.26-0.83 (cancelling in
    mod 4; the step makes LED 18 read red, the light beside it, where it is not red, else LED 9 white), except one of
    them, at random, that reads LED 9 right at 0.55 (its check digit then fails), their positions that code's in their
    own cycle; nearer photos keep their readings. And how many points were changed, and how many of them no nearer
    photo (decoded or partial) reads both LEDs of."""
    a, b = NAV_MISREAD_LEDS
    stressed, untellable, decoded = _stressed_points(results, truth, NAV_MISREAD_LEDS, beyond_m)
    out = list(results)
    for point, indices in stressed.items():
        seq = point[1]
        t9, t18 = int(seq[a]), int(seq[b])
        step = (1 - t18) % 4 if t18 != 1 else t9 if t9 != 0 else int(rng.integers(1, 4))
        wrong = {a: str((t9 - step) % 4), b: str((t18 + step) % 4)}
        right_at_9 = int(rng.choice(indices))
        for i in decoded[point]:
            r = out[i]
            if r.accepted:
                out[i] = r = r.model_copy(update={"accepted": False, "code_error": max(r.code_error or 0.0, 0.12), "reason": "refused"})
            if i not in indices:
                continue
            misread = dict(wrong) if i != right_at_9 else {b: wrong[b]}
            update: dict = {"sequence": _read_as(r.sequence, misread), "read_sequence": _read_as(r.read_sequence, misread)}
            if r.symbol_confidence is not None:
                conf = list(r.symbol_confidence)
                conf[b] = float(rng.uniform(0.93, 0.99))
                conf[a] = 0.55 if i == right_at_9 else float(rng.uniform(0.26, 0.83))
                update["symbol_confidence"] = conf
            if i == right_at_9 and r.check_ok is not False:  # LED 18 alone misread: the check digit fails, as read
                update |= {"check_ok": False, "read_sequence": update["sequence"], "code_error": None, "reason": "check digit failed"}
            update |= _position_of(update["sequence"], r)
            out[i] = r.model_copy(update=update)
    return out, len(stressed), untellable


def colour_service_variants(datasets: list[Path], workers: int, console: Console) -> None:
    """Bus consensus with the attitude bias unknown, learnt online by the colour service, learnt by ``lmuav decode``'s
    second pass (``--colour-service``)."""
    names = ("first pass (bias unknown)", "colour service, online fit", "lmuav decode, two passes")
    totals = {n: [0, 0, 0] for n in names}
    accepted = {n: [0, 0] for n in names}
    cpu = dict.fromkeys(names[:2], 0.0)
    revised = 0
    with tempfile.TemporaryDirectory() as tmp:
        for root in datasets:
            ds = FlightDataset.load(root, with_truth=True)
            first_pass = replace(ChainConfig(), fit_attitude=False)
            ctx = mp.get_context("forkserver")
            with ctx.Pool(workers, initializer=pipeline._init_worker, initargs=(str(ds.root), first_pass)) as pool:
                pairs = [p for batch in pool.imap(pipeline._work_keeping, range(len(ds.frames))) for p in batch]
            template, code = pipeline.dataset_template(ds), pipeline.dataset_code(ds)
            latest: dict[tuple[str, str], DecodeResult] = {}
            flight = FlightAttitude(template, ChainConfig(), code)
            c0 = time.process_time()
            for result, matches in pairs:
                sent = flight.decode(matches) if matches is not None else [result]
                revised += len(sent) - 1
                latest.update(((r.vehicle, r.frame), r) for r in sent)
            cpu[names[1]] += time.process_time() - c0
            c0 = time.process_time()
            for _, matches in pairs:
                if matches is not None:
                    decode_matches(matches, template, code=code, config=first_pass.decode)
            cpu[names[0]] += time.process_time() - c0
            variants = {
                names[0]: [r for r, _ in pairs],
                names[1]: [latest[(r.vehicle, r.frame)] for r, _ in pairs],
                names[2]: pipeline.redecode_with_attitude(pairs, template, code, ChainConfig()),
            }
            shown = {(t.vehicle, t.frame): t.sequence for t in ds.truth or [] if t.in_view and t.sequence}
            for name, results in variants.items():
                e = consensus_variants(ds, results, Path(tmp), ("bus",))["bus"]
                for i, k in enumerate((e.confirmed_right, e.confirmed_wrong, e.unconfirmed)):
                    totals[name][i] += k
                for line in e.wrong:
                    console.print(f"[red]{root.name} {name}: wrong {line}[/]")
                for r in results:
                    if r.accepted and (r.vehicle, r.frame) in shown:
                        accepted[name][r.sequence != shown[(r.vehicle, r.frame)]] += 1
            console.print(f"{root.name}: " + ", ".join(f"{n} {' / '.join(map(str, totals[n]))}" for n in names))
    table = Table(title="bus consensus by how the attitude bias is learnt (control points right / wrong / none)")
    for column in ("decodes", "control points", "accepted in-view photos: right code / wrong code", "colour CPU s"):
        table.add_column(column, justify="left" if column == "decodes" else "right")
    for n in names:
        table.add_row(n, " / ".join(map(str, totals[n])), " / ".join(map(str, accepted[n])), f"{cpu[n]:.1f}" if n in cpu else "")
    console.print(table)
    console.print(f"colour service: {revised} revised results sent")


def chain_results(dataset: FlightDataset, workers: int, cache: Path | None) -> list[DecodeResult]:
    """The chain's DecodeResults for one flight, from ``cache`` when it holds them."""
    path = cache / f"{dataset.root.name}.jsonl" if cache is not None else None
    if path is not None and path.exists():
        return [DecodeResult.model_validate_json(line) for line in path.read_text().splitlines() if line]
    results = decode_flight(dataset, workers=workers, config=ChainConfig())
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(r.model_dump_json() + "\n" for r in results))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+", type=Path, help="simulated flights with truth.jsonl")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cache", type=Path, help="keep the chain's DecodeResults here, one jsonl per flight")
    parser.add_argument("--losses", action="store_true", help="also count where the in-view photos are lost")
    parser.add_argument("--fit-posterior", action="store_true", help="fit and cross-validate the reading model")
    parser.add_argument("--calibration", action="store_true", help="check the posterior's error estimates")
    parser.add_argument("--colour-service", action="store_true",
                        help="bus consensus with the attitude bias unknown, learnt online by the colour service, and by lmuav decode")
    parser.add_argument("--wrong-cycle-beyond", type=float, metavar="M",
                        help="stress test: decodes from beyond M metres moved one longitude cycle, claiming 0.999")
    parser.add_argument("--far-misreading", type=float, metavar="M",
                        help="stress test: at every point the photos from beyond M metres misread LEDs 4 and 9 alike (fresh flight 1816's)")
    parser.add_argument("--nav-misreading", type=float, metavar="M",
                        help="stress test: no photo accepted, those from beyond M metres misreading LEDs 9 and 18 alike (fresh flight 1830's)")
    parser.add_argument("--shared-misreading", action="store_true",
                        help="stress test: at every point an accepted photo and a refused one share a misreading (hard flight 1798's)")
    args = parser.parse_args(argv)
    console = Console()
    if args.colour_service:
        colour_service_variants(args.datasets, args.workers, console)
        return 0
    if args.calibration:
        loaded = [FlightDataset.load(root, with_truth=True) for root in args.datasets]
        posterior_calibration([(ds, chain_results(ds, args.workers, args.cache)) for ds in loaded], console)
        return 0
    if args.fit_posterior:
        loaded = [FlightDataset.load(root, with_truth=True) for root in args.datasets]
        fit_posterior([(ds, chain_results(ds, args.workers, args.cache)) for ds in loaded], console)
        return 0
    table = Table(title="control points: consensus right / wrong / none (single photo right / wrong / none)")
    table.add_column("flight")
    table.add_column("partial readings", justify="right")
    for variant in VARIANTS:
        table.add_column(variant, justify="right")
    totals = {v: [0, 0, 0] for v in VARIANTS}
    single = [0, 0, 0]
    losses: Counter[str] = Counter()
    partial_by_loss: Counter[str] = Counter()
    rng = np.random.default_rng(0)
    moved = misread = far_misread = untellable = nav_misread = nav_untellable = 0
    with tempfile.TemporaryDirectory() as tmp:
        for root in args.datasets:
            ds = FlightDataset.load(root, with_truth=True)
            results = chain_results(ds, args.workers, args.cache)
            if args.wrong_cycle_beyond is not None:
                results, n = in_wrong_cycles(results, ds.truth or [], args.wrong_cycle_beyond, rng)
                moved += n
            if args.shared_misreading:
                results, n = shared_misreading(results, ds.truth or [], rng)
                misread += n
            if args.nav_misreading is not None:
                results, n, m = nav_misreading(results, ds.truth or [], args.nav_misreading, rng)
                nav_misread += n
                nav_untellable += m
            if args.far_misreading is not None:
                results, n, m = far_misreading(results, ds.truth or [], args.far_misreading, rng)
                far_misread += n
                untellable += m
            evals = consensus_variants(ds, results, Path(tmp))
            by_frame = {(r.vehicle, r.frame): r for r in results}
            for rec in ds.truth or []:
                if rec.in_view and (r := by_frame.get((rec.vehicle, rec.frame))) is not None:
                    losses[loss := photo_loss(r, rec)] += 1
                    partial_by_loss[loss] += r.symbols is not None
            partial = sum(r.symbols is not None for r in results)
            cells = []
            for v in VARIANTS:
                e = evals[v]
                for i, k in enumerate((e.confirmed_right, e.confirmed_wrong, e.unconfirmed)):
                    totals[v][i] += k
                cells.append(f"{e.confirmed_right} / {e.confirmed_wrong} / {e.unconfirmed}")
                for line in e.wrong:
                    console.print(f"[red]{root.name} {v}: wrong {line}[/]")
            e = evals["bus"]
            for i, k in enumerate((e.single_right, e.single_wrong, e.single_none)):
                single[i] += k
            table.add_row(f"{root.name} ({e.truth_points} points)", str(partial), *cells)
    table.add_row("all", "", *(" / ".join(map(str, totals[v])) for v in VARIANTS))
    console.print(table)
    console.print(f"single photo (first accepted): right / wrong / none = {' / '.join(map(str, single))}")
    if args.wrong_cycle_beyond is not None:
        console.print(f"stress test: {moved} decodes from beyond {args.wrong_cycle_beyond:g} m moved one longitude cycle")
    if args.shared_misreading:
        console.print(f"stress test: {misread} points given a shared misreading of symbols 1 and 2")
    if args.nav_misreading is not None:
        console.print(
            f"stress test: {nav_misread} points' decoded photos refused, those from beyond {args.nav_misreading:g} m"
            f" misreading LEDs 9 and 18 alike ({nav_untellable} with no nearer photo reading both)"
        )
    if args.far_misreading is not None:
        console.print(
            f"stress test: {far_misread} points' photos from beyond {args.far_misreading:g} m misread LEDs 4 and 9 alike"
            f" ({untellable} with no nearer photo reading both)"
        )
    if args.losses:
        photos = sum(losses.values())
        loss_table = Table(title=f"where the {photos} in-view photos are lost")
        for column in ("stage", "photos", "share", "partial readings sent"):
            loss_table.add_column(column, justify="left" if column == "stage" else "right")
        for loss in LOSSES:
            loss_table.add_row(loss, str(losses[loss]), f"{losses[loss] / max(photos, 1):.1%}", str(partial_by_loss[loss]))
        console.print(loss_table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
