"""`lmuav viz`: stream the bus to rerun."""

from __future__ import annotations

from pathlib import Path

import typer

from lmuav.errors import UserError


def viz(
    connect: str | None = typer.Option(None, help="rerun gRPC URL of a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy"),
    serve: bool = typer.Option(False, "--serve", help="host a rerun gRPC server on 127.0.0.1 for viewers to connect to"),
    save: Path | None = typer.Option(None, help="write everything to this .rrd file"),
    config: Path | None = typer.Option(None, help="Zenoh config file (default: loopback client of the local router)"),
    keys: str = typer.Option("**", help="key expression to visualise"),
) -> None:
    """Stream the bus live to rerun: frames, ROI, spots, matched template, decodes, tracks, GCPs, landing, metrics.

    Never spawns a viewer: connect one with `rerun URL`, or open the saved .rrd with `rerun FILE.rrd`.
    """
    if sum(bool(x) for x in (connect, serve, save)) > 1:
        raise UserError("give at most one of --connect, --serve, --save")
    from services.viz.service import exit_now, run_viz

    if not run_viz(str(config) if config else None, connect, serve, str(save) if save else None, keys):
        exit_now()
