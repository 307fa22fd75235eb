"""`lmuav gcp`: ingest decode results into the GCP store, list control points, export them."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.table import Table

from lmuav.errors import UserError
from services.gcp_store.location import DEFAULT_DB, ENV_DB, default_db_path

if TYPE_CHECKING:  # the store pulls numpy, scipy and pydantic: imported in the commands, so `lmuav --help` is quick
    from services.gcp_store.store import GcpStore, IngestReport

app = typer.Typer(
    help="GCP store: ingest decode results (MCAP or results.jsonl), list and export control points.",
    no_args_is_help=True,
)
console = Console()
err = Console(stderr=True)

DbOption = Annotated[
    Path | None,
    typer.Option(
        "--db",
        help=f"the GCP store (SQLite file); default: ./{DEFAULT_DB} in the working directory, or ${ENV_DB}",
        show_default=False,
    ),
]


def _open(db: Path | None, must_exist: bool) -> GcpStore:
    from services.gcp_store.store import GcpStore

    path = db or default_db_path()
    if must_exist and not path.exists():
        raise UserError(f"{path}: no GCP store here; fill one with `lmuav gcp ingest` or give --db")
    return GcpStore(path)


@app.command("ingest")
def ingest_command(
    sources: Annotated[
        list[Path], typer.Argument(help="MCAP recordings (*.mcap) and/or results.jsonl files", show_default=False)
    ],
    db: DbOption = None,
    dataset: Annotated[
        Path | None,
        typer.Option(
            help="flight dataset of the results.jsonl files (frame times and telemetry.jsonl for the deployments);"
            " found automatically when a results.jsonl sits in its dataset folder"
        ),
    ] = None,
    observer: Annotated[str, typer.Option(help="observer id recorded for results.jsonl lines")] = "",
    min_agree: Annotated[
        int | None,
        typer.Option(
            "--min-agree",
            help="k: photos that must read each symbol to confirm (stored in the db; default 2; 1 = trust a single"
            " decoder-accepted photo)",
        ),
    ] = None,
) -> None:
    """Load decode results and telemetry idempotently (a replayed file changes nothing) and update the consensus."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from lmuav.datasets import FlightDataset
    from lmuav.mcaplog import McapFileError
    from services.gcp_store.consensus import ConsensusConfig
    from services.gcp_store.sources import (
        dataset_messages,
        dataset_poses,
        find_dataset,
        mcap_messages,
        results_messages,
    )
    from services.gcp_store.store import IngestReport

    for src in sources:
        if src.is_dir() and (src / "results.jsonl").is_file():
            raise UserError(f"{src}: a directory; did you mean {src / 'results.jsonl'}?")
        if not src.is_file():
            raise UserError(f"{src}: " + ("a directory, not a file" if src.is_dir() else "no such file"))
        if src.suffix.lower() not in (".mcap", ".jsonl"):
            raise UserError(f"{src}: neither an MCAP recording (.mcap) nor a results.jsonl")
    store = _open(db, must_exist=False)
    report = IngestReport()
    with store:
        if min_agree is not None:
            cfg = store.consensus_config()
            try:
                store.set_consensus_config(ConsensusConfig(**{**cfg.__dict__, "min_agree": min_agree}))
            except ValueError as exc:
                raise UserError(f"--min-agree: {exc}") from exc
        datasets: dict[Path, FlightDataset] = {}
        with Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            console=err, transient=not sys.stderr.isatty(),
        ) as progress:
            for src in sources:
                task = progress.add_task(src.name, total=None)

                def counted(messages, task=task):
                    for m in messages:
                        progress.advance(task)
                        yield m

                if src.suffix.lower() == ".mcap":
                    try:
                        report.merge(store.ingest(counted(mcap_messages(src)), f"mcap:{src}"))
                    except McapFileError as exc:
                        raise UserError(f"{exc} (everything before it is stored)") from exc
                    continue
                root = dataset or find_dataset(src)
                ds = None
                if root is not None:
                    ds = datasets.get(root) or FlightDataset.load(root, with_truth=False)
                    if root not in datasets:
                        datasets[root] = ds
                        report.merge(store.ingest(counted(dataset_messages(ds)), f"dataset:{root}"))
                times, poses, camera = dataset_poses(ds) if ds is not None else ({}, None, None)
                if ds is None:
                    err.print(f"[yellow]note:[/] {src}: no dataset given; photos grouped by decoded position only")
                report.merge(
                    store.ingest(
                        counted(results_messages(src, times, observer, report.reject, poses, camera)), f"jsonl:{src}"
                    )
                )
        if min_agree is not None:
            store.update_consensus()
        _print_report(report, store)


def _print_report(report: IngestReport, store: GcpStore) -> None:
    c = report.counts
    table = Table(title="ingest", show_header=True)
    for col in ("", "new", "duplicate", "updated"):
        table.add_column(col, justify="right" if col else "left")
    table.add_row("decode results", str(c["decode_new"]), str(c["decode_duplicate"]), str(c["decode_updated"]))
    table.add_row(
        "observations", str(c["observation_new"]), str(c["observation_duplicate"]), str(c["observation_updated"])
    )
    table.add_row("telemetry", str(c["telemetry_new"]), str(c["telemetry_duplicate"]), "")
    console.print(table)
    for line in report.problems:
        err.print(f"[yellow]skipped:[/] {line}", soft_wrap=True)
    if c["rejected"] > len(report.problems):
        err.print(f"[yellow]skipped:[/] {c['rejected'] - len(report.problems)} more")
    n = store.counts()
    console.print(
        f"{store.path}: {n['control_points']} control point(s), {n['confirmed']} confirmed; "
        f"{n['decode_results']} decode results, {n['telemetry']} telemetry records"
    )


@app.command("list")
def list_command(
    db: DbOption = None,
    confirmed: Annotated[bool, typer.Option("--confirmed", help="only confirmed control points")] = False,
) -> None:
    """A table of the control points: consensus code, position, photos, agreement, spread, why not confirmed."""
    with _open(db, must_exist=True) as store:
        rows = store.control_point_rows(confirmed_only=confirmed)
        k = store.consensus_config().min_agree
    table = Table(title=f"control points (k = {k})")
    for col, just in (
        ("id", "left"), ("grouping", "left"), ("ok", "center"), ("photos", "right"), ("agree", "right"),
        ("lon", "right"), ("lat", "right"), ("h (m)", "right"), ("spread (m)", "right"), ("code", "left"),
        ("not confirmed because", "left"),
    ):
        table.add_column(col, justify=just)  # type: ignore[arg-type]
    for r in rows:
        table.add_row(
            r.gcp_id, r.grouping, "[green]yes[/]" if r.confirmed else "[red]no[/]", str(r.n_photos), str(r.n_agree),
            f"{r.lon:.7f}" if r.lon is not None else "-", f"{r.lat:.7f}" if r.lat is not None else "-",
            f"{r.h:.2f}" if r.h is not None else "-", f"{r.spread_m:.3f}", r.sequence or "-", r.reason or "",
        )
    console.print(table)
    console.print(f"{sum(r.confirmed for r in rows)} of {len(rows)} confirmed")


@app.command("show")
def show_command(
    gcp_id: Annotated[str, typer.Argument(help="control point id (from `lmuav gcp list`)")],
    db: DbOption = None,
) -> None:
    """One control point's photos: pixel observation, decoded code, agreeing or outlier and why."""
    with _open(db, must_exist=True) as store:
        cp = store.control_point(gcp_id)
    state = "[green]confirmed[/]" if cp.confirmed else f"[red]not confirmed[/]: {cp.reason}"
    console.print(f"{cp.gcp_id} ({cp.vehicle}, deployment {cp.deployment_id or '-'}): {state}")
    where = f"lon {cp.lon:.7f}  lat {cp.lat:.7f}  h {cp.h:.2f} m" if cp.lon is not None and cp.lat is not None and cp.h is not None else "no position"
    console.print(f"code {cp.sequence}  {where}  spread {cp.spread_m:.3f} m")
    table = Table()
    for col in ("photo", "observer", "x px", "y px", "code read", "role"):
        table.add_column(col)
    for obs in cp.observations + cp.outliers:
        diff = "".join(a if a != b else "." for a, b in zip(obs.sequence, cp.sequence, strict=False))
        table.add_row(
            obs.frame, obs.observer or "-", f"{obs.x_px:.1f}" if obs.x_px is not None else "-",
            f"{obs.y_px:.1f}" if obs.y_px is not None else "-", diff,
            f"[red]outlier[/]: {obs.outlier_reason}" if obs.outlier_reason else "agrees",
        )
    console.print(table)
    console.print("code read: '.' where the photo reads the control point's code")


@app.command("export")
def export_command(
    fmt: Annotated[str, typer.Option("--format", help="odm | metashape | pix4d | geojson")],
    out: Annotated[
        Path | None,
        typer.Option(
            help="output file (odm, geojson: default stdout; metashape, pix4d: the markers/GCP file, default"
            " FORMAT_markers.csv / pix4d_gcps.csv, its projections/marks file beside it)"
        ),
    ] = None,
    db: DbOption = None,
    crs: Annotated[
        str | None,
        typer.Option(help="output CRS (EPSG:xxxx or PROJ); default: the UTM zone of the points (geojson: WGS84)"),
    ] = None,
    all_points: Annotated[bool, typer.Option("--all", help="also unconfirmed control points")] = False,
    image_paths: Annotated[
        bool, typer.Option("--image-paths", help="image names with their dataset path instead of the file name")
    ] = False,
    accuracy: Annotated[
        float, typer.Option(min=0.0, help="position accuracy written for Metashape/Pix4D (m)")
    ] = 0.02,
    accuracy_px: Annotated[float, typer.Option(min=0.0, help="mark accuracy written for Pix4D (px)")] = 1.0,
) -> None:
    """Write control points with their per-photo pixel observations for photogrammetry software."""
    from services.gcp_store import exports

    if fmt not in exports.FORMATS:
        raise UserError(f"--format {fmt!r}: choose one of {', '.join(exports.FORMATS)}")
    with _open(db, must_exist=True) as store:
        points = [p for p in store.control_points(confirmed_only=not all_points) if p.lon is not None]
    if not points:
        raise UserError(f"{db or default_db_path()}: no {'' if all_points else 'confirmed '}control points to export")
    if fmt == "geojson":
        _write(out, exports.geojson(points))
        return
    few = [p.gcp_id for p in points if sum(o.x_px is not None for o in p.observations) < 3]
    if few:
        err.print(f"[yellow]note:[/] {len(few)} control point(s) marked in fewer than 3 photos"
                  f" (photogrammetry wants 3 or more): {', '.join(few[:10])}{' ...' if len(few) > 10 else ''}")
    proj = exports.named_crs(crs) if crs else exports.utm_for(points)
    if fmt == "odm":
        _write(out, exports.odm(points, proj, image_paths))
        return
    if fmt == "metashape":
        first, second = exports.metashape(points, proj, accuracy, image_paths)
        main = out or Path("metashape_markers.csv")
        _write(main, first)
        _write(main.with_name(main.stem + "_projections.csv"), second)
    else:
        first, second = exports.pix4d(points, proj, accuracy, accuracy_px, image_paths)
        main = out or Path("pix4d_gcps.csv")
        _write(main, first)
        _write(main.with_name(main.stem + "_marks.csv"), second)


def _write(path: Path | None, text: str) -> None:
    if path is None:
        sys.stdout.write(text)
        return
    try:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({exc.strerror or exc})") from exc
    err.print(f"wrote {path}")


@app.command("eval")
def eval_command(
    dataset: Annotated[Path, typer.Argument(help="flight dataset with truth.jsonl")],
    db: DbOption = None,
) -> None:
    """Control points against the dataset's truth: consensus vs the first accepted single photo."""
    from lmuav.datasets import FlightDataset
    from services.gcp_store.evaluate import evaluate

    ds = FlightDataset.load(dataset, with_truth=True)
    if not ds.truth:
        raise UserError(f"{dataset}: no truth.jsonl to evaluate against")
    with _open(db, must_exist=True) as store:
        ev = evaluate(store, ds.truth)
    table = Table(title=f"{dataset}: {ev.truth_points} control points in view")
    table.add_column("")
    table.add_column("right", justify="right")
    table.add_column("wrong", justify="right")
    table.add_column("none", justify="right")
    table.add_row("consensus (confirmed)", str(ev.confirmed_right), str(ev.confirmed_wrong), str(ev.unconfirmed))
    table.add_row("single photo (first accepted)", str(ev.single_right), str(ev.single_wrong), str(ev.single_none))
    console.print(table)
    console.print(f"accepted photos: {ev.photos_accepted}, wrong: {ev.photos_accepted_wrong}")
    for line in ev.wrong:
        console.print(f"[red]wrong:[/] {line}")
