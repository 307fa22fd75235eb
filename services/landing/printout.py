"""The printable platform: PDF or SVG at true size (A3 landscape), each marker labelled with its colour values."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from schemas.landing_platform import LandingPlatform  # noqa: E402

MM_PER_INCH = 25.4
FORMATS = (".pdf", ".svg")


def write_platform(platform: LandingPlatform, out: Path, *, labels: bool = True) -> Path:
    """Draw the sheet at 1:1 (figure size = sheet size, axes in millimetres spanning the whole page)."""
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"{out}: the printout must be .pdf or .svg")
    w, h = platform.sheet_mm
    fig = plt.figure(figsize=(w / MM_PER_INCH, h / MM_PER_INCH))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(-w / 2, w / 2)
    ax.set_ylim(-h / 2, h / 2)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.add_patch(Rectangle((-w / 2, -h / 2), w, h, color=[c / 255 for c in platform.background_srgb], zorder=0))
    for m in platform.markers:
        ax.add_patch(Polygon(m.polygon(), closed=True, facecolor=[c / 255 for c in m.print_srgb], edgecolor="none", zorder=1))
        if labels:
            cx, cy = m.polygon_centroid_mm()
            y_text = min(p[1] for p in m.polygon_mm) - 4
            r, g, b = m.print_srgb
            lab = m.lab_target
            ax.text(cx, y_text, f"{m.code}  sRGB {r},{g},{b}  L*a*b* {lab.L:g},{lab.a:g},{lab.b:g}",
                    ha="center", va="top", fontsize=5, color="#999999", zorder=2)
    if labels:
        ax.text(-w / 2 + 5, -h / 2 + 4, f"{platform.name} v{platform.version}: print at 100 % (no fit-to-page); "
                f"{w:g} x {h:g} mm; unit a = {platform.unit_a_mm:g} mm", fontsize=5, color="#999999")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format=out.suffix[1:].lower())
    plt.close(fig)
    return out
