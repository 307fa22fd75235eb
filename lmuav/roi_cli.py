"""`lmuav dataset import-dji DIR OUT` and `lmuav eval-spots DATASET`: frame import and the ROI/spot stage's scores."""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from lmuav.errors import UserError

if TYPE_CHECKING:
    from schemas.camera import CameraIntrinsics

console = Console()


def _read_camera(path: Path) -> CameraIntrinsics:
    from pydantic import ValidationError

    from lmuav.datasets import describe_validation_error
    from schemas.camera import CameraIntrinsics

    try:
        return CameraIntrinsics.model_validate_json(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"{path}: cannot read the camera file: {exc.strerror or exc}") from exc
    except ValidationError as exc:
        raise UserError(f"{path}: not a camera model ({describe_validation_error(exc)})") from exc


def import_dji_command(
    src: Annotated[Path, typer.Argument(help="Folder of DJI JPEGs")],
    out: Annotated[Path, typer.Argument(help="New dataset folder")],
    camera: Annotated[Path | None, typer.Option(help="Calibrated camera model JSON (spec 'camera' object); default: from EXIF")] = None,
    geoid_undulation: Annotated[
        float | None, typer.Option(help="Constant geoid undulation N in metres instead of the EGM96 grid (h = AbsoluteAltitude + N)")
    ] = None,
    utc_offset: Annotated[float, typer.Option(help="Time zone of the drone clock in hours (DateTimeOriginal is local time)")] = 0.0,
    telemetry: Annotated[Path | None, typer.Option(help="telemetry.jsonl of the target UAV to put beside the frames")] = None,
    link: Annotated[bool, typer.Option(help="Symlink the photos instead of copying them")] = False,
) -> None:
    """Turn a folder of DJI photos into an lmuav-flight dataset (pose from EXIF GPS and DJI XMP gimbal tags)."""
    from services.frames.dji import import_dji

    report = import_dji(
        src,
        out,
        camera=_read_camera(camera) if camera else None,
        geoid_undulation_m=geoid_undulation,
        utc_offset_h=utc_offset,
        link=link,
        telemetry=telemetry,
    )
    console.print(f"[bold]{len(report.imported)}[/] photos -> {out}/frames.jsonl")
    console.print(f"heights: {report.geoid}; camera: {report.camera_source}; time: {report.time_note}")
    for name, reason in report.skipped:
        console.print(f"[yellow]skipped[/] {name}: {reason}")


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f} %"


def _num(v: float | None, fmt: str = "{:.3f}") -> str:
    return "-" if v is None else fmt.format(v)


def print_spot_summary(summary: dict[str, Any], out: Console = console, title: str = "ROI and light spots") -> None:
    table = Table(title=title)
    for col in ("group", "n", "ROI ok", "recall", "precision", "all LEDs", "err px", "ms"):
        table.add_column(col, justify="left" if col == "group" else "right")
    for name, s in summary.items():
        table.add_row(
            name,
            str(s["frames"]),
            _pct(s["roi_complete_rate"]),
            _pct(s["recall"]),
            _pct(s["precision"]),
            _pct(s["all_found_rate"]),
            _num(s["centroid_median_px"], "{:.2f}"),
            _num(s["ms_roi_spots_median"], "{:.0f}"),
        )
    out.print(table)
    out.print(
        "ROI ok: every visible LED inside the ROI; recall/precision: spots within 0.35 x the smallest LED spacing; "
        "all LEDs: frames with every LED found; err px: median centroid error; ms: median ROI + spots time. "
        "--out has the truth-centre hit rate, p95s and decode times."
    )


def eval_spots_command(
    dataset: Annotated[Path, typer.Argument(help="lmuav-flight dataset with truth.jsonl")],
    out: Annotated[Path | None, typer.Option(help="Write per-frame scores and summaries as JSON here")] = None,
    max_gap: Annotated[float, typer.Option(help="Telemetry farther than this from the photo (s) is no prior")] = 1.0,
    prior_sigma: Annotated[float, typer.Option(help="Horizontal 1-sigma error of the linked position (m); vertical x1.67")] = 1.5,
    sigma_k: Annotated[float, typer.Option(help="The ROI covers +-k sigma")] = 3.0,
    limit: Annotated[int | None, typer.Option(help="Only the first N frames")] = None,
) -> None:
    """Score coarse localisation and light-spot detection against truth: ROI hit rate, recall, precision, centroid error."""
    from services.roi.evaluate import evaluate_spots, write_report
    from services.roi.extract import RoiConfig

    config = RoiConfig(prior_sigma_h_m=prior_sigma, prior_sigma_v_m=prior_sigma * 5 / 3, sigma_k=sigma_k, max_gap_s=max_gap)
    with Progress(TextColumn("scoring spots"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("frames", total=None)
        scores, summary = evaluate_spots(dataset, config=config, limit=limit, on_frame=lambda i, n: bar.update(task, completed=i, total=n))
    if not scores:
        raise UserError(f"{dataset}: no in-view truth lines to score")
    print_spot_summary(summary, title=f"ROI and light spots: {dataset}")
    if out is not None:
        meta = {
            "dataset": str(dataset),
            "config": {"max_gap_s": max_gap, "prior_sigma_h_m": prior_sigma, "sigma_k": sigma_k},
            "machine": platform.processor() or platform.machine(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        }
        write_report(out, scores, summary, meta)
        console.print(f"per-frame scores: {out}")
    misses = [s for s in scores if s.visible and s.status in ("no_target", "error")]
    for s in misses[:10]:
        console.print(f"[yellow]{s.status}[/] {s.frame} {s.vehicle}: {s.reason}")
    if len(misses) > 10:
        console.print(f"... {len(misses) - 10} more in-view frames without spots")


def register(app: typer.Typer) -> None:
    app.command("eval-spots")(eval_spots_command)
