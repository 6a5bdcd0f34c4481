"""tplsd: line segment detection with TP-LSD tri-points.

>>> import tplsd
>>> from tplsd.synth import render
>>> result = tplsd.detect(render(3, size=320).image)   # a path, array or PIL image; the packaged model
>>> result.lines.shape[1], len(result) == len(result.scores) > 0
(4, True)
>>> result = tplsd.detect("photo.jpg", model="model.onnx")   # doctest: +SKIP
"""

from ._core import (
    FormatError,
    ImageError,
    InferenceError,
    InvalidValueError,
    ModelError,
    NonFiniteError,
    RuntimeLoadError,
    ShapeError,
    TplsdError,
    TplsdIOError,
    __version__,
    max_image_pixels,
    set_max_image_pixels,
)
from .codec import DecodeOptions, Refine, decode, decode_batch, decoder_options, encode, peaks
from .detector import Detection, Detector, default_model_path, detect

__all__ = [
    "DecodeOptions",
    "Detection",
    "Detector",
    "FormatError",
    "ImageError",
    "InferenceError",
    "InvalidValueError",
    "ModelError",
    "NonFiniteError",
    "Refine",
    "RuntimeLoadError",
    "ShapeError",
    "TplsdError",
    "TplsdIOError",
    "__version__",
    "decode",
    "decode_batch",
    "decoder_options",
    "default_model_path",
    "detect",
    "encode",
    "max_image_pixels",
    "peaks",
    "set_max_image_pixels",
]
