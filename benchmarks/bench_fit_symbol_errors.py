"""Refit the colour decoder's symbol error model on simulated flights that carry truth.

``python -m benchmarks fit_symbol_errors -- --flights D1 D2 ... [--out model.json] [--workers N] [--max-frames N]``

Runs the observer chain in-process (ROI -> matcher -> colour decode) on every frame of each flight, and for every
fully decoded frame takes each read symbol's error-model inputs (``services.colour.decode.symbol_error_rows``, the
decoder's own code) with the label "read wrong". A symbol is judged only where its matched node lies on its true LED
(within ``--match-tolerance`` LED spacings): a symbol read off another LED's spot is the matcher's error, which the
decoder's ``min_match_confidence`` gate handles, not the colour's. Then it fits a logistic regression
(scikit-learn) on all rows and the confusion table (read -> true colour among wrong symbols), prints the coefficients
beside the current defaults and a held-out calibration (fitted on half the flights, predicted against observed wrong
symbols per bin on the other half), and writes the model as JSON for ``lmuav decode --error-model FILE``.
Fields the fit does not touch (``shared_light``, thresholds) keep their current values.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from sklearn.linear_model import LogisticRegression

from lmuav.datasets import FlightDataset
from lmuav.errors import UserError
from lmuav.pipeline import Chain, camera_frame
from lmuav.sim.common import progress_bar
from services.colour import decode_matches
from services.colour.decode import node_spacing_px, symbol_error_rows
from services.colour.reliability import FEATURES, N_COLOURS, SymbolErrorModel
from services.frames.images import read_image_bytes
from services.matcher.match import match_roi
from services.roi import extract_roi, select_prior
from services.roi.prior import telemetry_from_record
from services.runtime.service import compute_on_one_core

COLOURS = "WRGB"
CONFUSION_PRIOR_COUNT = 0.5
CALIBRATION_BINS = (0.0, 0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0)
console = Console(width=max(Console().width, 110))  # the tables stay readable in a log


@dataclass
class SymbolRows:
    """Judged symbols: the error model's inputs, the colour read and the true one, and which flight/frame each is from."""

    features: np.ndarray
    read: np.ndarray
    true: np.ndarray
    flight: np.ndarray
    frame: np.ndarray

    @property
    def wrong(self) -> np.ndarray:
        return self.read != self.true

    def subset(self, keep: np.ndarray) -> SymbolRows:
        return SymbolRows(self.features[keep], self.read[keep], self.true[keep], self.flight[keep], self.frame[keep])

    @staticmethod
    def concat(parts: list[SymbolRows]) -> SymbolRows:
        if not parts:
            return SymbolRows(np.zeros((0, len(FEATURES))), *(np.zeros(0, int) for _ in range(4)))
        return SymbolRows(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("features", "read", "true", "flight", "frame")))


def fit_error_model(rows: SymbolRows, base: SymbolErrorModel, c: float = 10.0) -> SymbolErrorModel:
    """``base`` with its regression coefficients fitted on ``rows`` (L2 penalty 1/c; the one-hot colours are the
    intercept) and its confusion table measured there (with ``CONFUSION_PRIOR_COUNT`` added to each cell); a colour
    never read wrong keeps its row of ``base``."""
    wrong = rows.wrong
    if wrong.all() or not wrong.any():
        raise UserError(f"{len(wrong)} judged symbols, {int(wrong.sum())} wrong: need both right and wrong ones to fit")
    fit = LogisticRegression(C=c, fit_intercept=False, max_iter=5000).fit(rows.features, wrong)
    counts = np.zeros((N_COLOURS, N_COLOURS))
    np.add.at(counts, (rows.read[wrong], rows.true[wrong]), 1.0)
    # half a count on every other colour: a confusion never seen is rare, not impossible (code_error's check-sum sums
    # would otherwise rule out the combinations it enters)
    counts = np.where(counts.sum(axis=1, keepdims=True) > 0, counts + CONFUSION_PRIOR_COUNT * (1 - np.eye(N_COLOURS)), 0.0)
    confusion = tuple(
        tuple(round(float(v), 3) for v in counts[r] / counts[r].sum()) if counts[r].sum() else base.confusion[r]
        for r in range(N_COLOURS)
    )
    return replace(base.with_coefficients(fit.coef_[0]), confusion=confusion)


def calibration(models: dict[str, SymbolErrorModel], rows: SymbolRows) -> Table:
    """Predicted against observed wrong symbols per bin of each model's predicted rate."""
    table = Table(title=f"held out: {len(rows.wrong)} symbols, {int(rows.wrong.sum())} wrong")
    table.add_column("predicted rate")
    for name in models:
        table.add_column(f"{name}: symbols", justify="right")
        table.add_column("predicted wrong", justify="right")
        table.add_column("wrong", justify="right")
    rates = {name: m.rates(rows.features) for name, m in models.items()}
    for lo, hi in zip(CALIBRATION_BINS[:-1], CALIBRATION_BINS[1:], strict=True):
        cells = [f"{lo:g}-{hi:g}"]
        for p in rates.values():
            inside = (p >= lo) & (p < hi) if hi < 1.0 else p >= lo
            cells += [str(int(inside.sum())), f"{p[inside].sum():.1f}", str(int(rows.wrong[inside].sum()))]
        table.add_row(*cells)
    cells = ["all"]
    for p in rates.values():
        cells += [str(len(p)), f"{p.sum():.1f}", str(int(rows.wrong.sum()))]
    table.add_row(*cells)
    cells = ["log loss / symbol"]
    for p in rates.values():
        q = np.clip(p, 1e-9, 1 - 1e-9)
        cells += ["", f"{-np.mean(np.where(rows.wrong, np.log(q), np.log1p(-q))):.4f}", ""]
    table.add_row(*cells)
    return table


def coefficient_table(current: SymbolErrorModel, fitted: dict[str, SymbolErrorModel]) -> Table:
    table = Table(title="symbol error model: coefficients")
    table.add_column("feature")
    table.add_column("current", justify="right")
    for name in fitted:
        table.add_column(name, justify="right")
    columns = [m.coefficients() for m in (current, *fitted.values())]
    for k, feature in enumerate(FEATURES):
        table.add_row(feature, *(f"{c[k]:+.3f}" for c in columns))
    for r in range(N_COLOURS):
        rows = [m.confusion[r] for m in (current, *fitted.values())]
        table.add_row(f"confusion {COLOURS[r]} -> WRGB", *(" ".join(f"{v:.2f}" for v in row) for row in rows))
    return table


class _FlightChain:
    """One flight's chain and truth, in one process; ``rows(index)`` judges the symbols of one frame."""

    def __init__(self, root: str, flight: int, match_tolerance: float) -> None:
        dataset = FlightDataset.load(root, with_truth=True)
        self.chain = Chain(dataset)
        self.truth = {(t.frame, t.vehicle): t for t in dataset.truth or []}
        self.flight, self.match_tolerance = flight, match_tolerance

    def rows(self, index: int) -> SymbolRows:
        chain, dataset = self.chain, self.chain.dataset
        record = dataset.frames[index]
        data, encoding = read_image_bytes(dataset.image_path(record.frame))
        frame = camera_frame(dataset, index, data, encoding, chain.config.observer)
        parts = []
        for vehicle in chain.vehicles:
            truth = self.truth.get((record.frame, vehicle))
            if truth is None or not truth.in_view or truth.sequence is None:
                continue
            choice = select_prior(dataset.telemetry, frame.t, vehicle, chain.roi_config.max_gap_s)
            prior = telemetry_from_record(choice.record) if choice.record is not None else None
            roi = extract_roi(frame, prior, chain.template, config=chain.roi_config, vehicle=vehicle)
            matches = match_roi(roi, chain.template, config=chain.config.match)
            result = decode_matches(matches, chain.template, code=chain.code, config=chain.config.decode)
            if result.status != "decoded":
                continue
            indices, read, features = symbol_error_rows(matches, chain.template, chain.config.decode)
            nodes = [matches.nodes_px[i] for i in indices]
            spacing = node_spacing_px([tuple(p) for p in nodes if p is not None])
            on_led = [
                i < len(truth.leds_px) and truth.leds_px[i] is not None and node is not None
                and float(np.hypot(node[0] - truth.leds_px[i][0], node[1] - truth.leds_px[i][1])) <= self.match_tolerance * spacing
                for i, node in zip(indices, nodes, strict=True)
            ]  # fmt: skip
            keep = np.array(on_led, bool)
            true = np.array([int(truth.sequence[i]) for i in indices])
            n = int(keep.sum())
            parts.append(SymbolRows(features[keep], np.array(read)[keep], true[keep], np.full(n, self.flight), np.full(n, index)))
        return SymbolRows.concat(parts)


_CHAINS: dict[int, _FlightChain] = {}
_ROOTS: list[str] = []
_TOLERANCE = 0.5


def _init_worker(roots: list[str], tolerance: float) -> None:
    global _TOLERANCE

    compute_on_one_core()  # the processes are the parallelism
    _ROOTS[:] = roots
    _TOLERANCE = tolerance


def _work(item: tuple[int, int]) -> SymbolRows:
    flight, index = item
    if flight not in _CHAINS:
        _CHAINS[flight] = _FlightChain(_ROOTS[flight], flight, _TOLERANCE)
    return _CHAINS[flight].rows(index)


def collect_rows(flights: list[Path], workers: int, max_frames: int | None, match_tolerance: float) -> SymbolRows:
    """Judged symbols of every flight (at most ``max_frames`` frames each, evenly spread), with a progress bar."""
    items = []
    for k, root in enumerate(flights):
        n = len(FlightDataset.load(root, with_truth=False).frames)
        picked = np.unique(np.linspace(0, n - 1, max_frames).round().astype(int)) if max_frames and n > max_frames else range(n)
        items += [(k, int(i)) for i in picked]
    roots = [str(f) for f in flights]
    parts: list[SymbolRows] = []
    with progress_bar(f"decoding {len(flights)} flight(s), {workers} worker(s)", len(items)) as advance:
        if workers <= 1:
            _init_worker(roots, match_tolerance)
            for part in map(_work, items):
                parts.append(part)
                advance()
        else:
            ctx = mp.get_context("forkserver" if os.name == "posix" else "spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(roots, match_tolerance)) as pool:
                for part in pool.imap(_work, items, chunksize=2):
                    parts.append(part)
                    advance()
    return SymbolRows.concat(parts)


def held_out_split(rows: SymbolRows, n_flights: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Masks (fit, test): every other flight; with one flight, every other frame."""
    if n_flights >= 2:
        return rows.flight % 2 == 0, rows.flight % 2 == 1, "fitted on flights 1, 3, ...; tested on 2, 4, ..."
    return rows.frame % 2 == 0, rows.frame % 2 == 1, "one flight: fitted on its even frames, tested on the odd ones"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks fit_symbol_errors --", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--flights", nargs="+", type=Path, default=[], help="simulated flight datasets (with truth.jsonl)")
    parser.add_argument("--out", type=Path, help="write the fitted model here (JSON, for lmuav decode --error-model)")
    parser.add_argument("--workers", type=int, default=1, help="decoding processes (default 1)")
    parser.add_argument("--max-frames", type=int, help="at most this many frames per flight, evenly spread")
    parser.add_argument("--match-tolerance", type=float, default=0.5, help="node-to-true-LED distance judged, in LED spacings")
    parser.add_argument("-C", type=float, default=10.0, help="inverse L2 penalty of the logistic regression (default 10)")
    args = parser.parse_args(argv)
    if not args.flights:
        console.print("fit_symbol_errors: nothing to fit without --flights (simulated flights with truth); see --help")
        return 0
    try:
        for root in args.flights:
            if not (root / "truth.jsonl").is_file():
                raise UserError(f"{root / 'truth.jsonl'}: missing; refitting needs simulated flights that carry truth")
        rows = collect_rows(args.flights, max(args.workers, 1), args.max_frames, args.match_tolerance)
        current = SymbolErrorModel()
        console.print(f"{len(rows.wrong)} judged symbols, {int(rows.wrong.sum())} read wrong")
        fitted = fit_error_model(rows, current, args.C)
    except UserError as exc:
        console.print(f"[bold red]error:[/] {exc}")
        return 2
    fit_mask, test_mask, how = held_out_split(rows, len(args.flights))
    try:
        half: SymbolErrorModel | None = fit_error_model(rows.subset(fit_mask), current, args.C)
    except UserError as exc:
        half = None
        console.print(f"no held-out calibration ({how}): the fitting half has {exc}")
    console.print(coefficient_table(current, {"fitted (all)": fitted} | ({"fitted (half)": half} if half else {})))
    if half:
        console.print(how)
        console.print(calibration({"current": current, "half fit": half}, rows.subset(test_mask)))
    if args.out:
        args.out.write_text(fitted.to_json() + "\n", encoding="utf-8")
        console.print(f"wrote {args.out} (lmuav decode DATASET --error-model {args.out})")
    return 0
