"""Decoder speed against its peers, in one run on the same maps.

Compares tplsd.decode with the PyTorch CPU reference decode (max_pool2d + nonzero + gather, as the
TP-LSD authors decode) and a NumPy implementation, all on one thread, and reports decode time as a
share of M-LSD tiny's inference at 512 when ../shared (or $TPLSD_SHARED) is present.

    python benches/bench_decode.py [--sizes 256 320 512] [--repeat 50]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

import tplsd


def maps(n, seed):
    rng = np.random.default_rng(seed)
    root = (rng.random((n, n), dtype=np.float32) ** 6).astype(np.float32)
    line = rng.random((n, n), dtype=np.float32)
    disp = (rng.random((4, n, n), dtype=np.float32) * 40 - 20).astype(np.float32)
    return root, line, disp


def torch_decode(torch, F, root, line, disp, alpha=0.5, k=5, thr=0.25):
    s = root * line.pow(alpha)
    pooled = F.max_pool2d(s[None, None], k, stride=1, padding=k // 2)[0, 0]
    keep = (s == pooled) & (s > thr)
    rc = keep.nonzero()
    sc = s[rc[:, 0], rc[:, 1]]
    order = torch.argsort(sc, descending=True, stable=True)
    rc, sc = rc[order], sc[order]
    d = disp[:, rc[:, 0], rc[:, 1]]
    x, y = rc[:, 1].float(), rc[:, 0].float()
    return torch.stack([x + d[0], y + d[1], x + d[2], y + d[3]], 1), sc


def numpy_decode(root, line, disp, alpha=0.5, k=5, thr=0.25):
    s = root * np.sqrt(line) if alpha == 0.5 else root * line ** alpha
    from numpy.lib.stride_tricks import sliding_window_view

    r = k // 2
    padded = np.pad(s, r, constant_values=-np.inf)
    pooled = sliding_window_view(padded, (k, k)).max(axis=(2, 3))
    rows, cols = np.nonzero((s == pooled) & (s > thr))
    sc = s[rows, cols]
    order = np.argsort(-sc, kind="stable")
    rows, cols, sc = rows[order], cols[order], sc[order]
    d = disp[:, rows, cols]
    return np.stack([cols + d[0], rows + d[1], cols + d[2], rows + d[3]], 1), sc


def best_of(fn, repeat):
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times), float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 320, 512])
    ap.add_argument("--repeat", type=int, default=50)
    args = ap.parse_args()
    os.environ.setdefault("RAYON_NUM_THREADS", "1")
    try:
        import torch
        import torch.nn.functional as F

        torch.set_num_threads(1)
    except ImportError:
        torch = None
        print("torch is not installed: the PyTorch reference is skipped (pip install torch)")

    print(f"{'map':>5} {'tplsd ms':>9} {'torch ms':>9} {'numpy ms':>9} {'x torch':>8} {'x numpy':>8}   "
          f"(median of {args.repeat}, 1 thread)")
    for n in args.sizes:
        root, line, disp = maps(n, n)
        _, ours = best_of(lambda root=root, disp=disp, line=line: tplsd.decode(root, disp, line), args.repeat)
        _, npy = best_of(lambda root=root, disp=disp, line=line: numpy_decode(root, line, disp), max(args.repeat // 5, 3))
        ref, _ = numpy_decode(root, line, disp)
        got, _ = tplsd.decode(root, disp, line, clip=False, canonical_order=False)
        assert np.allclose(ref, got), "tplsd and numpy disagree"
        if torch is not None:
            tr, tl, td = map(torch.from_numpy, (root, line, disp))
            _, tor = best_of(lambda tr=tr, tl=tl, td=td: torch_decode(torch, F, tr, tl, td), args.repeat)
            print(f"{n:>5} {ours * 1e3:9.3f} {tor * 1e3:9.3f} {npy * 1e3:9.3f} {tor / ours:8.1f} {npy / ours:8.1f}")
        else:
            print(f"{n:>5} {ours * 1e3:9.3f} {'-':>9} {npy * 1e3:9.3f} {'-':>8} {npy / ours:8.1f}")

    shared = Path(os.environ.get("TPLSD_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
    model = shared / "models/mlsd/mlsd_tiny_512_maps.onnx"
    images = sorted((shared / "data/wireframe/images").glob("*.png"))
    if not model.is_file() or not images:
        print(f"no M-LSD model at {model}: the share of inference time is skipped")
        return 0
    det = tplsd.Detector(model, spec="mlsd")
    from PIL import Image

    img = np.asarray(Image.open(images[0]).convert("RGB"))
    out = det.run(img)
    _, infer = best_of(lambda: det.run(img), 10)
    _, dec = best_of(lambda: tplsd.decode(out["scores"], out["offsets"], spec="mlsd"), args.repeat)
    print(f"M-LSD tiny 512 ({det.input_size[1]}x{det.input_size[0]} input, 256x256 maps): "
          f"preprocess+inference {infer * 1e3:.1f} ms, decode {dec * 1e3:.3f} ms = {100 * dec / infer:.2f}% of inference")
    return 0


if __name__ == "__main__":
    sys.exit(main())
