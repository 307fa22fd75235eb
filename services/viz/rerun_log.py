"""Turn the project's bus messages into rerun entities.

Entity tree (all under the recording):
- ``observer/<id>/image``              the photo (encoded JPEG/PNG as received, never re-encoded to raw)
- ``observer/<id>/image/roi``          ROI box, ``.../prior`` the projected prior centre
- ``observer/<id>/image/spots``        light spots (count in the label)
- ``observer/<id>/image/template``     matched template LEDs labelled ``index:colour``, arms as lines
- ``observer/<id>/decode``             decoded sequence grouped ``p S_lambda S_phi S_h`` with state and reason
- ``world/lmuav/<id>/track``           LMUAV telemetry track in a 3D ENU view
- ``world/observer/<id>/camera``       the observer's camera frustum (pose + intrinsics)
- ``world/gcp``                        confirmed control points
- ``landing/<id>/image/markers``       landing detections: marker outlines and score
- ``metrics/...``                      per-stage latency, decode rate, heartbeats

Timelines: ``capture_time`` (the message's capture time) and ``frame`` (frame index).
"""

from __future__ import annotations

import time
from collections import defaultdict, deque

import numpy as np
import rerun as rr

from lmuav.geometry import camera_matrix, geodetic_to_enu, pose_rotation
from schemas.base import Message
from schemas.led_template import LedTemplate, load_template
from schemas.messages import (
    CameraFrame,
    ControlPoint,
    DecodeResult,
    Heartbeat,
    LandingTarget,
    LogLine,
    NodeMatches,
    RoiResult,
    TargetTelemetry,
)
from schemas.optical_code import COLOUR_NAMES, CodeError, group_sequence
from services.frames.images import FrameImageError, raw_pixels

SYMBOL_RGB = {0: (235, 235, 235), 1: (230, 40, 40), 2: (40, 200, 60), 3: (50, 90, 240)}
ACCEPTED_RGB, REJECTED_RGB, UNKNOWN_RGB = (40, 200, 60), (230, 60, 40), (200, 200, 60)
_MEDIA = {"jpeg": "image/jpeg", "png": "image/png"}


class RerunLogger:
    """Stateful logger: keeps the ENU origin, tracks and rates that a single message does not carry."""

    def __init__(self, recording: rr.RecordingStream, template: LedTemplate | None = None, track_len: int = 2000) -> None:
        self.rec = recording
        self.template = template or load_template()
        self.origin: tuple[float, float, float] | None = None
        self.tracks: dict[str, deque[tuple[float, float, float]]] = defaultdict(lambda: deque(maxlen=track_len))
        self.control_points: dict[str, tuple[np.ndarray, str]] = {}
        self.decode_times: deque[float] = deque(maxlen=200)
        self.counts: dict[str, int] = defaultdict(int)
        self._frame_index: dict[tuple[str, str], int] = {}
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # -- dispatch -------------------------------------------------------------------------------------
    def log_message(self, key: str, message: Message) -> None:
        """Log any known message; unknown types are counted and ignored."""
        handler = {
            CameraFrame: self.log_frame,
            RoiResult: self.log_roi,
            NodeMatches: self.log_matches,
            DecodeResult: self.log_decode,
            TargetTelemetry: self.log_telemetry,
            ControlPoint: self.log_control_point,
            LandingTarget: self.log_landing,
            Heartbeat: self.log_heartbeat,
            LogLine: self.log_line,
        }.get(type(message))
        if handler is None:
            self.counts["ignored"] += 1
            return
        self.counts[type(message).__name__] += 1
        if isinstance(message, CameraFrame) and key.startswith("lmuav/"):
            self.log_frame(message, base=f"landing/{message.vehicle}/image")
            return
        handler(message)  # type: ignore[operator]

    # -- time -----------------------------------------------------------------------------------------
    def _set_time(self, t: float | None, index: int | None = None) -> None:
        if t:
            self.rec.set_time("capture_time", timestamp=t)
        if index is not None:
            self.rec.set_time("frame", sequence=index)

    def _enu(self, lon: float, lat: float, h: float) -> np.ndarray:
        if self.origin is None:
            self.origin = (lon, lat, h)
        return geodetic_to_enu(lon, lat, h, *self.origin)

    # -- observer chain -------------------------------------------------------------------------------
    def log_frame(self, frame: CameraFrame, base: str | None = None) -> None:
        self._set_time(frame.t, frame.index)
        path = base or f"observer/{frame.vehicle}/image"
        if frame.encoding in _MEDIA:
            self.rec.log(path, rr.EncodedImage(contents=frame.image, media_type=_MEDIA[frame.encoding]))
        else:
            try:
                arr = raw_pixels(frame)
            except FrameImageError:
                self.counts["bad_frames"] += 1
                return
            model = {"bgr8": "BGR", "rgb8": "RGB"}.get(frame.encoding, "L")
            self.rec.log(path, rr.Image(arr, color_model=model))
        if frame.pose is not None and frame.camera is not None and base is None:
            self._log_camera(frame)

    def _log_camera(self, frame: CameraFrame) -> None:
        assert frame.pose is not None and frame.camera is not None
        pose, cam = frame.pose, frame.camera
        centre = self._enu(pose.lon, pose.lat, pose.h)
        # rows of R_cam_from_enu are the camera axes in ENU; rerun wants world_from_camera
        world_from_cam = pose_rotation(pose).T
        path = f"world/observer/{frame.vehicle}/camera"
        self.rec.log(path, rr.Transform3D(translation=centre, mat3x3=world_from_cam))
        self.rec.log(
            path,
            rr.Pinhole(
                image_from_camera=camera_matrix(cam),
                resolution=[cam.width, cam.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=10.0,
            ),
        )

    def log_roi(self, roi: RoiResult) -> None:
        self._set_time(roi.t, roi.index)
        base = f"observer/{roi.observer}/image"
        if roi.roi is not None:
            x0, y0, x1, y1 = roi.roi
            self.rec.log(
                f"{base}/roi",
                rr.Boxes2D(array=[[x0, y0, x1, y1]], array_format=rr.Box2DFormat.XYXY, labels=[f"{roi.vehicle}: {roi.status}"]),
            )
        else:
            self.rec.log(f"{base}/roi", rr.Clear(recursive=False))
        if roi.prior_center_px is not None:
            self.rec.log(f"{base}/prior", rr.Points2D([roi.prior_center_px], radii=6, colors=[(255, 200, 0)], labels=["prior"]))
        pts = [(s.x, s.y) for s in roi.spots]
        radii = [max(1.0, float(np.sqrt(s.area / np.pi))) for s in roi.spots]
        self.rec.log(f"{base}/spots", rr.Points2D(pts, radii=radii, colors=[(255, 0, 255)] * len(pts)))
        self.rec.log(f"metrics/spots/{roi.observer}", rr.Scalars(float(len(pts))))
        for stage, ms in roi.ms.items():
            self.rec.log(f"metrics/latency_ms/roi/{stage}", rr.Scalars(ms))

    def log_matches(self, matches: NodeMatches, sequence: str | None = None) -> None:
        roi = matches.roi
        self._set_time(roi.t, roi.index)
        base = f"observer/{roi.observer}/image/template"
        pts, labels, colours = [], [], []
        for i, p in enumerate(matches.nodes_px):
            if p is None:
                continue
            pts.append(p)
            sym = int(sequence[i]) if sequence is not None else None
            labels.append(f"{i}" if sym is None else f"{i}:{COLOUR_NAMES[sym]}")
            colours.append(SYMBOL_RGB[sym] if sym is not None else (255, 255, 255))
        self.rec.log(base, rr.Points2D(pts, labels=labels, colors=colours, radii=5, show_labels=True))
        self.rec.log(f"{base}/arms", rr.LineStrips2D(self._arm_strips(matches.nodes_px), colors=[(255, 255, 0)]))
        if matches.center_px is not None:
            self.rec.log(f"{base}/center", rr.Points2D([matches.center_px], radii=4, colors=[(0, 255, 255)], labels=["origin"]))
        for stage, ms in matches.ms.items():
            self.rec.log(f"metrics/latency_ms/matcher/{stage}", rr.Scalars(ms))

    def _arm_strips(self, nodes: list) -> list[list]:
        arms: dict[str, list[int]] = defaultdict(list)
        for led in self.template.leds:
            if led.arm is not None:
                arms[led.arm].append(led.index)
        strips = []
        for idx in arms.values():
            strip = [nodes[i] for i in idx if i < len(nodes) and nodes[i] is not None]
            if len(strip) >= 2:
                strips.append(strip)
        return strips

    def log_decode(self, result: DecodeResult) -> None:
        self._set_time(result.t, result.index)
        base = f"observer/{result.observer or 'observer'}/decode"
        state = "accepted" if result.accepted else ("rejected" if result.status == "decoded" else result.status)
        try:
            grouped = group_sequence(result.sequence) if result.sequence else "-"
        except CodeError:
            grouped = result.sequence or "-"
        lines = [
            f"{result.frame}  {result.vehicle}",
            f"sequence  {grouped}",
            f"state     {state}" + (f"  ({result.reason})" if result.reason else ""),
            f"check_ok  {result.check_ok}",
        ]
        if result.lon is not None:
            lines.append(f"position  {result.lon:.7f} {result.lat:.7f} {result.h:.2f} m")
        self.rec.log(base, rr.TextDocument("\n".join(lines)))
        level = rr.TextLogLevel.INFO if result.accepted else rr.TextLogLevel.WARN
        self.rec.log(f"{base}/log", rr.TextLog(f"{state}: {grouped} {result.reason or ''}".strip(), level=level))
        colour = ACCEPTED_RGB if result.accepted else (REJECTED_RGB if result.status == "decoded" else UNKNOWN_RGB)
        if result.center_px is not None:
            self.rec.log(
                f"observer/{result.observer or 'observer'}/image/decoded",
                rr.Points2D([result.center_px], radii=10, colors=[colour], labels=[f"{state} {grouped}"]),
            )
        if result.sequence and len(result.nodes_px) == len(result.sequence):
            lit = [(i, p, int(s)) for i, (p, s) in enumerate(zip(result.nodes_px, result.sequence, strict=True)) if p is not None]
            self.rec.log(
                f"observer/{result.observer or 'observer'}/image/template",
                rr.Points2D(
                    [p for _, p, _ in lit],
                    labels=[f"{i}:{COLOUR_NAMES[s]}" for i, _, s in lit],
                    colors=[SYMBOL_RGB[s] for _, _, s in lit],
                    radii=5,
                    show_labels=True,
                ),
            )
        now = time.monotonic()
        self.decode_times.append(now)
        window = [t for t in self.decode_times if now - t <= 10.0]
        self.rec.log("metrics/decode_rate_hz", rr.Scalars(len(window) / 10.0))
        self.rec.log("metrics/latency_ms/decode_total", rr.Scalars(result.ms))
        for stage, ms in result.stage_ms.items():
            self.rec.log(f"metrics/latency_ms/{stage}", rr.Scalars(ms))

    # -- LMUAV, ground station, landing ---------------------------------------------------------------
    def log_telemetry(self, tel: TargetTelemetry) -> None:
        self._set_time(tel.t)
        p = self._enu(tel.lon, tel.lat, tel.h)
        track = self.tracks[tel.vehicle]
        track.append(tuple(p))
        base = f"world/lmuav/{tel.vehicle}"
        self.rec.log(f"{base}/track", rr.LineStrips3D([list(track)], colors=[(255, 160, 0)]))
        label = f"{tel.vehicle} {tel.fix.value}" + (f" {tel.deployment_id}" if tel.deployment_id else "")
        self.rec.log(f"{base}/position", rr.Points3D([p], radii=0.5, colors=[(255, 160, 0)], labels=[label]))

    def log_control_point(self, cp: ControlPoint) -> None:
        p = self._enu(cp.lon, cp.lat, cp.h)
        self.control_points[cp.gcp_id] = (p, f"{cp.gcp_id} {'confirmed' if cp.confirmed else 'pending'} ({cp.n_agree}/{cp.n_photos})")
        ids = sorted(self.control_points)
        self.rec.log(
            "world/gcp",
            rr.Points3D(
                [self.control_points[i][0] for i in ids],
                labels=[self.control_points[i][1] for i in ids],
                radii=1.0,
                colors=[(0, 220, 255)] * len(ids),
            ),
        )

    def log_landing(self, target: LandingTarget) -> None:
        self._set_time(target.t)
        base = f"landing/{target.vehicle}/image/markers"
        strips, labels, centres = [], [], []
        for code, marker in target.markers.items():
            if marker is None:
                continue
            if len(marker.contour_px) >= 2:
                strips.append([*marker.contour_px, marker.contour_px[0]])
            centres.append(marker.centroid_px)
            labels.append(code)
        colour = ACCEPTED_RGB if target.recognized else REJECTED_RGB
        self.rec.log(base, rr.LineStrips2D(strips, colors=[colour]))
        self.rec.log(f"{base}/centroids", rr.Points2D(centres, labels=labels, radii=4, colors=[colour] * len(centres)))
        if target.center_px is not None:
            self.rec.log(
                f"landing/{target.vehicle}/image/center",
                rr.Points2D([target.center_px], radii=8, colors=[colour], labels=[f"score {target.score:.2f}"]),
            )
        self.rec.log(f"metrics/landing/{target.vehicle}/score", rr.Scalars(target.score))

    def log_heartbeat(self, hb: Heartbeat) -> None:
        self._set_time(hb.t)
        self.rec.log(f"metrics/heartbeat/{hb.service}/uptime_s", rr.Scalars(hb.uptime_s))
        for name, value in hb.counters.items():
            self.rec.log(f"metrics/heartbeat/{hb.service}/{name}", rr.Scalars(float(value)))

    def log_line(self, line: LogLine) -> None:
        self._set_time(line.t)
        level = {"debug": rr.TextLogLevel.DEBUG, "info": rr.TextLogLevel.INFO, "warning": rr.TextLogLevel.WARN}.get(
            line.level, rr.TextLogLevel.ERROR
        )
        self.rec.log(f"logs/{line.service}", rr.TextLog(line.message, level=level))
