"""Landing-platform recognition (the second published method): recognise the six-marker platform in a photo."""

from services.landing.detector import ImageError, LandingDetection, LandingDetector
from services.landing.profile import load_profile

__all__ = ["ImageError", "LandingDetection", "LandingDetector", "load_profile"]
