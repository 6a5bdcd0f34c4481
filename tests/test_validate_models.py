"""tools/validate_models.py, the script that compares models and decoder options on the synthetic
validation scenes (MODEL_CARD.md), on two scenes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import tplsd

SCRIPT = Path(__file__).resolve().parent.parent / "tools" / "validate_models.py"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def model():
    p = tplsd.default_model_path()
    if p is None:
        pytest.skip("this build has no packaged default model")
    return p


def test_validate_models_writes_every_set_and_decoding(tmp_path, model):
    r = run(model, "--count", "2", "--option", "refine.merge_px=1.5", "--option", "nms_kernel=3", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["options"] == {"refine": {"merge_px": 1.5}, "nms_kernel": 3} and isinstance(res["options"]["nms_kernel"], int)
    row = res["results"][str(model)]
    assert set(row) == {"plain spec", "plain raw", "zoomed spec", "zoomed raw"}
    for cell in row.values():
        assert 0 <= cell["sAP10"] <= 100 and 0 <= cell["LAP"] <= 100 and 0 <= cell["FH"] <= 1
    # the refinement (merge) changes the decoding: spec and raw differ somewhere
    assert any(row[f"{s} spec"] != row[f"{s} raw"] for s in ("plain", "zoomed"))
    assert str(model) in (tmp_path / "table.md").read_text() and str(model) in r.stdout


def test_raw_decoding_turns_off_every_refinement_of_the_default_models_spec(model):
    """"raw" must be TP-LSD's decoding without refinements: every setting in which the packaged
    spec differs from the tplsd preset is reset to the preset's value, but the threshold (which the
    script sets) and how the peaks are found and scored (PEAKS: alpha 0 and 3 x 3 NMS in the
    packaged spec, MODEL_CARD.md "Decoding"), which both decodings keep."""
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        from validate_models import PEAKS, RAW
    finally:
        sys.path.remove(str(SCRIPT.parent))
    spec = tplsd.Detector(model).spec["decode"]
    preset = tplsd.Detector(model, spec="tplsd").spec["decode"]
    differ = {k for k in spec if spec[k] != preset[k] and k != "threshold"}
    assert differ <= set(RAW) | set(PEAKS), differ - set(RAW) - set(PEAKS)
    assert not set(RAW) & set(PEAKS) and set(PEAKS) <= set(spec)
    assert set(RAW) == {"dedupe", "refine"}
    assert RAW["dedupe"] == preset["dedupe"]
    # every refinement off, as in the preset (merge_weight acts only with merging on)
    assert set(RAW["refine"]) == set(preset["refine"]) - {"merge_weight"}
    assert all(RAW["refine"][k] == preset["refine"][k] == 0 for k in RAW["refine"])


def test_validate_models_refuses_bad_options_and_models_up_front(tmp_path, model):
    r = run(model, "--count", "2", "--option", "trimm=0.5", "--out", tmp_path)
    assert r.returncode != 0 and "decoder option 'trimm': unknown field" in r.stderr and not (tmp_path / "results.json").exists()
    r = run(model, "--option", "refine.trim_min_line", "--out", tmp_path)
    assert r.returncode != 0 and "expected KEY=VALUE" in r.stderr
    r = run(model, "--option", "refine.trim_min_line=half", "--out", tmp_path)
    assert r.returncode != 0 and "'half' is not a number" in r.stderr
    r = run(tmp_path / "missing.onnx", "--count", "2", "--out", tmp_path)
    assert r.returncode != 0 and "missing.onnx" in r.stderr
