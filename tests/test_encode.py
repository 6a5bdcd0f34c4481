"""Training targets: decode(encode(lines)) gives the lines back."""

import numpy as np
import pytest

import tplsd


def scene(rng, n=50, w=640, h=480, map_size=(120, 160)):
    sy, sx = map_size[0] / h, map_size[1] / w
    lines, mids = [], []
    while len(lines) < n:
        m = rng.uniform([6, 6], [map_size[1] - 6, map_size[0] - 6])
        if any(np.hypot(*(m - q)) < 3 for q in mids):
            continue
        a, half = rng.uniform(0, np.pi), rng.uniform(1.5, 10)
        d = half * np.array([np.cos(a), np.sin(a)])
        mids.append(m)
        lines.append(np.concatenate([(m - d) / [sx, sy], (m + d) / [sx, sy]]))
    return np.array(lines, np.float32)


@pytest.mark.parametrize("seed", range(5))
def test_decode_of_encode_recovers_every_segment(seed):
    rng = np.random.default_rng(seed)
    w, h, ms = 640, 480, (120, 160)
    lines = scene(rng)
    t = tplsd.encode(lines, (w, h), ms)
    assert t["root"].shape == ms and t["disp"].shape == (4, *ms) and len(t["segments"]) == len(lines)
    # Endpoints may lie outside the image here; decoding would clip them.
    got, scores = tplsd.decode(t["root"], t["disp"], t["line"], threshold=0.5, scale=(w / ms[1], h / ms[0]), clip=False)
    assert len(got) == len(lines) and np.all(scores == 1.0)
    canon = np.where((lines[:, 2:3] < lines[:, 0:1]) | ((lines[:, 2:3] == lines[:, 0:1]) & (lines[:, 3:4] < lines[:, 1:2])),
                     lines[:, [2, 3, 0, 1]], lines)
    for l in canon:
        err = np.maximum(np.hypot(*(got[:, :2] - l[:2]).T), np.hypot(*(got[:, 2:] - l[2:]).T))
        assert err.min() < 0.5, l


def test_encode_rejects_bad_input():
    with pytest.raises(tplsd.NonFiniteError, match="line 0"):
        tplsd.encode([[np.nan, 0, 1, 1]], (10, 10), (10, 10))
    with pytest.raises(tplsd.InvalidValueError):
        tplsd.encode([[0, 0, 1, 1]], (10, 10), (10, 10), window=4)
    with pytest.raises(tplsd.InvalidValueError):
        tplsd.encode([[0, 0, 1, 1]], (0, 10), (10, 10))
    assert len(tplsd.encode(np.zeros((0, 4)), (10, 10), (10, 10))["segments"]) == 0
