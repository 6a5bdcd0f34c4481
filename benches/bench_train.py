"""CPU training steps with and without ``run.keep_memory`` (glibc keeping freed memory), in one run.

    python benches/bench_train.py [--variant mobile-mlsd] [--size 352] [--batch 8] [--steps 5] [--rounds 2]

The trainer's ``run.keep_memory`` (on by default) calls ``tplsd.train.trainer.keep_freed_memory``
on a CPU: glibc then keeps the large buffers a step frees for the next step instead of returning
them to the system and faulting them in again. The setting lasts for a process, so each side runs
in a process of its own, alternately (``--rounds`` each): forward, loss, backward and an Adam step
of the variant (untrained; the default model's network by default, 16-channel deformable inputs)
on random batches, the first step a warm-up (``bench_models.step_times``). Prints the median seconds per step of each, their
ratio, and each process's peak resident memory. Linux with glibc only; elsewhere nothing changes.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys


def child(args) -> None:
    import torch

    from bench_models import step_times  # the same steps as bench_models.py's training throughput
    from tplsd.train.models import create_model
    from tplsd.train.trainer import keep_freed_memory

    applied = keep_freed_memory() if args.child == "on" else False
    torch.manual_seed(0)
    model = create_model(args.variant, input_size=args.size, **json.loads(args.options))
    times = step_times(model, args.size, args.batch, args.steps)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(json.dumps({"applied": applied, "times": times, "peak_mib": peak_mib}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", default="mobile-mlsd")
    ap.add_argument("--options", default='{"deform_in": 16}', help="the variant's options, JSON")
    ap.add_argument("--size", type=int, default=352)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=5, help="timed steps per process, after one warm-up")
    ap.add_argument("--rounds", type=int, default=2, help="processes per side, alternating")
    ap.add_argument("--child", choices=("on", "off"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    times = {"off": [], "on": []}
    peak = {"off": 0.0, "on": 0.0}
    for r in range(args.rounds):
        for side in ("off", "on"):
            cmd = [sys.executable, __file__, "--child", side, "--variant", args.variant, "--options", args.options,
                   "--size", str(args.size), "--batch", str(args.batch), "--steps", str(args.steps)]
            out = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            if side == "on" and not out["applied"]:
                raise SystemExit("keep_freed_memory() changed nothing here (not glibc): nothing to compare")
            times[side] += out["times"]
            peak[side] = max(peak[side], out["peak_mib"])
            print(f"round {r + 1} keep_memory {side}: " + ", ".join(f"{t:.2f}" for t in out["times"]) + " s per step",
                  flush=True)
    off, on = statistics.median(times["off"]), statistics.median(times["on"])
    print(f"{args.variant} at {args.size}, batch {args.batch}: keep_memory off {off:.2f} s per step "
          f"(peak {peak['off']:.0f} MiB), on {on:.2f} s per step (peak {peak['on']:.0f} MiB); off / on = {off / on:.2f}")


if __name__ == "__main__":
    main()
