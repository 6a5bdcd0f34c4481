"""Resizing reproduces OpenCV's ``cv2.resize`` for 8-bit images: INTER_LINEAR (``bilinear``) and
INTER_AREA (``area``: its averaging when both axes shrink, integer and fractional scales, and its
linear path when an axis grows)."""

import json

import numpy as np
import pytest

from tplsd import _core

from conftest import require

SIZES = [  # (h, w) -> (dh, dw): shrink, grow, mixed, odd, 1 px, very thin, integer scales
    ((480, 640), (320, 320)), ((480, 640), (512, 512)), ((375, 500), (512, 512)), ((375, 500), (320, 320)),
    ((480, 640), (240, 320)), ((480, 640), (480, 320)), ((512, 512), (256, 256)), ((90, 120), (30, 40)),
    ((61, 77), (20, 33)), ((37, 51), (100, 20)), ((5, 7), (13, 11)), ((1, 9), (4, 20)), ((300, 1), (17, 5)),
    ((1, 1), (3, 2)), ((2, 700), (320, 320)), ((700, 3), (64, 64)), ((9, 13), (1, 1)), ((320, 320), (320, 320)),
]


def spec_file(tmp_path, resize):
    spec = json.loads(_core.spec_json("mlsd"))
    spec.update(color="rgb", resize=resize, normalize="none")
    path = tmp_path / f"{resize}.json"
    path.write_text(json.dumps(spec))
    return str(path)


@pytest.mark.parametrize("resize", ["bilinear", "area"])
def test_resize_matches_opencv_on_random_sizes(tmp_path, resize):
    cv2 = require("cv2")
    flag = {"bilinear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA}[resize]
    spec = spec_file(tmp_path, resize)
    rng = np.random.default_rng(0)
    sizes = SIZES + [((int(rng.integers(1, 200)), int(rng.integers(1, 200))),
                      (int(rng.integers(1, 200)), int(rng.integers(1, 200)))) for _ in range(40)]
    exact = total = 0
    for (h, w), (dh, dw) in sizes:
        for img in (rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                    np.repeat(np.linspace(0, 255, w, dtype=np.uint8)[None, :, None], h, 0).repeat(3, 2)):
            want = cv2.resize(img, (dw, dh), interpolation=flag).reshape(dh, dw, 3).astype(np.float32)
            got = _core.preprocess(img, spec, (dh, dw))[0]
            d = np.abs(got - want)
            assert d.max() <= 1, ((h, w), (dh, dw), d.max())
            exact, total = exact + int((d == 0).sum()), total + d.size
    # Measured: every value equal (the test allows the 1 grey level of OpenCV's own SIMD tails).
    print(f"{resize}: {exact / total:.6f} of {total} values exact")
    assert exact / total > 0.999


def test_resize_of_grey_and_rgba_images_uses_the_colour_channels(tmp_path):
    cv2 = require("cv2")
    spec = spec_file(tmp_path, "area")
    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 256, (48, 64, 4), dtype=np.uint8)
    want = cv2.resize(np.ascontiguousarray(rgba[..., :3]), (80, 40), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(_core.preprocess(rgba, spec, (40, 80))[0], want)
    grey = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    want = cv2.resize(grey, (30, 20), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(_core.preprocess(grey, spec, (20, 30))[0], np.repeat(want[..., None], 3, 2))


def test_sixteen_bit_and_float_images_resize_with_the_same_weights(tmp_path):
    """16-bit and float images are resampled with OpenCV's positions and weights in f32, without
    its 8-bit rounding: within a grey level of the 8-bit result of the same picture."""
    spec = spec_file(tmp_path, "area")
    rng = np.random.default_rng(2)
    img8 = rng.integers(0, 256, (45, 61, 3), dtype=np.uint8)
    want = _core.preprocess(img8, spec, (64, 40))[0]
    for img in (img8.astype(np.uint16) * 257, img8.astype(np.float32) / 255):
        got = _core.preprocess(img, spec, (64, 40))[0]
        assert np.abs(got - want).max() <= 1.0


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
@pytest.mark.parametrize("color", ["rgb", "bgr", "rgb_ones"])
@pytest.mark.parametrize("normalize", ["none", "unit", {"mean_std": {"mean": [0.4, 0.5, 0.6], "std": [0.2, 0.3, 0.25]}}])
def test_the_tensor_lays_out_and_normalises_the_resized_pixels(tmp_path, layout, color, normalize):
    """Every layout, colour order and normalisation gives, value for value, what numpy computes
    in f32 from the resized RGB pixels (the spec with none of them)."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (45, 61, 3), dtype=np.uint8)
    rgb = _core.preprocess(img, spec_file(tmp_path, "area"), (20, 30))[0]  # (h, w, 3), 0..255
    spec = json.loads(_core.spec_json("mlsd"))
    spec.update(layout=layout, color=color, normalize=normalize, resize="area")
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    want = rgb[..., ::-1] if color == "bgr" else rgb
    if normalize == "unit":
        want = want / np.float32(255)
    elif isinstance(normalize, dict):
        mean, std = (np.float32(normalize["mean_std"][k]) for k in ("mean", "std"))
        want = (want / np.float32(255) - mean) / std
    if color == "rgb_ones":
        want = np.concatenate([want, np.ones((20, 30, 1), np.float32)], axis=2)
    want = want.astype(np.float32)
    got = _core.preprocess(img, str(path), (20, 30))[0]
    np.testing.assert_array_equal(got, want if layout == "nhwc" else want.transpose(2, 0, 1))


def test_strided_and_fortran_order_arrays_read_as_their_contiguous_copies(tmp_path):
    spec = spec_file(tmp_path, "area")
    rng = np.random.default_rng(4)
    for img in (rng.integers(0, 256, (50, 70, 3), dtype=np.uint8), rng.random((50, 70, 3), dtype=np.float32),
                rng.integers(0, 65536, (50, 70), dtype=np.uint16)):
        for view in (img[::2, ::-1], np.asfortranarray(img), img[5:40, 3:60]):
            np.testing.assert_array_equal(_core.preprocess(view, spec, (20, 30)),
                                          _core.preprocess(np.ascontiguousarray(view), spec, (20, 30)))
