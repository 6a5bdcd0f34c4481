"""Geometry and camera: polygon clipping, a pinhole camera, quads and boxes in 3D."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .canvas import _Canvas, _clip_halfplane, _Paint, _paint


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
