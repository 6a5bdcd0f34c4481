"""ONNX export of TP-LSD models, with the model's spec in the ONNX metadata so that
``tplsd detect --model OUT.onnx`` and :class:`tplsd.Detector` need no other setting."""

from __future__ import annotations

import json
import os
import warnings
from typing import List, Optional, cast

import numpy as np
import torch

from .. import _core
from ..codec import _over
from .quantize import read_onnx


class _Outputs(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, image):
        o = self.model(image)
        return o["root"], o["disp"], o["line"]


def model_spec(model, family: Optional[str] = None, decode: Optional[dict] = None) -> dict:
    """The :class:`tplsd.ModelSpec` of a TP-LSD model: the preprocessing it trains with (the
    ``tplsd`` preset, or ``mobile`` for the MobileNetV2 encoder), TP-LSD decoding, its input size,
    outputs ``root``, ``disp``, ``line``."""
    preset = model.cfg.spec
    spec = json.loads(_core.spec_json(preset))
    s = model.cfg.input_size
    spec.update(family=family or preset, input_name="image", input_size=[s, s])
    if decode:
        spec["decode"] = _over(spec["decode"], decode)  # a group (refine) given in part keeps the rest
    return spec


def export_onnx(model, path: os.PathLike, *, family: Optional[str] = None, decode: Optional[dict] = None,
                dynamic: bool = False) -> dict:
    """Export ``model`` (opset 19, torchvision's deformable conv as the standard ``DeformConv``
    op) to ``path`` at its input size, batch 1 (``dynamic``: any batch and input size), and store
    its spec under the metadata key ``tplsd_spec``; the nodes keep their module names but not the
    exporter's record of this machine's Python stack, so the bytes depend on the model alone. Returns the spec."""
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
    for node in m.graph.node:
        # The exporter records the Python stack of each node: this machine's paths and source lines, which would
        # change a file's bytes with nothing it computes. The module names (name_scopes) stay: tplsd quantize reads them.
        kept = [p for p in node.metadata_props if p.key != "pkg.torch.onnx.stack_trace"]
        del node.metadata_props[:]
        node.metadata_props.extend(kept)
    m.metadata_props.add(key="tplsd_spec", value=json.dumps(spec))
    onnx.save(m, os.fspath(path))
    return spec


def load_onnx_weights(model, path: os.PathLike) -> List[str]:
    """Load the weights of an ONNX file written by :func:`export_onnx` (the packaged default model,
    say) into ``model``, which must be the same network; ``ValueError`` naming the file and the
    weights when it is not. The exporter folds each convolution's batch norm into the convolution;
    such a batch norm comes back as the identity plus the folded bias, so the model computes what
    the file does in eval mode. Returns the names of those batch norms: their statistics are not
    the network's own, and fine-tuning should keep them frozen (:func:`tplsd.train.trainer.train` does)."""
    from onnx import numpy_helper

    path = os.fspath(path)
    graph = read_onnx(path).graph
    weights = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    _dequantize_weights(graph, weights)
    # The exporter names most weights after the parameters ("model.<param>"), but it shares one
    # initializer among equal tensors and leaves zero biases out: find those through the nodes.
    named = {}
    for node in graph.node:
        ins = list(node.input)
        if node.op_type in ("Conv", "ConvTranspose", "DeformConv") and len(ins) > 1 and ins[1].endswith(".weight"):
            b = 3 if node.op_type == "DeformConv" else 2  # DeformConv: X, W, offset, B, mask
            if len(ins) > b and ins[b] in weights:
                named[ins[1][: -len("weight")] + "bias"] = weights[ins[b]]
            elif len(ins) <= b and node.op_type != "ConvTranspose" and ins[1] in weights:  # a zero bias is left out
                named[ins[1][: -len("weight")] + "bias"] = np.zeros(weights[ins[1]].shape[0], weights[ins[1]].dtype)
        elif node.op_type == "BatchNormalization" and len(ins) == 5:
            prefix = next((x.rsplit(".", 1)[0] for x in ins[1:] if x.startswith("model.")), None)
            if prefix:
                for field, x in zip(("weight", "bias", "running_mean", "running_var"), ins[1:]):
                    if x in weights:
                        named[f"{prefix}.{field}"] = weights[x]
    named.update((k, v) for k, v in weights.items() if k.startswith("model."))
    own = model.state_dict()
    new, folded = {}, []
    mods = list(model.named_modules())
    for (conv_name, conv), (bn_name, bn) in zip(mods, mods[1:]):
        bias = named.get(f"model.{conv_name}.bias")
        if isinstance(conv, torch.nn.Conv2d) and isinstance(bn, torch.nn.BatchNorm2d) and bias is not None \
                and f"model.{bn_name}.weight" not in named:
            # Folded: the file's bias goes to the batch norm, or stays the conv's where it has one
            # (M-LSD's blocks) and the batch norm adds nothing.
            new[f"{bn_name}.weight"] = torch.ones_like(bn.weight)
            new[f"{bn_name}.bias"] = torch.from_numpy(bias.copy()) if conv.bias is None else torch.zeros_like(bn.bias)
            mean, var = cast(torch.Tensor, bn.running_mean), cast(torch.Tensor, bn.running_var)
            new[f"{bn_name}.running_mean"] = torch.zeros_like(mean)
            new[f"{bn_name}.running_var"] = torch.full_like(var, 1.0 - bn.eps)  # sqrt(var + eps) = 1
            folded.append(bn_name)
    for key, value in own.items():
        w = named.get(f"model.{key}")
        if w is not None and key not in new:
            new[key] = torch.from_numpy(w.copy())
        elif key.endswith("num_batches_tracked") and key not in new:
            new[key] = value
    missing = [k for k in own if k not in new]
    wrong = [f"{k} {tuple(new[k].shape)} (model: {tuple(v.shape)})" for k, v in own.items()
             if k in new and new[k].shape != v.shape]
    if missing or wrong:
        parts = []
        if missing:
            more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
            parts.append(f"no weights for {', '.join(missing[:8])}{more}")
        if wrong:
            parts.append("shapes differ: " + ", ".join(wrong[:8]))
        raise ValueError(f"{path} does not fit the configured model: " + "; ".join(parts))
    model.load_state_dict(new)
    return folded


def _dequantize_weights(graph, weights: dict) -> None:
    """A file from :func:`tplsd.train.quantize.quantize_onnx` keeps its quantized convolutions' weights and biases as
    integers behind ``DequantizeLinear``: put their float values back under the names the float
    export gave them, and the nodes' inputs back on those names, so that they read like the rest."""
    renamed = {}
    for node in graph.node:
        if node.op_type != "DequantizeLinear" or not all(x in weights for x in node.input):
            continue
        q, scale = weights[node.input[0]].astype(np.float64), weights[node.input[1]].astype(np.float64)
        zero = weights[node.input[2]].astype(np.float64) if len(node.input) > 2 else 0.0
        axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
        if np.ndim(scale) == 1 and q.ndim > 1:  # per channel, along axis
            shape = [1] * q.ndim
            shape[axis] = -1
            scale, zero = scale.reshape(shape), np.reshape(zero, shape) if np.ndim(zero) else zero
        out = node.output[0]
        name = out.removesuffix(_DQ_SUFFIX)
        weights[name] = ((q - zero) * scale).astype(np.float32)
        renamed[out] = name
    for node in graph.node:
        for i, x in enumerate(node.input):
            if x in renamed:
                node.input[i] = renamed[x]


# How onnxruntime.quantization names the float value of a quantized weight.
_DQ_SUFFIX = "_DequantizeLinear_Output"


@torch.no_grad()
def fold_batchnorms(model) -> List[str]:
    """Fold each batch norm that follows a convolution into it, as :func:`export_onnx`'s file has
    it and :func:`load_onnx_weights` reads it back: the convolution's filters take the batch
    norm's scale, and the batch norm becomes the identity plus the folded bias (the
    convolution's own bias where it has one). Same function in eval mode; returns the names of
    the batch norms folded, to keep frozen (their statistics are no longer the network's own)."""
    mods = list(model.named_modules())
    folded = []
    for (_, conv), (bn_name, bn) in zip(mods, mods[1:]):
        if not (isinstance(conv, torch.nn.Conv2d) and isinstance(bn, torch.nn.BatchNorm2d)):
            continue
        mean, var = cast(torch.Tensor, bn.running_mean), cast(torch.Tensor, bn.running_var)
        scale = bn.weight / torch.sqrt(var + bn.eps)
        bias = bn.bias - mean * scale + (conv.bias * scale if conv.bias is not None else 0)
        conv.weight.mul_(scale.view(-1, 1, 1, 1))
        if conv.bias is not None:
            conv.bias.copy_(bias)
            bn.bias.zero_()
        else:
            bn.bias.copy_(bias)
        bn.weight.fill_(1.0)
        mean.zero_()
        var.fill_(1.0 - bn.eps)  # sqrt(var + eps) = 1
        folded.append(bn_name)
    return folded


class _FrozenBatchNorm2d(torch.nn.BatchNorm2d):
    """A batch norm that stays in eval mode (frozen statistics); its affine parameters train."""

    def train(self, mode: bool = True):
        return super().train(False)


def freeze_batchnorms(model, names: List[str]) -> None:
    """Keep the batch norms ``names`` of ``model`` in eval mode (frozen statistics) whatever
    ``model.train()`` is called with; their affine parameters still train. The modules change class,
    not state, so state dicts, copies and pickles of the model work as before."""
    modules = dict(model.named_modules())
    for name in names:
        modules[name].__class__ = _FrozenBatchNorm2d
        modules[name].train(False)
