"""lmuav: flying ground control points for UAV photogrammetry."""

__version__ = "0.1.0"
