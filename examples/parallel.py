"""Detect segments in every image of a folder in parallel: with a process pool, or on a Dask
cluster (``pip install "dask[distributed]"``). A ``tplsd.Detector`` pickles as its model, spec and
options, so each worker builds an identical detector once and reuses it.

    python examples/parallel.py FOLDER [--workers 2] [--engine pool|dask] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from pathlib import Path

import tplsd

_detector = None


def _init(det: tplsd.Detector) -> None:  # once per pool worker
    global _detector
    _detector = det


def _detect(path: str) -> dict:
    r = _detector(path)
    return {**r.to_dict(), "filename": Path(path).name}


def with_pool(det: tplsd.Detector, paths, workers: int):
    # threads=1 per process: the workers share the cores instead of oversubscribing them
    with mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(det,)) as pool:
        return pool.map(_detect, [str(p) for p in paths])


def with_dask(det: tplsd.Detector, paths, workers: int):
    import logging

    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.CRITICAL) as cluster, \
            Client(cluster) as client:
        remote = client.scatter(det, broadcast=True)  # one copy per worker, not one per task
        futures = client.map(lambda d, p: {**d(p).to_dict(), "filename": Path(p).name}, [remote] * len(paths),
                             [str(p) for p in paths])
        return client.gather(futures)


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--engine", choices=["pool", "dask"], default="pool")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    paths = sorted(p for p in Path(args.folder).iterdir() if p.suffix.lower() in {".png", ".jpg", ".jpeg"})
    det = tplsd.Detector(threads=1)
    records = (with_pool if args.engine == "pool" else with_dask)(det, paths, args.workers)
    for r in records:
        print(f"{r['filename']}\t{len(r['lines'])} segments")
    if args.json:
        Path(args.json).write_text(json.dumps(records))
    return records


if __name__ == "__main__":
    main()
