"""Writing a dataset in the Wireframe (L-CNN) layout."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from PIL import Image

from .scene import render


def write_dataset(out: os.PathLike, count: int, size=320, *, seed: int = 0, split: str = "train",
                  kinds: Optional[Sequence[str]] = None, progress: bool = True,
                  split_t_junctions: bool = False) -> Path:
    """Render scenes ``seed .. seed + count - 1`` into ``out/images/*.png`` and their segments into
    ``out/{split}.json`` in the Wireframe (L-CNN) layout: a list of ``{"filename", "width",
    "height", "lines": [[x1, y1, x2, y2], ...]}``. Returns the JSON path. ``split_t_junctions`` as
    in :func:`render`."""
    from tqdm.auto import tqdm

    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    records = []
    for k in tqdm(range(count), desc="synth", unit="img", disable=not progress):
        kind = None if not kinds else kinds[k % len(kinds)]
        s = render(seed + k, size, kind, split_t_junctions=split_t_junctions)
        name = f"synth_{seed + k:07d}.png"
        Image.fromarray(s.image).save(out / "images" / name)
        h, w = s.image.shape[:2]
        records.append({"filename": name, "width": w, "height": h, "kind": s.kind,
                        "lines": np.round(s.lines.astype(np.float64), 3).tolist()})
    path = out / f"{split}.json"
    path.write_text(json.dumps(records))
    return path
