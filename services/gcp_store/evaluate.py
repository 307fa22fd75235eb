"""Score control points against a flight's truth: consensus over photos vs single-photo decoding.

A truth control point is one (vehicle, shown code) of truth.jsonl: every photo of one hover
shows the latched code. The consensus side counts each truth control point as confirmed
right, confirmed wrong or unconfirmed; the single-photo side takes, per control point, the
first photo the decoder accepted (what a system without consensus would report) and counts
it right or wrong.

``inject_errors`` turns truth into decode results with colour errors of a given rate, for
tests and benchmarks that must not depend on the image chain.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from schemas.dataset import FlightTruth
from schemas.messages import DecodeResult, TargetTelemetry
from schemas.optical_code import DEFAULT_CODE, check_digit, recover_position
from services.gcp_store.store import GcpStore


@dataclass
class Evaluation:
    truth_points: int = 0
    confirmed_right: int = 0
    confirmed_wrong: int = 0
    unconfirmed: int = 0
    single_right: int = 0
    single_wrong: int = 0
    single_none: int = 0
    photos_accepted: int = 0
    photos_accepted_wrong: int = 0
    wrong: list[str] = field(default_factory=list)

    @property
    def confirmed_share(self) -> float:
        return self.confirmed_right / self.truth_points if self.truth_points else 0.0

    def as_dict(self) -> dict[str, float | int]:
        n = max(1, self.truth_points)
        return {
            "truth_points": self.truth_points,
            "consensus_confirmed_right": self.confirmed_right,
            "consensus_confirmed_wrong": self.confirmed_wrong,
            "consensus_unconfirmed": self.unconfirmed,
            "consensus_right_share": self.confirmed_right / n,
            "single_photo_right": self.single_right,
            "single_photo_wrong": self.single_wrong,
            "single_photo_none": self.single_none,
            "single_photo_right_share": self.single_right / n,
            "photos_accepted": self.photos_accepted,
            "photos_accepted_wrong": self.photos_accepted_wrong,
        }


def evaluate(store: GcpStore, truth: list[FlightTruth], tolerance_m: float = 0.05) -> Evaluation:
    points: dict[tuple[str, str], list[FlightTruth]] = {}
    for rec in truth:
        if rec.in_view and rec.sequence:
            points.setdefault((rec.vehicle, rec.sequence), []).append(rec)
    ev = Evaluation(truth_points=len(points))
    frame_point = {(r.vehicle, r.frame): key for key, recs in points.items() for r in recs}

    cps = store.control_points(confirmed_only=True)
    matched: set[tuple[str, str]] = set()
    for cp in cps:
        votes: dict[tuple[str, str], int] = {}
        for obs in cp.observations:
            key = frame_point.get((obs.vehicle, obs.frame))
            if key is not None:
                votes[key] = votes.get(key, 0) + 1
        key = max(votes, key=votes.__getitem__) if votes else None
        rec = points[key][0] if key else None
        if key is None or rec is None or cp.sequence != key[1] or not _near(cp.lon, cp.lat, cp.h, rec, tolerance_m):
            ev.confirmed_wrong += 1
            ev.wrong.append(f"{cp.gcp_id}: {cp.sequence} vs truth {key[1] if key else 'none'}")
        elif key not in matched:
            matched.add(key)
            ev.confirmed_right += 1
    ev.unconfirmed = ev.truth_points - ev.confirmed_right

    decodes = {
        (r[0], r[1]): r[2:]
        for r in store.conn.execute(
            "SELECT vehicle, frame, t, sequence, lon, lat, h FROM decode_results WHERE accepted=1 ORDER BY t, frame"
        )
    }
    for recs in points.values():
        first = None
        for rec in sorted(recs, key=lambda r: r.frame):
            d = decodes.get((rec.vehicle, rec.frame))
            if d is None:
                continue
            ev.photos_accepted += 1
            right = d[1] == rec.sequence and _near(d[2], d[3], d[4], rec, tolerance_m)
            ev.photos_accepted_wrong += 0 if right else 1
            if first is None or d[0] < first[0]:
                first = (d[0], right)
        if first is None:
            ev.single_none += 1
        elif first[1]:
            ev.single_right += 1
        else:
            ev.single_wrong += 1
    return ev


def _near(lon: float | None, lat: float | None, h: float | None, rec: FlightTruth, tol_m: float) -> bool:
    if None in (lon, lat, h, rec.lon, rec.lat, rec.h):
        return False
    dn = (lat - rec.lat) * 111_320.0
    de = (lon - rec.lon) * 111_320.0 * math.cos(math.radians(rec.lat))
    return math.sqrt(dn * dn + de * de + (h - rec.h) ** 2) <= tol_m


@dataclass(frozen=True)
class ErrorModel:
    """Colour errors of a decoder, per photo of a target in view."""

    p_no_decode: float = 0.1
    """Photo without a full code (hidden LEDs, blur)."""
    p_symbol: float = 0.02
    """Independent wrong symbol."""
    p_confusion: float = 0.08
    """Photo where one colour is read as another on every LED that shows it (white balance)."""
    p_verify_miss: float = 0.3
    """A wrong code that passes the check digit also passes the decoder's other gates."""
    p_hidden: float = 0.0
    """One data LED hidden: its digit filled from the check digit (check_ok null, never accepted)."""
    p_refused: float = 0.0
    """A code the decoder would accept is refused all the same (a colour below its confidence threshold)."""
    right_confidence: tuple[float, float] = (0.7, 1.0)
    """Range of a right symbol's confidence."""
    p_confident_wrong: float = 0.0
    """A wrong symbol read with a right symbol's confidence (the colour stage is sure and wrong)."""


def inject_errors(
    truth: list[FlightTruth],
    times: dict[str, float],
    model: ErrorModel,
    rng: random.Random,
    observer: str = "obs-1",
) -> list[DecodeResult]:
    """Decode results as a decoder with ``model``'s errors would produce them from the truth."""
    out: list[DecodeResult] = []
    for rec in truth:
        if not rec.in_view or not rec.sequence or rec.lon is None or rec.lat is None or rec.h is None:
            continue
        t = times.get(rec.frame, 0.0)
        center = rec.center_px
        if rng.random() < model.p_no_decode:
            out.append(DecodeResult(frame=rec.frame, vehicle=rec.vehicle, status="too_few_leds", observer=observer, t=t))
            continue
        symbols = [int(c) for c in rec.sequence]
        conf = [rng.uniform(*model.right_confidence) for _ in symbols]

        def wrong_confidence(low: float) -> float:
            sure = model.p_confident_wrong and rng.random() < model.p_confident_wrong
            return rng.uniform(*model.right_confidence) if sure else rng.uniform(low, 0.8)

        if rng.random() < model.p_confusion:
            a, b = rng.sample(range(4), 2)
            for i, s in enumerate(symbols):
                if s == a:
                    symbols[i], conf[i] = b, wrong_confidence(0.3)
        for i in range(len(symbols)):
            if rng.random() < model.p_symbol:
                symbols[i] = (symbols[i] + rng.randint(1, 3)) % 4
                conf[i] = wrong_confidence(0.2)
        nodes: list = []
        # drawn only where the model has them, so a model without keeps its random stream
        hidden = rng.randrange(1, len(symbols)) if model.p_hidden and rng.random() < model.p_hidden else None
        if hidden is not None:
            symbols[hidden] = (symbols[0] - (sum(symbols[1:]) - symbols[hidden])) % 4
            conf[hidden] = min(conf)
            nodes = [None if i == hidden else center for i in range(len(symbols))]
        sequence = "".join(map(str, symbols))
        check_ok = None if hidden is not None else symbols[0] == check_digit(sequence[1:])
        wrong = sequence != rec.sequence
        accepted = check_ok is True and (not wrong or rng.random() < model.p_verify_miss)
        if accepted and model.p_refused and rng.random() < model.p_refused:
            accepted = False
        pos = recover_position(sequence, rec.lon, rec.lat, rec.h, DEFAULT_CODE)
        out.append(
            DecodeResult(
                frame=rec.frame, vehicle=rec.vehicle, status="decoded", leds_detected=19, sequence=sequence,
                check_ok=check_ok, accepted=accepted, lon=pos.lon, lat=pos.lat, h=pos.h, nodes_px=nodes,
                center_px=center, observer=observer, t=t, symbol_confidence=conf,
            )
        )
    return out


def synthetic_flight(
    rng: random.Random,
    n_points: int = 23,
    photos_per_point: int = 8,
    lon0: float = 114.35,
    lat0: float = 30.52,
    vehicle: str = "lmuav-1",
    t0: float = 1_765_700_000.0,
) -> tuple[list[FlightTruth], dict[str, float], list[TargetTelemetry]]:
    """A flight's truth without images: control points 150 m apart, hovers of 2 s per photo, 5 Hz telemetry
    with a drifting metre-level bias (no deployment ids, as in a dataset's telemetry.jsonl)."""
    from schemas.optical_code import encode_position

    truth: list[FlightTruth] = []
    times: dict[str, float] = {}
    telemetry: list[TargetTelemetry] = []
    t = t0
    prev = (lon0, lat0, 80.0)
    bias = [0.0, 0.0]
    for k in range(n_points):
        lon = lon0 + (k % 5) * 150 / (111_320 * math.cos(math.radians(lat0))) + rng.uniform(-1e-5, 1e-5)
        lat = lat0 + (k // 5) * 150 / 111_320 + rng.uniform(-1e-5, 1e-5)
        h = rng.uniform(60.0, 130.0)
        for step in range(40):  # 8 s of flight to the point
            f = step / 40
            _telemetry_record(telemetry, vehicle, t, prev, (lon, lat, h), f, bias, rng)
            t += 0.2
        seq = encode_position(lon, lat, h)
        exact = recover_position(seq, lon, lat, h)
        for j in range(photos_per_point):
            frame = f"frames/{k:03d}_{j:02d}.jpg"
            times[frame] = t + 0.5
            truth.append(
                FlightTruth(
                    frame=frame, vehicle=vehicle, in_view=True, sequence=seq, lon=exact.lon, lat=exact.lat,
                    h=exact.h, center_px=(2000 + rng.uniform(-900, 900), 1500 + rng.uniform(-700, 700)),
                )
            )
            for _ in range(10):  # 2 s of hover per photo
                _telemetry_record(telemetry, vehicle, t, (lon, lat, h), (lon, lat, h), 1.0, bias, rng)
                t += 0.2
        prev = (lon, lat, h)
    return truth, times, telemetry


def _telemetry_record(out, vehicle, t, a, b, f, bias, rng) -> None:
    bias[0] = 0.98 * bias[0] + rng.gauss(0, 0.2)
    bias[1] = 0.98 * bias[1] + rng.gauss(0, 0.2)
    m_lon = 111_320 * math.cos(math.radians(b[1]))
    lon = a[0] + (b[0] - a[0]) * f + (bias[0] + rng.gauss(0, 0.3)) / m_lon
    lat = a[1] + (b[1] - a[1]) * f + (bias[1] + rng.gauss(0, 0.3)) / 111_320
    h = a[2] + (b[2] - a[2]) * f + rng.gauss(0, 0.4)
    out.append(TargetTelemetry(vehicle=vehicle, t=t, lon=lon, lat=lat, h=h, source="synthetic"))
