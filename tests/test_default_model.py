"""The packaged default model: present, small, used when no model is given, and better than
OpenCV's LSD on real Wireframe images (the model never saw real images)."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import tplsd
import tplsd.metrics as M
from conftest import require
from tplsd.cli import main

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_default_model_is_packaged_and_small():
    p = tplsd.default_model_path()
    assert p is not None and p.stat().st_size < 10_000_000
    det = tplsd.Detector(p)
    assert det.spec["family"] == "tplsd-default" and det.input_size == (320, 320)


def example_gt():
    return json.loads((EXAMPLES / "room.json").read_text())


def test_detect_without_a_model_uses_the_default():
    r = tplsd.detect(EXAMPLES / "room.png")
    assert (r.width, r.height) == (480, 360) and len(r) >= 20
    full = tplsd.detect(EXAMPLES / "room.png", threshold=0.01)
    rep = M.evaluate([{"filename": "room.png", "lines": full.lines, "scores": full.scores}], example_gt(),
                     metrics=("sap",))
    assert rep["sAP10"] > 30, rep["sAP10"]


def test_cli_detect_without_model(tmp_path, capsys):
    assert main(["detect", str(EXAMPLES / "room.png"), "--json", str(tmp_path / "p.json"), "--draw", str(tmp_path)]) == 0
    rec = json.loads((tmp_path / "p.json").read_text())[0]
    assert rec["filename"] == "room.png" and len(rec["lines"]) >= 20
    assert Image.open(tmp_path / "room.png").size == (480, 360)


def test_default_model_beats_lsd_on_real_images(shared):
    """The issue's bar, on the 49 real Wireframe images: sAP10, LAP and FH above OpenCV's LSD
    (run at 320 as in the paper). The full comparison is benches/compare_models.py."""
    cv2 = require("cv2")
    from tplsd.io import load_ground_truth

    gt = load_ground_truth(shared / "data" / "wireframe" / "test49.json")
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_ADV)
    det = tplsd.Detector(tplsd.default_model_path())
    ours, theirs = [], []
    for g in gt:
        img = np.asarray(Image.open(shared / "data" / "wireframe" / "images" / g["filename"]).convert("RGB"))
        r = det(img, threshold=0.01)
        ours.append({"filename": g["filename"], "lines": r.lines, "scores": r.scores})
        h, w = img.shape[:2]
        lines, _, _, nfa = lsd.detect(cv2.resize(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), (320, 320),
                                                 interpolation=cv2.INTER_AREA))
        lines = (lines.reshape(-1, 4).astype(float) + 0.5) * np.array([w / 320, h / 320] * 2) - 0.5
        nfa = nfa.reshape(-1).astype(float)
        theirs.append({"filename": g["filename"], "lines": lines, "scores": nfa / (nfa + 10)})
    th = [round(0.02 * i, 2) for i in range(1, 50)]
    a, b = M.evaluate(ours, gt, fh_thresholds=th), M.evaluate(theirs, gt, fh_thresholds=th)
    for k in ("sAP10", "LAP", "FH"):
        assert a[k] > b[k], (k, a[k], b[k])
