"""The packaged default model: present, small, used when no model is given, and at its measured
level on the example scene and on real Wireframe images, ahead of OpenCV's LSD (run beside it) and
of the previous default model."""

import json

import pytest
from pathlib import Path

from PIL import Image

import tplsd
import tplsd.metrics as M
from tplsd.cli import main

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
# no length_scale, no dedupe; of the refinements align_px 1.5 on the line map, then edge_px 0.4 and edge_extend_px 1.5
# on the image (merge_weight 0.2, unused)
DECODING = {"length_scale": 0.0, "dedupe": 0.0,
            "refine": {"align_px": 1.5, "snap_px": 0.0, "extend_min_line": 0.0, "trim_min_line": 0.0, "merge_px": 0.0,
                       "merge_weight": pytest.approx(0.2), "edge_px": pytest.approx(0.4),
                       "edge_extend_px": pytest.approx(1.5)}}
# The previous default model on the 49 images, measured in the same run as this one (MODEL_CARD.md): this model is
# ahead of it on all three (46.37 / 51.50 / 0.7645).
PREVIOUS = {"sAP10": 45.121, "LAP": 47.044, "FH": 0.75999}


def test_default_model_is_packaged_and_small():
    p = tplsd.default_model_path()
    assert p is not None and p.stat().st_size < 10_000_000
    det = tplsd.Detector(p)
    assert det.spec["family"] == "tplsd-default" and det.input_size == (352, 352)
    assert det.spec["resize"] == "area" and det.spec["color"] == "rgb"  # the `mobile` preprocessing
    d = det.spec["decode"]
    assert {k: d[k] for k in DECODING} == DECODING  # MODEL_CARD.md, "Decoding"
    assert d["alpha"] == 0.0 and d["nms_kernel"] == 3  # chosen on the validation split
    assert d["threshold"] == pytest.approx(0.909, abs=1e-3)  # the best sF10 on the validation split
    assert sorted(q.name for q in p.parent.iterdir()) == ["default.onnx"]  # self-contained, nothing stale beside it


def example_gt():
    return json.loads((EXAMPLES / "room.json").read_text())


def test_detect_without_a_model_uses_the_default():
    r = tplsd.detect(EXAMPLES / "room.png")
    assert (r.width, r.height) == (480, 360) and len(r) >= 20
    full = tplsd.detect(EXAMPLES / "room.png", threshold=0.01)
    rep = M.evaluate([{"filename": "room.png", "lines": full.lines, "scores": full.scores}], example_gt(),
                     metrics=("sap",))
    assert rep["sAP10"] > 58, rep["sAP10"]  # 61.4 when the model was made (the previous one: 63.6)


def test_cli_detect_without_model(tmp_path, capsys):
    assert main(["detect", str(EXAMPLES / "room.png"), "--json", str(tmp_path / "p.json"), "--draw", str(tmp_path)]) == 0
    rec = json.loads((tmp_path / "p.json").read_text())[0]
    assert rec["filename"] == "room.png" and len(rec["lines"]) >= 20
    with Image.open(tmp_path / "room.png") as im:
        assert im.size == (480, 360)


def test_default_model_beats_lsd_and_the_previous_default_on_real_images(shared):
    """The 49 real Wireframe images (never seen in training), run and evaluated as
    tools/compare_models.py does: the default model must beat OpenCV's LSD on sAP10, LAP and FH
    (run beside it) and the previous default model (its measured numbers) on all three, and stay near
    its own measured level (MODEL_CARD.md)."""
    import importlib.util

    import numpy as np

    from tplsd.io import load_ground_truth

    bench = Path(__file__).resolve().parent.parent / "tools" / "compare_models.py"
    spec = importlib.util.spec_from_file_location("compare_models", bench)
    cm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cm)
    gt = load_ground_truth(shared / "data" / "wireframe" / "test49.json")
    images = [np.asarray(Image.open(shared / "data" / "wireframe" / "images" / g["filename"]).convert("RGB"))
              for g in gt]
    det = tplsd.Detector(tplsd.default_model_path())
    methods = {"ours": lambda img: (lambda r: (r.lines, r.scores))(det(img, threshold=0.01)), "lsd": cm.lsd_method()}
    rep = {}
    for name, run in methods.items():
        preds = [dict(zip(("lines", "scores"), run(img)), filename=g["filename"]) for img, g in zip(images, gt)]
        r = M.evaluate(preds, gt, fh_thresholds=cm.FH_THRESHOLDS)
        rep[name] = {k: r[k] for k in ("sAP10", "LAP", "FH")}
    assert all(rep["ours"][k] > rep["lsd"][k] for k in ("sAP10", "LAP", "FH")), rep
    assert all(rep["ours"][k] > PREVIOUS[k] for k in ("sAP10", "LAP", "FH")), rep
    band = {"sAP10": 46.15, "LAP": 51.25, "FH": 0.7637}  # measured: 46.37 / 51.50 / 0.7645 (MODEL_CARD.md)
    assert all(rep["ours"][k] > band[k] for k in ("sAP10", "LAP", "FH")), rep


def test_cli_detect_refuses_inputs_whose_outputs_would_collide(tmp_path, capsys):
    """Two inputs with one overlay name or one JSON filename would lose a result: refused up front."""
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "room.png").write_bytes((EXAMPLES / "room.png").read_bytes())
    a, b, out = tmp_path / "a" / "room.png", tmp_path / "b" / "room.png", tmp_path / "out"
    assert main(["detect", str(a), str(b), "--draw", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(a) in err and str(b) in err and "'room.png'" in err and not out.exists()
    assert main(["detect", str(a), str(a), "--json", str(tmp_path / "p.json")]) == 2
    assert "given twice" in capsys.readouterr().err and not (tmp_path / "p.json").exists()
    (tmp_path / "a" / "room.jpg").write_bytes(b"")  # same stem, other name: only the overlays clash
    assert main(["detect", str(a), str(tmp_path / "a" / "room.jpg"), "--draw", str(out)]) == 2
    assert "overlay" in capsys.readouterr().err
    assert main(["detect", str(a), str(b)]) == 0  # printing only: nothing to overwrite
    assert capsys.readouterr().out.count("segments") == 2


def test_refinements_on_the_default_models_maps_equal_the_reference(shared):
    """Rust's align, snap, extend and trim against the plain reference on real maps: the packaged
    model's outputs on the example scene and on two real Wireframe images."""
    import numpy as np
    from reference import decode as ref_decode

    det = tplsd.Detector(tplsd.default_model_path())
    images = [EXAMPLES / "room.png"] + [shared / "data" / "wireframe" / "images" / n
                                        for n in sorted(p.name for p in (shared / "data" / "wireframe" / "images").iterdir())[:2]]
    for path in images:
        o = det.run(path)
        root, disp, line = o["root"][0, 0], o["disp"][0], o["line"][0, 0]
        plain, _ = tplsd.decode(root, disp, line, threshold=0.01)
        for align, snap, extend, trim in ((1.5, 0.0, 0.0, 0.0), (0.0, 3.0, 0.0, 0.0), (0.0, 3.0, 0.5, 0.0),
                                          (0.0, 3.0, 0.5, 0.5), (1.5, 3.0, 0.5, 0.5)):
            refine = tplsd.Refine(align_px=align, snap_px=snap, extend_min_line=extend, trim_min_line=trim)
            got, scores = tplsd.decode(root, disp, line, threshold=0.01, refine=refine)
            ref, ref_scores = ref_decode(root, disp, line, threshold=0.01, align_half=align, snap_reach=snap,
                                         extend_tau=extend, trim_tau=trim)
            np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0, err_msg=str(path))
            np.testing.assert_array_equal(scores, ref_scores)
            changed = np.abs(got - plain).max(1) > 1e-3
            assert changed.mean() > 0.3, (path, align, snap, extend, trim, changed.mean())


def test_edge_refinement_on_the_default_models_maps_equals_the_reference(shared):
    """Rust's refine.edge_px against the plain reference on real maps and their real images (the
    packaged model on the example scene and two Wireframe images), and the Detector passing the
    image it detects in to the decoder."""
    import numpy as np
    from PIL import Image
    from reference import decode as ref_decode

    det = tplsd.Detector(tplsd.default_model_path())
    images = [EXAMPLES / "room.png"] + [shared / "data" / "wireframe" / "images" / n
                                        for n in sorted(p.name for p in (shared / "data" / "wireframe" / "images").iterdir())[:2]]
    for path in images:
        image = np.asarray(Image.open(path).convert("RGB"))
        o = det.run(image)
        root, disp, line = o["root"][0, 0], o["disp"][0], o["line"][0, 0]
        scale = (image.shape[1] / root.shape[1], image.shape[0] / root.shape[0])
        c = image.astype(np.float32)
        gray = (c[..., 0] + c[..., 1] + c[..., 2]) / np.float32(3)
        opts = dict(threshold=0.01, alpha=0.0, nms_kernel=3, scale=scale)
        plain, _ = tplsd.decode(root, disp, line, **opts, refine={"align_px": 1.5})
        got, scores = tplsd.decode(root, disp, line, **opts, refine={"align_px": 1.5, "edge_px": 0.4}, image=image)
        ref, ref_scores = ref_decode(root, disp, line, threshold=0.01, alpha=0.0, k=3, scale=scale, align_half=1.5,
                                     edge_reach=0.4, gray=gray)
        np.testing.assert_allclose(got, ref, atol=2e-3, rtol=0, err_msg=str(path))
        np.testing.assert_array_equal(scores, ref_scores)
        assert (np.abs(got - plain).max(1) > 1e-2).mean() > 0.3, path
        # the Detector refines on the image it was given, as decode(..., image=) does
        r = det.detect(path, threshold=0.01, refine={"edge_px": 0.4})
        spec = {**det.spec["decode"], "threshold": 0.01, "scale": scale}
        same, _ = tplsd.decode(root, disp, line, **{**spec, "refine": {**spec["refine"], "edge_px": 0.4}}, image=image)
        np.testing.assert_array_equal(r.lines, same)



def test_the_default_model_quantizes_with_the_default_modules(tmp_path, capsys):
    """tplsd quantize on the packaged model with its defaults (MODEL_CARD.md, "Faster on a CPU: 8
    bits"): the 13 convolutions of the decoder and the heads' 3 x 3 layers in 8 bits, the spec
    kept, smaller, and the maps near the float model's on the example scene. Calibrated here on the
    example scene alone, for speed (its own numbers are measured with 32 training photos)."""
    import numpy as np
    from conftest import require

    require("onnx")
    out = tmp_path / "fast.onnx"
    assert main(["quantize", str(tplsd.default_model_path()), str(out), str(EXAMPLES / "room.png")]) == 0
    assert "13 convolutions of decoder, line_head.0, root_head.1, root_head.2, disp_head.1, disp_head.2" in \
        capsys.readouterr().err
    fast, ref = tplsd.Detector(out), tplsd.Detector(tplsd.default_model_path())
    assert fast.spec == ref.spec and out.stat().st_size < 0.8 * tplsd.default_model_path().stat().st_size
    a, b = fast.run(EXAMPLES / "room.png"), ref.run(EXAMPLES / "room.png")
    for k in ("root", "disp", "line"):  # 2.8 / 2.2 / 2.6 % when written (a few outliers reach 7 to 8 %)
        d = np.abs(a[k] - b[k])
        assert d.max() > 0 and np.percentile(d, 99) < 0.05 * np.abs(b[k]).max(), k
    n, m = len(fast(EXAMPLES / "room.png")), len(ref(EXAMPLES / "room.png"))
    assert abs(n - m) <= 0.1 * m, (n, m)  # 62 against 63 when written
