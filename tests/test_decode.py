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
    dict(alpha=0.0, nms_kernel=3, threshold=0.1, length_scale=1.5),  # the default model's kind of decoding
    dict(threshold=0.3, top_k=20, min_length=2.0, length_scale=6.0, scale=(2.0, 3.0)),
]


def _ref_kwargs(cfg):
    s = cfg.get("scale", 1.0)
    return dict(alpha=cfg.get("alpha", 0.5), logits=cfg.get("logits", False), k=cfg.get("nms_kernel", 5),
                threshold=cfg.get("threshold", 0.25), top_k=cfg.get("top_k"), min_length=cfg.get("min_length", 0.0),
                length_scale=cfg.get("length_scale", 0.0),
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
    with pytest.raises(tplsd.InvalidValueError, match="decoder option 'nms': unknown field `nms`, expected one of `alpha`"):
        tplsd.decode_batch(root[None], disp[None], nms=3)
    with pytest.raises(tplsd.ShapeError, match="batch sizes"):
        tplsd.decode_batch(np.zeros((2, 8, 8), np.float32), disp[None])
    with pytest.raises(tplsd.InvalidValueError, match="dtype"):
        tplsd.decode(root.astype(str), disp)
    # Infinite scores are refused (a score of inf would rank above every real one); as logits
    # they are ordinary: sigmoid(inf) = 1.
    inf = root.copy()
    inf[2, 2] = np.inf
    with pytest.raises(tplsd.NonFiniteError, match="root map is inf at row 2, column 2"):
        tplsd.decode(inf, disp)
    lines, scores = tplsd.decode(inf, disp, logits=True)
    assert scores[0] == 1.0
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


def _smooth_line_map(rng, h, w, passes=3):
    """Random maps with ridges: noise blurred by repeated 3x3 box filters, scaled to 0..1."""
    a = rng.random((h, w))
    for _ in range(passes):
        p = np.pad(a, 1, mode="edge")
        a = sum(p[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)) / 9
    return ((a - a.min()) / (a.max() - a.min() + 1e-12)).astype(np.float32)


def _ridged_maps(rng, h, w, passes, logits=False):
    """Random root and displacement maps with a line map that has ridges (as logits if asked)."""
    root = rng.random((h, w)).astype(np.float32)
    line = _smooth_line_map(rng, h, w, passes=passes)
    disp = rng.normal(0, 8, (4, h, w)).astype(np.float32)
    return (root * 8 - 4, line * 8 - 4, disp) if logits else (root, line, disp)


REFINE = ("align_px", "snap_px", "extend_min_line", "trim_min_line", "merge_px", "merge_weight", "edge_px", "edge_extend_px")


def _options(cfg, without=()):
    """Decoder options from a flat test setting: the refinements' fields go into ``refine``."""
    out = {k: v for k, v in cfg.items() if k not in REFINE and k not in without}
    refine = {k: v for k, v in cfg.items() if k in REFINE and k not in without}
    return dict(out, refine=refine) if refine else out


def _rust_and_reference(root, disp, line, cfg):
    """``(lines, scores)`` from the Rust decoder and from the reference, threshold 0, with ``cfg``
    (flat: the refinements' fields beside the others; the reference has no ``dedupe``)."""
    kw = _ref_kwargs(_options(cfg, REFINE))
    kw["threshold"] = 0.0
    ref = ref_decode(root, disp, line, align_half=cfg.get("align_px", 0.0), snap_reach=cfg.get("snap_px", 0.0),
                     extend_tau=cfg.get("extend_min_line", 0.0),
                     trim_tau=cfg.get("trim_min_line", 0.0), merge_tol=cfg.get("merge_px", 0.0),
                     merge_weight=np.float32(cfg.get("merge_weight", 0.2)), **kw)
    return tplsd.decode(root, disp, line, threshold=0.0, **_options(cfg)), ref


def _refinement_equals_reference(cfg, field, rng, shape, passes):
    """Ridged random maps of ``shape`` decoded with ``cfg``: Rust equal to the reference, and the
    refinement ``field`` moving some segments. Returns ``(root, line, disp)``, the segments and
    the same decoding without ``field``, both unclipped (clipping drops those moved out of the
    image, so only unclipped do the two hold the same segments)."""
    root, line, disp = _ridged_maps(rng, *shape, passes, cfg.get("logits", False))
    (got, scores), (ref, ref_scores) = _rust_and_reference(root, disp, line, cfg)
    assert got.shape == ref.shape and len(got) > 20
    # float64 inside both (equal here to the last bit without logits, where the sigmoids may differ)
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
    np.testing.assert_array_max_ulp(scores, ref_scores, maxulp=2)  # two roundings of exp (logits)
    refined, _ = tplsd.decode(root, disp, line, threshold=0.0, **dict(_options(cfg), clip=False))
    unrefined, _ = tplsd.decode(root, disp, line, threshold=0.0, **dict(_options(cfg, [field]), clip=False))
    assert refined.shape == unrefined.shape
    moved = np.abs(refined - unrefined).max(1) > 1e-3
    assert moved.sum() >= 5, f"{field} should move some segments on maps with ridges"
    return (root, line, disp), refined, unrefined


@pytest.mark.parametrize("cfg", [dict(snap_px=3.0), dict(snap_px=1.0, scale=(2.0, 1.5)), dict(snap_px=2.0, logits=True),
                                 dict(snap_px=3.0, clip=False, canonical_order=False)])
@pytest.mark.parametrize("seed", range(4))
def test_snap_equals_reference_on_random_maps(cfg, seed):
    shape = [(64, 64), (40, 90), (96, 48), (24, 60)][seed]
    _, got, plain = _refinement_equals_reference(cfg, "snap_px", np.random.default_rng(100 + seed), shape, seed % 3 + 1)
    # sideways only: each end moves across the original segment, by at most the reach (map pixels)
    if not cfg.get("clip", True):
        a, b = plain[:, :2], plain[:, 2:]
        u = (b - a) / np.hypot(*(b - a).T)[:, None]
        along = lambda d: (d * u).sum(1)
        np.testing.assert_allclose(along(got[:, :2] - a), 0, atol=1e-3)
        np.testing.assert_allclose(along(got[:, 2:] - b), 0, atol=1e-3)
        assert np.abs(got - plain).max() <= cfg["snap_px"] + 1e-3


@pytest.mark.parametrize("cfg", [dict(align_px=1.5), dict(align_px=1.0, scale=(2.0, 1.5)), dict(align_px=2.0, logits=True),
                                 dict(align_px=1.5, snap_px=2.0, clip=False, canonical_order=False)])
@pytest.mark.parametrize("seed", range(4))
def test_align_equals_reference_on_random_maps(cfg, seed):
    shape = [(64, 64), (40, 90), (96, 48), (24, 60)][seed]
    (root, line, disp), _, _ = _refinement_equals_reference(cfg, "align_px", np.random.default_rng(200 + seed), shape,
                                                            seed % 3 + 1)
    if "snap_px" not in cfg:  # aligning keeps each segment's length (before clipping to the image)
        unclipped = dict(_options(cfg), clip=False)
        aligned, _ = tplsd.decode(root, disp, line, threshold=0.0, **unclipped)
        before, _ = tplsd.decode(root, disp, line, threshold=0.0, **dict(unclipped, refine={}))
        sx, sy = cfg.get("scale", (1.0, 1.0))
        length = lambda s: np.hypot((s[:, 2] - s[:, 0]) / sx, (s[:, 3] - s[:, 1]) / sy)  # in map pixels
        np.testing.assert_allclose(length(aligned), length(before), rtol=1e-4, atol=1e-3)


def test_align_turns_a_segment_onto_a_tilted_ridge_and_leaves_a_crossing_one():
    h, w = 64, 96
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ridge = 30.6 + 0.05 * (xx - 48)  # a slightly tilted line
    line = np.exp(-0.5 * ((yy - ridge) / 0.8) ** 2).astype(np.float32)
    root = np.zeros((h, w), np.float32)
    root[32, 48] = 0.9
    disp = np.zeros((4, h, w), np.float32)
    disp[:, 32, 48] = [-20, -1, 20, -1]  # decodes to (28, 31) - (68, 31): level, and off the ridge
    plain, _ = tplsd.decode(root, disp, line, alpha=0.0)
    assert plain.tolist() == [[28.0, 31.0, 68.0, 31.0]]
    (x1, y1, x2, y2), = tplsd.decode(root, disp, line, alpha=0.0, refine={"align_px": 2.0})[0].tolist()
    assert abs((y2 - y1) / (x2 - x1) - 0.05) < 0.01  # the ridge's slope
    assert abs((y1 + y2) / 2 - 30.6) < 0.1 and abs((x1 + x2) / 2 - 48) < 0.1  # through the ridge at x = 48
    assert abs(np.hypot(x2 - x1, y2 - y1) - 40) < 1e-3  # the same length
    # a ridge across the segment would turn it by 90 degrees: it stays
    across = np.exp(-0.5 * ((xx - 48) / 0.8) ** 2).astype(np.float32)
    assert tplsd.decode(root, disp, across, alpha=0.0, refine={"align_px": 2.0})[0].tolist() == plain.tolist()


def test_snap_moves_a_segment_sideways_onto_the_ridge():
    h, w = 64, 96
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    # a ridge along y = 30.6 + 0.05 (x - 48): a slightly tilted line
    ridge = 30.6 + 0.05 * (xx - 48)
    line = np.exp(-0.5 * ((yy - ridge) / 1.2) ** 2).astype(np.float32)
    root = np.zeros((h, w), np.float32)
    root[32, 48] = 0.9
    disp = np.zeros((4, h, w), np.float32)
    disp[:, 32, 48] = [-30, -1, 30, -1]  # decodes to (18, 31) - (78, 31): off the ridge by up to 1.9 px
    plain, _ = tplsd.decode(root, disp, line)
    (x1, y1, x2, y2), = tplsd.decode(root, disp, line, refine={"snap_px": 3.0})[0].tolist()
    assert plain.tolist() == [[18.0, 31.0, 78.0, 31.0]]
    # moved along the normal of the original segment (vertical here) onto the ridge
    assert (x1, x2) == (18.0, 78.0)
    assert abs(y1 - (30.6 - 1.5)) < 0.05 and abs(y2 - (30.6 + 1.5)) < 0.05
    # out of reach: a reach of 1 px leaves it where it was
    assert tplsd.decode(root, disp, line, refine={"snap_px": 1.0})[0].tolist() == plain.tolist()
    # a map without a ridge near it (flat) leaves it too
    assert tplsd.decode(root, disp, np.full((h, w), 0.5, np.float32), refine={"snap_px": 3.0})[0].tolist() == plain.tolist()


@pytest.mark.parametrize("cfg", [dict(extend_min_line=0.5), dict(extend_min_line=0.3, snap_px=3.0, scale=(2.0, 1.5)),
                                 dict(extend_min_line=0.6, logits=True), dict(extend_min_line=0.5, snap_px=2.0, dedupe=1.5)])
@pytest.mark.parametrize("seed", range(3))
def test_extend_equals_reference_on_random_maps(cfg, seed):
    rng = np.random.default_rng(200 + seed)
    h, w = [(64, 64), (40, 90), (24, 60)][seed]
    root, line, disp = _ridged_maps(rng, h, w, seed + 1, cfg.get("logits", False))
    (got, scores), (ref, ref_scores) = _rust_and_reference(root, disp, line, cfg)
    if cfg.get("dedupe"):  # the reference has no dedupe: compare with it off, then check dedupe keeps a subset
        all_, _ = tplsd.decode(root, disp, line, threshold=0.0, **_options(cfg, ["dedupe"]))
        np.testing.assert_allclose(all_, ref, atol=1e-4, rtol=0)
        assert 0 < len(got) < len(all_) and {tuple(l) for l in got.tolist()} <= {tuple(l) for l in all_.tolist()}
        return
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
    np.testing.assert_array_max_ulp(scores, ref_scores, maxulp=2)
    # unclipped, so that both keep every segment (growing can bring one into the image)
    grown, _ = tplsd.decode(root, disp, line, threshold=0.0, **dict(_options(cfg), clip=False))
    plain, _ = tplsd.decode(root, disp, line, threshold=0.0, **dict(_options(cfg, ["extend_min_line"]), clip=False))
    length = lambda a: np.hypot(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
    assert (length(grown) > length(plain) + 1e-3).sum() >= 3, "extend should grow some segments on maps with ridges"


def test_extend_grows_a_segment_to_where_its_line_ends_and_not_past_a_corner():
    h, w = 64, 96
    line = np.zeros((h, w), np.float32)
    # a horizontal line from x = 10 to 80 at y = 30 (3 px wide ridge), meeting a vertical one at x = 80
    line[29:32, 10:81] = [0.6], [1.0], [0.6]
    line[10:50, 79:82] = [0.6, 1.0, 0.6]
    root = np.zeros((h, w), np.float32)
    root[30, 40] = 0.9
    disp = np.zeros((4, h, w), np.float32)
    disp[:, 30, 40] = [-10, 0, 10, 0]  # decodes to (30, 30) - (50, 30): a piece of the line
    (x1, y1, x2, y2), = tplsd.decode(root, disp, line, refine={"extend_min_line": 0.5})[0].tolist()
    assert (y1, y2) == (30.0, 30.0)
    # left: the ridge holds up to x = 10, where the line ends; the end stops there, less 1.5
    assert x1 == 11.5
    # right: at x = 79 the vertical line's ridge runs across the walk, so the map no longer peaks on
    # the segment's line; the end stops at x = 78, less 1.5, short of the corner rather than past it
    assert x2 == 76.5
    # the map must exceed the threshold: at 1 (the ridge's height) nothing grows
    assert tplsd.decode(root, disp, line, refine={"extend_min_line": 1.0})[0].tolist() == [[30.0, 30.0, 50.0, 30.0]]


@pytest.mark.parametrize("name, value", [("align_px", 1.5), ("snap_px", 2.0), ("extend_min_line", 0.5),
                                         ("trim_min_line", 0.5)])
def test_line_map_options_need_a_line_map_and_a_valid_value(name, value):
    root = np.zeros((8, 8), np.float32)
    disp = np.zeros((4, 8, 8), np.float32)
    with pytest.raises(tplsd.InvalidValueError, match=f"refine.{name} = {value:g} needs a line map"):
        tplsd.decode(root, disp, refine={name: value})
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(tplsd.InvalidValueError, match=f"refine.{name} must be finite and >= 0"):
            tplsd.decode(root, disp, np.zeros((8, 8), np.float32), refine={name: bad})


@pytest.mark.parametrize("cfg", [dict(trim_min_line=0.5),
                                 dict(trim_min_line=0.3, snap_px=3.0, extend_min_line=0.5, scale=(2.0, 1.5)),
                                 dict(trim_min_line=0.6, logits=True), dict(trim_min_line=0.5, extend_min_line=0.5, clip=False)])
@pytest.mark.parametrize("seed", range(3))
def test_trim_equals_reference_on_random_maps(cfg, seed):
    rng = np.random.default_rng(300 + seed)
    h, w = [(64, 64), (40, 90), (24, 60)][seed]
    root, line, disp = _ridged_maps(rng, h, w, seed + 1, cfg.get("logits", False))
    (got, scores), (ref, ref_scores) = _rust_and_reference(root, disp, line, cfg)
    assert got.shape == ref.shape and len(got) > 20
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
    np.testing.assert_array_max_ulp(scores, ref_scores, maxulp=2)
    untrimmed, _ = tplsd.decode(root, disp, line, threshold=0.0, **_options(cfg, ["trim_min_line"]))
    length = lambda a: np.hypot(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
    shorter = length(got) < length(untrimmed) - 1e-3
    assert shorter.sum() >= 3, "trim should shorten some segments on maps with ridges"
    # it only ever shortens, by at most two thirds of a segment (a third at each end)
    assert (length(got) <= length(untrimmed) + 1e-3).all()
    if not cfg.get("clip", True):
        assert (length(got) >= length(untrimmed) / 3 - 1e-3).all()


def test_trim_pulls_back_ends_past_the_line_and_leaves_ends_on_it():
    h, w = 64, 96
    line = np.zeros((h, w), np.float32)
    line[29:32, 20:61] = [0.6], [1.0], [0.6]  # a line from x = 20 to 60 at y = 30
    root = np.zeros((h, w), np.float32)
    root[30, 40] = 0.9
    disp = np.zeros((4, h, w), np.float32)
    disp[:, 30, 40] = [-30, 0, 30, 0]  # decodes to (10, 30) - (70, 30): 10 px past either end
    assert tplsd.decode(root, disp, line, refine={"trim_min_line": 0.5})[0].tolist() == [[19.0, 30.0, 61.0, 30.0]]
    # nowhere above the threshold: unchanged
    assert tplsd.decode(root, disp, line, refine={"trim_min_line": 1.0})[0].tolist() == [[10.0, 30.0, 70.0, 30.0]]
    # an end more than a third of the length (20 px) off the line stays
    line[:, 20:35] = 0
    assert tplsd.decode(root, disp, line, refine={"trim_min_line": 0.5})[0].tolist() == [[10.0, 30.0, 61.0, 30.0]]
    # a segment lying on its line keeps its ends
    line[29:32, :] = [0.6], [1.0], [0.6]
    assert tplsd.decode(root, disp, line, refine={"trim_min_line": 0.5})[0].tolist() == [[10.0, 30.0, 70.0, 30.0]]


def _pieces_maps(rng, h, w, n_lines=12, per_line=6):
    """Maps whose roots lie along a few random lines, each root pointing at a random piece of its
    line (with noise), and a few roots elsewhere: what a model gives on a long line, for ``merge``."""
    root = np.zeros((h, w), np.float32)
    disp = np.zeros((4, h, w), np.float32)
    for _ in range(n_lines):
        a, b = rng.uniform(2, [w - 3, h - 3], 2), rng.uniform(2, [w - 3, h - 3], 2)
        for _ in range(per_line):
            t0, t1 = np.sort(rng.uniform(0, 1, 2))
            tm = rng.uniform(t0, t1)
            r, c = np.round(a + tm * (b - a))[::-1].astype(int)
            p0 = a + t0 * (b - a) + rng.normal(0, 0.4, 2)
            p1 = a + t1 * (b - a) + rng.normal(0, 0.4, 2)
            root[r, c] = rng.uniform(0.05, 1.0)
            disp[:, r, c] = [p0[0] - c, p0[1] - r, p1[0] - c, p1[1] - r]
    for _ in range(10):
        r, c = rng.integers(0, h), rng.integers(0, w)
        root[r, c] = rng.uniform(0.05, 1.0)
        disp[:, r, c] = rng.normal(0, 8, 4)
    # A line with far-flung ends (tens of thousands of pixels out) and pieces of it: merge's index
    # lists such a segment everywhere instead of in its grid cells, and tests such a piece against all.
    r = h // 2
    far = [(-40000.0, 40000.0), (2.0, 12.0), (10.0, w - 3.0), (-3000.0, 20.0), (-30000.0, 5.0)]
    for k, (x1, x2) in enumerate(far):
        c = 2 + 3 * k
        root[r, c] = 0.99 - 0.2 * k
        disp[:, r, c] = [x1 - c, 0.3 * k, x2 - c, -0.3 * k]
    return root, disp


@pytest.mark.parametrize("cfg", [dict(merge_px=1.5), dict(merge_px=2.0, merge_weight=0.5, scale=(2.0, 1.5)),
                                 dict(merge_px=1.0, merge_weight=0.0, clip=False, canonical_order=False),
                                 dict(merge_px=1.5, merge_weight=1.0)])
@pytest.mark.parametrize("seed", range(4))
def test_merge_equals_reference_on_random_maps(cfg, seed):
    rng = np.random.default_rng(400 + seed)
    h, w = [(64, 64), (40, 90), (96, 48), (32, 32)][seed]
    root, disp = _pieces_maps(rng, h, w)
    cfg = dict(cfg, nms_kernel=1)
    (got, scores), (ref, ref_scores) = _rust_and_reference(root, disp, None, cfg)
    unmerged, plain_scores = tplsd.decode(root, disp, threshold=0.0, **_options(cfg, ["merge_px", "merge_weight"]))
    assert got.shape == ref.shape and 0 < len(got) < len(unmerged) - 10
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
    np.testing.assert_array_max_ulp(scores, ref_scores, maxulp=1)
    assert (np.diff(scores) <= 0).all()  # re-ranked, best first
    grown = {tuple(l) for l in got.tolist()} - {tuple(l) for l in unmerged.tolist()}
    assert len(grown) >= 3, "merging overlapping pieces of a line should give new, longer segments"
    if cfg.get("merge_weight", 0.2) == 0:
        assert set(scores.tolist()) <= set(plain_scores.tolist())  # merged without changing scores
    else:
        assert scores.max() > plain_scores.max() or scores.sum() > 0.5 * plain_scores.sum()
        assert not set(scores.tolist()) <= set(plain_scores.tolist())


def test_merge_joins_pieces_of_a_line_and_ranks_it_higher():
    h, w = 32, 64
    root = np.zeros((h, w), np.float32)
    disp = np.zeros((4, h, w), np.float32)

    def put(r, c, score, x1, y1, x2, y2):
        root[r, c] = score
        disp[:, r, c] = [x1 - c, y1 - r, x2 - c, y2 - r]

    put(10, 20, 0.55, 10, 10, 30, 10)     # a line along y = 10 found at three roots:
    put(10, 35, 0.4, 25, 10.5, 45, 10.5)  # overlapping pieces, within 1.5 px of its line
    put(10, 50, 0.3, 44, 10, 56, 10)
    put(20, 30, 0.6, 20, 20, 40, 20)      # a line found once, better than any piece above
    put(12, 9, 0.2, 4, 12, 14, 12)        # parallel to the first, 2 px off: not merged
    put(10, 60, 0.1, 58, 10, 62, 10)      # collinear, but 2 px beyond its end: not merged
    lines, scores = tplsd.decode(root, disp, threshold=0.0, nms_kernel=1)
    assert len(lines) == 6 and scores[0] == np.float32(0.6)
    lines, scores = tplsd.decode(root, disp, threshold=0.0, nms_kernel=1, refine={"merge_px": 1.5})
    merged = 1 - (1 - 0.55) * (1 - 0.2 * 0.4) * (1 - 0.2 * 0.3)  # 0.611 > 0.6
    assert scores.tolist() == pytest.approx([merged, 0.6, 0.2, 0.1], abs=1e-6)
    assert lines[0].tolist() == pytest.approx([10, 10, 56, 10], abs=1e-5)  # the union, on the best piece's line
    assert lines[1:].tolist() == [[20, 20, 40, 20], [4, 12, 14, 12], [58, 10, 62, 10]]
    # weight 0: the same geometry, the best piece's score
    lines0, scores0 = tplsd.decode(root, disp, threshold=0.0, nms_kernel=1, refine={"merge_px": 1.5, "merge_weight": 0.0})
    np.testing.assert_array_equal(lines0[1], lines[0])
    assert scores0.tolist() == pytest.approx([0.6, 0.55, 0.2, 0.1])
    # a tolerance of 3 px also takes the parallel line, which lies within 3 px of the whole one
    assert len(tplsd.decode(root, disp, threshold=0.0, nms_kernel=1, refine={"merge_px": 3.0})[0]) == 3
    # a segment nothing merges into keeps its score exactly, even one that is not a probability
    root[20, 30] = 1.7
    scores = tplsd.decode(root, disp, threshold=0.0, nms_kernel=1, refine={"merge_px": 1.5})[1]
    assert scores[:2].tolist() == pytest.approx([1.7, merged])


@pytest.mark.parametrize("name, bad, message", [("merge_px", -1.0, "merge_px must be finite and >= 0"),
                                                ("merge_px", float("nan"), "merge_px must be finite and >= 0"),
                                                ("merge_px", float("inf"), "merge_px must be finite and >= 0"),
                                                ("merge_weight", 1.5, r"merge_weight must be in \[0, 1\]"),
                                                ("merge_weight", -0.1, r"merge_weight must be in \[0, 1\]"),
                                                ("merge_weight", float("nan"), r"merge_weight must be in \[0, 1\]")])
def test_merge_refuses_bad_values(name, bad, message):
    root = np.zeros((8, 8), np.float32)
    disp = np.zeros((4, 8, 8), np.float32)
    with pytest.raises(tplsd.InvalidValueError, match=message):
        tplsd.decode(root, disp, refine={name: bad})


@pytest.mark.parametrize("name, value, kind", [("nms_kernel", 3.0, "cannot be interpreted as an integer"),
                                               ("top_k", -5, "negative int"),
                                               ("threshold", "0.5", "must be real number"),
                                               ("clip", 1, "expected True or False"),
                                               ("clip", "no", "expected True or False"),
                                               ("scale", (1.0, "x"), "a number or a pair of numbers")])
def test_a_wrong_type_of_option_is_an_error_naming_it(name, value, kind):
    root = np.zeros((8, 8), np.float32)
    disp = np.zeros((4, 8, 8), np.float32)
    with pytest.raises(tplsd.InvalidValueError) as e:
        tplsd.decode(root, disp, **{name: value})
    assert str(e.value).startswith(f"decoder option '{name}': ") and kind in str(e.value), e.value
    assert str(e.value).endswith(f"(got {value!r})"), e.value


def test_options_take_numpy_values_and_python_numbers_for_their_types():
    root = np.zeros((8, 8), np.float32)
    root[4, 3] = 0.75
    disp = np.zeros((4, 8, 8), np.float32)
    disp[0, 4, 3], disp[2, 4, 3] = -2, 2
    want = tplsd.decode(root, disp, scale=(2.0, 3.0), clip=False, threshold=0.5, top_k=3)
    for kw in [dict(scale=np.array([2.0, 3.0]), clip=np.bool_(False), threshold=np.float32(0.5), top_k=np.int64(3)),
               dict(scale=[2, 3], clip=False, threshold=0.5, top_k=3)]:
        got = tplsd.decode(root, disp, **kw)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    assert tplsd.decode(root, disp, scale=2)[0].tolist() == [[2.0, 8.0, 10.0, 8.0]]


def _edgy_image(rng, h, w):
    """A gray image (uint8, RGB) of random straight edges: sums of smoothed steps across random lines."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5  # pixel centres
    img = np.zeros((h, w))
    for _ in range(12):
        a = rng.uniform(0, np.pi)
        c = rng.uniform(0, w) * np.cos(a) + rng.uniform(0, h) * np.sin(a)
        img += rng.uniform(-60, 60) / (1 + np.exp(-(xx * np.cos(a) + yy * np.sin(a) - c) / 0.7))
    img = np.clip(img - img.min() + rng.normal(0, 2, (h, w)), 0, 255)
    rgb = np.stack([img, img * 0.9, img * 0.8], 2)
    return np.round(rgb).astype(np.uint8)


@pytest.mark.parametrize("cfg", [dict(edge_px=0.4, scale=4.0), dict(edge_px=1.0, scale=(3.0, 2.5)),
                                 dict(edge_px=0.6, align_px=1.5, scale=2.0, clip=False, canonical_order=False),
                                 dict(edge_px=9.0, scale=3.0),  # a reach over 4 acts as 4
                                 dict(edge_extend_px=1.5, scale=4.0), dict(edge_extend_px=9.0, scale=(3.0, 2.5)),
                                 dict(edge_px=0.4, edge_extend_px=1.5, scale=3.0, clip=False)])
@pytest.mark.parametrize("seed", range(3))
def test_edge_equals_reference_on_random_maps_and_images(cfg, seed):
    from reference import edge  # noqa: F401 (the reference decode calls it)

    rng = np.random.default_rng(300 + seed)
    h, w = [(32, 32), (20, 45), (48, 24)][seed]
    root, line, disp = _ridged_maps(rng, h, w, seed % 3 + 1)
    disp = disp / 2  # segments mostly inside the image
    s = cfg["scale"] if isinstance(cfg["scale"], tuple) else (cfg["scale"], cfg["scale"])
    image = _edgy_image(rng, int(round(h * s[1])), int(round(w * s[0])))
    c = image.astype(np.float32)
    gray = (c[..., 0] + c[..., 1] + c[..., 2]) / np.float32(3)  # as tplsd's gray, in float32
    opts = _options(cfg)
    got, scores = tplsd.decode(root, disp, line, threshold=0.0, image=image, **opts)
    kw = _ref_kwargs(_options(cfg, REFINE))
    ref, ref_scores = ref_decode(root, disp, line, align_half=cfg.get("align_px", 0.0), edge_reach=cfg.get("edge_px", 0.0),
                                 edge_extend_reach=cfg.get("edge_extend_px", 0.0), gray=gray, **{**kw, "threshold": 0.0})
    assert got.shape == ref.shape and len(got) > 20
    np.testing.assert_allclose(got, ref, atol=2e-3, rtol=0)
    np.testing.assert_array_equal(scores, ref_scores)  # it moves segments, never scores
    # unclipped, both hold the same segments (clipping drops those moved out of the image)
    after, _ = tplsd.decode(root, disp, line, threshold=0.0, image=image, **dict(opts, clip=False))
    before, _ = tplsd.decode(root, disp, line, threshold=0.0,
                             **dict(_options(cfg, ["edge_px", "edge_extend_px"]), clip=False))
    # random segments seldom lie along an edge for the extension to follow
    assert before.shape == after.shape and (np.abs(after - before).max(1) > 1e-2).sum() >= (5 if "edge_px" in cfg else 1)


def test_edge_turns_a_segment_onto_a_tilted_step_edge_at_full_resolution():
    # a dark-to-light step along y = 61.3 + 0.04 (x - 96) in a 192 x 128 image; maps at a quarter of it
    yy, xx = np.mgrid[0:128, 0:192].astype(np.float64) + 0.5
    step = 1 / (1 + np.exp(-(yy - (61.3 + 0.04 * (xx - 96))) / 0.8))
    image = np.round(40 + 160 * step).astype(np.uint8)
    root = np.zeros((32, 48), np.float32)
    root[15, 24] = 0.9
    disp = np.zeros((4, 32, 48), np.float32)
    disp[:, 15, 24] = [-8, 0.3, 8, 0.3]  # (64, 61.2) - (128, 61.2) in the image: level, off the edge
    plain, _ = tplsd.decode(root, disp, alpha=0.0, scale=4.0)
    assert plain.tolist() == [[64.0, pytest.approx(61.2), 128.0, pytest.approx(61.2)]]
    (x1, y1, x2, y2), = tplsd.decode(root, disp, alpha=0.0, scale=4.0, image=image, refine={"edge_px": 0.4})[0].tolist()
    assert abs((y2 - y1) / (x2 - x1) - 0.04) < 0.004  # the edge's slope
    assert abs((y1 + y2) / 2 - 61.3) < 0.05  # on the edge at the midpoint (x = 96)
    assert abs(np.hypot(x2 - x1, y2 - y1) - 64) < 1e-3  # the same length
    # the same edge light-to-dark: the polarity is the segment's own, and it finds the edge too
    flipped = tplsd.decode(root, disp, alpha=0.0, scale=4.0, image=255 - image, refine={"edge_px": 0.4})[0]
    np.testing.assert_allclose(flipped, [[x1, y1, x2, y2]], atol=1e-3)
    # a flat image has no edge: the segment stays
    flat = np.full((128, 192), 90, np.uint8)
    assert tplsd.decode(root, disp, alpha=0.0, scale=4.0, image=flat, refine={"edge_px": 0.4})[0].tolist() == \
        plain.tolist()


def test_edge_extend_grows_ends_along_the_images_edge_to_where_it_ends():
    # a dark-to-light step along y = 61.3 for 40 <= x <= 150 (flat beyond) in a 192 x 128 image
    yy, xx = np.mgrid[0:128, 0:192].astype(np.float64) + 0.5
    inside = 1 / (1 + np.exp(-(xx - 40) / 0.5)) / (1 + np.exp((xx - 150) / 0.5))
    image = np.round(90 + 100 * inside / (1 + np.exp(-(yy - 61.3) / 0.8))).astype(np.uint8)
    root = np.zeros((32, 48), np.float32)
    root[15, 24] = 0.9
    disp = np.zeros((4, 32, 48), np.float32)
    disp[:, 15, 24] = [-12, 0.325, 12.5, 0.325]  # (48, 61.3) - (146, 61.3): short of the edge's ends (40 and 150)
    at = lambda px: tplsd.decode(root, disp, alpha=0.0, scale=4.0, image=image, refine={"edge_extend_px": px})[0]
    (x1, y1, x2, y2), = at(4.0).tolist()
    assert abs(x1 - 40) < 1.0 and abs(x2 - 150) < 1.0, (x1, x2)  # to the edge's ends
    assert y1 == y2 == pytest.approx(61.3, abs=1e-4)  # straight on
    (x1, _, x2, _), = at(1.0).tolist()  # at most 1 map pixel (4 image pixels) each way
    assert x1 == pytest.approx(44.0, abs=1e-3) and x2 == pytest.approx(150.0, abs=1.0)
    # past the edge's ends, nothing moves inward
    disp[:, 15, 24] = [-16, 0.325, 15, 0.325]  # (32, 61.3) - (156, 61.3)
    assert at(4.0).tolist() == [[32.0, pytest.approx(61.3), 156.0, pytest.approx(61.3)]]


def test_edge_needs_the_image_and_a_valid_reach():
    root, line, disp = random_maps(np.random.default_rng(5), 16, 16)
    with pytest.raises(tplsd.InvalidValueError, match="refine.edge_px = 0.4 needs the image"):
        tplsd.decode(root, disp, line, refine={"edge_px": 0.4})
    with pytest.raises(tplsd.InvalidValueError, match="refine.edge_px"):
        tplsd.decode(root, disp, line, refine={"edge_px": -1.0}, image=np.zeros((16, 16), np.uint8))
    with pytest.raises(tplsd.ShapeError, match="image array has shape"):
        tplsd.decode(root, disp, line, refine={"edge_px": 0.4}, image=np.zeros((16, 16, 7), np.uint8))
    with pytest.raises(tplsd.InvalidValueError, match="needs the image"):
        tplsd.decode_batch(root[None], disp[None], line[None], refine={"edge_px": 0.4})
    with pytest.raises(tplsd.InvalidValueError, match="refine.edge_extend_px = 1.5 needs the image"):
        tplsd.decode(root, disp, line, refine={"edge_extend_px": 1.5})
