"""PNG plots of an evaluation, laid out like the method's figures: effectiveness against distance (Fig. 5)
and inclination (Fig. 7), exclusive and cumulative intervals; against lighting (Fig. 9); scores (Fig. 11)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.landing.evaluate import Evaluation, Tally  # noqa: E402


def _bars(ax, split: dict[str, Tally], title: str, xlabel: str) -> None:
    labels = list(split)
    rates = [100 * v.rate if v.n else 0.0 for v in split.values()]
    bars = ax.bar(labels, rates, color="#3a7ebf")
    for bar, v in zip(bars, split.values(), strict=True):
        ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height() + 1, f"{v.hits}/{v.n}", ha="center", fontsize=7)
    ax.set_ylim(0, 110)
    ax.set_ylabel("effectiveness (%)")
    ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=9)
    ax.tick_params(axis="x", labelsize=7)


def write_plots(ev: Evaluation, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, exclusive, cumulative, xlabel in (
        ("fig5_distance.png", ev.by_distance, ev.by_distance_cumulative, "distance"),
        ("fig7_inclination.png", ev.by_inclination, ev.by_inclination_cumulative, "inclination"),
    ):
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        _bars(axes[0], exclusive, "(A) exclusive intervals", xlabel)
        _bars(axes[1], cumulative, "(B) cumulative intervals", xlabel)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        paths.append(out / name)
    fig, ax = plt.subplots(figsize=(5, 3.6))
    _bars(ax, ev.by_lighting, "effectiveness by lighting", "lighting")
    fig.tight_layout()
    fig.savefig(out / "fig9_lighting.png", dpi=110)
    plt.close(fig)
    paths.append(out / "fig9_lighting.png")

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    scores = np.array([s[0] for s in ev.scores]) * 100 if ev.scores else np.zeros(0)
    dist = np.array([np.nan if s[1] is None else s[1] for s in ev.scores])
    incl = np.array([np.nan if s[2] is None else s[2] for s in ev.scores])
    axes[0].scatter(dist, scores, s=6, alpha=0.6)
    axes[0].set_xlabel("distance (m)")
    axes[1].scatter(incl, scores, s=6, alpha=0.6)
    axes[1].set_xlabel("inclination (deg)")
    lightings = sorted({s[3] for s in ev.scores if s[3] is not None})
    axes[2].boxplot([scores[[s[3] == light for s in ev.scores]] for light in lightings] or [[]], tick_labels=lightings or [""])
    axes[2].set_xlabel("lighting")
    for ax, title in zip(axes, ("(A) score by distance", "(B) score by inclination", "(C) score by lighting"), strict=True):
        ax.axhline(50, color="#c33", lw=0.8, ls="--")
        ax.set_ylim(-5, 105)
        ax.set_ylabel("score P(A)·P(B) (%)")
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig11_scores.png", dpi=110)
    plt.close(fig)
    paths.append(out / "fig11_scores.png")
    return paths
