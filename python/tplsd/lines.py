"""Segment arrays ``(N, 4)`` as ``x1, y1, x2, y2`` and tplsd's one coordinate convention.

**Coordinates.** The origin is the top-left corner of the image, x points right, y down, in
pixels. Pixel ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``, so its centre is ``(i + 0.5, j + 0.5)``
and an image of ``W x H`` pixels spans ``[0, W] x [0, H]``. Resizing an image by ``(sx, sy)`` maps
a point to ``(x * sx, y * sy)`` (the convention of OpenCV's ``resize``, of the TP-LSD and M-LSD
decoders and of the sAP evaluator's 128-pixel frame). The decoder's maps follow it too: map
pixel ``(c, r)`` stands for the map point ``(c, r)``, which ``scale`` takes to the image
(``crates/tplsd-core/src/segment.rs``).

Everything in tplsd uses this: :func:`tplsd.encode` and :func:`tplsd.decode`, the training data
pipeline (:func:`rescale_lines`, :func:`clip_lines` and the augmentation), the synthetic
generator's ground truth and the readers, which take the files' coordinates as they are.

>>> import numpy as np
>>> rescale_lines(np.array([[0.0, 10.0, 640.0, 10.0]]), 0.5, 0.5).tolist()
[[0.0, 5.0, 320.0, 5.0]]
>>> clip_lines(np.array([[-10.0, 5.0, 50.0, 5.0]]), 32, 16).tolist()
[[0.0, 5.0, 32.0, 5.0]]
"""

from __future__ import annotations

import numpy as np


def rescale_lines(lines: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Segments ``(N, 4)`` of an image resized by ``(sx, sy)``: ``x' = x * sx``, ``y' = y * sy``."""
    lines = np.asarray(lines)
    return lines * np.array([sx, sy, sx, sy], lines.dtype)


def clip_lines(lines: np.ndarray, w: float, h: float, min_length: float = 0.0, *, return_index: bool = False):
    """Clip segments ``(N, 4)`` to the image ``[0, w] x [0, h]`` (vectorised Liang-Barsky) and
    drop those shorter than ``min_length`` afterwards; ``return_index`` also returns the indices
    of the segments kept. The segments come back as float64, the precision they are clipped in,
    with or without the indices (cast them where float32 is wanted)."""
    lines = np.asarray(lines, np.float64).reshape(-1, 4)
    p, d = lines[:, :2], lines[:, 2:] - lines[:, :2]
    t0, t1 = np.zeros(len(lines)), np.ones(len(lines))
    for k, hi in ((0, w), (1, h)):
        with np.errstate(divide="ignore", invalid="ignore"):
            ra, rb = (0 - p[:, k]) / d[:, k], (hi - p[:, k]) / d[:, k]
        lo, up = np.minimum(ra, rb), np.maximum(ra, rb)
        flat = d[:, k] == 0
        inside = (p[:, k] >= 0) & (p[:, k] <= hi)
        lo = np.where(flat, np.where(inside, -np.inf, np.inf), lo)
        up = np.where(flat, np.where(inside, np.inf, -np.inf), up)
        t0, t1 = np.maximum(t0, lo), np.minimum(t1, up)
    keep = t1 > t0
    t0, t1 = np.where(keep, t0, 0.0), np.where(keep, t1, 0.0)
    out = np.concatenate([p + t0[:, None] * d, p + t1[:, None] * d], 1)
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, w)  # float rounding at the border
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, h)
    keep &= np.hypot(out[:, 2] - out[:, 0], out[:, 3] - out[:, 1]) >= min_length
    idx = np.flatnonzero(keep)
    return (out[idx], idx) if return_index else out[idx]


def flip_lines(lines: np.ndarray, w: float, h: float, horizontal: bool) -> np.ndarray:
    """Segments of an image ``w x h`` mirrored left-right (``x' = w - x``) or top-bottom."""
    out = np.array(lines, np.float64).reshape(-1, 4)
    cols, size = ([0, 2], w) if horizontal else ([1, 3], h)
    out[:, cols] = size - out[:, cols]
    return out
