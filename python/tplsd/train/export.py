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
from .quantize import REWRITTEN, read_onnx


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
    cpu_rewrites(m)
    m.metadata_props.add(key="tplsd_spec", value=json.dumps(spec))
    onnx.save(m, os.fspath(path))
    return spec


def cpu_rewrites(m) -> int:
    """Rewrite, in exported graph ``m`` (an ``onnx.ModelProto``, in place), three patterns that ONNX
    Runtime's CPU provider runs slowly into the same arithmetic in a form it runs faster (up to float
    rounding); returns how many places were rewritten. The exported weights stay as they are and
    where they are: the rewritten nodes compute what they need from them through nodes that ONNX
    Runtime folds into constants when it loads the file, so :func:`load_onnx_weights` reads the
    file as before. The new nodes keep the module names of the nodes they replace and carry the
    metadata key :data:`REWRITTEN`; ``tplsd quantize`` leaves them float.

    - A convolution to one channel (the line and root heads' last 3x3 layers): ONNX Runtime's
      blocked layout pads its output to a block of channels and computes them all; as a depthwise
      convolution and a 1x1 convolution that sums the channels it costs about a third.
    - A bias-free 1x1 convolution of a channel concatenation (the projections before the deformable
      convolutions read 64 channels of features and one gated line map, 65, which the blocked layout
      cannot take): one convolution per part, summed.
    - A batch norm after a bias-free ``DeformConv``, which ONNX Runtime does not fuse: folded into
      its weights and bias. Its parameters are then read under its own names (a parameter the
      exporter shared with an equal tensor, a zero bias say, gets a copy under its name)."""
    import onnx
    from onnx import helper, numpy_helper

    g = m.graph
    inits = {t.name: t for t in g.initializer}
    shapes = {v.name: [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim]
              for v in list(onnx.shape_inference.infer_shapes(m).graph.value_info) + list(g.input) + list(g.output)}
    producer = {o: n for n in g.node for o in n.output}
    users: dict = {}
    for n in g.node:
        for i in n.input:
            users.setdefault(i, []).append(n)
    outputs = {o.name for o in g.output}

    def only_user(name, node):
        return name not in outputs and [u.name for u in users.get(name, [])] == [node.name]

    def const(name, value, dtype=np.int64):
        g.initializer.append(numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def like(old, op, ins, outs, suffix, **attrs):  # a node in ``old``'s place, with its module names, marked
        n = helper.make_node(op, ins, outs, name=f"{old.name}/{suffix}", **attrs)
        n.metadata_props.extend(old.metadata_props)
        n.metadata_props.add(key=REWRITTEN, value=suffix)
        return n

    def weight_shape(name):
        return list(inits[name].dims) if name in inits else None

    replace: dict = {}  # node name -> the nodes in its place ([] drops it)
    for n in g.node:
        if not n.name:  # (the exporter names every node; a rewrite is keyed by its name)
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        w = weight_shape(n.input[1]) if n.op_type == "Conv" and len(n.input) > 1 else None
        if w and w[0] == 1 and w[1] > 1 and max(w[2:]) > 1 and attrs.get("group", 1) == 1:
            c, taps = w[1], w[2:]
            dw, mid = f"{n.name}/depthwise_weight", f"{n.name}/depthwise"
            shape = const(f"{n.name}/depthwise_shape", [c, 1] + taps)
            ones = const(f"{n.name}/sum_weight", np.ones((1, c, 1, 1)), np.float32)
            replace[n.name] = [like(n, "Reshape", [n.input[1], shape], [dw], "reshape"),
                               like(n, "Conv", [n.input[0], dw], [mid], "depthwise", **{**attrs, "group": c}),
                               like(n, "Conv", [mid, ones] + list(n.input[2:]), list(n.output), "sum")]
            continue
        cat = producer.get(n.input[0]) if w else None
        if w and max(w[2:]) == 1 and len(n.input) == 2 and attrs.get("group", 1) == 1 and cat is not None \
                and cat.op_type == "Concat" and helper.get_attribute_value(cat.attribute[0]) == 1 \
                and only_user(n.input[0], n):
            known = [(shapes.get(x) or [None, None])[1] for x in cat.input]
            parts = [int(c) for c in known if c]
            if len(parts) != len(known) or sum(parts) != w[1]:
                continue  # a part's channel count unknown
            split = const(f"{n.name}/split_sizes", parts)
            ws = [f"{n.name}/weight_{j}" for j in range(len(parts))]
            ys = [f"{n.name}/part_{j}" for j in range(len(parts))]
            new = [like(n, "Split", [n.input[1], split], ws, "split", axis=1)]
            new += [like(n, "Conv", [x, wj], [y], f"part_{j}", **attrs) for j, (x, wj, y) in enumerate(zip(cat.input, ws, ys))]
            acc = ys[0]
            for j, y in enumerate(ys[1:], 1):
                out = n.output[0] if j == len(ys) - 1 else f"{n.name}/sum_{j}"
                new.append(like(n, "Add", [acc, y], [out], f"sum_{j}"))
                acc = out
            replace[n.name], replace[cat.name] = new, []
            continue
        d = producer.get(n.input[0]) if n.op_type == "BatchNormalization" else None
        bias = d.input[3] if d is not None and len(d.input) > 3 else ""
        if d is not None and d.op_type == "DeformConv" and only_user(n.input[0], n) and all(x in inits for x in n.input[1:]) \
                and (not bias or (bias in inits and not numpy_helper.to_array(inits[bias]).any())):  # no bias, or zeros
            # Its parameters go on under the batch norm's own names, for load_onnx_weights: the exporter shares
            # one initializer among equal tensors (a zero bias, say), which the batch norm node no longer names.
            fields = _batchnorm_names(n)
            if fields is None:
                continue
            if any(own != x and own in inits for own, x in zip(fields, n.input[1:5])):
                continue  # (a name taken by another tensor: left as it is)
            for own, x in zip(fields, n.input[1:5]):
                if own != x:
                    inits[own] = numpy_helper.from_array(numpy_helper.to_array(inits[x]), own)
                    g.initializer.append(inits[own])
            gamma, beta, mean, var = fields
            eps = const(f"{n.name}/epsilon", attrs.get("epsilon", 1e-5), np.float32)
            ax = const(f"{n.name}/scale_shape", [-1, 1, 1, 1])
            p = f"{n.name}/folded"
            new = [like(n, "Add", [var, eps], [f"{p}_var"], "var"), like(n, "Sqrt", [f"{p}_var"], [f"{p}_std"], "std"),
                   like(n, "Div", [gamma, f"{p}_std"], [f"{p}_scale"], "scale"),
                   like(n, "Reshape", [f"{p}_scale", ax], [f"{p}_scale4"], "scale4"),
                   like(n, "Mul", [d.input[1], f"{p}_scale4"], [f"{p}_weight"], "weight"),
                   like(n, "Mul", [mean, f"{p}_scale"], [f"{p}_shift"], "shift"),
                   like(n, "Sub", [beta, f"{p}_shift"], [f"{p}_bias"], "bias")]
            ins = list(d.input) + [""] * (4 - len(d.input))
            ins[1], ins[3] = f"{p}_weight", f"{p}_bias"
            folded = helper.make_node("DeformConv", ins, list(n.output), name=d.name, domain=d.domain)
            folded.attribute.extend(d.attribute)
            folded.metadata_props.extend(d.metadata_props)
            folded.metadata_props.add(key=REWRITTEN, value="folded")
            replace[d.name], replace[n.name] = new + [folded], []
    if not replace:
        return 0
    nodes = []
    for n in g.node:
        nodes.extend(replace.get(n.name, [n]))
    del g.node[:]
    g.node.extend(nodes)
    used = {i for n in g.node for i in n.input}
    kept = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(kept)
    return sum(1 for v in replace.values() if v)


def _batchnorm_names(node) -> Optional[List[str]]:
    """The state-dict names (``model.<module>.weight``, ``bias``, ``running_mean``, ``running_var``) of
    an exported BatchNormalization node's four parameters, from the first of its inputs named after
    a module: the exporter shares one initializer among equal tensors, so the others may not be.
    None when none is."""
    prefix = next((x.rsplit(".", 1)[0] for x in node.input[1:5] if x.startswith("model.")), None)
    return None if prefix is None else [f"{prefix}.{f}" for f in ("weight", "bias", "running_mean", "running_var")]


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
            own = _batchnorm_names(node)
            if own:
                for name, x in zip(own, ins[1:]):
                    if x in weights:
                        named[name] = weights[x]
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
