"""Reading ground truth and predictions in the formats of the line detection literature.

Every reader returns records, ``x1, y1, x2, y2`` in image pixels:

- ground truth: ``{"filename", "width", "height", "lines"}``
- predictions: ``{"filename", "lines", "scores"}``

Formats:

- ``tplsd detect --json`` predictions: ``[{"filename", "width", "height", "lines", "scores"}]``.
- L-CNN ground truth (``valid.json``) and HAWP's ``test.json``: ``[{"filename", "height", "width",
  "lines", ...}]``. HAWP's ``train.json`` (``junctions`` + ``edges_positive``) is read as well.
- HAWP predictions: ``[{"filename", "width", "height", "lines_pred", "lines_score"}]``.
- L-CNN predictions: a directory of ``.npz`` files with ``lines`` ``[N, 2, 2]`` in ``(y, x)`` order
  in the 128 x 128 frame and ``score`` ``[N]``, padded cyclically to a fixed N. The padding is cut
  at the first repeat of line 0. Files are matched to the ground truth by stem. Numeric stems
  (``000000.npz``) are matched by position in the ground truth list, as L-CNN numbers them.
- YorkUrban: a directory (searched recursively) of ``<name>LinesAndVP.mat`` with ``lines``
  ``(2N, 2)``, rows ``2i`` and ``2i+1`` being the endpoints ``(x, y)``. The image size is read from
  ``<name>.jpg`` or ``<name>.png`` beside it, else taken as YorkUrban's 640 x 480.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from . import _core

Record = Dict[str, Any]


def _read_json(path: Path):
    try:
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise _core.TplsdIOError(f"{path}: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise _core.FormatError(f"{path}: invalid JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None
    except UnicodeDecodeError as e:  # found by tests/test_fuzz_readers.py
        raise _core.FormatError(f"{path}: not UTF-8 text (byte {e.start}), so not JSON") from None


def _entries(data, path: Path) -> list:
    if not isinstance(data, list):
        raise _core.FormatError(f"{path}: expected a JSON list of records, got {type(data).__name__}")
    if not data:
        raise _core.FormatError(f"{path}: the file holds no records")
    for i, e in enumerate(data):
        if not isinstance(e, dict) or "filename" not in e:
            raise _core.FormatError(f"{path}: entry {i} is not a record with a 'filename'")
    return data


def load_ground_truth(path: os.PathLike) -> List[Record]:
    """Ground truth from a JSON file (L-CNN, HAWP test or train layout) or a YorkUrban directory."""
    path = Path(path)
    if path.is_dir():
        return _load_york(path)
    out = []
    for i, e in enumerate(_entries(_read_json(path), path)):
        where = f"{path}: entry {i} ({e.get('filename')})"
        for key in ("width", "height"):
            if key not in e:
                raise _core.FormatError(f"{where}: missing key {key!r}")
        if "lines" in e:
            lines = e["lines"]
        elif "junctions" in e and "edges_positive" in e:
            try:  # ragged, non-numeric or odd-sized lists (found by tests/test_fuzz_readers.py)
                j = np.asarray(e["junctions"], dtype=np.float64).reshape(-1, 2)
                edges = np.asarray(e["edges_positive"], dtype=np.int64).reshape(-1, 2)
            except (TypeError, ValueError, OverflowError) as err:
                raise _core.FormatError(f"{where}: junctions must be (N, 2) numbers and edges_positive (M, 2) "
                                        f"indices ({err})") from None
            if edges.size and (edges.min() < 0 or edges.max() >= len(j)):
                raise _core.FormatError(f"{where}: edges_positive refers to a junction that does not exist")
            lines = np.concatenate([j[edges[:, 0]], j[edges[:, 1]]], axis=1) if edges.size else np.zeros((0, 4))
        else:
            raise _core.FormatError(f"{where}: no 'lines' (nor 'junctions' and 'edges_positive')")
        rec = {"filename": e["filename"], "width": e["width"], "height": e["height"], "lines": lines}
        if "scores" in e:  # a teacher's confidence per line (`tplsd label`)
            rec["scores"] = _scores(e["scores"], len(lines), where)
        out.append(rec)
    return out


def _scores(scores, n: int, where: str) -> np.ndarray:
    try:  # float64 first: a huge value must fail the range check, not overflow a cast
        a = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as err:
        raise _core.FormatError(f"{where}: scores must be a list of numbers ({err})") from None
    if a.ndim != 1:
        raise _core.FormatError(f"{where}: scores must be a flat list of numbers, one per line")
    if len(a) != n:
        raise _core.FormatError(f"{where}: {len(a)} scores for {n} lines")
    if not np.all((a >= 0) & (a <= 1)):
        raise _core.FormatError(f"{where}: scores must lie in [0, 1]")
    return a.astype(np.float32)


def load_predictions(path: os.PathLike, ground_truth: Optional[List[Record]] = None) -> List[Record]:
    """Predictions from a JSON file (tplsd or HAWP layout) or a directory of L-CNN npz files (which
    needs ``ground_truth`` for the image sizes and names)."""
    path = Path(path)
    if path.is_dir():
        if ground_truth is None:
            raise _core.InvalidValueError(f"{path}: L-CNN npz predictions need the ground truth (for image sizes)")
        return _load_lcnn_npz(path, ground_truth)
    out = []
    for i, e in enumerate(_entries(_read_json(path), path)):
        where = f"{path}: entry {i} ({e.get('filename')})"
        if "lines_pred" in e:
            lines, scores = e["lines_pred"], e.get("lines_score")
        else:
            lines, scores = e.get("lines"), e.get("scores")
        if lines is None or scores is None:
            raise _core.FormatError(f"{where}: needs 'lines' and 'scores' (or HAWP's 'lines_pred' and 'lines_score')")
        rec = {"filename": e["filename"], "lines": lines, "scores": scores}
        if "width" in e and "height" in e:
            rec.update(width=e["width"], height=e["height"])
        out.append(rec)
    return out


def _strip_cyclic_padding(lines: np.ndarray, scores: np.ndarray):
    for j in range(1, len(lines)):
        if scores[j] == scores[0] and np.array_equal(lines[j], lines[0]):
            return lines[:j], scores[:j]
    return lines, scores


def _load_lcnn_npz(path: Path, ground_truth: List[Record]) -> List[Record]:
    files = sorted(path.glob("*.npz"))
    if not files:
        raise _core.FormatError(f"{path}: no .npz files")
    by_stem = {Path(g["filename"]).stem: g for g in ground_truth}
    numeric = all(f.stem.isdigit() for f in files) and not any(f.stem in by_stem for f in files)
    out = []
    for f in files:
        g = ground_truth[int(f.stem)] if numeric and int(f.stem) < len(ground_truth) else by_stem.get(f.stem)
        if g is None:
            raise _core.FormatError(f"{f}: no ground truth image matches this file")
        try:  # np.load raises zip, pickle and value errors of many kinds for a foreign file
            with open(f, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # our handle: closed on errors too
                lines, scores = np.asarray(z["lines"], np.float64), np.asarray(z["score"], np.float64).reshape(-1)
            lines = lines.reshape(-1, 2, 2)
        except Exception as e:
            raise _core.FormatError(f"{f}: not an L-CNN prediction file ({type(e).__name__}: {e})") from None
        if len(lines) != len(scores):
            raise _core.FormatError(f"{f}: {len(lines)} lines but {len(scores)} scores")
        lines, scores = _strip_cyclic_padding(lines, scores)
        sx, sy = g["width"] / 128.0, g["height"] / 128.0
        xy = np.stack([lines[:, 0, 1] * sx, lines[:, 0, 0] * sy, lines[:, 1, 1] * sx, lines[:, 1, 0] * sy], axis=1)
        out.append({"filename": g["filename"], "lines": xy, "scores": scores})
    return out


def _load_york(path: Path) -> List[Record]:
    from PIL import Image

    try:
        from scipy.io import loadmat
    except ImportError:
        raise _core.InvalidValueError(f"{path}: reading YorkUrban .mat files needs scipy: pip install 'tplsd[eval]'") from None

    mats = sorted(path.rglob("*LinesAndVP.mat"))
    if not mats:
        raise _core.FormatError(f"{path}: no *LinesAndVP.mat files (YorkUrban layout)")
    out = []
    for m in mats:
        name = m.name[: -len("LinesAndVP.mat")]
        try:  # scipy raises index, value, type and OS errors for a foreign or truncated file
            raw = np.asarray(loadmat(m)["lines"], np.float64)
        except Exception as e:
            raise _core.FormatError(f"{m}: not a YorkUrban lines file ({type(e).__name__}: {e})") from None
        if raw.ndim != 2 or raw.shape[1] != 2 or len(raw) % 2:
            raise _core.FormatError(f"{m}: 'lines' has shape {raw.shape}; expected (2N, 2)")
        lines = np.concatenate([raw[0::2], raw[1::2]], axis=1)
        size = (640, 480)
        for ext in (".jpg", ".png"):
            img = m.with_name(name + ext)
            if img.is_file():
                with Image.open(img) as im:
                    size = im.size
                break
        out.append({"filename": name + ".jpg", "width": size[0], "height": size[1], "lines": lines})
    return out
