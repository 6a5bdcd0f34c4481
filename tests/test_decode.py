"""The Rust decoder against the plain reference in reference.py, on random and structured maps."""

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tplsd
from reference import decode as ref_decode
from reference import nms_keep, nms_keep_torch


def random_maps(rng, h, w, levels=5):
    # Few distinct levels: many plateaus and ties, the hard cases for NMS and ordering.
    root = (rng.integers(0, levels, (h, w)) / (levels - 1)).astype(np.float32)
    line = (rng.integers(0, levels, (h, w)) / (levels - 1)).astype(np.float32)
    disp = rng.normal(0, 6, (4, h, w)).astype(np.float32)
    return root, line, disp


CONFIGS = [
    dict(),  # TP-LSD defaults
    dict(alpha=0.0, nms_kernel=3, threshold=0.1, top_k=200, min_length=5.0),  # M-LSD-like
    dict(alpha=1.0, nms_kernel=7, threshold=0.0, scale=(2.5, 1.5), clip=False),
    dict(alpha=0.3, nms_kernel=1, threshold=0.5, top_k=7, canonical_order=False),
    dict(logits=True, threshold=0.6, scale=3.0),
]


def _ref_kwargs(cfg):
    s = cfg.get("scale", 1.0)
    return dict(alpha=cfg.get("alpha", 0.5), logits=cfg.get("logits", False), k=cfg.get("nms_kernel", 5),
                threshold=cfg.get("threshold", 0.25), top_k=cfg.get("top_k"), min_length=cfg.get("min_length", 0.0),
                scale=s if isinstance(s, tuple) else (s, s), clip=cfg.get("clip", True),
                canonical=cfg.get("canonical_order", True))


@pytest.mark.parametrize("cfg", CONFIGS)
@pytest.mark.parametrize("seed", range(6))
def test_equals_reference_on_random_maps(cfg, seed):
    rng = np.random.default_rng(seed)
    h, w = [(64, 64), (1, 37), (45, 1), (33, 70), (128, 96), (5, 5)][seed]
    root, line, disp = random_maps(rng, h, w)
    if cfg.get("logits"):
        root, line = root * 8 - 4, line * 8 - 4
    lines, scores = tplsd.decode(root, disp, line, **cfg)
    ref_lines, ref_scores = ref_decode(root, disp, line, **_ref_kwargs(cfg))
    np.testing.assert_array_equal(lines, ref_lines)
    if cfg.get("logits") or cfg.get("alpha", 0.5) not in (0.0, 0.5, 1.0):
        # exp and powf round differently in Rust's libm and numpy: at most 1 ulp apart.
        np.testing.assert_array_max_ulp(scores, ref_scores, maxulp=1)
    else:
        np.testing.assert_array_equal(scores, ref_scores)


@pytest.mark.parametrize("k", [1, 3, 5, 9])
def test_nms_matches_torch_max_pool2d(k):
    pytest.importorskip("torch")
    rng = np.random.default_rng(k)
    root, _, disp = random_maps(rng, 50, 61, levels=4)
    ours, _ = tplsd.peaks(root, disp, alpha=0.0, nms_kernel=k, threshold=-np.inf)
    keep = nms_keep_torch(root, k)
    assert np.array_equal(keep, nms_keep(root, k))
    assert sorted(map(tuple, ours.tolist())) == sorted(map(tuple, np.argwhere(keep).tolist()))


def test_layouts_give_identical_results():
    rng = np.random.default_rng(7)
    root, line, disp = random_maps(rng, 40, 52)
    want = tplsd.decode(root, disp, line)
    nhwc = np.ascontiguousarray(disp.transpose(1, 2, 0))
    variants = [
        (root[None, None], disp[None], line[None, None]),  # NCHW with batch
        (root[None, :, :, None], nhwc[None], line[None, :, :, None]),  # NHWC with batch
        (root, disp.transpose(1, 2, 0), line),  # non-contiguous view
        (np.asfortranarray(root), disp, np.asfortranarray(line)),
        (root.astype(np.float64), disp.astype(np.float64), line.astype(np.float64)),
    ]
    for r, d, l in variants:
        got = tplsd.decode(r, d, l)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_batch_equals_single():
    rng = np.random.default_rng(3)
    maps = [random_maps(rng, 32, 32) for _ in range(9)]
    roots = np.stack([m[0] for m in maps])
    lines_ = np.stack([m[1] for m in maps])
    disps = np.stack([m[2] for m in maps])
    out = tplsd.decode_batch(roots, disps, lines_, threshold=0.1)
    assert len(out) == 9
    for (r, l, d), (bl, bs) in zip(maps, out):
        sl, ss = tplsd.decode(r, d, l, threshold=0.1)
        np.testing.assert_array_equal(bl, sl)
        np.testing.assert_array_equal(bs, ss)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 24), st.integers(1, 24), st.sampled_from([1, 3, 5]), st.integers(0, 2**32 - 1))
def test_property_equals_reference(h, w, k, seed):
    rng = np.random.default_rng(seed)
    root, line, disp = random_maps(rng, h, w, levels=3)
    got = tplsd.decode(root, disp, line, nms_kernel=k, threshold=0.0)
    ref = ref_decode(root, disp, line, k=k, threshold=0.0)
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])


def test_spec_presets():
    rng = np.random.default_rng(11)
    root, _, disp = random_maps(rng, 64, 64)
    got = tplsd.decode(root, disp, spec="mlsd")
    ref = ref_decode(root, disp, None, alpha=0.0, k=3, threshold=0.1, top_k=200, min_length=20.0)
    np.testing.assert_array_equal(got[0], ref[0])
    # An explicit option overrides the preset.
    assert len(tplsd.decode(root, disp, spec="mlsd", top_k=3)[0]) <= 3


def test_bad_inputs_raise_clear_errors():
    root = np.zeros((8, 8), np.float32)
    disp = np.zeros((4, 8, 8), np.float32)
    with pytest.raises(tplsd.ShapeError, match=r"\[4, 8, 9\]"):
        tplsd.decode(root, np.zeros((4, 8, 9), np.float32))
    with pytest.raises(tplsd.ShapeError, match="line map"):
        tplsd.decode(root, disp, np.zeros((7, 8), np.float32))
    with pytest.raises(tplsd.ShapeError):
        tplsd.decode(np.zeros((2, 3, 8, 8), np.float32), disp)
    nan = root.copy()
    nan[3, 5] = np.nan
    with pytest.raises(tplsd.NonFiniteError, match="row 3, column 5"):
        tplsd.decode(nan, disp)
    with pytest.raises(tplsd.InvalidValueError, match="nms_kernel"):
        tplsd.decode(root, disp, nms_kernel=4)
    with pytest.raises(tplsd.InvalidValueError, match="preset"):
        tplsd.decode(root, disp, spec="hough")
    with pytest.raises(tplsd.InvalidValueError, match="unknown decoder option"):
        tplsd.decode_batch(root[None], disp[None], nms=3)
    with pytest.raises(tplsd.ShapeError, match="batch sizes"):
        tplsd.decode_batch(np.zeros((2, 8, 8), np.float32), disp[None])
    with pytest.raises(tplsd.InvalidValueError, match="dtype"):
        tplsd.decode(root.astype(str), disp)
    # Infinities are ordered values: no error, no crash.
    inf = root.copy()
    inf[2, 2] = np.inf
    lines, scores = tplsd.decode(inf, disp)
    assert scores[0] == np.inf
    assert tplsd.decode(np.zeros((0, 4), np.float32), np.zeros((4, 0, 4), np.float32))[0].shape == (0, 4)


def test_decode_releases_the_gil():
    """While one thread is inside a long decode, another thread keeps running Python code."""
    rng = np.random.default_rng(0)
    root = rng.random((2500, 2500), dtype=np.float32)
    disp = np.zeros((4, 2500, 2500), np.float32)
    done = threading.Event()
    ticks = 0

    def work():
        for _ in range(3):
            tplsd.decode(root, disp, nms_kernel=15, threshold=-1.0)
        done.set()

    t = threading.Thread(target=work)
    t.start()
    while not done.is_set():
        ticks += 1
    t.join()
    # With the GIL held during decode this loop could only run between the calls.
    assert ticks > 10_000, ticks
