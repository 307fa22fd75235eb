"""Scene simulator: LMUAV flights seen by an observer camera, and landing-platform image sets, with ground truth."""
