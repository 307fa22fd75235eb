"""The colour stage alone: LEDs read at their truth pixels, so the figure does not depend on the detector.

``python -m benchmarks colour -- DATASET...`` prints the per-symbol confusion matrix (truth rows, read
columns), per-symbol accuracy, codes read fully right, and how many wrong symbols carried a confidence
at or above the decoder's threshold (those are the dangerous ones); then the colour stage's time per frame
(thread CPU medians: the descriptors of all LEDs, the classification) and our k-means beside scikit-learn's
KMeans on the same points.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from services.colour.classify import ClassifyConfig, classify_colours, kmeans
from services.colour.decode import node_spacing_px
from services.colour.features import CHROMA, FeatureConfig, node_features, row_end_directions

NAMES = "WRGB"


def frame_features(
    dataset: Path, config: FeatureConfig, feature_ms: list[float] | None = None
) -> list[tuple[str, str, np.ndarray]]:
    """(frame, truth sequence, per-LED features) for frames that show every LED; the thread CPU ms of each
    frame's descriptors are appended to ``feature_ms``."""
    out = []
    for line in (dataset / "truth.jsonl").read_text(encoding="utf-8").splitlines():
        truth = json.loads(line)
        if not truth.get("in_view") or not truth.get("leds_px") or any(p is None for p in truth["leds_px"]):
            continue
        img = cv2.imread(str(dataset / truth["frame"]))
        if img is None:
            continue
        leds = np.array(truth["leds_px"], float)
        x0, y0 = np.maximum(leds.min(0) - 80, 0).astype(int)
        x1, y1 = (leds.max(0) + 80).astype(int)
        crop = np.ascontiguousarray(img[y0:y1, x0:x1])
        spacing = node_spacing_px(leds)
        ends = row_end_directions(leds, spacing) if config.inner_half_at_ends else [None] * len(leds)
        t0 = time.thread_time()
        feats = node_features(crop, (x0, y0), leds, spacing, config, leds, ends)
        if feature_ms is not None:
            feature_ms.append((time.thread_time() - t0) * 1e3)
        out.append((truth["frame"], truth["sequence"], feats))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks colour --", description=__doc__)
    parser.add_argument("datasets", nargs="+", type=Path)
    parser.add_argument("--threshold", type=float, default=0.8, help="the decoder's per-symbol confidence threshold")
    args = parser.parse_args(argv)
    confusion = np.zeros((4, 4), int)
    codes = right = confident_wrong = 0
    feature_ms: list[float] = []
    classify_ms: list[float] = []
    ours_ms: list[float] = []
    sklearn_ms: list[float] = []
    same_partition = 0
    for dataset in args.datasets:
        for _frame, sequence, feats in frame_features(dataset, FeatureConfig(), feature_ms):
            t0 = time.thread_time()
            labels = classify_colours(feats, ClassifyConfig())
            classify_ms.append((time.thread_time() - t0) * 1e3)
            same_partition += _kmeans_side_by_side(feats[:, CHROMA], ours_ms, sklearn_ms)
            truth = np.array([int(c) for c in sequence])
            np.add.at(confusion, (truth, labels.symbols), 1)
            wrong = truth != labels.symbols
            confident_wrong += int((wrong & (labels.confidence >= args.threshold)).sum())
            codes += 1
            right += int(not wrong.any())
    print("truth\\read " + " ".join(f"{n:>6}" for n in NAMES) + "    acc")
    for i in range(4):
        print(f"{NAMES[i]:>10} " + " ".join(f"{v:6d}" for v in confusion[i]) + f"  {confusion[i, i] / max(confusion[i].sum(), 1):.3f}")
    total = max(confusion.sum(), 1)
    print(f"symbols {np.trace(confusion) / total:.4f}  codes fully right {right}/{codes}  "
          f"wrong symbols with confidence >= {args.threshold}: {confident_wrong}")
    if codes:
        print(f"load average {os.getloadavg()[0]:.2f}; per frame, thread CPU ms (medians of {codes}): "
              f"descriptors of all LEDs {statistics.median(feature_ms):.2f}, classification {statistics.median(classify_ms):.2f}")
        print(f"k-means of 19 chromaticities (k=4, 10 inits): ours {statistics.median(ours_ms):.3f} ms, scikit-learn "
              f"KMeans {statistics.median(sklearn_ms):.3f} ms, same partition {same_partition}/{codes}")
    return 0


def _kmeans_side_by_side(points: np.ndarray, ours_ms: list[float], sklearn_ms: list[float]) -> int:
    """Time our k-means and scikit-learn's on the same points; 1 when they give the same partition."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    t0 = time.thread_time()
    ours = kmeans(points, 4, n_init=10, seed=0)
    ours_ms.append((time.thread_time() - t0) * 1e3)
    with threadpool_limits(1):
        t0 = time.thread_time()
        theirs = KMeans(n_clusters=4, n_init=10, random_state=0).fit(points).labels_
        sklearn_ms.append((time.thread_time() - t0) * 1e3)
    pairs = set(zip(ours.tolist(), theirs.tolist(), strict=True))
    return int(len(pairs) == len(set(ours.tolist())) == len(set(theirs.tolist())))
