"""The canvas of a scene: surfaces (polygons in painter's order), strokes and their paints."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

DISTRACTOR = 1 << 20  # ID maps: surfaces below, distractors at or above


@dataclass
class _Paint:
    color: np.ndarray  # RGB in [0, 1]
    grad: np.ndarray  # brightness gradient per pixel along (x, y)
    coarse: float = 0.1
    medium: float = 0.05
    fine: float = 0.02
    pattern: str = "plain"
    period: float = 8.0
    angle: float = 0.0
    amp: float = 0.0
    shade: float = 1.0


@dataclass
class _Canvas:
    w: int
    h: int
    rng: np.random.Generator
    polys: List[Optional[np.ndarray]] = field(default_factory=list)  # (K, 2) in image pixels; None: a stroke
    real: List[Optional[np.ndarray]] = field(default_factory=list)  # (K,) edge i -> i+1 is a true edge
    paints: List[_Paint] = field(default_factory=list)
    strokes: List[Tuple[np.ndarray, float, int]] = field(default_factory=list)  # centre line, width, id
    distractors: List[tuple] = field(default_factory=list)
    shadows: List[Tuple[np.ndarray, int]] = field(default_factory=list)  # polygon, receiving surface id

    def face(self, poly, paint: _Paint, real=None) -> int:
        poly = np.asarray(poly, np.float64)
        real = np.ones(len(poly), bool) if real is None else np.asarray(real, bool)
        poly, real = _clip_poly_2d(poly, real, -self.w, -self.h, 2 * self.w, 2 * self.h)
        if len(poly) < 3:
            return -1
        self.polys.append(poly)
        self.real.append(real)
        self.paints.append(paint)
        return len(self.polys)  # ID 0 is the background

    def stroke(self, p0, p1, width: float, paint: _Paint) -> None:
        self.paints.append(paint)  # a stroke is a surface of its own, drawn as a thick line
        self.polys.append(None)
        self.real.append(None)
        self.strokes.append((np.array([p0, p1], np.float64), width, len(self.polys)))




def _paint(rng, sky: bool = False, base=None) -> _Paint:
    if sky:
        c = np.array([0.55, 0.7, 0.9]) * rng.uniform(0.8, 1.1) if rng.random() < 0.7 else np.full(3, rng.uniform(0.6, 0.9))
        return _Paint(c.clip(0, 1), np.array([0.0, rng.uniform(0.0, 0.0015)]), 0.08, 0.03, 0.01)
    if base is None:
        hue, sat, val = rng.random(), rng.beta(1.2, 3.0), rng.beta(2.0, 1.6)
        base = _hsv(hue, sat, val)
    pattern = str(rng.choice(["plain", "wood", "brick", "speckle"], p=[0.55, 0.2, 0.1, 0.15]))
    return _Paint(np.asarray(base, np.float64), rng.normal(0, 0.0012, 2), rng.uniform(0, 0.15), rng.uniform(0, 0.08),
                  rng.uniform(0, 0.03), pattern, rng.uniform(3, 14), rng.uniform(0, math.pi), rng.uniform(0.03, 0.12))


def _hsv(h, s, v):
    i, f = int(h * 6) % 6, h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _clip_poly_2d(poly, real, x0, y0, x1, y1):
    """Sutherland-Hodgman against a rectangle; edges made by the clip are not true edges."""
    for axis, bound, keep_greater in ((0, x0, True), (0, x1, False), (1, y0, True), (1, y1, False)):
        side = 1 if keep_greater else -1
        poly, real = _clip_halfplane(poly, real, lambda p, axis=axis, bound=bound, side=side: (p[:, axis] - bound) * side)
        if len(poly) == 0:
            break
    return poly, real


def _clip_halfplane(poly, real, signed):
    """Keep the part of ``poly`` where ``signed(points) >= 0``. ``real[i]`` flags edge i -> i+1."""
    n = len(poly)
    if n == 0:
        return poly, real
    d = signed(poly)
    if (d >= 0).all():
        return poly, real
    out, flags = [], []
    for i in range(n):
        j = (i + 1) % n
        a, b, da, db = poly[i], poly[j], d[i], d[j]
        if da >= 0:
            out.append(a)
            if db >= 0:
                flags.append(real[i])
            else:  # leaving: the edge up to the crossing is part of edge i, then a clip edge
                flags.append(real[i])
                out.append(a + (b - a) * (da / (da - db)))
                flags.append(False)
        elif db >= 0:  # entering
            out.append(a + (b - a) * (da / (da - db)))
            flags.append(real[i])
    if len(out) < 3:
        return np.zeros((0, 2)), np.zeros(0, bool)
    return np.array(out), np.array(flags, bool)
