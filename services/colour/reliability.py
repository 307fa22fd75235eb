"""How likely a decoded code is wrong: per-symbol error rates, then the check digit's filter over all symbols.

The classifier's symbol confidence is not an error rate. Measured on the tuning flights (seeds 100-199, 26 paper
flights, 923 decoded frames, 17,487 symbols, 293 wrong), symbols at confidence 0.8-0.9 were wrong 11 % of the time and those
at >= 0.995 0.24 %; a white reading is wrong about ten times as often as a green one at the same confidence (far
greens wash out to white), LEDs at the arm tips (beside the airframe's navigation lights) and small LED spacings
more often, and errors come in groups (a frame with other unsure symbols). ``SymbolErrorModel`` is a logistic
regression of "this symbol is wrong" on those measurements, fitted on the same flights; held out on 10 of them
(fitted on the other 16) its predicted error count per bin matched the observed one within noise.

``code_error`` turns the per-symbol rates into the probability that the code read is wrong *given that the check
digit passed*: the true code always satisfies the mod-4 check, so a wrong reading that passes needs errors whose
digit shifts cancel mod 4 (two greens read white: -2 - 2). A dynamic programme over the check sum weighs every such
combination, each error going to the colour it came from on the tuning flights (``confusion``). A decode whose
hidden digit was filled from the check digit has no check left: it is right only if every symbol read is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_COLOURS = 4


@dataclass(frozen=True)
class SymbolErrorModel:
    """P(symbol wrong) = logistic(w . x) with x: one-hot read colour (W, R, G, B); the same times -log(1 - confidence);
    log LED spacing (px); arm-tip LED; arm-tip x log spacing; the LED's own hue names its cluster's colour; the number
    of the frame's other symbols below ``weak_confidence``; a white arm tip beside a light. Fitted on tuning seeds
    100-199 (26 flights)."""

    intercept: tuple[float, float, float, float] = (-0.350, 2.107, -0.866, 0.976)
    confidence_slope: tuple[float, float, float, float] = (-0.596, -1.412, -1.172, -1.300)
    log_spacing: float = -0.318
    arm_tip: float = 1.275
    arm_tip_log_spacing: float = -0.647
    hue_agrees: float = -0.479
    weak_others: float = 0.142
    white_tip_beside_light: float = 1.088
    """Added for a white reading at an arm tip in a frame where a light beside the arm tips is seen (``lights_seen``):
    the airframe's white rear navigation lights sit there, and a green or blue LED buried under one reads white."""
    weak_confidence: float = 0.9
    confidence_range: tuple[float, float] = (1e-3, 0.9995)
    arm_tip_radius: float = 0.8
    """An LED at least this fraction of the template's largest radius from its centre is an arm tip."""
    light_pull: float = 0.06
    """``lights_seen``: an arm tip's spot pulled outwards by more than this fraction of the LED spacing..."""
    light_reach: float = 0.8
    """...or a spot matched to no LED within this many spacings beyond an arm tip. On the tuning flights this flagged
    226 of the 231 frames with navigation lights and 114 of the 692 without."""
    confusion: tuple[tuple[float, float, float, float], ...] = (
        (0.0, 0.15, 0.70, 0.15),
        (0.40, 0.0, 0.36, 0.24),
        (0.43, 0.07, 0.0, 0.50),
        (0.40, 0.17, 0.43, 0.0),
    )
    """Row: colour read; column: the true colour when the reading is wrong (tuning flights, 293 wrong symbols)."""


def symbol_error_rates(
    symbols: np.ndarray,
    confidence: np.ndarray,
    hue_agrees: np.ndarray,
    arm_tip: np.ndarray,
    spacing_px: float,
    lights_beside_tips: bool = False,
    model: SymbolErrorModel = SymbolErrorModel(),
) -> np.ndarray:
    """(n,) probability that each read symbol is wrong (all arrays (n,), over the LEDs read)."""
    symbols = np.asarray(symbols, dtype=int)
    conf = np.clip(np.asarray(confidence, dtype=np.float64), *model.confidence_range)
    tip = np.asarray(arm_tip, dtype=np.float64)
    weak = np.asarray(confidence) < model.weak_confidence
    log_sp = np.log(max(spacing_px, 1.0))
    z = (
        np.asarray(model.intercept)[symbols]
        + np.asarray(model.confidence_slope)[symbols] * -np.log1p(-conf)
        + model.log_spacing * log_sp
        + tip * (model.arm_tip + model.arm_tip_log_spacing * log_sp)
        + model.hue_agrees * np.asarray(hue_agrees, dtype=np.float64)
        + model.weak_others * (weak.sum() - weak)
        + model.white_tip_beside_light * float(lights_beside_tips) * tip * (symbols == 0)
    )
    return 1.0 / (1.0 + np.exp(-z))


def arm_tips(xy_units: np.ndarray, model: SymbolErrorModel = SymbolErrorModel()) -> np.ndarray:
    """(n,) whether each template LED is an arm tip (far from the array's centre)."""
    radius = np.linalg.norm(np.asarray(xy_units, dtype=np.float64), axis=1)
    return radius >= model.arm_tip_radius * radius.max()


def lights_seen(
    spots_xy: np.ndarray,
    spot_of_led: list[int | None],
    predicted_xy: np.ndarray,
    tips: np.ndarray,
    spacing_px: float,
    model: SymbolErrorModel = SymbolErrorModel(),
) -> bool:
    """Whether a light shows just beyond the arm tips (the airframe's navigation lights): an arm tip's spot pulled
    outwards off its LED's projection (``predicted_xy``, under the matcher's homography), or an unmatched spot there."""
    spots_xy = np.asarray(spots_xy, dtype=np.float64).reshape(-1, 2)
    centre = predicted_xy.mean(axis=0)
    matched = np.zeros(len(spots_xy), bool)
    matched[[j for j in spot_of_led if j is not None and 0 <= j < len(spots_xy)]] = True
    for i in np.flatnonzero(tips):
        outward = predicted_xy[i] - centre
        outward = outward / max(float(np.linalg.norm(outward)), 1e-9)
        j = spot_of_led[i] if i < len(spot_of_led) else None
        if j is not None and 0 <= j < len(spots_xy) and (spots_xy[j] - predicted_xy[i]) @ outward > model.light_pull * spacing_px:
            return True
        rel = spots_xy[~matched] - predicted_xy[i]
        if ((np.linalg.norm(rel, axis=1) < model.light_reach * spacing_px) & (rel @ outward > 0)).any():
            return True
    return False


def code_error(
    symbols: list[int],
    errors: dict[int, float],
    check_index: int = 0,
    filled: bool = False,
    model: SymbolErrorModel = SymbolErrorModel(),
) -> float:
    """Probability that the code read is wrong, from each read symbol's error rate (``errors``: LED index -> rate).

    With ``filled`` False the reading is taken to pass the check (check digit = sum of the data digits mod 4, the
    check digit at ``check_index``): P(wrong) = 1 - P(all right) / P(the true code passes), the latter summed over
    every combination of errors by their shifts of the check sum. With ``filled`` one LED's digit was derived from the
    check digit, so any error makes the code wrong."""
    keep = 1.0
    for e in errors.values():
        keep *= 1.0 - e
    if filled:
        return float(1.0 - keep)
    confusion = np.asarray(model.confusion)
    total = np.zeros(N_COLOURS)  # probability of each check-sum shift (true minus read) over the symbols so far
    total[0] = 1.0
    for led, e in errors.items():
        read = symbols[led]
        shift_prob = np.zeros(N_COLOURS)
        for true in range(N_COLOURS):
            p = 1.0 - e if true == read else e * confusion[read, true]
            # the check digit enters the check sum with the opposite sign of the data digits
            shift = (read - true) % N_COLOURS if led == check_index else (true - read) % N_COLOURS
            shift_prob[shift] += p
        total = sum(shift_prob[k] * np.roll(total, k) for k in range(N_COLOURS))
    return float(min(max(1.0 - keep / total[0], 0.0), 1.0)) if total[0] > 0 else 1.0
