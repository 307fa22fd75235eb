"""`lmuav demo`: a simulated flight through the observer chain as separate processes over the bus.

Simulates the paper's experiment (a seed no test or tuning uses), starts a private bus router,
the roi, matcher and colour services and the MCAP recorder as OS processes, replays the flight
onto the bus, writes results.jsonl, scores it and prints the paper's Tables 2 and 3 beside ours;
then turns the recording into control points (GCP store consensus, scored against the truth)
and exports them as OpenDroneMap's gcp_list.txt.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from lmuav.errors import UserError

console = Console()

DEMO_SEED = 4242


def demo_command(
    out: Annotated[Path, typer.Option("--out", help="folder for the dataset, results, recording and plots")] = Path("out/demo"),
    control_points: Annotated[int, typer.Option("--control-points", min=1, help="control points the LMUAV hovers at")] = 6,
    frames_per_point: Annotated[int, typer.Option("--frames-per-point", min=1, help="photos per control point")] = 4,
    seed: Annotated[int, typer.Option("--seed", help="simulator seed")] = DEMO_SEED,
) -> None:
    """Simulate a flight, decode it over the bus (services as processes, recorded to MCAP), print Tables 2 and 3."""
    from lmuav.bus_chain import run_over_bus
    from lmuav.datasets import FlightDataset
    from lmuav.decode_cli import print_summary, write_results
    from lmuav.eval_cli import print_details, print_tables, run_eval
    from lmuav.sim.flight import simulate_flight

    started = time.perf_counter()
    dataset_dir = out / "dataset"
    console.rule("1. simulate a flight (lmuav sim flight)")
    try:
        simulate_flight(dataset_dir, seed=seed, control_points=control_points, frames_per_point=frames_per_point, force=True)
    except FileExistsError as exc:
        raise UserError(str(exc)) from exc
    dataset = FlightDataset.load(dataset_dir, with_truth=False)
    console.rule("2. decode over the bus: router, roi, matcher, colour, recorder as processes")
    recordings = out / "recordings"
    for old in recordings.glob("*.mcap") if recordings.exists() else []:
        old.unlink()
    results = out / "results.jsonl"
    batches = run_over_bus(dataset, console=console, record_dir=recordings.resolve())
    counts = write_results(results, batches, len(dataset.frames), "decode (bus)")
    print_summary(counts, len(dataset.frames), results)
    mcaps = sorted(recordings.glob("*.mcap"))
    console.print(f"recorded {', '.join(str(p) for p in mcaps) or 'nothing'} (open with Foxglove, or `lmuav mcap info`)")
    console.rule("3. score against the simulator's truth (lmuav eval)")
    metrics, written = run_eval(dataset_dir, results, out / "eval")
    print_tables(metrics, console, title=f" (paper: 45 real photos; ours: {metrics['check_ok']['counts']['N_all']} simulated, seed {seed})")
    print_details(metrics, console, conditions=False)
    console.print("wrote " + ", ".join(str(p) for p in written))
    console.rule("4. control points from the recording (lmuav gcp ingest / list / export)")
    make_control_points(out, mcaps, dataset_dir)
    console.print(f"demo finished in {time.perf_counter() - started:.0f} s")


def make_control_points(out: Path, mcaps: list[Path], dataset_dir: Path) -> None:
    """Ingest what the ground station recorded into a fresh GCP store, list it, export ODM's gcp_list.txt."""
    from lmuav.gcp_cli import eval_command, export_command, ingest_command, list_command

    db = out / "gcp.sqlite"
    for old in out.glob("gcp.sqlite*"):
        old.unlink()
    if not mcaps:
        console.print("[yellow]nothing was recorded, so there are no control points[/]")
        return
    ingest_command(mcaps, db=db, dataset=dataset_dir, observer="", min_agree=None)
    list_command(db=db, confirmed=False)
    eval_command(dataset_dir, db=db)
    try:
        export_command("odm", out=out / "gcp_list.txt", db=db, crs=None, all_points=False, image_paths=False,
                       accuracy=0.02, accuracy_px=1.0)
    except UserError as exc:  # no point confirmed in a short flight is an honest outcome, not a failure
        console.print(f"[yellow]{exc}[/]")
