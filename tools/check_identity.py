"""Record, or compare, tplsd's decode and metric outputs on the 49 Wireframe images: a refactor
must leave them bit-identical.

    python tools/check_identity.py record OUT.npz [--shared ../shared] [--model MODEL.onnx]
    python tools/check_identity.py compare BEFORE.npz AFTER.npz

``record`` runs the model (default: the packaged one; pass a copy so that both commits use the
same file) and M-LSD tiny 512 on every image, and stores:

- each image's raw maps, then what ``tplsd.decode`` makes of them under several decoder settings
  (the spec's own, a low threshold, ``top_k`` and ``min_length``, ``dedupe``, and every refinement:
  ``refine``: aligning, snapping, extending, trimming, merging), what ``decode_batch`` makes of the same maps,
  ``tplsd.peaks``, and ``Detector.detect`` from the file path;
- the full ``tplsd.metrics.evaluate`` report (sAP, LAP and FH with its curves) of the
  low-threshold predictions of both models against the ground truth, as JSON.

``compare`` checks every array for byte equality (dtype and shape included) and the reports for
equality, and prints what differs; it exits 1 when anything does.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import tplsd
from tplsd import metrics

# Decoder settings exercised on the maps (each overrides the spec's defaults).
SETTINGS = {
    "spec": {},
    "low": {"threshold": 0.01},
    "topk": {"threshold": 0.01, "top_k": 50, "min_length": 8.0},
    "dedupe": {"threshold": 0.05, "dedupe": 2.0},
    "align": {"threshold": 0.05, "refine": {"align_px": 2.0}},
    "refine": {"threshold": 0.05, "refine": {"snap_px": 3.0, "extend_min_line": 0.5, "trim_min_line": 0.5}},
    "merge": {"threshold": 0.05, "refine": {"snap_px": 3.0, "merge_px": 1.5, "merge_weight": 0.2}},
    "noclip": {"threshold": 0.05, "clip": False, "canonical_order": False, "scale": (1.5, 2.0)},
}


def record(out: Path, shared: Path, model: str | None) -> None:
    gt = json.loads((shared / "data/wireframe/test49.json").read_text())
    images = shared / "data/wireframe/images"
    arrays: dict[str, np.ndarray] = {}
    reports = {}
    models = {"tplsd": (model, None), "mlsd": (str(shared / "models/mlsd/mlsd_tiny_512_maps.onnx"), "mlsd")}
    for name, (path, spec) in models.items():
        det = tplsd.Detector(path, spec=spec, threads=2)
        names = det.spec["root_output"], det.spec["disp_output"], det.spec.get("line_output")
        decode_spec = "mlsd" if spec == "mlsd" else None
        settings = SETTINGS
        if names[2] is None:  # M-LSD has no line map for the refinements
            line_map = ("align_px", "snap_px", "extend_min_line", "trim_min_line")
            settings = {k: {**opts, "refine": {o: v for o, v in opts["refine"].items() if o not in line_map}}
                        if "refine" in opts else opts for k, opts in SETTINGS.items()}
        preds, batch = [], {k: [] for k in settings}
        for g in gt:
            key = f"{name}/{g['filename']}"
            maps = det.run(images / g["filename"])
            root, disp = maps[names[0]], maps[names[1]]
            line = maps[names[2]] if names[2] else None
            arrays[f"{key}/root"], arrays[f"{key}/disp"] = root, disp
            for s, opts in settings.items():
                lines, scores = tplsd.decode(root, disp, line, spec=decode_spec, **opts)
                arrays[f"{key}/decode/{s}/lines"], arrays[f"{key}/decode/{s}/scores"] = lines, scores
                batch[s].append((root, disp, line))
            rc, ps = tplsd.peaks(root, disp, line, spec=decode_spec, threshold=0.01)
            arrays[f"{key}/peaks/rc"], arrays[f"{key}/peaks/scores"] = rc, ps
            d = det.detect(images / g["filename"], threshold=0.01)
            arrays[f"{key}/detect/lines"], arrays[f"{key}/detect/scores"] = d.lines, d.scores
            preds.append({"filename": g["filename"], "lines": d.lines, "scores": d.scores})
        for s, opts in settings.items():
            roots = np.stack([b[0] for b in batch[s]])
            disps = np.stack([b[1] for b in batch[s]])
            lines = None if names[2] is None else np.stack([b[2] for b in batch[s]])
            for i, (l, sc) in enumerate(tplsd.decode_batch(roots, disps, lines, spec=decode_spec, **opts)):
                arrays[f"{name}/batch/{s}/{i}/lines"], arrays[f"{name}/batch/{s}/{i}/scores"] = l, sc
        reports[name] = metrics.evaluate(preds, gt, fh_thresholds=list(np.linspace(0.01, 0.99, 99)))
        print(f"{name}: sAP10 {reports[name]['sAP10']:.6f}  LAP {reports[name]['LAP']:.6f}  "
              f"FH {reports[name]['FH']:.6f}", file=sys.stderr)
    arrays["reports"] = np.frombuffer(json.dumps(reports, sort_keys=True, default=float).encode(), np.uint8)
    np.savez_compressed(out, **arrays)
    print(f"{out}: {len(arrays)} arrays", file=sys.stderr)


def compare(a: Path, b: Path) -> int:
    x, y = np.load(a), np.load(b)
    bad = sorted(set(x.files) ^ set(y.files))
    for k in bad:
        print(f"only in {'the first' if k in x.files else 'the second'}: {k}")
    same = 0
    for k in sorted(set(x.files) & set(y.files)):
        u, v = x[k], y[k]
        if u.dtype == v.dtype and u.shape == v.shape and u.tobytes() == v.tobytes():
            same += 1
        else:
            bad.append(k)
            print(f"differs: {k}: {u.dtype}{u.shape} vs {v.dtype}{v.shape}")
    print(f"{same} of {len(set(x.files) | set(y.files))} arrays bit-identical (the metric reports among them)")
    return 1 if bad else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="run the models and store the outputs")
    r.add_argument("out", type=Path)
    r.add_argument("--shared", type=Path, default=Path("../shared"))
    r.add_argument("--model", help="the tplsd model (default: the packaged one)")
    c = sub.add_parser("compare", help="compare two recordings")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = p.parse_args()
    if args.cmd == "record":
        record(args.out, args.shared, args.model)
        return 0
    return compare(args.before, args.after)


if __name__ == "__main__":
    sys.exit(main())
