"""Line detection metrics: structural AP (sAP), line-matching AP (LAP) and the pixel-based FH/APH.

All of them run in tplsd's Rust core and reproduce their reference evaluators (L-CNN's
``eval-sAP.py``, TP-LSD's ``Metrics/LAP``, the Wireframe benchmark's FH/APH). Inputs are lists of
records shaped like the JSON files:

- ground truth: ``{"filename", "width", "height", "lines": [[x1, y1, x2, y2], ...]}``
- predictions: ``{"filename", "lines": [[x1, y1, x2, y2], ...], "scores": [...]}``

in image pixels; ``lines`` and ``scores`` may be numpy arrays. Records are matched by filename.
A prediction record may carry its own ``width`` and ``height``; when they differ from the ground
truth's, its lines are rescaled to the ground truth's size.
An image with ground truth but no prediction record counts as missed ground truth. A prediction
record without ground truth cannot be scored: it is listed in ``report["unmatched"]``.

Ranking: each image's predictions by descending score (equal scores keep their order), pooled
across images by descending score, ties by filename and then rank. The L-CNN script matches each
image's predictions in array order, which is score order for its own outputs.

>>> import tplsd.metrics as M
>>> gt = [{"filename": "a.png", "width": 128, "height": 128, "lines": [[10, 10, 100, 10]]}]
>>> pred = [{"filename": "a.png", "lines": [[10, 11, 100, 11]], "scores": [0.9]}]
>>> r = M.evaluate(pred, gt, metrics=("sap", "lap"))
>>> r["sAP10"], r["LAP"]
(100.0, 100.0)
"""

from __future__ import annotations

import json
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from . import _core

METRICS = ("sap", "lap", "fh")
DEFAULT_FH_THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(1, 20))


def _lines(value: Any, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise _core.FormatError(f"{where}: 'lines' is not numeric: {e}") from None
    if a.size == 0:
        return np.zeros((0, 4))
    if a.ndim == 3 and a.shape[1:] == (2, 2):
        a = a.reshape(-1, 4)
    if a.ndim != 2 or a.shape[1] != 4:
        raise _core.FormatError(f"{where}: 'lines' has shape {a.shape}; expected (N, 4) or (N, 2, 2)")
    return np.ascontiguousarray(a)


def _get(rec: Mapping, key: str, where: str):
    if not isinstance(rec, Mapping):
        raise _core.FormatError(f"{where}: expected a record (dict), got {type(rec).__name__}")
    if key not in rec:
        raise _core.FormatError(f"{where}: missing key {key!r}")
    return rec[key]


def _pairs(predictions: Iterable[Mapping], ground_truth: Iterable[Mapping]):
    """(records for the evaluator, unmatched names)."""
    gts: Dict[str, Tuple[float, float, np.ndarray]] = {}
    for i, g in enumerate(ground_truth):
        name = str(_get(g, "filename", f"ground truth entry {i}"))
        where = f"ground truth entry {i} ({name})"
        if name in gts:
            raise _core.FormatError(f"{where}: filename appears twice in the ground truth")
        gts[name] = (float(_get(g, "width", where)), float(_get(g, "height", where)), _lines(_get(g, "lines", where), where))
    preds: Dict[str, Tuple[np.ndarray, np.ndarray, Optional[Tuple[float, float]]]] = {}
    for i, p in enumerate(predictions):
        name = str(_get(p, "filename", f"prediction entry {i}"))
        where = f"prediction entry {i} ({name})"
        if name in preds:
            raise _core.FormatError(f"{where}: filename appears twice in the predictions")
        lines = _lines(_get(p, "lines", where), where)
        scores = np.asarray(_get(p, "scores", where), dtype=np.float64).reshape(-1)
        if len(scores) != len(lines):
            raise _core.FormatError(f"{where}: {len(lines)} lines but {len(scores)} scores")
        size = (float(p["width"]), float(p["height"])) if "width" in p and "height" in p else None
        preds[name] = (lines, scores, size)
    preds = _match_names(preds, gts)
    records = []
    for name, (w, h, gl) in gts.items():
        pl, ps, size = preds.get(name, (np.zeros((0, 4)), np.zeros(0), None))
        if size is not None and size != (w, h) and len(pl):
            pl = pl * np.array([w / size[0], h / size[1], w / size[0], h / size[1]])
        records.append((name, w, h, gl, pl, ps))
    unmatched = {
        "pred_without_gt": sorted(set(preds) - set(gts)),
        "gt_without_pred": sorted(set(gts) - set(preds)),
    }
    return records, unmatched


def _base(name: str) -> str:
    return name.replace("\\", "/").rsplit("/", 1)[-1]


def _match_names(preds: Dict[str, Any], gts: Dict[str, Any]) -> Dict[str, Any]:
    """Prediction records keyed by their ground-truth filename. A record whose filename is not a
    ground-truth filename matches by its base name (``Detection.to_dict()`` keeps the path as
    given; ``tplsd detect --json`` writes the file name), when that base name is unique. Raises
    ``FormatError`` when records exist and none matches; warns when some do not."""
    by_base: Dict[str, Optional[str]] = {}
    for g in gts:
        by_base[_base(g)] = None if _base(g) in by_base else g  # None: ambiguous
    out: Dict[str, Any] = {}
    for name, rec in preds.items():
        key = name if name in gts else (_base(name) if _base(name) in gts else by_base.get(_base(name)) or name)
        if key in out:
            raise _core.FormatError(f"prediction records {name!r} and another both match the ground truth {key!r}")
        out[key] = rec
    unmatched = [n for n in out if n not in gts]
    if preds and len(unmatched) == len(out):
        raise _core.FormatError(f"none of the {len(preds)} prediction records matches a ground-truth filename "
                                f"(e.g. prediction {next(iter(preds))!r}, ground truth {next(iter(gts), None)!r})")
    if unmatched:
        import warnings

        warnings.warn(f"{len(unmatched)} of {len(preds)} prediction records match no ground-truth filename and are "
                      f"not scored: {', '.join(unmatched[:5])}" + (" ..." if len(unmatched) > 5 else ""), stacklevel=4)
    return out


def _config(metrics, sap_thresholds, fh_thresholds, fh_per_image, fh_max_dist, frame, lap_options, curve_points) -> dict:
    unknown = set(metrics) - set(METRICS)
    if unknown:
        raise _core.InvalidValueError(f"unknown metrics {sorted(unknown)}; choose from {METRICS}")
    return {
        "metrics": {m: m in metrics for m in METRICS},
        "frame": float(frame),
        "sap": {"thresholds": [float(t) for t in sap_thresholds]},
        "lap": dict(lap_options or {}),
        "heatmap": {
            "thresholds": [float(t) for t in (fh_thresholds if fh_thresholds is not None else DEFAULT_FH_THRESHOLDS)],
            "max_dist": float(fh_max_dist),
            "per_image": bool(fh_per_image),
        },
        "curve_points": int(curve_points),
    }


def _flatten(raw: dict, unmatched: dict) -> Dict[str, Any]:
    """The report as the papers print it: APs in percent, FH a fraction; curves and counts below."""
    out: Dict[str, Any] = {}
    curves: Dict[str, Any] = {}
    counts: Dict[str, Any] = {"images": raw["n_images"], "gt": raw["n_gt"], "pred": raw["n_pred"]}
    notes: Dict[str, str] = {}
    for t, s in sorted(raw["sap"].items(), key=lambda kv: int(kv[0])):
        out[f"sAP{t}"] = s["ap"]
        out[f"sF{t}"] = s["f"]
        curves[f"sAP{t}"] = s["curve"]
        counts[f"sAP{t}_tp"] = s["tp"]
    if raw["sap"]:
        notes["sAP"] = "L-CNN sAP: squared endpoint distance < t in the 128 frame, nearest GT only; sF = best F on the curve"
    if raw.get("lap"):
        lap = raw["lap"]
        out["LAP"] = lap["ap_reference"]
        out["LAP_standard"] = lap["ap_standard"]
        curves["LAP"] = lap["curve"]
        counts.update(LAP_tp=lap["tp"], LAP_fp=lap["fp"])
        notes["LAP"] = ("LAP as TP-LSD's evaluator computes it (recall and precision sorted independently before "
                        "interpolation); LAP_standard is the all-point AP of the curve in ranking order")
    if raw.get("heatmap"):
        hm = raw["heatmap"]
        out["FH"] = hm["fh"]
        out["APH"] = hm["aph"]
        curves["FH"] = hm["curve"]
        counts.update(FH_gt_pixels=hm["gt_pixels"], FH_pred_pixels=hm["pred_pixels"], FH_matched=hm["matched"])
        mode = "per-image means" if hm["per_image"] else "sums over the dataset"
        notes["FH"] = (f"pixel matching within {raw['config']['heatmap']['max_dist']} x diagonal (exact maximum matching), "
                       f"precision and recall as {mode}; thresholds {hm['curve']['score']}")
    out["curves"] = curves
    out["counts"] = counts
    out["warnings"] = raw["warnings"]
    out["unmatched"] = unmatched
    out["notes"] = notes
    out["config"] = raw["config"]
    return out


class Evaluator:
    """Incremental evaluation: ``update(predictions, ground_truth)`` per batch (records matched
    by filename within the call), then ``summarize()``. Keeps per-image results, not images.

    Same keywords as :func:`evaluate`.
    """

    def __init__(self, metrics: Sequence[str] = METRICS, *, sap_thresholds: Sequence[float] = (5, 10, 15),
                 fh_thresholds: Optional[Sequence[float]] = None, fh_per_image: bool = False,
                 fh_max_dist: float = 0.01, frame: float = 128.0, lap_options: Optional[dict] = None,
                 curve_points: int = 1000):
        cfg = _config(metrics, sap_thresholds, fh_thresholds, fh_per_image, fh_max_dist, frame, lap_options, curve_points)
        self._ev = _core.Evaluator(json.dumps(cfg))
        self._unmatched: Dict[str, List[str]] = {"pred_without_gt": [], "gt_without_pred": []}

    def __len__(self) -> int:
        return len(self._ev)

    def update(self, predictions, ground_truth, progress=None) -> None:
        """Add images. ``predictions`` and ``ground_truth`` are records or lists of records.
        ``progress``: a tqdm bar to advance (optional)."""
        if isinstance(predictions, Mapping):
            predictions = [predictions]
        if isinstance(ground_truth, Mapping):
            ground_truth = [ground_truth]
        records, unmatched = _pairs(predictions, ground_truth)
        for k, v in unmatched.items():
            self._unmatched[k].extend(v)
        step = 32
        for i in range(0, len(records), step):
            self._ev.update_batch(records[i:i + step])
            if progress is not None:
                progress.update(len(records[i:i + step]))

    def summarize(self) -> Dict[str, Any]:
        """The report: ``sAP5``, ``sAP10``, ``sAP15``, ``LAP``, ``FH``, ``APH`` (and ``sF*``,
        ``LAP_standard``) at the top; ``curves``, ``counts``, ``warnings``, ``unmatched``,
        ``notes`` and ``config`` below."""
        return _flatten(json.loads(self._ev.summarize()), {k: sorted(v) for k, v in self._unmatched.items()})


def evaluate(predictions: Iterable[Mapping], ground_truth: Iterable[Mapping], metrics: Sequence[str] = METRICS, *,
             sap_thresholds: Sequence[float] = (5, 10, 15), fh_thresholds: Optional[Sequence[float]] = None,
             fh_per_image: bool = False, fh_max_dist: float = 0.01, frame: float = 128.0,
             lap_options: Optional[dict] = None, curve_points: int = 1000, progress: bool = False) -> Dict[str, Any]:
    """Evaluate predictions against ground truth; returns the report dict (also what
    ``tplsd eval --json`` writes).

    - ``metrics``: any of ``"sap"``, ``"lap"``, ``"fh"``.
    - ``sap_thresholds``: squared-distance thresholds in the 128 frame (5, 10, 15).
    - ``fh_thresholds``: score thresholds for FH/APH, a prediction kept iff score > t
      (default 0.05, 0.10, ..., 0.95); ``fh_per_image`` averages P and R per image instead of
      summing pixels; ``fh_max_dist`` the matching radius as a fraction of the diagonal (0.01).
    - ``frame``: the sAP/LAP frame size (128); ``lap_options``: ``eta_theta`` (10), ``eta_l``
      (0.5), ``focal`` (24), ``lms_threshold`` (0.5).
    - ``curve_points``: PR curve points kept in the report (APs use every point).
    - ``progress``: show a progress bar.
    """
    predictions, ground_truth = list(predictions), list(ground_truth)
    ev = Evaluator(metrics, sap_thresholds=sap_thresholds, fh_thresholds=fh_thresholds, fh_per_image=fh_per_image,
                   fh_max_dist=fh_max_dist, frame=frame, lap_options=lap_options, curve_points=curve_points)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(ground_truth), desc="evaluate", unit="img")
    try:
        ev.update(predictions, ground_truth, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    return ev.summarize()


def sap(predictions, ground_truth, thresholds: Sequence[float] = (5, 10, 15), **kw) -> Dict[str, Any]:
    """Structural AP only (see :func:`evaluate`)."""
    return evaluate(predictions, ground_truth, ("sap",), sap_thresholds=thresholds, **kw)


def lap(predictions, ground_truth, **kw) -> Dict[str, Any]:
    """LAP only (see :func:`evaluate`)."""
    return evaluate(predictions, ground_truth, ("lap",), **kw)


def heatmap(predictions, ground_truth, thresholds: Optional[Sequence[float]] = None, **kw) -> Dict[str, Any]:
    """FH and APH only (see :func:`evaluate`)."""
    return evaluate(predictions, ground_truth, ("fh",), fh_thresholds=thresholds, **kw)
