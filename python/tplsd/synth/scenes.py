"""Scene builders: rooms and corridors, facades, simple shapes, distractors."""

from __future__ import annotations

import math

import numpy as np

from .canvas import _Canvas, _Paint, _paint
from .geometry import _add3, _add_box, _camera_for, _quad, _shade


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
