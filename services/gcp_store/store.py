"""The GCP store: one SQLite file (WAL) holding every decode result, GCP observation, telemetry
record and control point, with a versioned schema.

Writes happen in transactions (``BEGIN IMMEDIATE``): a batch of messages, or one vehicle's
consensus update (its control points and the roles of their photos), commits whole or not at
all, so a writer killed at any instant leaves no half-written control point behind.
Ingestion is idempotent: a decode result is identified by (observer, vehicle, frame), a GCP
observation by (vehicle, frame), a telemetry record by (vehicle, t); a replayed message with
the same content is counted as a duplicate and changes nothing.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import logging
import math
import sqlite3
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pydantic_core

from lmuav.errors import UserError
from lmuav.placement import AttitudeBias, PlacementConfig, View, fit_attitude_bias
from schemas.base import Message
from schemas.camera import CameraIntrinsics, CameraPose
from schemas.messages import ControlPoint, DecodeResult, GcpObservation, TargetTelemetry
from schemas.optical_code import DEFAULT_CODE, CodeError, validate_sequence
from schemas.results import repairs_in
from services.gcp_store.consensus import ConsensusConfig, PhotoVote, vote
from services.gcp_store.grouping import GroupingConfig, PhotoRef, TelemetryTrack, assign_groups
from services.gcp_store.posterior import DEFAULT_READING_MODEL, ReadingModel

log = logging.getLogger("lmuav.gcp_store")

_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE decode_results (
    id INTEGER PRIMARY KEY,
    observer TEXT NOT NULL,
    vehicle TEXT NOT NULL,
    frame TEXT NOT NULL,
    digest TEXT NOT NULL,
    t REAL NOT NULL,
    status TEXT NOT NULL,
    sequence TEXT,
    check_ok INTEGER,
    accepted INTEGER NOT NULL,
    lon REAL, lat REAL, h REAL,
    deployment_id TEXT,
    message TEXT NOT NULL,
    source TEXT NOT NULL,
    stored_at REAL NOT NULL,
    UNIQUE (observer, vehicle, frame)
);
CREATE TABLE telemetry (
    id INTEGER PRIMARY KEY,
    vehicle TEXT NOT NULL,
    t REAL NOT NULL,
    lon REAL NOT NULL, lat REAL NOT NULL, h REAL NOT NULL,
    deployment_id TEXT,
    latched INTEGER NOT NULL,
    shown_sequence TEXT,
    fix TEXT NOT NULL,
    source TEXT NOT NULL,
    UNIQUE (vehicle, t)
);
CREATE TABLE control_points (
    gcp_id TEXT PRIMARY KEY,
    vehicle TEXT NOT NULL,
    grouping TEXT NOT NULL,
    deployment_id TEXT,
    link_sequence TEXT,
    sequence TEXT,
    lon REAL, lat REAL, h REAL,
    spread_m REAL NOT NULL,
    n_photos INTEGER NOT NULL,
    n_agree INTEGER NOT NULL,
    confirmed INTEGER NOT NULL,
    reason TEXT,
    t_first REAL, t_last REAL,
    digest TEXT NOT NULL,
    revision INTEGER NOT NULL,
    updated_at REAL NOT NULL
);
CREATE TABLE observations (
    id INTEGER PRIMARY KEY,
    vehicle TEXT NOT NULL,
    frame TEXT NOT NULL,
    observer TEXT NOT NULL,
    decode_id INTEGER REFERENCES decode_results (id) ON DELETE CASCADE,
    digest TEXT NOT NULL,
    t REAL NOT NULL,
    sequence TEXT NOT NULL,
    symbol_confidence TEXT,
    accepted INTEGER,
    check_ok INTEGER,
    quality REAL NOT NULL,
    lon REAL NOT NULL, lat REAL NOT NULL, h REAL NOT NULL,
    x_px REAL, y_px REAL,
    deployment_id TEXT,
    gcp_id TEXT REFERENCES control_points (gcp_id) ON DELETE SET NULL,
    inlier INTEGER,
    outlier_reason TEXT,
    source TEXT NOT NULL,
    UNIQUE (vehicle, frame, observer)
);
CREATE INDEX observations_vehicle ON observations (vehicle);
CREATE INDEX observations_gcp ON observations (gcp_id);
CREATE INDEX telemetry_vehicle_t ON telemetry (vehicle, t);
CREATE INDEX control_points_vehicle ON control_points (vehicle)
"""

_V2 = """
ALTER TABLE control_points ADD COLUMN inputs TEXT
"""
"""v2: a digest of each control point's inputs (its photos and the consensus settings), so an
update re-votes only the deployments that gained, lost or changed a photo."""

_V3 = """
DROP INDEX telemetry_vehicle_t;
DROP INDEX observations_vehicle
"""
"""v3: no index twice: UNIQUE (vehicle, t) and UNIQUE (vehicle, frame, observer) already index these
columns, and every telemetry record paid for the copy."""

_V4 = """
CREATE TABLE observations_v4 (
    id INTEGER PRIMARY KEY,
    vehicle TEXT NOT NULL,
    frame TEXT NOT NULL,
    observer TEXT NOT NULL,
    decode_id INTEGER REFERENCES decode_results (id) ON DELETE CASCADE,
    digest TEXT NOT NULL,
    t REAL NOT NULL,
    sequence TEXT NOT NULL,
    symbol_confidence TEXT,
    accepted INTEGER,
    check_ok INTEGER,
    quality REAL NOT NULL,
    lon REAL, lat REAL, h REAL,
    x_px REAL, y_px REAL,
    deployment_id TEXT,
    gcp_id TEXT REFERENCES control_points (gcp_id) ON DELETE SET NULL,
    inlier INTEGER,
    outlier_reason TEXT,
    source TEXT NOT NULL,
    UNIQUE (vehicle, frame, observer)
);
INSERT INTO observations_v4 SELECT * FROM observations;
DROP TABLE observations;
ALTER TABLE observations_v4 RENAME TO observations;
CREATE INDEX observations_gcp ON observations (gcp_id)
"""
"""v4: an observation's position may be unknown: a partial reading (hidden LEDs) votes on the symbols it read,
without a full code to recover a position from."""

MIGRATIONS: tuple[tuple[int, str], ...] = ((1, _V1), (2, _V2), (3, _V3), (4, _V4))
"""(schema version, SQL that takes the previous version to it); applied in order, each in one transaction."""


class StoreError(UserError):
    """The database cannot be opened or used; the message names the file."""


@dataclass
class IngestReport:
    counts: Counter[str] = field(default_factory=Counter)
    """new / duplicate / updated decode results, observations and telemetry; rejected."""
    vehicles: set[str] = field(default_factory=set)
    """Vehicles whose consensus may have changed."""
    changed: list[str] = field(default_factory=list)
    """Control points whose content changed (new, revised, or dropped ids are not listed)."""
    problems: list[str] = field(default_factory=list)
    """One line per rejected message (the first 20)."""

    def merge(self, other: IngestReport) -> None:
        self.counts.update(other.counts)
        self.vehicles |= other.vehicles
        self.changed.extend(g for g in other.changed if g not in self.changed)
        self.problems.extend(other.problems[: max(0, 20 - len(self.problems))])

    def reject(self, what: str) -> None:
        self.counts["rejected"] += 1
        if len(self.problems) < 20:
            self.problems.append(what)


@dataclass(frozen=True)
class ControlPointRow:
    """A control point as ``lmuav gcp list`` shows it."""

    gcp_id: str
    vehicle: str
    grouping: str
    deployment_id: str | None
    sequence: str | None
    lon: float | None
    lat: float | None
    h: float | None
    spread_m: float
    n_photos: int
    n_agree: int
    confirmed: bool
    reason: str | None
    link_sequence: str | None
    revision: int


def as_read(msg: DecodeResult) -> str | None:
    """The code as the photo read it: a failed check digit's repairs undone (``read_sequence``). The repair is the likeliest change that
    restores the check, the same one in photos that share a misreading, so repaired codes agree without being
    independent readings (fresh hard flight 1806, decoded with the attitude bias unknown: two repaired photos and a
    doubted one gave the joint posterior a wrong code at 0.002)."""
    if msg.check_ok is not False or not msg.sequence:
        return msg.sequence
    if msg.read_sequence:
        return msg.read_sequence
    # a results.jsonl line has no read_sequence (results.md): the decoder's reason names each repair
    symbols = list(msg.sequence)
    for led, read, repaired in repairs_in(msg.reason):
        if led < len(symbols) and symbols[led] == str(repaired):
            symbols[led] = str(read)
    return "".join(symbols)


def _digest(message: Message) -> str:
    return hashlib.blake2b(message.model_dump_json().encode(), digest_size=16).hexdigest()


def _opt_bool(v: bool | None) -> int | None:
    return None if v is None else int(v)


def _vote_problem(sequence: str, lon: float, lat: float, h: float) -> str | None:
    """Why a decoded or observed code and position cannot vote for a control point: a malformed
    sequence, or a position that is NaN, infinite or off the globe."""
    try:
        validate_sequence(sequence, DEFAULT_CODE)
    except CodeError as exc:
        return str(exc)
    if not all(math.isfinite(v) for v in (lon, lat, h)):
        return f"position ({lon}, {lat}, {h}) is not finite"
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        return f"position lon {lon}, lat {lat} is off the globe"
    return None


class GcpStore:
    """One connection to the store. Not shared between threads: each writer opens its own."""

    def __init__(
        self,
        path: str | Path,
        *,
        synchronous: str = "FULL",
        busy_timeout_s: float = 30.0,
        migrations: tuple[tuple[int, str], ...] = MIGRATIONS,
        reading_model: ReadingModel = DEFAULT_READING_MODEL,
    ) -> None:
        self.path = Path(path)
        self.reading_model = reading_model
        """How each kind of photo reads its symbols (the consensus's joint posterior)."""
        self._tracks: dict[str, TelemetryTrack] = {}
        """Each vehicle's telemetry as last read: dropped when this connection stores telemetry for
        it, all of them when another connection committed (PRAGMA data_version) or a write rolled back."""
        self._data_version = -1
        self._views: dict[tuple[int, str], View | None] = {}
        """Each stored decode's view of the array, parsed once (decode id, digest)."""
        self._biases: dict[tuple[str, PlacementConfig], tuple[frozenset[tuple[int, str]], list[tuple[float, AttitudeBias]]]] = {}
        """Each observer's attitude bias per flight (its first photo's time, the bias), with the accepted decodes it
        was fitted on."""
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        if self.path.parent and not self.path.parent.exists():
            raise StoreError(f"{self.path}: folder {self.path.parent} does not exist")
        try:
            self.conn = sqlite3.connect(self.path, timeout=busy_timeout_s, isolation_level=None)
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute(f"PRAGMA synchronous={synchronous}")
            self.conn.execute("PRAGMA foreign_keys=ON")
            self._migrate(migrations)
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not a usable GCP store ({exc})") from exc

    # --- schema -----------------------------------------------------------------------------
    @property
    def schema_version(self) -> int:
        return int(self.conn.execute("PRAGMA user_version").fetchone()[0])

    def _migrate(self, migrations: tuple[tuple[int, str], ...]) -> None:
        known = migrations[-1][0]
        current = self.schema_version
        if current > known:
            raise StoreError(
                f"{self.path}: schema version {current} was written by a newer lmuav (this one knows up to {known})"
            )
        if current == 0:
            tables = [r[0] for r in self.conn.execute("SELECT name FROM sqlite_master WHERE type='table' ORDER BY 1")]
            if tables:  # another program's database: adding our tables to it would damage it
                raise StoreError(
                    f"{self.path}: an SQLite database of something else (tables {', '.join(tables[:5])}), not a GCP store"
                )
        for version, sql in migrations:
            if version <= current:
                continue
            with self.transaction():
                for statement in (s.strip() for s in sql.split(";")):
                    if statement:
                        self.conn.execute(statement)
                self.conn.execute(f"PRAGMA user_version={version}")
            if current > 0:  # a new file is simply created at the latest version
                log.info("%s: schema migrated to version %d", self.path, version)
        if current == 0:
            log.info("%s: new GCP store (schema version %d)", self.path, known)

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; nested uses join the outer one."""
        if self.conn.in_transaction:
            yield self.conn
            return
        self.conn.execute("BEGIN IMMEDIATE")
        version = int(self.conn.execute("PRAGMA data_version").fetchone()[0])
        if version != self._data_version:  # another connection wrote in between
            self._tracks.clear()
            self._data_version = version
        try:
            yield self.conn
        except BaseException:
            self._tracks.clear()
            self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> GcpStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- settings ---------------------------------------------------------------------------
    def consensus_config(self) -> ConsensusConfig:
        row = self.conn.execute("SELECT value FROM meta WHERE key='consensus'").fetchone()
        return ConsensusConfig(**json.loads(row[0])) if row else ConsensusConfig()

    def set_consensus_config(self, config: ConsensusConfig) -> None:
        with self.transaction():
            self.conn.execute(
                "INSERT INTO meta (key, value) VALUES ('consensus', ?) "
                "ON CONFLICT (key) DO UPDATE SET value=excluded.value",
                (json.dumps(asdict(config)),),
            )

    # --- ingestion ----------------------------------------------------------------------------
    def ingest(
        self,
        messages: Iterable[Message],
        source: str,
        batch: int = 2000,
        grouping: GroupingConfig | None = None,
    ) -> IngestReport:
        """Store messages (DecodeResult, GcpObservation, TargetTelemetry) and update the consensus.

        Each ``batch`` of messages and the consensus of the vehicles it touched commit as one
        transaction, so the control points always match the photos stored.
        """
        report = IngestReport()
        chunk: list[Message] = []
        for message in messages:
            chunk.append(message)
            if len(chunk) >= batch:
                report.merge(self._ingest_chunk(chunk, source, grouping))
                chunk = []
        if chunk:
            report.merge(self._ingest_chunk(chunk, source, grouping))
        return report

    def _ingest_chunk(self, messages: list[Message], source: str, grouping: GroupingConfig | None) -> IngestReport:
        report = IngestReport()
        decodes: list[DecodeResult] = []
        observations: list[GcpObservation] = []
        telemetry: list[TargetTelemetry] = []
        for message in messages:
            if isinstance(message, DecodeResult):
                decodes.append(message)
            elif isinstance(message, GcpObservation):
                observations.append(message)
            elif isinstance(message, TargetTelemetry):
                telemetry.append(message)
            else:
                report.reject(f"{source}: {type(message).__name__} is not stored in the GCP store")
        with self.transaction():
            if decodes:
                self._add_decodes(decodes, source, report)
            # after the decodes: a decode of the same photo supersedes an observation message about it
            for observation in observations:
                self._add_observation(observation, source, report)
            if telemetry:
                self._add_telemetry(telemetry, source, report)
            if report.vehicles:
                report.changed = self._update(report.vehicles, grouping)
        return report

    def _add_decodes(self, messages: list[DecodeResult], source: str, report: IngestReport) -> None:
        """Store a chunk's decode results with a handful of statements: one look-up of the stored
        digests, then one executemany per kind of write."""
        latest: dict[tuple[str, str, str], tuple[DecodeResult, str, str]] = {}
        for msg in messages:
            text = msg.model_dump_json()
            digest = hashlib.blake2b(text.encode(), digest_size=16).hexdigest()
            key = (msg.observer, msg.vehicle, msg.frame)
            if key in latest:  # the same photo again inside this chunk: the last version is stored
                report.counts["decode_duplicate" if latest[key][2] == digest else "decode_updated"] += 1
                if latest[key][2] == digest:
                    continue
            latest[key] = (msg, text, digest)
        stored = {
            (r[0], r[1], r[2]): (r[3], r[4])
            for r in self.conn.execute(
                "SELECT d.observer, d.vehicle, d.frame, d.id, d.digest FROM json_each(?) AS j JOIN decode_results AS d"
                " ON d.observer = j.value ->> 0 AND d.vehicle = j.value ->> 1 AND d.frame = j.value ->> 2",
                (json.dumps(list(latest)),),
            )
        }
        # ids chosen here (the transaction holds the write lock): the observations refer to them
        next_id = int(self.conn.execute("SELECT COALESCE(MAX(id), 0) FROM decode_results").fetchone()[0]) + 1
        now = time.time()
        inserts: list[tuple] = []
        updates: list[tuple] = []
        replaced: list[tuple] = []
        votes: list[tuple] = []
        for key, (msg, text, digest) in latest.items():
            old = stored.get(key)
            if old is not None and old[1] == digest:
                report.counts["decode_duplicate"] += 1
                continue
            values = (
                digest, msg.t, msg.status, msg.sequence, _opt_bool(msg.check_ok), int(msg.accepted),
                msg.lon, msg.lat, msg.h, msg.deployment_id, text, source, now,
            )
            if old is None:
                decode_id = next_id
                next_id += 1
                inserts.append((decode_id, *key, *values))
                report.counts["decode_new"] += 1
            else:
                decode_id = old[0]
                updates.append((*values, decode_id))
                report.counts["decode_updated"] += 1
            report.vehicles.add(msg.vehicle)
            replaced.append((msg.vehicle, msg.frame, decode_id))
            row = self.observation_row(msg, decode_id, digest, source, report)
            if row is not None:
                votes.append(row)
        self.conn.executemany(
            "INSERT INTO decode_results (id, observer, vehicle, frame, digest, t, status, sequence, check_ok,"
            " accepted, lon, lat, h, deployment_id, message, source, stored_at)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            inserts,
        )
        self.conn.executemany(
            "UPDATE decode_results SET digest=?, t=?, status=?, sequence=?, check_ok=?, accepted=?, lon=?,"
            " lat=?, h=?, deployment_id=?, message=?, source=?, stored_at=? WHERE id=?",
            updates,
        )
        # the photo's previous observation: this decode's earlier version, or an observation message
        self.conn.executemany(
            "DELETE FROM observations WHERE vehicle=? AND frame=? AND (decode_id IS NULL OR decode_id=?)", replaced
        )
        self.conn.executemany(
            "INSERT INTO observations (vehicle, frame, observer, decode_id, digest, t, sequence, symbol_confidence,"
            " accepted, check_ok, quality, lon, lat, h, x_px, y_px, deployment_id, source)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 1.0, ?, ?, ?, ?, ?, ?, ?)",
            votes,
        )

    @staticmethod
    def observation_row(
        msg: DecodeResult, decode_id: int, digest: str, source: str, report: IngestReport
    ) -> tuple | None:
        """The observations row a decode result votes with, or None when it has no code and position
        (a partial reading votes with the symbols it read and no position)."""
        if msg.status == "too_few_leds" and msg.symbols is not None:
            return GcpStore._partial_row(msg, decode_id, digest, source, report)
        if msg.status != "decoded" or msg.sequence is None:
            return None
        if msg.lon is None or msg.lat is None or msg.h is None:
            report.counts["decode_without_position"] += 1
            return None
        problem = _vote_problem(msg.sequence, msg.lon, msg.lat, msg.h)
        if problem:
            report.reject(f"{source}: {msg.vehicle} {msg.frame}: {problem}; stored without a vote")
            return None
        center = msg.center_px
        confidence = msg.symbol_confidence
        hidden = [i for i, node in enumerate(msg.nodes_px) if node is None] if len(msg.nodes_px) == len(msg.sequence) else []
        if hidden:  # a hidden LED's digit was filled from the check digit: no reading of its own
            confidence = list(confidence) if confidence is not None and len(confidence) == len(msg.sequence) else (
                [1.0] * len(msg.sequence)
            )
            for i in hidden:
                confidence[i] = 0.0
        return (
            msg.vehicle, msg.frame, msg.observer, decode_id, digest, msg.t, as_read(msg),
            pydantic_core.to_json(confidence).decode() if confidence is not None else None,
            int(msg.accepted), _opt_bool(msg.check_ok), msg.lon, msg.lat, msg.h,
            center[0] if center else None, center[1] if center else None, msg.deployment_id, source,
        )

    @staticmethod
    def _partial_row(
        msg: DecodeResult, decode_id: int, digest: str, source: str, report: IngestReport
    ) -> tuple | None:
        """A partial reading's row: unread symbols stored as 0 with confidence 0 (no reading), no position."""
        symbols, confidence = msg.symbols or [], msg.symbol_confidence
        where = f"{source}: {msg.vehicle} {msg.frame}: partial reading"
        if len(symbols) != DEFAULT_CODE.n_symbols or any(s is not None and s not in (0, 1, 2, 3) for s in symbols):
            report.reject(f"{where}: symbols must be {DEFAULT_CODE.n_symbols} values 0-3 or null; stored without a vote")
            return None
        if confidence is None or len(confidence) != len(symbols):
            report.reject(f"{where}: needs one symbol confidence per symbol; stored without a vote")
            return None
        if all(s is None for s in symbols):
            return None
        report.counts["partial_readings"] += 1
        center = msg.center_px
        return (
            msg.vehicle, msg.frame, msg.observer, decode_id, digest, msg.t, "".join("0" if s is None else str(s) for s in symbols),
            pydantic_core.to_json([c if s is not None else 0.0 for s, c in zip(symbols, confidence, strict=True)]).decode(),
            int(msg.accepted), _opt_bool(msg.check_ok), None, None, None,
            center[0] if center else None, center[1] if center else None, msg.deployment_id, source,
        )

    def _add_observation(self, msg: GcpObservation, source: str, report: IngestReport) -> None:
        if msg.lon is None or msg.lat is None or msg.h is None:
            report.reject(f"{source}: observation {msg.vehicle} {msg.frame}: no position")
            return
        problem = _vote_problem(msg.sequence, msg.lon, msg.lat, msg.h)
        if problem:
            report.reject(f"{source}: observation {msg.vehicle} {msg.frame}: {problem}")
            return
        digest = _digest(msg)
        rows = self.conn.execute(
            "SELECT id, digest, decode_id FROM observations WHERE vehicle=? AND frame=?", (msg.vehicle, msg.frame)
        ).fetchall()
        if any(r[2] is not None for r in rows):
            report.counts["observation_superseded"] += 1
            return
        if rows and rows[0][1] == digest:
            report.counts["observation_duplicate"] += 1
            return
        self.conn.execute("DELETE FROM observations WHERE vehicle=? AND frame=?", (msg.vehicle, msg.frame))
        self.conn.execute(
            "INSERT INTO observations (vehicle, frame, observer, digest, t, sequence, accepted, check_ok, quality,"
            " lon, lat, h, x_px, y_px, deployment_id, source) VALUES (?, ?, '', ?, ?, ?, 1, 1, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                msg.vehicle, msg.frame, digest, msg.t, msg.sequence, msg.quality, msg.lon, msg.lat, msg.h,
                msg.x_px, msg.y_px, msg.deployment_id, source,
            ),
        )
        report.counts["observation_updated" if rows else "observation_new"] += 1
        report.vehicles.add(msg.vehicle)

    def _add_telemetry(self, messages: list[TargetTelemetry], source: str, report: IngestReport) -> None:
        before = self.conn.total_changes
        self.conn.executemany(
            "INSERT OR IGNORE INTO telemetry (vehicle, t, lon, lat, h, deployment_id, latched, shown_sequence, fix,"
            " source) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (m.vehicle, m.t, m.lon, m.lat, m.h, m.deployment_id, int(m.latched), m.shown_sequence, str(m.fix), source)
                for m in messages
            ],
        )
        new = self.conn.total_changes - before
        report.counts["telemetry_new"] += new
        report.counts["telemetry_duplicate"] += len(messages) - new
        if new:
            touched = {m.vehicle for m in messages}
            report.vehicles.update(touched)
            for vehicle in touched:
                self._extend_track(vehicle, [m for m in messages if m.vehicle == vehicle])

    def _extend_track(self, vehicle: str, stored: list[TargetTelemetry]) -> None:
        """Keep a vehicle's track current after storing these records: appended when all come after
        it (a live link's next records; INSERT OR IGNORE kept the first of equal times), else re-read later."""
        track = self._tracks.pop(vehicle, None)
        if track is None or not len(track):
            return
        first: dict[float, TargetTelemetry] = {}
        for m in stored:
            first.setdefault(m.t, m)
        later = sorted(first.values(), key=lambda m: m.t)
        if later[0].t > track.t[-1]:
            self._tracks[vehicle] = track.extended(later)

    # --- consensus --------------------------------------------------------------------------------
    def vehicles(self) -> list[str]:
        rows = self.conn.execute(
            "SELECT vehicle FROM observations UNION SELECT vehicle FROM control_points ORDER BY 1"
        ).fetchall()
        return [r[0] for r in rows]

    def update_consensus(
        self,
        vehicles: Iterable[str] | None = None,
        grouping: GroupingConfig | None = None,
    ) -> list[ControlPoint]:
        """Recompute the control points of these vehicles (all by default); returns those that changed."""
        with self.transaction():
            changed = self._update(vehicles if vehicles is not None else self.vehicles(), grouping)
        return [self.control_point(g) for g in changed]

    def _update(self, vehicles: Iterable[str], grouping: GroupingConfig | None) -> list[str]:
        config = self.consensus_config()
        changed: list[str] = []
        for vehicle in sorted(set(vehicles)):
            changed.extend(self._update_vehicle(vehicle, config, grouping or GroupingConfig()))
        return changed

    def _track(self, vehicle: str) -> TelemetryTrack:
        if vehicle in self._tracks:
            return self._tracks[vehicle]
        rows = self.conn.execute(
            "SELECT t, lon, lat, h, deployment_id, shown_sequence FROM telemetry WHERE vehicle=? ORDER BY t",
            (vehicle,),
        ).fetchall()
        arr = np.array([r[:4] for r in rows], float).reshape(-1, 4)
        track = TelemetryTrack(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], [r[4] for r in rows], [r[5] for r in rows])
        self._tracks[vehicle] = track
        return track

    def _update_vehicle(self, vehicle: str, config: ConsensusConfig, grouping: GroupingConfig) -> list[str]:
        with self.transaction():
            rows = self.conn.execute(
                # the decoder's cycle posterior and code error ride in the stored message (bus only; results.md has no field)
                "SELECT o.id, o.frame, o.t, o.sequence, o.symbol_confidence, o.accepted, o.check_ok, o.quality, o.lon,"
                " o.lat, o.h, o.deployment_id, o.digest, d.message ->> '$.cycle_posterior',"
                " d.message ->> '$.code_error', o.observer, o.x_px, o.y_px, d.message ->> '$.pose',"
                " d.message ->> '$.camera' FROM observations AS o"
                " LEFT JOIN decode_results AS d ON d.id = o.decode_id WHERE o.vehicle=? ORDER BY o.id",
                (vehicle,),
            ).fetchall()
            if not rows and not self.conn.execute("SELECT 1 FROM control_points WHERE vehicle=?", (vehicle,)).fetchone():
                return []  # telemetry only, nothing to group yet
            refs = [PhotoRef(r[0], r[2], r[11], r[8], r[9], r[10]) for r in rows]
            flights = {o: self._attitude_biases(o, config.placement) for o in {r[15] for r in rows if r[18]}}
            biases = {r[0]: _flight_bias(flights[r[15]], r[2]) for r in rows if r[15] in flights}
            track = self._track(vehicle)
            groups = assign_groups(vehicle, refs, track, grouping)
            nearest = track.nearest([r[2] for r in rows], grouping.telemetry_max_gap_s).tolist()
            members: dict[str, list[tuple]] = {}
            records: dict[str, list[int]] = {}
            for r, j in zip(rows, nearest, strict=True):
                members.setdefault(groups[r[0]].gcp_id, []).append(r)
                if j >= 0:
                    records.setdefault(groups[r[0]].gcp_id, []).append(j)
            existing = {
                g: (d, rev, inputs)
                for g, d, rev, inputs in self.conn.execute(
                    "SELECT gcp_id, digest, revision, inputs FROM control_points WHERE vehicle=?", (vehicle,)
                )
            }
            changed: list[str] = []
            now = time.time()
            settings = asdict(config)
            model = asdict(self.reading_model)
            for gcp_id, obs in members.items():
                group = groups[obs[0][0]]
                prior = track.position_of(records.get(gcp_id, []))
                inputs = hashlib.blake2b(
                    pydantic_core.to_json([group.kind, group.deployment_id, group.link_sequence, settings, model,
                                           [(r[0], r[12]) for r in obs], prior,
                                           sorted({b.deg for r in obs if (b := biases.get(r[0])) is not None})]),
                    digest_size=16,
                ).hexdigest()
                if gcp_id in existing and existing[gcp_id][2] == inputs:
                    continue
                votes = [
                    PhotoVote(
                        obs_id=r[0], frame=r[1], sequence=r[3],
                        weight=r[7] * config.photo_weight(_bool(r[5]), _bool(r[6])),
                        symbol_confidence=tuple(pydantic_core.from_json(r[4])) if r[4] else None,
                        accepted=_bool(r[5]), check_ok=_bool(r[6]), lon=r[8], lat=r[9], h=r[10], cycle_posterior=r[13],
                        code_error=r[14], view=self._view(r[0], r[12], r[18], r[19], r[16], r[17]),
                        attitude_bias=biases.get(r[0]),
                    )
                    for r in obs
                ]
                result = vote(votes, config, telemetry=prior, model=self.reading_model)
                roles = sorted(
                    [(o, 1, None) for o in result.inliers] + [(o, 0, why) for o, why in result.outliers.items()]
                )
                times = [r[2] for r in obs]
                record = (
                    vehicle, group.kind, group.deployment_id, group.link_sequence, result.sequence,
                    result.lon, result.lat, result.h, round(result.spread_m, 6), len(obs), result.n_agree,
                    int(result.confirmed), result.reason, min(times), max(times),
                )
                digest = hashlib.blake2b(json.dumps([record, roles]).encode(), digest_size=16).hexdigest()
                if gcp_id in existing and existing[gcp_id][0] == digest:
                    self.conn.execute("UPDATE control_points SET inputs=? WHERE gcp_id=?", (inputs, gcp_id))
                    continue
                revision = existing[gcp_id][1] + 1 if gcp_id in existing else 1
                self.conn.execute(
                    "INSERT INTO control_points (gcp_id, vehicle, grouping, deployment_id, link_sequence, sequence,"
                    " lon, lat, h, spread_m, n_photos, n_agree, confirmed, reason, t_first, t_last, digest, revision,"
                    " updated_at, inputs) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
                    " ON CONFLICT (gcp_id) DO UPDATE SET vehicle=excluded.vehicle, grouping=excluded.grouping,"
                    " deployment_id=excluded.deployment_id, link_sequence=excluded.link_sequence,"
                    " sequence=excluded.sequence, lon=excluded.lon, lat=excluded.lat, h=excluded.h,"
                    " spread_m=excluded.spread_m, n_photos=excluded.n_photos, n_agree=excluded.n_agree,"
                    " confirmed=excluded.confirmed, reason=excluded.reason, t_first=excluded.t_first,"
                    " t_last=excluded.t_last, digest=excluded.digest, revision=excluded.revision,"
                    " updated_at=excluded.updated_at, inputs=excluded.inputs",
                    (gcp_id, *record, digest, revision, now, inputs),
                )
                self.conn.executemany(
                    "UPDATE observations SET gcp_id=?, inlier=?, outlier_reason=? WHERE id=?",
                    [(gcp_id, inlier, why, obs_id) for obs_id, inlier, why in roles],
                )
                changed.append(gcp_id)
            gone = [g for g in existing if g not in members]
            self.conn.executemany("DELETE FROM control_points WHERE gcp_id=?", [(g,) for g in gone])
        return changed

    def _view(
        self, key: int, digest: str, pose: str | None, camera: str | None, x_px: float | None, y_px: float | None
    ) -> View | None:
        """A stored photo's view of the array (its decode message's observer pose and camera, the array centre)."""
        if (key, digest) not in self._views:
            view = None
            if pose and camera and x_px is not None and y_px is not None:
                view = View.of(CameraPose.model_validate_json(pose), CameraIntrinsics.model_validate_json(camera), (x_px, y_px))
            self._views[(key, digest)] = view
        return self._views[(key, digest)]

    def _attitude_biases(self, observer: str, config: PlacementConfig) -> list[tuple[float, AttitudeBias]]:
        """The observer's attitude bias in each of its flights (``placement.fit_attitude_bias`` on its decoder-accepted
        photos; a flight ends where no photo came for ``PlacementConfig.flight_gap_s``), refitted when they change."""
        rows = self.conn.execute(
            "SELECT id, digest, t, sequence, lon, lat, h, message ->> '$.pose', message ->> '$.camera',"
            " message ->> '$.center_px[0]', message ->> '$.center_px[1]' FROM decode_results"
            " WHERE observer=? AND accepted=1 AND sequence IS NOT NULL AND lon IS NOT NULL AND lat IS NOT NULL"
            " AND h IS NOT NULL ORDER BY t, id",
            (observer,),
        ).fetchall()
        key = frozenset((r[0], "decode:" + r[1]) for r in rows)
        cached = self._biases.get((observer, config))
        if cached is not None and cached[0] == key:
            return cached[1]
        flights: list[list[tuple]] = []
        for r in rows:
            if not flights or r[2] - flights[-1][-1][2] > config.flight_gap_s:
                flights.append([])
            flights[-1].append(r)
        biases = [
            (
                flight[0][2],
                fit_attitude_bias(
                    [
                        (view, r[3], (r[4], r[5], r[6]))
                        for r in flight
                        if (view := self._view(r[0], "decode:" + r[1], r[7], r[8], r[9], r[10])) is not None
                    ],
                    config,
                ),
            )
            for flight in flights
        ]
        self._biases[(observer, config)] = (key, biases)
        return biases

    # --- queries ----------------------------------------------------------------------------------
    def control_point_rows(self, confirmed_only: bool = False) -> list[ControlPointRow]:
        sql = (
            "SELECT gcp_id, vehicle, grouping, deployment_id, sequence, lon, lat, h, spread_m, n_photos, n_agree,"
            " confirmed, reason, link_sequence, revision FROM control_points"
        )
        if confirmed_only:
            sql += " WHERE confirmed=1"
        rows = self.conn.execute(sql + " ORDER BY vehicle, t_first, gcp_id").fetchall()
        return [ControlPointRow(*r[:11], bool(r[11]), *r[12:]) for r in rows]

    def control_point(self, gcp_id: str) -> ControlPoint:
        row = self.conn.execute(
            "SELECT gcp_id, vehicle, deployment_id, sequence, lon, lat, h, spread_m, n_photos, n_agree, confirmed,"
            " reason FROM control_points WHERE gcp_id=?",
            (gcp_id,),
        ).fetchone()
        if row is None:
            raise StoreError(f"{self.path}: no control point {gcp_id!r}")
        inliers: list[GcpObservation] = []
        outliers: list[GcpObservation] = []
        for o in self.conn.execute(
            "SELECT vehicle, frame, t, sequence, lon, lat, h, x_px, y_px, quality, deployment_id, inlier,"
            " outlier_reason, observer FROM observations WHERE gcp_id=? ORDER BY t, frame",
            (gcp_id,),
        ):
            obs = GcpObservation(
                gcp_id=gcp_id, deployment_id=o[10], vehicle=o[0], frame=o[1], t=o[2], sequence=o[3],
                lon=o[4], lat=o[5], h=o[6], x_px=o[7], y_px=o[8], quality=o[9], observer=o[13],
                outlier_reason=o[12],
            )
            (inliers if o[11] else outliers).append(obs)
        return ControlPoint(
            gcp_id=row[0], vehicle=row[1], deployment_id=row[2], sequence=row[3] or "", lon=row[4], lat=row[5],
            h=row[6], spread_m=row[7], n_photos=row[8], n_agree=row[9], confirmed=bool(row[10]), reason=row[11],
            observations=inliers, outliers=outliers,
        )

    def control_points(self, confirmed_only: bool = True) -> list[ControlPoint]:
        return [self.control_point(r.gcp_id) for r in self.control_point_rows(confirmed_only)]

    def counts(self) -> dict[str, int]:
        out = {}
        for table in ("decode_results", "observations", "telemetry", "control_points"):
            out[table] = int(self.conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
        out["confirmed"] = int(self.conn.execute("SELECT COUNT(*) FROM control_points WHERE confirmed=1").fetchone()[0])
        return out

    def check(self) -> list[str]:
        """Problems found by SQLite's integrity check and the store's own invariants (empty: all well)."""
        problems = [r[0] for r in self.conn.execute("PRAGMA integrity_check") if r[0] != "ok"]
        problems += [f"foreign key: {r}" for r in self.conn.execute("PRAGMA foreign_key_check")]
        for gcp_id, n_photos, n_agree, confirmed, members, agreeing in self.conn.execute(
            "SELECT c.gcp_id, c.n_photos, c.n_agree, c.confirmed, COUNT(o.id), COALESCE(SUM(o.inlier), 0)"
            " FROM control_points c LEFT JOIN observations o ON o.gcp_id = c.gcp_id GROUP BY c.gcp_id"
        ):
            if members != n_photos or agreeing != n_agree:
                problems.append(
                    f"control point {gcp_id}: says {n_photos} photos / {n_agree} agreeing, holds {members} / {agreeing}"
                )
            if confirmed and n_agree < 1:
                problems.append(f"control point {gcp_id}: confirmed without an agreeing photo")
        return problems


def _flight_bias(flights: list[tuple[float, AttitudeBias]], t: float) -> AttitudeBias | None:
    """The attitude bias of the observer's flight a photo taken at ``t`` belongs to (the last that began by then)."""
    start = bisect.bisect_right([t0 for t0, _ in flights], t) - 1
    return flights[max(start, 0)][1] if flights else None


def _bool(v: int | None) -> bool | None:
    return None if v is None else bool(v)
