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


def test_scores_set_the_root_peaks_which_decode_as_the_scores():
    rng = np.random.default_rng(7)
    w, h, ms = 640, 480, (120, 160)
    lines = scene(rng, n=30)
    scores = rng.uniform(0.25, 1.0, len(lines)).astype(np.float32)
    t = tplsd.encode(lines, (w, h), ms, scores=scores, score_full=0.8)
    got, got_scores = tplsd.decode(t["root"], t["disp"], t["line"], threshold=0.1, alpha=0.0,
                                   scale=(w / ms[1], h / ms[0]), clip=False)
    assert len(got) == len(lines)
    np.testing.assert_allclose(np.sort(got_scores), np.sort(np.minimum(scores / 0.8, 1.0)), rtol=1e-6)
    # the same lines and displacements as without scores; scores are ignored when score_full is 0
    plain = tplsd.encode(lines, (w, h), ms)
    np.testing.assert_array_equal(t["segments"], plain["segments"])
    np.testing.assert_array_equal(t["line"], plain["line"])
    off = tplsd.encode(lines, (w, h), ms, scores=scores)
    np.testing.assert_array_equal(off["root"], plain["root"])
    with pytest.raises(tplsd.ShapeError, match="29 scores for 30 lines"):
        tplsd.encode(lines, (w, h), ms, scores=scores[:-1], score_full=0.8)
    with pytest.raises(tplsd.InvalidValueError, match="score 0 is 1.5"):
        tplsd.encode(lines, (w, h), ms, scores=np.r_[1.5, scores[1:]], score_full=0.8)
    with pytest.raises(tplsd.InvalidValueError):
        tplsd.encode(lines, (w, h), ms, scores=scores, score_full=-1.0)


def test_along_targets_let_any_root_on_the_segment_decode_it_and_dedupe_keeps_one():
    """With along_radius, every pixel near a segment points at both of its endpoints; decoding a
    root map that peaks anywhere along it gives the segment once when dedupe is on."""
    lines = np.array([[4, 10, 36, 10], [20, 2, 20, 8]], np.float32)  # a T junction, map = image
    t = tplsd.encode(lines, (40, 24), (24, 40), along_radius=1.0, along_weight=0.25)
    plain = tplsd.encode(lines, (40, 24), (24, 40))
    np.testing.assert_array_equal(t["root"], plain["root"])
    assert set(np.unique(t["disp_mask"])) == {0.0, 0.25, 1.0}
    assert (t["disp_mask"] > 0).sum() > (plain["disp_mask"] > 0).sum()
    root = np.zeros((24, 40), np.float32)
    for x, score in [(8, 0.9), (16, 0.8), (30, 0.7)]:  # roots away from the midpoint (20, 10)
        root[10, x] = score
    got, scores = tplsd.decode(root, t["disp"], threshold=0.5)
    np.testing.assert_allclose(got, np.repeat(lines[:1], 3, axis=0), atol=1e-5)
    got, scores = tplsd.decode(root, t["disp"], threshold=0.5, dedupe=1.0)
    np.testing.assert_allclose(got, lines[:1], atol=1e-5)
    assert scores.tolist() == [pytest.approx(0.9)]
    with pytest.raises(tplsd.InvalidValueError, match="dedupe"):
        tplsd.decode(root, t["disp"], dedupe=-1.0)
    with pytest.raises(tplsd.InvalidValueError):
        tplsd.encode(lines, (40, 24), (24, 40), along_radius=-1.0)


@pytest.mark.parametrize("scale", [1.0, 2.0, 2.5])
def test_border_and_corner_segments_survive_encode_then_decode(scale):
    """Segments along all four borders and through the corners of a 640 x 480 image (the image
    spans [0, 640] x [0, 480]) come back within 0.5 px: a root whose nearest map pixel lies past
    the last column or row belongs to that column or row."""
    w, h = 640, 480
    lines = np.array([[639, 20, 639, 300], [100, 479, 400, 479], [640, 40, 640, 200], [30, 480, 500, 480],
                      [0, 10, 0, 400], [20, 0, 600, 0], [0, 0, 640, 480], [640, 0, 0, 480], [600, 479.5, 640, 440],
                      [0.2, 479.8, 3, 470]], np.float32)
    ms = (round(h / scale), round(w / scale))
    for l in lines:
        t = tplsd.encode(l[None], (w, h), ms)
        assert len(t["segments"]) == 1, l
        got, _ = tplsd.decode(t["root"], t["disp"], t["line"], threshold=0.5, scale=(w / ms[1], h / ms[0]))
        want = l if (l[0], l[1]) <= (l[2], l[3]) else l[[2, 3, 0, 1]]
        assert len(got) == 1 and np.abs(got[0] - want).max() < 0.5, (l, got)


def test_real_ground_truth_goes_through_the_training_pipeline_and_back(wireframe):
    """Wireframe labels through LineDataset (resize to the input, encode) and back through decode
    and the inverse scale: every segment that has a root pixel of its own returns within 0.5 px
    (two midpoints on one pixel keep the first segment, by design)."""
    pytest.importorskip("torch")
    from tplsd.train.data import LineDataset

    ds = LineDataset(wireframe / "test49.json", wireframe / "images", input_size=512)
    checked = 0
    for i in range(0, len(ds), 6):
        rec, s = ds.records[i], ds[i]
        gt = np.asarray(rec["lines"], np.float64).reshape(-1, 4)
        sx, sy = rec["width"] / 512, rec["height"] / 512
        got, _ = tplsd.decode(s["root"], s["disp"], s["line"], threshold=0.5, scale=(sx, sy), clip=False)
        mid = (gt[:, :2] + gt[:, 2:]) / 2 / [sx, sy]
        pix = np.minimum(np.round(mid), 511).astype(int)
        key = pix[:, 1] * 512 + pix[:, 0]
        _, first, counts = np.unique(key, return_index=True, return_counts=True)
        own = first[counts == 1]
        for l in gt[own]:
            d = np.minimum(np.abs(got - l).max(1), np.abs(got - l[[2, 3, 0, 1]]).max(1))
            assert d.min() < 0.5, (rec["filename"], l)
        checked += len(own)
    assert checked > 400
