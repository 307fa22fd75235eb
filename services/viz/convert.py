"""Convert an MCAP recording into an .rrd file without a bus."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import rerun as rr

from lmuav.mcaplog import iter_recorded
from services.viz.rerun_log import RerunLogger
from services.viz.service import APPLICATION_ID, save_to


def mcap_to_rrd(
    mcap_path: str | Path, rrd_path: str | Path, topics: Iterable[str] | None = None
) -> dict[str, int]:
    """Log every (selected) message of the recording to ``rrd_path``; returns counts per message type."""
    rec = rr.RecordingStream(APPLICATION_ID)
    save_to(rec, str(rrd_path))
    logger = RerunLogger(rec)
    for key, _log_time_ns, message in iter_recorded(mcap_path, topics):
        logger.log_message(key, message)
    rec.flush()
    rec.disconnect()
    return dict(logger.counts)
