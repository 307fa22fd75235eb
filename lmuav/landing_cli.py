"""`lmuav landing`: recognise the landing platform in photos, evaluate, calibrate a profile, print the platform."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.console import Console
from rich.table import Table

from lmuav.errors import UserError

if TYPE_CHECKING:  # the CLI loads these inside the commands, so `lmuav --help` stays fast
    from lmuav.datasets import LandingDataset
    from schemas.dataset import LandingTruth
    from schemas.landing_platform import LandingPlatform
    from schemas.results import LandingResultLine

landing_app = typer.Typer(help="Landing-platform recognition (colour markers, EDSGA, P(A)·P(B), multi-resolution).",
                          no_args_is_help=True)
console = Console(stderr=True)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def _detector(profile: str, platform: LandingPlatform | None = None, camera=None):
    from schemas.landing_platform import PlatformError
    from services.landing.detector import LandingDetector

    try:
        return LandingDetector(profile, platform=platform, camera=camera)
    except PlatformError as exc:
        raise UserError(str(exc)) from exc


def _dataset_platform(ds: LandingDataset) -> LandingPlatform:
    from schemas.landing_platform import PlatformError, load_platform

    try:
        return load_platform(ds.manifest.platform)
    except PlatformError as exc:
        raise UserError(f"{ds.root / 'dataset.json'}: {exc}") from exc


def _inputs(paths: list[Path]) -> tuple[list[tuple[str, Path]], LandingDataset | None]:
    """(name in results, file) for each image: a landing dataset's images (named as in the dataset) or files."""
    from lmuav.datasets import LandingDataset

    if len(paths) == 1 and paths[0].is_dir() and (paths[0] / "dataset.json").exists():
        ds = LandingDataset.load(paths[0])
        return [(name, ds.root / name) for name in ds.images], ds
    items = []
    for p in paths:
        if p.is_dir():
            items += [(str(f), f) for f in sorted(p.rglob("*")) if f.suffix.lower() in IMAGE_SUFFIXES]
        elif p.exists():
            items.append((str(p), p))
        else:
            raise UserError(f"{p}: no such file or folder")
    if not items:
        raise UserError("no images given")
    return items, None


def run_detection(items: list[tuple[str, Path]], detector, show_progress: bool = True) -> list[dict]:
    """One result line per image; an unreadable image gives recognized false with an `error` and a warning."""
    from rich.progress import Progress

    from services.landing.detector import ImageError, read_image_bytes

    lines = []
    with Progress(console=console, disable=not show_progress or len(items) < 5, transient=True) as progress:
        task = progress.add_task("recognising", total=len(items))
        for name, path in items:
            try:
                det = detector.detect(read_image_bytes(path))
            except ImageError as exc:
                from services.landing.detector import LandingDetection

                det = LandingDetection(recognized=False, score=0.0, error=str(exc))
            line = det.result_line(name).model_dump(mode="json")
            if det.error is not None:
                line["error"] = det.error
                console.print(f"[yellow]warning:[/] {path}: {det.error}")
            lines.append(line)
            progress.advance(task)
    return lines


@landing_app.command("detect")
def detect(
    paths: list[Path] = typer.Argument(..., help="A landing dataset folder, or image files / folders of images."),
    out: Path | None = typer.Option(None, "--out", help="Write results.jsonl here (default: print the lines)."),
    profile: str = typer.Option("design", help="design | paper | a profile JSON from `lmuav landing calibrate`."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar or summary."),
) -> None:
    """Recognise the platform in each image; lines as shared/spec/results.md (landing)."""
    items, ds = _inputs(paths)
    platform = _dataset_platform(ds) if ds is not None else None
    camera = ds.manifest.camera if ds is not None else None
    lines = run_detection(items, _detector(profile, platform, camera), show_progress=not quiet)
    text = "".join(json.dumps(line, separators=(",", ":")) + "\n" for line in lines)
    if out is None:
        sys.stdout.write(text)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    if not quiet:
        n_rec = sum(line["recognized"] for line in lines)
        n_err = sum("error" in line for line in lines)
        ms = sorted(line["ms"] for line in lines)
        console.print(f"{len(lines)} images: {n_rec} recognised, {n_err} unreadable; median {ms[len(ms) // 2]:.1f} ms per image"
                      + (f"; results in {out}" if out else ""))


def _pairs(ds: LandingDataset, results: list[LandingResultLine]) -> list[tuple[LandingResultLine, LandingTruth]]:
    by_image = {r.image: r for r in results}
    pairs = []
    for t in ds.truth or []:
        r = by_image.get(t.image)
        if r is None:
            raise UserError(f"results lack a line for {t.image}")
        pairs.append((r, t))
    return pairs


@landing_app.command("eval")
def evaluate_cmd(
    dataset: Path = typer.Argument(..., help="A landing dataset with truth.jsonl."),
    results: Path | None = typer.Option(None, "--results", help="Score these results instead of running the recogniser."),
    out: Path | None = typer.Option(None, "--out", help="Folder for results.jsonl, summary.json and the PNG plots "
                                                        "(default: DATASET/eval)."),
    profile: str = typer.Option("design", help="design | paper | a profile JSON."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Recognition rate by the spec's scorer rule, false positives on negatives, plots like the paper's Fig. 5/7/9/11."""
    from lmuav.datasets import DatasetError, LandingDataset, read_jsonl
    from schemas.results import LandingResultLine
    from services.landing.evaluate import evaluate
    from services.landing.plots import write_plots

    ds = LandingDataset.load(dataset)
    if ds.truth is None:
        raise UserError(f"{dataset}: no truth.jsonl to evaluate against")
    out = out or ds.root / "eval"
    out.mkdir(parents=True, exist_ok=True)
    if results is None:
        items = [(t.image, ds.root / t.image) for t in ds.truth]
        lines = run_detection(items, _detector(profile, _dataset_platform(ds), ds.manifest.camera), show_progress=not quiet)
        results = out / "results.jsonl"
        results.write_text("".join(json.dumps(line, separators=(",", ":")) + "\n" for line in lines), encoding="utf-8")
    try:
        parsed = read_jsonl(results, LandingResultLine)
    except DatasetError as exc:
        raise UserError(str(exc)) from exc
    ev = evaluate(_pairs(ds, parsed))
    plots = write_plots(ev, out)
    summary = {
        "dataset": str(ds.root), "results": str(results),
        "visible": ev.positives.n, "recognised_correctly": ev.positives.hits, "recognition_rate": ev.positives.rate,
        "negatives": ev.negatives.n, "false_positives": ev.negatives.hits, "false_positive_rate": ev.negatives.rate,
        "mean_ms": ev.mean_ms,
        "by_distance": {k: [v.hits, v.n] for k, v in ev.by_distance.items()},
        "by_inclination": {k: [v.hits, v.n] for k, v in ev.by_inclination.items()},
        "by_lighting": {k: [v.hits, v.n] for k, v in ev.by_lighting.items()},
        "by_tag": {k: [v.hits, v.n] for k, v in ev.by_tag.items()},
        "failures": ev.failures,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    out_console = Console()
    table = Table(title=f"landing recognition: {ds.root}")
    table.add_column("split")
    table.add_column("correct / images", justify="right")
    table.add_column("rate", justify="right")
    table.add_row("all visible platforms", f"{ev.positives.hits} / {ev.positives.n}", _pct(ev.positives.rate))
    table.add_row("false positives (no platform)", f"{ev.negatives.hits} / {ev.negatives.n}", _pct(ev.negatives.rate))
    for title, split in (("distance", ev.by_distance), ("inclination", ev.by_inclination), ("lighting", ev.by_lighting),
                         ("condition", ev.by_tag)):
        for k, v in split.items():
            if v.n:
                table.add_row(f"{title} {k}", f"{v.hits} / {v.n}", _pct(v.rate))
    out_console.print(table)
    out_console.print(f"mean {ev.mean_ms:.1f} ms per image; plots: {', '.join(p.name for p in plots)} in {out}")


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.1f} %"


@landing_app.command("calibrate")
def calibrate(
    dataset: Path = typer.Argument(..., help="A landing dataset with truth.jsonl (the labelled training images)."),
    out: Path = typer.Option(..., "--out", help="Profile JSON to write (use it with --profile)."),
    base: str = typer.Option("design", help="Profile whose relations and radii seed the training: design | paper | FILE."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Learn Lab targets, thresholds and Hu references from labelled images (naive Bayes means and covariances)."""
    from rich.progress import Progress

    from lmuav.datasets import LandingDataset
    from services.landing.calibrate import CalibrationError, collect, fit_profile
    from services.landing.detector import ImageError, read_image_bytes

    ds = LandingDataset.load(dataset)
    if ds.truth is None:
        raise UserError(f"{dataset}: no truth.jsonl to learn from")
    detector = _detector(base, _dataset_platform(ds))

    def images():
        for t in ds.truth:
            try:
                yield read_image_bytes(ds.root / t.image), t
            except ImageError as exc:
                console.print(f"[yellow]warning:[/] {ds.root / t.image}: {exc}")

    with Progress(console=console, disable=quiet, transient=True) as progress:
        task = progress.add_task("collecting marker regions", total=len(ds.truth))
        samples = collect(images(), detector.profile, lambda: progress.advance(task))
    try:
        profile = fit_profile(samples, detector.profile, name=out.stem)
    except CalibrationError as exc:
        raise UserError(f"{dataset}: {exc}") from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(profile.model_dump_json(indent=1) + "\n", encoding="utf-8")
    table = Table(title=f"profile {out}")
    for col in ("marker", "a*", "b*", "Tl", "regions"):
        table.add_column(col, justify="right")
    for m in profile.markers:
        table.add_row(m.code, f"{m.a:.1f}", f"{m.b:.1f}", f"{m.threshold:.1f}", str(len(samples[m.code].ab)))
    Console().print(table)


@landing_app.command("print")
def print_platform(
    out: Path = typer.Option(..., "--out", help="platform.pdf or platform.svg"),
    platform: str | None = typer.Option(None, help="Platform file (default: the spec's face-a3)."),
    no_labels: bool = typer.Option(False, "--no-labels", help="Leave out the colour values and the print note."),
) -> None:
    """The platform at true size (A3, 420 x 297 mm) with each marker's colour values; print at 100 %."""
    from schemas.landing_platform import PlatformError, load_platform
    from services.landing.printout import write_platform

    try:
        plat = load_platform(platform)
        write_platform(plat, out, labels=not no_labels)
    except (PlatformError, ValueError) as exc:
        raise UserError(str(exc)) from exc
    console.print(f"wrote {out} ({plat.sheet_mm[0]:g} x {plat.sheet_mm[1]:g} mm); print at 100 % scale, no fit-to-page")
