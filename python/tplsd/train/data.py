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
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from PIL import Image

from .. import _core
from ..codec import encode
from ..io import load_ground_truth
from ..lines import clip_lines, flip_lines, rescale_lines
from ..synth import render


@dataclass
class Augment:
    """Random flips, rotation and scaling, applied to the image and its lines together.

    ``rotate``: the largest rotation in degrees; ``scale``: the zoom range (1 = the whole image;
    zooming in crops). Rotation also zooms in just enough that no empty corner shows, so no edge
    without ground truth appears. ``rot90``: also rotate by multiples of 90 degrees (square inputs).
    ``photometric``: the strength of random brightness, contrast, saturation and gamma changes
    (0: off; 0.3 moves each by up to about 30%), with a Gaussian blur or sensor noise one time in
    four each. ``crop``: train on a random ``crop x crop`` window of the model input (0: the whole
    input); the pixel scale stays the one of inference, the cost falls with the area.
    Called with ``return_index=True`` it also returns the indices of the input lines kept.
    """

    hflip: float = 0.5
    vflip: float = 0.5
    rot90: bool = False
    rotate: float = 0.0
    scale: Tuple[float, float] = (1.0, 1.0)
    min_length: float = 4.0
    photometric: float = 0.0
    crop: int = 0

    def __call__(self, image: np.ndarray, lines: np.ndarray, rng: np.random.Generator, *, return_index: bool = False):
        if self.photometric > 0:
            image = photometric(image, self.photometric, rng)
        h, w = image.shape[:2]
        lines = np.asarray(lines, np.float64).reshape(-1, 4).copy()
        if rng.random() < self.hflip:
            image = image[:, ::-1]
            lines = flip_lines(lines, w, h, horizontal=True)
        if rng.random() < self.vflip:
            image = image[::-1]
            lines = flip_lines(lines, w, h, horizontal=False)
        if self.rot90 and h == w:
            k = int(rng.integers(0, 4))
            for _ in range(k):  # 90 degrees counter-clockwise: (x, y) -> (y, w - x)
                image = np.rot90(image)
                lines = np.stack([lines[:, 1], w - lines[:, 0], lines[:, 3], w - lines[:, 2]], 1)
        angle = math.radians(rng.uniform(-self.rotate, self.rotate)) if self.rotate > 0 else 0.0
        zoom = rng.uniform(*self.scale)
        if angle == 0.0 and zoom == 1.0:
            kept, idx = clip_lines(lines, w, h, self.min_length, return_index=True)
            out = (np.ascontiguousarray(image), kept.astype(np.float32), idx)
        else:
            out = affine(np.ascontiguousarray(image), lines, angle, zoom, rng, self.min_length, return_index=True)
        return out if return_index else out[:2]


def photometric(image: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Random brightness, contrast, saturation and gamma (each by up to about ``strength``), then
    a blur or sensor noise one time in four each; uint8 RGB in, uint8 RGB out. Lines do not move."""
    a = image.astype(np.float32) / 255.0
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, 2)
    a = a[..., :3]
    u = lambda: rng.uniform(1 - strength, 1 + strength)  # noqa: E731
    grey = a.mean(2, keepdims=True)
    a = grey + (a - grey) * u()  # saturation
    a = (a - a.mean()) * u() + a.mean()  # contrast
    a = np.clip(a * u(), 0, 1) ** u()  # brightness, gamma
    out = Image.fromarray((a * 255 + 0.5).astype(np.uint8))
    r = rng.random()
    if r < 0.25:
        from PIL import ImageFilter

        out = out.filter(ImageFilter.GaussianBlur(rng.uniform(0.3, 1.2)))
    elif r < 0.5:
        noisy = np.asarray(out, np.float32) + rng.normal(0, rng.uniform(1, 6), (out.height, out.width, 3))
        return noisy.clip(0, 255).round().astype(np.uint8)
    return np.asarray(out)


def affine(image: np.ndarray, lines: np.ndarray, angle: float, zoom: float, rng, min_length: float, *,
           return_index: bool = False):
    """Rotate by ``angle`` (radians) about a point and zoom by at least ``zoom``, keeping the output
    inside the source image; returns the warped image (same size) and the moved, clipped lines
    (and, with ``return_index``, the indices of the lines kept)."""
    h, w = image.shape[:2]
    c, s = math.cos(angle), math.sin(angle)
    # The zoom that keeps the rotated output rectangle inside the source.
    need = max((abs(c) * w + abs(s) * h) / w, (abs(s) * w + abs(c) * h) / h)
    z = max(zoom, need)
    # Output pixel q maps to source p = R^T (q - o_c) / z + t, with t the source point at the centre.
    span_x = w / 2 * (1 - need / z)
    span_y = h / 2 * (1 - need / z)
    t = np.array([w / 2 + rng.uniform(-span_x, span_x), h / 2 + rng.uniform(-span_y, span_y)])
    oc = np.array([w / 2, h / 2])
    rt = np.array([[c, s], [-s, c]]) / z  # source = rt @ (q - oc) + t
    a, b = rt, t - rt @ oc
    # PIL samples output pixel (i, j) at its centre (i + 0.5, j + 0.5) and reads the input at
    # a @ q + b, both in corner-based coordinates: tplsd's convention (tplsd.lines).
    coeffs = (a[0, 0], a[0, 1], b[0], a[1, 0], a[1, 1], b[1])
    img = Image.fromarray(image).transform((w, h), Image.Transform.AFFINE, coeffs, resample=Image.Resampling.BILINEAR)
    inv = np.linalg.inv(a)  # q = inv @ (p - b)
    p = lines.reshape(-1, 2) - b
    q = (p @ inv.T).reshape(-1, 4)
    kept, idx = clip_lines(q, w, h, min_length, return_index=True)
    return (np.asarray(img), kept.astype(np.float32)) + ((idx,) if return_index else ())


def make_sample(image: np.ndarray, lines: np.ndarray, input_size: int, map_size: Optional[int] = None,
                targets: Optional[Dict[str, float]] = None, spec: str = "tplsd", crop: int = 0,
                rng: Optional[np.random.Generator] = None, min_length: float = 4.0,
                scores: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
    """Resize to ``input_size`` (aspect ratio ignored, as at inference), preprocess like
    :class:`tplsd.Detector` with the spec preset ``spec`` (the model's ``cfg.spec``) and encode
    the targets on ``map_size`` maps (default: the input size) with the :func:`tplsd.encode`
    settings ``targets`` (``sigma``, ``window``, ``along_radius``, ``along_weight``; default: the
    paper's). ``crop`` > 0 keeps a random ``crop x crop`` window (drawn from ``rng``, on whole
    map pixels) of the preprocessed input, its segments clipped to it and dropped when shorter
    than ``min_length``. ``scores`` ``(N,)``: each line's teacher score, for the ``score_full``
    setting of ``targets``.
    Returns ``image`` ``(3, S, S)`` float32, ``root``, ``disp``, ``disp_mask``, ``line`` and
    ``lines`` (the segments in input pixels)."""
    h, w = image.shape[:2]
    lines = np.asarray(lines, np.float32).reshape(-1, 4)
    s = int(input_size)
    if (w, h) != (s, s):
        lines = rescale_lines(lines, s / w, s / h)
    x = _core.preprocess(np.ascontiguousarray(image), spec, (s, s))[0]
    m = map_size or s
    if crop:  # a window of the input, at the input's pixel scale
        c, mc = int(crop), int(crop) * m // s
        x0, y0 = (int(v) * (s // m) for v in (rng or np.random.default_rng()).integers(0, (s - c) // (s // m) + 1, 2))
        x = np.ascontiguousarray(x[:, y0:y0 + c, x0:x0 + c])
        lines, idx = clip_lines(lines - np.array([x0, y0, x0, y0], np.float32), c, c, min_length, return_index=True)
        lines = lines.astype(np.float32)
        scores = None if scores is None else np.asarray(scores)[idx]
        s, m = c, mc
    t = encode(lines, (s, s), (m, m), scores=scores, **(targets or {}))  # type: ignore[arg-type]  # each its own type
    return {"image": x, "root": t["root"], "disp": t["disp"], "disp_mask": t["disp_mask"], "line": t["line"],
            "lines": lines}


def collate(batch: List[Dict[str, np.ndarray]]) -> Dict[str, object]:
    """Stack the maps; keep the variable-length ``lines`` as a list."""
    out: Dict[str, object] = {k: torch.from_numpy(np.stack([b[k] for b in batch])) for k in batch[0] if k != "lines"}
    out["lines"] = [b["lines"] for b in batch]
    return out


class _Samples(torch.utils.data.Dataset):
    """What the datasets share: augmentation, then :func:`make_sample` with their settings."""

    augment: Optional[Augment] = None
    spec: str = "tplsd"
    input_size: int
    map_size: int
    targets: Optional[Dict[str, float]]

    def sample(self, image: np.ndarray, lines: np.ndarray, rng: np.random.Generator,
               scores: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
        crop, min_length = 0, 4.0
        if self.augment is not None:
            image, lines, idx = self.augment(image, lines, rng, return_index=True)
            scores = None if scores is None else np.asarray(scores)[idx]
            crop, min_length = self.augment.crop, self.augment.min_length
        return make_sample(image, lines, self.input_size, self.map_size, self.targets, self.spec, crop, rng, min_length,
                           scores)


class SynthDataset(_Samples):
    """``length`` rendered scenes per epoch; item ``i`` of epoch ``e`` is scene ``seed + e * length + i``
    (call :meth:`set_epoch`), or scene ``seed + i`` in every epoch when ``fixed`` (a held-out set).
    ``render_size`` is the rendered size (default: the input size); ``map_stride`` the model's
    input-to-output ratio (4 for ``hg``); ``targets`` the encoder settings of :func:`make_sample`;
    ``split_t_junctions`` as in :func:`tplsd.synth.render`; ``spec`` the model's preprocessing
    preset (:attr:`tplsd.train.models.ModelConfig.spec`)."""

    def __init__(self, length: int, input_size: int = 320, *, seed: int = 0, render_size: Optional[int] = None,
                 augment: Optional[Augment] = None, kinds: Optional[Sequence[str]] = None, fixed: bool = False,
                 map_stride: int = 1, targets: Optional[Dict[str, float]] = None, split_t_junctions: bool = False,
                 spec: str = "tplsd"):
        self.spec = spec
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
        return self.sample(image, lines, np.random.default_rng([self.scene_seed(i), 1]))


class LineDataset(_Samples):
    """Images with line ground truth from ``annotations`` (any layout
    :func:`tplsd.io.load_ground_truth` reads). Images are looked up in ``images`` (default: the
    folder ``images`` beside the JSON file, else the JSON file's folder; for YorkUrban, beside each
    ``.mat``). Lines are scaled from the annotation's ``width``/``height`` to the image read.
    ``map_stride``, ``targets`` and ``spec`` as in :class:`SynthDataset`. ``subset``: keep only that
    many images, chosen by :func:`hash_subset` (0: all)."""

    def __init__(self, annotations: os.PathLike, images: Optional[os.PathLike] = None, input_size: int = 320, *,
                 augment: Optional[Augment] = None, seed: int = 0, map_stride: int = 1,
                 targets: Optional[Dict[str, float]] = None, spec: str = "tplsd", subset: int = 0):
        self.spec = spec
        path = Path(annotations)
        self.records = load_ground_truth(path)
        if subset:
            if subset > len(self.records):
                raise ValueError(f"{path}: subset = {subset}, but it has {len(self.records)} images")
            self.records = hash_subset(self.records, subset)
        if images is not None:
            self.roots = [Path(images)]
        elif path.is_dir():
            self.roots = [path]
        else:
            self.roots = [path.parent / "images", path.parent]
        self.input_size, self.augment, self.seed, self.epoch = int(input_size), augment, int(seed), 0
        self.map_size = self.input_size // int(map_stride)
        self.targets = dict(targets or {})
        found = [self._find(r["filename"]) for r in self.records]
        missing = [r["filename"] for r, p in zip(self.records, found) if p is None]
        self.paths = [p for p in found if p is not None]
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
        return self.item(i, [self.seed, self.epoch, int(i)])

    def item(self, i: int, key) -> Dict[str, np.ndarray]:
        """Sample ``i``, augmented with the random stream of ``key``; its lines' ``scores`` (where the
        annotations have them, as ``tplsd label`` writes) go to the encoder."""
        image, lines, _ = self.raw(i)
        return self.sample(image, lines, np.random.default_rng(key), self.records[i].get("scores"))


def hash_subset(records: List[Dict], n: int) -> List[Dict]:
    """``n`` of ``records``, the first in the order of a hash of their file names (``sha1("subset" +
    filename)``): the same images whatever the records' order, and a larger ``n`` keeps the smaller's."""
    import hashlib

    return sorted(records, key=lambda r: hashlib.sha1(("subset" + r["filename"]).encode()).digest())[:n]


class MixDataset(torch.utils.data.Dataset):
    """``length`` samples per epoch drawn from several datasets with sampling ``weights``: sample
    ``i`` of epoch ``e`` takes a source and, from a :class:`LineDataset`, an image at random from the
    stream ``(seed, e, i)``, so an epoch is the same after a resume; a :class:`SynthDataset` source
    gives its own item ``i`` (new scenes every epoch). Each source keeps its own augmentation.
    Each sample also holds ``distill`` (1.0 or 0.0): whether its source is one that a distillation
    teacher teaches (``distill``, one flag per source, default all)."""

    def __init__(self, sources: Sequence[Union["SynthDataset", "LineDataset"]], weights: Sequence[float], length: int, *,
                 seed: int = 0, distill: Optional[Sequence[bool]] = None):
        w = np.asarray(weights, np.float64)
        if len(sources) == 0 or len(w) != len(sources) or not np.all(w >= 0) or w.sum() <= 0:
            raise ValueError(f"a data mixture needs sources with non-negative weights of positive sum, got {list(w)}")
        if length < 1:
            raise ValueError(f"a data mixture needs at least one sample per epoch, got length={length}")
        flags = [True] * len(sources) if distill is None else [bool(f) for f in distill]
        if len(flags) != len(sources):
            raise ValueError(f"a data mixture needs one distill flag per source, got {len(flags)} for {len(sources)}")
        self.sources, self.p, self.distill = list(sources), w / w.sum(), flags
        self.length, self.seed, self.epoch = int(length), int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        for s in self.sources:
            s.set_epoch(epoch)

    def __len__(self) -> int:
        return self.length

    def pick(self, i: int) -> Tuple[int, int]:
        """(source, item) of sample ``i`` in this epoch."""
        rng = np.random.default_rng([self.seed, self.epoch, int(i), 0x313])
        k = int(rng.choice(len(self.sources), p=self.p))
        src = self.sources[k]
        return k, (int(i) % len(src) if isinstance(src, SynthDataset) else int(rng.integers(len(src))))

    def __getitem__(self, i: int):
        k, j = self.pick(i)
        src = self.sources[k]
        sample = src.item(j, [self.seed, self.epoch, int(i), k]) if isinstance(src, LineDataset) else src[j]
        sample["distill"] = np.array(self.distill[k], np.float32)
        return sample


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
