"""Time per image of the default model beside M-LSD tiny 320, in one run, through tplsd.Detector
(Rust preprocessing, ONNX Runtime on the CPU, decoding with each model's shipped options).

    python benches/bench_speed.py [--shared ../shared] [--model MODEL.onnx] [--rounds 5] [--threads 0]

Images: the 49 Wireframe images (decoded beforehand, so file decoding is not timed). Each round
runs one model over all of them, then the other (the order alternates by round), so that both see
the same machine over the run. They are not interleaved image by image: ONNX Runtime's threads
spin for a while after each run, and a session run straight after another one's competes with
those threads (measured here: both models about 2.2 times slower, and the ratio understated, 1.27
against 1.42 for the two models run alone). Each time is the median over ``--rounds`` passes.
Prints milliseconds per image, images per second and the ratio (issue target: at most 1.5 x
M-LSD tiny 320), and the ratio round by round (each round's two medians, adjacent passes under
about the same load): their median and range, to show how much the machine moved it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
from PIL import Image

import tplsd


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", default=os.environ.get("TPLSD_SHARED", "../shared"))
    ap.add_argument("--model", default=None, help="default: the packaged model")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="ONNX Runtime threads (0: its choice)")
    args = ap.parse_args()
    shared = Path(args.shared)
    paths = sorted((shared / "data" / "wireframe" / "images").glob("*.png"))
    if not paths:
        raise SystemExit(f"no images under {shared}/data/wireframe/images; pass --shared")
    images = [np.asarray(Image.open(p).convert("RGB")) for p in paths]
    ours = tplsd.Detector(args.model, threads=args.threads)
    peer = tplsd.Detector(shared / "models" / "mlsd" / "mlsd_tiny_320_maps.onnx", "mlsd", threads=args.threads)
    for img in images[:3]:  # warm-up
        ours(img), peer(img)
    times: dict = {"ours": [], "peer": []}
    rounds = []  # per round: our median over the images / the peer's
    for r in range(args.rounds):
        order = (("ours", ours), ("peer", peer))
        this = {}
        for key, det in order[:: 1 if r % 2 == 0 else -1]:
            t_round = []
            for img in images:
                t = time.perf_counter()
                det(img)
                t_round.append(time.perf_counter() - t)
            times[key] += t_round
            this[key] = statistics.median(t_round)
        rounds.append(this["ours"] / this["peer"])
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    fam = ours.spec["family"]
    print(f"{len(images)} images x {args.rounds} rounds, ONNX Runtime threads {args.threads or 'default'}")
    print(f"{'model':<28} {'ms/image':>9} {'images/s':>9}")
    print(f"{fam + ' ' + str(ours.input_size[0]):<28} {med['ours']:>9.1f} {1e3 / med['ours']:>9.1f}")
    print(f"{'M-LSD tiny 320':<28} {med['peer']:>9.1f} {1e3 / med['peer']:>9.1f}")
    print(f"ratio {med['ours'] / med['peer']:.2f} x M-LSD tiny 320 (target <= 1.5)")
    print(f"per round: median {statistics.median(rounds):.2f}, {min(rounds):.2f} to {max(rounds):.2f} "
          f"over {len(rounds)} rounds")


if __name__ == "__main__":
    main()
