"""GCP store: idempotent ingestion, consensus against single photos, exports read back by
parsers written to each format's documentation (ODM's also reads ODM's own sample file)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import random
import re
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from pyproj import CRS, Transformer
from typer.testing import CliRunner

from lmuav.datasets import write_jsonl
from lmuav.geometry import enu_to_geodetic, rotation_cam_from_enu
from schemas.messages import DecodeResult, GcpObservation, TargetTelemetry
from schemas.optical_code import encode_position
from services.gcp_store import exports
from services.gcp_store.consensus import ConsensusConfig, PhotoVote, vote
from services.gcp_store.evaluate import ErrorModel, evaluate, inject_errors, synthetic_flight
from services.gcp_store.store import GcpStore, IngestReport, StoreError

COPR = "data/aerial/copr"


# --- a parser written to ODM's documented grammar ------------------------------------------------
def parse_odm(text: str) -> tuple[CRS, list[dict]]:
    """gcp_list.txt: a projection line (PROJ string, EPSG:code or 'WGS84 UTM <zone>[N|S]'), then lines of
    ``geo_x geo_y geo_z im_x im_y image_name [gcp_name] [extras...]`` separated by tabs or spaces."""
    lines = text.splitlines()
    header = lines[0].strip()
    if header.startswith("+proj="):
        crs = CRS.from_proj4(header)
    elif m := re.fullmatch(r"EPSG:(\d+)", header):
        crs = CRS.from_epsg(int(m.group(1)))
    elif m := re.fullmatch(r"WGS84 UTM (\d{1,2})([NS])", header):
        crs = CRS.from_epsg((32600 if m.group(2) == "N" else 32700) + int(m.group(1)))
    else:
        raise ValueError(f"line 1: {header!r} is no projection ODM reads")
    rows = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.split()
        if len(f) < 6:
            raise ValueError(f"line {lineno}: {len(f)} fields, at least 6 expected")
        rows.append(
            {
                "x": float(f[0]), "y": float(f[1]), "z": float(f[2]) if f[2].lower() != "nan" else math.nan,
                "im_x": float(f[3]), "im_y": float(f[4]), "image": f[5], "name": f[6] if len(f) > 6 else None,
            }
        )
    return crs, rows


def test_odm_parser_reads_the_real_file(shared_dir: Path) -> None:
    crs, rows = parse_odm((shared_dir / COPR / "gcp_list.txt").read_text())
    assert crs.to_epsg() == 32611 or crs.utm_zone == "11N"
    assert len(rows) == 27 and all(r["name"] and r["image"].endswith(".jpg") for r in rows)
    # the same targets in WGS84 (lon, lat order): every UTM point is one of them within a centimetre
    # (the two files number the targets differently, so positions are compared, not names)
    tf = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    wgs = [ln.split() for ln in (shared_dir / COPR / "gcp_list_noimg.txt").read_text().splitlines()[1:] if ln.strip()]
    utm = [tf.transform(float(w[1]), float(w[2])) for w in wgs]
    for r in rows:
        assert min(math.hypot(u[0] - r["x"], u[1] - r["y"]) for u in utm) < 0.01


def _cp_at(lon: float, lat: float, h: float, gcp_id: str = "p1", n: int = 3):
    from schemas.messages import ControlPoint

    seq = encode_position(lon, lat, h)
    obs = [
        GcpObservation(gcp_id=gcp_id, vehicle="v", frame=f"frames/{gcp_id}_{i}.jpg", t=i, sequence=seq, lon=lon,
                       lat=lat, h=h, x_px=100.25 + i, y_px=200.5 + i)
        for i in range(n)
    ]
    return ControlPoint(gcp_id=gcp_id, vehicle="v", sequence=seq, lon=lon, lat=lat, h=h, n_photos=n, n_agree=n,
                        confirmed=True, observations=obs)


def test_odm_export_matches_the_real_file_and_parses_back(shared_dir: Path) -> None:
    wgs = [ln.split() for ln in (shared_dir / COPR / "gcp_list_noimg.txt").read_text().splitlines()[1:] if ln.strip()]
    points = [_cp_at(float(w[1]), float(w[2]), 12.5, gcp_id=w[0]) for w in wgs]
    proj = exports.utm_for(points)
    text = exports.odm(points, proj)
    real_header = (shared_dir / COPR / "gcp_list.txt").read_text().splitlines()[0].strip()
    assert text.splitlines()[0] == real_header
    crs, rows = parse_odm(text)
    assert len(rows) == 3 * len(points)
    real = {(r["x"], r["y"]) for r in parse_odm((shared_dir / COPR / "gcp_list.txt").read_text())[1]}
    back = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    for r in rows:
        cp = next(p for p in points if p.gcp_id == r["name"])
        lon, lat = back.transform(r["x"], r["y"])
        assert abs(lon - cp.lon) < 1e-8 and abs(lat - cp.lat) < 1e-8 and r["z"] == 12.5
        assert r["image"] in {Path(o.frame).name for o in cp.observations}
        assert min(math.hypot(x - r["x"], y - r["y"]) for x, y in real) < 0.01
    assert rows[0]["im_x"] == 100.25 and rows[0]["im_y"] == 200.5  # OpenCV pixels, as OpenSfM reads them


def test_odm_southern_zone_and_named_epsg() -> None:
    cp = _cp_at(151.2093, -33.8688, 40.0)
    assert exports.utm_for([cp]).header == "+proj=utm +zone=56 +south +ellps=WGS84 +datum=WGS84 +units=m +no_defs"
    crs, rows = parse_odm(exports.odm([cp], exports.named_crs("EPSG:4326")))
    assert crs.to_epsg() == 4326 and rows[0]["x"] == pytest.approx(151.2093) and rows[0]["y"] == pytest.approx(-33.8688)
    with pytest.raises(exports.ExportError, match="--crs 'EPSG:99999999'"):
        exports.named_crs("EPSG:99999999")


def test_metashape_pix4d_geojson_axis_order_and_pixels() -> None:
    cp = _cp_at(114.35, 30.52, 55.0)
    proj = exports.named_crs("EPSG:4326")
    markers, projections = exports.metashape([cp], proj, 0.02)
    rows = [r for r in csv.reader(io.StringIO(markers)) if r and not r[0].startswith("#")]
    assert rows[0] == ["label", "x", "y", "z", "accuracy"]
    assert float(rows[1][1]) == pytest.approx(114.35) and float(rows[1][2]) == pytest.approx(30.52)
    prow = [r for r in csv.reader(io.StringIO(projections)) if r and not r[0].startswith("#")]
    assert prow[1][:2] == ["p1_0.jpg", "p1"] and float(prow[1][2]) == pytest.approx(100.75)
    gcps, marks = exports.pix4d([cp], proj, 0.02, 1.0)
    g = next(csv.reader(io.StringIO(gcps)))
    assert len(g) == 6 and float(g[1]) == pytest.approx(30.52) and float(g[2]) == pytest.approx(114.35)  # lat, lon
    g_utm = next(csv.reader(io.StringIO(exports.pix4d([cp], exports.utm_for([cp]), 0.02, 1.0)[0])))
    assert float(g_utm[1]) < 1e6 < float(g_utm[2])  # easting, northing
    m = next(csv.reader(io.StringIO(marks)))
    assert m[:2] == ["p1_0.jpg", "p1"] and float(m[3]) == pytest.approx(201.0) and len(m) == 5
    gj = json.loads(exports.geojson([cp]))
    assert gj["features"][0]["geometry"]["coordinates"] == [114.35, 30.52, 55.0]


# --- store ------------------------------------------------------------------------------------
def _flight(seed: int, model: ErrorModel, n_points: int = 23, photos: int = 8):
    rng = random.Random(seed)
    truth, times, telemetry = synthetic_flight(rng, n_points=n_points, photos_per_point=photos)
    return truth, times, telemetry, inject_errors(truth, times, model, rng)


def test_ingestion_is_idempotent(tmp_path: Path) -> None:
    truth, times, telemetry, decodes = _flight(1, ErrorModel(), n_points=4)
    with GcpStore(tmp_path / "g.sqlite") as store:
        first = store.ingest(telemetry + decodes, "a")
        snapshot = store.counts(), [r for r in store.control_point_rows()]
        again = store.ingest(decodes + telemetry + decodes, "b")
        assert first.counts["decode_new"] == len(decodes) and again.counts["decode_new"] == 0
        assert again.counts["decode_duplicate"] == 2 * len(decodes) and again.changed == []
        assert (store.counts(), store.control_point_rows()) == snapshot
        # a corrected decode of the same photo replaces it, and is stored once
        d = next(d for d in decodes if d.status == "decoded")
        fixed = d.model_copy(update={"accepted": not d.accepted})
        assert store.ingest([fixed, fixed], "c").counts["decode_updated"] == 1
        assert store.counts()["decode_results"] == snapshot[0]["decode_results"]
        # an observation message about a photo already decoded does not vote twice
        obs = GcpObservation(gcp_id="x", vehicle=d.vehicle, frame=d.frame, t=d.t, sequence=d.sequence,
                             lon=d.lon, lat=d.lat, h=d.h, x_px=1, y_px=2)
        assert store.ingest([obs], "d").counts["observation_superseded"] == 1
        assert store.check() == []


def test_bad_messages_are_reported_and_nothing_is_lost(tmp_path: Path) -> None:
    with GcpStore(tmp_path / "g.sqlite") as store:
        bad = DecodeResult(frame="f1", vehicle="v", status="decoded", sequence="0123", lon=1, lat=2, h=3, t=1)
        good = DecodeResult(frame="f2", vehicle="v", status="too_few_leds", t=2)
        report = store.ingest([bad, good], "test")
        assert report.counts["rejected"] == 1 and "f1" in report.problems[0] and "19 expected" in report.problems[0]
        assert store.counts()["decode_results"] == 2 and store.counts()["observations"] == 0


def test_a_decode_with_a_nan_or_impossible_position_is_rejected_not_a_crash(tmp_path: Path) -> None:
    seq = encode_position(113.9065789, 29.7940173, 158.57)
    good = [DecodeResult(frame=f"g{i}", vehicle="v", status="decoded", sequence=seq, check_ok=True, accepted=True,
                         lon=113.9065789, lat=29.7940173, h=158.57, t=i, center_px=(10, 10)) for i in range(3)]
    bad = [
        DecodeResult(frame="nan", vehicle="v", status="decoded", sequence=seq, check_ok=True, lon=math.nan, lat=2, h=3),
        DecodeResult(frame="inf", vehicle="v", status="decoded", sequence=seq, check_ok=True, lon=1, lat=2, h=math.inf),
        DecodeResult(frame="far", vehicle="v", status="decoded", sequence=seq, check_ok=True, lon=500, lat=2, h=3),
    ]
    with GcpStore(tmp_path / "g.sqlite") as store:
        report = store.ingest([bad[0], *good, *bad[1:]], "test")
        assert report.counts["rejected"] == 3
        assert [p.split(": ")[1] for p in report.problems] == ["v nan", "v inf", "v far"]
        assert store.counts()["decode_results"] == 6 and store.counts()["observations"] == 3
        obs = GcpObservation(gcp_id="x", vehicle="v", frame="o1", sequence=seq, t=9, lon=math.nan, lat=2, h=3)
        assert store.ingest([obs], "test").counts["rejected"] == 1


def test_another_programs_sqlite_database_is_refused_and_left_alone(tmp_path: Path) -> None:
    path = tmp_path / "other.sqlite"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE photos (name TEXT)")
    with pytest.raises(StoreError, match="an SQLite database of something else \\(tables photos\\)"):
        GcpStore(path)
    with sqlite3.connect(path) as conn:
        assert [r[0] for r in conn.execute("SELECT name FROM sqlite_master")] == ["photos"]


def test_schema_versions_and_migration(tmp_path: Path) -> None:
    from services.gcp_store.store import MIGRATIONS

    path = tmp_path / "g.sqlite"
    truth, _, telemetry, decodes = _flight(6, ErrorModel(p_symbol=0.0), n_points=2, photos=4)
    with GcpStore(path, migrations=MIGRATIONS[:1]) as old:  # a store written by the first release
        assert old.schema_version == 1
        old.conn.execute("PRAGMA foreign_keys=OFF")
        with old.transaction():  # the v1 consensus writer predates the inputs column: store rows by hand
            old._add_telemetry(telemetry, "v1", IngestReport())
            old._add_decodes(decodes, "v1", IngestReport())
    with sqlite3.connect(path) as conn:
        v1_observations = conn.execute("SELECT * FROM observations ORDER BY id").fetchall()
    with GcpStore(path) as store:
        assert store.schema_version == MIGRATIONS[-1][0] == 4
        assert store.counts()["decode_results"] == len(decodes)
        # v4 rebuilt the observations table (positions may be null) with every row as it was
        assert store.conn.execute("SELECT * FROM observations ORDER BY id").fetchall() == v1_observations
        store.update_consensus()
        assert evaluate(store, truth).confirmed_right == 2 and store.check() == []
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    later = (*MIGRATIONS, (5, "ALTER TABLE control_points ADD COLUMN note TEXT"))
    with GcpStore(path, migrations=later) as store:
        assert store.schema_version == 5
        store.conn.execute("SELECT note FROM control_points").fetchall()
    with pytest.raises(StoreError, match="schema version 5 was written by a newer lmuav"):
        GcpStore(path)
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 100)
    with pytest.raises(StoreError, match="junk.sqlite: not a usable GCP store"):
        GcpStore(junk)


def test_vote_outvotes_symbol_errors_and_flags_outliers() -> None:
    seq = encode_position(114.35, 30.52, 70.0)
    wrong = str((int(seq[3]) + 1) % 4)
    bad = seq[:3] + wrong + seq[4:]
    worse = "".join(str((int(c) + 1) % 4) for c in seq)
    photos = [PhotoVote(i, f"f{i}", seq, 1.0, accepted=True, lon=114.35, lat=30.52, h=70.0) for i in range(3)]
    photos += [PhotoVote(3, "f3", bad, 0.5, lon=114.35, lat=30.52, h=70.0), PhotoVote(4, "f4", worse, 1.0)]
    result = vote(photos, ConsensusConfig(min_agree=3))
    assert result.confirmed and result.sequence == seq and result.n_agree == 4
    assert set(result.outliers) == {4} and "19 symbols differ" in result.outliers[4]
    assert not vote(photos[:2], ConsensusConfig(min_agree=3)).confirmed
    unverified = [PhotoVote(p.obs_id, p.frame, p.sequence, p.weight, lon=p.lon, lat=p.lat, h=p.h) for p in photos]
    blind = vote(unverified, ConsensusConfig(min_agree=3)).reason or ""
    assert blind.startswith(
        "0 agreeing photo(s) accepted by the decoder, 1 needed (and no telemetry to check the position); joint posterior:"
    )
    # telemetry places the code, but photo 4's contrary reading leaves too thin a vote to go without the decoder ...
    at = (114.35, 30.52, 72.0)
    once = ConsensusConfig(min_agree=3, revote_without_outliers=False, max_posterior_error=0)  # the rules alone
    assert "or every symbol at 0.75 of its vote: symbol 3 has 0.67" in (vote(unverified, once, telemetry=at).reason or "")
    # ... unless the vote is taken again without it, where its readings are its own (photo 4 shares photo 3's
    # symbol 3): the agreeing photos carry 3.5 of the 4.5 weight
    far = PhotoVote(4, "f4", "".join(str((int(c) + 2) % 4) for c in seq), 1.0)
    revoted = vote([*unverified[:4], far], ConsensusConfig(min_agree=3), telemetry=at)
    assert revoted.confirmed and "left out of the re-vote" in revoted.outliers[4]
    rules = ConsensusConfig(min_agree=3, max_posterior_error=0)  # the joint posterior finds photo 4 garbage
    assert not vote(unverified, rules, telemetry=at).confirmed
    assert vote(unverified, ConsensusConfig(min_agree=3), telemetry=at).confirmed
    # two photos that share their readings stay in the vote
    twice = vote([*unverified[:4], far, dataclasses.replace(far, obs_id=6)], rules, telemetry=at)
    assert not twice.confirmed and "re-vote" not in twice.outliers[4] + twice.outliers[6]
    # a lone outlier too heavy to leave out: the agreeing photos carry 3.5 of 5.5
    heavy = vote([*unverified[:4], dataclasses.replace(far, weight=2.0)], rules, telemetry=at)
    assert heavy.reason == "agreeing photos carry 0.64 of the weight"
    assert vote(unverified[:4], ConsensusConfig(min_agree=3), telemetry=(114.35, 30.52, 72.0)).confirmed
    # two photos showing the same code in another code cycle: outvoted by position
    far = [PhotoVote(5 + i, "g", seq, 0.6, accepted=True, lon=114.3501, lat=30.52, h=70.0) for i in range(2)]
    result = vote(photos[:3] + far, ConsensusConfig(min_agree=3))
    assert result.confirmed and result.lon == 114.35 and set(result.outliers) == {5, 6}


def test_vote_counts_only_symbols_a_photo_read_and_checks_the_telemetry() -> None:
    lon, lat, h = 114.35, 30.52, 70.0
    seq = encode_position(lon, lat, h)
    conf = tuple(0.0 if i == 7 else 0.9 for i in range(19))  # a partial decode: symbol 7 not read
    partial = [PhotoVote(i, f"f{i}", seq, 0.5, conf, lon=lon, lat=lat, h=h) for i in range(2)]
    full = PhotoVote(9, "f9", seq, 0.5, lon=lon, lat=lat, h=h)
    config = ConsensusConfig(max_posterior_error=0)  # the rules alone: the joint posterior confirms the code below
    assert vote(partial, config).reason == "symbol 7: no photo reads the value its check digit implies"
    # read once: the check digit pins symbol 7, but then it cannot also verify the vote for want of an accepted photo
    once = vote([*partial, full], config, telemetry=(lon, lat, h))
    assert not once.confirmed and "symbol 7 was set by the check digit, which then checks nothing" in (once.reason or "")
    # no accepted photo: the check digit verifies every symbol read twice, and telemetry places it
    near = vote([*partial, full, full.__class__(10, "f10", seq, 0.5, lon=lon, lat=lat, h=h)], config,
                telemetry=(lon + 3e-5, lat, h - 4.0))
    assert near.confirmed and near.sequence == seq
    # the code's position 41 m below where the link says the vehicle hovered: a wrong high digit
    accepted = [PhotoVote(i, f"a{i}", seq, 1.0, accepted=True, lon=lon, lat=lat, h=h) for i in range(2)]
    far = vote(accepted, config, telemetry=(lon, lat, h + 41.0))
    assert not far.confirmed and "the telemetry's" in (far.reason or "") and "41.0 m below" in (far.reason or "")
    assert vote(accepted, config, telemetry=(lon, lat, h + 5.0)).confirmed


def test_a_photo_agrees_despite_symbols_it_doubted_itself() -> None:
    lon, lat, h = 114.35, 30.52, 70.0
    seq = encode_position(lon, lat, h)
    off = "".join(str((int(c) + 1) % 4) if i in (4, 9, 13) else c for i, c in enumerate(seq))
    right = [PhotoVote(i, f"r{i}", seq, 1.0, accepted=True, lon=lon, lat=lat, h=h) for i in range(2)]
    doubted = tuple(0.5 if i in (4, 9, 13) else 0.95 for i in range(19))
    unsure = PhotoVote(7, "u", off, 0.2, doubted, lon=lon, lat=lat, h=h)
    sure = PhotoVote(8, "s", off, 0.2, tuple(0.9 if i == 9 else c for i, c in enumerate(doubted)), lon=lon, lat=lat, h=h)
    result = vote([*right, unsure, sure], ConsensusConfig())
    assert result.confirmed and result.sequence == seq and set(result.inliers) == {0, 1, 7}
    assert result.outliers == {8: "3 symbols differ (at 4,9,13)"}


def test_an_accepted_photo_settles_the_symbols_a_photo_that_failed_its_check_doubted() -> None:
    """One accepted photo and one that failed its check digit, as a results.jsonl line gives them (no symbol
    confidences): the failed photo doubts all its symbols, agrees at three differences, and the accepted photo's
    verified reading settles the contested symbols. Two dissenters, or a dissenter whose check digit passed, do not
    give way."""
    lon, lat, h = 114.35, 30.52, 70.0
    seq = encode_position(lon, lat, h)
    off = "".join(str((int(c) + 1) % 4) if i in (4, 9, 13) else c for i, c in enumerate(seq))
    accepted = PhotoVote(0, "a", seq, 1.0, accepted=True, check_ok=True, lon=lon, lat=lat, h=h)
    failed = PhotoVote(1, "f", off, 0.2, check_ok=False, lon=lon, lat=lat, h=h)
    result = vote([accepted, failed], ConsensusConfig(), telemetry=(lon, lat, h))
    assert result.confirmed and result.sequence == seq and set(result.inliers) == {0, 1}
    rules_only = ConsensusConfig(accepted_settles_doubt=False, max_posterior_error=0)  # the joint posterior confirms it
    assert not vote([accepted, failed], rules_only, telemetry=(lon, lat, h)).confirmed
    twice = vote([accepted, failed, PhotoVote(2, "g", off, 0.2, check_ok=False, lon=lon, lat=lat, h=h)], ConsensusConfig())
    assert not twice.confirmed and "undecided" in (twice.reason or "")
    passed = PhotoVote(1, "p", off, 0.5, check_ok=True, lon=lon, lat=lat, h=h)
    assert not vote([accepted, passed], rules_only, telemetry=(lon, lat, h)).confirmed


def test_a_hidden_leds_filled_digit_is_no_reading(tmp_path: Path) -> None:
    lon, lat, h = 114.35, 30.52, 70.0
    seq = encode_position(lon, lat, h)
    nodes = [None if i == 5 else (100.0 + i, 200.0) for i in range(19)]
    d = DecodeResult(frame="f", vehicle="v", status="decoded", sequence=seq, check_ok=None, nodes_px=nodes,
                     lon=lon, lat=lat, h=h, t=1.0, symbol_confidence=[0.9] * 19)
    with GcpStore(tmp_path / "g.sqlite") as store:
        store.ingest([d, d.model_copy(update={"frame": "g", "symbol_confidence": None})], "test")
        stored = [json.loads(r[0]) for r in store.conn.execute("SELECT symbol_confidence FROM observations ORDER BY frame")]
    assert stored[0][5] == 0.0 and stored[0][4] == 0.9
    assert stored[1][5] == 0.0 and stored[1][4] == 1.0
    # confidences that are not numbers count as no reading, in the store as in the vote
    odd = [math.nan, math.inf, -1.0] + [0.9] * 16
    with GcpStore(tmp_path / "odd.sqlite") as store:
        store.ingest([d.model_copy(update={"frame": f"o{i}", "nodes_px": [], "symbol_confidence": odd, "accepted": True,
                                           "check_ok": True}) for i in range(2)], "test")
        (row,) = store.control_point_rows()
    assert row.n_photos == 2 and not row.confirmed and "symbol 0" in (row.reason or "")


def test_a_chunk_with_repeats_and_another_writers_telemetry(tmp_path: Path) -> None:
    """Decodes stored in bulk count duplicates and corrections inside one chunk; a track kept by one
    connection is re-read once another connection stored telemetry."""
    truth, _, telemetry, decodes = _flight(5, ErrorModel(p_symbol=0.0, p_confusion=0.0), n_points=3, photos=4)
    d = next(d for d in decodes if d.status == "decoded")
    fixed = d.model_copy(update={"accepted": not d.accepted})
    path = tmp_path / "g.sqlite"
    with GcpStore(path) as store, GcpStore(path) as other:
        report = store.ingest([d, d, fixed, *(o for o in decodes if o is not d)], "a")
        assert report.counts["decode_new"] == len(decodes)
        assert report.counts["decode_duplicate"] == 1 and report.counts["decode_updated"] == 1
        stored = store.conn.execute("SELECT accepted FROM decode_results WHERE frame=?", (d.frame,)).fetchall()
        assert stored == [(int(fixed.accepted),)]
        assert {r.grouping for r in store.control_point_rows()} == {"cluster"}  # no telemetry yet
        other.ingest(telemetry, "b")
        store.update_consensus()
        assert "hover" in {r.grouping for r in store.control_point_rows()}
        assert evaluate(store, truth).confirmed_right == 3 and store.check() == []
        regrouped = [(r.gcp_id, r.n_photos, r.sequence) for r in store.control_point_rows()]
    with GcpStore(tmp_path / "at_once.sqlite") as at_once:
        at_once.ingest([*telemetry, *decodes], "a")
        assert [(r.gcp_id, r.n_photos, r.sequence) for r in at_once.control_point_rows()] == regrouped


def test_live_ticks_give_the_control_points_of_one_batch(tmp_path: Path) -> None:
    """Telemetry and decodes arriving a few at a time, as the service stores them (the kept track grows with
    each tick; a late record re-reads it), end with the control points of one batch ingest."""
    truth, _, telemetry, decodes = _flight(8, ErrorModel(p_symbol=0.02), n_points=4, photos=4)
    stream = sorted(telemetry + decodes, key=lambda m: m.t)
    late = stream.pop(len(stream) // 2)  # one record arrives out of order, at the end
    with GcpStore(tmp_path / "live.sqlite") as live:
        for i in range(0, len(stream), 7):
            live.ingest(stream[i:i + 7], "bus")
        live.ingest([late], "bus")
        ticks = [(r.gcp_id, r.grouping, r.n_photos, r.sequence, r.confirmed) for r in live.control_point_rows()]
        assert live.check() == []
    with GcpStore(tmp_path / "batch.sqlite") as batch:
        batch.ingest(telemetry + decodes, "file")
        assert [(r.gcp_id, r.grouping, r.n_photos, r.sequence, r.confirmed) for r in batch.control_point_rows()] == ticks
        assert evaluate(batch, truth).confirmed_right >= 3


def test_consensus_beats_single_photos_on_a_simulated_flight(tmp_path: Path) -> None:
    """Seeds 1-3 (tests); the reported figures use seeds >= 1000 (benchmarks/bench_gcp.py)."""
    totals = {"right": 0, "wrong": 0, "n": 0, "single_wrong": 0}
    for seed in (1, 2, 3):
        truth, _, telemetry, decodes = _flight(seed, ErrorModel(p_symbol=0.03, p_confusion=0.1))
        with GcpStore(tmp_path / f"s{seed}.sqlite") as store:
            store.ingest(telemetry + decodes, "sim")
            ev = evaluate(store, truth)
        totals["right"] += ev.confirmed_right
        totals["wrong"] += ev.confirmed_wrong
        totals["n"] += ev.truth_points
        totals["single_wrong"] += ev.single_wrong
    assert totals["wrong"] == 0
    assert totals["right"] >= 0.9 * totals["n"]
    assert totals["single_wrong"] > 0  # single photos do go wrong at this error rate


def test_deployment_ids_and_latched_code_group_photos(tmp_path: Path) -> None:
    """Telemetry with deployment ids (the live path) groups photos; a changed latched code splits a deployment."""
    lon, lat = 114.35, 30.52
    seq_a, seq_b = encode_position(lon, lat, 70.0), encode_position(lon, lat, 75.0)
    tel = [
        TargetTelemetry(vehicle="v", t=100 + 0.2 * i, lon=lon, lat=lat, h=70, deployment_id="d7", latched=True,
                        shown_sequence=seq_a if i < 25 else seq_b)
        for i in range(50)
    ]
    decs = [
        DecodeResult(frame=f"f{i}", vehicle="v", status="decoded", sequence=seq_a if i < 4 else seq_b, check_ok=True,
                     accepted=True, lon=lon, lat=lat, h=70.0 if i < 4 else 75.0, t=100.5 + i, center_px=(5, 6))
        for i in range(8)
    ]
    with GcpStore(tmp_path / "g.sqlite") as store:
        store.ingest(tel + decs, "live")
        rows = {r.gcp_id: r for r in store.control_point_rows()}
    assert set(rows) == {"v_d7_1", "v_d7_2"}
    assert rows["v_d7_1"].sequence == seq_a and rows["v_d7_2"].sequence == seq_b
    assert all(r.confirmed and r.grouping == "deployment" and r.deployment_id == "d7" for r in rows.values())


# --- CLI ------------------------------------------------------------------------------------------
def _dataset(tmp_path: Path, seed: int) -> tuple[Path, list]:
    truth, times, telemetry, decodes = _flight(seed, ErrorModel(p_symbol=0.02), n_points=5, photos=6)
    root = tmp_path / "flight"
    root.mkdir()
    cam = {"model": "opencv", "width": 4000, "height": 3000, "fx": 2900, "fy": 2900, "cx": 2000, "cy": 1500,
           "dist": [0, 0, 0, 0, 0]}
    (root / "dataset.json").write_text(json.dumps({"kind": "lmuav-flight", "version": 1, "camera": cam}))
    # each photo taken looking straight down from 100 m, from where its control point appears at its decode's centre
    centre = {d.frame: d.center_px for d in decodes if d.center_px is not None}
    down = rotation_cam_from_enu(0.0, -90.0, 0.0)
    poses = {}
    for r in truth:
        if r.lon is not None and r.frame in centre:
            ray = down.T @ np.array([(centre[r.frame][0] - 2000) / 2900, (centre[r.frame][1] - 1500) / 2900, 1.0])
            lon, lat, h = enu_to_geodetic(100.0 * ray / ray[2], r.lon, r.lat, r.h)  # up 100 m, back along the ray
            poses[r.frame] = {"lon": float(lon), "lat": float(lat), "h": float(h), "yaw": 0.0, "pitch": -90.0, "roll": 0.0}
    far = {"lon": 114.35, "lat": 30.52, "h": 200.0, "yaw": 0.0, "pitch": -90.0, "roll": 0.0}
    write_jsonl(root / "frames.jsonl", [{"frame": f, "t": t, "camera": poses.get(f, far)} for f, t in times.items()])
    write_jsonl(root / "telemetry.jsonl", [{"t": m.t, "vehicle": m.vehicle, "lon": m.lon, "lat": m.lat, "h": m.h,
                                            "yaw": None} for m in telemetry])
    write_jsonl(root / "truth.jsonl", truth)
    lines = [d.result_line() for d in decodes]
    with (root / "results.jsonl").open("w") as fh:
        for line in lines:
            fh.write(json.dumps(line) + "\n")
        fh.write("{not json\n")
    return root, truth


def test_cli_ingest_list_export(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lmuav.gcp_cli import app

    root, truth = _dataset(tmp_path, 4)
    db = tmp_path / "g.sqlite"
    runner = CliRunner()
    result = runner.invoke(app, ["ingest", str(root / "results.jsonl"), "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert "results.jsonl:" in result.output and "not valid JSON" in result.output
    again = runner.invoke(app, ["ingest", str(root / "results.jsonl"), "--dataset", str(root), "--db", str(db)])
    assert again.exit_code == 0
    with GcpStore(db) as store:
        ev = evaluate(store, truth)
        assert ev.confirmed_wrong == 0 and ev.confirmed_right >= 4
        assert store.counts()["decode_results"] == len([t for t in truth if t.in_view])
        # --dataset gives each photo its view of the array: frames.jsonl's pose and the dataset's camera
        pose, camera = store.conn.execute(
            "SELECT message ->> '$.pose', message ->> '$.camera' FROM decode_results WHERE source LIKE 'jsonl:%'"
            " AND status = 'decoded' LIMIT 1"
        ).fetchone()
        assert json.loads(pose)["pitch"] == -90.0 and json.loads(camera)["fx"] == 2900
    listing = runner.invoke(app, ["list", "--db", str(db)], env={"COLUMNS": "250"})
    assert listing.exit_code == 0 and "lmuav-1_h001" in listing.output and "confirmed" in listing.output
    shown = runner.invoke(app, ["show", "lmuav-1_h001", "--db", str(db)], env={"COLUMNS": "250"})
    assert shown.exit_code == 0 and "confirmed" in shown.output and "agrees" in shown.output
    assert "no control point 'nope'" in str(runner.invoke(app, ["show", "nope", "--db", str(db)]).exception)
    out = tmp_path / "gcp_list.txt"
    assert runner.invoke(app, ["export", "--format", "odm", "--out", str(out), "--db", str(db)]).exit_code == 0
    crs, rows = parse_odm(out.read_text())
    assert crs.utm_zone == "50N" and len({r["name"] for r in rows}) >= 4
    monkeypatch.chdir(tmp_path)
    assert runner.invoke(app, ["export", "--format", "metashape", "--db", str(db)]).exit_code == 0
    assert (tmp_path / "metashape_markers.csv").exists() and (tmp_path / "metashape_markers_projections.csv").exists()
    assert runner.invoke(app, ["export", "--format", "pix4d", "--out", "p.csv", "--db", str(db)]).exit_code == 0
    assert (tmp_path / "p_marks.csv").exists()
    gj = runner.invoke(app, ["export", "--format", "geojson", "--db", str(db)])
    assert json.loads(gj.stdout)["type"] == "FeatureCollection"
    missing = runner.invoke(app, ["list", "--db", str(tmp_path / "nope.sqlite")])
    assert missing.exit_code != 0 and "no GCP store here" in str(missing.exception)
    bad_fmt = runner.invoke(app, ["export", "--format", "kml", "--db", str(db)])
    assert "choose one of odm, metashape, pix4d, geojson" in str(bad_fmt.exception)
    assert "lmuav-gcp.sqlite" in runner.invoke(app, ["list", "--help"]).output


def test_cli_ingests_an_mcap_recording_idempotently(tmp_path: Path) -> None:
    from lmuav.gcp_cli import app
    from lmuav.mcaplog import McapLogWriter
    from schemas import keys

    truth, _, telemetry, decodes = _flight(5, ErrorModel(p_symbol=0.01), n_points=3, photos=5)
    rec = tmp_path / "flight.mcap"
    with McapLogWriter(rec) as writer:
        for m in sorted(telemetry + decodes, key=lambda m: m.t):
            key = keys.telemetry(m.vehicle) if isinstance(m, TargetTelemetry) else keys.decode("obs-1")
            writer.write(key, m, int(m.t * 1e9))
    db = tmp_path / "g.sqlite"
    runner = CliRunner()
    assert runner.invoke(app, ["ingest", str(rec), "--db", str(db)]).exit_code == 0
    with GcpStore(db) as store:
        before = store.counts()
        assert before["decode_results"] == len(decodes) and before["telemetry"] == len(telemetry)
        assert evaluate(store, truth).confirmed_right == 3
    again = runner.invoke(app, ["ingest", str(rec), "--db", str(db)], env={"COLUMNS": "200"})
    assert again.exit_code == 0
    assert re.search(rf"decode results\W+0\W+{len(decodes)}\W+0", again.output), again.output
    with GcpStore(db) as store:
        assert store.counts() == before
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(rec.read_bytes()[: rec.stat().st_size // 2])
    cut = runner.invoke(app, ["ingest", str(truncated), "--db", str(db)])
    assert cut.exit_code != 0 and "cut.mcap" in str(cut.exception) and "everything before it is stored" in str(
        cut.exception
    )


def test_user_mistakes_are_one_line_errors(tmp_path: Path) -> None:
    import subprocess
    import sys

    cmd = [sys.executable, "-c", "from lmuav.cli import main; main()", "gcp", "export", "--format", "odm",
           "--db", str(tmp_path / "none.sqlite")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) <= 2 and "none.sqlite: no GCP store here" in proc.stderr.replace("\n", "")


def test_results_lines_with_bad_extras_are_reported_and_skipped(tmp_path: Path) -> None:
    from services.gcp_store.sources import results_messages

    seq = encode_position(114.35, 30.52, 70.0)
    good = DecodeResult(frame="f1", vehicle="v", status="decoded", sequence=seq, check_ok=True, accepted=True,
                        lon=114.35, lat=30.52, h=70.0, symbol_confidence=[0.9] * 19).result_line()
    path = tmp_path / "results.jsonl"
    path.write_text("\n".join([
        json.dumps({**good, "symbol_confidence": [0.9] * 19}),
        json.dumps({**good, "frame": "f2", "symbol_confidence": "sure"}),
        json.dumps({k: v for k, v in good.items() if k != "accepted"}),
        "[1, 2",
    ]) + "\n")
    problems: list[str] = []
    messages = list(results_messages(path, {"f1": 5.0, "f2": 6.0}, "obs", problems.append))
    assert [(m.frame, m.t, m.observer, m.symbol_confidence[0]) for m in messages] == [("f1", 5.0, "obs", 0.9)]
    assert [p.split(": ", 1)[0] for p in problems] == [f"{path}:2", f"{path}:3", f"{path}:4"]
    assert "symbol_confidence" in problems[0] and "missing required key 'accepted'" in problems[1]
    assert "not valid JSON" in problems[2]


def test_partial_readings_from_the_bus_vote_on_the_symbols_they_read(tmp_path: Path) -> None:
    """Photos with two LEDs hidden (status too_few_leds) carry the symbols they read; with one accepted photo they
    confirm the control point, positionless, while results.jsonl keeps exactly its fields."""
    lon, lat, h = 114.35, 30.52, 70.0
    seq = encode_position(lon, lat, h)
    telemetry = [TargetTelemetry(vehicle="v", t=100 + 0.2 * i, lon=lon, lat=lat, h=h, deployment_id="dep-1",
                                 latched=True, shown_sequence=seq) for i in range(30)]
    accepted = DecodeResult(frame="a", vehicle="v", status="decoded", sequence=seq, check_ok=True, accepted=True,
                            lon=lon, lat=lat, h=h, t=101.0, center_px=(10.0, 20.0), symbol_confidence=[0.95] * 19)

    def partial(frame: str, hidden: tuple[int, ...], t: float) -> DecodeResult:
        symbols = [None if i in hidden else int(c) for i, c in enumerate(seq)]
        return DecodeResult(frame=frame, vehicle="v", status="too_few_leds", t=t, center_px=(11.0, 21.0),
                            symbols=symbols, symbol_confidence=[0.0 if s is None else 0.9 for s in symbols])

    assert "symbols" not in partial("p", (3, 8), 102.0).result_line()
    with GcpStore(tmp_path / "alone.sqlite") as store:
        store.ingest([*telemetry, accepted], "test")
        assert not store.control_point_rows()[0].confirmed
    with GcpStore(tmp_path / "g.sqlite") as store:
        bad = partial("x", (), 104.0).model_copy(update={"symbols": [5] * 19})
        report = store.ingest([*telemetry, accepted, partial("p", (3, 8), 102.0), partial("q", (8, 12), 103.0), bad],
                              "test")
        assert report.counts["partial_readings"] == 2
        assert any("x: partial reading: symbols must be 19 values 0-3" in r for r in report.problems)
        (cp,) = store.control_points()
        assert store.check() == []
    assert cp.sequence == seq and (cp.lon, cp.lat, cp.h) == (lon, lat, h) and cp.n_agree == 3
    positions = {o.frame: (o.lon, o.x_px) for o in cp.observations}
    assert positions == {"a": (lon, 10.0), "p": (None, 11.0), "q": (None, 11.0)}
