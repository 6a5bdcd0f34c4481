"""8-bit convolutions for CPU speed: :func:`quantize_onnx` behind ``tplsd quantize`` and a recipe's
``[export.quantize]``. Needs onnx (the ``train`` extra) and ONNX Runtime's quantization tools, not torch."""

from __future__ import annotations

import ast
import contextlib
import io
import logging
import os
import sys
import warnings
from typing import List, Sequence

# The modules of a `mobile-mlsd` network that quantize_onnx puts in 8 bits by default: the U-Net decoder and the heads'
# 3 x 3 layers (MODEL_CARD.md, "Faster on a CPU: 8 bits"). Its encoder in 8 bits loses accuracy and takes the speed
# back in ONNX Runtime (depthwise layers); the deformable layers and the output layers stay float.
QUANTIZE_MODULES = ("decoder", "line_head.0", "root_head.1", "root_head.2", "disp_head.1", "disp_head.2")
# How quantize_onnx finds each activation's 8-bit range on the calibration images: "percentile" (the range of the
# middle 99.99% of its values, 0.005% cut at each end: ONNX Runtime's Percentile calibration, 2,048-bin histograms) or
# "minmax" (its whole range). On the default model's training and validation photos the percentile ranges lost less
# to the rounding (MODEL_CARD.md, "Faster on a CPU: 8 bits").
CALIBRATIONS = ("percentile", "minmax")
PERCENTILE = 99.99
# The metadata key of the nodes tplsd.train.export.cpu_rewrites writes in an exported file: quantize_onnx leaves them
# float.
REWRITTEN = "tplsd.cpu_rewrite"


def in_module(name: str, module: str) -> bool:
    """Whether the module named ``name`` (a state-dict style name, ``"decoder.0.conv"``) is ``module`` or inside it: the
    one rule :func:`quantize_onnx` and :func:`tplsd.train.models.fake_quantize` pick their convolutions by."""
    return name == module or name.startswith(module + ".")


def read_onnx(path: os.PathLike):
    """``onnx.load`` with one message for a missing, truncated or foreign file: ``ValueError`` naming it."""
    import onnx

    try:
        return onnx.load(os.fspath(path))
    except Exception as e:  # a missing file, protobuf decode errors
        raise ValueError(f"{os.fspath(path)}: not a readable ONNX file ({type(e).__name__}: {str(e)[:200]})") from None


def evenly_spaced(items: Sequence, count: int) -> list:
    """``count`` of ``items`` (in their order) evenly spaced: the same ones on every run."""
    if not 0 < count <= len(items):
        raise ValueError(f"cannot take {count} of {len(items)} images")
    step = len(items) / count
    return [items[int(i * step)] for i in range(count)]


def quantize_onnx(src: os.PathLike, dst: os.PathLike, modules: Sequence[str], images: Sequence[os.PathLike], *,
                  calibration: str = CALIBRATIONS[0], progress: bool = False) -> List[str]:
    """Write ``src`` (a file from :func:`tplsd.train.export.export_onnx`, the packaged default model say) to ``dst``
    with the convolutions of ``modules`` (module names of the exported network, as in its state
    dict: ``"decoder"``, ``"root_head.1"``; :data:`QUANTIZE_MODULES` for ``mobile-mlsd``) in 8-bit
    integers, the rest float; the spec stays. ONNX Runtime's static quantization, QDQ: weights per
    output channel, symmetric in 7 bits (``reduce_range``, ONNX Runtime's advice for x86 CPUs
    without VNNI, whose 8-bit multiply-add can saturate 16-bit sums with full 8-bit weights),
    activations unsigned 8 bits over their range on ``images``, preprocessed as the detector does
    (``calibration``: one of :data:`CALIBRATIONS`, the first the default). Deterministic for the same images.
    Returns the names of the quantized nodes; ``ValueError`` names a module with no convolution,
    an unknown calibration or an image that cannot be read."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)

    from ..detector import Detector

    if calibration not in CALIBRATIONS:
        raise ValueError(f"calibration {calibration!r}: one of {', '.join(CALIBRATIONS)}")
    src, dst = os.fspath(src), os.fspath(dst)
    model = read_onnx(src)
    nodes, found = [], set()
    for node in model.graph.node:
        meta = {p.key: p.value for p in node.metadata_props}
        scopes = ast.literal_eval(meta.get("pkg.torch.onnx.name_scopes", "[]"))
        if node.op_type != "Conv" or REWRITTEN in meta:  # the convolutions export.cpu_rewrites wrote stay float
            continue
        for m in modules:  # scopes run "model", "model.<module>", ... (the export wraps the network as "model")
            if any(in_module(s, f"model.{m}") for s in scopes):
                nodes.append(node.name)
                found.add(m)
    if missing := [m for m in modules if m not in found]:
        raise ValueError(f"{src}: no convolution in module(s) {', '.join(map(repr, missing))}")
    if not images:
        raise ValueError("quantize_onnx needs calibration images")
    from tqdm import tqdm

    from .. import TplsdError

    det = Detector(src)
    bar = tqdm(total=len(images), desc="calibrate", unit="img", disable=not progress, file=sys.stderr)

    class Inputs(CalibrationDataReader):
        def __init__(self):
            self.left = iter(images)

        def get_next(self):
            p = next(self.left, None)
            if p is None:
                return None
            try:
                x = det.preprocess(p)
            except (TplsdError, OSError) as e:
                raise ValueError(f"calibration image {p}: {e}") from None
            bar.update()
            return {det.spec["input_name"]: x}

    percentile = calibration == "percentile"
    method = CalibrationMethod.Percentile if percentile else CalibrationMethod.MinMax
    logging.disable(logging.WARNING)  # its advice to run its own model pre-processing first, on the root logger
    try:
        # ONNX Runtime prints its histogram settings to stdout, which stays the caller's.
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            quantize_static(src, dst, Inputs(), quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=["Conv"], nodes_to_quantize=nodes, calibrate_method=method,
                            extra_options={"CalibPercentile": PERCENTILE} if percentile else {})
    finally:
        logging.disable(logging.NOTSET)
        bar.close()
    # quantize_static keeps the spec but adds an "onnx.infer" entry of its own: keep exactly the float file's metadata.
    out = onnx.load(dst)
    del out.metadata_props[:]
    out.metadata_props.extend(model.metadata_props)
    onnx.save(out, dst)
    return nodes
