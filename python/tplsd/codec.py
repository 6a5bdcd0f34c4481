"""Tri-point maps to line segments and back, in Rust: ``decode`` (and ``peaks``, ``decode_batch``,
the options' schema ``DecodeOptions`` and its ``Refine`` group) and ``encode``, the training targets.

Coordinates: origin at the image's top-left corner, x right, y down; a map pixel at row ``r``,
column ``c`` has map coordinate ``(c, r)``, and image coordinates are map coordinates times
``scale``. See the README for the full convention.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any, Dict, Mapping, Optional, Sequence, Tuple, TypedDict, Union, cast

import numpy as np

from . import _core

if TYPE_CHECKING:
    if sys.version_info >= (3, 11):
        from typing import Unpack
    else:
        from typing_extensions import Unpack

Scale = Union[float, Tuple[float, float]]


class Refine(TypedDict, total=False):
    """The refinements (``DecodeOptions.refine``), in the order they run; each is off at 0, and a
    group given in part keeps the spec's other values. ``_px`` are map pixels, ``_min_line``
    line-map values (probabilities in [0, 1]). ``align_px``, ``snap_px``, ``extend_min_line`` and
    ``trim_min_line`` need ``line``; ``edge_px`` and ``edge_extend_px`` need the image.

    - ``align_px`` turn and move each segment onto the principal axis of the line map in a band
      this many map pixels either side of its middle 80% (the axis of the samples' second moments,
      weighted by the squared line-map value; the midpoint moves across to their weighted mean, the
      length is kept; segments shorter than 2 map pixels, bands without a line and turns over 15
      degrees are left as they are)
    - ``snap_px`` then move each segment sideways onto the line map's ridge, at most this many map
      pixels at either end (a weighted straight-line fit of the ridge along the segment's middle
      70%; the length is kept)
    - ``extend_min_line`` then grow each end straight on while the line map's ridge continues ahead
      (its highest value within 1.5 map pixels across the segment above this value, and not at the
      edge of that range), stopping 1.5 map pixels short of where it ends
    - ``trim_min_line`` then pull back each end that runs past the ridge: stepping inward one map
      pixel at a time, over at most a third of the segment, the end moves to one map pixel short
      of the first point that passes the extension's ridge test with this value; unchanged when
      none does. Use it with ``snap_px``, which puts the segment on the ridge first
    - ``merge_px`` then merge each segment into a better one it lies along: both its ends within
      this many map pixels of that segment, or of its line with directions within 3 degrees and
      overlapping extents (the better one grows to cover both). A long line found at several
      roots comes out once, whole, and ranks higher
    - ``merge_weight`` how much a merged segment raises the score ``s`` of the one it joins:
      ``1 - (1 - s) * prod(1 - merge_weight * s_i)`` over the joined scores ``s_i``, read as
      probabilities (in [0, 1]; 0.2; 0 merges without changing scores)
    - ``edge_px`` then, in image pixels, turn and move each segment onto the image's own edge at
      full resolution, at most this many map pixels either side of it (at 9 points over its
      middle 80%, the strongest derivative of the segment's polarity in the gray profile across
      it, smoothed by a Gaussian of 1 image pixel; a weighted straight-line fit; the length is
      kept; segments shorter than 2 map pixels, fits from under 3 points and turns over 15 degrees
      are left as they are; a reach over 4 acts as 4). Needs the image: :class:`Detector` passes
      it, :func:`decode` takes it as ``image``
    - ``edge_extend_px`` then grow each end straight on, at most this many map pixels, while the
      image's edge continues: the derivative across the segment (a derivative of Gaussian of 1
      image pixel, of the segment's polarity), followed outward from this far inside the end in
      half-pixel steps, must stay at least half the median of the segment's own (9 points over its
      middle 80%); ends never move inward (segments shorter than 2 map pixels are left as they
      are; a reach over 4 acts as 4). Needs the image, as ``edge_px``
    """

    align_px: float
    snap_px: float
    extend_min_line: float
    trim_min_line: float
    merge_px: float
    merge_weight: float
    edge_px: float
    edge_extend_px: float


class DecodeOptions(TypedDict, total=False):
    """The decoder's options, each overriding the spec's (or preset's) value; ``None`` leaves it.
    The Rust ``DecodeConfig`` is the schema: its fields, types and ranges (``decoder_options()``
    gives a preset's values; a test checks this declaration against it field by field).

    - ``alpha`` PFM exponent, score = root * line**alpha (tplsd 0.5, mlsd 0; 0 disables)
    - ``logits`` apply the sigmoid to root and line maps first (False)
    - ``nms_kernel`` odd max-pool NMS window (tplsd 5, mlsd 3)
    - ``threshold`` keep peaks with score > threshold (tplsd 0.25, mlsd 0.1)
    - ``top_k`` keep at most this many peaks, before the length filter (tplsd None, mlsd 200)
    - ``min_length`` drop segments not longer than this, in map pixels (tplsd 0 = off, mlsd 20)
    - ``length_scale`` rank short segments lower: each score times ``1 - exp(-length /
      length_scale)``, the length in map pixels; ``threshold`` applies to this score (0 = off)
    - ``dedupe`` drop a segment whose endpoints both lie within this many map pixels of a
      better segment kept, a duplicate or a piece of it (0 = off; for models trained with
      ``encode(..., along_radius > 0)``, whose roots along a segment all point at its ends)
    - ``refine`` the refinements on the line map and merging (:class:`Refine`; all off)
    - ``scale`` map-to-image scale, a number or ``(sx, sy)`` (1)
    - ``clip`` clip segments to ``[0, W*sx] x [0, H*sy]``, dropping those with no part in it (True)
    - ``canonical_order`` start = left-most endpoint, the upper one if vertical (True)
    """

    alpha: Optional[float]
    logits: Optional[bool]
    nms_kernel: Optional[int]
    threshold: Optional[float]
    top_k: Optional[int]
    min_length: Optional[float]
    length_scale: Optional[float]
    dedupe: Optional[float]
    refine: Optional[Refine]
    scale: Optional[Scale]
    clip: Optional[bool]
    canonical_order: Optional[bool]


def decoder_options(spec: str = "tplsd") -> DecodeOptions:
    """A preset's decoder options (``"tplsd"`` or ``"mlsd"``), as the Rust decoder holds them.

    >>> import tplsd
    >>> tplsd.decoder_options("mlsd")["top_k"], tplsd.decoder_options()["nms_kernel"]
    (200, 5)
    """
    return cast(DecodeOptions, _core.decoder_options(spec))


def _f32(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype != np.float32:
        if not np.issubdtype(a.dtype, np.number):
            raise _core.InvalidValueError(f"{name} map has dtype {a.dtype}; expected a numeric array")
        a = a.astype(np.float32)
    return a


def _options(options: Mapping[str, Any]) -> Dict[str, Any]:
    return {k: v for k, v in options.items() if v is not None}


def _over(base: Mapping[str, Any], new: Mapping[str, Any]) -> Dict[str, Any]:
    """Options ``new`` over ``base`` (``None`` leaves a value); a group (``refine``) given in part
    keeps ``base``'s other fields, as the decoder does over a spec."""
    out = dict(base)
    for k, v in new.items():
        if v is not None:
            out[k] = {**out[k], **v} if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def decode(root: np.ndarray, disp: np.ndarray, line: Optional[np.ndarray] = None, *, spec: Optional[str] = None,
           image: Any = None, **options: Unpack[DecodeOptions]) -> Tuple[np.ndarray, np.ndarray]:
    """Decode one image's maps into ``(lines, scores)``: lines ``(N, 4)`` as ``x1, y1, x2, y2``,
    scores ``(N,)``, best first.

    ``root`` and ``line`` are ``(H, W)`` (or with unit batch/channel axes, NCHW or NHWC); ``disp``
    is ``(4, H, W)`` or ``(H, W, 4)`` (optionally with a batch axis of 1). Float32 arrays are read
    without a copy. ``spec`` picks the family defaults (``"tplsd"``, the default, or ``"mlsd"``);
    ``options`` (:class:`DecodeOptions`) override single settings. An unknown option, or a value of
    the wrong type, raises ``InvalidValueError`` naming it. ``image``: the image the maps were
    predicted from (a numpy array or PIL image, as :meth:`Detector.detect` takes), which
    ``refine={"edge_px": D}`` and ``edge_extend_px`` need; ``scale`` maps the maps onto it.

    >>> import numpy as np, tplsd
    >>> root = np.zeros((8, 8), np.float32); root[4, 3] = 0.75
    >>> disp = np.zeros((4, 8, 8), np.float32); disp[0, 4, 3] = -2; disp[2, 4, 3] = 2
    >>> lines, scores = tplsd.decode(root, disp, scale=2.0)
    >>> lines.tolist(), scores.tolist()
    ([[2.0, 8.0, 10.0, 8.0]], [0.75])
    """
    line = None if line is None else _f32(line, "line")
    if image is not None:
        from .detector import _as_array  # the one reader of image arrays

        image = _as_array(image)
    return _core.decode(_f32(root, "root"), _f32(disp, "displacement"), line, spec, _options(options), image)


def peaks(root: np.ndarray, disp: np.ndarray, line: Optional[np.ndarray] = None, *, spec: Optional[str] = None,
          **options: Unpack[DecodeOptions]) -> Tuple[np.ndarray, np.ndarray]:
    """The root points that :func:`decode` turns into segments: ``(rows_cols (N, 2) int64,
    scores (N,))``, best first (ties: lower row-major index first). Same options as
    :func:`decode` (of which ``alpha``, ``logits``, ``nms_kernel``, ``threshold`` and ``top_k``
    act here)."""
    line = None if line is None else _f32(line, "line")
    return _core.peaks(_f32(root, "root"), _f32(disp, "displacement"), line, spec, _options(options))


def decode_batch(roots: np.ndarray, disps: np.ndarray, lines: Optional[np.ndarray] = None, *,
                 spec: Optional[str] = None, **options: Unpack[DecodeOptions]) -> Sequence[Tuple[np.ndarray, np.ndarray]]:
    """Decode a batch in parallel: ``roots`` ``(N, ...)``, ``disps`` ``(N, ...)``, ``lines``
    ``(N, ...)``, each item laid out as :func:`decode` accepts. Returns one ``(lines, scores)`` per
    image. ``options`` are :func:`decode`'s; an error names the image (``"image 3: ..."``) and keeps
    its kind."""
    lines = None if lines is None else _f32(lines, "line")
    return _core.decode_batch(_f32(roots, "root"), _f32(disps, "displacement"), lines, spec, _options(options))


def encode(lines, image_size: Tuple[float, float], map_size: Tuple[int, int] = (320, 320), *, sigma: float = 1.0,
           window: int = 5, along_radius: float = 0.0, along_weight: float = 1.0, scores=None,
           score_full: float = 0.0) -> dict:
    """TP-LSD training targets for segments ``lines`` ``(N, 4)`` given in pixels of an image of
    ``image_size = (width, height)``, on maps of ``map_size = (height, width)``:

    - ``root`` ``(H, W)``: a Gaussian (``sigma`` map pixels, truncated to ``window x window``,
      peak 1) at each midpoint's nearest pixel; with ``scores`` ``(N,)`` in [0, 1] (a teacher's
      confidence in each line) and ``score_full > 0``, the peak is ``min(1, score / score_full)``
      instead (a soft target; not in the paper; off by default);
    - ``disp`` ``(4, H, W)`` and ``disp_mask`` ``(H, W)``: ``(start - p, end - p)`` on the window
      around each midpoint (where windows overlap, the higher root value owns the pixel), mask 1;
      with ``along_radius > 0`` also on every other pixel within that many map pixels of a
      segment (the nearest one owns it), mask ``along_weight``: so a root found away from the
      midpoint still yields the whole segment (not in the paper; off by default);
    - ``line`` ``(H, W)``: the segments drawn as 1s (always including each root pixel);
    - ``segments`` ``(K, 4)``: the segments encoded, in map pixels and canonical endpoint order
      (a segment whose midpoint lies outside the image is left out; one on the image whose
      nearest map pixel is past the last column or row goes to that column or row, and its
      displacements still reach its endpoints).

    Coordinates follow :mod:`tplsd.lines`: a point ``x`` of the image is the point
    ``x * W / width`` of the map.

    :func:`decode` with ``scale=(width / W, height / H)`` inverts it.

    >>> import numpy as np, tplsd
    >>> t = tplsd.encode(np.array([[40, 80, 120, 80]], np.float32), image_size=(160, 160), map_size=(80, 80))
    >>> tplsd.decode(t["root"], t["disp"], t["line"], scale=2.0)[0].tolist()
    [[40.0, 80.0, 120.0, 80.0]]
    """
    a = np.asarray(lines, dtype=np.float32).reshape(-1, 4)
    sc = None if scores is None else np.ascontiguousarray(scores, dtype=np.float32).reshape(-1)
    root, disp, mask, line, segs = _core.encode(a, (float(image_size[0]), float(image_size[1])),
                                                (int(map_size[0]), int(map_size[1])), float(sigma), int(window),
                                                float(along_radius), float(along_weight), sc, float(score_full))
    return {"root": root, "disp": disp, "disp_mask": mask, "line": line, "segments": segs}
