"""Ground truth: visible runs of polygon edges, joined and snapped."""

from __future__ import annotations

import math

import numpy as np

from ..lines import clip_lines
from .canvas import DISTRACTOR, _Canvas


def _ground_truth(cv: _Canvas, ids, means, min_contrast, min_length, split_t_junctions=False):
    edges, owners, is_stroke = [], [], []
    for i, (poly, real) in enumerate(zip(cv.polys, cv.real)):
        if poly is None or real is None:  # a stroke
            continue
        for k in np.flatnonzero(real):
            edges.append((poly[k], poly[(k + 1) % len(poly)]))
            owners.append(i + 1)
            is_stroke.append(False)
    for line, _, sid in cv.strokes:
        edges.append((line[0], line[1]))
        owners.append(sid)
        is_stroke.append(True)
    if not edges:
        return np.zeros((0, 4))
    seg = np.array([np.concatenate([a, b]) for a, b in edges])
    segs = []
    # Inside the generator a pixel's centre sits at integer coordinates: its pixel centres span
    # [0, w - 1]. render() moves the result to tplsd's convention (tplsd.lines).
    clipped, kept = clip_lines(seg, cv.w - 1, cv.h - 1, min_length, return_index=True)
    for e, c in zip(kept, clipped):
        p0, p1 = c[:2], c[2:]
        d = p1 - p0
        length = float(np.hypot(*d))
        u = d / length
        n = np.array([-u[1], u[0]])
        t = np.append(np.arange(0, length, 0.5), length)
        pts = p0 + t[:, None] * u
        if is_stroke[e]:
            vis = _lookup(ids, pts) == owners[e]
        else:
            ia, ib = _lookup(ids, pts + n), _lookup(ids, pts - n)
            contrast = _contrast(ia, ib, means)
            vis = (ia != ib) & (ia < DISTRACTOR) & (ib < DISTRACTOR) & ((ia == owners[e]) | (ib == owners[e])) \
                & (contrast >= min_contrast)
        for t0, t1 in _runs(vis, t):
            t0, t1 = _snap(seg, e, p0, u, t0, t1, length)
            if t1 - t0 >= min_length:
                segs.append(np.concatenate([p0 + t0 * u, p0 + t1 * u]))
    if not segs:
        return np.zeros((0, 4))
    if split_t_junctions:
        lines = _split_at_junctions(_join_collinear(np.array(segs, np.float64), gap=-1.0), min_length)
    else:
        lines = _join_collinear(np.array(segs, np.float64))
    # Joining can overshoot the border by float rounding; clip back.
    lines[:, [0, 2]] = lines[:, [0, 2]].clip(0, cv.w - 1)
    lines[:, [1, 3]] = lines[:, [1, 3]].clip(0, cv.h - 1)
    return lines


def _contrast(ia, ib, means):
    keys = np.unique(np.r_[ia, ib])
    table = np.array([means.get(int(k), np.zeros(3)) for k in keys])
    pa, pb = np.searchsorted(keys, ia), np.searchsorted(keys, ib)
    return np.linalg.norm(table[pa] - table[pb], axis=1)


def _lookup(ids, pts):
    h2, w2 = ids.shape
    c = np.floor(2 * pts + 1).astype(np.int64)  # nearest 2x pixel centre: (C - 0.5) / 2 = x
    ok = (c[:, 0] >= 0) & (c[:, 0] < w2) & (c[:, 1] >= 0) & (c[:, 1] < h2)
    out = np.full(len(pts), DISTRACTOR, np.int64)  # outside the image counts as unseen
    out[ok] = ids[c[ok, 1], c[ok, 0]]
    return out


def _runs(vis, t):
    """``(t_start, t_end)`` of the visible runs, closing gaps of one sample."""
    v = vis.copy()
    gap = ~v[1:-1] & v[:-2] & v[2:]
    v[1:-1] |= gap
    if not v.any():
        return []
    d = np.diff(np.r_[0, v.astype(np.int8), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return [(t[s], t[e]) for s, e in zip(starts, ends)]


def _snap(seg, e, p0, u, t0, t1, length, tol=1.5):
    """Move run ends onto the nearest crossing with another edge (exact occlusion ends)."""
    a = seg[:, :2] - p0
    d = seg[:, 2:] - seg[:, :2]
    den = u[0] * d[:, 1] - u[1] * d[:, 0]
    ok = np.abs(den) > 1e-9
    ok[e] = False
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (a[:, 0] * d[:, 1] - a[:, 1] * d[:, 0]) / den
        ss = (a[:, 0] * u[1] - a[:, 1] * u[0]) / den
    cand = np.append(ts[ok & (ss >= -0.02) & (ss <= 1.02)], (0.0, length))
    cand = cand[(cand >= 0) & (cand <= length)]

    def nearest(x):
        if len(cand) == 0:
            return x
        k = np.argmin(np.abs(cand - x))
        return float(cand[k]) if abs(cand[k] - x) <= tol else x

    return nearest(t0), nearest(t1)


_TWO_DEGREES = math.radians(2.0)


def _join_collinear(lines, angle_tol=_TWO_DEGREES, dist_tol=1.0, gap=1.0):
    """Join collinear segments that overlap or meet end to end (within ``gap``), longest first,
    until nothing changes: edges shared by two surfaces were found twice, and an edge whose
    neighbouring surface changes along it was found in pieces. ``gap=-1`` joins only segments
    that overlap by at least a pixel (the first convention)."""
    while True:
        order = np.argsort(-np.hypot(lines[:, 2] - lines[:, 0], lines[:, 3] - lines[:, 1]))
        out = np.zeros((0, 4))
        changed = False
        for l in lines[order]:
            k = _joinable(out, l, angle_tol, dist_tol, gap)
            if k is None:
                out = np.concatenate([out, l[None]])
                continue
            m = out[k]
            um = (m[2:] - m[:2]) / np.hypot(*(m[2:] - m[:2]))
            s0, s1 = np.dot(l[:2] - m[:2], um), np.dot(l[2:] - m[:2], um)
            lo, hi = min(0.0, s0, s1), max(np.hypot(*(m[2:] - m[:2])), s0, s1)
            out[k] = np.concatenate([m[:2] + lo * um, m[:2] + hi * um])
            changed = True
        lines = out
        if not changed:
            return lines


def _joinable(ms, l, angle_tol, dist_tol, gap):
    """Index of the first segment in ``ms`` that ``l`` lies along and overlaps or continues
    (a gap of at most ``gap``), else None."""
    if len(ms) == 0:
        return None
    dm = ms[:, 2:] - ms[:, :2]
    lm = np.hypot(dm[:, 0], dm[:, 1])
    um = dm / lm[:, None]
    dl = l[2:] - l[:2]
    cross = np.abs(um[:, 0] * dl[1] - um[:, 1] * dl[0]) / np.hypot(*dl)
    ra, rb = l[:2] - ms[:, :2], l[2:] - ms[:, :2]
    na = np.abs(ra[:, 0] * -um[:, 1] + ra[:, 1] * um[:, 0])
    nb = np.abs(rb[:, 0] * -um[:, 1] + rb[:, 1] * um[:, 0])
    sa, sb = (ra * um).sum(1), (rb * um).sum(1)
    s0, s1 = np.minimum(sa, sb), np.maximum(sa, sb)
    ok = (cross <= math.sin(angle_tol)) & (np.maximum(na, nb) <= dist_tol) & (s1 >= -gap) & (s0 <= lm + gap)
    hit = np.flatnonzero(ok)
    return int(hit[0]) if len(hit) else None


def _split_at_junctions(lines, min_length, tol=1.0):
    """Split a segment where another segment's endpoint lies on its interior (a T-junction)."""
    ends = np.r_[lines[:, :2], lines[:, 2:]]
    out = []
    for l in lines:
        p, d = l[:2], l[2:] - l[:2]
        length = np.hypot(*d)
        u = d / length
        rel = ends - p
        s = rel @ u
        off = np.abs(rel @ np.array([-u[1], u[0]]))
        cut = np.sort(s[(off <= tol) & (s > min_length) & (s < length - min_length)])
        pts = np.r_[0.0, cut, length]
        keep = np.r_[True, np.diff(pts[:-1]) > 1.0] if len(pts) > 2 else np.ones(len(pts) - 1, bool)
        pts = np.r_[pts[:-1][keep], length]
        for a, b in zip(pts[:-1], pts[1:]):
            if b - a >= min_length:
                out.append(np.r_[p + a * u, p + b * u])
    return np.array(out).reshape(-1, 4)
