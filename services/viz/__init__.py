"""Live and replayed visualisation: bus messages -> rerun entities."""

from services.viz.rerun_log import RerunLogger

__all__ = ["RerunLogger"]
