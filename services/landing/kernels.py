"""Compiled pixel loops of the segmentation (numba): colour classes, class-pure labels with their sums, the
paper ring and the central moments. Each replaces numpy passes over the whole level (a ``nonzero``, gathers
and a ``bincount`` per sum) by loops over the pixels concerned. The regions and their features are the same
to the last bit: sums of pixel coordinates and colour values are integers (exact in any order), and the
central moments are summed in the numpy code's order (raster order).

The loops are compiled on first use and cached next to this file (``cache=True``); ``warm_up`` loads them
so a service's first frame does not pay for it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from schemas.landing_platform import LandingProfile

SUMS = 5
"""Columns of the per-label sums: x, y, L, a, b (8-bit Lab)."""


@njit(cache=True, nogil=True)
def classify(lab: np.ndarray, shifted: np.ndarray, table: np.ndarray, clip_l: int, n_classes: int,
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """Per pixel of an 8-bit Lab image, its class from ``shifted`` (a 65536 table indexed by a8 << 8 | b8, the
    cast taken off) or, where L >= ``clip_l``, from ``table`` (no cast); the foreground (classes 1 ..
    ``n_classes``) as 0/1 and its pixel count."""
    h, w = lab.shape[0], lab.shape[1]
    classes = np.empty((h, w), np.uint8)
    raw = np.empty((h, w), np.uint8)
    count = 0
    for y in range(h):
        for x in range(w):
            k = (np.int64(lab[y, x, 1]) << 8) | lab[y, x, 2]
            c = table[k] if lab[y, x, 0] >= clip_l else shifted[k]
            classes[y, x] = c
            fg = 1 <= c <= n_classes
            raw[y, x] = fg
            count += fg
    return classes, raw, count


@njit(cache=True, nogil=True)
def label_stats(labels: np.ndarray, classes: np.ndarray, lab: np.ndarray, n: int,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per label of ``n``: its pixels of each class (n, 8), its box (x0, y0, x1, y1, exclusive) and the sums of
    its pixels' x, y, L, a, b (n, SUMS)."""
    h, w = labels.shape
    counts = np.zeros((n, 8), np.int64)
    box = np.zeros((n, 4), np.int64)
    for i in range(n):
        box[i, 0], box[i, 1] = w, h
    sums = np.zeros((n, SUMS))
    for y in range(h):
        for x in range(w):
            i = labels[y, x]
            if i:
                counts[i, classes[y, x]] += 1
                box[i, 0] = min(box[i, 0], x)
                box[i, 2] = max(box[i, 2], x + 1)
                box[i, 1] = min(box[i, 1], y)
                box[i, 3] = max(box[i, 3], y + 1)
                sums[i, 0] += x
                sums[i, 1] += y
                sums[i, 2] += lab[y, x, 0]
                sums[i, 3] += lab[y, x, 1]
                sums[i, 4] += lab[y, x, 2]
    return counts, box, sums


@njit(cache=True, nogil=True)
def split_mixed(labels: np.ndarray, classes: np.ndarray, lab: np.ndarray, mixed: np.ndarray, counts: np.ndarray,
                box: np.ndarray, next_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relabel each label of ``mixed`` (in order) into the 8-connected pieces of each of its classes (in
    ascending order), numbered from ``next_id`` on as OpenCV numbers the components of a class's piece mask
    cut to the label's box: its 8-way labelling scans 2 x 2 blocks, so a piece's number follows its first
    block. Returns each new label's area, box (x, y, w, h) and sums (as ``label_stats``), from ``next_id`` on.

    The pieces are found as runs of one class along the rows, joined (union-find) with the runs of the row
    above that touch them and have their class."""
    total, largest = 0, 0
    for i in mixed:
        area = 0
        for c in range(counts.shape[1]):
            area += counts[i, c]
        total += area
        largest = max(largest, area)
    areas = np.empty(total, np.int64)
    boxes = np.empty((total, 4), np.int64)
    sums = np.empty((total, SUMS))  # sized for the worst case; only the pieces made are zeroed (touched)
    run_y = np.empty(largest, np.int64)
    run_x0 = np.empty(largest, np.int64)
    run_x1 = np.empty(largest, np.int64)  # exclusive
    run_cls = np.empty(largest, np.int64)
    run_lab = np.empty((largest, 3))
    parent = np.empty(largest, np.int64)
    piece_of = np.empty(largest, np.int64)
    key = np.empty(largest, np.int64)
    made = 0
    for i in mixed:
        x0, y0, x1, y1 = box[i, 0], box[i, 1], box[i, 2], box[i, 3]
        n_runs, prev_start, prev_end = 0, 0, 0
        for y in range(y0, y1):
            row_start = n_runs
            x = x0
            while x < x1:
                if labels[y, x] != i:
                    x += 1
                    continue
                cls, start = classes[y, x], x
                sl = sa = sb = 0
                while x < x1 and labels[y, x] == i and classes[y, x] == cls:
                    sl += lab[y, x, 0]
                    sa += lab[y, x, 1]
                    sb += lab[y, x, 2]
                    x += 1
                k = n_runs
                run_y[k], run_x0[k], run_x1[k], run_cls[k], parent[k] = y, start, x, cls, k
                run_lab[k, 0], run_lab[k, 1], run_lab[k, 2] = sl, sa, sb
                n_runs += 1
            j = prev_start  # the row above's runs touching this row's (8-way), in step along the row
            for k in range(row_start, n_runs):
                while j < prev_end and run_x1[j] < run_x0[k]:
                    j += 1
                jj = j
                while jj < prev_end and run_x0[jj] <= run_x1[k]:
                    if run_cls[jj] == run_cls[k]:
                        a, b = _root(parent, jj), _root(parent, k)
                        if a != b:
                            parent[max(a, b)] = min(a, b)
                    jj += 1
            prev_start, prev_end = row_start, n_runs
        # the pieces, each keyed by class and first 2 x 2 block (block rows and columns from the box corner)
        n_pieces = 0
        width = x1 - x0 + 2
        for k in range(n_runs):  # a run's parent precedes it (unions point the later root at the earlier)
            if parent[k] == k:
                piece_of[k] = n_pieces
                key[n_pieces] = _NO_KEY
                n_pieces += 1
            else:
                piece_of[k] = piece_of[parent[k]]
            p = piece_of[k]
            key[p] = min(key[p], (run_cls[k] * (y1 - y0 + 2) + (run_y[k] - y0) // 2) * width + (run_x0[k] - x0) // 2)
        rank = _argsort(key[:n_pieces])
        final = np.empty(n_pieces, np.int64)
        for m in range(n_pieces):
            final[rank[m]] = made + m
            q = made + m
            areas[q] = 0
            sums[q, :] = 0.0
            boxes[q, 0], boxes[q, 1], boxes[q, 2], boxes[q, 3] = x1, y1, x0, y0
        for k in range(n_runs):
            q = final[piece_of[k]]
            y, start, end = run_y[k], run_x0[k], run_x1[k]
            length = end - start
            for x in range(start, end):
                labels[y, x] = next_id + q
            areas[q] += length
            boxes[q, 0], boxes[q, 1] = min(boxes[q, 0], start), min(boxes[q, 1], y)
            boxes[q, 2], boxes[q, 3] = max(boxes[q, 2], end), max(boxes[q, 3], y + 1)
            sums[q, 0] += (start + end - 1) * length // 2
            sums[q, 1] += y * length
            sums[q, 2] += run_lab[k, 0]
            sums[q, 3] += run_lab[k, 1]
            sums[q, 4] += run_lab[k, 2]
        made += n_pieces
    for q in range(made):
        boxes[q, 2] -= boxes[q, 0]
        boxes[q, 3] -= boxes[q, 1]
    return areas[:made], boxes[:made], sums[:made]


_NO_KEY = np.int64(2**62)


@njit(cache=True, nogil=True)
def _argsort(keys: np.ndarray) -> np.ndarray:
    """The order of distinct ``keys`` (a heap sort: numba's own sorts take seconds to compile)."""
    n = len(keys)
    order = np.arange(n)

    def sift(start: int, end: int) -> None:
        root = start
        while 2 * root + 1 < end:
            child = 2 * root + 1
            if child + 1 < end and keys[order[child + 1]] > keys[order[child]]:
                child += 1
            if keys[order[root]] >= keys[order[child]]:
                return
            order[root], order[child] = order[child], order[root]
            root = child

    for start in range(n // 2 - 1, -1, -1):
        sift(start, n)
    for end in range(n - 1, 0, -1):
        order[0], order[end] = order[end], order[0]
        sift(0, end)
    return order


@njit(cache=True, nogil=True)
def _root(parent: np.ndarray, k: int) -> int:
    while parent[k] != k:
        parent[k] = parent[parent[k]]
        k = parent[k]
    return k


@njit(cache=True, nogil=True)
def central_moments(labels: np.ndarray, wanted: np.ndarray, host: np.ndarray, final: np.ndarray, boxes: np.ndarray,
                    safe_area: np.ndarray) -> np.ndarray:
    """Per label of ``final`` (``host`` maps each label to the region it joins; ``boxes`` x0, y0, x1, y1 hold
    each final region's pixels): (n, 9) centroid x, y and the central moments mu20, mu11, mu02, mu30, mu21,
    mu12, mu03 of the pixels of its ``wanted`` labels. Each region's box is read in raster order (the numpy
    order), or the whole image once where the boxes would cover more than it."""
    h, w = labels.shape
    n = len(host)
    out = np.zeros((n, 9))
    covered = 0
    for b in range(len(final)):
        covered += (boxes[b, 2] - boxes[b, 0]) * (boxes[b, 3] - boxes[b, 1])
    if covered <= h * w:
        for b in range(len(final)):
            r = final[b]
            x0, y0, x1, y1 = boxes[b, 0], boxes[b, 1], boxes[b, 2], boxes[b, 3]
            for y in range(y0, y1):
                for x in range(x0, x1):
                    i = labels[y, x]
                    if wanted[i] and host[i] == r:
                        out[r, 0] += x
                        out[r, 1] += y
            out[r, 0] /= safe_area[r]
            out[r, 1] /= safe_area[r]
            for y in range(y0, y1):
                for x in range(x0, x1):
                    i = labels[y, x]
                    if wanted[i] and host[i] == r:
                        _add_moments(out, r, x, y)
        return out
    keep = np.zeros(n, np.bool_)
    for r in final:
        keep[r] = True
    for y in range(h):
        for x in range(w):
            i = labels[y, x]
            if wanted[i] and keep[host[i]]:
                out[host[i], 0] += x
                out[host[i], 1] += y
    for r in final:
        out[r, 0] /= safe_area[r]
        out[r, 1] /= safe_area[r]
    for y in range(h):
        for x in range(w):
            i = labels[y, x]
            if wanted[i] and keep[host[i]]:
                _add_moments(out, host[i], x, y)
    return out


@njit(cache=True, nogil=True)
def _add_moments(out: np.ndarray, r: int, x: int, y: int) -> None:
    dx, dy = x - out[r, 0], y - out[r, 1]
    dx2, dy2 = dx * dx, dy * dy
    out[r, 2] += dx2
    out[r, 3] += dx * dy
    out[r, 4] += dy2
    out[r, 5] += dx2 * dx
    out[r, 6] += dx2 * dy
    out[r, 7] += dx * dy2
    out[r, 8] += dy2 * dy


@njit(cache=True, nogil=True)
def ring_counts(near: np.ndarray, rim: np.ndarray, lab: np.ndarray, classes: np.ndarray, mean_l: np.ndarray,
                neutral: int, brighter: float, clipped: int) -> tuple[np.ndarray, np.ndarray]:
    """Per label, the paper pixels and all pixels of its ring: the pixels off ``rim`` where ``near`` (the
    dilated labels, uint16 or float32) names it; paper: class ``neutral`` and brighter than the label's mean L by more
    than ``brighter``, or at least ``clipped``."""
    h, w = near.shape
    n = len(mean_l)
    paper = np.zeros(n)
    total = np.zeros(n)
    for y in range(h):
        for x in range(w):
            owner = np.int64(near[y, x])
            if owner == 0 or rim[y, x]:
                continue
            total[owner] += 1.0
            light = lab[y, x, 0]
            if classes[y, x] == neutral and (light > mean_l[owner] + brighter or light >= clipped):
                paper[owner] += 1.0
    return paper, total


@njit(cache=True, nogil=True)
def ring_counts_in_boxes(labels: np.ndarray, ids: np.ndarray, boxes: np.ndarray, reach: int, rim: np.ndarray,
                         lab: np.ndarray, classes: np.ndarray, mean_l: np.ndarray, neutral: int, brighter: float,
                         clipped: int) -> tuple[np.ndarray, np.ndarray]:
    """``ring_counts`` of the labels ``ids`` only (their boxes x0, y0, x1, y1), with ``near`` the labels dilated
    by a (2 ``reach`` + 1) square read where needed: a pixel is in label i's ring where the largest label
    within ``reach`` of it is i, so it lies in i's box grown by ``reach``, and only those boxes are read (the
    square's maximum as a maximum over its rows' maxima)."""
    h, w = labels.shape
    n = len(mean_l)
    paper = np.zeros(n)
    total = np.zeros(n)
    for b in range(len(ids)):
        i = ids[b]
        x0, x1 = max(0, boxes[b, 0] - reach), min(w, boxes[b, 2] + reach)
        y0, y1 = max(0, boxes[b, 1] - reach), min(h, boxes[b, 3] + reach)
        ya, yb = max(0, y0 - reach), min(h, y1 + reach)
        row_max = np.zeros((yb - ya, x1 - x0), labels.dtype)
        for y in range(ya, yb):
            for x in range(x0, x1):
                m = labels[y, x]
                for xx in range(max(0, x - reach), min(w, x + reach + 1)):
                    m = max(m, labels[y, xx])
                row_max[y - ya, x - x0] = m
        for y in range(y0, y1):
            for x in range(x0, x1):
                if rim[y, x]:
                    continue
                owner = row_max[y - ya, x - x0]
                for yy in range(max(ya, y - reach), min(yb, y + reach + 1)):
                    owner = max(owner, row_max[yy - ya, x - x0])
                if owner != i:
                    continue
                total[i] += 1.0
                light = lab[y, x, 0]
                if classes[y, x] == neutral and (light > mean_l[i] + brighter or light >= clipped):
                    paper[i] += 1.0
    return paper, total


@njit(cache=True, nogil=True)
def grey_histograms(lab: np.ndarray, step: int, chroma: int, l_low: int, l_high: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Histograms of 8-bit a and b over every ``step``-th pixel of every ``step``-th row of an 8-bit Lab image
    that is near grey (a and b within ``chroma`` of 128) and exposed (``l_low`` < L < ``l_high``), and how many
    pixels were sampled."""
    h, w = lab.shape[0], lab.shape[1]
    hist_a = np.zeros(256, np.int64)
    hist_b = np.zeros(256, np.int64)
    sampled = 0
    for y in range(0, h, step):
        for x in range(0, w, step):
            sampled += 1
            a, b, light = lab[y, x, 1], lab[y, x, 2], lab[y, x, 0]
            if 128 - chroma < a < 128 + chroma and 128 - chroma < b < 128 + chroma and l_low < light < l_high:
                hist_a[a] += 1
                hist_b[b] += 1
    return hist_a, hist_b, sampled


@njit(cache=True, nogil=True)
def lookup(values: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``values[labels]`` (uint8) without the intermediate index arrays."""
    h, w = labels.shape
    out = np.empty((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            out[y, x] = values[labels[y, x]]
    return out


@njit(cache=True, nogil=True)
def lab_lookup(bgr: np.ndarray, table: np.ndarray, out: np.ndarray) -> None:
    """``out`` (the shape of ``bgr``) = ``table``[b << 16 | g << 8 | r] per pixel of an 8-bit BGR image."""
    h, w = bgr.shape[0], bgr.shape[1]
    for y in range(h):
        for x in range(w):
            k = (np.int64(bgr[y, x, 0]) << 16) | (np.int64(bgr[y, x, 1]) << 8) | bgr[y, x, 2]
            out[y, x, 0], out[y, x, 1], out[y, x, 2] = table[k, 0], table[k, 1], table[k, 2]


@njit(cache=True, nogil=True)
def gather_inside(points: np.ndarray, bgr: np.ndarray) -> np.ndarray:
    """(k, 1, 3) pixels of ``bgr`` at those of the (n, 2) integer points (x, y) inside it, in their order."""
    h, w = bgr.shape[0], bgr.shape[1]
    out = np.empty((len(points), 1, 3), np.uint8)
    k = 0
    for i in range(len(points)):
        x, y = points[i, 0], points[i, 1]
        if 0 <= x < w and 0 <= y < h:
            out[k, 0, 0], out[k, 0, 1], out[k, 0, 2] = bgr[y, x, 0], bgr[y, x, 1], bgr[y, x, 2]
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def paper_points(lab: np.ndarray, cast_a: int, cast_b: int, chroma: int, lighter_than: float, clipped: int) -> int:
    """How many of the (k, 1, 3) 8-bit Lab points look like paper: a* and b* within ``chroma`` of the cast, and
    L above ``lighter_than`` or at least ``clipped``."""
    n = 0
    for i in range(lab.shape[0]):
        light, a, b = np.int64(lab[i, 0, 0]), np.int64(lab[i, 0, 1]), np.int64(lab[i, 0, 2])
        if abs(a - 128 - cast_a) < chroma and abs(b - 128 - cast_b) < chroma and (light > lighter_than or light >= clipped):
            n += 1
    return n


@njit(cache=True, nogil=True)
def touching_groups(boxes: np.ndarray) -> np.ndarray:
    """Per box (x0, y0, x1, y1, exclusive), a group number: boxes that overlap or share an edge (their pixels
    are 4-connected), directly or through others, share a group; groups are numbered 0, 1, ... by their first box."""
    k = len(boxes)
    parent = np.arange(k)
    for a in range(k):
        for b in range(a + 1, k):
            x_overlap = boxes[a, 0] < boxes[b, 2] and boxes[b, 0] < boxes[a, 2]
            y_overlap = boxes[a, 1] < boxes[b, 3] and boxes[b, 1] < boxes[a, 3]
            x_touch = boxes[a, 0] <= boxes[b, 2] and boxes[b, 0] <= boxes[a, 2]
            y_touch = boxes[a, 1] <= boxes[b, 3] and boxes[b, 1] <= boxes[a, 3]
            if (x_overlap and y_touch) or (x_touch and y_overlap):
                ra, rb = _root(parent, a), _root(parent, b)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    group = np.empty(k, np.int64)
    n = 0
    for a in range(k):
        r = _root(parent, a)
        if r == a:
            group[a] = n
            n += 1
        else:
            group[a] = group[r]
    return group


@njit(cache=True, nogil=True)
def _signed_degrees(x: float) -> float:
    """``(x + 180.0) % 360.0 - 180.0`` to the bit, without the float modulo where x + 180 lies in [-360, 720)
    (relation angles always do): Python's modulo there is x + 180 itself, or minus 360 (exact: Sterbenz), or
    plus 360 (the modulo's own correction), and NaN stays NaN; numba's float modulo cost 80 % of ``relation_hits``."""
    y = x + 180.0
    if 360.0 <= y < 720.0:
        y -= 360.0
    elif -360.0 < y < 0.0:
        y += 360.0
    elif not 0.0 <= y < 360.0 and not np.isnan(y):
        y %= 360.0
    return y - 180.0


@njit(cache=True, nogil=True, error_model="numpy")
def relation_hits(cents: np.ndarray, areas: np.ndarray, area_exp: np.ndarray, dist_exp: np.ndarray, ang_exp: np.ndarray,
                  art: np.ndarray, dt: float, agt: float) -> tuple[float, np.ndarray, np.ndarray]:
    """P(B)'s hit rate of six markers (rows of ``cents`` and ``areas``, NaN where absent) against a profile's
    relation tables: the area ratios of the 15 pairs (i < j) within ``art`` (per pair) of theirs, the distance
    ratios and angle differences of the 105 pairs of pairs within ``dt`` and ``agt`` degrees; the mean of the
    three kinds' rates over the relations that can be read (NaN-free), and per kind the relations that hold and
    those read. The arithmetic of ``profile.relation_values`` and the numpy test, relation by relation."""
    dist = np.empty(15)
    ang = np.empty(15)
    ok = np.zeros(3, np.int64)
    read = np.zeros(3, np.int64)
    k = 0
    for i in range(6):
        for j in range(i + 1, 6):
            ratio = areas[i] / areas[j]
            if not np.isnan(ratio):
                read[0] += 1
                ok[0] += abs(ratio - area_exp[k]) <= area_exp[k] * art[k]
            vx, vy = cents[j, 0] - cents[i, 0], cents[j, 1] - cents[i, 1]
            dist[k] = np.hypot(vx, vy)
            ang[k] = np.degrees(np.arctan2(vy, vx))
            k += 1
    k = 0
    for p in range(15):
        for q in range(p + 1, 15):
            ratio = dist[p] / dist[q]
            if not np.isnan(ratio):
                read[1] += 1
                ok[1] += abs(ratio - dist_exp[k]) <= dist_exp[k] * dt
            diff = _signed_degrees(ang[p] - ang[q])
            if not np.isnan(diff):
                read[2] += 1
                ok[2] += abs(_signed_degrees(diff - ang_exp[k])) <= agt
            k += 1
    total, kinds = 0.0, 0
    for c in range(3):
        if read[c]:
            total += ok[c] / read[c]
            kinds += 1
    return (total / kinds if kinds else 0.0), ok, read


@njit(cache=True, nogil=True)
def colour_tests(ab: np.ndarray, dots: np.ndarray, norms: np.ndarray, targets: np.ndarray, radii: np.ndarray,
                 paper: np.ndarray, wash_min: float, wash_radius_min: float, min_chroma: float, min_paper: float,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 2 per row of (a*, b*) and marker against its washed-out target (``segment.admissible_colours``):
    |da|, |db|, the radius and the verdict. ``dots`` is ``ab @ targets.T`` (numpy's BLAS product, kept for its
    rounding) and ``norms`` the targets' squared lengths; the rest is that function's arithmetic, element by element."""
    n, m = dots.shape
    dca = np.empty((n, m))
    dcb = np.empty((n, m))
    tl = np.empty((n, m))
    admissible = np.empty((n, m), np.bool_)
    for i in range(n):
        a, b = ab[i, 0], ab[i, 1]
        region_ok = paper[i] >= min_paper and np.hypot(a, b) >= min_chroma
        for r in range(m):
            k = min(max(dots[i, r] / norms[r], wash_min), 1.0)
            radius = radii[r] * max(k, wash_radius_min)
            da, db = abs(a - k * targets[r, 0]), abs(b - k * targets[r, 1])
            dca[i, r], dcb[i, r], tl[i, r] = da, db, radius
            admissible[i, r] = da < radius and db < radius and np.hypot(da, db) < radius and region_ok
    return dca, dcb, tl, admissible


@njit(cache=True, nogil=True)
def fill_group(cents: np.ndarray, areas: np.ndarray, candidates: np.ndarray, starts: np.ndarray, group: np.ndarray,
               predicted: np.ndarray, tolerance: float, area_lo: np.ndarray, area_hi: np.ndarray) -> np.ndarray:
    """A hypothesis's group filled (``recognize.hypothesis_groups``): each marker r not in ``group`` (region per
    marker, -1 absent), in marker order, takes its candidate (``candidates[starts[r]:starts[r + 1]]``, in
    order) nearest its ``predicted`` position among those within ``tolerance`` and of an area within
    ``area_lo[r]`` .. ``area_hi[r]`` (the first of equal distances), unless that region is already a member."""
    out = group.copy()
    for r in range(len(out)):
        if out[r] >= 0:
            continue
        best, best_dist = -1, np.inf
        for c in range(starts[r], starts[r + 1]):
            k = candidates[c]
            dist = np.hypot(cents[k, 0] - predicted[r, 0], cents[k, 1] - predicted[r, 1])
            if dist <= tolerance and area_lo[r] <= areas[k] <= area_hi[r] and (best < 0 or dist < best_dist):
                best, best_dist = k, dist
        if best >= 0 and not (out == best).any():
            out[r] = best
    return out


_EPS = np.finfo(np.float64).eps


@njit(cache=True, nogil=True)
def affine_fit(cents: np.ndarray, design: np.ndarray) -> tuple[bool, np.ndarray]:
    """The least-squares affine map design -> image of the rows of ``cents`` that are not NaN (numpy's
    ``lstsq``: LAPACK's gelsd with numpy's default cut-off): whether there are three or more and the linear part
    is neither mirrored nor degenerate (its determinant above 1e-6 of its largest entry squared), and the
    coefficients (3, 2; rows x, y, 1), as ``np.linalg.lstsq`` gives them."""
    k = 0
    for r in range(len(cents)):
        k += not np.isnan(cents[r, 0])
    coef = np.full((3, 2), np.nan)
    if k < 3:
        return False, coef
    src = np.empty((k, 3))
    dst = np.empty((k, 2))
    j = 0
    for r in range(len(cents)):
        if not np.isnan(cents[r, 0]):
            src[j, 0], src[j, 1], src[j, 2] = design[r, 0], design[r, 1], 1.0
            dst[j, 0], dst[j, 1] = cents[r, 0], cents[r, 1]
            j += 1
    coef[:] = np.linalg.lstsq(src, dst, rcond=_EPS * max(k, 3))[0]
    lin = np.empty((2, 2))
    largest = 0.0
    for a in range(2):
        for b in range(2):
            lin[a, b] = coef[b, a]
            largest = max(largest, abs(coef[b, a]))
    return np.linalg.det(lin) > 1e-6 * largest ** 2, coef


_RELATION_TABLES: dict[int, tuple[LandingProfile, tuple[list[float], ...], tuple[np.ndarray, ...]]] = {}


def relation_tables(profile: LandingProfile) -> tuple[np.ndarray, ...]:
    """A profile's area, distance and angle relation tables as arrays, made once per profile (and again should
    its lists change): converting the 225 values costs more than ``relation_hits`` itself."""
    lists = (profile.area_ratio, profile.distance_ratio, profile.angle_deg)
    entry = _RELATION_TABLES.get(id(profile))
    if entry is None or entry[0] is not profile or entry[1] != lists:
        if len(_RELATION_TABLES) > 16:
            _RELATION_TABLES.clear()
        entry = (profile, tuple(list(v) for v in lists), tuple(np.array(v, float) for v in lists))
        _RELATION_TABLES[id(profile)] = entry
    return entry[2]


def warm_up() -> None:
    """Compile (or load from the cache) every loop for the array types the segmentation passes."""
    lab = np.zeros((4, 4, 3), np.uint8)
    table = np.zeros(65536, np.uint8)
    classes, raw, _ = classify(lab, table, table, 245, 6)
    labels = np.zeros((4, 4), np.int32)
    labels[1:3, 1:3] = 1
    classes[1, 1] = 1
    counts, box, _ = label_stats(labels, classes, lab, 2)
    split_mixed(labels, classes, lab, np.array([1]), counts, box, 2)
    wanted = np.ones(2 + 4, bool)
    central_moments(labels, wanted, np.arange(6), np.array([2]), np.array([[0, 0, 4, 4]]), np.ones(6))
    ring_counts(labels.astype(np.uint16), raw, lab, classes, np.zeros(6), 7, 12.0, 245)  # float32: over 65536 labels
    grey_histograms(lab, 1, 12, 40, 250)
    ring_counts_in_boxes(labels, np.array([1]), np.array([[1, 1, 3, 3]]), 2, raw, lab, classes, np.zeros(2), 7, 12.0, 245)
    lookup(np.zeros(6, np.uint8), labels)
    touching_groups(np.array([[0, 0, 2, 2], [2, 0, 3, 1]], np.int64))
    paper_points(gather_inside(np.zeros((1, 2), np.int64), lab), 0, 0, 12, 25.0, 245)
    small = np.zeros((1, 3), np.uint8)
    small.flags.writeable = False  # as the Lab table
    for bgr in (lab, lab[:2, :2]):  # whole images and windows: contiguous and strided
        for out in (np.empty_like(bgr), lab.copy()[:bgr.shape[0], :bgr.shape[1]]):
            lab_lookup(bgr, small, out)
    colour_tests(np.ones((1, 2)), np.ones((1, 6)), np.ones(6), np.ones((6, 2)), np.ones(6), np.ones(1), 0.25, 0.35, 8.0, 0.25)
    affine_fit(np.ones((6, 2)), np.ones((6, 2)))
    fill_group(np.ones((2, 2)), np.ones(2), np.array([0, 1]), np.array([0, 1, 2, 2, 2, 2, 2]), np.full(6, -1),
               np.ones((6, 2)), 1.0, np.zeros(6), np.ones(6))
    relation_hits(np.zeros((6, 2)), np.ones(6), np.ones(15), np.ones(105), np.zeros(105), np.ones(15), 0.5, 40.0)
