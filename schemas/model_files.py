"""Loading a design file (LED template, landing platform, profile) with errors that name the file and key."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)


def first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
    return f"{loc}: {err['msg']}"


def read_model_file(path: Path, model: type[M], error: type[Exception], what: str) -> M:
    """``model`` from a JSON file; any problem raises ``error`` with the path and the first bad key."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise error(f"{path}: no such {what} file") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path}: not a readable JSON file: {exc}") from exc
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise error(f"{path}: {first_error(exc)}") from exc


def load_design(
    source: str | Path | dict | None,
    model: type[M],
    *,
    known_name: str,
    default: Callable[[], M],
    error: type[Exception],
    what: str,
) -> M:
    """None or ``known_name`` -> ``default()``; a dict -> validated inline; anything else -> a file path."""
    if source is None or source == known_name:
        return default()
    if isinstance(source, dict):
        try:
            return model.model_validate(source)
        except ValidationError as exc:
            raise error(f"inline {what}: {first_error(exc)}") from exc
    path = Path(source)
    if not path.is_file():
        raise error(f"{path}: no such {what} file (and not the known name {known_name!r})")
    return read_model_file(path, model, error, what)
