"""LED template matching: which light spot of an ROI is which LED (two-stage RRWM, RANSAC, and more)."""

from services.matcher.match import MatchConfig, PointMatch, match_points, match_roi

__all__ = ["MatchConfig", "PointMatch", "match_points", "match_roi"]
