"""Detector and CLI on the real M-LSD tiny model and the 49 Wireframe images in ../shared."""

import json
import threading

import numpy as np
import pytest
from PIL import Image

import tplsd
from conftest import require
from tplsd.cli import main as cli


def images(wireframe):
    return sorted((wireframe / "images").glob("*.png"))


def test_peaks_equal_the_models_own_decoding(mlsd512, mlsd_dir, wireframe, tmp_path):
    spec = dict(mlsd512.spec, root_output="Identity_1", disp_output="Identity_2")
    (tmp_path / "decoded.json").write_text(json.dumps(spec))
    decoded = tplsd.Detector(mlsd_dir / "mlsd_tiny_512_decoded.onnx", spec=str(tmp_path / "decoded.json"))
    paths = images(wireframe)
    assert len(paths) == 49
    for path in paths:
        maps, baked = mlsd512.run(path), decoded.run(path)
        rc, scores = tplsd.peaks(maps["scores"], maps["offsets"], spec="mlsd", threshold=-np.inf)
        np.testing.assert_array_equal(rc, baked["Identity"][0].astype(np.int64), err_msg=path.name)
        np.testing.assert_array_equal(scores, baked["Identity_1"][0], err_msg=path.name)


def _edge_strength(gray, lines):
    """Mean gradient magnitude sampled along the segments."""
    gy, gx = np.gradient(gray.astype(np.float32))
    mag = np.hypot(gx, gy)
    # The strongest response within one pixel of the line (edges sit between pixels).
    mag = np.maximum.reduce([np.roll(mag, (dy, dx), (0, 1)) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    vals = []
    for x1, y1, x2, y2 in lines:
        n = int(max(abs(x2 - x1), abs(y2 - y1))) + 1
        xs = np.clip(np.round(np.linspace(x1, x2, n)).astype(int), 0, gray.shape[1] - 1)
        ys = np.clip(np.round(np.linspace(y1, y2, n)).astype(int), 0, gray.shape[0] - 1)
        vals.append(mag[ys, xs].mean())
    return float(np.mean(vals)), float(mag.mean())


def test_segments_lie_on_image_edges(mlsd512, wireframe):
    ratios = []
    for path in images(wireframe)[:10]:
        r = mlsd512(path)
        assert len(r) > 10
        gray = np.asarray(Image.open(path).convert("L"))
        on, overall = _edge_strength(gray, r.lines)
        ratios.append(on / overall)
    assert min(ratios) > 1.5, ratios


def test_inputs_path_array_pil_agree(mlsd512, wireframe):
    path = images(wireframe)[0]
    by_path = mlsd512(path)
    pil = Image.open(path).convert("RGB")
    arr = np.asarray(pil)
    for other in (mlsd512(arr), mlsd512(pil), mlsd512(np.dstack([arr, np.full(arr.shape[:2], 255, np.uint8)]))):
        np.testing.assert_allclose(other.lines, by_path.lines, atol=1e-3)
    # A float image is resized with OpenCV's weights but without its 8-bit rounding, so its input
    # differs by up to a grey level: nearly every segment is the same.
    f = mlsd512(arr.astype(np.float32) / 255).lines
    same = [np.abs(f - l).max(1).min() < 0.5 for l in by_path.lines]
    assert np.mean(same) > 0.9, np.mean(same)
    assert (by_path.width, by_path.height) == pil.size
    gray = mlsd512(np.asarray(pil.convert("L")))
    assert len(gray) > 10
    rec = by_path.to_dict()
    assert set(rec) == {"filename", "width", "height", "lines", "scores"} and len(rec["lines"]) == len(by_path)
    # the JSON reads back as the same float32 values: metrics on the file are the metrics on the detection
    back = json.loads(json.dumps(rec))
    np.testing.assert_array_equal(np.float32(back["lines"]), by_path.lines.astype(np.float32))
    np.testing.assert_array_equal(np.float32(back["scores"]), by_path.scores.astype(np.float32))
    assert by_path.lines.dtype == by_path.scores.dtype == np.float32
    assert by_path.points.shape == (len(by_path), 2, 2)
    overlay = by_path.draw()
    assert overlay.size == pil.size
    assert np.any(np.asarray(overlay) != arr)


def test_detect_function_and_options(mlsd_dir, wireframe):
    path = images(wireframe)[1]
    model = mlsd_dir / "mlsd_tiny_320_maps.onnx"
    r = tplsd.detect(path, model=model, spec="mlsd")
    assert 0 < len(r) <= 200 and np.all(np.diff(r.scores) <= 0)
    few = tplsd.detect(path, model=model, spec="mlsd", top_k=5)
    assert len(few) <= 5
    strict = tplsd.detect(path, model=model, spec="mlsd", threshold=0.5)
    assert np.all(strict.scores > 0.5)
    assert np.all((r.lines[:, [0, 2]] >= 0) & (r.lines[:, [0, 2]] <= r.width))
    assert np.all((r.lines[:, [1, 3]] >= 0) & (r.lines[:, [1, 3]] <= r.height))
    # dedupe keeps a subset, in the same order
    fewer = tplsd.detect(path, model=model, spec="mlsd", dedupe=3.0)
    assert 0 < len(fewer) < len(r)
    kept = {tuple(l) for l in r.lines.tolist()}
    assert all(tuple(l) in kept for l in fewer.lines.tolist()) and np.all(np.diff(fewer.scores) <= 0)
    with pytest.raises(tplsd.InvalidValueError, match="dedupe"):  # at construction, not at the first call
        tplsd.Detector(model, spec="mlsd", dedupe=float("nan"))
    with pytest.raises(tplsd.InvalidValueError, match="refine.snap_px = 3 needs a line map"):  # M-LSD has none
        tplsd.Detector(model, spec="mlsd", refine={"snap_px": 3.0})
    with pytest.raises(tplsd.InvalidValueError, match="refine.extend_min_line = 0.5 needs a line map"):
        tplsd.Detector(model, spec="mlsd", refine={"extend_min_line": 0.5})
    with pytest.raises(tplsd.InvalidValueError, match="refine.trim_min_line = 0.5 needs a line map"):
        tplsd.Detector(model, spec="mlsd", refine={"trim_min_line": 0.5})
    # merging needs no line map: fewer segments, re-ranked best first, none scored lower than before
    merged = tplsd.detect(path, model=model, spec="mlsd", refine={"merge_px": 1.5})
    assert 0 < len(merged) < len(r) and np.all(np.diff(merged.scores) <= 0)
    assert merged.scores.max() >= r.scores.max() and np.all(merged.scores >= r.scores.min())
    with pytest.raises(tplsd.InvalidValueError, match=r"refine.merge_weight must be in \[0, 1\]"):
        tplsd.Detector(model, spec="mlsd", refine={"merge_px": 1.5, "merge_weight": 2.0})
    # the names before the refinements were grouped are unknown options, and so is a field of the group
    with pytest.raises(tplsd.InvalidValueError, match="decoder option 'merge': unknown field `merge`.*`refine`"):
        tplsd.Detector(model, spec="mlsd", merge=1.5)
    with pytest.raises(tplsd.InvalidValueError, match="decoder option 'refine': unknown field `merge`.*`merge_px`"):
        tplsd.Detector(model, spec="mlsd", refine={"merge": 1.5})
    # a group given in part keeps the detector's other values
    det = tplsd.Detector(model, spec="mlsd", refine={"merge_px": 1.5, "merge_weight": 0.5})
    both = tplsd.detect(path, model=model, spec="mlsd", refine={"merge_px": 1.5, "merge_weight": 0.5})
    np.testing.assert_array_equal(det(path, refine={"merge_px": 1.5}).scores, both.scores)
    assert not np.array_equal(both.scores, merged.scores)  # merged above: weight 0.2
    with pytest.raises(tplsd.InvalidValueError, match="decoder option 'treshold': unknown field"):
        tplsd.Detector(model, spec="mlsd", treshold=0.5)


def test_tiny_and_huge_images(mlsd512):
    assert len(mlsd512(np.zeros((1, 1, 3), np.uint8))) == 0
    big = np.full((20000, 20000), 200, np.uint8)
    big[5000:15000, 5000:15000] = 40  # a dark square: four edges
    r = mlsd512(big)
    assert len(r) >= 4
    # Every segment runs along one of the square's sides (within 2% of the image).
    def along_a_side(x1, y1, x2, y2):
        return any(abs(x1 - v) < 400 and abs(x2 - v) < 400 or abs(y1 - v) < 400 and abs(y2 - v) < 400 for v in (5000, 15000))

    assert all(along_a_side(*seg) for seg in r.lines.tolist()), r.lines


def test_errors_name_the_problem(mlsd512, mlsd_dir, tmp_path):
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(tplsd.ImageError, match="corrupt.png"):
        mlsd512(bad)
    with pytest.raises(tplsd.TplsdIOError, match="missing.png"):
        mlsd512(tmp_path / "missing.png")
    with pytest.raises(tplsd.ShapeError, match=r"\[4, 5, 6, 7\]"):
        mlsd512(np.zeros((4, 5, 6, 7), np.uint8))
    with pytest.raises(tplsd.ShapeError, match="at least one pixel"):
        mlsd512(np.zeros((0, 5), np.uint8))
    with pytest.raises(tplsd.InvalidValueError, match="int32"):
        mlsd512(np.zeros((5, 5), np.int32))
    with pytest.raises(tplsd.ModelError, match="tplsd_spec"):
        tplsd.Detector(mlsd_dir / "mlsd_tiny_512_maps.onnx")
    with pytest.raises(tplsd.TplsdIOError, match="nope.onnx"):
        tplsd.Detector(tmp_path / "nope.onnx", spec="mlsd")
    with pytest.raises(tplsd.InvalidValueError, match="provider"):
        tplsd.Detector(mlsd_dir / "mlsd_tiny_512_maps.onnx", spec="mlsd", provider="tpu")
    with pytest.raises(tplsd.RuntimeLoadError, match="CUDA|cuda"):
        tplsd.Detector(mlsd_dir / "mlsd_tiny_512_maps.onnx", spec="mlsd", provider="cuda")
    (tmp_path / "spec.json").write_text('{"family": "x"}')
    with pytest.raises(tplsd.FormatError, match="spec.json"):
        tplsd.Detector(mlsd_dir / "mlsd_tiny_512_maps.onnx", spec=str(tmp_path / "spec.json"))


def test_model_from_bytes(mlsd_dir, wireframe):
    det = tplsd.Detector((mlsd_dir / "mlsd_tiny_320_maps.onnx").read_bytes(), spec="mlsd")
    assert det.input_size == (320, 320)
    assert len(det(images(wireframe)[0])) > 10


def test_two_threads_detect_concurrently(mlsd_dir, wireframe):
    """Two detectors in two threads: both run, and Python keeps running meanwhile (GIL released)."""
    dets = [tplsd.Detector(mlsd_dir / "mlsd_tiny_512_maps.onnx", spec="mlsd", threads=1) for _ in range(2)]
    paths = images(wireframe)[:4]
    results = {}

    def work(i):
        results[i] = [len(dets[i](p)) for p in paths]

    ts = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in ts:
        t.start()
    ticks = 0
    while any(t.is_alive() for t in ts):
        ticks += 1
    assert results[0] == results[1] and all(n > 0 for n in results[0])
    assert ticks > 10_000, ticks


def test_cli_detect_reports_bad_images_and_keeps_going(mlsd_dir, wireframe, tmp_path, capsys):
    src = tmp_path / "imgs"
    src.mkdir()
    for p in images(wireframe)[:2]:
        (src / p.name).write_bytes(p.read_bytes())
    (src / "broken.jpg").write_bytes(b"not a jpeg")
    out, draw = tmp_path / "pred.json", tmp_path / "overlays"
    rc = cli(["detect", str(src), "--model", str(mlsd_dir / "mlsd_tiny_512_maps.onnx"), "--spec", "mlsd",
              "--json", str(out), "--draw", str(draw)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "broken.jpg" in err
    records = json.loads(out.read_text())
    assert [r["filename"] for r in records] == [p.name for p in images(wireframe)[:2]]
    assert all(len(r["lines"]) == len(r["scores"]) > 10 for r in records)
    assert sorted(f.name for f in draw.iterdir()) == sorted(p.stem + ".png" for p in images(wireframe)[:2])
    rc = cli(["detect", str(src / images(wireframe)[0].name), "--model", str(mlsd_dir / "mlsd_tiny_512_maps.onnx"),
              "--spec", "mlsd", "--dedupe", "-1"])
    assert rc == 2 and "dedupe must be finite and >= 0" in capsys.readouterr().err
    rc = cli(["detect", str(src / images(wireframe)[0].name), "--model", str(mlsd_dir / "mlsd_tiny_512_maps.onnx"),
              "--spec", "mlsd", "--snap-px", "2"])
    assert rc == 2 and "refine.snap_px = 2 needs a line map" in capsys.readouterr().err
    rc = cli(["detect", str(src / images(wireframe)[0].name), "--model", str(mlsd_dir / "mlsd_tiny_512_maps.onnx"),
              "--spec", "mlsd", "--merge-px", "1.5", "--merge-weight", "-0.5"])
    assert rc == 2 and "refine.merge_weight must be in [0, 1], got -0.5" in capsys.readouterr().err


def test_without_a_packaged_model_the_error_says_what_to_do(tmp_path, capsys, wireframe, monkeypatch):
    """A build without models/default.onnx (a source checkout without it, say)."""
    import tplsd.detector

    monkeypatch.setattr(tplsd.detector, "default_model_path", lambda: None)
    assert cli(["detect", str(images(wireframe)[0])]) == 2
    assert "--model" in capsys.readouterr().err
    with pytest.raises(tplsd.ModelError, match="model=PATH.onnx"):
        tplsd.detect(images(wireframe)[0])


def mlsd_own_pipeline(model_path, image, size=512, score_thr=0.1, dist_thr=20.0):
    """M-LSD's demo pipeline, written out: cv2.resize with INTER_AREA, a channel of ones, the
    `_decoded` model (its own top-200 peaks), then its threshold, length filter and scaling."""
    import cv2
    import onnxruntime as ort

    h, w = image.shape[:2]
    x = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)
    x = np.concatenate([x, np.ones((size, size, 1), np.float32)], -1)[None]
    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {sess.get_inputs()[0].name: x})))
    pts, scores, vmap = outs["Identity"][0].astype(int), outs["Identity_1"][0], outs["Identity_2"][0]
    out = []
    for (y, xx), s in zip(pts, scores):
        d = vmap[y, xx]
        if s > score_thr and np.hypot(d[0] - d[2], d[1] - d[3]) > dist_thr:
            out.append([xx + d[0], y + d[1], xx + d[2], y + d[3]])
    lines = 2 * np.array(out, np.float64).reshape(-1, 4)
    return lines * [w / size, h / size, w / size, h / size]


def test_mlsd_parity_with_its_own_pipeline(mlsd_dir, wireframe):
    """tplsd's Detector on M-LSD tiny 512 (clip=False) gives M-LSD's own segments: the resize is
    OpenCV's, bit for bit, so the whole pipeline matches (issue target: >= 99% within 0.5 px on
    average, >= 97% on every image; measured: 100% on all 49)."""
    require("cv2")
    det = tplsd.Detector(mlsd_dir / "mlsd_tiny_512_maps.onnx", spec="mlsd")
    shares = []
    for path in images(wireframe):
        rgb = np.asarray(Image.open(path).convert("RGB"))
        ref = mlsd_own_pipeline(mlsd_dir / "mlsd_tiny_512_decoded.onnx", rgb)
        got = det(path, clip=False).lines.astype(np.float64)
        assert len(ref) > 0
        hit = [len(got) > 0 and min(np.abs(got - r).max(1).min(), np.abs(got - r[[2, 3, 0, 1]]).max(1).min()) <= 0.5
               for r in ref]
        shares.append(np.mean(hit))
        assert len(got) == len(ref), path.name
    print(f"M-LSD parity: mean {np.mean(shares):.4f}, worst {np.min(shares):.4f} of segments within 0.5 px")
    assert np.mean(shares) >= 0.99 and np.min(shares) >= 0.97, shares
