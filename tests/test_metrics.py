"""The evaluator: golden values of the reference evaluators, properties, the BSDS matcher,
readers, bad input and the CLI."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tplsd
import tplsd.metrics as M
from reference import lcnn_sap
from tplsd import _core
from tplsd.cli import main as cli
from tplsd.io import load_ground_truth, load_predictions


def golden_records(case):
    gts, preds = [], []
    for i, im in enumerate(case["images"]):
        name = f"{i:04d}"
        gts.append({"filename": name, "width": im["width"], "height": im["height"], "lines": im["gt"]})
        preds.append({"filename": name, "lines": im["pred"], "scores": im["score"]})
    return preds, gts


def test_sap_golden(shared):
    cases = json.loads((shared / "golden/sap_cases.json").read_text())["cases"]
    for case in cases:
        preds, gts = golden_records(case)
        r = M.sap(preds, gts)
        want = case.get("expected_sAP_sorted", case["expected_sAP"])
        for t, v in want.items():
            assert r[f"sAP{t}"] == pytest.approx(v, abs=1e-6), case["name"]


def test_lap_golden(shared):
    data = json.loads((shared / "golden/lap_cases.json").read_text())
    for case in data["lap_cases"]:
        preds, gts = golden_records(case)
        r = M.lap(preds, gts)
        for key, ours in (("expected_LAP", "LAP"), ("expected_LAP_reference", "LAP"), ("expected_LAP_standard", "LAP_standard")):
            if key in case:
                assert r[ours] == pytest.approx(case[key], abs=1e-6), case["name"]
        if "expected_counts" in case:
            c = case["expected_counts"]
            assert (r["counts"]["LAP_tp"], r["counts"]["LAP_fp"], r["counts"]["gt"]) == (c["tp"], c["fp"], c["npos"])
    g = data["lms_cases"]["gt"]
    for c in data["lms_cases"]["cases"]:
        # LMS of one prediction = LAP's TP decision at threshold LMS itself; check through a 1-GT image.
        preds = [{"filename": "a", "lines": [c["pred"]], "scores": [1.0]}]
        gts = [{"filename": "a", "width": 128, "height": 128, "lines": [g]}]
        if c["lms"] > 0:
            hit = M.lap(preds, gts, lap_options={"lms_threshold": c["lms"] - 1e-6})["counts"]["LAP_tp"]
            miss = M.lap(preds, gts, lap_options={"lms_threshold": c["lms"] + 1e-6})["counts"]["LAP_tp"]
            assert (hit, miss) == (1, 0), c["what"]
        else:
            assert M.lap(preds, gts, lap_options={"lms_threshold": 1e-9})["counts"]["LAP_tp"] == 0, c["what"]


def random_set(rng, n_images=12, scale=(640, 480)):
    gts, preds = [], []
    for i in range(n_images):
        w, h = scale
        g = rng.uniform(0, 1, (int(rng.integers(5, 40)), 4)) * [w, h, w, h]
        p = np.concatenate([g + rng.normal(0, 2.0, g.shape), rng.uniform(0, 1, (15, 4)) * [w, h, w, h]])
        s = rng.random(len(p))
        gts.append({"filename": f"img{i:03d}.png", "width": w, "height": h, "lines": g})
        preds.append({"filename": f"img{i:03d}.png", "lines": p, "scores": s})
    return preds, gts


def test_sap_equals_numpy_lcnn_and_line_seg_eval():
    rng = np.random.default_rng(5)
    preds, gts = random_set(rng)
    ours = M.sap(preds, gts)
    frame = lambda l, w, h: np.asarray(l) * [128 / w, 128 / h, 128 / w, 128 / h]
    ranked = []
    for p, g in zip(preds, gts):
        o = np.argsort(-p["scores"], kind="stable")
        ranked.append((frame(p["lines"][o], g["width"], g["height"]), p["scores"][o]))
    ref = lcnn_sap(ranked, [frame(g["lines"], g["width"], g["height"]) for g in gts])
    for t in (5, 10, 15):
        assert ours[f"sAP{t}"] == pytest.approx(ref[t], abs=1e-9)
    lse = pytest.importorskip("line_seg_eval")
    ev = lse.LINEeval_endpoints([5, 10, 15])
    for (p, s), g in zip(ranked, gts):
        gl = frame(g["lines"], g["width"], g["height"])
        ev.update(p.reshape(-1, 2, 2), s, np.zeros(len(p), np.int32), gl.reshape(-1, 2, 2), np.zeros(len(gl), np.int32))
    ev.accumulate()
    for t in (5, 10, 15):
        theirs = ev._calc_ap(ev.eval_data[str(t)]["tp"], ev.eval_data[str(t)]["fp"], ev.total_gt)
        assert ours[f"sAP{t}"] == pytest.approx(theirs, abs=1e-6)


# Distinct segments: with two identical GT segments the reference (nearest GT only, no fallback)
# scores the second identical prediction as a false positive, so "perfect" is not 100 there.
lines_st = st.lists(st.tuples(*[st.floats(0, 127, allow_nan=False)] * 4).filter(
    lambda l: (l[0] - l[2]) ** 2 + (l[1] - l[3]) ** 2 > 4), min_size=1, max_size=12,
    unique_by=lambda l: tuple(sorted([(round(l[0]), round(l[1])), (round(l[2]), round(l[3]))])))


@settings(max_examples=40, deadline=None)
@given(st.lists(lines_st, min_size=1, max_size=4))
def test_perfect_predictions_score_100(images):
    gts = [{"filename": f"{i}", "width": 128, "height": 128, "lines": l} for i, l in enumerate(images)]
    preds = [{"filename": f"{i}", "lines": l, "scores": [1.0] * len(l)} for i, l in enumerate(images)]
    r = M.evaluate(preds, gts)
    for k in ("sAP5", "sAP10", "sAP15", "LAP", "LAP_standard", "APH"):
        assert r[k] == pytest.approx(100.0), k
    assert r["FH"] == pytest.approx(1.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.randoms(use_true_random=False))
def test_image_order_and_endpoint_order_do_not_matter(seed, rnd):
    preds, gts = random_set(np.random.default_rng(seed), n_images=5, scale=(200, 150))
    base = M.evaluate(preds, gts, fh_thresholds=[0.2, 0.5, 0.8])
    order = list(range(len(gts)))
    rnd.shuffle(order)
    flip = lambda l: np.asarray(l)[:, [2, 3, 0, 1]]
    shuffled = M.evaluate([dict(preds[i], lines=flip(preds[i]["lines"])) for i in order],
                          [dict(gts[i], lines=flip(gts[i]["lines"])) for i in order], fh_thresholds=[0.2, 0.5, 0.8])
    for k in ("sAP5", "sAP10", "sAP15", "LAP", "LAP_standard", "FH", "APH"):
        assert shuffled[k] == pytest.approx(base[k], abs=1e-9), k


def test_a_lower_scored_prediction_keeps_the_curve_before_it():
    preds, gts = random_set(np.random.default_rng(9), n_images=4)
    before = M.evaluate(preds, gts, ("sap", "lap"), curve_points=0)
    extra = [dict(p) for p in preds]
    extra[2] = dict(extra[2], lines=np.vstack([extra[2]["lines"], gts[2]["lines"][:1]]),
                    scores=np.append(extra[2]["scores"], -1.0))
    after = M.evaluate(extra, gts, ("sap", "lap"), curve_points=0)
    for k in ("sAP10", "LAP"):
        n = len(before["curves"][k]["precision"])
        assert after["curves"][k]["precision"][:n] == before["curves"][k]["precision"]
        assert after["curves"][k]["recall"][:n] == before["curves"][k]["recall"]


def test_fh_matches_match_pixels_at_every_threshold():
    preds, gts = random_set(np.random.default_rng(3), n_images=3, scale=(160, 120))
    th = [0.1, 0.4, 0.7, 0.9]
    r = M.heatmap(preds, gts, thresholds=th)
    matched = np.zeros(len(th), int)
    for p, g in zip(preds, gts):
        gm = _core.rasterize(np.asarray(g["lines"], float), g["width"], g["height"])
        for k, t in enumerate(th):
            pm = _core.rasterize(np.asarray(p["lines"], float)[p["scores"] > t], g["width"], g["height"])
            matched[k] += _core.match_pixels(pm, gm, 0.01)
    assert r["counts"]["FH_matched"] == matched.tolist()
    c = r["curves"]["FH"]
    for k in range(len(th)):
        assert c["precision"][k] == pytest.approx(matched[k] / r["counts"]["FH_pred_pixels"][k])
        assert c["recall"][k] == pytest.approx(matched[k] / r["counts"]["FH_gt_pixels"])
    per = M.heatmap(preds, gts, thresholds=th, fh_per_image=True)
    assert per["notes"]["FH"].count("per-image") == 1 and per["FH"] != r["FH"]


def test_fh_matching_agrees_with_the_bsds_matcher(wireframe, mlsd_dir):
    pytest.importorskip("pyEdgeEval")
    from pyEdgeEval._lib import correspond_pixels

    det = tplsd.Detector(mlsd_dir / "mlsd_tiny_320_maps.onnx", spec="mlsd", threshold=0.05, min_length=5)
    gts = {g["filename"]: g for g in json.loads((wireframe / "test49.json").read_text())}
    for name in ["00031546.png", "00031810.png", "00032053.png"]:
        g = gts[name]
        r = det(wireframe / "images" / name)
        gm = _core.rasterize(np.asarray(g["lines"], float), g["width"], g["height"])
        pm = _core.rasterize(r.lines.astype(float)[r.scores > 0.3], g["width"], g["height"])
        ours = _core.match_pixels(pm, gm, 0.01)
        runs = [int((correspond_pixels(pm.astype(float), gm.astype(float), 0.01)[0] > 0).sum()) for _ in range(2)]
        # Ours is a maximum matching: no valid matching is larger. BSDS's (randomised, min-cost
        # with outliers) comes within its run-to-run variation of it, up to ~0.2% here.
        assert max(runs) <= ours
        assert ours - min(runs) <= max(5, 0.005 * ours), (name, ours, runs)


def test_bad_input_is_reported_by_name(tmp_path):
    g = [{"filename": "a.png", "width": 100, "height": 80, "lines": [[1, 2, 30, 40]]}]
    with pytest.raises(tplsd.NonFiniteError, match=r"a\.png: predicted line 0"):
        M.evaluate([{"filename": "a.png", "lines": [[1, 2, np.nan, 4]], "scores": [0.5]}], g)
    with pytest.raises(tplsd.FormatError, match=r"prediction entry 0 \(a\.png\): 1 lines but 2 scores"):
        M.evaluate([{"filename": "a.png", "lines": [[1, 2, 3, 4]], "scores": [0.5, 0.4]}], g)
    with pytest.raises(tplsd.FormatError, match=r"ground truth entry 0 \(a\.png\): missing key 'width'"):
        M.evaluate([], [{"filename": "a.png", "height": 3, "lines": []}])
    with pytest.raises(tplsd.FormatError, match=r"shape \(1, 3\)"):
        M.evaluate([{"filename": "a.png", "lines": [[1, 2, 3]], "scores": [0.5]}], g)
    with pytest.raises(tplsd.InvalidValueError, match="unknown metrics"):
        M.evaluate([], g, metrics=("sap", "iou"))
    with pytest.raises(tplsd.FormatError, match="twice"):
        M.evaluate([], g + g)
    (tmp_path / "bad.json").write_text('[{"filename": "a.png", "width": 5,')
    with pytest.raises(tplsd.FormatError, match=r"bad\.json: invalid JSON at line 1"):
        load_ground_truth(tmp_path / "bad.json")
    (tmp_path / "empty.json").write_text("[]")
    with pytest.raises(tplsd.FormatError, match="no records"):
        load_ground_truth(tmp_path / "empty.json")
    with pytest.raises(tplsd.TplsdIOError, match="missing.json"):
        load_ground_truth(tmp_path / "missing.json")


def test_questionable_input_is_counted_not_dropped_silently():
    g = [{"filename": "a.png", "width": 100, "height": 80, "lines": [[1, 2, 30, 40], [5, 5, 5, 5]]},
         {"filename": "b.png", "width": 100, "height": 80, "lines": []},
         {"filename": "c.png", "width": 3000, "height": 200, "lines": [[10, 10, 2900, 150]]}]
    p = [{"filename": "a.png", "lines": [[1, 2, 30, 40], [7, 7, 7, 7], [0, 0, 500, 3]], "scores": [0.9, 1.5, 0.2]},
         {"filename": "b.png", "lines": [[1, 1, 20, 20]], "scores": [0.5]},
         {"filename": "zzz.png", "lines": [[1, 1, 20, 20]], "scores": [0.5]}]
    with pytest.warns(UserWarning, match="1 of 3 prediction records match no ground-truth filename"):
        r = M.evaluate(p, g)
    w = r["warnings"]
    keys = ("zero_length_gt", "zero_length_pred", "outside_image", "score_out_of_range", "images_without_gt")
    assert tuple(w[k] for k in keys) == (1, 1, 1, 1, 1)
    assert r["unmatched"] == {"pred_without_gt": ["zzz.png"], "gt_without_pred": ["c.png"]}
    assert r["counts"]["gt"] == 3  # the zero-length GT is kept (as the references do), c.png's counts as missed
    assert r["counts"]["pred"] == 4


def test_readers(tmp_path):
    from scipy.io import savemat

    gt = [{"filename": "000001.png", "width": 256, "height": 128, "lines": [[10, 20, 100, 20], [5, 5, 5, 90]]},
          {"filename": "000002.png", "width": 256, "height": 128, "lines": [[0, 0, 50, 50]]}]
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    assert load_ground_truth(tmp_path / "gt.json")[0]["lines"] == gt[0]["lines"]
    # HAWP train layout: junctions + edges.
    hawp = [{"filename": "x.png", "width": 10, "height": 10, "junctions": [[0, 0], [5, 5], [9, 1]],
             "edges_positive": [[0, 1], [1, 2]]}]
    (tmp_path / "hawp.json").write_text(json.dumps(hawp))
    np.testing.assert_array_equal(load_ground_truth(tmp_path / "hawp.json")[0]["lines"], [[0, 0, 5, 5], [5, 5, 9, 1]])
    # L-CNN npz: (y, x) in the 128 frame, cyclic padding.
    npz = tmp_path / "npz"
    npz.mkdir()
    lines = np.array([[[20, 5], [20, 50]], [[5, 2.5], [90, 2.5]]], float)  # (y, x); x scales by 2, y by 1
    np.savez(npz / "000001.npz", lines=np.concatenate([lines, lines, lines[:1]]), score=np.array([0.9, 0.8, 0.9, 0.8, 0.9]))
    np.savez(npz / "000002.npz", lines=lines[:1], score=np.array([0.7]))
    preds = load_predictions(npz, load_ground_truth(tmp_path / "gt.json"))
    assert [p["filename"] for p in preds] == ["000001.png", "000002.png"]
    np.testing.assert_allclose(preds[0]["lines"], [[10, 20, 100, 20], [5, 5, 5, 90]])
    np.testing.assert_array_equal(preds[0]["scores"], [0.9, 0.8])
    # HAWP predictions at another resolution are rescaled to the ground truth's.
    hp = [{"filename": "000001.png", "width": 128, "height": 64, "lines_pred": [[5, 10, 50, 10]], "lines_score": [0.9]}]
    (tmp_path / "hp.json").write_text(json.dumps(hp))
    r = M.sap(load_predictions(tmp_path / "hp.json"), gt)
    assert r["counts"]["sAP10_tp"] == 1
    # YorkUrban mat with an image beside it for the size.
    york = tmp_path / "york" / "P1020171"
    york.mkdir(parents=True)
    savemat(york / "P1020171LinesAndVP.mat", {"lines": np.array([[1.0, 2.0], [30.0, 40.0], [5.0, 5.0], [50.0, 5.0]])})
    from PIL import Image

    Image.new("RGB", (64, 48)).save(york / "P1020171.jpg")
    y = load_ground_truth(tmp_path / "york")
    assert y[0]["filename"] == "P1020171.jpg" and (y[0]["width"], y[0]["height"]) == (64, 48)
    np.testing.assert_array_equal(y[0]["lines"], [[1, 2, 30, 40], [5, 5, 50, 5]])


def test_incremental_equals_one_shot():
    preds, gts = random_set(np.random.default_rng(1), n_images=9)
    ev = M.Evaluator(fh_thresholds=[0.3, 0.6])
    for i in range(0, 9, 4):
        ev.update(preds[i:i + 4], gts[i:i + 4])
    assert len(ev) == 9
    a, b = ev.summarize(), M.evaluate(preds, gts, fh_thresholds=[0.3, 0.6])
    for k in ("sAP10", "LAP", "FH", "APH"):
        assert a[k] == b[k]


def test_cli_eval_on_real_model_output(wireframe, mlsd_dir, tmp_path, capsys):
    pred = tmp_path / "pred.json"
    assert cli(["detect", str(wireframe / "images"), "--model", str(mlsd_dir / "mlsd_tiny_512_maps.onnx"), "--spec", "mlsd",
                "--threshold", "0.01", "--min-length", "10", "--json", str(pred)]) == 0
    report, plot = tmp_path / "report.json", tmp_path / "pr.png"
    args = ["eval", "--gt", str(wireframe / "test49.json"), "--pred", str(pred), "--json", str(report), "--plot", str(plot)]
    assert cli(args) == 0
    out = capsys.readouterr().out
    assert "sAP10" in out and "FH" in out
    r = json.loads(report.read_text())
    assert set(["sAP5", "sAP10", "sAP15", "LAP", "FH", "APH", "curves", "counts"]) <= set(r)
    # REFERENCE.md: M-LSD tiny at 512 on these 49 images, 10-pixel length filter, low threshold:
    # about sAP10 55, LAP 60, FH 0.79.
    assert 53 < r["sAP10"] < 57 and 58 < r["LAP"] < 62 and 0.77 < r["FH"] < 0.81, r
    assert plot.stat().st_size > 10_000
    assert cli(["eval", "--gt", str(wireframe / "test49.json"), "--pred", str(pred), "--metrics", "sap,iou"]) == 2


ZERO = {  # 128 x 128 images: an 80-pixel line and a zero-length one at (60, 90)
    "gt only": ([[10, 20, 90, 20], [60, 90, 60, 90]], [[[10, 20, 90, 20]], [0.9]]),
    "pred only": ([[10, 20, 90, 20]], [[[10, 20, 90, 20], [60, 90, 60, 90]], [0.9, 0.8]]),
    "both": ([[10, 20, 90, 20], [60, 90, 60, 90]], [[[10, 20, 90, 20], [60, 90, 60, 90]], [0.9, 0.8]]),
    "both, point ranked first": ([[10, 20, 90, 20], [60, 90, 60, 90]], [[[10, 20, 90, 20], [60, 90, 60, 90]], [0.7, 0.8]]),
}


@pytest.mark.parametrize("case", list(ZERO))
def test_zero_length_segments_score_as_the_references_do(case):
    """sAP as L-CNN (a zero-length GT can be matched, a zero-length prediction is a TP or FP like
    any other), LAP as TP-LSD's Metrics/LAP (every GT is a positive; a zero-length one or a
    zero-length prediction never matches), FH rasterising a zero-length segment as its point.
    Expected values from the plain references in tests/reference.py."""
    from reference import lcnn_sap, tplsd_lap

    gt, (lines, scores) = ZERO[case]
    g = [{"filename": "a.png", "width": 128, "height": 128, "lines": gt}]
    p = [{"filename": "a.png", "lines": lines, "scores": scores}]
    r = M.evaluate(p, g, fh_thresholds=[0.5])
    order = np.argsort(-np.asarray(scores), kind="stable")
    want = lcnn_sap([(np.asarray(lines)[order], np.asarray(scores)[order])], [gt])
    for t in (5, 10, 15):
        assert r[f"sAP{t}"] == pytest.approx(want[t], abs=1e-9), (case, t)
    assert r["LAP"] == pytest.approx(tplsd_lap([(lines, scores)], [gt]), abs=1e-9)
    assert r["counts"]["gt"] == len(gt)
    n_pred_px = 80 + (len(lines) > 1)  # ceil(80) points, plus the point
    n_gt_px = 80 + (len(gt) > 1)
    matched = 80 + (len(gt) > 1 and len(lines) > 1)
    assert r["FH"] == pytest.approx(2 * matched / (n_pred_px + n_gt_px), abs=1e-9)


def test_zero_length_issue_example():
    """One 80-pixel line and one zero-length line as ground truth, the 80-pixel line predicted:
    sAP10 is 50 as in L-CNN (it was 100 while zero-length ground truth was dropped)."""
    gt, (lines, scores) = ZERO["gt only"]
    r = M.evaluate([{"filename": "a.png", "lines": lines, "scores": scores}],
                   [{"filename": "a.png", "width": 128, "height": 128, "lines": gt}])
    assert r["sAP10"] == pytest.approx(50.0) and r["LAP"] == pytest.approx(50.0)
