"""`lmuav mcap`: inspect and salvage MCAP recordings (the work is in lmuav/mcaplog.py, imported in the
commands so that `lmuav --help` stays quick)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from lmuav.errors import UserError

mcap_app = typer.Typer(help="Inspect and salvage MCAP recordings.", no_args_is_help=True)


@mcap_app.command("info")
def info_command(file: Annotated[Path, typer.Argument(help="an MCAP file")]) -> None:
    """Topics, message counts and time range of a recording (truncated files too)."""
    if not file.is_file():
        raise UserError(f"{file}: " + ("a directory, not a file" if file.is_dir() else "no such file"))
    from lmuav.mcaplog import format_ns, info

    result = info(file)
    console = Console()
    table = Table(title=f"{file} ({result.size / 1e6:.1f} MB)")
    for col in ("topic", "schema", "messages", "first", "last"):
        table.add_column(col, justify="right" if col == "messages" else "left")
    for t in sorted(result.topics.values(), key=lambda t: t.topic):
        table.add_row(t.topic, t.schema, str(t.count), format_ns(t.first_ns, clock=True), format_ns(t.last_ns, clock=True))
    console.print(table)
    start, end = result.start_ns, result.end_ns
    span = f"{(end - start) / 1e9:.3f} s" if start is not None and end is not None else "-"
    console.print(f"{result.messages} messages, {format_ns(start)} .. {format_ns(end)} ({span})")
    if not result.complete:
        console.print(f"[yellow]incomplete:[/] {result.problem}; `lmuav mcap recover {file}` salvages it")


@mcap_app.command("recover")
def recover_command(
    file: Annotated[Path, typer.Argument(help="a truncated or damaged MCAP file")],
    out: Annotated[Path | None, typer.Option("--out", help="new file (default: FILE.recovered.mcap)")] = None,
) -> None:
    """Copy every complete message of a truncated or damaged MCAP file into a new valid file."""
    if not file.is_file():
        raise UserError(f"{file}: " + ("a directory, not a file" if file.is_dir() else "no such file"))
    from lmuav.mcaplog import recover

    out = out or file.with_suffix(".recovered.mcap")
    report = recover(file, out)
    state = "complete" if report.complete else f"salvaged up to the break ({report.problem})"
    Console().print(f"{report.output}: {report.messages} messages on {report.channels} topics; source {state}")
