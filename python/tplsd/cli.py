"""The ``tplsd`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


# Decoder options that belong to a model (its outputs, its family's NMS) and have no flag: the
# other fields of the schema (tplsd.DecodeOptions) are flags of detect and export, by their names;
# the fields of a group (refine) by their own names (--snap-px for refine.snap_px).
MODEL_OWNED_OPTIONS = ("alpha", "logits", "nms_kernel", "scale", "clip", "canonical_order")


def _decoder_flags(args: argparse.Namespace) -> dict:
    """The decoder options given as flags (``--top-k`` for ``top_k``, ``--snap-px`` for
    ``refine.snap_px``, ...)."""
    from .codec import decoder_options

    out: dict = {}
    for k, v in decoder_options().items():
        if k in MODEL_OWNED_OPTIONS:
            continue
        if isinstance(v, dict):  # a group: its given fields only, so the spec keeps the others
            group = {f: getattr(args, f) for f in v if getattr(args, f, None) is not None}
            if group:
                out[k] = group
        elif getattr(args, k, None) is not None:
            out[k] = getattr(args, k)
    return out


# The flags of the refine group, one per field: (field, metavar, what it does, default).
_REFINE_FLAGS = (
    ("align_px", "D", "turn and move segments onto the line map's principal axis within D map pixels of them",
     "0 = off"),
    ("snap_px", "D", "move segments sideways onto the line map's ridge, at most D map pixels", "0 = off"),
    ("extend_min_line", "V", "grow segment ends along the line map's ridge while it stays above the line-map value V",
     "0 = off"),
    ("trim_min_line", "V", "pull back segment ends that run past the line map's ridge (above the line-map value V)",
     "0 = off"),
    ("merge_px", "D", "merge segments lying along a better one (ends within D map pixels of it or of its line), "
                      "which grows to cover both and ranks higher", "0 = off"),
    ("merge_weight", "W", "how much each merged segment raises the score, in [0, 1]", "0.2"),
    ("edge_px", "D", "then turn and move segments onto the image's own edge within D map pixels of them, "
                     "at full resolution", "0 = off"),
    ("edge_extend_px", "D", "then grow segment ends along the image's edge while it continues, at most D map pixels",
     "0 = off"),
)


def _add_refine_flags(p: argparse.ArgumentParser, stored: bool) -> None:
    """``--snap-px`` ... on ``p``: for detect overrides of the spec, for export (``stored``) the
    values written into it, which --calibrate decodes with too."""
    for field, metavar, what, default in _REFINE_FLAGS:
        text = (f"refine.{field} stored in the spec, also used by --calibrate: {what} (default {default})" if stored
                else f"refine: {what}{', 0 = off' if default == '0 = off' else ''} (default: the spec's)")
        p.add_argument("--" + field.replace("_", "-"), type=_number, metavar=metavar, help=text)


def _expand(inputs: Sequence[str], recursive: bool = False) -> List[Path]:
    """Files as given; directories as their image files, sorted (``recursive``: in subfolders too)."""
    out: List[Path] = []
    for s in inputs:
        p = Path(s)
        if p.is_dir():
            found = p.rglob("*") if recursive else p.iterdir()
            out.extend(sorted(f for f in found if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()))
        else:
            out.append(p)
    return out


def _output_file_error(path: Optional[str], flag: str) -> Optional[str]:
    """Why ``path`` cannot be written as a file, checked before any work; None when it can."""
    if not path:
        return None
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        return f"{flag} {path} is a folder; give a file name"
    if not parent.is_dir():
        return f"{flag} {path}: the folder {parent} does not exist"
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        return f"{flag} {path}: not writable"
    return None


def _output_dir_error(path: Optional[str], flag: str) -> Optional[str]:
    """Why ``path`` cannot be used (or made) as an output folder; None when it can."""
    if not path:
        return None
    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"{flag} {path} is a file; give a folder"
    if p.is_dir():
        return None if os.access(p, os.W_OK) else f"{flag} {path}: not writable"
    parent = next((q for q in p.parents if q.exists()), Path("."))
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        return f"{flag} {path}: cannot create it under {parent}"
    return None


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} is negative")
    return v


def _positive_int(text: str) -> int:
    v = _non_negative_int(text)
    if v == 0:
        raise argparse.ArgumentTypeError("must be at least 1")
    return v


def _number(text: str) -> float:
    """A finite float (argparse's float also takes nan and inf)."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number")
    return v


def _number_list(text: str) -> List[float]:
    vals = [_number(v) for v in text.split(",") if v.strip()]
    if not vals or any(v <= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: expected positive numbers separated by commas")
    return vals


def _name_clash(images: Sequence[Path], args: argparse.Namespace) -> Optional[str]:
    """Why two inputs would overwrite each other's overlay (``<stem>.png``) or share a JSON
    ``filename`` (the file name, which ``tplsd eval`` matches on); None when they would not."""
    keys = []
    if args.draw:
        keys.append((lambda p: p.stem + ".png", f"overlay in {args.draw}"))
    if args.json:
        keys.append((lambda p: p.name, f"filename in {args.json}"))
    for key, what in keys:
        seen: Dict[str, Path] = {}
        for p in images:
            k = key(p)
            if k in seen:
                if seen[k] == p:
                    return f"{p} is given twice"
                return f"{seen[k]} and {p} would both have the {what} {k!r}; run them separately"
            seen[k] = p
    return None


def _cmd_detect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from . import TplsdError
    from .detector import Detector, default_model_path

    model = args.model or default_model_path()
    if model is None:
        print("error: this build of tplsd has no default model (tplsd/models/default.onnx); pass --model PATH.onnx "
              "(and --spec mlsd|tplsd|SPEC.json if the model has no tplsd_spec metadata)", file=sys.stderr)
        return 2
    for problem in (_output_file_error(args.json, "--json"), _output_dir_error(args.draw, "--draw")):
        if problem:
            print(f"error: {problem}", file=sys.stderr)
            return 2
    images = _expand(args.images, recursive=args.recursive)
    if not images:
        print("error: no images found in " + " ".join(args.images), file=sys.stderr)
        return 2
    if not args.recursive:
        subfolders = [d for s in args.images if Path(s).is_dir() for d in Path(s).iterdir() if d.is_dir()]
        if subfolders:
            print(f"note: {len(subfolders)} subfolder(s) not searched (e.g. {subfolders[0]}); pass --recursive to "
                  "include them", file=sys.stderr)
    clash = _name_clash(images, args)
    if clash:
        print(f"error: {clash}", file=sys.stderr)
        return 2
    try:
        det = Detector(model, args.spec, provider=args.provider, threads=args.threads, **_decoder_flags(args))
    except TplsdError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.draw:
        os.makedirs(args.draw, exist_ok=True)
    records, failed = [], []
    for path in tqdm(images, desc="detect", unit="img", disable=None if len(images) > 1 else True, file=sys.stderr):
        try:
            r = det.detect(path)
            if args.draw:
                r.draw().save(Path(args.draw) / (path.stem + ".png"))
        except (TplsdError, OSError) as e:
            failed.append(path)
            tqdm.write(f"error: {e}", file=sys.stderr)
            continue
        rec = r.to_dict()
        rec["filename"] = path.name if args.json else str(path)
        records.append(rec)
        if not args.json:
            print(f"{path}\t{len(r)} segments")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f)
        print(f"wrote {len(records)} records to {args.json}", file=sys.stderr)
    if args.draw:
        print(f"wrote {len(records)} overlays to {args.draw}", file=sys.stderr)
    if failed:
        print(f"error: {len(failed)} of {len(images)} images failed: " + ", ".join(map(str, failed)), file=sys.stderr)
        return 1
    return 0


def _cmd_label(args: argparse.Namespace) -> int:
    from . import TplsdError
    from .detector import Detector, label_images

    images = _expand(args.images, recursive=True)
    if not images:
        print("error: no images found in " + " ".join(args.images), file=sys.stderr)
        return 2
    out = Path(args.out)
    problem = _output_file_error(args.out, "--out")
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    root = Path(args.root) if args.root else Path(os.path.commonpath([p.resolve().parent for p in images]))
    try:
        [p.resolve().relative_to(root.resolve()) for p in images]
    except ValueError:
        print(f"error: --root {root} does not contain every image", file=sys.stderr)
        return 2
    try:
        det = Detector(args.model, args.spec, threads=args.threads, threshold=args.threshold,
                       min_length=args.min_length)
    except TplsdError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    records, failed = label_images(det, images, root)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(records, f)
    os.replace(tmp, out)
    n = sum(len(r["lines"]) for r in records)
    print(f"wrote {len(records)} images, {n} segments to {out} (file names relative to {root}; "
          f"train with --images {root})", file=sys.stderr)
    if failed:
        print(f"warning: {len(failed)} of {len(images)} images could not be read and were skipped: "
              + ", ".join(map(str, failed[:10])) + (" ..." if len(failed) > 10 else ""), file=sys.stderr)
        return 1
    return 0


LCNN_FH_THRESHOLDS = [0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.97, 0.99, 0.995, 0.999, 0.9995, 0.9999]


def _fh_thresholds(text: Optional[str]):
    """None (default sweep), 'lcnn', 'lin:LO:HI:N', 'log:LO:HI:N' or a comma-separated list."""
    if text is None:
        return None
    if text == "lcnn":
        return LCNN_FH_THRESHOLDS
    if text.startswith(("lin:", "log:")):
        kind = text[:3]
        try:
            lo, hi, n = text[4:].split(":")
            import numpy as np

            if kind == "lin":  # rounded: 0.01 + k * 0.01 prints as the threshold it is
                return [round(float(v), 10) for v in np.linspace(float(lo), float(hi), int(n))]
            return [float(v) for v in np.geomspace(float(lo), float(hi), int(n))]
        except ValueError:
            raise argparse.ArgumentTypeError(f"--fh-thresholds {text!r}: expected {kind}:LO:HI:N") from None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fh-thresholds {text!r}: expected numbers separated by commas") from None


def _cmd_eval(args: argparse.Namespace) -> int:
    from . import TplsdError
    from .io import load_ground_truth, load_predictions
    from .metrics import METRICS, evaluate

    for problem in (_output_file_error(args.json, "--json"), _output_file_error(args.plot, "--plot")):
        if problem:
            print(f"error: {problem}", file=sys.stderr)
            return 2
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print("error: --plot needs matplotlib: pip install 'tplsd[eval]'", file=sys.stderr)
            return 2

    metrics = tuple(m.strip().lower() for m in args.metrics.split(",") if m.strip())
    bad = [m for m in metrics if m not in METRICS]
    if bad:
        print(f"error: unknown metrics {bad}; choose from {','.join(METRICS)}", file=sys.stderr)
        return 2
    try:
        gt = load_ground_truth(args.gt)
        pred = load_predictions(args.pred, gt)
        sap_t = args.sap_thresholds
        import warnings

        with warnings.catch_warnings():  # the report's unmatched records are printed below
            warnings.simplefilter("ignore", UserWarning)
            report = evaluate(pred, gt, metrics, sap_thresholds=sap_t, fh_thresholds=args.fh_thresholds,
                              fh_per_image=args.fh_per_image, progress=True)
    except (TplsdError, OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    c = report["counts"]
    print(f"{c['images']} images, {c['gt']} ground-truth segments, {c['pred']} predicted segments")
    keys = [k for k in report if k.startswith("sAP")] + [k for k in ("LAP", "LAP_standard", "FH", "APH") if k in report]
    print("  ".join(f"{k:>12}" for k in keys))
    print("  ".join(f"{report[k]:>12.4f}" if k == "FH" else f"{report[k]:>12.2f}" for k in keys))
    for k, v in report["warnings"].items():
        if v:
            print(f"warning: {v} {k.replace('_', ' ')}", file=sys.stderr)
    un = report["unmatched"]
    if un["pred_without_gt"]:
        print(f"warning: {len(un['pred_without_gt'])} prediction records have no ground truth and were not scored: "
              + ", ".join(un["pred_without_gt"][:10]) + (" ..." if len(un["pred_without_gt"]) > 10 else ""), file=sys.stderr)
    if un["gt_without_pred"]:
        print(f"warning: {len(un['gt_without_pred'])} images have no predictions (their ground truth counts as missed)",
              file=sys.stderr)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
        print(f"wrote {args.json}", file=sys.stderr)
    if args.plot:
        from .plot import plot_reports

        plot_reports(report, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def _need_torch(command: str) -> bool:
    try:
        import torch  # noqa: F401
        import torchvision  # noqa: F401
    except ImportError as e:
        print(f"tplsd {command}: needs the training extra ({e.name} is missing): pip install 'tplsd[train]'",
              file=sys.stderr)
        return False
    return True


def _cmd_train(args: argparse.Namespace) -> int:
    from . import TplsdError

    if not _need_torch("train"):
        return 2
    from .train.trainer import load_config, train

    if args.recipe:
        from .train import recipe

        if args.config or any(v is not None for v in (args.data, args.images, args.val, args.val_images, args.resume)):
            print("tplsd train: --recipe takes the place of --config, --data, --images, --val, --val-images and --resume "
                  "(a recipe resumes by itself)", file=sys.stderr)
            return 2
        try:
            recipe.run(args.recipe, args.shared, None if args.out == "runs/train" else args.out, args.export,
                       list(args.set or []))
        except (ValueError, FileNotFoundError, TplsdError) as e:
            print(f"tplsd train: {e}", file=sys.stderr)
            return 2
        return 0
    if not args.config:
        print("tplsd train: give --config (a TOML file or bundled config) or --recipe", file=sys.stderr)
        return 2
    overrides = list(args.set or [])
    for flag, key in ((args.data, "data.train"), (args.images, "data.train_images"), (args.val, "data.val"),
                      (args.val_images, "data.val_images")):
        if flag is not None:
            overrides.append(f"{key}={json.dumps(flag)}")
    try:
        cfg = load_config(args.config, overrides)
    except (ValueError, FileNotFoundError) as e:
        print(f"tplsd train: {e}", file=sys.stderr)
        return 2
    resume = args.resume
    if resume == "auto":
        last = Path(args.out) / "last.pt"
        resume = last if last.exists() else None
    if resume is not None and not Path(resume).exists():
        print(f"tplsd train: --resume {resume}: no such checkpoint", file=sys.stderr)
        return 2
    try:
        metrics = train(cfg, args.out, resume)
    except (ValueError, FileNotFoundError, TplsdError) as e:  # bad data or settings, found at the start
        print(f"tplsd train: {e}", file=sys.stderr)
        return 2
    if metrics:
        print(json.dumps(metrics))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    if not _need_torch("export"):
        return 2
    from .train.export import export_onnx
    from .codec import _over
    from .train.trainer import load_checkpoint

    try:
        model, cfg = load_checkpoint(args.checkpoint)
    except (ValueError, FileNotFoundError) as e:
        print(f"tplsd export: {e}", file=sys.stderr)
        return 2
    refine = {k: v for k, v in _decoder_flags(args).items() if k != "threshold"}
    cfg["decode"] = _over(cfg["decode"], refine)  # calibrate with the decoding the spec will hold
    threshold = args.threshold
    if args.calibrate:
        from .train.trainer import calibrate_threshold

        try:
            threshold = calibrate_threshold(model, cfg)
        except ValueError as e:
            print(f"tplsd export: {e}", file=sys.stderr)
            return 2
        print(f"calibrated threshold {threshold:.4f} (best sF10 on the validation set)", file=sys.stderr)
    if args.input_size:
        model.cfg.input_size = int(args.input_size)
    decode = {**refine, **({} if threshold is None else {"threshold": threshold})}
    spec = export_onnx(model, args.output, family=args.family or f"tplsd-{cfg['model']['name']}", decode=decode,
                       dynamic=args.dynamic)
    print(f"wrote {args.output} ({Path(args.output).stat().st_size / 1e6:.1f} MB, input {spec['input_size']})",
          file=sys.stderr)
    return 0


def _cmd_quantize(args: argparse.Namespace) -> int:
    try:
        import onnx  # noqa: F401
    except ImportError:
        print("tplsd quantize: needs onnx: pip install 'tplsd[train]' (or onnx alone)", file=sys.stderr)
        return 2
    from . import TplsdError
    from .train.quantize import QUANTIZE_MODULES, evenly_spaced, quantize_onnx

    problem = _output_file_error(args.output, "OUTPUT")
    if problem:
        print(f"tplsd quantize: {problem}", file=sys.stderr)
        return 2
    missing = [s for s in [args.model, *args.images] if not Path(s).exists()]
    if missing:
        print(f"tplsd quantize: no such file or folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    images = _expand(args.images, recursive=True)
    if not images:
        print("tplsd quantize: no images found in " + " ".join(args.images), file=sys.stderr)
        return 2
    modules = args.modules.split(",") if args.modules else list(QUANTIZE_MODULES)
    try:
        chosen = evenly_spaced(images, min(args.count, len(images)))
        nodes = quantize_onnx(args.model, args.output, modules, chosen, calibration=args.calibration, progress=True)
    except (ValueError, TplsdError, OSError) as e:
        print(f"tplsd quantize: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.output} ({Path(args.output).stat().st_size / 1e6:.1f} MB): {len(nodes)} convolutions of "
          f"{', '.join(modules)} in 8 bits, calibrated ({args.calibration}) on {len(chosen)} images", file=sys.stderr)
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from .synth import KINDS, write_dataset

    kinds = args.kind.split(",") if args.kind else None
    bad = [k for k in kinds or [] if k not in KINDS]
    if bad:
        print(f"tplsd synth: unknown kind {bad[0]!r}; choose from {', '.join(KINDS)}", file=sys.stderr)
        return 2
    if args.count < 1 or args.size < 16:
        print("tplsd synth: --count must be at least 1 and --size at least 16", file=sys.stderr)
        return 2
    path = write_dataset(args.out, args.count, args.size, seed=args.seed, split=args.split, kinds=kinds,
                         split_t_junctions=args.split_t_junctions)
    print(f"wrote {args.count} images to {Path(args.out) / 'images'} and their lines to {path}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .train import list_configs, list_recipes

    p = argparse.ArgumentParser(prog="tplsd", description="Line segment detection with TP-LSD tri-points.")
    p.add_argument("--version", action="version", version=f"tplsd {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("detect", help="detect line segments in images",
                       description="Detect line segments in images and directories of images.")
    d.add_argument("images", nargs="+", help="image files or directories of images")
    d.add_argument("--model", help="ONNX model (default: the packaged model, if this build has one)")
    d.add_argument("--spec", help="model spec: preset 'tplsd' or 'mlsd', or a JSON file "
                                  "(default: the spec stored in the model)")
    d.add_argument("--threshold", type=_number, help="keep segments with score > T (default: the spec's; "
                                                     "0.01 to evaluate, as MODEL_CARD.md does)")
    d.add_argument("--top-k", type=_positive_int, help="keep at most K segments per image (default: the spec's)")
    d.add_argument("--min-length", type=_number, help="drop segments not longer than this, in map pixels "
                                                    "(default: the spec's)")
    d.add_argument("--length-scale", type=_number, metavar="S", help="rank short segments lower: scores times "
                                                                   "1 - exp(-length / S), length in map pixels, "
                                                                   "0 = off (default: the spec's)")
    d.add_argument("--dedupe", type=_number, metavar="D", help="drop segments whose endpoints both lie within D map "
                                                             "pixels of a better one, 0 = off (default: the spec's)")
    _add_refine_flags(d, stored=False)
    d.add_argument("--json", metavar="OUT.json", help="write [{filename, width, height, lines, scores}] "
                                                       "(the format tplsd eval reads; filename: the file's name)")
    d.add_argument("--draw", metavar="OUT_DIR", help="write an overlay OUT_DIR/<stem>.png per image")
    d.add_argument("--provider", default="cpu", help="cpu (default) or cuda[:N]")
    d.add_argument("--threads", type=_non_negative_int, default=0, help="ONNX Runtime threads (default 0: its choice)")
    d.add_argument("--recursive", action="store_true", help="also search the subfolders of directories given")
    d.set_defaults(func=_cmd_detect)

    e = sub.add_parser("eval", help="evaluate predictions: sAP, LAP, FH/APH",
                       description="Evaluate line predictions against ground truth with sAP (L-CNN), LAP (TP-LSD) "
                                   "and FH/APH (Wireframe benchmark).")
    e.add_argument("--gt", required=True, help="ground truth: L-CNN/HAWP JSON, or a YorkUrban directory of "
                                               "*LinesAndVP.mat")
    e.add_argument("--pred", required=True, help="predictions: tplsd detect --json output, HAWP JSON, or a "
                                                 "directory of L-CNN npz files")
    e.add_argument("--metrics", default="sap,lap,fh", help="comma-separated subset of sap,lap,fh (default all)")
    e.add_argument("--sap-thresholds", default=[5.0, 10.0, 15.0], type=_number_list,
                   help="sAP distance thresholds, comma-separated (default 5,10,15)")
    e.add_argument("--fh-thresholds", type=_fh_thresholds, default=None,
                   help="FH score thresholds: comma list, 'lcnn' (L-CNN's 12), lin:LO:HI:N or log:LO:HI:N "
                        "(default 0.05,0.10,...,0.95; MODEL_CARD.md uses lin:0.01:0.99:99)")
    e.add_argument("--fh-per-image", action="store_true",
                   help="average FH precision/recall per image (original Wireframe code) instead of summing pixels")
    e.add_argument("--json", metavar="REPORT.json", help="write the full report")
    e.add_argument("--plot", metavar="PR.png", help="draw the precision-recall curves")
    e.set_defaults(func=_cmd_eval)

    lb = sub.add_parser("label", help="label images with a teacher model, as training ground truth",
                        description="Run a teacher model on images (folders are searched recursively) and write "
                                    "its segments as Wireframe-layout ground truth [{filename, width, height, lines, scores}], "
                                    "which tplsd train --data and tplsd eval --gt read (scores: the teacher's, for "
                                    "targets.score_full; the file also reads as tplsd eval --pred). Deterministic; unreadable "
                                    "images are named and skipped (exit status 1), the rest are kept.")
    lb.add_argument("images", nargs="+", help="image files or directories of images")
    lb.add_argument("--model", required=True, help="teacher ONNX model, e.g. mlsd_large_512_maps.onnx")
    lb.add_argument("--spec", help="model spec: preset 'tplsd', 'mlsd' or 'mobile', or a JSON file "
                                   "(default: the spec stored in the model)")
    lb.add_argument("--threshold", type=_number, default=0.25, help="keep segments with score > T (default 0.25)")
    lb.add_argument("--min-length", type=_number, default=10.0,
                    help="drop segments not longer than this, in the model's map pixels (default 10)")
    lb.add_argument("--out", required=True, metavar="LABELS.json", help="ground truth file to write")
    lb.add_argument("--root", help="file names are written relative to this folder (default: the inputs' "
                                   "common folder); pass it to tplsd train as --images")
    lb.add_argument("--threads", type=_non_negative_int, default=0, help="ONNX Runtime threads (default 0: its choice)")
    lb.set_defaults(func=_cmd_label)

    t = sub.add_parser("train", help="train a TP-LSD model (needs tplsd[train])",
                       description="Train a TP-LSD network. CONFIG is a TOML file or a bundled config "
                                   f"({', '.join(list_configs())}). To fine-tune a checkpoint or an exported ONNX file "
                                   "rather than resume it: --set model.init='PATH'. Multi-GPU or multi-node: run under "
                                   "torchrun, e.g. torchrun --nproc_per_node 4 -m tplsd train --config lite ...")
    t.add_argument("--config", help="TOML config file or bundled config name")
    t.add_argument("--recipe", help="a whole multi-stage training in one file (bundled: "
                                    f"{', '.join(list_recipes())}): labels, stages and export; run it again to resume")
    t.add_argument("--shared", default="../shared", help="with --recipe: the folder of the teacher, encoder and photos "
                                                         "(default ../shared)")
    t.add_argument("--export", metavar="OUT.onnx", help="with --recipe: where to write the model (default: the "
                                                        "recipe's, else OUT/model.onnx)")
    t.add_argument("--data", help="training annotations (Wireframe/HAWP JSON, tplsd synth JSON, YorkUrban "
                                  "folder) or 'synth' (sets data.train)")
    t.add_argument("--images", help="image folder for --data (default: 'images' beside it)")
    t.add_argument("--val", help="validation annotations, 'synth', or '' for none (sets data.val)")
    t.add_argument("--val-images", help="image folder for --val")
    t.add_argument("--out", default="runs/train", help="run directory: checkpoints, log.jsonl, tb/ (default runs/train; "
                                                       "with --recipe runs/RECIPE)")
    t.add_argument("--resume", metavar="CKPT", help="continue from a checkpoint (same run: optimiser, schedule, data order); "
                                                  "'auto': OUT/last.pt if it exists")
    t.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a config value (repeatable), e.g. --set optim.epochs=10")
    t.set_defaults(func=_cmd_train)

    x = sub.add_parser("export", help="export a training checkpoint to ONNX (needs tplsd[train])",
                       description="Export a checkpoint to ONNX (opset 19, standard DeformConv) with its model "
                                   "spec in the metadata, so tplsd detect --model OUT.onnx needs no other flag.")
    x.add_argument("checkpoint", help="checkpoint written by tplsd train (last.pt or best.pt)")
    x.add_argument("output", help="ONNX file to write")
    x.add_argument("--input-size", type=_positive_int, help="input size (default: the training size)")
    x.add_argument("--threshold", type=_number, help="default score threshold stored in the spec (default 0.25)")
    x.add_argument("--calibrate", action="store_true",
                   help="store instead the threshold at the best sF10 on the checkpoint's validation set")
    x.add_argument("--top-k", type=_positive_int, help="default maximum number of segments stored in the spec")
    x.add_argument("--min-length", type=_number, help="default minimum length (map pixels) stored in the spec")
    x.add_argument("--length-scale", type=_number, metavar="S", help="length_scale stored in the spec, also used by "
                                                                   "--calibrate: scores times 1 - exp(-length / S), "
                                                                   "length in map pixels (default 0 = off)")
    x.add_argument("--dedupe", type=_number, help="default dedupe distance (map pixels) stored in the spec, also used by "
                                                "--calibrate: drop segments lying on a better one (default 0 = off)")
    _add_refine_flags(x, stored=True)
    x.add_argument("--family", help="model family name stored in the spec (default tplsd-<variant>)")
    x.add_argument("--dynamic", action="store_true", help="dynamic batch and input size in the graph "
                                                          "(the spec still names one input size)")
    x.set_defaults(func=_cmd_export)

    from .train.quantize import CALIBRATIONS, QUANTIZE_MODULES

    qz = sub.add_parser("quantize", help="put a model's heavy convolutions in 8 bits, for CPU speed (needs onnx)",
                        description="Write MODEL (an ONNX file from tplsd export, or the packaged default model) with "
                                    "the convolutions of --modules in 8 bits (ONNX Runtime static quantization, QDQ; "
                                    "weights per channel in 7 bits, activations calibrated on COUNT of IMAGES, evenly "
                                    "spaced in name order; deterministic), the rest float, its spec kept. Check the "
                                    "result on your own validation images (tools/validate_models.py): MODEL_CARD.md, "
                                    "'Faster on a CPU: 8 bits', has the default model's numbers.")
    qz.add_argument("model", help="ONNX model written by tplsd export (with its torch module names in the graph)")
    qz.add_argument("output", help="ONNX file to write")
    qz.add_argument("images", nargs="+", help="calibration image files or folders (searched recursively): photos like "
                                              "those the model will see, not your test set")
    qz.add_argument("--count", type=_positive_int, default=32, help="calibration images to use (default 32)")
    qz.add_argument("--modules", help="comma list of the network's modules to quantize (default, for mobile-mlsd "
                                      "networks such as the default model: " + ",".join(QUANTIZE_MODULES) + ")")
    qz.add_argument("--calibration", choices=CALIBRATIONS, default=CALIBRATIONS[0],
                    help="each activation's 8-bit range: the middle 99.99%% of its values on the images (percentile, "
                         "the default) or all of them (minmax)")
    qz.set_defaults(func=_cmd_quantize)

    y = sub.add_parser("synth", help="render synthetic scenes with line ground truth",
                       description="Render synthetic man-made scenes with exact, occlusion-aware line ground truth: "
                                   "OUT/images/*.png and OUT/SPLIT.json in the Wireframe (L-CNN) layout, readable by "
                                   "tplsd train --data and tplsd eval --gt.")
    y.add_argument("--out", required=True, help="output folder")
    y.add_argument("--count", type=_positive_int, required=True, help="number of scenes")
    y.add_argument("--size", type=_positive_int, default=320, help="image width and height (default 320)")
    y.add_argument("--seed", type=_non_negative_int, default=0, help="first scene number; scene k is always the same (default 0)")
    y.add_argument("--split", default="train", help="name of the JSON file (default train)")
    y.add_argument("--kind", help="comma list of room, corridor, facade, shapes (default: a mix)")
    y.add_argument("--split-t-junctions", action="store_true",
                   help="the first ground truth (stages 1-4 of the default model): split segments where "
                        "another segment ends on them (default: whole through T-junctions, as in Wireframe)")
    y.set_defaults(func=_cmd_synth)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
