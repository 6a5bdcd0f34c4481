"""The ``tplsd`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import List, Optional, Sequence

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


def _expand(inputs: Sequence[str]) -> List[Path]:
    """Files as given; directories as their image files (sorted, not recursive)."""
    out: List[Path] = []
    for s in inputs:
        p = Path(s)
        if p.is_dir():
            out.extend(sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()))
        else:
            out.append(p)
    return out


def _cmd_detect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from . import TplsdError
    from .detector import Detector, default_model_path

    model = args.model or default_model_path()
    if model is None:
        print("error: this build of tplsd ships no default model yet; pass --model PATH.onnx "
              "(and --spec mlsd|tplsd|SPEC.json if the model has no tplsd_spec metadata)", file=sys.stderr)
        return 2
    images = _expand(args.images)
    if not images:
        print("error: no images found in " + " ".join(args.images), file=sys.stderr)
        return 2
    try:
        det = Detector(model, args.spec, provider=args.provider, threads=args.threads,
                       threshold=args.threshold, top_k=args.top_k, min_length=args.min_length)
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


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="tplsd", description="Line segment detection with TP-LSD tri-points.")
    p.add_argument("--version", action="version", version=f"tplsd {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("detect", help="detect line segments in images",
                       description="Detect line segments in images and directories of images.")
    d.add_argument("images", nargs="+", help="image files or directories of images")
    d.add_argument("--model", help="ONNX model (default: the packaged model, if this build has one)")
    d.add_argument("--spec", help="model spec: preset 'tplsd' or 'mlsd', or a JSON file "
                                  "(default: the spec stored in the model)")
    d.add_argument("--threshold", type=float, help="keep segments with score > T (default: the spec's)")
    d.add_argument("--top-k", type=int, help="keep at most K segments per image (default: the spec's)")
    d.add_argument("--min-length", type=float, help="drop segments not longer than this, in map pixels "
                                                    "(default: the spec's)")
    d.add_argument("--json", metavar="OUT.json", help="write [{filename, width, height, lines, scores}] "
                                                       "(the format tplsd eval reads)")
    d.add_argument("--draw", metavar="OUT_DIR", help="write an overlay PNG per image")
    d.add_argument("--provider", default="cpu", help="cpu (default) or cuda[:N]")
    d.add_argument("--threads", type=int, default=0, help="ONNX Runtime threads (default 0: its choice)")
    d.set_defaults(func=_cmd_detect)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
