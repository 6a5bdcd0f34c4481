"""ONNX export of TP-LSD models, with the model's spec in the ONNX metadata so that
``tplsd detect --model OUT.onnx`` and :class:`tplsd.Detector` need no other setting."""

from __future__ import annotations

import json
import os
import warnings
from typing import Optional

import torch

from .. import _core


class _Outputs(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, image):
        o = self.model(image)
        return o["root"], o["disp"], o["line"]


def model_spec(model, family: Optional[str] = None, decode: Optional[dict] = None) -> dict:
    """The :class:`tplsd.ModelSpec` of a TP-LSD model: TP-LSD preprocessing and decoding, its input
    size, outputs ``root``, ``disp``, ``line``."""
    spec = json.loads(_core.spec_json("tplsd"))
    s = model.cfg.input_size
    spec.update(family=family or "tplsd", input_name="image", input_size=[s, s])
    if decode:
        spec["decode"].update(decode)
    return spec


def export_onnx(model, path: os.PathLike, *, family: Optional[str] = None, decode: Optional[dict] = None,
                dynamic: bool = False) -> dict:
    """Export ``model`` (opset 19, torchvision's deformable conv as the standard ``DeformConv``
    op) to ``path`` at its input size, batch 1 (``dynamic``: any batch and input size), and store
    its spec under the metadata key ``tplsd_spec``. Returns the spec."""
    import onnx

    model = model.eval()
    s = model.cfg.input_size
    x = torch.zeros(1, 3, s, s)
    shapes = None
    if dynamic:
        d = torch.export.Dim
        shapes = {"image": {0: d("batch", max=1024), 2: d("height", min=32, max=4096), 3: d("width", min=32, max=4096)}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(_Outputs(model), (x,), os.fspath(path), opset_version=19, dynamo=True, dynamic_shapes=shapes,
                          input_names=["image"], output_names=["root", "disp", "line"], verbose=False,
                          external_data=False)  # one self-contained file, no PATH.data beside it
    spec = model_spec(model, family, decode)
    m = onnx.load(os.fspath(path))
    m.metadata_props.add(key="tplsd_spec", value=json.dumps(spec))
    onnx.save(m, os.fspath(path))
    return spec
