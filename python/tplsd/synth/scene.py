"""A scene: `render`, its kinds and the `Scene` it returns."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple, Union

import numpy as np

from .canvas import _Canvas, _paint
from .compose import _camera, _compose
from .scenes import _distractors, _facade, _room, _shapes
from .truth import _ground_truth

KINDS = ("room", "corridor", "facade", "shapes")
#: How often each kind is drawn when ``kind`` is not given.
KIND_WEIGHTS = (0.35, 0.15, 0.15, 0.35)


@dataclass
class Scene:
    """A rendered image ``(H, W, 3)`` uint8 and its segments ``(N, 4)`` float32 ``x1, y1, x2, y2``."""

    image: np.ndarray
    lines: np.ndarray
    kind: str
    seed: int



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
