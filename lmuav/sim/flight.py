"""`lmuav sim flight`: write an LMUAV flight dataset (shared/spec/dataset.md) with ground truth."""

from __future__ import annotations

import multiprocessing
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lmuav.datasets import write_jsonl
from lmuav.errors import UserError
from lmuav.sim.common import (
    aerial_dir,
    aerial_photos,
    load_aerial,
    prepare_output,
    progress_bar,
    source_version,
    write_image,
    write_json,
)
from lmuav.sim.presets import LENSES, camera_preset, difficulty_preset
from lmuav.sim.render import FlightRenderer
from lmuav.sim.scenario import TERRAINS, FlightPlan, plan_flight
from schemas.camera import CameraPose
from schemas.dataset import FrameRecord, TelemetryRecord
from schemas.led_template import DEFAULT_TEMPLATE_NAME, TemplateError, load_template
from schemas.optical_code import DEFAULT_CODE

_JOB: tuple[FlightRenderer, FlightPlan, Path] | None = None
"""What the frame renderer needs, set before the worker processes are forked."""


def _render_frame(job: tuple[int, np.random.SeedSequence, str]) -> dict:
    index, seq, name = job
    renderer, plan, out = _JOB
    image, truth = renderer.render(plan.shots[index], np.random.default_rng(seq))
    write_image(out / name, image, renderer.sensor.jpeg_quality)
    return truth


def write_preview(out: Path, truths: list[dict], path: Path, tiles: int = 16, tile_px: int = 240) -> None:
    """A contact sheet of the target in the first frames that show it: each crop spans the array's extent,
    labelled with frame, range and LED spacing, so a person can judge the rendering at a glance."""
    crops = []
    for truth in truths:
        pts = np.array([p for p in truth["leds_px"] if p is not None])
        if len(pts) == 0:
            continue
        img = cv2.imread(str(out / truth["frame"]))
        centre = pts.mean(axis=0)
        half = int(max(24, 0.75 * np.ptp(pts, axis=0).max()))
        x, y = int(round(centre[0])), int(round(centre[1]))
        padded = cv2.copyMakeBorder(img, half, half, half, half, cv2.BORDER_CONSTANT)
        crop = cv2.resize(padded[y:y + 2 * half, x:x + 2 * half], (tile_px, tile_px), interpolation=cv2.INTER_NEAREST)
        label = f"{Path(truth['frame']).stem} {truth['range_m']:.0f} m {truth['tags']['led_spacing_px']:.1f} px"
        cv2.putText(crop, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(crop, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        crops.append(crop)
        if len(crops) == tiles:
            break
    if not crops:
        return
    cols = min(4, len(crops))
    crops += [np.zeros_like(crops[0])] * (-len(crops) % cols)
    rows = [np.hstack(crops[i:i + cols]) for i in range(0, len(crops), cols)]
    write_image(path, np.vstack(rows))


@dataclass
class FlightSummary:
    out: Path
    frames: int
    in_view: int
    control_points: int
    telemetry: int
    seconds: float
    image_size: tuple[int, int]


def _rounded_pose(pose: CameraPose) -> dict:
    return {
        "lon": round(pose.lon, 9),
        "lat": round(pose.lat, 9),
        "h": round(pose.h, 4),
        "yaw": round(pose.yaw, 4),
        "pitch": round(pose.pitch, 4),
        "roll": round(pose.roll, 4),
    }


def simulate_flight(
    out: Path,
    seed: int = 0,
    control_points: int = 23,
    frames_per_point: int = 2,
    terrain: str = "urban",
    camera: str = "tele",
    difficulty: str = "paper",
    template: str | None = None,
    scale: float = 1.0,
    range_m: tuple[float, float] | None = None,
    aerial: Path | None = None,
    force: bool = False,
    show_progress: bool = True,
    workers: int = 2,
    preview: bool = False,
) -> FlightSummary:
    if terrain not in TERRAINS:
        raise UserError(f"unknown terrain {terrain!r}; choose one of {', '.join(TERRAINS)}")
    if control_points < 1 or frames_per_point < 1:
        raise UserError("--control-points and --frames-per-point must be at least 1")
    cam = camera_preset(camera, scale)
    preset = difficulty_preset(difficulty, range_m)
    try:
        tmpl = load_template(template)
    except TemplateError as exc:
        raise UserError(str(exc)) from exc
    photos = aerial_photos(aerial_dir(aerial), TERRAINS[terrain].aerial_sets)

    started = time.perf_counter()
    root = np.random.SeedSequence(seed)
    plan_seq, render_seq, frames_seq = root.spawn(3)
    plan = plan_flight(
        np.random.default_rng(plan_seq), terrain, preset, cam, tmpl, control_points, frames_per_point, len(photos), DEFAULT_CODE
    )
    out = prepare_output(out, "frames", force)
    textures = [(load_aerial(p), gsd) for p, gsd in photos]
    renderer = FlightRenderer(
        plan, cam, tmpl, preset, textures, np.random.default_rng(render_seq), scale, LENSES[camera]
    )

    manifest = {
        "kind": "lmuav-flight",
        "version": 1,
        "camera": cam.model_dump(),
        "led_template": DEFAULT_TEMPLATE_NAME if template in (None, DEFAULT_TEMPLATE_NAME) else tmpl.model_dump(),
        "encoding": {"digits": list(DEFAULT_CODE.digits), "resolution": list(DEFAULT_CODE.resolution)},
        "simulator": {
            "source": source_version(),
            "seed": seed,
            "terrain": terrain,
            "camera": camera,
            "scale": scale,
            "difficulty": preset.name,
            "range_m": list(preset.range_m),
            "control_points": control_points,
            "frames_per_point": frames_per_point,
            "strip_azimuth_deg": round(plan.strip_azimuth_deg, 3),
            "area_origin": [round(v, 9) for v in plan.origin],
        },
    }
    write_json(out / "dataset.json", manifest)
    write_jsonl(out / "telemetry.jsonl", [TelemetryRecord.model_validate(r) for r in plan.telemetry])

    frames, truths = [], []
    width = max(4, len(str(len(plan.shots))))
    names = [f"frames/{shot.index + 1:0{width}d}.jpg" for shot in plan.shots]
    jobs = list(zip(range(len(plan.shots)), frames_seq.spawn(len(plan.shots)), names, strict=True))
    global _JOB
    _JOB = (renderer, plan, out)
    workers = max(1, min(workers, len(jobs), os.cpu_count() or 1))
    # fork: workers inherit the renderer (textures, noise field) without pickling; seeds are per frame, so the
    # dataset does not depend on the number of workers. The pool is forked before the progress bar's thread starts.
    pool = multiprocessing.get_context("fork").Pool(workers) if workers > 1 else None
    try:
        results = pool.imap(_render_frame, jobs) if pool else map(_render_frame, jobs)
        with progress_bar(f"rendering {len(jobs)} frames", len(jobs), show_progress) as advance:
            for shot, name, truth in zip(plan.shots, names, results, strict=True):
                frames.append(FrameRecord(frame=name, t=round(shot.t, 3), camera=_rounded_pose(shot.measured_pose)))
                truths.append({"frame": name, **truth})
                advance()
    finally:
        if pool:
            pool.terminate()
            pool.join()
        _JOB = None
    write_jsonl(out / "frames.jsonl", frames)
    write_jsonl(out / "truth.jsonl", truths)
    if preview:
        write_preview(out, truths, out / "preview.png")
    return FlightSummary(
        out=out,
        frames=len(frames),
        in_view=sum(t["in_view"] for t in truths),
        control_points=control_points,
        telemetry=len(plan.telemetry),
        seconds=time.perf_counter() - started,
        image_size=(cam.width, cam.height),
    )
