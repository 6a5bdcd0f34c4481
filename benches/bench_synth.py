"""Speed of the synthetic scene generator, per kind, and of a full training sample.

    python benches/bench_synth.py [--size 320] [--count 40]

One process, one core: images per second for ``tplsd.synth.render`` per scene kind, and for
``SynthDataset`` items (render + augmentation + Rust preprocessing + target encoding), to compare
with the training throughput that ``benches/bench_models.py`` reports.
"""

from __future__ import annotations

import argparse
import time

from tplsd.synth import KINDS, render


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--count", type=int, default=40)
    args = ap.parse_args()
    render(0, args.size)  # warm-up (fonts, imports)
    total, n = 0.0, 0
    for kind in KINDS:
        t = time.perf_counter()
        lines = sum(len(render(k, args.size, kind).lines) for k in range(args.count))
        dt = time.perf_counter() - t
        total, n = total + dt, n + args.count
        print(f"{kind:9s} {args.count / dt:6.1f} images/s  ({lines / args.count:.0f} segments per image)")
    print(f"{'all':9s} {n / total:6.1f} images/s at {args.size}x{args.size}")
    try:
        from tplsd.train.data import Augment, SynthDataset
    except ImportError:
        return
    ds = SynthDataset(args.count, args.size, augment=Augment())
    t = time.perf_counter()
    for i in range(len(ds)):
        ds[i]
    print(f"SynthDataset items (render, augment, preprocess, encode): {len(ds) / (time.perf_counter() - t):.1f} /s")


if __name__ == "__main__":
    main()
