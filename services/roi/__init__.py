"""Observer pipeline stage 1: coarse localisation (ROI) from the linked prior, and light-spot detection."""

from services.roi.extract import RoiConfig, extract_roi
from services.roi.prior import PriorChoice, TelemetryHistory, select_prior
from services.roi.spots import (
    ClassicalSpotDetector,
    MaskSegmenter,
    SegmenterDetector,
    SpotDetector,
    SpotScale,
    register_detector,
)

__all__ = [
    "ClassicalSpotDetector",
    "MaskSegmenter",
    "PriorChoice",
    "RoiConfig",
    "SegmenterDetector",
    "SpotDetector",
    "SpotScale",
    "TelemetryHistory",
    "extract_roi",
    "register_detector",
    "select_prior",
]
