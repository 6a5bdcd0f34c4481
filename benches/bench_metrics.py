"""Evaluator speed against its peers, in one run on the same synthetic set.

462 images of 640 x 480 (the Wireframe test set's count), 40 to 110 ground-truth segments each
(the test set's mean is 74) of 10 to 150 pixels, and 1000 predictions each, as a detector run at a
low threshold gives: 600 noisy, partly truncated copies of ground-truth segments (several per
segment) and 400 short clutter segments, with random scores. Times:

- sAP (5, 10, 15): tplsd vs a NumPy implementation of L-CNN's algorithm vs ``line-seg-eval``;
- LAP: tplsd;
- FH/APH at 12 thresholds: tplsd on all images vs ``pyedgeeval``'s BSDS matcher on a few images,
  extrapolated to the whole set.

    python benches/bench_metrics.py [--images 462] [--bsds-images 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import tplsd.metrics as M
from tplsd import _core
from tplsd.cli import LCNN_FH_THRESHOLDS as LCNN_FH

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference import lcnn_sap  # noqa: E402

W, H = 640, 480


def _segments(rng, n, lo, hi):
    mid = rng.uniform(0, 1, (n, 2)) * [W, H]
    ang = rng.uniform(0, np.pi, n)
    half = rng.uniform(lo, hi, n)[:, None] / 2 * np.stack([np.cos(ang), np.sin(ang)], 1)
    return np.clip(np.concatenate([mid - half, mid + half], 1), 0, [W, H, W, H])


def synthetic(n_images, n_pred=1000, seed=0):
    rng = np.random.default_rng(seed)
    gts, preds = [], []
    for i in range(n_images):
        g = _segments(rng, int(rng.integers(40, 111)), 10, 150)
        src = g[rng.integers(0, len(g), 600)]
        keep = rng.uniform(0.6, 1.0, (600, 1))  # truncated copies
        copies = np.concatenate([src[:, :2], src[:, :2] + (src[:, 2:] - src[:, :2]) * keep], 1)
        copies = np.clip(copies + rng.normal(0, 1.5, copies.shape), 0, [W, H, W, H])
        p = np.concatenate([copies, _segments(rng, n_pred - 600, 5, 60)])
        s = rng.random(n_pred)
        gts.append({"filename": f"{i:06d}.png", "width": W, "height": H, "lines": g})
        preds.append({"filename": f"{i:06d}.png", "lines": p, "scores": s})
    return preds, gts


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=462)
    ap.add_argument("--bsds-images", type=int, default=2)
    args = ap.parse_args()
    preds, gts = synthetic(args.images)
    n_pred = sum(len(p["scores"]) for p in preds)
    print(f"{args.images} images, {sum(len(g['lines']) for g in gts)} GT, {n_pred} predictions")

    t_ours, r = timed(lambda: M.sap(preds, gts))
    frame = np.array([128 / W, 128 / H, 128 / W, 128 / H])
    # The NumPy L-CNN and line-seg-eval match in array order: give them score order.
    ranked = [(p["lines"][o] * frame, p["scores"][o]) for p in preds for o in [np.argsort(-p["scores"], kind="stable")]]
    t_np, ref = timed(lambda: lcnn_sap(ranked, [g["lines"] * frame for g in gts]))
    assert all(abs(r[f"sAP{t}"] - ref[t]) < 1e-6 for t in (5, 10, 15)), (r, ref)
    line = f"sAP   tplsd {t_ours:7.3f} s | NumPy L-CNN {t_np:7.3f} s ({t_np / t_ours:6.1f}x)"
    try:
        import line_seg_eval as lse

        def run_lse():
            ev = lse.LINEeval_endpoints([5, 10, 15])
            for (p, s), g in zip(ranked, gts):
                gl = g["lines"] * frame
                ev.update(p.reshape(-1, 2, 2), s, np.zeros(len(p), np.int32), gl.reshape(-1, 2, 2), np.zeros(len(gl), np.int32))
            ev.accumulate()
            return ev._calc_ap(ev.eval_data["10"]["tp"], ev.eval_data["10"]["fp"], ev.total_gt)

        t_lse, v = timed(run_lse)
        line += f" | line-seg-eval {t_lse:7.3f} s ({t_lse / t_ours:5.1f}x)"
    except ImportError:
        line += " | line-seg-eval not installed"
    print(line + f"   sAP10 = {r['sAP10']:.2f}")

    t_lap, r = timed(lambda: M.lap(preds, gts))
    print(f"LAP   tplsd {t_lap:7.3f} s   LAP = {r['LAP']:.2f}")

    t_fh, r = timed(lambda: M.heatmap(preds, gts, thresholds=LCNN_FH))
    line = f"FH    tplsd {t_fh:7.3f} s (12 thresholds)   FH = {r['FH']:.4f}, APH = {r['APH']:.2f}"
    try:
        from pyEdgeEval._lib import correspond_pixels

        t = time.perf_counter()
        for p, g in list(zip(preds, gts))[: args.bsds_images]:
            gm = _core.rasterize(g["lines"], W, H).astype(float)
            for th in LCNN_FH:
                pm = _core.rasterize(p["lines"][p["scores"] > th], W, H).astype(float)
                correspond_pixels(pm, gm, 0.01)
        t_bsds = (time.perf_counter() - t) / args.bsds_images * args.images
        line += f" | pyedgeeval BSDS matcher ~{t_bsds:7.0f} s extrapolated ({t_bsds / t_fh:6.0f}x)"
    except ImportError:
        line += " | pyedgeeval not installed"
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
