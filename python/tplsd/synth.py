"""Synthetic man-made scenes with exact, occlusion-aware line ground truth.

tplsd has no real training data, so it renders its own: perspective Manhattan rooms and corridors
with doors, windows, frames, tiles, shelves and furniture; building facades; and SOLD2-style simple
shapes (polygons, stars, cubes, checkerboards, stripes). Surfaces are textured and shaded, objects
cast soft shadows, and the image gets blur, sensor noise, colour shifts and JPEG artefacts.
Distractors (curves, circles, blobs, text-like marks, fine texture) have no line ground truth.

How the ground truth is made. Every surface is a polygon in painter's order; an ID map at twice
the resolution records which surface shows at each point. A polygon edge is ground truth where the
surfaces just either side of it differ, one of them is the edge's own surface, neither is a
distractor, and their colours differ enough to see (``min_contrast``). So only the visible parts of
edges count. Visible runs end exactly where the edge meets another edge (occlusion T-junctions),
and edges shared by two surfaces count once. Collinear pieces that meet end to end are joined,
and a segment is not split where another segment ends on it. That is how the Wireframe
annotations draw lines: in the labels of its 462 test images, a segment's end lies on another
segment's interior 12,495 times, and only 101 times do two collinear pieces meet at a third
segment's end.

The ground truth follows tplsd's coordinate convention (:mod:`tplsd.lines`): pixel ``(c, r)`` is
centred on ``(c + 0.5, r + 0.5)`` and the image spans ``[0, W] x [0, H]``.

>>> from tplsd.synth import render
>>> s = render(7, size=160)
>>> s.image.shape, s.image.dtype, s.lines.shape[1]
((160, 160, 3), dtype('uint8'), 4)
>>> bool((render(7, size=160).image == s.image).all())  # deterministic per seed
True
"""

from __future__ import annotations

import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
from PIL import Image, ImageDraw, ImageFilter, ImageFont

from .lines import clip_lines

KINDS = ("room", "corridor", "facade", "shapes")
#: How often each kind is drawn when ``kind`` is not given.
KIND_WEIGHTS = (0.35, 0.15, 0.15, 0.35)
DISTRACTOR = 1 << 20  # ID maps: surfaces below, distractors at or above


@dataclass
class Scene:
    """A rendered image ``(H, W, 3)`` uint8 and its segments ``(N, 4)`` float32 ``x1, y1, x2, y2``."""

    image: np.ndarray
    lines: np.ndarray
    kind: str
    seed: int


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


def render(seed: int, size: Union[int, Tuple[int, int]] = 320, kind: Optional[str] = None, *, min_contrast: float = 0.06,
           min_length: float = 5.0, split_t_junctions: bool = False) -> Scene:
    """Render scene number ``seed`` at ``size`` (an int or ``(width, height)``); ``kind`` is one of
    :data:`KINDS` (default: drawn from :data:`KIND_WEIGHTS`). The same arguments always give the
    same scene. ``split_t_junctions`` gives the generator's first ground truth, on which stages 1
    to 4 of the default model trained: segments split where another segment ends on them, and
    collinear pieces joined only where they overlap."""
    if isinstance(size, (int, float, np.number)):
        w = h = int(size)
    else:
        w, h = int(size[0]), int(size[1])
    if w < 16 or h < 16:
        raise ValueError(f"synthetic scenes need at least 16x16 pixels, got {w}x{h}")
    rng = np.random.default_rng([int(seed), 0x7E5D])
    if kind is None:
        kind = KINDS[int(rng.choice(len(KINDS), p=KIND_WEIGHTS))]
    if kind not in KINDS:
        raise ValueError(f"unknown scene kind {kind!r}; choose from {KINDS}")
    cv = _Canvas(w, h, rng)
    background = _paint(rng, sky=kind == "facade")
    if kind in ("room", "corridor"):
        _room(cv, corridor=kind == "corridor")
    elif kind == "facade":
        _facade(cv)
    else:
        _shapes(cv)
    _distractors(cv)
    image, ids, means = _compose(cv, background)
    lines = _ground_truth(cv, ids, means, min_contrast, min_length, split_t_junctions)
    image = _camera(rng, image)
    # The generator works with pixel centres at integers; tplsd's convention has them at + 0.5.
    return Scene(image, (lines + 0.5).astype(np.float32), kind, int(seed))


# ---------------------------------------------------------------------------------------------
# Paint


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


# ---------------------------------------------------------------------------------------------
# Geometry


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


@dataclass
class _Camera:
    rot: np.ndarray
    pos: np.ndarray
    f: float
    cx: float
    cy: float
    near: float = 0.05

    def polygon(self, pts3, real=None):
        """World polygon -> image polygon, clipped against the near plane (clip edges not real)."""
        pc = (np.asarray(pts3, np.float64) - self.pos) @ self.rot.T
        real = np.ones(len(pc), bool) if real is None else np.asarray(real, bool)
        pc, real = _clip_halfplane(pc, real, lambda p: p[:, 2] - self.near)
        if len(pc) < 3:
            return None, None
        uv = np.stack([self.f * pc[:, 0] / pc[:, 2] + self.cx, self.f * pc[:, 1] / pc[:, 2] + self.cy], 1)
        return uv, real


def _rotation(yaw, pitch, roll):
    cy, sy, cp, sp, cr, sr = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    ry = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
    rz = np.array([[cr, sr, 0], [-sr, cr, 0], [0, 0, 1]])
    return rz @ rx @ ry


def _camera_for(cv: _Canvas, yaw, pitch, roll, pos, fov_deg) -> _Camera:
    f = 0.5 * cv.w / math.tan(math.radians(fov_deg) / 2)
    return _Camera(_rotation(yaw, pitch, roll), np.asarray(pos, np.float64), f, (cv.w - 1) / 2, (cv.h - 1) / 2)


def _quad(origin, u, v):
    o, u, v = (np.asarray(a, np.float64) for a in (origin, u, v))
    return np.array([o, o + u, o + u + v, o + v])


def _shade(paint: _Paint, normal, light) -> _Paint:
    lam = 0.55 + 0.45 * abs(float(np.dot(normal, light)))
    paint.shade = lam
    return paint


def _add3(cv: _Canvas, cam: _Camera, pts3, paint, real=None) -> int:
    uv, flags = cam.polygon(pts3, real)
    if uv is None:
        return -1
    return cv.face(uv, paint, flags)


def _box_faces(lo, hi):
    """The six faces of an axis-aligned box, each ``(corners, outward normal)``."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return [
        (_quad((x0, y0, z0), (0, 0, z1 - z0), (0, y1 - y0, 0)), np.array([-1.0, 0, 0])),
        (_quad((x1, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)), np.array([1.0, 0, 0])),
        (_quad((x0, y0, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)), np.array([0, -1.0, 0])),
        (_quad((x0, y1, z0), (0, 0, z1 - z0), (x1 - x0, 0, 0)), np.array([0, 1.0, 0])),
        (_quad((x0, y0, z0), (0, y1 - y0, 0), (x1 - x0, 0, 0)), np.array([0, 0, -1.0])),
        (_quad((x0, y0, z1), (x1 - x0, 0, 0), (0, y1 - y0, 0)), np.array([0, 0, 1.0])),
    ]


def _add_box(cv, cam, lo, hi, light, paint=None, turn=0.0, pivot=None):
    """An axis-aligned box (optionally turned about the vertical through ``pivot``), front faces only."""
    rng = cv.rng
    paint = paint or _paint(rng)
    rot = np.array([[math.cos(turn), 0, math.sin(turn)], [0, 1, 0], [-math.sin(turn), 0, math.cos(turn)]])
    pivot = np.zeros(3) if pivot is None else np.asarray(pivot, np.float64)
    for corners, normal in _box_faces(lo, hi):
        corners = (corners - pivot) @ rot.T + pivot
        normal = rot @ normal
        if np.dot(normal, cam.pos - corners.mean(0)) <= 0:
            continue  # back face
        p = _Paint(**{**paint.__dict__})
        _add3(cv, cam, corners, _shade(p, normal, light))


# ---------------------------------------------------------------------------------------------
# Scenes


def _room(cv: _Canvas, corridor: bool) -> None:
    rng = cv.rng
    wl, wr = (rng.uniform(0.6, 1.3, 2) if corridor else rng.uniform(1.2, 5.0, 2))
    floor, ceil = rng.uniform(1.2, 1.8), rng.uniform(0.8, 1.6)
    depth = rng.uniform(8, 30) if corridor else rng.uniform(2.5, 10)
    back = rng.uniform(0.5, 2.5)
    yaw = rng.uniform(-0.25, 0.25) if corridor else rng.uniform(-0.7, 0.7)
    cam = _camera_for(cv, yaw, rng.uniform(-0.3, 0.3), rng.normal(0, 0.05), (0, 0, 0), rng.uniform(55, 95))
    light = np.array([rng.normal(), -1.0, rng.normal()])
    light /= np.linalg.norm(light)
    wall = _paint(rng)
    walls = {
        "left": (_quad((-wl, -ceil, -back), (0, 0, depth + back), (0, floor + ceil, 0)), np.array([1.0, 0, 0])),
        "right": (_quad((wr, -ceil, -back), (0, floor + ceil, 0), (0, 0, depth + back)), np.array([-1.0, 0, 0])),
        "front": (_quad((-wl, -ceil, depth), (wl + wr, 0, 0), (0, floor + ceil, 0)), np.array([0, 0, -1.0])),
        "back": (_quad((-wl, -ceil, -back), (0, floor + ceil, 0), (wl + wr, 0, 0)), np.array([0, 0, 1.0])),
    }
    floor_id = _add3(cv, cam, _quad((-wl, floor, -back), (0, 0, depth + back), (wl + wr, 0, 0)),
                     _shade(_paint(rng), np.array([0, -1.0, 0]), light))
    _add3(cv, cam, _quad((-wl, -ceil, -back), (wl + wr, 0, 0), (0, 0, depth + back)),
          _shade(_paint(rng, base=np.full(3, rng.uniform(0.6, 0.95))), np.array([0, 1.0, 0]), light))
    for corners, normal in walls.values():
        p = wall if rng.random() < 0.7 else _paint(rng)
        _add3(cv, cam, corners, _shade(_Paint(**{**p.__dict__}), normal, light))
    if rng.random() < 0.5:  # skirting board along the side walls
        hb = rng.uniform(0.05, 0.15)
        sk = _paint(rng)
        for x, n in ((-wl + 0.005, 1.0), (wr - 0.005, -1.0)):
            _add3(cv, cam, _quad((x, floor - hb, -back), (0, 0, depth + back), (0, hb, 0)),
                  _shade(_Paint(**{**sk.__dict__}), np.array([n, 0, 0]), light))
    if rng.random() < 0.5:  # ceiling lights
        for _ in range(rng.integers(1, 4)):
            x, z = rng.uniform(-wl + 0.3, wr - 0.6), rng.uniform(0.5, depth - 0.6)
            _add3(cv, cam, _quad((x, -ceil + 0.005, z), (rng.uniform(0.2, 0.6), 0, 0), (0, 0, rng.uniform(0.2, 1.2))),
                  _paint(rng, base=np.full(3, rng.uniform(0.9, 1.0))))
    # Doors, windows, frames, tiles and shelves on the walls.
    for name in ("left", "right", "front"):
        length = depth if name != "front" else wl + wr
        for _ in range(rng.integers(0, 4 if not corridor else 7)):
            _wall_item(cv, cam, name, wl, wr, floor, ceil, depth, length, light)
    # Furniture, far to near.
    items = []
    for _ in range(rng.integers(0, 6 if not corridor else 2)):
        sx, sz, sy = rng.uniform(0.3, 1.6), rng.uniform(0.3, 1.2), rng.uniform(0.3, min(1.9, floor + ceil - 0.1))
        sx = min(sx, 0.8 * (wl + wr))
        x = rng.uniform(-wl, wr - sx)
        z = rng.uniform(0.8, max(depth - sz, 1.0))
        items.append((np.hypot(x + sx / 2, z + sz / 2), x, z, sx, sy, sz))
    for _, x, z, sx, sy, sz in sorted(items, reverse=True):
        turn = rng.normal(0, 0.4) if rng.random() < 0.3 else 0.0
        pivot = (x + sx / 2, 0, z + sz / 2)
        if floor_id > 0:  # soft shadow on the floor, away from the light
            off = -light[[0, 2]] * sy * 0.4
            fp = cam.polygon(_quad((x + off[0], floor - 0.001, z + off[1]), (sx * 1.1, 0, 0), (0, 0, sz * 1.1)))[0]
            if fp is not None:
                cv.shadows.append((fp, floor_id))
        style = rng.random()
        if style < 0.25 and sy > 0.5:  # table: top and four legs
            t, leg = rng.uniform(0.03, 0.08), rng.uniform(0.03, 0.08)
            p = _paint(rng)
            for lx, lz in ((x, z), (x + sx - leg, z), (x, z + sz - leg), (x + sx - leg, z + sz - leg)):
                _add_box(cv, cam, (lx, floor - sy, lz), (lx + leg, floor, lz + leg), light, p, turn, pivot)
            _add_box(cv, cam, (x, floor - sy - t, z), (x + sx, floor - sy, z + sz), light, p, turn, pivot)
        else:
            _add_box(cv, cam, (x, floor - sy, z), (x + sx, floor, z + sz), light, None, turn, pivot)
            if style > 0.7 and turn == 0.0:  # cabinet: drawer fronts on the face toward the camera
                n = int(rng.integers(2, 5))
                p = _paint(rng)
                for k in range(n):
                    y0 = floor - sy + k * sy / n + 0.02
                    _add3(cv, cam, _quad((x + 0.03, y0, z - 0.003), (sx - 0.06, 0, 0), (0, sy / n - 0.04, 0)),
                          _shade(_Paint(**{**p.__dict__}), np.array([0, 0, -1.0]), light))


def _wall_item(cv, cam, name, wl, wr, floor, ceil, depth, length, light):
    rng = cv.rng
    kind = rng.choice(["door", "window", "frame", "tiles", "shelf"], p=[0.2, 0.25, 0.3, 0.1, 0.15])
    height = floor + ceil
    if kind == "door":
        iw, ih, b = rng.uniform(0.7, 1.1), min(rng.uniform(1.9, 2.2), height - 0.05), 0.0
    elif kind == "tiles":
        iw, ih, b = rng.uniform(0.6, 2.0), rng.uniform(0.4, 1.5), rng.uniform(0.0, 0.9)
    else:
        iw, ih = rng.uniform(0.3, 1.6), rng.uniform(0.3, 1.3)
        b = rng.uniform(0.4, max(0.45, height - ih - 0.1))
    if iw >= length - 0.1 or ih >= height:
        return
    s = rng.uniform(0.05, length - iw - 0.05)
    top = floor - b - ih  # y of the item's top edge

    def rect(s0, y0, a, bh, eps, paint):
        if name == "left":
            o, u, v, n = (-wl + eps, y0, s0), (0, 0, a), (0, bh, 0), (1.0, 0, 0)
        elif name == "right":
            o, u, v, n = (wr - eps, y0, depth - s0 - a), (0, 0, a), (0, bh, 0), (-1.0, 0, 0)
        else:
            o, u, v, n = (-wl + s0, y0, depth - eps), (a, 0, 0), (0, bh, 0), (0, 0, -1.0)
        return _add3(cv, cam, _quad(o, u, v), _shade(_Paint(**{**paint.__dict__}), np.array(n), light))

    if kind == "tiles":
        n_u, n_v = max(1, int(iw / rng.uniform(0.15, 0.4))), max(1, int(ih / rng.uniform(0.15, 0.4)))
        base = _paint(rng)
        for i in range(n_u):
            for j in range(n_v):
                p = _Paint(**{**base.__dict__})
                p.color = (base.color * rng.uniform(0.85, 1.15)).clip(0, 1)
                rect(s + i * iw / n_u, top + j * ih / n_v, iw / n_u * 0.97, ih / n_v * 0.97, 0.004, p)
        return
    if kind == "shelf":
        t = rng.uniform(0.02, 0.05)
        p = _paint(rng)
        rect(s, top, iw, t, 0.004, p)  # the front edge, seen from inside the room
        return
    fw = rng.uniform(0.03, 0.1)
    rect(s - fw, top - fw, iw + 2 * fw, ih + fw * (1 if kind == "door" else 2), 0.003, _paint(rng))
    inner = _paint(rng)
    if kind == "window":
        inner = _paint(rng, base=np.array([0.5, 0.65, 0.85]) * rng.uniform(0.4, 1.1))
    rect(s, top, iw, ih, 0.006, inner)
    if kind == "window" and rng.random() < 0.6:  # mullions
        mp = _paint(rng)
        m = rng.uniform(0.02, 0.04)
        rect(s + iw / 2 - m / 2, top, m, ih, 0.008, mp)
        if rng.random() < 0.5:
            rect(s, top + ih / 2 - m / 2, iw, m, 0.009, mp)
    if kind == "door" and rng.random() < 0.6:  # panels
        pp = _paint(rng)
        for k in range(2):
            rect(s + 0.12 * iw, top + 0.1 * ih + k * 0.45 * ih, 0.76 * iw, 0.35 * ih, 0.008, pp)


def _facade(cv: _Canvas) -> None:
    rng = cv.rng
    dist = rng.uniform(6, 25)
    yaw = rng.uniform(-0.8, 0.8)
    cam = _camera_for(cv, yaw, rng.uniform(-0.35, 0.05), rng.normal(0, 0.04), (0, 0, 0), rng.uniform(50, 85))
    light = np.array([rng.normal(), -1.0, rng.normal()])
    light /= np.linalg.norm(light)
    ground = 1.6
    _add3(cv, cam, _quad((-200, ground, 0.5), (400, 0, 0), (0, 0, 300)), _shade(_paint(rng), np.array([0, -1.0, 0]), light))
    for b in range(int(rng.integers(1, 4))):
        x0 = rng.uniform(-25, 5) + b * 8
        wdt, hgt, dpt = rng.uniform(8, 30), rng.uniform(6, 40), rng.uniform(6, 20)
        z0 = dist + b * rng.uniform(0, 10)
        wall = _paint(rng)
        # front and side walls: a box seen from outside
        _add_box(cv, cam, (x0, ground - hgt, z0), (x0 + wdt, ground, z0 + dpt), light, wall)
        floors, cols = int(hgt / rng.uniform(2.8, 4.0)), int(wdt / rng.uniform(2.0, 4.0))
        ww, wh = rng.uniform(0.8, 1.6), rng.uniform(1.0, 1.8)
        frame, glass = _paint(rng), _paint(rng, base=np.array([0.45, 0.55, 0.7]) * rng.uniform(0.5, 1.1))
        for i in range(cols):
            for j in range(floors):
                cx = x0 + (i + 0.5) * wdt / cols - ww / 2
                cy = ground - hgt + (j + 0.5) * hgt / floors - wh / 2
                if rng.random() < 0.1:
                    continue
                f = rng.uniform(0.06, 0.15)
                _add3(cv, cam, _quad((cx - f, cy - f, z0 - 0.01), (ww + 2 * f, 0, 0), (0, wh + 2 * f, 0)),
                      _shade(_Paint(**{**frame.__dict__}), np.array([0, 0, -1.0]), light))
                _add3(cv, cam, _quad((cx, cy, z0 - 0.02), (ww, 0, 0), (0, wh, 0)),
                      _shade(_Paint(**{**glass.__dict__}), np.array([0, 0, -1.0]), light))


def _shapes(cv: _Canvas) -> None:
    rng = cv.rng
    w, h = cv.w, cv.h
    s = min(w, h)
    _textured_background(cv)
    for _ in range(int(rng.integers(3, 12))):
        kind = rng.choice(["polygon", "star", "cube", "checkerboard", "stripes", "stroke"],
                          p=[0.3, 0.12, 0.18, 0.12, 0.12, 0.16])
        c = rng.uniform([0.1 * w, 0.1 * h], [0.9 * w, 0.9 * h])
        r = s * rng.uniform(0.06, 0.3)
        if kind == "polygon":
            n = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * math.pi, n))
            rad = r * rng.uniform(0.5, 1.0, n)
            cv.face(c + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], 1), _paint(rng))
        elif kind == "star":
            n = int(rng.integers(4, 8))
            ang = rng.uniform(0, 2 * math.pi) + np.arange(2 * n) * math.pi / n
            rad = np.where(np.arange(2 * n) % 2 == 0, r, r * rng.uniform(0.3, 0.6))
            cv.face(c + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], 1), _paint(rng))
        elif kind == "cube":
            a = rng.uniform(0, 2 * math.pi)
            vs = [r * rng.uniform(0.6, 1.0) * np.array([math.cos(a + k * 2 * math.pi / 3), math.sin(a + k * 2 * math.pi / 3)])
                  for k in range(3)]
            base = _paint(rng)
            for k in range(3):
                u, v = vs[k], vs[(k + 1) % 3]
                p = _Paint(**{**base.__dict__})
                p.shade = 0.5 + 0.25 * k
                cv.face(np.array([c, c + u, c + u + v, c + v]), p)
        elif kind in ("checkerboard", "stripes"):
            hm = _random_homography(rng, c, r)
            n, m = (int(rng.integers(2, 7)), int(rng.integers(2, 7))) if kind == "checkerboard" else (int(rng.integers(3, 9)), 1)
            pa, pb = _paint(rng), _paint(rng)
            for i in range(n):
                for j in range(m):
                    if kind == "stripes" and i % 2:
                        continue
                    q = np.array([[i, j], [i + 1, j], [i + 1, j + 1], [i, j + 1]], np.float64) / [n, m] - 0.5
                    cv.face(_apply_h(hm, q), pa if (i + j) % 2 == 0 else pb)
        else:
            p0 = c
            p1 = c + r * 2 * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
            cv.stroke(p0, p1, rng.uniform(1.0, 2.5), _paint(rng))


def _textured_background(cv):
    """A few large panels behind the shapes, as in SOLD2's synthetic images."""
    rng = cv.rng
    if rng.random() < 0.5:
        x = rng.uniform(0.2, 0.8) * cv.w
        cv.face([(x, -1), (cv.w + 1, -1), (cv.w + 1, cv.h + 1), (x + rng.normal(0, 0.2) * cv.w, cv.h + 1)], _paint(rng))


def _random_homography(rng, c, r):
    src = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    a = rng.uniform(0, 2 * math.pi)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = c + (src * 2 * r * rng.uniform(0.7, 1.3, 2)) @ rot.T + rng.normal(0, 0.15 * r, (4, 2))
    rows = []
    for (x, y), (u, v) in zip(src, dst):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    return np.linalg.svd(np.array(rows))[2][-1].reshape(3, 3)


def _apply_h(hm, pts):
    p = np.c_[pts, np.ones(len(pts))] @ hm.T
    return p[:, :2] / p[:, 2:]


def _distractors(cv: _Canvas) -> None:
    """Things that are not straight lines: curves, circles, blobs and text-like marks."""
    rng = cv.rng
    s = min(cv.w, cv.h)
    for _ in range(int(rng.poisson(2.5))):
        kind = str(rng.choice(["ellipse", "arc", "curve", "blob", "text"]))
        c = rng.uniform([0, 0], [cv.w, cv.h])
        r = s * rng.uniform(0.02, 0.15)
        cv.distractors.append((kind, c, r, rng.uniform(0, 2 * math.pi), rng.uniform(1, 3), _paint(rng),
                               int(rng.integers(0, 1 << 30))))


# ---------------------------------------------------------------------------------------------
# Rendering


def _compose(cv: _Canvas, background: _Paint):
    """Draw the ID map at 2x, colour it from the paints, add shadows, downsample to 1x."""
    rng = cv.rng
    W2, H2 = 2 * cv.w, 2 * cv.h
    idimg = Image.new("I", (W2, H2), 0)
    draw = ImageDraw.Draw(idimg)
    for i, poly in enumerate(cv.polys):
        if poly is not None:
            draw.polygon([(2 * x + 0.5, 2 * y + 0.5) for x, y in poly], fill=i + 1)
        else:
            for line, width, sid in cv.strokes:
                if sid == i + 1:
                    draw.line([(2 * x + 0.5, 2 * y + 0.5) for x, y in line], fill=sid, width=max(1, round(2 * width)))
    for k, (kind, c, r, a, width, _, seed) in enumerate(cv.distractors):
        _draw_distractor(draw, kind, 2 * c + 0.5, 2 * r, a, max(1, round(2 * width)), DISTRACTOR + k, seed)
    ids = np.asarray(idimg, dtype=np.int64)

    fields = [_noise(rng, (H2, W2), 5), _noise(rng, (H2, W2), 24), rng.standard_normal((H2, W2), np.float32)]
    out = np.empty((H2, W2, 3), np.float32)
    flat = ids.ravel()
    order = np.argsort(flat, kind="stable")
    uniq, start = np.unique(flat[order], return_index=True)
    bounds = np.r_[start, len(flat)]
    means = {}  # mean colour of each surface, for the contrast test
    paints = {0: background, **{i + 1: p for i, p in enumerate(cv.paints)}}
    for k, (*_, paint, _seed) in enumerate(cv.distractors):
        paints[DISTRACTOR + k] = paint
    for n, sid in enumerate(uniq):
        idx = order[bounds[n]:bounds[n + 1]]
        p = paints[int(sid)]
        x = ((idx % W2).astype(np.float32) - 0.5) / 2  # 1x coordinates of the 2x pixel centres
        y = ((idx // W2).astype(np.float32) - 0.5) / 2
        col = _evaluate(p, x, y, [f.ravel()[idx] for f in fields])
        out.reshape(-1, 3)[idx] = col
        means[int(sid)] = col.mean(0)
    for poly, receiver in cv.shadows:
        mask = Image.new("L", (W2, H2), 0)
        ImageDraw.Draw(mask).polygon([(2 * x + 0.5, 2 * y + 0.5) for x, y in poly], fill=255)
        m = np.asarray(mask.filter(ImageFilter.GaussianBlur(rng.uniform(4, 14))), np.float32) / 255
        out *= 1 - rng.uniform(0.25, 0.5) * (m * (ids == receiver))[..., None]
    img = out.reshape(cv.h, 2, cv.w, 2, 3).mean((1, 3))
    return img.clip(0, 1), ids, means


def _evaluate(p: _Paint, x, y, fields):
    coarse, medium, fine = fields
    v = 1 + p.grad[0] * (x - x.mean()) + p.grad[1] * (y - y.mean()) + p.coarse * coarse + p.medium * medium
    if p.pattern == "wood":
        u = x * math.cos(p.angle) + y * math.sin(p.angle)
        v = v + p.amp * np.sin(2 * math.pi * u / p.period + 3 * medium)
    elif p.pattern == "brick":
        row = np.floor(y / p.period)
        u = x + (row % 2) * p.period
        mortar = (np.mod(y, p.period) < 1.0) | (np.mod(u, 2 * p.period) < 1.0)
        v = v - p.amp * mortar
    elif p.pattern == "speckle":
        v = v + 3 * p.fine * fine
    return p.color.astype(np.float32)[None] * (v * p.shade)[:, None] + p.fine * fine[:, None]


def _noise(rng, shape, cells):
    g = rng.normal(0, 1, (cells, cells)).astype(np.float32)
    im = Image.fromarray(g, mode="F").resize((shape[1], shape[0]), Image.BICUBIC)
    a = np.asarray(im, np.float32)
    return a / (a.std() + 1e-9)


def _draw_distractor(draw, kind, c, r, a, width, fill, seed):
    rng = np.random.default_rng(seed)
    if kind == "ellipse":
        e = rng.uniform(0.4, 1.0)
        box = [c[0] - r, c[1] - r * e, c[0] + r, c[1] + r * e]
        if rng.random() < 0.5:
            draw.ellipse(box, fill=fill)
        else:
            draw.ellipse(box, outline=fill, width=width)
    elif kind == "arc":
        start = rng.uniform(0, 360)
        draw.arc([c[0] - r, c[1] - r, c[0] + r, c[1] + r], start, start + rng.uniform(60, 300), fill=fill, width=width)
    elif kind == "curve":
        t = np.linspace(0, 1, 40)[:, None]
        p = c + rng.normal(0, r, (4, 2))
        b = ((1 - t) ** 3) * p[0] + 3 * ((1 - t) ** 2) * t * p[1] + 3 * (1 - t) * t * t * p[2] + t ** 3 * p[3]
        draw.line([tuple(q) for q in b], fill=fill, width=width, joint="curve")
    elif kind == "blob":
        ang = np.linspace(0, 2 * math.pi, 48, endpoint=False)
        rad = r * (1 + 0.3 * np.sin(ang * rng.integers(2, 5) + rng.uniform(0, 6)) + 0.1 * np.sin(ang * 7))
        draw.polygon([(c[0] + math.cos(t) * q, c[1] + math.sin(t) * q) for t, q in zip(ang, rad)], fill=fill)
    else:
        letters = "abcdefghijkmnopqrstuvwxyzAEGKMRSW0123456789&@%"
        text = "".join(rng.choice(list(letters), int(rng.integers(2, 9))))
        draw.text(tuple(c), text, fill=fill, font=_font(max(8, int(r))))


_FONTS: dict = {}


def _font(size: int):
    if size not in _FONTS:
        try:
            _FONTS[size] = ImageFont.load_default(size)
        except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
            _FONTS[size] = ImageFont.load_default()
    return _FONTS[size]


def _camera(rng, img):
    """Lighting falloff, colour shift, blur, sensor noise and JPEG artefacts, on a [0, 1] image."""
    h, w, _ = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.5 * (w * w + h * h))
    img = img * (1 - rng.uniform(0, 0.5) * r2)[..., None]
    img = img * rng.uniform(0.8, 1.2, 3) * rng.uniform(0.6, 1.3) + rng.uniform(-0.05, 0.05)
    pil = Image.fromarray((img.clip(0, 1) * 255 + 0.5).astype(np.uint8))
    if rng.random() < 0.7:
        pil = pil.filter(ImageFilter.GaussianBlur(rng.uniform(0.3, 1.3)))
    a = np.asarray(pil, np.float64)
    a = a + rng.normal(0, rng.uniform(0, 6), a.shape) + np.sqrt(a.clip(0)) * rng.normal(0, rng.uniform(0, 0.5), a.shape)
    pil = Image.fromarray(a.clip(0, 255).round().astype(np.uint8))
    if rng.random() < 0.5:
        buf = io.BytesIO()
        pil.save(buf, "JPEG", quality=int(rng.integers(35, 95)))
        pil = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    return np.asarray(pil).copy()


# ---------------------------------------------------------------------------------------------
# Ground truth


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


# ---------------------------------------------------------------------------------------------
# Writing a dataset


def write_dataset(out: os.PathLike, count: int, size=320, *, seed: int = 0, split: str = "train",
                  kinds: Optional[Sequence[str]] = None, progress: bool = True,
                  split_t_junctions: bool = False) -> Path:
    """Render scenes ``seed .. seed + count - 1`` into ``out/images/*.png`` and their segments into
    ``out/{split}.json`` in the Wireframe (L-CNN) layout: a list of ``{"filename", "width",
    "height", "lines": [[x1, y1, x2, y2], ...]}``. Returns the JSON path. ``split_t_junctions`` as
    in :func:`render`."""
    from tqdm.auto import tqdm

    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    records = []
    for k in tqdm(range(count), desc="synth", unit="img", disable=not progress):
        kind = None if not kinds else kinds[k % len(kinds)]
        s = render(seed + k, size, kind, split_t_junctions=split_t_junctions)
        name = f"synth_{seed + k:07d}.png"
        Image.fromarray(s.image).save(out / "images" / name)
        h, w = s.image.shape[:2]
        records.append({"filename": name, "width": w, "height": h, "kind": s.kind,
                        "lines": np.round(s.lines.astype(np.float64), 3).tolist()})
    path = out / f"{split}.json"
    path.write_text(json.dumps(records))
    return path
