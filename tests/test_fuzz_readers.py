"""Hypothesis fuzz of the Python readers (L-CNN/HAWP JSON, L-CNN npz, YorkUrban .mat) and of the
image-array path: any input gives records or arrays, or a TplsdError; never another exception."""

import io
import json
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import tplsd
from tplsd import _core
from tplsd.io import load_ground_truth, load_predictions

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=8))
jsonish = st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=5), st.dictionaries(st.text(max_size=8), c,
                                                                                               max_size=5)),
                       max_leaves=30)
line = st.lists(st.one_of(st.floats(-1e3, 1e3), st.integers(-5, 700), st.text(max_size=2)), min_size=0, max_size=5)
record = st.fixed_dictionaries(
    {"filename": st.one_of(st.text(max_size=6), st.integers(0, 3)),
     "width": st.one_of(st.integers(-5, 700), st.floats(allow_nan=True), st.text(max_size=3)),
     "height": st.one_of(st.integers(-5, 700), st.floats(allow_nan=True))},
    optional={"lines": st.lists(line, max_size=4), "scores": st.lists(st.floats(allow_nan=True), max_size=4),
              "junctions": st.lists(st.lists(st.floats(-10, 10), max_size=3), max_size=4),
              "edges_positive": st.lists(st.lists(st.integers(-2, 5), max_size=3), max_size=4),
              "lines_pred": st.lists(line, max_size=3), "lines_score": st.lists(st.floats(), max_size=3)})


def _ok_or_tplsd_error(fn, *args):
    try:
        return fn(*args)
    except tplsd.TplsdError:
        return None


@SETTINGS
@given(data=st.one_of(jsonish, st.lists(record, max_size=4)), raw=st.one_of(st.none(), st.binary(max_size=64)))
def test_json_readers(tmp_path, data, raw):
    path = tmp_path / "x.json"
    if raw is not None:
        path.write_bytes(raw)
    else:
        path.write_text(json.dumps(data))
    gt = _ok_or_tplsd_error(load_ground_truth, path)
    _ok_or_tplsd_error(load_predictions, path, gt)
    if gt:
        for r in gt:
            assert set(r) >= {"filename", "width", "height", "lines"}


@SETTINGS
@given(lines=st.one_of(st.none(), st.lists(st.floats(allow_nan=True), max_size=24)),
       score=st.one_of(st.none(), st.lists(st.floats(allow_nan=True), max_size=6)),
       garbage=st.booleans(), stem=st.sampled_from(["000000", "a", "zz"]))
def test_lcnn_npz_reader(tmp_path, lines, score, garbage, stem):
    d = tmp_path / "npz"
    d.mkdir(exist_ok=True)
    for f in d.iterdir():
        f.unlink()
    f = d / f"{stem}.npz"
    if garbage:
        f.write_bytes(b"PK\x03\x04 not a zip")
    else:
        arrays = {}
        if lines is not None:
            arrays["lines"] = np.asarray(lines, np.float64)
        if score is not None:
            arrays["score"] = np.asarray(score, np.float64)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        f.write_bytes(buf.getvalue())
    gt = [{"filename": "a.png", "width": 64, "height": 48, "lines": [[1, 1, 5, 5]]}]
    _ok_or_tplsd_error(load_predictions, d, gt)


@SETTINGS
@given(shape=st.lists(st.integers(0, 5), min_size=0, max_size=3), garbage=st.booleans())
def test_yorkurban_reader(tmp_path, shape, garbage):
    from scipy.io import savemat

    d = tmp_path / "york"
    d.mkdir(exist_ok=True)
    m = d / "P1020171LinesAndVP.mat"
    if garbage:
        m.write_bytes(b"MATLAB 5.0 MAT-file" + b"\0" * 20)
    else:
        savemat(m, {"lines": np.ones(shape)})
    _ok_or_tplsd_error(load_ground_truth, d)


dtypes = st.sampled_from([np.uint8, np.uint16, np.float32, np.float64, np.float16, np.int32, np.int8, bool,
                          np.dtype(">u2"), np.dtype(">f4"), np.complex64])


@SETTINGS
@given(shape=st.lists(st.integers(0, 6), min_size=0, max_size=4), dtype=dtypes,
       fill=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-300, 70000)))
def test_array_to_image(shape, dtype, fill):
    """The array path of Detector/preprocess: a tensor, or a TplsdError naming the problem."""
    from tplsd.detector import _as_array

    with np.errstate(all="ignore"):
        try:
            a = np.full(shape, fill).astype(dtype)
        except (OverflowError, ValueError, TypeError):
            return
    try:
        x = _core.preprocess(_as_array(a), "mobile", (8, 8))
    except tplsd.TplsdError:
        return
    assert x.shape == (1, 3, 8, 8) and np.isfinite(x).all()


def test_a_zip_that_is_not_an_npz_is_a_format_error(tmp_path):
    d = tmp_path / "npz"
    d.mkdir()
    with zipfile.ZipFile(d / "a.npz", "w") as z:
        z.writestr("readme.txt", "hello")
    with pytest.raises(tplsd.FormatError, match="a.npz"):
        load_predictions(d, [{"filename": "a.png", "width": 64, "height": 48, "lines": []}])


def test_fuzz_findings_stay_fixed(tmp_path):
    """Each input the fuzz found raising a non-tplsd error, as a regression test."""
    from scipy.io import savemat  # noqa: F401  (the .mat reader needs scipy)

    bad_json = tmp_path / "latin1.json"
    bad_json.write_bytes(b"\x80")
    with pytest.raises(tplsd.FormatError, match="not UTF-8"):
        load_ground_truth(bad_json)
    ragged = tmp_path / "hawp.json"
    ragged.write_text(json.dumps([{"filename": "a", "width": 4, "height": 4, "junctions": [[1.0]],
                                   "edges_positive": [[0, 0]]}]))
    with pytest.raises(tplsd.FormatError, match="junctions must be"):
        load_ground_truth(ragged)
    d = tmp_path / "npz"
    d.mkdir()
    (d / "000000.npz").write_bytes(b"PK\x03\x04 not a zip")
    gt = [{"filename": "a.png", "width": 64, "height": 48, "lines": []}]
    with pytest.raises(tplsd.FormatError, match="BadZipFile"):
        load_predictions(d, gt)
    y = tmp_path / "york"
    y.mkdir()
    (y / "P1LinesAndVP.mat").write_bytes(b"MATLAB 5.0 MAT-file" + b"\0" * 20)
    with pytest.raises(tplsd.FormatError, match="not a YorkUrban lines file"):
        load_ground_truth(y)
    from tplsd.detector import _as_array

    with pytest.raises(tplsd.NonFiniteError):
        _core.preprocess(_as_array(np.full((2, 2), 1e39)), "mobile", (4, 4))
