"""The synthetic scene generator: determinism, exact occlusion-aware ground truth, distractors,
the dataset writer and ``tplsd synth``."""

import json

import numpy as np
import pytest
from PIL import Image

import tplsd.synth as S
from tplsd.synth.canvas import _Canvas, _Paint
from tplsd.synth.compose import _compose
from tplsd.synth.truth import _ground_truth
from tplsd.cli import main
from tplsd.io import load_ground_truth


def flat(rgb):
    return _Paint(np.array(rgb, float), np.zeros(2), 0.0, 0.0, 0.0)


def gt_of(cv, background=(0.5, 0.5, 0.5), split_t_junctions=False):
    _, ids, means = _compose(cv, flat(background))
    return _ground_truth(cv, ids, means, 0.06, 5.0, split_t_junctions)


def canvas(w=100, h=80):
    return _Canvas(w, h, np.random.default_rng(0))


def as_set(lines):
    """Segments as sorted endpoint pairs, rounded, for comparison without order."""
    out = []
    for x1, y1, x2, y2 in np.asarray(lines, float):
        a, b = sorted([(round(x1, 2), round(y1, 2)), (round(x2, 2), round(y2, 2))])
        out.append(a + b)
    return sorted(out)


def close(a, b, tol=0.05):
    a, b = as_set(a), as_set(b)
    return len(a) == len(b) and all(np.abs(np.array(p) - np.array(q)).max() <= tol for p, q in zip(a, b))


def test_square_edges_are_the_ground_truth():
    cv = canvas()
    cv.face([(20, 20), (60, 20), (60, 50), (20, 50)], flat((0.9, 0.1, 0.1)))
    assert close(gt_of(cv), [[20, 20, 60, 20], [60, 20, 60, 50], [20, 50, 60, 50], [20, 20, 20, 50]])


def test_only_visible_parts_count_and_occlusions_end_exactly():
    cv = canvas()
    cv.face([(20, 20), (60, 20), (60, 50), (20, 50)], flat((0.9, 0.1, 0.1)))
    cv.face([(40, 30), (80, 30), (80, 70), (40, 70)], flat((0.1, 0.1, 0.9)))  # in front, covers a corner
    want = [
        # the back square: its visible edges, cut where the front square covers them
        [20, 20, 60, 20], [60, 20, 60, 30], [20, 50, 40, 50], [20, 20, 20, 50],
        # the front square, whole: not split at the T-junctions where the back square's edges end
        # on it (Wireframe's annotators draw a line through them)
        [40, 30, 80, 30], [80, 30, 80, 70], [40, 70, 80, 70], [40, 30, 40, 70],
    ]
    assert close(gt_of(cv), want), as_set(gt_of(cv))


def test_the_first_convention_splits_at_t_junctions():
    """``split_t_junctions`` (stages 1-4 of the default model trained on it) splits a segment where
    another ends on it, and keeps collinear pieces from different surfaces apart."""
    cv = canvas()
    cv.face([(20, 20), (60, 20), (60, 50), (20, 50)], flat((0.9, 0.1, 0.1)))
    cv.face([(40, 30), (80, 30), (80, 70), (40, 70)], flat((0.1, 0.1, 0.9)))
    want = [[20, 20, 60, 20], [60, 20, 60, 30], [20, 50, 40, 50], [20, 20, 20, 50],
            [40, 30, 60, 30], [60, 30, 80, 30], [80, 30, 80, 70], [40, 70, 80, 70], [40, 30, 40, 50], [40, 50, 40, 70]]
    assert close(gt_of(cv, split_t_junctions=True), want)
    cv = canvas()
    cv.face([(-20, 10), (50, 10), (50, 60), (-20, 60)], flat((0.9, 0.9, 0.1)))
    cv.face([(50, 10), (90, 10), (90, 60), (50, 60)], flat((0.1, 0.1, 0.9)))
    want = [[0, 10, 50, 10], [50, 10, 90, 10], [0, 60, 50, 60], [50, 60, 90, 60], [50, 10, 50, 60], [90, 10, 90, 60]]
    assert close(gt_of(cv, split_t_junctions=True), want)
    # on whole scenes: the same image, and more, shorter segments
    a, b = S.render(5, 160), S.render(5, 160, split_t_junctions=True)
    assert (a.image == b.image).all() and len(b.lines) > len(a.lines)


def test_hidden_and_invisible_edges_are_not_ground_truth():
    cv = canvas()
    cv.face([(30, 30), (50, 30), (50, 50), (30, 50)], flat((0.9, 0.1, 0.1)))
    cv.face([(10, 10), (90, 10), (90, 70), (10, 70)], flat((0.1, 0.9, 0.1)))  # hides the first completely
    cv.face([(20, 20), (40, 20), (40, 40), (20, 40)], flat((0.1, 0.9, 0.1)))  # same colour as behind: no edge
    assert close(gt_of(cv), [[10, 10, 90, 10], [90, 10, 90, 70], [10, 70, 90, 70], [10, 10, 10, 70]])


def test_shared_edges_count_once_and_image_border_clips():
    cv = canvas()
    cv.face([(-20, 10), (50, 10), (50, 60), (-20, 60)], flat((0.9, 0.9, 0.1)))
    cv.face([(50, 10), (90, 10), (90, 60), (50, 60)], flat((0.1, 0.1, 0.9)))  # shares x = 50
    # the top and bottom edges change surface at x = 50 but are one line each
    want = [[0, 10, 90, 10], [0, 60, 90, 60], [50, 10, 50, 60], [90, 10, 90, 60]]
    assert close(gt_of(cv), want), as_set(gt_of(cv))


def test_distractors_have_no_ground_truth_and_occlude():
    cv = canvas()
    assert len(gt_of(cv)) == 0
    for kind in ("ellipse", "arc", "curve", "blob", "text"):
        cv.distractors.append((kind, np.array([50.0, 40.0]), 15.0, 0.0, 2.0, flat((0.9, 0.9, 0.9)), 3))
    assert len(gt_of(cv)) == 0
    cv = canvas()
    cv.face([(10, 40), (90, 40), (90, 70), (10, 70)], flat((0.1, 0.1, 0.1)))
    cv.distractors.append(("ellipse", np.array([50.0, 40.0]), 10.0, 0.0, 2.0, flat((0.9, 0.9, 0.9)), 0))
    top = [l for l in gt_of(cv) if abs(l[1] - 40) < 0.5 and abs(l[3] - 40) < 0.5]
    assert len(top) == 2 and all(max(l[0], l[2]) <= 41 or min(l[0], l[2]) >= 59 for l in top)


def test_strokes_are_one_centre_line():
    cv = canvas()
    cv.stroke((10, 20), (80, 60), 2.0, flat((0.0, 0.0, 0.0)))
    assert close(gt_of(cv), [[10, 20, 80, 60]], tol=0.6)


@pytest.mark.parametrize("kind", S.KINDS)
def test_every_kind_is_deterministic_and_well_formed(kind):
    a, b, c = S.render(5, (97, 80), kind), S.render(5, (97, 80), kind), S.render(6, (97, 80), kind)
    assert a.kind == kind and a.image.shape == (80, 97, 3) and a.image.dtype == np.uint8
    assert np.array_equal(a.image, b.image) and np.array_equal(a.lines, b.lines)
    assert not np.array_equal(a.image, c.image)
    l = a.lines
    assert l.dtype == np.float32 and l.shape[1] == 4
    # tplsd's convention (tplsd.lines): the image spans [0, W] x [0, H]; the generator's pixel
    # centres, on which its edges are clipped, lie half a pixel inside that.
    assert np.all(l[:, [0, 2]] >= 0.5 - 1e-3) and np.all(l[:, [0, 2]] <= 96.5 + 1e-3)
    assert np.all(l[:, [1, 3]] >= 0.5 - 1e-3) and np.all(l[:, [1, 3]] <= 79.5 + 1e-3)
    assert np.all(np.hypot(l[:, 2] - l[:, 0], l[:, 3] - l[:, 1]) >= 5 - 1e-3)


def test_ground_truth_lies_on_image_edges():
    """Across many scenes the image gradient along the ground truth is far above the average."""
    ratios = []
    for seed in range(12):
        s = S.render(seed, 160)
        g = s.image.astype(float).mean(2)
        mag = np.hypot(*np.gradient(g))
        vals = []
        for x1, y1, x2, y2 in s.lines:
            t = np.linspace(0.1, 0.9, 20)
            xs, ys = np.round(x1 + (x2 - x1) * t).astype(int), np.round(y1 + (y2 - y1) * t).astype(int)
            # the strongest gradient within a pixel of the line
            vals.append(max(mag[np.clip(ys + dy, 0, 159), np.clip(xs + dx, 0, 159)].mean()
                            for dx in (-1, 0, 1) for dy in (-1, 0, 1)))
        if vals:
            ratios.append(np.median(vals) / mag.mean())
    assert len(ratios) >= 10 and np.median(ratios) > 2.0, ratios


def test_scenes_have_many_lines_of_many_lengths():
    lens = np.concatenate([np.hypot(*(s.lines[:, 2:] - s.lines[:, :2]).T) for s in (S.render(k, 320) for k in range(8))])
    assert len(lens) > 8 * 15
    assert lens.min() < 20 and lens.max() > 150


def test_bad_arguments():
    with pytest.raises(ValueError, match="kind"):
        S.render(0, 64, "castle")
    with pytest.raises(ValueError, match="16x16"):
        S.render(0, 8)
    with pytest.raises(ValueError, match="count"):
        S.write_dataset("unused", 0)


def test_cli_synth_writes_a_wireframe_dataset(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "d"), "--count", "3", "--size", "64", "--seed", "10",
                 "--split", "test"]) == 0
    assert "wrote 3 images" in capsys.readouterr().err
    raw = json.loads((tmp_path / "d" / "test.json").read_text())
    gt = load_ground_truth(tmp_path / "d" / "test.json")
    assert [r["filename"] for r in gt] == ["synth_0000010.png", "synth_0000011.png", "synth_0000012.png"]
    for r, e in zip(gt, raw):
        im = np.asarray(Image.open(tmp_path / "d" / "images" / r["filename"]))
        s = S.render(int(r["filename"][6:13]), 64)
        assert np.array_equal(im, s.image)  # PNG is lossless: the same scene
        np.testing.assert_allclose(np.asarray(r["lines"], float).reshape(-1, 4), s.lines, atol=1e-3)
        assert e["kind"] == s.kind and (r["width"], r["height"]) == (64, 64)
    assert main(["synth", "--out", str(tmp_path / "f"), "--count", "1", "--size", "96", "--seed", "5",
                 "--split-t-junctions"]) == 0
    first = load_ground_truth(tmp_path / "f" / "train.json")[0]["lines"]
    np.testing.assert_allclose(np.asarray(first, float).reshape(-1, 4), S.render(5, 96, split_t_junctions=True).lines, atol=1e-3)
    assert main(["synth", "--out", str(tmp_path / "e"), "--count", "1", "--kind", "castle"]) == 2
    assert "unknown kind" in capsys.readouterr().err
