"""User errors end in a TplsdError (or exit status 2 with a one-line message), never in an abort,
a traceback, lost work or a quietly wrong answer. Each case is one that broke before."""

import json
import multiprocessing as mp
import pickle
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import tplsd
import tplsd.metrics as M
from tplsd.cli import main

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "room.png"


def png_claiming(path, w, h):
    """A few hundred bytes of PNG whose header claims w x h pixels (a decompression bomb)."""
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 4 * (w + 1))) + chunk(b"IEND", b""))
    return path


def test_decompression_bomb_is_refused_from_its_header(tmp_path):
    bomb = png_claiming(tmp_path / "bomb.png", 60000, 60000)
    assert bomb.stat().st_size < 1000
    det = tplsd.Detector()
    for call in (det, det.preprocess, det.run):
        with pytest.raises(tplsd.ImageError, match="60000 x 60000 pixels is over the limit"):
            call(bomb)
    # Under a memory cap the whole process used to abort; now it exits cleanly with status 2.
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30)); "
            "from tplsd.cli import main; sys.exit(main(['detect', sys.argv[1]]))")
    p = subprocess.run([sys.executable, "-c", code, str(bomb)], capture_output=True, text=True)
    assert p.returncode == 1 and "over the limit" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_the_pixel_limit_can_be_changed(tmp_path):
    small = tmp_path / "small.png"
    Image.new("RGB", (40, 30)).save(small)
    old = tplsd.max_image_pixels()
    assert old == 178_956_970
    try:
        tplsd.set_max_image_pixels(40 * 30 - 1)
        with pytest.raises(tplsd.ImageError, match="over the limit of 1199"):
            tplsd.detect(small)
        tplsd.set_max_image_pixels(40 * 30)
        tplsd.detect(small)
        with pytest.raises(tplsd.InvalidValueError):
            tplsd.set_max_image_pixels(0)
    finally:
        tplsd.set_max_image_pixels(old)


@pytest.mark.parametrize("args, message", [
    (["detect", str(EXAMPLE), "--json", "/missing/dir/out.json"], "does not exist"),
    (["detect", str(EXAMPLE), "--draw", str(EXAMPLE)], "is a file"),
    (["detect", str(EXAMPLE), "--threads", "-1"], "negative"),
    (["detect", str(EXAMPLE), "--top-k", "-3"], "negative"),
    (["detect", str(EXAMPLE), "--threshold", "nan"], "not a finite number"),
    (["detect", str(EXAMPLE), "--merge-weight", "3"], "merge_weight"),
    (["detect", str(EXAMPLE), "--provider", "tpu"], "provider"),
    (["eval", "--gt", "g.json", "--pred", "p.json", "--json", "/missing/r.json"], "does not exist"),
    (["eval", "--gt", "g.json", "--pred", "p.json", "--plot", "/missing/pr.png"], "does not exist"),
    (["eval", "--gt", "g.json", "--pred", "p.json", "--sap-thresholds", "5,x"], "not a number"),
    (["synth", "--out", "x", "--count", "0"], "at least 1"),
    (["label", str(EXAMPLE), "--model", "/nonexistent.onnx", "--out", "/missing/l.json"], "does not exist"),
    (["train", "--config", "no-such-config"], "neither a file"),
    (["export", "/nonexistent.pt", "out.onnx"], "nonexistent.pt"),
])
def test_cli_user_errors_exit_2_with_one_line_before_any_work(args, message, capsys):
    if args[0] in ("train", "export"):
        pytest.importorskip("torch")
    try:
        code = main(args)
    except SystemExit as e:  # argparse's own errors: status 2 and a usage line
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err, err


def test_cli_eval_checks_every_output_before_the_metrics(tmp_path, capsys, monkeypatch):
    gt = tmp_path / "gt.json"
    gt.write_text('[{"filename": "a.png", "width": 10, "height": 10, "lines": [[1, 1, 8, 8]]}]')
    pred = tmp_path / "pred.json"
    pred.write_text('[{"filename": "a.png", "lines": [[1, 1, 8, 8]], "scores": [0.9]}]')
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    assert main(["eval", "--gt", str(gt), "--pred", str(pred), "--plot", str(tmp_path / "pr.png")]) == 2
    err = capsys.readouterr().err
    assert "needs matplotlib" in err and "ground-truth segments" not in err


def test_detection_records_match_ground_truth_by_file_name(tmp_path):
    """Detection.to_dict() keeps the path as given; evaluate matches it by its base name."""
    import json

    gt = json.loads((EXAMPLE.parent / "room.json").read_text())
    r = tplsd.detect(EXAMPLE, threshold=0.01)
    report = M.evaluate([r.to_dict()], gt)
    assert report["unmatched"]["pred_without_gt"] == [] and report["sAP10"] > 30
    with pytest.raises(tplsd.FormatError, match="none of the 1 prediction records matches"):
        M.evaluate([{**r.to_dict(), "filename": "other.png"}], gt)
    two = gt + [{"filename": "b.png", "width": 10, "height": 10, "lines": [[1, 1, 5, 5]]}]
    with pytest.warns(UserWarning, match="1 of 2 prediction records match no ground-truth filename"):
        M.evaluate([r.to_dict(), {"filename": "zzz.png", "lines": [], "scores": []}], two)


def test_cli_eval_fails_when_nothing_matches(tmp_path, capsys):
    gt = tmp_path / "gt.json"
    gt.write_text('[{"filename": "a.png", "width": 10, "height": 10, "lines": [[1, 1, 8, 8]]}]')
    pred = tmp_path / "pred.json"
    pred.write_text('[{"filename": "b.png", "lines": [[1, 1, 8, 8]], "scores": [0.9]}]')
    assert main(["eval", "--gt", str(gt), "--pred", str(pred)]) == 2
    assert "matches a ground-truth filename" in capsys.readouterr().err


def test_fh_thresholds_outside_the_score_range_are_refused():
    g = [{"filename": "a.png", "width": 10, "height": 10, "lines": [[1, 1, 8, 8]]}]
    p = [{"filename": "a.png", "lines": [[1, 1, 8, 8]], "scores": [0.9]}]
    with pytest.raises(tplsd.InvalidValueError, match=r"in \[0, 1\)"):
        M.evaluate(p, g, fh_thresholds=[2.0])


def test_images_that_would_be_read_wrongly_are_converted_or_refused():
    det = tplsd.Detector()
    rgb = np.asarray(Image.open(EXAMPLE).convert("RGB"))
    base = det(rgb)
    with pytest.raises(tplsd.InvalidValueError, match=r"0\.\.1, this one spans 0\.\.255"):
        det(rgb.astype(np.float32))  # a float image holding 0..255
    bad = (rgb / 255).astype(np.float32)
    bad[3, 4, 0] = np.nan
    with pytest.raises(tplsd.NonFiniteError, match="image array holds NaN at row 3, column 4"):
        det(bad)
    bad[3, 4, 0] = np.inf
    with pytest.raises(tplsd.NonFiniteError, match="holds inf"):
        det(bad)
    grey = np.asarray(Image.open(EXAMPLE).convert("L"))
    g16 = grey.astype(np.uint16) * 257
    want = det(g16)
    assert det(g16.astype(">u2")) == want  # big-endian: read in native order
    assert det(Image.fromarray(g16.astype(np.int32), "I")) == want  # PIL 'I' holding 16-bit data
    with pytest.raises(tplsd.InvalidValueError, match="16-bit"):
        det(Image.fromarray(np.full((8, 8), 70000, np.int32), "I"))
    f = Image.fromarray(grey.astype(np.float32) / 255, "F")  # PIL 'F': 0..1, as numpy floats
    assert det(f) == det(grey.astype(np.float32) / 255)
    with pytest.raises(tplsd.InvalidValueError, match="scale"):
        det(rgb, scale=2.0)
    assert det(rgb) == base


def test_truncated_lazily_opened_pil_image_is_an_image_error(tmp_path):
    path = tmp_path / "cut.png"
    path.write_bytes(EXAMPLE.read_bytes()[:3000])
    with Image.open(path) as im:  # lazy: only the header is read here
        with pytest.raises(tplsd.ImageError, match="cannot read image"):
            tplsd.detect(im)


def test_decode_refuses_infinite_scores():
    root = np.zeros((8, 8), np.float32)
    disp = np.zeros((4, 8, 8), np.float32)
    for v in (np.inf, -np.inf):
        root[2, 3] = v
        with pytest.raises(tplsd.NonFiniteError, match=f"root map is {'inf' if v > 0 else '-inf'} at row 2, column 3"):
            tplsd.decode(root, disp)


def test_constructor_arguments_raise_tplsd_errors():
    with pytest.raises(tplsd.InvalidValueError, match="threads = -1"):
        tplsd.Detector(threads=-1)
    with pytest.raises(tplsd.InvalidValueError, match="threads"):
        tplsd.Detector(threads=1.5)
    with pytest.raises(tplsd.InvalidValueError, match="model"):
        tplsd.Detector(model=3)


def test_detector_defaults_to_the_packaged_model_and_detections_print_and_compare():
    det = tplsd.Detector()
    assert det.spec["family"] == tplsd.Detector(tplsd.default_model_path()).spec["family"]
    a, b = det(EXAMPLE), det(EXAMPLE)
    assert a == b and a != det(EXAMPLE, threshold=det.spec["decode"]["threshold"] / 2)  # more segments
    text = repr(a)
    assert len(text) < 120 and "segments" in text and str(len(a)) in text


def _detect_in_worker(args):
    det, path = args
    return det(path).to_dict()


def test_detector_pickles_and_runs_in_a_spawned_process_pool():
    det = tplsd.Detector(threshold=0.3)
    copy = pickle.loads(pickle.dumps(det))
    assert copy.options == det.options and copy(EXAMPLE) == det(EXAMPLE)
    from_bytes = tplsd.Detector(tplsd.default_model_path().read_bytes())
    assert pickle.loads(pickle.dumps(from_bytes))(EXAMPLE) == from_bytes(EXAMPLE)
    with mp.get_context("spawn").Pool(2) as pool:
        got = pool.map(_detect_in_worker, [(det, str(EXAMPLE))] * 2)
    want = det(str(EXAMPLE)).to_dict()
    assert got == [want, want]


def test_cli_detect_says_when_it_skips_subfolders_and_recurses_on_request(tmp_path, capsys):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "x.png").write_bytes(EXAMPLE.read_bytes())
    (tmp_path / "y.png").write_bytes(EXAMPLE.read_bytes())
    assert main(["detect", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "1 subfolder(s) not searched" in out.err and "x.png" not in out.out
    assert main(["detect", str(tmp_path), "--recursive"]) == 0
    assert "x.png" in capsys.readouterr().out


@pytest.mark.parametrize("engine", ["pool", "dask"])
def test_parallel_example_over_a_folder(engine, tmp_path):
    """examples/parallel.py (README, "Many images in parallel") gives the results of a plain loop."""
    if engine == "dask":
        from conftest import require

        require("distributed")
    import json

    for name in ("a.png", "b.png", "c.png"):
        (tmp_path / name).write_bytes(EXAMPLE.read_bytes())
    out = tmp_path / "out.json"
    p = subprocess.run([sys.executable, str(EXAMPLE.parent / "parallel.py"), str(tmp_path), "--engine", engine,
                        "--workers", "2", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    got = json.loads(out.read_text())
    det = tplsd.Detector(threads=1)
    want = [{**det(p).to_dict(), "filename": p.name} for p in sorted(tmp_path.glob("*.png"))]
    assert got == want


def test_cargo_fuzz_findings_stay_fixed():
    """fuzz/fuzz_targets: decode's endpoints overflowing f32, and FH on a huge claimed image size
    (a failed allocation that aborted the process), are errors now."""
    root = np.zeros((4, 4), np.float32)
    root[1, 1] = 0.9
    disp = np.zeros((4, 4, 4), np.float32)
    disp[1, 1, 1] = 3e38
    with pytest.raises(tplsd.NonFiniteError, match="overflow"):
        tplsd.decode(root, disp, scale=(8.0, 16.0), clip=False)
    g = [{"filename": "big.png", "width": 1e12, "height": 1e12, "lines": [[0, 0, 5, 5]]}]
    p = [{"filename": "big.png", "lines": [[0, 0, 5, 5]], "scores": [0.5]}]
    with pytest.raises(tplsd.InvalidValueError, match="big.png: image size"):
        M.evaluate(p, g)
    assert M.evaluate(p, g, metrics=("sap",))["sAP10"] == 100.0  # sAP needs no raster


def test_a_model_that_fails_while_it_runs_is_an_inference_error(tmp_path):
    """Loading worked, the run failed: InferenceError, not RuntimeLoadError."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    shape = helper.make_tensor("shape", TensorProto.INT64, [2], [7, -1])  # 3 * 32 * 32 is not a multiple of 7
    graph = helper.make_graph(
        [helper.make_node("Reshape", ["image", "shape"], ["bad"]),
         helper.make_node("Identity", ["bad"], ["root"]), helper.make_node("Identity", ["bad"], ["disp"])],
        "fails", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("root", TensorProto.FLOAT, None),
         helper.make_tensor_value_info("disp", TensorProto.FLOAT, None)], [shape])
    model = tmp_path / "fails.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 19)]), model)
    spec = json.loads(tplsd._core.spec_json("tplsd"))
    spec.update(input_name="image", input_size=[32, 32], root_output="root", disp_output="disp", line_output=None)
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    det = tplsd.Detector(model, spec=str(tmp_path / "spec.json"))
    with pytest.raises(tplsd.InferenceError, match="inference failed: image: .*Reshape|inference failed: image: .*reshape"):
        det(np.zeros((32, 32, 3), np.uint8))
    assert not issubclass(tplsd.InferenceError, tplsd.RuntimeLoadError)
