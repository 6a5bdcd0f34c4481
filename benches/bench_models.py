"""Size, FLOPs, ONNX Runtime CPU latency and training throughput of every TP-LSD variant.

    python benches/bench_models.py [--size 320] [--variants res34,lite,hg,tiny] [--train-batch 4]

Per variant (untrained weights; speed does not depend on them):

- parameters;
- GFLOP of one forward pass at ``--size`` (``torch.utils.flop_counter``, 2 x multiply-adds; it
  counts ``aten.convolution`` and matmuls, not torchvision's deformable convolutions);
- latency: the model exported to ONNX and run by ``tplsd.Detector`` (Rust preprocessing, ONNX
  Runtime on the CPU, its default threads), median of ``--runs`` after one warm-up;
- training throughput: images per second of forward + backward + Adam step at ``--size``, batch
  ``--train-batch``, on the CPU (the training-mode deformable convolution), new random batches,
  median of 3 steps after one warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import tplsd
from tplsd.train.export import export_onnx
from tplsd.train.losses import tplsd_loss
from tplsd.train.models import count_parameters, create_model


def gflops(model, size):
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.rand(1, 3, size, size)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(x)
    return fc.get_total_flops() / 1e9


def latency(model, size, runs):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "m.onnx"
        export_onnx(model, path)
        det = tplsd.Detector(path)
        img = (np.random.default_rng(0).random((size, size, 3)) * 255).astype(np.uint8)
        det(img)
        ts = []
        for _ in range(runs):
            t = time.perf_counter()
            det(img)
            ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def step_times(model, size, batch, steps):
    """Seconds of each of ``steps`` training steps (forward, loss, backward, Adam) on random batches,
    after one warm-up step; each batch is new, as a data loader's (made outside the timing)."""
    model.train()
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    s = size // model.cfg.stride
    ts = []
    for i in range(steps + 1):
        x = torch.rand(batch, 3, size, size)
        tg = {"root": torch.zeros(batch, s, s), "disp": torch.randn(batch, 4, s, s),
              "disp_mask": torch.zeros(batch, s, s), "line": (torch.rand(batch, s, s) > 0.9).float()}
        tg["root"][:, ::7, ::7] = 1
        tg["disp_mask"][:, ::7, ::7] = 1
        t = time.perf_counter()
        loss = tplsd_loss(model(x), tg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            ts.append(time.perf_counter() - t)
    return ts


def throughput(model, size, batch):
    return batch / statistics.median(step_times(model, size, batch, 3))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--variants", default="res34,lite,hg,tiny")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--train-batch", type=int, default=4)
    args = ap.parse_args()
    print(f"torch threads {torch.get_num_threads()}, input {args.size}x{args.size}")
    print("| variant | parameters | GFLOP | ORT CPU latency | training images/s |")
    print("|---|---|---|---|---|")
    for name in args.variants.split(","):
        torch.manual_seed(0)
        m = create_model(name, input_size=args.size).eval()
        row = [f"{count_parameters(m) / 1e6:.2f} M", f"{gflops(m, args.size):.1f}",
               f"{latency(m, args.size, args.runs):.0f} ms", f"{throughput(m, args.size, args.train_batch):.2f}"]
        print(f"| {name} | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
