"""Compare tplsd's default model with OpenCV's LSD and the pretrained M-LSD tiny, with tplsd's own
evaluator, on the 49 real Wireframe test images and on a held-out synthetic set.

    python tools/compare_models.py [--shared ../shared] [--model MODEL.onnx] [--previous OLD.onnx]
                                     [--out out/compare]

Per method and data set: sAP5/10/15, LAP, FH and APH, the average number of segments, and CPU
frames per second (median over the images of preprocessing + inference + decoding; image files are
decoded beforehand). All methods see the same RGB images:

- tplsd default: the packaged model (or ``--model``, then named by its file), at its own input
  size, decoded with ``--threshold`` (default 0.01) so that the metrics see the whole
  precision-recall curve;
- OpenCV LSD: ``cv2.createLineSegmentDetector(LSD_REFINE_ADV)`` on the grey image resized to
  320x320 as in the TP-LSD paper, lines scaled back; score = nfa / (nfa + 10), a monotone map of its
  -log10(NFA) into [0, 1) (sAP and LAP only use the order; FH sweeps 99 thresholds);
- M-LSD tiny 320 and 512 and M-LSD large 512 (the default model's teacher) from
  ``../shared/models/mlsd`` with ``--threshold 0.01 --min-length 10``;
- with ``--previous OLD.onnx``, a previous default model, decoded as the default is.

The synthetic set is scenes 2,000,000,000 onwards, which no training run draws (training uses
scene numbers from 0, validation from 1,000,000,000). Writes ``table.md``, ``results.json``, the
precision-recall curves of every method per data set (``pr_real.png``, ``pr_synthetic.png``; sAP10,
LAP and FH, with matplotlib) and overlays of a few real images (ours | LSD | M-LSD tiny 320 |
ground truth) under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from tqdm import tqdm

import tplsd
import tplsd.metrics as M
from tplsd.io import load_ground_truth
from tplsd.lines import rescale_lines
from tplsd.synth import render

SYNTH_SEED = 2_000_000_000
FH_THRESHOLDS = [round(0.01 * i, 2) for i in range(1, 100)]


def lsd_method():
    import cv2

    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_ADV)

    def run(img):
        h, w = img.shape[:2]
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        g = cv2.resize(g, (320, 320), interpolation=cv2.INTER_AREA)
        lines, _, _, nfa = lsd.detect(g)
        if lines is None:
            return np.zeros((0, 4)), np.zeros(0)
        lines = rescale_lines(lines.reshape(-1, 4).astype(np.float64), w / 320, h / 320)
        nfa = nfa.reshape(-1).astype(np.float64)
        return lines, nfa / (nfa + 10.0)

    return run


def detector_method(path, spec=None, **options):
    det = tplsd.Detector(path, spec)

    def run(img):
        r = det.detect(img, **options)
        return r.lines, r.scores

    return run


def evaluate(method, images, gts, desc):
    preds = []
    for img, gt in tqdm(list(zip(images, gts)), desc=desc, leave=False):
        lines, scores = method(img)
        preds.append({"filename": gt["filename"], "lines": lines, "scores": scores})
    warm = []  # timed separately, after the warm-up above
    for img in images[: min(len(images), 20)]:
        t = time.perf_counter()
        method(img)
        warm.append(time.perf_counter() - t)
    rep = M.evaluate(preds, gts, fh_thresholds=FH_THRESHOLDS)
    row = {k: rep[k] for k in ("sAP5", "sAP10", "sAP15", "LAP", "FH", "APH")}
    row["lines"] = float(np.mean([len(p["lines"]) for p in preds]))
    row["fps"] = 1.0 / statistics.median(warm)
    return row, preds, rep


def overlay(img, lines, color):
    im = Image.fromarray(img).convert("RGB")
    d = ImageDraw.Draw(im)
    for x1, y1, x2, y2 in np.asarray(lines).reshape(-1, 4):
        d.line([(x1, y1), (x2, y2)], fill=color, width=2)
    return np.asarray(im)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", default=os.environ.get("TPLSD_SHARED", "../shared"))
    ap.add_argument("--model", default=None, help="default: the packaged model")
    ap.add_argument("--previous", default=None, help="a previous default model to compare with (a row of its own), "
                                                     "e.g. git show HEAD~1:python/tplsd/models/default.onnx > prev.onnx")
    ap.add_argument("--threshold", type=float, default=0.01)
    ap.add_argument("--synth-count", type=int, default=100)
    ap.add_argument("--out", default="out/compare")
    ap.add_argument("--overlays", type=int, default=4)
    args = ap.parse_args()
    shared, out = Path(args.shared), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = args.model or tplsd.default_model_path()
    if model is None:
        raise SystemExit("no packaged model in this build; pass --model")
    mlsd = shared / "models" / "mlsd"
    ours_det = tplsd.Detector(model)
    ours_threshold = ours_det.spec["decode"]["threshold"]
    # a candidate given by --model is named by its file, so that its row is not mistaken for the shipped model's
    ours = f"{'tplsd default' if args.model is None else Path(args.model).name} ({ours_det.input_size[0]})"
    methods = {
        ours: detector_method(model, threshold=args.threshold),
        "OpenCV LSD (320)": lsd_method(),
        "M-LSD tiny (320)": detector_method(mlsd / "mlsd_tiny_320_maps.onnx", "mlsd", threshold=0.01, min_length=10),
        "M-LSD tiny (512)": detector_method(mlsd / "mlsd_tiny_512_maps.onnx", "mlsd", threshold=0.01, min_length=10),
        # the teacher of the default model: the ceiling of what it can teach
        "M-LSD large (512, teacher)": detector_method(mlsd / "mlsd_large_512_maps.onnx", "mlsd", threshold=0.01,
                                                     min_length=10),
    }
    if args.previous:
        previous = f"previous default ({tplsd.Detector(args.previous).input_size[0]})"
        methods = {ours: methods.pop(ours), previous: detector_method(args.previous, threshold=args.threshold), **methods}
    gt_real = load_ground_truth(shared / "data" / "wireframe" / "test49.json")
    img_real = [np.asarray(Image.open(shared / "data" / "wireframe" / "images" / g["filename"]).convert("RGB"))
                for g in gt_real]
    scenes = [render(SYNTH_SEED + k, 320) for k in range(args.synth_count)]
    gt_syn = [{"filename": f"synth_{SYNTH_SEED + k}.png", "width": 320, "height": 320, "lines": s.lines}
              for k, s in enumerate(scenes)]
    img_syn = [s.image for s in scenes]

    results, real_preds, reports = {}, {}, {}
    for data, (imgs, gts) in {"Wireframe (49 real images)": (img_real, gt_real),
                              f"synthetic held-out ({len(scenes)})": (img_syn, gt_syn)}.items():
        results[data], reports[data] = {}, []
        for name, fn in methods.items():
            row, preds, rep = evaluate(fn, imgs, gts, f"{name} on {data}")
            results[data][name] = row
            reports[data].append((name, rep))
            if data.startswith("Wireframe"):
                real_preds[name] = preds
    cols = ["sAP5", "sAP10", "sAP15", "LAP", "FH", "APH", "lines", "fps"]
    md = []
    for data, rows in results.items():
        md += [f"**{data}**", "", "| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for name, r in rows.items():
            cells = [f"{r[c]:.1f}" if c not in ("FH",) else f"{r[c]:.3f}" for c in cols]
            md.append(f"| {name} | " + " | ".join(cells) + " |")
        md.append("")
    text = "\n".join(md)
    print(text)
    (out / "table.md").write_text(text)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    try:
        import matplotlib.pyplot as plt

        from tplsd.plot import plot_reports

        for reps, slug in zip(reports.values(), ("real", "synthetic")):
            plt.close(plot_reports(reps, out / f"pr_{slug}.png"))
        print(f"wrote {out / 'pr_real.png'} and {out / 'pr_synthetic.png'}")
    except ImportError as e:
        print(f"no precision-recall plots ({e}); pip install matplotlib for them")
    od = out / "overlays"
    od.mkdir(exist_ok=True)
    for i in np.linspace(0, len(gt_real) - 1, args.overlays).round().astype(int):
        img, gt = img_real[i], gt_real[i]
        panels = []
        # each method at its own display threshold: the spec's, LSD's nfa 10, M-LSD's 0.1
        for name, color, shown in ((ours, (255, 64, 0), ours_threshold), ("OpenCV LSD (320)", (0, 160, 255), 0.5),
                                   ("M-LSD tiny (320)", (0, 200, 0), 0.1)):
            p = real_preds[name][i]
            keep = np.asarray(p["scores"]) >= shown
            panels.append(overlay(img, np.asarray(p["lines"]).reshape(-1, 4)[keep], color))
        panels.append(overlay(img, gt["lines"], (255, 0, 255)))
        Image.fromarray(np.concatenate(panels, 1)).save(od / f"{Path(gt['filename']).stem}.png")
    print(f"wrote {out / 'table.md'}, {out / 'results.json'} and {od}/")


if __name__ == "__main__":
    main()
