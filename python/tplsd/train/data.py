"""Training data: datasets of images with line ground truth, augmentation, and the TP-LSD targets.

Sources:

- :class:`SynthDataset`: scenes rendered on the fly by :mod:`tplsd.synth` (deterministic per index
  and epoch, so every epoch sees new scenes and a resumed run sees the same ones);
- :class:`LineDataset`: a ground-truth file or folder readable by :func:`tplsd.io.load_ground_truth`
  (the Wireframe layouts of L-CNN and HAWP, ``tplsd synth`` output, a YorkUrban folder) with its
  images.

Every sample is augmented (flips, rotation, scaling; :class:`Augment`), resized to the model input
ignoring the aspect ratio, with the lines moved the same way, clipped to the image and dropped when
shorter than ``min_length``; then preprocessed as :class:`tplsd.Detector` does and encoded into the
targets by the Rust :func:`tplsd.encode`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from PIL import Image

from .. import _core
from ..decoding import encode
from ..io import load_ground_truth
from ..synth import clip_lines, render, rescale_lines


@dataclass
class Augment:
    """Random flips, rotation and scaling, applied to the image and its lines together.

    ``rotate``: the largest rotation in degrees; ``scale``: the zoom range (1 = the whole image;
    zooming in crops). Rotation also zooms in just enough that no empty corner shows, so no edge
    without ground truth appears. ``rot90``: also rotate by multiples of 90 degrees (square inputs).
    """

    hflip: float = 0.5
    vflip: float = 0.5
    rot90: bool = False
    rotate: float = 0.0
    scale: Tuple[float, float] = (1.0, 1.0)
    min_length: float = 4.0

    def __call__(self, image: np.ndarray, lines: np.ndarray, rng: np.random.Generator):
        h, w = image.shape[:2]
        lines = np.asarray(lines, np.float64).reshape(-1, 4).copy()
        if rng.random() < self.hflip:
            image = image[:, ::-1]
            lines[:, [0, 2]] = (w - 1) - lines[:, [0, 2]]
        if rng.random() < self.vflip:
            image = image[::-1]
            lines[:, [1, 3]] = (h - 1) - lines[:, [1, 3]]
        if self.rot90 and h == w:
            k = int(rng.integers(0, 4))
            for _ in range(k):  # 90 degrees counter-clockwise: (x, y) -> (y, w - 1 - x)
                image = np.rot90(image)
                lines = np.stack([lines[:, 1], (w - 1) - lines[:, 0], lines[:, 3], (w - 1) - lines[:, 2]], 1)
        angle = math.radians(rng.uniform(-self.rotate, self.rotate)) if self.rotate > 0 else 0.0
        zoom = rng.uniform(*self.scale)
        if angle == 0.0 and zoom == 1.0:
            return np.ascontiguousarray(image), clip_lines(lines, w, h, self.min_length)
        return affine(np.ascontiguousarray(image), lines, angle, zoom, rng, self.min_length)


def affine(image: np.ndarray, lines: np.ndarray, angle: float, zoom: float, rng, min_length: float):
    """Rotate by ``angle`` (radians) about a point and zoom by at least ``zoom``, keeping the output
    inside the source image; returns the warped image (same size) and the moved, clipped lines."""
    h, w = image.shape[:2]
    c, s = math.cos(angle), math.sin(angle)
    # The zoom that keeps the rotated output rectangle inside the source.
    need = max((abs(c) * w + abs(s) * h) / w, (abs(s) * w + abs(c) * h) / h)
    z = max(zoom, need)
    # Output pixel q maps to source p = R^T (q - o_c) / z + t, with t the source point at the centre.
    span_x = (w - 1) / 2 * (1 - need / z)
    span_y = (h - 1) / 2 * (1 - need / z)
    t = np.array([(w - 1) / 2 + rng.uniform(-span_x, span_x), (h - 1) / 2 + rng.uniform(-span_y, span_y)])
    oc = np.array([(w - 1) / 2, (h - 1) / 2])
    rt = np.array([[c, s], [-s, c]]) / z  # source = rt @ (q - oc) + t
    a, b = rt, t - rt @ oc
    img = Image.fromarray(image).transform((w, h), Image.AFFINE, _pil_affine(a, b), resample=Image.BILINEAR)
    inv = np.linalg.inv(a)  # q = inv @ (p - b)
    p = lines.reshape(-1, 2) - b
    q = (p @ inv.T).reshape(-1, 4)
    return np.asarray(img), clip_lines(q, w, h, min_length)


def _pil_affine(a, b):
    """PIL wants, for output pixel (i, j) sampled at its centre (i + 0.5, j + 0.5) in PIL's
    corner-based coordinates, the input point in the same coordinates. Ours are centre-based."""
    # src_c = a @ dst_c + b with centre coordinates; corner coordinates add 0.5 to both sides.
    off = b + 0.5 - a @ np.array([0.5, 0.5])
    return (a[0, 0], a[0, 1], off[0], a[1, 0], a[1, 1], off[1])


def make_sample(image: np.ndarray, lines: np.ndarray, input_size: int, map_size: Optional[int] = None,
                targets: Optional[Dict[str, float]] = None) -> Dict[str, np.ndarray]:
    """Resize to ``input_size`` (aspect ratio ignored, as at inference), preprocess like
    :class:`tplsd.Detector` and encode the targets on ``map_size`` maps (default: the input size)
    with the :func:`tplsd.encode` settings ``targets`` (``sigma``, ``window``, ``along_radius``,
    ``along_weight``; default: the paper's).
    Returns ``image`` ``(3, S, S)`` float32, ``root``, ``disp``, ``disp_mask``, ``line`` and
    ``lines`` (the segments in input pixels)."""
    h, w = image.shape[:2]
    lines = np.asarray(lines, np.float32).reshape(-1, 4)
    s = int(input_size)
    if (w, h) != (s, s):
        lines = rescale_lines(lines, s / w, s / h)
    x = _core.preprocess(np.ascontiguousarray(image), "tplsd", (s, s))[0]
    m = map_size or s
    t = encode(lines, (s, s), (m, m), **(targets or {}))
    return {"image": x, "root": t["root"], "disp": t["disp"], "disp_mask": t["disp_mask"], "line": t["line"],
            "lines": lines}


def collate(batch: List[Dict[str, np.ndarray]]) -> Dict[str, object]:
    """Stack the maps; keep the variable-length ``lines`` as a list."""
    out: Dict[str, object] = {k: torch.from_numpy(np.stack([b[k] for b in batch])) for k in batch[0] if k != "lines"}
    out["lines"] = [b["lines"] for b in batch]
    return out


class SynthDataset(torch.utils.data.Dataset):
    """``length`` rendered scenes per epoch; item ``i`` of epoch ``e`` is scene ``seed + e * length + i``
    (call :meth:`set_epoch`), or scene ``seed + i`` in every epoch when ``fixed`` (a held-out set).
    ``render_size`` is the rendered size (default: the input size); ``map_stride`` the model's
    input-to-output ratio (4 for ``hg``); ``targets`` the encoder settings of :func:`make_sample`;
    ``split_t_junctions`` as in :func:`tplsd.synth.render`."""

    def __init__(self, length: int, input_size: int = 320, *, seed: int = 0, render_size: Optional[int] = None,
                 augment: Optional[Augment] = None, kinds: Optional[Sequence[str]] = None, fixed: bool = False,
                 map_stride: int = 1, targets: Optional[Dict[str, float]] = None, split_t_junctions: bool = False):
        if length < 1:
            raise ValueError(f"a synthetic dataset needs at least one scene, got length={length}")
        self.length, self.input_size, self.seed = int(length), int(input_size), int(seed)
        self.render_size = int(render_size or input_size)
        self.augment, self.kinds, self.fixed = augment, kinds, fixed
        self.map_size = self.input_size // int(map_stride)
        self.targets = dict(targets or {})
        self.split_t_junctions = bool(split_t_junctions)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.length

    def scene_seed(self, i: int) -> int:
        return self.seed + (0 if self.fixed else self.epoch * self.length) + int(i)

    def raw(self, i: int):
        k = self.scene_seed(i)
        kind = None if not self.kinds else self.kinds[k % len(self.kinds)]
        s = render(k, self.render_size, kind, split_t_junctions=self.split_t_junctions)
        return s.image, s.lines, f"synth_{k:07d}.png"

    def __getitem__(self, i: int):
        image, lines, _ = self.raw(i)
        if self.augment is not None:
            image, lines = self.augment(image, lines, np.random.default_rng([self.scene_seed(i), 1]))
        return make_sample(image, lines, self.input_size, self.map_size, self.targets)


class LineDataset(torch.utils.data.Dataset):
    """Images with line ground truth from ``annotations`` (any layout
    :func:`tplsd.io.load_ground_truth` reads). Images are looked up in ``images`` (default: the
    folder ``images`` beside the JSON file, else the JSON file's folder; for YorkUrban, beside each
    ``.mat``). Lines are scaled from the annotation's ``width``/``height`` to the image read.
    ``map_stride`` and ``targets`` as in :class:`SynthDataset`."""

    def __init__(self, annotations: os.PathLike, images: Optional[os.PathLike] = None, input_size: int = 320, *,
                 augment: Optional[Augment] = None, seed: int = 0, map_stride: int = 1,
                 targets: Optional[Dict[str, float]] = None):
        path = Path(annotations)
        self.records = load_ground_truth(path)
        if images is not None:
            self.roots = [Path(images)]
        elif path.is_dir():
            self.roots = [path]
        else:
            self.roots = [path.parent / "images", path.parent]
        self.input_size, self.augment, self.seed, self.epoch = int(input_size), augment, int(seed), 0
        self.map_size = self.input_size // int(map_stride)
        self.targets = dict(targets or {})
        self.paths = [self._find(r["filename"]) for r in self.records]
        missing = [r["filename"] for r, p in zip(self.records, self.paths) if p is None]
        if missing:
            raise _core.TplsdIOError(f"{path}: {len(missing)} image(s) not found under "
                                     f"{', '.join(map(str, self.roots))}, e.g. {missing[0]!r}")

    def _find(self, name: str) -> Optional[Path]:
        for root in self.roots:
            if (root / name).is_file():
                return root / name
        for root in self.roots:  # YorkUrban keeps each image in a folder of its own
            hits = sorted(root.rglob(Path(name).name)) if root.is_dir() else []
            if hits:
                return hits[0]
        return None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.records)

    def raw(self, i: int):
        r, p = self.records[i], self.paths[i]
        try:
            with Image.open(p) as im:
                image = np.asarray(im.convert("RGB"))
        except OSError as e:
            raise _core.ImageError(f"{p}: cannot read image: {e}") from None
        lines = np.asarray(r["lines"], np.float64).reshape(-1, 4)
        h, w = image.shape[:2]
        if (r["width"], r["height"]) != (w, h):
            lines = rescale_lines(lines, w / r["width"], h / r["height"])
        return image, lines, r["filename"]

    def __getitem__(self, i: int):
        image, lines, _ = self.raw(i)
        if self.augment is not None:
            image, lines = self.augment(image, lines, np.random.default_rng([self.seed, self.epoch, int(i)]))
        return make_sample(image, lines, self.input_size, self.map_size, self.targets)


class EpochSampler(torch.utils.data.Sampler):
    """Shuffled indices, the same for a given ``(seed, epoch)``, split across ``world`` processes
    (rank ``r`` takes every ``world``-th), starting at position ``start`` of this rank's share (to
    resume mid-epoch). Drops the tail so that every rank gets the same count."""

    def __init__(self, n: int, *, seed: int = 0, shuffle: bool = True, rank: int = 0, world: int = 1):
        self.n, self.seed, self.shuffle, self.rank, self.world = n, seed, shuffle, rank, world
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = int(epoch), int(start)

    def indices(self) -> List[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        per = self.n // self.world
        return order[self.rank:per * self.world:self.world]

    def __iter__(self):
        return iter(self.indices()[self.start:])

    def __len__(self) -> int:
        return max(0, self.n // self.world - self.start)
