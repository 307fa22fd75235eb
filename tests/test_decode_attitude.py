"""The flight's attitude learned by `lmuav decode`'s second pass (lmuav.pipeline) and the position check using it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from colour_scenes import TARGET, make_matches

from lmuav.geometry import enu_to_geodetic
from lmuav.pipeline import ChainConfig, flight_attitude, redecode_with_attitude
from schemas.camera import CameraPose
from schemas.led_template import load_template
from schemas.optical_code import DEFAULT_CODE
from services.colour.decode import DecodeConfig, VerifyConfig, decode_matches

TEMPLATE = load_template()


def _biased(matches, pitch_bias: float):
    """The frame as an observer whose measured pitch reads ``pitch_bias`` too high would record it."""
    out = matches.model_copy(deep=True)
    out.roi.pose = matches.roi.pose.model_copy(update={"pitch": matches.roi.pose.pitch + pitch_bias})
    return out


def test_a_known_bias_taken_off_the_pose_passes_a_frame_the_unknown_bias_fails():
    matches = _biased(make_matches()[0], 6.0)
    assert not decode_matches(matches, TEMPLATE).accepted
    known = VerifyConfig(attitude_sigma_deg=0.3, attitude_bias_deg=(0.0, 6.0, 0.0), attitude_bias_cov=tuple(np.eye(3) * 0.01))
    result = decode_matches(matches, TEMPLATE, config=DecodeConfig(verify=known))
    assert result.accepted, result.reason


def test_the_flight_bias_and_scatter_are_fitted_from_the_sure_photos_and_the_frames_decoded_again():
    pairs = []
    for i, (east, north) in enumerate([(-20, -10), (15, -25), (30, 5), (-10, 25), (5, 35), (-30, 0)]):
        lon, lat, h = enu_to_geodetic(np.array([float(east), float(north), 80.0]), *TARGET)
        pose = CameraPose(lon=float(lon), lat=float(lat), h=float(h), yaw=20.0 + 40 * i, pitch=-90.0 + 3 * i, roll=0.0)
        matches = _biased(make_matches(pose=pose, seed=i)[0], 1.5)
        pairs.append((decode_matches(matches, TEMPLATE), matches))
    assert all(r.accepted for r, _ in pairs), [r.reason for r, _ in pairs]
    fitted = flight_attitude([r for r, _ in pairs], ChainConfig())
    assert fitted is not None
    bias, scatter = fitted
    # the bias prior (1 deg) shrinks the fit of a few photos towards zero
    assert bias.n_photos >= 5 and 1.0 < bias.deg[1] < 1.8 and abs(bias.deg[0]) < 0.3 and abs(bias.deg[2]) < 0.3, bias
    assert scatter == ChainConfig().attitude_floor_deg  # noise-free views: only the shrunk bias is left
    again = redecode_with_attitude(pairs, TEMPLATE, DEFAULT_CODE, ChainConfig())
    assert [r.sequence for r in again] == [r.sequence for r, _ in pairs] and all(r.accepted for r in again)
    # too few sure photos: the first pass stands
    first = [r for r, _ in pairs]
    assert redecode_with_attitude(pairs, TEMPLATE, DEFAULT_CODE, replace(ChainConfig(), min_sure_photos=bias.n_photos + 1)) == first
