"""Compare models (or decoder settings) on the synthetic validation scenes, as the default model's
stages and decoding were chosen (MODEL_CARD.md), without touching any real image.

    python tools/validate_models.py MODEL.onnx [MODEL2.onnx ...] [--count 64] [--out out/validate]
        [--photos runs/default/labels-val.json --photos-images ../shared/data/photos] [--option KEY=VALUE]

Each model runs through :class:`tplsd.Detector` at its own input size on the validation scenes
(numbers from 1,000,000,000, which no training run draws and which the trainer validates on),
rendered at 320, once as rendered ("plain") and once zoomed in 1.6 to 3x as the training stages 3
to 8 zoom their scenes ("zoomed": a random crop per scene, the same for every model). Each is
decoded twice at threshold 0.01, so that the metrics see the whole precision-recall curve: as its
spec decodes ("spec") and with ``dedupe`` and every refinement (``refine``) off ("raw"; both keep
the spec's peaks and scores: PFM's alpha, NMS, top-K, the length filter and ``length_scale``).
``--photos LABELS.json --photos-images DIR`` adds a set of real photos with teacher labels (a
recipe's validation split: the photos chosen by file name that no stage trains on).
``--option KEY=VALUE`` adds decoder options to the "spec" decoding of every model (a field of
``refine`` as ``refine.merge_px=1.5``). Prints and
writes a table (sAP10, LAP, FH per set and decoding) and ``results.json`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

import tplsd
import tplsd.metrics as M
from tplsd.lines import clip_lines
from tplsd.synth import render
from tplsd.train.data import affine

VAL_SEED = 1_000_000_000
ZOOM = (1.6, 3.0)
FH_THRESHOLDS = [round(0.01 * i, 2) for i in range(1, 100)]
# "raw": what the spec does after the peaks are found and scored is turned off; how they are found
# and scored (PEAKS: PFM's alpha, NMS, top-K, the length filter and length_scale) is the spec's in both decodings.
RAW = {"dedupe": 0.0, "refine": {"align_px": 0.0, "snap_px": 0.0, "extend_min_line": 0.0, "trim_min_line": 0.0, "merge_px": 0.0,
                                 "edge_px": 0.0, "edge_extend_px": 0.0}}
PEAKS = ("alpha", "nms_kernel", "top_k", "min_length", "length_scale")


def scenes(count: int):
    """The plain and zoomed validation sets: lists of images and ground-truth records."""
    plain, zoomed = ([], []), ([], [])
    for k in range(count):
        s = render(VAL_SEED + k, 320)
        gt = {"filename": f"synth_{VAL_SEED + k}.png", "width": 320, "height": 320}
        plain[0].append(s.image)
        # float32, as the validation numbers in MODEL_CARD.md were computed
        plain[1].append({**gt, "lines": clip_lines(s.lines, 320, 320).astype(np.float32)})
        rng = np.random.default_rng([VAL_SEED + k, 7])
        img, lines = affine(s.image, s.lines, 0.0, rng.uniform(*ZOOM), rng, 4.0)
        zoomed[0].append(img)
        zoomed[1].append({**gt, "lines": lines})
    return {"plain": plain, "zoomed": zoomed}


def parse_option(text: str):
    """``KEY=VALUE``: an integer (``nms_kernel=3``), ``true``/``false``, or a number."""
    key, _, value = text.partition("=")
    if not value:
        raise argparse.ArgumentTypeError(f"--option {text!r}: expected KEY=VALUE, e.g. refine.merge_px=1.5")
    if value.lower() in ("true", "false"):
        return key, value.lower() == "true"
    try:
        return key, int(value)
    except ValueError:
        pass
    try:
        return key, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--option {text!r}: {value!r} is not a number, an integer or true/false") from None


def options_of(pairs):
    """``[(key, value)]`` as decoder options: ``refine.merge_px`` is the ``merge_px`` of ``refine``."""
    out: dict = {}
    for key, value in pairs:
        group, _, field = key.rpartition(".")
        (out.setdefault(group, {}) if group else out)[field] = value
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="ONNX models with a tplsd spec")
    ap.add_argument("--count", type=int, default=64, help="validation scenes (default 64, as the trainer)")
    ap.add_argument("--option", type=parse_option, action="append", default=[],
                    help="a decoder option for the 'spec' decoding, KEY=VALUE (repeatable)")
    ap.add_argument("--photos", metavar="LABELS.json", help="also a set of real photos with teacher labels, e.g. a "
                                                            "recipe's validation split (runs/default/labels-val.json)")
    ap.add_argument("--photos-images", metavar="DIR", help="the folder --photos names its files in "
                                                          "(e.g. ../shared/data/photos)")
    ap.add_argument("--out", default="out/validate")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sets = scenes(args.count)
    if args.photos:
        from PIL import Image

        from tplsd.io import load_ground_truth

        gts = load_ground_truth(args.photos)
        root = Path(args.photos_images or Path(args.photos).parent)
        sets["photos"] = ([np.asarray(Image.open(root / g["filename"]).convert("RGB")) for g in gts], gts)
    results = {}
    detectors = {}
    for path in args.models:  # every model and option checked before the long part
        try:
            detectors[path] = tplsd.Detector(path, **options_of(args.option))
        except tplsd.TplsdError as e:
            raise SystemExit(f"error: {path}: {e}") from None
    for path, det in detectors.items():
        decodings = {"spec": {}, "raw": RAW}
        for (set_name, (images, gts)) in sets.items():
            for dec_name, options in decodings.items():
                preds = []
                for img, gt in tqdm(list(zip(images, gts)), desc=f"{Path(path).name} {set_name} {dec_name}",
                                    leave=False):
                    r = det.detect(img, threshold=0.01, **options)
                    preds.append({"filename": gt["filename"], "lines": r.lines, "scores": r.scores})
                rep = M.evaluate(preds, gts, fh_thresholds=FH_THRESHOLDS)
                results.setdefault(path, {})[f"{set_name} {dec_name}"] = {k: rep[k] for k in ("sAP10", "LAP", "FH")}
    cols = [f"{s} {d}" for s in sets for d in ("spec", "raw")]
    md = ["| model | " + " | ".join(f"{c}: sAP10 / LAP / FH" for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for path, row in results.items():
        md.append(f"| {path} | " + " | ".join(f"{row[c]['sAP10']:.1f} / {row[c]['LAP']:.1f} / {row[c]['FH']:.3f}"
                                              for c in cols) + " |")
    text = "\n".join(md)
    print(text)
    (out / "table.md").write_text(text + "\n")
    (out / "results.json").write_text(json.dumps({"options": options_of(args.option), "results": results}, indent=1))


if __name__ == "__main__":
    main()
