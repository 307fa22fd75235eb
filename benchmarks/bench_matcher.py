"""Matcher speed: the whole match per ROI with 19-30 spots, and our RRWM beside pygmtools' on the same problems.

    .venv/bin/python benchmarks/bench_matcher.py [--views 200] [--seed 100]

Views are synthetic (services.matcher.synthetic: camera tilt 0-30 deg, 0.3 px noise,
0-11 extra spots). Times are medians of wall-clock and of thread CPU time (the CPU time
is the fairer figure on a shared, loaded machine); the load average is printed with them.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import pygmtools

from schemas.led_template import load_template
from services.matcher.graphs import AffinityParams, Graph, pairwise_affinity, up_coordinates
from services.matcher.match import MatchConfig, match_points
from services.matcher.rrwm import hungarian, rrwm
from services.matcher.synthetic import random_view


def _timed(repeats: int, fn, *args, **kwargs) -> tuple[float, float, object]:
    """Median wall and thread-CPU milliseconds of ``repeats`` calls ``fn(*args, **kwargs)``, and the last result."""
    walls, cpus = [], []
    out = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.thread_time()
        out = fn(*args, **kwargs)
        cpus.append(time.thread_time() - c0)
        walls.append(time.perf_counter() - w0)
    return statistics.median(walls) * 1e3, statistics.median(cpus) * 1e3, out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--views", type=int, default=200)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    pygmtools.set_backend("numpy")
    template = load_template()
    txy = template.xy_units()
    rng = np.random.default_rng(args.seed)
    views = [random_view(txy, rng, tilt_deg=(0, 30), n_extra=(0, 11)) for _ in range(args.views)]
    load0 = os.getloadavg()

    configs = {
        "full": MatchConfig(),
        "full, heading prior": MatchConfig(),
        "two-stage RRWM+RANSAC (paper)": MatchConfig.paper(two_stage=True, ransac=True),
    }
    rows = {name: ([], []) for name in configs}
    stages: dict[str, list[float]] = {}
    rrwm_rows = {
        "ours (sparse K, 6-NN graph)": ([], []),
        "ours (dense K, complete graph)": ([], []),
        "pygmtools (dense K, complete graph)": ([], []),
    }
    agree = 0
    for v in views:
        for name, cfg in configs.items():
            rotation = v.rotation if "prior" in name else None
            w, c, result = _timed(args.repeats, match_points, v.spots_px, template, config=cfg, rotation=rotation)
            rows[name][0].append(w)
            rows[name][1].append(c)
            if name == "full, heading prior":
                for stage, ms in result.ms.items():
                    stages.setdefault(stage, []).append(ms)
        n, m = len(txy), len(v.spots_px)
        g_t, g_o = Graph.of(txy, nearest=True), Graph.of(up_coordinates(v.spots_px), nearest=True)
        k_sparse = pairwise_affinity(g_t, g_o, AffinityParams(sigma=0.1, sigma_rel=0.08, neighbours=6))
        k_full = pairwise_affinity(g_t, g_o, AffinityParams(sigma=0.1, sigma_rel=0.08)).toarray()
        k_pygm = k_full.reshape(n, m, n, m).transpose(1, 0, 3, 2).reshape(n * m, n * m)
        w, c, _ = _timed(args.repeats, rrwm, k_sparse, n, m)
        rrwm_rows["ours (sparse K, 6-NN graph)"][0].append(w)
        rrwm_rows["ours (sparse K, 6-NN graph)"][1].append(c)
        w, c, ours = _timed(args.repeats, rrwm, k_full, n, m)
        rrwm_rows["ours (dense K, complete graph)"][0].append(w)
        rrwm_rows["ours (dense K, complete graph)"][1].append(c)
        w, c, theirs = _timed(args.repeats, pygmtools.classic_solvers.rrwm, k_pygm, n, m)
        rrwm_rows["pygmtools (dense K, complete graph)"][0].append(w)
        rrwm_rows["pygmtools (dense K, complete graph)"][1].append(c)
        agree += int(np.array_equal(hungarian(ours), hungarian(theirs)))
    load1 = os.getloadavg()

    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}"
    )
    print(
        f"load average before {load0[0]:.2f}, after {load1[0]:.2f}; {args.views} views, 19-30 spots, seed {args.seed}"
    )
    print(f"{'per ROI':38s} {'wall ms':>9s} {'CPU ms':>9s}")
    for name, (w, c) in rows.items():
        print(f"{name:38s} {statistics.median(w):9.2f} {statistics.median(c):9.2f}")
    print("full method with the heading prior, wall ms per stage (medians): " + ", ".join(
        f"{stage} {statistics.median(ms):.2f}" for stage, ms in stages.items()
    ))
    print(f"{'RRWM alone (stage 1)':38s} {'wall ms':>9s} {'CPU ms':>9s}")
    base = statistics.median(rrwm_rows["pygmtools (dense K, complete graph)"][1])
    for name, (w, c) in rrwm_rows.items():
        print(
            f"{name:38s} {statistics.median(w):9.2f} {statistics.median(c):9.2f}   x{base / statistics.median(c):.1f} vs pygmtools CPU"
        )
    print(f"same Hungarian assignment as pygmtools (dense K): {agree}/{len(views)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
