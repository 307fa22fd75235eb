"""`lmuav decode DATASET`: run the observer chain over a flight dataset and write results.jsonl (shared/spec/results.md)."""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TextIO

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from lmuav.errors import UserError

if TYPE_CHECKING:  # loaded inside the command, so `lmuav --help` stays fast
    from lmuav.pipeline import Revision
    from schemas.messages import DecodeResult

console = Console(stderr=True)


def write_results(out: Path, batches: Iterable[list[DecodeResult] | Revision], total: int, label: str) -> Counter[str]:
    """Write each frame's lines as they arrive, with a progress bar; a ``Revision`` (the decoder's second pass)
    replaces the whole file at once. Returns status counts (and 'accepted')."""
    from lmuav.pipeline import Revision

    counts: Counter[str] = Counter()
    fh = _open_results(out)
    columns = (
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(), TimeRemainingColumn(),
    )  # fmt: skip
    started = time.perf_counter()
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(label, total=total, rate="")
        try:
            for done, batch in enumerate(batches, start=1):
                if isinstance(batch, Revision):
                    fh.close()
                    counts = _replace_results(out, batch.batches)
                    continue
                _write_lines(fh, batch, counts)
                rate = done / max(time.perf_counter() - started, 1e-9)
                progress.update(task, completed=done, rate=f"{rate:.1f} frames/s")
        finally:
            fh.close()
    counts["_seconds"] = round(time.perf_counter() - started, 3)  # type: ignore[assignment]
    return counts


def _open_results(path: Path) -> TextIO:
    try:
        return path.open("w", encoding="utf-8")
    except OSError as exc:
        raise UserError(f"{path}: cannot write the results: {exc.strerror or exc}") from exc


def _write_lines(fh: TextIO, batch: list[DecodeResult], counts: Counter[str]) -> None:
    for result in batch:
        fh.write(json.dumps(result.result_line(), separators=(",", ":")) + "\n")
        counts[result.status] += 1
        counts["accepted"] += bool(result.accepted)
    fh.flush()


def _replace_results(out: Path, batches: list[list[DecodeResult]]) -> Counter[str]:
    """All the lines written to a file beside ``out`` that then takes its place, so ``out`` is never half-written."""
    counts: Counter[str] = Counter()
    tmp = out.with_name(out.name + ".tmp")
    with _open_results(tmp) as fh:
        for batch in batches:
            _write_lines(fh, batch, counts)
    tmp.replace(out)
    return counts


def print_summary(counts: Counter[str], frames: int, out: Path) -> None:
    seconds = counts.pop("_seconds", 0.0)
    table = Table(title=f"decode: {frames} frames in {seconds:.1f} s ({frames / max(seconds, 1e-9):.1f} frames/s)")
    table.add_column("status")
    table.add_column("lines", justify="right")
    for status in ("decoded", "too_few_leds", "no_target", "error"):
        table.add_row(status, str(counts.get(status, 0)))
    table.add_row("accepted", str(counts.get("accepted", 0)))
    console.print(table)
    console.print(f"wrote {out}")


def decode_command(
    dataset: Annotated[Path, typer.Argument(help="LMUAV flight dataset (shared/spec/dataset.md)")],
    out: Annotated[Path | None, typer.Option("--out", help="results file (default DATASET/results.jsonl)")] = None,
    workers: Annotated[int, typer.Option("--workers", min=0, help="worker processes (0: one per CPU core)")] = 0,
    bus: Annotated[bool, typer.Option("--bus", help="run over the bus through the roi, matcher and colour services (started privately)")] = False,
    connect: Annotated[bool, typer.Option("--connect", help="with --bus: use the services already on the router (lmuav up --role observer)")] = False,
    observer: Annotated[str, typer.Option("--observer", help="observer id on the bus")] = "observer-1",
    error_model: Annotated[
        Path | None, typer.Option("--error-model", help="symbol error model JSON (python -m benchmarks fit_symbol_errors)")
    ] = None,
) -> None:
    """Decode every frame: ROI -> LED matching -> colours -> verified position; one results line per frame and target.

    Exit status 1 when any frame errored (its line says why), 2 on bad input.
    """
    from lmuav.datasets import FlightDataset
    from services.colour import DecodeConfig

    decode = DecodeConfig.with_error_model_file(error_model)
    ds = FlightDataset.load(dataset, with_truth=False)
    if not ds.frames:
        raise UserError(f"{dataset / 'frames.jsonl'}: no frames to decode")
    out = out or dataset / "results.jsonl"
    if connect and not bus:
        raise UserError("--connect goes with --bus")
    if error_model is not None and connect:
        raise UserError("--error-model with --connect: give it to the running colour service (python -m services.colour.service --error-model FILE)")
    if bus:
        from lmuav.bus_chain import run_over_bus

        batches = run_over_bus(ds, observer=observer, console=console, connect=connect, error_model=error_model)
        label = "decode (bus)"
    else:
        from lmuav.pipeline import ChainConfig, default_workers, run_chain

        n = workers or default_workers()
        batches = run_chain(ds, workers=n, config=ChainConfig(observer=observer, decode=decode))
        label = f"decode ({n} workers)"
    counts = write_results(out, batches, len(ds.frames), label)
    errors = counts.get("error", 0)
    print_summary(counts, len(ds.frames), out)
    if errors:
        console.print(f"[bold red]{errors} line(s) with status error[/] (see their reason)")
        raise typer.Exit(1)
