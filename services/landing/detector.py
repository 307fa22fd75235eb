"""The landing-platform recogniser: multi-resolution retry around segmentation and recognition.

The method retries at 640 x 480, 1024 x 768, 1707 x 1280 and the native size, stopping at the first level
whose score reaches the profile's threshold (0.5). Here the middle two are one: half the native size where
that still has 1280 px on its long side. A camera JPEG stores chroma at half resolution (4:2:0) and
Algorithm 1 only reads a* and b*, so the half-size level (the stored chroma planes with the luma averaged
2 x 2, from one decode of the JPEG to its planes; other images: libjpeg's DCT scaling), with the region floor
kept at the method's 50 native pixels, sees every marker colour the image holds; the native level adds the
luma detail that separates markers a few pixels apart. The 640 level is resized from the half-size level,
each larger level is segmented only in windows around the lower level's marker-colour specks that lie on
paper-like pixels (or its marker candidates), and native pixels are converted to BGR only in those windows.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from schemas.camera import CameraIntrinsics
from schemas.landing_platform import MARKER_CODES, LandingPlatform, LandingProfile, load_platform
from schemas.messages import LandingMarker
from schemas.results import LandingMarkerResult, LandingResultLine
from services.frames.images import jpeg_ycc420_planes
from services.landing.kernels import warm_up
from services.landing.profile import image_axes, load_profile
from services.landing.recognize import (
    SURE_SCORE,
    Geometry,
    Identification,
    Score,
    accepted,
    marker_cores,
    recognise,
)
from services.landing.segment import (
    WASHED_PIXEL_MIN,
    Pixels,
    Region,
    Segmentation,
    SheetCheck,
    Ycc420Pixels,
    ab_lookup_table,
    lab_table,
    marker_windows,
    segment,
    segment_windows,
    sheet_points,
)
from services.landing.verify import PlatformVerifier

FIRST_LEVEL_LONG_SIDE = 640
HALF_LEVEL_MIN_SIDE = 1280
MIN_MARKERS_TO_STOP = 4
"""A level's result ends the retry when it has this many markers; a three-marker result waits for the finest level."""
COARSE_STOP_SCORE = 0.6
"""The first (640) level's result ends the retry only from this score: there a far sheet's markers are 5-8 px
and four specks of clutter can pass at 0.54 (tuning 120/00013, verified at 0.75) where the half-size level
finds the platform itself; a lower-scoring first-level group waits for the next level and stays the result
unless that scores higher."""
VERIFICATION_RETRIES = 1
"""How many times a level's recognition is run again without the regions of a group the sheet verification
refused: the best-scoring group may be clutter beside the platform (four specks at 0.56 where the platform's
three markers score 0.50), and the completions from pixels run only where no group is accepted. Once: a second
try cost 1.8 ms per image more on the cluttered hard set 1514 (thread time; one frame 80 ms) for nothing gained
on the tuning sets."""
RETRY_PIXEL_MIN = 0.2
"""The least chroma scale of a pixel that ``LandingDetector._washed_retry`` gives a marker (the half-size level's
is ``segment.WASHED_PIXEL_MIN``)."""
RETRY_MARGIN = 4.0
"""``_washed_retry`` reads boxes this many times the square root of a candidate's area beyond the half-size level's
candidates with RETRY_PAPER around them: the whole sheet (2.5 a, a = 1.6 sqrt(LE's area)) around any marker found
there."""
RETRY_PAPER = 0.9
"""The share of paper around a half-size candidate that ``_washed_retry`` reads around: the smeared sheet keeps one
or two strong markers lying in paper, while boxes around every candidate cover most of a cluttered frame (tuning:
no gain left); the half-size level's own windows cost half as much again per negative for one gain fewer."""
MIN_FLOOR_PX = 8
"""The region floor of a reduced finest level (the method's 50 px scaled to it) is never below this."""
MAX_PIXELS = 120_000_000
"""Larger images are refused with a clear error instead of exhausting memory."""
MIN_SIDE = 8


class ImageError(ValueError):
    """An image that cannot be decoded or used; the message says why."""


@dataclass
class MarkerHit:
    centroid_px: tuple[float, float]
    area_px: float
    """In native-image pixels (the level's area times the squared scale)."""


@dataclass
class LandingDetection:
    recognized: bool
    score: float
    center_px: tuple[float, float] | None = None
    angle_deg: float | None = None
    markers: dict[str, MarkerHit | None] = field(default_factory=lambda: dict.fromkeys(MARKER_CODES))
    resolution: tuple[int, int] | None = None
    """The level (width, height) that gave the result."""
    image_size: tuple[int, int] | None = None
    ms: float = 0.0
    p_a: float = 0.0
    p_b: float = 0.0
    levels_tried: int = 0
    regions: int = 0
    distance_m: float | None = None
    """Lens to N, from a planar PnP of the markers, when intrinsics are known and four markers are found."""
    verification: float | None = None
    """The sheet verification's factor of the recognised group (``services.landing.verify``), when it ran."""
    error: str | None = None

    def result_line(self, image: str) -> LandingResultLine:
        return LandingResultLine(
            image=image, recognized=self.recognized, score=round(self.score, 4),
            center_px=_round_pt(self.center_px), angle_deg=None if self.angle_deg is None else round(self.angle_deg, 2),
            markers={
                c: None if h is None else LandingMarkerResult(centroid_px=_round_pt(h.centroid_px), area_px=round(h.area_px, 1))
                for c, h in self.markers.items()
            },
            resolution=self.resolution, ms=round(self.ms, 2),
        )

    def message_markers(self) -> dict[str, LandingMarker | None]:
        return {
            c: None if h is None else LandingMarker(code=c, centroid_px=h.centroid_px, area_px=h.area_px)
            for c, h in self.markers.items()
        }


def _round_pt(p: tuple[float, float] | None) -> tuple[float, float] | None:
    return None if p is None else (round(p[0], 2), round(p[1], 2))


class ImageSource:
    """The image at the recogniser's levels. ``reduce`` (1, 2, 4 or 8) is the scale of the finest level that
    will be read whole. A 4:2:0 JPEG is decoded once to its stored planes (``jpeg_ycc420_planes``): the
    half-size level is its chroma with the luma averaged 2 x 2, the native level is converted to BGR only in
    the windows read (``native``). Other JPEG bytes are decoded straight at ``reduce`` (DCT scaling), other
    input is resized once."""

    def __init__(self, image: np.ndarray | bytes, reduce: int = 1) -> None:
        self._work: np.ndarray | None = None
        self._quarter: np.ndarray | None = None  # the working level halved, made with it from stored planes
        self._data: np.ndarray | None = None
        self._planes: Ycc420Pixels | None = None
        self.reduce = reduce
        full: np.ndarray | None = None
        if isinstance(image, np.ndarray):
            full = _as_bgr(image)
            h, w = full.shape[:2]
        else:
            if len(image) == 0:
                raise ImageError("empty file")
            self._data = np.frombuffer(image, np.uint8)
            size = _header_size(image)
            jpeg = image[:2] == b"\xff\xd8"
            if size is not None:
                _check_size(*size)
            planes = jpeg_ycc420_planes(image) if jpeg and size is not None else None
            if planes is not None:
                self._planes = Ycc420Pixels(*planes)
                h, w = planes[0].shape
            elif size is None or not jpeg:
                full = self._decode(cv2.IMREAD_COLOR)
                h, w = full.shape[:2]
            else:
                w, h = size
        _check_size(w, h)
        self.width, self.height = w, h
        self._full = full

    def _decode(self, flag: int) -> np.ndarray:
        img = cv2.imdecode(self._data, flag)
        if img is None:
            raise ImageError("not a decodable image (corrupt or unsupported format)")
        return img

    def working(self) -> np.ndarray:
        """The finest level read whole: the image at 1 / ``reduce`` of its size."""
        if self._work is None:
            size = (-(-self.width // self.reduce), -(-self.height // self.reduce))
            p = self._planes
            if p is not None and self.reduce == 2:
                img, self._quarter = p.bgr_half()
            elif self.reduce == 1 or (self._full is None and p is None):
                img = self.level((self.width, self.height)) if self.reduce == 1 else self._decode(
                    {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[self.reduce])
                if (img.shape[1], img.shape[0]) != size:
                    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            else:
                img = cv2.resize(self.level((self.width, self.height)), size, interpolation=cv2.INTER_AREA)
            self._work = img
        return self._work

    def native(self) -> Pixels:
        """The native level, to be read in windows (converted only there for a 4:2:0 JPEG)."""
        return self._planes if self._planes is not None else Pixels(self.level((self.width, self.height)))

    def level(self, size: tuple[int, int]) -> np.ndarray:
        if size == (self.width, self.height):
            if self._full is None:
                self._full = self._planes.bgr_whole() if self._planes is not None else self._decode(cv2.IMREAD_COLOR)
            return self._full
        work = self.working()
        if (work.shape[1], work.shape[0]) == size:
            return work
        if self._quarter is not None and (self._quarter.shape[1], self._quarter.shape[0]) == size:
            return self._quarter
        return cv2.resize(work, size, interpolation=cv2.INTER_AREA)


def _check_size(w: int, h: int) -> None:
    if w * h > MAX_PIXELS:
        raise ImageError(f"image of {w} x {h} px exceeds the {MAX_PIXELS // 1_000_000} MP limit")
    if min(w, h) < MIN_SIDE:
        raise ImageError(f"image of {w} x {h} px is too small (under {MIN_SIDE} px a side)")


def _as_bgr(image: np.ndarray) -> np.ndarray:
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating):
            image = np.clip(np.nan_to_num(image) * (255.0 if image.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        else:
            image = np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.ndim == 3 and image.shape[2] == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"an image array must be H x W or H x W x 1/3/4, got shape {image.shape}")
    return np.ascontiguousarray(image)


def _header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG IHDR or a JPEG SOF header, or None when neither is found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg_len = struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return (int(w), int(h)) if w and h else None
        i += 2 + seg_len
    return None


def level_reduction(width: int, height: int) -> int:
    """How much the middle level is reduced: 2 where half the image still has HALF_LEVEL_MIN_SIDE px on its
    long side (a 4:2:0 JPEG holds all its colour there), else 1 (no middle level)."""
    return 2 if max(width, height) // 2 >= HALF_LEVEL_MIN_SIDE else 1


def level_sizes(width: int, height: int) -> list[tuple[int, int]]:
    """The recogniser's levels for this image: 640 on the long side when the image is larger, half size where
    ``level_reduction`` says so, then the image itself."""
    r = level_reduction(width, height)
    long_side = max(width, height)
    sizes = []
    if long_side > FIRST_LEVEL_LONG_SIDE:
        s = FIRST_LEVEL_LONG_SIDE / long_side
        sizes.append((max(1, round(width * s)), max(1, round(height * s))))
    if r > 1:
        sizes.append((-(-width // r), -(-height // r)))
    sizes.append((width, height))
    return sizes


class LandingDetector:
    """Recognises the platform of one profile; stateless per image (safe to reuse)."""

    def __init__(
        self,
        profile: LandingProfile | str | Path | None = None,
        platform: LandingPlatform | None = None,
        camera: CameraIntrinsics | None = None,
        cast_correction: bool = True,
    ) -> None:
        self.cast_correction = cast_correction
        self.platform = platform or load_platform()
        self.profile = profile if isinstance(profile, LandingProfile) else load_profile(profile, self.platform)
        self.table = ab_lookup_table(self.profile)
        self.washed_table = ab_lookup_table(self.profile, WASHED_PIXEL_MIN)
        self.retry_table = ab_lookup_table(self.profile, RETRY_PIXEL_MIN)
        self.camera = camera
        self._design_img = image_axes(self.platform.centroids_mm())
        self.geometry = Geometry(self._design_img, self.platform.areas_mm2(), self.platform.unit_a_mm,
                                 cores=marker_cores(self.platform))
        self._sheet_points = sheet_points(self.platform)
        self.verifier = PlatformVerifier(self.platform, self.profile)
        warm_up()  # the compiled segmentation loops and the Lab table, made here rather than on the first frame
        lab_table()

    def detect(self, image: np.ndarray | bytes, camera: CameraIntrinsics | None = None) -> LandingDetection:
        """Never raises for bad image content: unusable input gives ``recognized: False`` with ``error`` set."""
        t0 = time.perf_counter()
        try:
            source = ImageSource(image)
            source.reduce = level_reduction(source.width, source.height)
            det = self._detect(source)
            det.image_size = (source.width, source.height)
            cam = camera or self.camera
            if cam is not None and det.recognized:
                det.distance_m = self._distance(det, cam)
        except ImageError as exc:
            det = LandingDetection(recognized=False, score=0.0, error=str(exc))
        det.ms = (time.perf_counter() - t0) * 1000
        return det

    def _detect(self, source: ImageSource) -> LandingDetection:
        best: LandingDetection | None = None
        sizes = level_sizes(source.width, source.height)
        lower: Segmentation | None = None
        ident: Identification | None = None
        deferred: LandingDetection | None = None  # a first-level result under COARSE_STOP_SCORE
        retry: tuple | None = None  # the half-size level's size, pixels, floor, segmentation and candidates
        for n, size in enumerate(sizes, start=1):
            pixels = source.native() if size == (source.width, source.height) else Pixels(source.level(size))
            floor = None  # the method's 50 px, except on the half-size level: 50 native pixels there
            half = source.reduce > 1 and n == len(sizes) - 1
            if half:
                floor = max(MIN_FLOOR_PX, round(self.profile.min_region_px / source.reduce**2))
            # the half-size level tests washed-out colours unopened (``segment.WASHED_PIXEL_MIN``), and looks
            # where the level below it finds such colours
            table, washed = (self.washed_table, {"opening": False}) if half else (self.table, {})
            if source.reduce > 1 and n == len(sizes) - 2:
                washed = {"seed_table": self.washed_table}
            # a larger level is segmented only around the lower level's marker-colour specks on paper, or (after
            # the half-size level) around its marker candidates, with the first level's cast
            if lower is None or ident is None:
                seeds = None
            elif n == len(sizes) and n > 2:
                seeds = candidate_seeds(lower.regions, ident, lower.shape)
            else:
                seeds = lower.seeds()
            windows = None if seeds is None else marker_windows(seeds, size)
            if windows is None and n == len(sizes) and n > 2:
                break  # candidates all over the frame: the native level would cost a whole frame for little
            if windows is None:
                seg = segment(source.level(size), self.profile, table, cast_correction=self.cast_correction,
                              cast=None if lower is None else lower.cast, min_area=floor, seeds=n < len(sizes),
                              candidates_only=True, **washed)
            else:
                seg = segment_windows(pixels, windows, self.profile, table, lower.cast, min_area=floor,
                                      candidates_only=True, **washed)
            lower = seg
            # hypotheses seeded again from paper-surrounded candidates on the finest level read whole only
            det, group, ident = self._recognise_level(seg, pixels, size, source,
                                                      reseed=n == len(sizes) - (source.reduce > 1))
            if half:
                retry = (size, pixels, floor, seg, ident)
            det.levels_tried = n
            det.regions = len(seg.regions)
            if best is None or (det.recognized, det.score) > (best.recognized, best.score):
                best = det
            # three markers (the method's "half") at a coarse level may be three clutter regions: the finer
            # level decides unless it finds nothing better
            if det.recognized and len(group) > MIN_MARKERS_TO_STOP - 1:
                if n == 1 and n < len(sizes) and det.score < COARSE_STOP_SCORE - 1e-9:
                    deferred = det
                else:
                    return deferred if deferred is not None and deferred.score > det.score else det
            if seg.raw_pixels == 0:  # no pixel of any marker colour: a larger level cannot find one either
                break
        assert best is not None
        best.levels_tried = n
        if not best.recognized and retry is not None:
            return self._washed_retry(source, best, *retry)
        return best

    def _washed_retry(self, source: ImageSource, best: LandingDetection, size: tuple[int, int], pixels: Pixels,
                      floor: int | None, level: Segmentation, ident: Identification) -> LandingDetection:
        """The half-size level once more, around its candidates lying in paper, with colours washed further
        (RETRY_PIXEL_MIN), for an image where no level recognised the platform (beyond the method): a far marker
        smeared by motion blur into the white sheet, or under glare, keeps its hue at a fifth of its chroma
        (tuning: 2 of the 3 gains had 18-24 px of motion blur). Only unrecognised images pay for it; a group
        found here passes every check and the sheet verification as any other, and must score SURE_SCORE: the
        wider colours confuse the magenta family (tuning 136/00053, far and steep: the true LEB, RE and N read as
        M, LEB and N with a clutter REB, 0.50). Recognition runs only where the wider colours give a region the
        level did not have."""
        windows = marker_windows(candidate_seeds(level.regions, ident, level.shape, RETRY_MARGIN, RETRY_PAPER), size)
        if windows is None:
            return best
        seg = segment_windows(pixels, windows, self.profile, self.retry_table, level.cast, min_area=floor,
                              candidates_only=True, opening=False)
        known = {(r.bbox, r.area) for r in level.regions}
        if all((r.bbox, r.area) in known for r in seg.regions):
            return best
        det, _, _ = self._recognise_level(seg, pixels, size, source, reseed=True)
        if not det.recognized or det.score < SURE_SCORE - 1e-9:
            return best
        det.levels_tried = best.levels_tried + 1
        det.regions = len(seg.regions)
        return det

    def _recognise_level(self, seg: Segmentation, pixels: Pixels, size: tuple[int, int], source: ImageSource,
                         reseed: bool) -> tuple[LandingDetection, dict[int, int], Identification]:
        """One level's recognition and sheet verification, run again once without a refused group's regions
        (VERIFICATION_RETRIES); the level's best group where none is accepted."""
        geometry = replace(self.geometry, sheet=SheetCheck(pixels, seg.cast, self._sheet_points))
        segmented = len(seg.regions)
        regions = seg.regions
        refused: list[frozenset[int]] = []
        first_refused: tuple[LandingDetection, dict[int, int]] | None = None
        while True:
            group, score, ident = recognise(regions, self.profile, geometry, refused, reseed=reseed)
            det = self._result(group, score, regions, size, source)
            if not det.recognized:
                break
            # the printed sheet must be where the group's view puts it
            check = self.verifier.check(det.markers, source.native(), seg.cast)
            det.verification = None if check is None else check.factor
            det.recognized = self.verifier.accepts(check, completed=score.recovered > 0)
            if det.recognized:
                break
            first_refused = first_refused or (det, group)
            if len(refused) == VERIFICATION_RETRIES:
                break
            refused.append(frozenset(i for i in group.values() if i < segmented))
            regions = seg.regions[:segmented]  # without the refused try's recovered markers
        if not det.recognized and first_refused is not None:
            det, group = first_refused  # the level's result stays the best group, with the factor that refused it
        return det, group, ident

    def _result(self, group: dict[int, int], score: Score, regions, size: tuple[int, int], source: ImageSource) -> LandingDetection:
        sx, sy = source.width / size[0], source.height / size[1]
        markers: dict[str, MarkerHit | None] = dict.fromkeys(MARKER_CODES)
        pts_img, pts_design = [], []
        for r, i in sorted(group.items()):
            reg = regions[i]
            c = (float((reg.centroid[0] + 0.5) * sx - 0.5), float((reg.centroid[1] + 0.5) * sy - 0.5))
            markers[MARKER_CODES[r]] = MarkerHit(c, float(reg.area * sx * sy))
            pts_img.append(c)
            pts_design.append(self._design_img[r])
        det = LandingDetection(
            recognized=accepted(score, self.profile) and len(group) >= 2,
            score=score.score, markers=markers, resolution=size, p_a=score.p_a, p_b=score.p_b,
        )
        if len(group) >= 2:
            centre, up = self._centre_and_up(np.array(pts_design), np.array(pts_img))
            n_hit = markers["N"]
            det.center_px = n_hit.centroid_px if n_hit is not None else centre
            det.angle_deg = math.degrees(math.atan2(-(up[1] - centre[1]), up[0] - centre[0]))
        return det

    def _centre_and_up(self, design: np.ndarray, image: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
        """Image points of the sheet origin (N) and of (0, a) (towards the eyebrows) from the markers found."""
        probe = np.array([[0.0, 0.0], [0.0, -self.platform.unit_a_mm]])
        if len(design) >= 4:
            h, _ = cv2.findHomography(design, image, 0)
            if h is not None:
                p = cv2.perspectiveTransform(probe.reshape(-1, 1, 2), h).reshape(-1, 2)
                return (float(p[0, 0]), float(p[0, 1])), (float(p[1, 0]), float(p[1, 1]))
        if len(design) == 3:
            a = cv2.getAffineTransform(design.astype(np.float32), image.astype(np.float32))
            p = probe @ a[:, :2].T + a[:, 2]
        else:
            m, _ = cv2.estimateAffinePartial2D(design, image)
            p = probe @ m[:, :2].T + m[:, 2] if m is not None else np.repeat(image.mean(0, keepdims=True), 2, 0)
        return (float(p[0, 0]), float(p[0, 1])), (float(p[1, 0]), float(p[1, 1]))

    def _distance(self, det: LandingDetection, camera: CameraIntrinsics) -> float | None:
        found = [(r, h) for r, h in enumerate(det.markers.values()) if h is not None]
        if len(found) < 4 or det.image_size is None:
            return None
        sx, sy = det.image_size[0] / camera.width, det.image_size[1] / camera.height
        k = np.array([[camera.fx * sx, 0, camera.cx * sx], [0, camera.fy * sy, camera.cy * sy], [0, 0, 1.0]])
        obj = np.array([[*self.platform.centroids_mm()[r], 0.0] for r, _ in found])
        img = np.array([h.centroid_px for _, h in found])
        ok, _, tvec = cv2.solvePnP(obj, img, k, np.asarray(camera.dist, float), flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        return float(np.linalg.norm(tvec)) / 1000.0


CANDIDATE_MARGIN = 2.0
"""``candidate_seeds`` boxes reach this many times the square root of a candidate's area beyond it: far enough
to take in a neighbouring marker the lower level missed (the sheet spans about 2.5 a, a = 1.6 sqrt(LE's area))."""


def candidate_seeds(regions: list[Region], ident: Identification, shape: tuple[int, int],
                    margin: float = CANDIDATE_MARGIN, min_paper: float = 0.0) -> np.ndarray:
    """A seed mask (uint8, ``shape``) of boxes around the regions that are some marker's candidate (with at least
    ``min_paper`` of paper around them)."""
    seeds = np.zeros(shape, np.uint8)
    h, w = shape
    for i in np.flatnonzero(np.isfinite(ident.distance).any(axis=1)):
        if regions[i].paper < min_paper:
            continue
        x0, y0, x1, y1 = regions[i].bbox
        m = int(np.ceil(margin * np.sqrt(regions[i].area)))
        seeds[max(0, y0 - m):min(h, y1 + m), max(0, x0 - m):min(w, x1 + m)] = 1
    return seeds


def read_image_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ImageError(f"cannot read: {exc.strerror or exc}") from exc
