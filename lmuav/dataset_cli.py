"""`lmuav dataset ...`: work with datasets in the layouts of shared/spec/dataset.md."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

dataset_app = typer.Typer(help="Check and import datasets (flight datasets and landing image sets).", no_args_is_help=True)
console = Console()


@dataset_app.command("check")
def check(
    folder: Path = typer.Argument(..., help="Dataset folder (holding dataset.json)."),
    max_errors: int = typer.Option(20, "--max-errors", help="Stop after this many errors."),
    no_images: bool = typer.Option(False, "--no-images", help="Do not open the images (faster)."),
    strict: bool = typer.Option(False, "--strict", help="Fail on warnings too."),
) -> None:
    """Validate a dataset against the spec; prints the first problems (file:line: key: what) and exits 1 on error."""
    from lmuav.dataset_check import check_dataset

    report = check_dataset(folder, max_errors=max_errors, check_images=not no_images)
    for p in report.problems:
        style = "red" if p.severity == "error" else "yellow"
        console.print(f"[{style}]{p.severity}:[/] {p}", highlight=False, markup=True, soft_wrap=True)
    table = Table(title=f"{folder} ({report.kind or 'unknown kind'})")
    table.add_column("what")
    table.add_column("count", justify="right")
    for k, v in report.counts.items():
        table.add_row(k, str(v))
    table.add_row("errors", str(len(report.errors)))
    table.add_row("warnings", str(len(report.warnings)))
    console.print(table)
    if report.errors or (strict and report.warnings):
        console.print("[bold red]FAILED[/]")
        raise typer.Exit(1)
    console.print("[bold green]OK[/]")


from lmuav.roi_cli import import_dji_command  # noqa: E402  (the frame sources' import, services/frames/dji.py)

dataset_app.command("import-dji")(import_dji_command)
