"""Where the GCP store lives by default (kept free of heavy imports: `lmuav --help` reads it)."""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_DB = "lmuav-gcp.sqlite"
ENV_DB = "LMUAV_GCP_DB"
"""Overrides the default database path (``./lmuav-gcp.sqlite``)."""


def default_db_path() -> Path:
    return Path(os.environ.get(ENV_DB, DEFAULT_DB))
