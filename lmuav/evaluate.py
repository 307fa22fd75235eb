"""Score LMUAV decode results against a dataset's truth, as an outside scorer does (shared/spec/results.md).

The paper's Tables 2 and 3 (counts; R_valid, Acc_seq, Acc_pass, Acc_final), once with
``check_ok`` as the verification and once with ``accepted``; node matching accuracy;
position errors; breakdowns by range and by condition tag; metrics.json and PNG plots.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lmuav.datasets import DatasetError, iter_jsonl
from lmuav.geometry import geodetic_to_enu
from schemas.dataset import FlightTruth
from schemas.results import DecodeResultLine

PAPER_COUNTS = {"N_all": 45, "N_valid": 38, "N_success": 29, "N_pass": 31, "N_correct_pass": 27}
"""Table 2 of the published paper (45 real photos)."""
PAPER_METRICS = {"R_valid": 0.8444, "Acc_seq": 0.7632, "Acc_pass": 0.8710, "Acc_final": 0.7105}
"""Table 3 of the published paper."""
COUNT_NAMES = {
    "N_all": "Total number of samples",
    "N_valid": "Samples entering decoding pipeline",
    "N_success": "Correctly decoded samples",
    "N_pass": "Samples passing verification",
    "N_correct_pass": "Correct samples after verification",
}
METRIC_NAMES = {
    "R_valid": "N_valid / N_all",
    "Acc_seq": "N_success / N_valid",
    "Acc_pass": "N_correct_pass / N_pass",
    "Acc_final": "N_correct_pass / N_valid",
}
RANGE_BINS_M = (0.0, 50.0, 80.0, 110.0, 140.0, 170.0, math.inf)
MAX_CONDITION_VALUES = 8
NODE_TOLERANCE = 0.35
"""A node match is right within this fraction of the frame's smallest truth LED spacing (at least 1 px)."""


@dataclass(frozen=True)
class Scored:
    """One in-view truth line and what the decoder said of it."""

    truth: FlightTruth
    result: DecodeResultLine | None

    @property
    def valid(self) -> bool:
        return self.result is not None and self.result.status == "decoded"

    @property
    def success(self) -> bool:
        r, t = self.result, self.truth
        return (
            self.valid and r.sequence is not None and t.sequence is not None and r.sequence[1:] == t.sequence[1:]
        )

    def passed(self, gate: str) -> bool:
        return self.valid and getattr(self.result, gate) is True


def load_results(path: Path) -> dict[tuple[str, str], DecodeResultLine]:
    out: dict[tuple[str, str], DecodeResultLine] = {}
    for lineno, line in iter_jsonl(path, DecodeResultLine):
        key = (line.frame, line.vehicle)
        if key in out:
            raise DatasetError(f"{path}:{lineno}: second result for frame {line.frame!r} and vehicle {line.vehicle!r}")
        out[key] = line
    return out


def load_truth(path: Path) -> list[FlightTruth]:
    if not path.exists():
        raise DatasetError(f"{path}: no truth file; evaluation needs the dataset's truth.jsonl")
    return [t for _, t in iter_jsonl(path, FlightTruth)]


def table_counts(items: Iterable[Scored], gate: str) -> dict[str, int]:
    items = list(items)
    return {
        "N_all": len(items),
        "N_valid": sum(s.valid for s in items),
        "N_success": sum(s.success for s in items),
        "N_pass": sum(s.passed(gate) for s in items),
        "N_correct_pass": sum(s.passed(gate) and s.success for s in items),
    }


def table_metrics(counts: dict[str, int]) -> dict[str, float | None]:
    def ratio(a: str, b: str) -> float | None:
        return counts[a] / counts[b] if counts[b] else None

    return {
        "R_valid": ratio("N_valid", "N_all"),
        "Acc_seq": ratio("N_success", "N_valid"),
        "Acc_pass": ratio("N_correct_pass", "N_pass"),
        "Acc_final": ratio("N_correct_pass", "N_valid"),
    }


def node_accuracy(items: Iterable[Scored]) -> tuple[int, int]:
    """(right, total) node matches over decoded frames and visible truth LEDs."""
    right = total = 0
    for s in items:
        if not s.valid:
            continue
        truth_pts = [(i, p) for i, p in enumerate(s.truth.leds_px) if p is not None]
        if len(truth_pts) < 2:
            continue
        pts = np.array([p for _, p in truth_pts], float)
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        np.fill_diagonal(d, np.inf)
        tol = max(1.0, NODE_TOLERANCE * float(d.min()))
        nodes = s.result.nodes_px
        for i, p in truth_pts:
            total += 1
            q = nodes[i] if i < len(nodes) else None
            if q is not None and math.dist(q, p) <= tol:
                right += 1
    return right, total


def position_errors(items: Iterable[Scored], gate: str) -> list[float]:
    out = []
    for s in items:
        r, t = s.result, s.truth
        if not s.passed(gate) or None in (r.lon, r.lat, r.h, t.lon, t.lat, t.h):
            continue
        out.append(float(np.linalg.norm(geodetic_to_enu(r.lon, r.lat, r.h, t.lon, t.lat, t.h))))
    return out


def _error_summary(errors: list[float]) -> dict[str, float | int | None]:
    if not errors:
        return {"n": 0, "median_m": None, "p95_m": None, "max_m": None, "over_1m": 0}
    a = np.asarray(errors)
    return {
        "n": len(a),
        "median_m": float(np.median(a)),
        "p95_m": float(np.percentile(a, 95)),
        "max_m": float(a.max()),
        "over_1m": int((a > 1.0).sum()),
    }


REFUSAL_GATES = (
    ("check digit mismatch", "check failed"),
    ("code wrong with probability", "code error"),
    ("LED match uncertain", "LED match"),
    ("decoded position projects", "position"),
    ("array size gives a range", "position"),
    ("from the prior", "prior"),
    ("code cycle ambiguous", "cycle ambiguous"),
    ("no telemetry prior", "no prior"),
)
"""Phrases of lmuav's decoder in a refused frame's reason, and the gate each names (``loss_breakdown``)."""


def loss_label(s: Scored) -> str:
    """Where one in-view frame ends: accepted right or wrong; a right code refused, by the gates its reason names (and
    whether its hidden digit was filled); a wrong code refused, by what its check said; not decoded, by why (two or more
    LEDs hidden in truth bound it: the spec lets a decoder fill one)."""
    r, t = s.result, s.truth
    if r is None:
        return "no result line"
    if not s.valid:
        hidden = sum(p is None for p in t.leds_px)
        if r.status == "too_few_leds":
            return "not decoded: >= 2 LEDs hidden" if hidden >= 2 else "not decoded: LEDs unmatched (spots, matcher)"
        return f"not decoded: {r.status}"
    if s.success:
        if r.accepted:
            return "accepted right"
        gates = sorted({gate for phrase, gate in REFUSAL_GATES if phrase in (r.reason or "")}) or ["other"]
        return "right, refused: " + " + ".join(gates) + (" (filled)" if r.check_ok is None else "")
    if r.accepted:
        return "ACCEPTED WRONG"
    return "wrong, refused: " + {True: "check passed", False: "check failed", None: "filled"}[r.check_ok]


def loss_breakdown(items: Iterable[Scored]) -> dict[str, Any]:
    """Every in-view frame counted once by ``loss_label``; and over the decoded wrong codes, how many symbols each LED
    (template index) had wrong."""
    labels: dict[str, int] = defaultdict(int)
    wrong_by_led: dict[str, int] = defaultdict(int)
    for s in items:
        labels[loss_label(s)] += 1
        if s.valid and not s.success and s.result.sequence and s.truth.sequence:
            for i, (a, b) in enumerate(zip(s.result.sequence, s.truth.sequence, strict=False)):
                if i and a != b:
                    wrong_by_led[str(i)] += 1
    return {"frames": dict(sorted(labels.items())), "wrong_symbols_by_led": dict(sorted(wrong_by_led.items(), key=lambda kv: int(kv[0])))}


def _summary(items: list[Scored]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for gate in ("check_ok", "accepted"):
        counts = table_counts(items, gate)
        out[gate] = {"counts": counts, "metrics": table_metrics(counts)}
    right, total = node_accuracy(items)
    out["node_accuracy"] = right / total if total else None
    return out


def range_label(range_m: float | None) -> str:
    if range_m is None:
        return "unknown"
    for lo, hi in zip(RANGE_BINS_M, RANGE_BINS_M[1:], strict=False):
        if lo <= range_m < hi:
            return f"{lo:.0f}-{hi:.0f} m" if math.isfinite(hi) else f">= {lo:.0f} m"
    return "unknown"


def evaluate(truth: list[FlightTruth], results: dict[tuple[str, str], DecodeResultLine]) -> dict[str, Any]:
    """Every figure of the evaluation as one JSON-ready dict."""
    in_view = [Scored(t, results.get((t.frame, t.vehicle))) for t in truth if t.in_view]
    out_of_view = [results.get((t.frame, t.vehicle)) for t in truth if not t.in_view]
    truth_keys = {(t.frame, t.vehicle) for t in truth}
    metrics: dict[str, Any] = {"paper": {"counts": PAPER_COUNTS, "metrics": PAPER_METRICS}}
    metrics.update(_summary(in_view))
    metrics["position_error"] = {g: _error_summary(position_errors(in_view, g)) for g in ("check_ok", "accepted")}
    centre_err = [
        math.dist(s.result.center_px, s.truth.center_px)
        for s in in_view
        if s.valid and s.result.center_px is not None and s.truth.center_px is not None
    ]
    metrics["center_px_error"] = {"n": len(centre_err), "median_px": float(np.median(centre_err)) if centre_err else None}
    statuses: dict[str, int] = defaultdict(int)
    for s in in_view:
        statuses[s.result.status if s.result else "missing"] += 1
    metrics["status_counts"] = dict(statuses)
    metrics["out_of_view"] = {
        "n": len(out_of_view),
        "decoded": sum(1 for r in out_of_view if r is not None and r.status == "decoded"),
        "accepted": sum(1 for r in out_of_view if r is not None and r.accepted),
    }
    metrics["results_without_truth"] = sum(1 for k in results if k not in truth_keys)
    metrics["missing_results"] = statuses.get("missing", 0)
    wrong_accepted = [s for s in in_view if s.passed("accepted") and not s.success]
    metrics["wrong_accepted"] = [s.truth.frame for s in wrong_accepted]
    metrics["losses"] = loss_breakdown(in_view)

    by_range: dict[str, list[Scored]] = defaultdict(list)
    for s in in_view:
        by_range[range_label(s.truth.range_m)].append(s)
    order = {range_label(lo + 0.5): i for i, lo in enumerate(RANGE_BINS_M[:-1])}
    metrics["by_range"] = {k: _summary(v) for k, v in sorted(by_range.items(), key=lambda kv: order.get(kv[0], 99))}
    by_tag: dict[str, dict[str, list[Scored]]] = defaultdict(lambda: defaultdict(list))
    float_tags: set[str] = set()
    for s in in_view:
        for key, value in s.truth.tags.items():
            if isinstance(value, dict | list):
                continue
            if isinstance(value, float):
                float_tags.add(key)
            by_tag[key][str(value).lower()].append(s)
    # a condition is a tag with a few discrete values (terrain, nav_lights, ...), not a per-frame measurement
    conditions = {k: g for k, g in by_tag.items() if len(g) <= MAX_CONDITION_VALUES and k not in float_tags}
    metrics["by_condition"] = {k: {v: _summary(items) for v, items in sorted(g.items())} for k, g in sorted(conditions.items())}
    return metrics


def _pct(v: float | None) -> float:
    return float("nan") if v is None else 100.0 * v


def write_plots(metrics: dict[str, Any], out_dir: Path) -> list[Path]:
    """accuracy_vs_range.png and accuracy_vs_condition.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    series = (
        ("R_valid", "check_ok", "R_valid"),
        ("Acc_seq", "check_ok", "Acc_seq"),
        ("Acc_final", "check_ok", "Acc_final (check_ok)"),
        ("Acc_final", "accepted", "Acc_final (accepted)"),
        ("Acc_pass", "accepted", "Acc_pass (accepted)"),
    )
    ranges = metrics["by_range"]
    if ranges:
        labels = list(ranges)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for metric, gate, label in series:
            ax.plot(labels, [_pct(ranges[r][gate]["metrics"][metric]) for r in labels], marker="o", label=label)
        ax.set_xlabel("camera-to-target range")
        ax.set_ylabel("%")
        ax.set_ylim(0, 105)
        ax.set_title("LMUAV decoding vs range")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / "accuracy_vs_range.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    groups = [(f"{k}={v}", s) for k, values in metrics["by_condition"].items() for v, s in values.items()]
    if groups:
        fig, ax = plt.subplots(figsize=(max(8, 0.6 * len(groups)), 4.5))
        x = np.arange(len(groups))
        width = 0.8 / len(series)
        for j, (metric, gate, label) in enumerate(series):
            ax.bar(x + j * width, [_pct(s[gate]["metrics"][metric]) for _, s in groups], width, label=label)
        ax.set_xticks(x + 0.4 - width / 2, [g for g, _ in groups], rotation=45, ha="right", fontsize=8)
        ax.set_ylabel("%")
        ax.set_ylim(0, 105)
        ax.set_title("LMUAV decoding by condition")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / "accuracy_vs_condition.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def write_metrics(metrics: dict[str, Any], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "metrics.json"
    path.write_text(json.dumps(metrics, indent=2, allow_nan=False), encoding="utf-8")
    return path
