"""`lmuav replay LOG.mcap`: republish a recording onto the bus with its original timing.

Messages go out in log-time order, each at ``start + (log_time - first_log_time) / speed``, so a
downstream service sees the recorded flight as it happened (``--fast``: as fast as the bus takes
them). By default the recording's ``system/**`` traffic (old heartbeats and log lines) stays out,
so ``lmuav status`` shows only live services; name it in ``--topics`` to replay it too.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
import zenoh

from lmuav.errors import UserError

if TYPE_CHECKING:  # the bus and the MCAP reader pull pydantic: imported where used, so `lmuav --help` is quick
    from services.runtime.bus import Bus

SYSTEM = zenoh.KeyExpr("system/**")


@dataclass
class ReplayReport:
    messages: int
    recorded_s: float
    wall_s: float


def _selected(key: str, exprs: list[zenoh.KeyExpr] | None) -> bool:
    k = zenoh.KeyExpr(key)
    if exprs is None:
        return not SYSTEM.intersects(k)
    return any(e.intersects(k) for e in exprs)


def count_selected(path: Path, topics: list[str] | None) -> int | None:
    """Messages the replay will send, from the file's summary (None when it has none)."""
    from mcap.reader import make_reader

    from lmuav.mcaplog import key_filter

    exprs = key_filter(topics)
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:
            return None
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return sum(counts.get(cid, 0) for cid, ch in summary.channels.items() if _selected(ch.topic, exprs))


def replay(
    path: Path,
    bus: Bus,
    speed: float = 1.0,
    fast: bool = False,
    topics: list[str] | None = None,
    stop: threading.Event | None = None,
    on_message: Callable[[str], None] | None = None,
) -> ReplayReport:
    from lmuav.mcaplog import iter_recorded, key_filter

    if not fast and not speed > 0:
        raise UserError(f"--speed {speed}: must be greater than 0")
    exprs = key_filter(topics)
    stop = stop or threading.Event()
    first_log: int | None = None
    last_log = 0
    start = time.monotonic()
    sent = 0
    for key, log_ns, message in iter_recorded(path):
        if stop.is_set():
            break
        if not _selected(key, exprs):
            continue
        if first_log is None:
            first_log, start = log_ns, time.monotonic()
        last_log = log_ns
        if not fast:
            delay = start + (log_ns - first_log) / 1e9 / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
        bus.publish(key, message)
        sent += 1
        if on_message is not None:
            on_message(key)
    recorded = (last_log - first_log) / 1e9 if first_log is not None else 0.0
    return ReplayReport(sent, recorded, time.monotonic() - start)


def replay_command(
    log: Annotated[Path, typer.Argument(help="an MCAP recording (lmuav recorder)")],
    speed: Annotated[float, typer.Option("--speed", help="time scale: 2 = twice as fast")] = 1.0,
    fast: Annotated[bool, typer.Option("--fast", help="no waiting: as fast as the bus takes it")] = False,
    topics: Annotated[
        list[str] | None,
        typer.Option("--topics", help="key expressions to replay (repeatable or comma-separated); default: all but system/**"),
    ] = None,
    config: Annotated[Path | None, typer.Option("--config", help="Zenoh client config (JSON5)")] = None,
    settle: Annotated[float, typer.Option("--settle", min=0.0, help="seconds to wait for routes before the first message")] = 0.5,
    to_rerun: Annotated[
        Path | None, typer.Option("--to-rerun", help="convert to this rerun .rrd file instead (no bus needed)")
    ] = None,
) -> None:
    """Republish a recording onto the bus with its original timing (or scaled, or as fast as possible)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from lmuav.mcaplog import iter_recorded
    from services.runtime.bus import Bus, load_config

    if not log.is_file():
        raise UserError(f"{log}: " + ("a directory, not a file" if log.is_dir() else "no such file"))
    selected = [t.strip() for item in topics or [] for t in item.split(",") if t.strip()] or None
    if to_rerun is not None:
        from services.viz.convert import mcap_to_rrd

        counts = mcap_to_rrd(log, to_rerun, selected)
        typer.echo(f"{sum(counts.values())} messages written to {to_rerun}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        return
    if fast and speed != 1.0:
        raise UserError("--speed and --fast exclude each other")
    next(iter_recorded(log), None)  # a broken file fails here, before the bus opens
    total = count_selected(log, selected)
    with Bus(load_config(config), name="lmuav-replay") as bus:
        time.sleep(settle)
        columns = (TextColumn("replay"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, transient=False) as progress:
            task = progress.add_task("replay", total=total)
            report = replay(log, bus, speed, fast, selected, on_message=lambda _k: progress.advance(task))
        time.sleep(0.2)  # let the last messages leave before the session closes
    typer.echo(f"{report.messages} messages ({report.recorded_s:.2f} s recorded) replayed in {report.wall_s:.2f} s")
