"""Compositing and degradation: the ID map and colours, textures, shadows, blur, noise, JPEG."""

from __future__ import annotations

import io
import math

import numpy as np
from PIL import Image, ImageDraw, ImageFilter, ImageFont

from .canvas import DISTRACTOR, _Canvas, _Paint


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
