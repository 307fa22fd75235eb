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

Errors that share a cause are not independent: the arm-tip LEDs of one arm sit beside the same navigation light, and
a light bright enough to bury one green LED into white often buries its neighbour too: G->W twice shifts the check
sum by 4 and passes (fresh flight 2039 frame 1: LEDs 13 and 14, code_error 0.013 as independent errors, accepted and
wrong). ``code_error`` therefore reads a group of same-arm tips that all read white (``light_groups``) jointly: the most
doubtful one is wrong with its own rate, and given that each other one is wrong too with ``shared_light`` (else its
own rate), which keeps the first's rate and raises the others' only when the first is in doubt.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from lmuav.errors import UserError

N_COLOURS = 4


@dataclass(frozen=True)
class SymbolErrorModel:
    """P(symbol wrong) = logistic(w . x) with x: one-hot read colour (W, R, G, B); the same times -log(1 - confidence);
    log LED spacing (px); arm-tip LED; arm-tip x log spacing; the LED's own hue names its cluster's colour; the number
    of the frame's other symbols below ``weak_confidence``; a white arm tip beside a light; a white reading times the
    frame's halo glow; a white reading's radius in the hue plane, and again where it leans towards green; the frame's
    motion streak; a coloured reading's washout (one less its radius), and again where the frame reads no white; the
    colours the reading lacks. Fitted on tuning seeds 100-199, paper and hard flights together (18 paper flights
    col7_dev_s180-187, col8_dev_s188-199 and 17 hard GCP flights gcp_dev160-172_hard, gcpc_dev_s173-176, cached ROI +
    matches: 1,369 decoded frames, 25,168 symbols judged on their true LED, 744 wrong). The paper flights alone (the
    model of session 6) knew no range: on the hard flights symbols read wrong 1.5 / 5.0 / 7.0 / 12.8 % of the time at
    < 100 / 100-150 / 150-200 / >= 200 m, and sure ones (confidence >= 0.95) at 150-200 m 77 times where it predicted 35;
    fitted on one half of the flights (by parity) and tested on the other, the refit predicts 69 of 79 there, and its
    held-out log loss is 1847 against 2067.
    Confusion, ``white_towards`` and ``shared_light`` are the paper flights' of session 6."""

    intercept: tuple[float, float, float, float] = (-1.7399, 1.1775, -0.8164, 1.3394)
    confidence_slope: tuple[float, float, float, float] = (-0.2992, -0.7866, -0.5826, -0.9831)
    log_spacing: float = -0.9685
    arm_tip: float = 1.3373
    arm_tip_log_spacing: float = -0.4087
    hue_agrees: float = -0.6968
    weak_others: float = 0.0283
    white_tip_beside_light: float = 0.9334
    """Added for a white reading at an arm tip in a frame where a light beside the arm tips is seen (``lights_seen``):
    the airframe's white rear navigation lights sit there, and a green or blue LED buried under one reads white."""
    white_glow: float = 4.1112
    """Times the frame's ``features.halo_glow`` (the LEDs' glare filling the gaps between them), for a white reading: a
    green rim flooded by its neighbours' white light reads white."""
    white_radius: float = 4.212
    """Times a white reading's distance from the hue plane's centre (``classify.ColourLabels.radius``): a white that
    leans towards a colour is more often that colour washed out (tuning flights: 0.4 % of whites within 0.1 were wrong,
    15 % at 0.3-0.45; beside the white rear lights 80 %)..."""
    white_radius_green: float = 5.5287
    """...and once more where the colour it leans towards is green (far greens wash out to white most: 73 of the 181
    wrong symbols); held out, the two take the model's log loss from 546 to 494 over 17,467 symbols."""
    streak: float = 0.9498
    """Times the frame's ``features.light_streak`` (motion blur mixing adjacent LEDs' light), for every reading."""
    coloured_washout: float = 3.2204
    """Times one less a coloured reading's radius in the hue plane: a colour read off a rim that is nearly white..."""
    washout_without_white: float = 3.932
    """...and once more where the frame reads no white at all: its whites, tinted by the white balance or their
    neighbours' glow, then have no white cluster to join and take the hue they lean towards."""
    colours_missing: float = 0.3111
    """Times the number of the four colours the frame's reading lacks, for every reading: a code lacking a colour is
    rare by chance (1.7 % of random codes), so a reading that lacks one has often merged two colours."""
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
        (0.0, 0.126, 0.591, 0.284),
        (0.491, 0.0, 0.309, 0.2),
        (0.538, 0.026, 0.0, 0.436),
        (0.631, 0.015, 0.354, 0.0),
    )
    """Row: colour read; column: the true colour when the reading is wrong (tuning flights, 181 wrong symbols of
    17,467, half a count added to each cell)."""
    white_towards: float = 0.9
    """P(the true colour is the one a white reading leans towards (``classify.ColourLabels.nearest_hue``) | it is wrong);
    the rest spread by ``confusion``. Tuning flights: 95 of 106 wrong whites."""
    shared_light: float = 0.2
    """P(another white-read tip of the same arm is wrong | the most doubtful one is). The tuning flights (44 frames with
    LEDs 13 and 14 both read white, 2 both wrong, both at rates near 0.5) barely tell it: the likelihood is flat from 0 to
    0.3 (maximum 0.075 on one half, 0 on the other, 0.5 is 1.2 log-units down), so the value is the upper end that costs
    next to nothing there (accepted 647 -> 645 of 923 frames, cross-validated, wrong 1 -> 1)."""
    same_arm_cosine: float = 0.999
    """Arm tips whose directions from the array's centre agree this closely lie on one arm, beside one light."""

    def coefficients(self) -> np.ndarray:
        """The regression's coefficients in the order of ``FEATURES``."""
        return np.array([*self.intercept, *self.confidence_slope, self.log_spacing, self.arm_tip, self.arm_tip_log_spacing,
                         self.hue_agrees, self.weak_others, self.white_tip_beside_light, self.white_glow, self.white_radius,
                         self.white_radius_green, self.streak, self.coloured_washout,
                         self.washout_without_white, self.colours_missing], dtype=np.float64)  # fmt: skip

    def rates(self, features: np.ndarray) -> np.ndarray:
        """(n,) P(wrong) of each row of ``symbol_error_features``."""
        return 1.0 / (1.0 + np.exp(-(np.asarray(features, dtype=np.float64) @ self.coefficients())))

    def with_coefficients(self, coef: np.ndarray) -> SymbolErrorModel:
        """This model with its regression coefficients replaced (``coef`` in the order of ``FEATURES``)."""
        c = [round(float(v), 4) for v in coef]
        if len(c) != len(FEATURES):
            raise ValueError(f"{len(c)} coefficients, the model has {len(FEATURES)}")
        names = ("log_spacing", "arm_tip", "arm_tip_log_spacing", "hue_agrees", "weak_others", "white_tip_beside_light", "white_glow",
                 "white_radius", "white_radius_green", "streak", "coloured_washout",
                 "washout_without_white", "colours_missing")
        return replace(self, intercept=tuple(c[0:4]), confidence_slope=tuple(c[4:8]), **dict(zip(names, c[8:], strict=True)))

    def to_json(self) -> str:
        """The model as a JSON document (``from_json`` reads it back): every field, tuples as lists."""
        return json.dumps({"kind": MODEL_KIND, **asdict(self)}, indent=1)

    @classmethod
    def from_json(cls, path: str | Path) -> SymbolErrorModel:
        """A model written by ``to_json`` (``benchmarks/bench_fit_symbol_errors.py``); fields it leaves out keep their
        defaults. Raises ``UserError`` naming the file and the key on anything else."""
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise UserError(f"{path}: error model file not found") from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError(f"{path}: cannot read the error model: {exc}") from exc
        except json.JSONDecodeError as exc:
            raise UserError(f"{path}:{exc.lineno}: error model is not valid JSON: {exc.msg}") from exc
        if not isinstance(data, dict) or data.get("kind") != MODEL_KIND:
            raise UserError(f"{path}: not a symbol error model (expected an object with \"kind\": \"{MODEL_KIND}\")")
        defaults = cls()
        values: dict[str, object] = {}
        for name, value in data.items():
            if name == "kind":
                continue
            if name not in {f.name for f in fields(cls)}:
                raise UserError(f"{path}: error model: unknown key '{name}'")
            try:
                values[name] = _like(getattr(defaults, name), value)
            except (TypeError, ValueError) as exc:
                raise UserError(f"{path}: error model: key '{name}': {exc}") from exc
        return cls(**values)  # type: ignore[arg-type]


MODEL_KIND = "lmuav-symbol-error-model"


def _like(default: object, value: object) -> object:
    """``value`` (from JSON) in the shape of the field's ``default``: a finite number, or nested tuples of as many."""
    if isinstance(default, tuple):
        if not isinstance(value, list) or len(value) != len(default):
            raise ValueError(f"expected a list of {len(default)}")
        return tuple(_like(d, v) for d, v in zip(default, value, strict=True))
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"expected a finite number, got {json.dumps(value)}")
    return float(value)


FEATURES = (
    "intercept.W", "intercept.R", "intercept.G", "intercept.B",
    "confidence_slope.W", "confidence_slope.R", "confidence_slope.G", "confidence_slope.B",
    "log_spacing", "arm_tip", "arm_tip_log_spacing", "hue_agrees", "weak_others", "white_tip_beside_light", "white_glow",
    "white_radius", "white_radius_green", "streak", "coloured_washout",
    "washout_without_white", "colours_missing",
)  # fmt: skip
"""Columns of ``symbol_error_features``, named by the ``SymbolErrorModel`` field (and colour) each coefficient sits in."""


def symbol_error_features(
    symbols: np.ndarray,
    confidence: np.ndarray,
    hue_agrees: np.ndarray,
    arm_tip: np.ndarray,
    spacing_px: float,
    lights_beside_tips: bool = False,
    model: SymbolErrorModel = SymbolErrorModel(),
    glow: float = 0.0,
    radius: np.ndarray | None = None,
    nearest_hue: np.ndarray | None = None,
    streak: float = 0.0,
) -> np.ndarray:
    """(n, len(FEATURES)) the regression's inputs of each read symbol (all arrays (n,), over the LEDs read): the error
    model's logit is these rows times ``model.coefficients()``; ``benchmarks/bench_fit_symbol_errors.py`` fits them."""
    symbols = np.asarray(symbols, dtype=int)
    one_hot = np.eye(N_COLOURS)[symbols]
    conf = np.clip(np.asarray(confidence, dtype=np.float64), *model.confidence_range)
    tip = np.asarray(arm_tip, dtype=np.float64)
    weak = np.asarray(confidence) < model.weak_confidence
    log_sp = np.full(len(symbols), np.log(max(spacing_px, 1.0)))
    all_radius = np.ones(len(symbols)) if radius is None else np.asarray(radius, dtype=np.float64)
    white = symbols == 0
    white_radius = white * (0.0 if radius is None else all_radius)
    washout = (1.0 - np.minimum(all_radius, 1.0)) * ~white
    towards_green = np.zeros(len(symbols)) if nearest_hue is None else np.asarray(nearest_hue) == 2
    return np.column_stack([
        one_hot,
        one_hot * -np.log1p(-conf)[:, None],
        log_sp,
        tip,
        tip * log_sp,
        np.asarray(hue_agrees, dtype=np.float64),
        weak.sum() - weak,
        float(lights_beside_tips) * tip * white,
        glow * white,
        white_radius,
        white_radius * towards_green,
        np.full(len(symbols), float(streak)),
        washout,
        washout * (not white.any()),
        np.full(len(symbols), float(N_COLOURS - len(set(symbols.tolist())))),
    ]).reshape(len(symbols), len(FEATURES))  # fmt: skip


def arm_tips(xy_units: np.ndarray, model: SymbolErrorModel = SymbolErrorModel()) -> np.ndarray:
    """(n,) whether each template LED is an arm tip (far from the array's centre)."""
    radius = np.linalg.norm(np.asarray(xy_units, dtype=np.float64), axis=1)
    return radius >= model.arm_tip_radius * radius.max()


def light_groups(xy_units: np.ndarray, model: SymbolErrorModel = SymbolErrorModel()) -> list[tuple[int, ...]]:
    """The arm-tip LEDs of each arm with more than one (default template: (4, 5) and (13, 14)): each group sits beside
    one of the airframe's navigation lights, which can bury all of them at once."""
    xy = np.asarray(xy_units, dtype=np.float64)
    tips = np.flatnonzero(arm_tips(xy, model))
    unit = xy[tips] / np.linalg.norm(xy[tips], axis=1, keepdims=True)
    groups: list[tuple[int, ...]] = []
    placed: set[int] = set()
    for k, led in enumerate(tips.tolist()):
        if led in placed:
            continue
        arm = tuple(int(tips[j]) for j in np.flatnonzero(unit @ unit[k] >= model.same_arm_cosine))
        placed.update(arm)
        if len(arm) > 1:
            groups.append(arm)
    return groups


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
    groups: list[tuple[int, ...]] | None = None,
    likelihood: dict[tuple[int, ...], np.ndarray] | None = None,
    read: list[int] | None = None,
    towards: dict[int, int] | None = None,
) -> float:
    """Probability that the code ``symbols`` is wrong, from each read symbol's error rate (``errors``: LED index -> rate).

    With ``filled`` False the code is taken to pass the check (check digit = sum of the data digits mod 4, the check
    digit at ``check_index``): P(wrong) = 1 - P(all right) / P(the true code passes), the latter summed over every
    combination of errors by their shifts of the check sum. LEDs of one of ``groups`` (``light_groups``) that all read
    white err jointly (``shared_light``); the others independently. ``likelihood`` (LEDs -> (4,) per LED) weighs their
    true values jointly by other evidence (``decode.position_likelihoods``: where the decoded position would land), and ``read`` names the
    colours the error rates belong to where ``symbols`` departs from them. With ``filled`` one LED's digit was derived
    from the check digit, so any error makes the code wrong."""
    blocks = true_colour_blocks(read if read is not None else symbols, errors, model, groups, likelihood, towards)
    keep = 1.0
    total = np.zeros(N_COLOURS)  # probability of each check-sum shift (true minus chosen) over the blocks so far
    total[0] = 1.0
    for leds, joint in blocks:
        keep *= float(joint[tuple(symbols[led] for led in leds)])
        if filled:
            continue
        # each combination's shift of the check sum; the check digit enters it with the opposite sign of the data digits
        values = np.indices(joint.shape).reshape(len(leds), -1)
        sign = np.array([-1 if led == check_index else 1 for led in leds])[:, None]
        shift = (sign * (values - np.array([symbols[led] for led in leds])[:, None])).sum(axis=0) % N_COLOURS
        total = _add_shift(total, np.bincount(shift, weights=joint.reshape(-1), minlength=N_COLOURS))
    if filled:
        return float(1.0 - keep)
    return float(min(max(1.0 - keep / total[0], 0.0), 1.0)) if total[0] > 0 else 1.0


def true_colour_blocks(
    read: list[int],
    errors: dict[int, float],
    model: SymbolErrorModel = SymbolErrorModel(),
    groups: list[tuple[int, ...]] | None = None,
    likelihood: dict[int, np.ndarray] | None = None,
    towards: dict[int, int] | None = None,
) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """The read LEDs in independent blocks with the distribution of their true colours: one LED alone ((4,): 1 - e on
    the colour read, e spread by ``confusion``, for a white reading mostly onto the colour it leans towards (``towards``:
    LED -> colour)), or a group of white-read arm tips of one arm together ((4,)*k: the most
    doubtful wrong with its own rate, and given that each other one wrong too with ``shared_light``); the blocks that hold
    the LEDs of one ``likelihood`` key are merged into one, times that likelihood, and renormalised."""
    confusion = np.asarray(model.confusion)
    joint_groups = [g for g in (groups or []) if all(led in errors and read[led] == 0 for led in g)]
    grouped = {led for g in joint_groups for led in g}

    def own(led: int, error: float) -> np.ndarray:
        spread = confusion[read[led]]
        if read[led] == 0 and towards and towards.get(led, 0) > 0:
            spread = (1.0 - model.white_towards) * spread + model.white_towards * np.eye(N_COLOURS)[towards[led]]
        p = error * spread
        p[read[led]] = 1.0 - error
        return p

    blocks: list[tuple[tuple[int, ...], np.ndarray]] = [((led,), own(led, e)) for led, e in errors.items() if led not in grouped]
    for group in joint_groups:
        first, *others = sorted(group, key=lambda led: -errors[led])
        alone, buried = own(first, 0.0), own(first, 1.0)
        for led in others:
            mine = own(led, errors[led])
            alone = np.multiply.outer(alone, mine)
            buried = np.multiply.outer(buried, model.shared_light * own(led, 1.0) + (1.0 - model.shared_light) * mine)
        blocks.append(((first, *others), (1.0 - errors[first]) * alone + errors[first] * buried))
    for leds, weight in (likelihood or {}).items():
        # the blocks holding these LEDs become one, their joint distribution times the likelihood
        members = [k for k, (block, _) in enumerate(blocks) if set(block) & set(leds)]
        if not members:
            continue
        merged_leds: tuple[int, ...] = ()
        merged = np.ones(())
        for k in members:
            merged_leds += blocks[k][0]
            merged = np.multiply.outer(merged, blocks[k][1])
        weight = np.asarray(weight, dtype=np.float64)
        missing = [led for led in leds if led not in merged_leds]
        if missing:  # an LED not read: its likelihood is summed out
            weight = weight.sum(axis=tuple(leds.index(led) for led in missing))
            leds = tuple(led for led in leds if led not in missing)
        order = [merged_leds.index(led) for led in leds]
        rest = [a for a in range(len(merged_leds)) if a not in order]
        merged = np.transpose(merged, order + rest) * weight.reshape(weight.shape + (1,) * len(rest))
        merged_leds = tuple(leds) + tuple(merged_leds[a] for a in rest)
        blocks = [b for k, b in enumerate(blocks) if k not in members] + [(merged_leds, merged / merged.sum())]
    return blocks


def true_colour_marginals(blocks: list[tuple[tuple[int, ...], np.ndarray]]) -> dict[int, np.ndarray]:
    """LED -> (4,) probability of each true colour, from ``true_colour_blocks``."""
    out: dict[int, np.ndarray] = {}
    for leds, joint in blocks:
        for axis, led in enumerate(leds):
            out[led] = joint.sum(axis=tuple(a for a in range(len(leds)) if a != axis)) if len(leds) > 1 else joint
    return out


def _add_shift(total: np.ndarray, shift_prob: np.ndarray) -> np.ndarray:
    """The distribution of the sum (mod 4) of two independent check-sum shifts."""
    return total[_CIRCULANT] @ shift_prob


_CIRCULANT = (np.arange(N_COLOURS)[:, None] - np.arange(N_COLOURS)[None, :]) % N_COLOURS
