"""`lmuav sim ...`: the scene simulator's commands (flight: lmuav/sim/flight.py, landing: lmuav/sim/landing.py)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

sim_app = typer.Typer(help="Simulate datasets with ground truth: LMUAV flights seen by the observer, landing image sets.",
                      no_args_is_help=True)
console = Console()


def _range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    from lmuav.errors import UserError

    try:
        lo, hi = (float(v) for v in text.replace("..", ",").split(","))
    except ValueError as exc:
        raise UserError(f"--range {text!r}: give MIN,MAX in metres, e.g. 30,80") from exc
    return lo, hi


@sim_app.command("flight")
def flight(
    out: Path = typer.Argument(..., help="Dataset folder to write (must be empty unless --force)."),
    seed: int = typer.Option(0, help="Random seed; the same seed gives the same dataset."),
    control_points: int = typer.Option(23, "--control-points", help="Control points the LMUAV hovers at."),
    frames_per_point: int = typer.Option(2, "--frames-per-point", help="Observer photos per control point."),
    terrain: str = typer.Option("urban", help="urban | wilderness | hilly"),
    camera: str = typer.Option("tele", help="tele (4000x3000, f 6000 px) | wide (4000x3000, f 2900 px)"),
    difficulty: str = typer.Option("paper", help="easy | paper (the published conditions) | hard"),
    template: str | None = typer.Option(None, help="LED template file (default: the spec's lmuav-x4-19)."),
    scale: float = typer.Option(1.0, help="Render at this fraction of the camera's resolution (same field of view)."),
    range_m: str | None = typer.Option(None, "--range", help="Observer-target distance MIN,MAX in metres (overrides the preset)."),
    aerial: Path | None = typer.Option(None, help="Folder of aerial photos (default ../shared/data/aerial or $LMUAV_AERIAL)."),
    force: bool = typer.Option(False, "--force", help="Replace the contents of a non-empty OUT."),
    workers: int = typer.Option(2, help="Render frames in this many processes (the result does not depend on it)."),
    preview: bool = typer.Option(False, "--preview", help="Also write OUT/preview.png: crops of the target in the first 16 frames."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar or summary."),
) -> None:
    """The paper's cross-flight-line experiment: frames, 5 Hz telemetry, the observer's measured poses, truth."""
    from lmuav.sim.flight import simulate_flight

    summary = simulate_flight(
        out, seed, control_points, frames_per_point, terrain, camera, difficulty, template, scale,
        _range(range_m), aerial, force, show_progress=not quiet, workers=workers, preview=preview,
    )
    if quiet:
        return
    table = Table(title=f"flight dataset {summary.out}")
    table.add_column("what")
    table.add_column("value", justify="right")
    table.add_row("frames", str(summary.frames))
    table.add_row("target in view", str(summary.in_view))
    table.add_row("control points", str(summary.control_points))
    table.add_row("telemetry records", str(summary.telemetry))
    table.add_row("image size", f"{summary.image_size[0]}x{summary.image_size[1]}")
    table.add_row("render time", f"{summary.seconds:.1f} s ({summary.seconds / max(summary.frames, 1):.2f} s/frame)")
    console.print(table)


@sim_app.command("landing")
def landing(
    out: Path = typer.Argument(..., help="Dataset folder to write (must be empty unless --force)."),
    count: int = typer.Option(200, help="Images to render (about 20 % show no platform)."),
    seed: int = typer.Option(100, help="Random seed; the same seed gives the same dataset."),
    difficulty: str = typer.Option("paper", help="easy | paper (the published conditions) | hard"),
    scale: float = typer.Option(1.0, help="Render at this fraction of 2560x1944 (same field of view)."),
    aerial: Path | None = typer.Option(None, help="Folder of aerial photos (default ../shared/data/aerial or $LMUAV_AERIAL)."),
    force: bool = typer.Option(False, "--force", help="Replace the contents of a non-empty OUT."),
    workers: int = typer.Option(1, help="Render images in this many processes (the result does not depend on it)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """The landing platform seen by the LMUAV's downward camera: 0.6-12 m, 0-68 deg, four lightings, truth."""
    from lmuav.sim.landing import simulate_landing

    simulate_landing(out, count, seed, difficulty, aerial=aerial, workers=workers, force=force, scale=scale,
                     show_progress=not quiet)
