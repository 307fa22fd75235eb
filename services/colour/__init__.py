"""Colour decoding of matched LEDs, verification and position recovery (paper 2.4.3 and beyond)."""

from services.colour.classify import ClassifyConfig, ColourLabels, classify_colours
from services.colour.decode import DecodeConfig, VerifyConfig, decode_matches, verify_position
from services.colour.features import FeatureConfig, colour_features, ring_mask, spot_colour

__all__ = [
    "ClassifyConfig",
    "ColourLabels",
    "DecodeConfig",
    "FeatureConfig",
    "VerifyConfig",
    "classify_colours",
    "colour_features",
    "decode_matches",
    "ring_mask",
    "spot_colour",
    "verify_position",
]
