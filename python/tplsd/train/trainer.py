"""The training loop behind ``tplsd train``.

One process trains on the CPU or one GPU; under ``torchrun`` each process takes its share of every
batch list (DistributedDataParallel; NCCL on GPUs, gloo on CPUs). A run is described by a config
file (TOML; see ``tplsd/train/configs/``) whose values can be overridden on the command line.

The run directory gets:

- ``last.pt`` (every ``run.checkpoint_every`` steps and at each epoch end) and ``best.pt`` (best
  validation sAP10): model, optimiser, schedule, AMP scaler, position in the epoch and the config,
  so ``--resume`` continues exactly where it stopped;
- ``log.jsonl``: one JSON object per logged step and per validation;
- ``tb/``: TensorBoard scalars (when ``tensorboard`` is installed);
- ``config.toml``: the resolved config.
"""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import json
from collections import Counter
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union, cast

import numpy as np
import torch

from .. import metrics as M
from ..codec import decode_batch
from .data import Augment, EpochSampler, LineDataset, MixDataset, SynthDataset, collate
from .export import fold_batchnorms, freeze_batchnorms, load_onnx_weights
from .losses import distill_loss, tplsd_loss
from .models import (TPLSD, MlsdDecoder, MlsdTiny, OnnxTeacher, create_model, deformable_moments, factor_decoder,
                     fake_quantize, pretrained_parts, quant_ranges, reduce_deformables)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from . import CONFIG_DIR, list_configs, read_toml  # noqa: F401  (list_configs: part of this module's API)

#: Every setting and its default; a config file overrides some of them.
DEFAULTS: Dict[str, Dict[str, Any]] = {
    # init: a checkpoint or exported ONNX file to fine-tune; encoder_init: M-LSD tiny's .pth for a
    # `mobile` network's encoder (and a `mobile-mlsd` one's decoder too; REFERENCE 2b), with their
    # batch norms frozen if freeze_encoder_bn; fake_quant: module names whose convolutions train in
    # 8 bits, as tplsd quantize will run them (models.fake_quantize; the checkpoint stays float)
    "model": {"name": "tiny", "input_size": 320, "options": {}, "init": "", "encoder_init": "",
              "freeze_encoder_bn": False, "fake_quant": []},
    "data": {
        "train": "synth",  # "synth", or annotations readable by tplsd.io.load_ground_truth
        "train_images": "",  # image folder for the annotations (default: beside them)
        "synth_length": 2000,  # synthetic scenes per epoch (new scenes every epoch)
        "render_size": 0,  # synthetic render size (0: the input size)
        "synth_split_t_junctions": False,  # the generator's first ground truth (tplsd.synth.render)
        "val": "synth",  # "synth", annotations, or "" for no validation
        "val_images": "",
        "val_length": 100,  # held-out synthetic scenes (seeds from val_seed on)
        "val_seed": 1_000_000_000,
        # A mixture instead of `train`: a list of {source = "synth" or annotations, images = folder,
        # weight = sampling weight, augment = {...} overriding [augment] for that source, distill =
        # false to keep [distill]'s teacher off that source's samples, subset = N to keep N of its
        # images chosen by a hash of their names (data.hash_subset)}; mix_length samples per epoch
        "mix": [],
        "mix_length": 2000,
    },
    "augment": {"hflip": 0.5, "vflip": 0.5, "rot90": False, "rotate": 0.0, "scale": [1.0, 1.0], "min_length": 4.0,
                "photometric": 0.0, "crop": 0},
    # encoder_lr_scale: the learning rate of what encoder_init loaded, relative to lr (pretrained
    # weights learn slower)
    "optim": {"lr": 1e-3, "weight_decay": 0.0, "epochs": 400, "milestones": [150, 250, 350], "gamma": 0.1,
              "batch_size": 8, "grad_clip": 0.0, "encoder_lr_scale": 1.0},
    # direction: weight of losses.direction_loss (each segment's angle; not in the paper), 0 = off
    "loss": {"root": 50.0, "disp": 1.0, "line": 20.0, "direction": 0.0},
    # teacher: M-LSD tiny's .pth, run beside the student on the same augmented batch resized by
    # scale (models.MlsdTiny.maps), or a tri-point .onnx model with its spec (models.OnnxTeacher,
    # e.g. M-LSD large; spec "": the file's own; scale 1: it reads at its own input size;
    # root_output: a tensor of its graph to read as the root map, for files whose root output is
    # NMS'd); its root and displacement maps are soft targets for the student's, added to the loss
    # with these weights (losses.distill_loss); line > 0 also its line map (a TP-LSD .onnx teacher).
    # Needs a `mobile` network.
    "distill": {"teacher": "", "spec": "mlsd", "root_output": "", "scale": 1.0, "root": 50.0, "disp": 1.0, "line": 0.0,
                "min_score": 0.1},
    # tplsd.encode's settings; along_radius > 0 adds displacement targets near every segment;
    # score_full > 0 sets each labelled line's root peak to min(1, score / score_full), the scores
    # of `tplsd label` (a teacher's confidence; lines without scores keep peak 1)
    "targets": {"sigma": 1.0, "window": 5, "along_radius": 0.0, "along_weight": 1.0, "score_full": 0.0},
    # max_steps: stop (resumably) after N steps; keep_memory: on a CPU under Linux, glibc keeps freed
    # memory for reuse (keep_freed_memory) instead of faulting each step's large buffers in again
    "run": {"seed": 0, "workers": 2, "threads": 0, "amp": True, "log_every": 20, "checkpoint_every": 200,
            "val_every": 10, "device": "auto", "max_steps": 0, "keep_memory": True},
    # validation decoding (tplsd.DecodeOptions); dedupe > 0 (map pixels) for models trained with
    # targets.along_radius > 0; [decode.refine] (tplsd.Refine) turns, moves, grows and pulls back
    # segments along the line map's ridge and merges those lying along a better one
    "decode": {"threshold": 0.01, "alpha": 0.5, "nms_kernel": 5, "length_scale": 0.0, "dedupe": 0.0,
               "refine": {"align_px": 0.0, "snap_px": 0.0, "extend_min_line": 0.0, "trim_min_line": 0.0, "merge_px": 0.0,
                          "merge_weight": 0.2, "edge_px": 0.0, "edge_extend_px": 0.0}},
}

# [decode] settings of checkpoints written before the refinements were grouped: old name, new name
_OLD_REFINE_NAMES = {"snap": "snap_px", "extend": "extend_min_line", "trim": "trim_min_line", "merge": "merge_px",
                     "merge_weight": "merge_weight"}


def load_config(config: Optional[str] = None, overrides: Sequence[str] = ()) -> Dict[str, Any]:
    """The defaults, updated from ``config`` (a TOML path, or the name of a bundled config such
    as ``lite``), then from ``overrides`` ``["optim.epochs=2", ...]`` (values parsed as TOML)."""
    cfg = copy.deepcopy(DEFAULTS)
    if config:
        path, data = read_toml(config, CONFIG_DIR, "config")
        _merge(cfg, data, str(path))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            raise ValueError(f"override {item!r}: expected SECTION.KEY=VALUE, e.g. optim.epochs=10")
        try:
            parsed = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value  # a bare string
        section, _, name = key.partition(".")
        node: Dict[str, Any] = {section: {}}
        cur = node[section]
        parts = name.split(".")
        for p in parts[:-1]:
            cur[p] = {}
            cur = cur[p]
        cur[parts[-1]] = parsed
        _merge(cfg, node, f"override {item!r}")
    return cfg


def with_defaults(saved: Dict[str, Any]) -> Dict[str, Any]:
    """A checkpoint's config with the defaults of the settings added since it was written (and
    its [decode] refinements under their present names)."""
    saved = copy.deepcopy(saved)
    dec = saved.get("decode", {})
    for old, new in _OLD_REFINE_NAMES.items():
        if old in dec:
            dec.setdefault("refine", {})[new] = dec.pop(old)
    cfg = copy.deepcopy(DEFAULTS)
    _merge(cfg, saved, "checkpoint config")
    return cfg


def _merge(base: Dict[str, Any], new: Dict[str, Any], where: str, prefix: str = "") -> None:
    for k, v in new.items():
        if k not in base:
            raise ValueError(f"{where}: unknown setting {prefix + k!r}; known: {', '.join(sorted(base))}")
        if isinstance(base[k], dict) and k != "options":
            if not isinstance(v, dict):
                raise ValueError(f"{where}: {prefix + k!r} must be a table")
            _merge(base[k], v, where, prefix + k + ".")
        elif k == "options":
            base[k] = {**base[k], **v}
        else:
            base[k] = v


def dump_config(cfg: Dict[str, Any]) -> str:
    """TOML text of a config (the subset of TOML the configs use)."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return repr(v)
    out = []
    for section, table in cfg.items():
        out.append(f"[{section}]")
        out += [f"{k} = {value(v)}" for k, v in table.items()]
        out.append("")
    return "\n".join(out)


def build_model(cfg: Dict[str, Any]):
    return create_model(cfg["model"]["name"], input_size=int(cfg["model"]["input_size"]), **cfg["model"]["options"])


def init_weights(model: torch.nn.Module, path: os.PathLike,
                 inputs: Optional[Callable[..., Iterable[torch.Tensor]]] = None) -> List[str]:
    """Load the weights of checkpoint ``path`` (from :func:`train`), or of an ONNX file from
    ``tplsd export`` such as the packaged default model, into ``model`` to fine-tune it: a fresh
    optimiser, schedule and epoch count, unlike ``--resume``. Returns the batch norms to keep
    frozen: for an ONNX file those the exporter folded into convolutions
    (:func:`tplsd.train.export.load_onnx_weights`), for a checkpoint those it kept frozen (a run
    that itself started from an ONNX file).

    A ``model`` with ``deform_in`` (a 1x1 projection before each deformable conv) starts from a
    file without it, or with a projection of another width, by factoring each deformable layer
    (:func:`tplsd.train.models.reduce_deformables`),
    in the norm of what it reads on the batches ``inputs()`` returns (else the plain one); every
    batch norm that follows a convolution is then folded and frozen, from a checkpoint as from an
    exported file. A ``model`` with ``decoder_rank`` starts from a file without it the same way,
    by factoring the decoder's convs (:func:`tplsd.train.models.factor_decoder`) on
    ``inputs(FACTOR_IMAGES)`` (the images of that many samples; required)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"model.init = {str(path)!r}: no such checkpoint or ONNX file")
    convs = _factored_convs(model)
    # The file's weights are read only where they decide how to start (a factoring below).
    shapes = _weight_shapes(path) if convs or (isinstance(model, TPLSD) and model.cfg.deform_in) else {}
    # A factored conv's second module is its 1x1 conv (4-D weights), a full-rank one's its batch norm.
    if convs and not any(len(shapes.get(f"{c}.1.weight", ())) == 4 for c in convs):
        # The file's decoder convs are at full rank: start from its network (batch norms folded and
        # frozen, as below) and factor them (models.factor_decoder) on what they compute on `inputs`.
        if inputs is None:
            raise ValueError(f"model.init = {str(path)!r}: factoring the decoder (decoder_rank) needs input images")
        full = TPLSD(dataclasses.replace(cast(TPLSD, model).cfg, decoder_rank=[]))
        frozen = init_weights(full, path, inputs)
        if path.suffix.lower() != ".onnx":
            frozen = list(dict.fromkeys(fold_batchnorms(full) + frozen))
        before, after = factor_decoder(full, cast(TPLSD, model), inputs(FACTOR_IMAGES), FACTOR_STEPS)
        print(f"factored the decoder ({cast(TPLSD, model).cfg.decoder_rank}): mean squared error of its output "
              f"{before:.4f}, {after:.4f} after {FACTOR_STEPS} fitting steps", file=sys.stderr)
        moved = {f"{c}.1": f"{c}.2" for c in convs}  # a factored conv's batch norm comes after its 1x1 conv
        return [moved.get(n, n) for n in frozen]
    width = shapes.get("disp_head.0.0.reduce.weight", (0,))[0]  # the file's projection (0: none)
    if isinstance(model, TPLSD) and model.cfg.deform_in and shapes and width != model.cfg.deform_in:
        # The file's deformable convs read their whole input, or another projection of it: start from its
        # network, its batch norms folded and frozen as an exported file has them (so that a checkpoint and
        # its export start the same), and factor each deformable layer through a projection of this width
        # (models.reduce_deformables), in the norm of the inputs it reads on `inputs`.
        full = TPLSD(dataclasses.replace(model.cfg, deform_in=width))
        frozen = init_weights(full, path)
        if path.suffix.lower() != ".onnx":
            frozen = list(dict.fromkeys(fold_batchnorms(full) + frozen))
        reduce_deformables(full, model, deformable_moments(full, inputs()) if inputs is not None else None)
        return frozen
    if path.suffix.lower() == ".onnx":
        try:
            return load_onnx_weights(model, path)
        except ValueError as e:
            raise ValueError(f"model.init = {str(path)!r}: {e}") from None
    ckpt = read_checkpoint(path)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:  # torch lists the missing, unexpected and mis-shaped weights
        raise ValueError(f"model.init = {str(path)!r} does not fit the configured model: {str(e)[:1000]}") from None
    return list(ckpt.get("frozen_bn", []))


# Factoring the decoder (ModelConfig.decoder_rank): the images its components and fit are measured on, and the
# fitting steps (models.factor_decoder).
FACTOR_IMAGES, FACTOR_STEPS = 256, 2000


def _factored_convs(model: torch.nn.Module) -> List[str]:
    """The names of the decoder convs that ``decoder_rank`` factors in ``model`` (none for others)."""
    if not isinstance(model, TPLSD) or not any(model.cfg.decoder_rank):
        return []
    return [f"decoder.{c}" for c, r in zip(MlsdDecoder.factored, model.cfg.decoder_rank) if r]


def _first_images(data, count: int = 32, batch: int = 8) -> List[torch.Tensor]:
    """The images of the first ``count`` samples of ``data`` (the training set, augmented as in
    epoch 0), in batches: what :func:`init_weights` measures a deformable layer's inputs on when
    it factors one."""
    n = min(count, len(data))
    return [cast(torch.Tensor, collate([data[i] for i in range(k, min(k + batch, n))])["image"]) for k in range(0, n, batch)]


def _weight_shapes(path: Path) -> Dict[str, Tuple[int, ...]]:
    """The names of the weights in checkpoint or ONNX file ``path``, as the model's state dict
    names them (an exported file's ``model.`` prefix dropped), each with its shape; empty when it
    cannot be read (the loader then names the file and the error)."""
    try:
        if path.suffix.lower() == ".onnx":
            import onnx

            return {t.name[len("model."):]: tuple(t.dims) for t in onnx.load(str(path)).graph.initializer
                    if t.name.startswith("model.")}
        return {k: tuple(v.shape) for k, v in read_checkpoint(path)["model"].items()}
    except Exception:
        return {}


def _augment(cfg, overrides=None) -> Augment:
    a = {**cfg["augment"], **(overrides or {})}
    unknown = sorted(set(a) - set(DEFAULTS["augment"]))
    if unknown:
        raise ValueError(f"data.mix: unknown augment setting {unknown[0]!r}; known: {', '.join(DEFAULTS['augment'])}")
    return Augment(**{**a, "scale": tuple(a["scale"])})


def _dataset(cfg, which: str, seed: int, stride: int, spec: str = "tplsd"):
    d, size = cfg["data"], int(cfg["model"]["input_size"])
    source, t = d[which], cfg["targets"]
    render, split = int(d["render_size"]) or None, bool(d["synth_split_t_junctions"])
    if which == "train" and d["mix"]:
        sources: List[Union[SynthDataset, LineDataset]] = []
        weights: List[float] = []
        taught: List[bool] = []
        for k, m in enumerate(d["mix"]):
            if not isinstance(m, dict) or "source" not in m or \
                    set(m) - {"source", "images", "weight", "augment", "distill", "subset"}:
                raise ValueError(f"data.mix[{k}] = {m!r}: expected {{source = ..., images = ..., weight = ..., "
                                 "augment = {...}, distill = true or false, subset = N}")
            if not isinstance(m.get("distill", True), bool):
                raise ValueError(f"data.mix[{k}].distill = {m['distill']!r}: expected true or false")
            subset = m.get("subset", 0)
            if isinstance(subset, bool) or not isinstance(subset, int) or subset < 0 or \
                    (subset and m["source"] == "synth"):
                raise ValueError(f"data.mix[{k}].subset = {subset!r}: expected a number of images (0: all) "
                                 "of an annotations source")
            mix_aug = _augment(cfg, m.get("augment"))
            if m["source"] == "synth":
                sources.append(SynthDataset(int(d["mix_length"]), size, seed=seed, render_size=render, augment=mix_aug,
                                            map_stride=stride, targets=t, split_t_junctions=split, spec=spec))
            else:
                sources.append(LineDataset(m["source"], m.get("images") or None, size, augment=mix_aug, seed=seed,
                                           map_stride=stride, targets=t, spec=spec, subset=subset))
            weights.append(float(m.get("weight", 1.0)))
            taught.append(m.get("distill", True))
        return MixDataset(sources, weights, int(d["mix_length"]), seed=seed, distill=taught)
    aug: Optional[Augment] = _augment(cfg) if which == "train" else None
    if source == "synth":
        if which == "train":
            return SynthDataset(int(d["synth_length"]), size, seed=seed, render_size=render, augment=aug, map_stride=stride,
                                targets=t, split_t_junctions=split, spec=spec)
        return SynthDataset(int(d["val_length"]), size, seed=int(d["val_seed"]), fixed=True, render_size=render,
                            map_stride=stride, targets=t, split_t_junctions=split, spec=spec)
    return LineDataset(source, d[f"{which}_images"] or None, size, augment=aug, seed=seed, map_stride=stride, targets=t,
                       spec=spec)


def validate(model, dataset, device, cfg, batch_size: int = 8, progress: bool = False,
             full: bool = False) -> Dict[str, Any]:
    """sAP, LAP and FH of ``model`` on ``dataset`` through the Rust decoder and evaluator
    (``full``: the whole report, curves included)."""
    model.eval()
    size = int(cfg["model"]["input_size"])
    ev = M.Evaluator(fh_thresholds=[round(0.1 * i, 1) for i in range(1, 10)])
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, collate_fn=collate, num_workers=0)
    from tqdm.auto import tqdm

    k = 0
    with torch.no_grad():
        for batch in tqdm(loader, desc="validate", leave=False, disable=not progress):
            o = model(batch["image"].to(device))
            maps = [o[n].float().cpu().numpy() for n in ("root", "disp", "line")]
            scale = size / maps[0].shape[-1]
            # every [decode] setting is a decoder option of that name (the config accepts no others),
            # but refine.edge_px and edge_extend_px: they need the full-resolution image, which
            # validation does not have (they move segments and never change a score)
            dec = decode_batch(maps[0][:, 0], maps[1], maps[2][:, 0], spec="tplsd", scale=scale,
                               **_without_edge(cfg["decode"]))
            preds, gts = [], []
            for (lines, scores), gt in zip(dec, batch["lines"]):
                name = f"{k:06d}"
                k += 1
                preds.append({"filename": name, "lines": lines, "scores": scores})
                gts.append({"filename": name, "width": size, "height": size, "lines": gt})
            ev.update(preds, gts)
    model.train()
    r = ev.summarize()
    return r if full else {key: r[key] for key in ("sAP5", "sAP10", "sAP15", "LAP", "FH", "APH")}


def _without_edge(decode: Dict[str, Any]) -> Dict[str, Any]:
    """``[decode]`` with ``refine.edge_px`` and ``refine.edge_extend_px`` off."""
    refine = decode.get("refine")
    return {**decode, "refine": {**refine, "edge_px": 0.0, "edge_extend_px": 0.0}} if isinstance(refine, dict) \
        else decode


def calibrate_threshold(model, cfg: Dict[str, Any], progress: bool = True) -> float:
    """The score threshold at the best F-score of the sAP10 curve on the config's validation set
    (a decoding default for an exported model that does not look at any test data), decoded with
    the config's ``[decode]`` but ``refine.edge_px`` and ``edge_extend_px`` (validation has no
    full-resolution image)."""
    if not cfg["data"]["val"]:
        raise ValueError("the checkpoint's config has no validation set (data.val) to calibrate on")
    ds = _dataset(cfg, "val", int(cfg["run"]["seed"]), model.cfg.stride, model.cfg.spec)
    c = validate(model, ds, torch.device("cpu"), cfg, progress=progress, full=True)["curves"]["sAP10"]
    p, r, score = (np.asarray(c[k], np.float64) for k in ("precision", "recall", "score"))
    if len(score) == 0:
        raise ValueError("the model finds no segments on the validation set; nothing to calibrate")
    f = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    return float(score[int(np.argmax(f))])


class _Log:
    def __init__(self, out: Path, enabled: bool):
        self.file = open(out / "log.jsonl", "a") if enabled else None
        self.tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError:
                print("tplsd train: tensorboard is not installed; logging to log.jsonl only "
                      "(pip install tensorboard)", file=sys.stderr)

    def write(self, step: int, kind: str, values: Dict[str, Any]) -> None:
        if self.file is None:  # not the main process
            return
        self.file.write(json.dumps({"step": step, "kind": kind, **values}) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(f"{kind}/{k}", v, step)
            self.tb.flush()

    def close(self):
        if self.file:
            self.file.close()
        if self.tb is not None:
            self.tb.close()


def _save(path: Path, state: Dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # never a half-written checkpoint


def distill_batch(teacher, x: torch.Tensor, out: Dict[str, torch.Tensor], taught: Optional[torch.Tensor],
                  dist: Dict[str, Any]) -> Dict[str, torch.Tensor]:
    """``[distill]``'s terms for one batch (:func:`losses.distill_loss`). ``taught`` ``(B,)``: data.mix's
    ``distill`` flags of the batch's images (None: all taught). The teacher reads the taught images
    only, so the others cost no teacher time and add nothing; with none taught the terms are 0."""
    if taught is not None:
        keep = torch.nonzero(taught.to(x.device) > 0).flatten()
        if len(keep) == 0:
            zero = out["root"].sum() * 0.0
            parts = {"distill_root": zero, "distill_disp": zero, "distill": zero}
            return {**parts, "distill_line": zero} if float(dist.get("line", 0.0)) > 0 else parts
        if len(keep) < len(x):
            x, out = x[keep], {k: out[k][keep] for k in ("root", "disp", "line")}
    with torch.no_grad():
        t_maps = teacher.maps(x, float(dist["scale"]))
    return distill_loss(out, t_maps, float(dist["min_score"]), float(dist["root"]), float(dist["disp"]),
                        float(dist.get("line", 0.0)))


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory in the process for reuse, for the rest of the process:
    no ``mmap`` for large blocks (``M_MMAP_MAX = 0``) and no trimming of the heap (``M_TRIM_THRESHOLD``,
    with ``M_TOP_PAD`` 1 GiB). A CPU training step allocates and frees buffers of tens of megabytes;
    by default each comes from a fresh ``mmap`` and is faulted in page by page again every step
    (the default model's network at 352, batch 8, on 2 cores: 2.44 s per step, and 1.48 s with this;
    ``benches/bench_train.py``). The process's resident memory then stays near its peak.
    Returns False, changing nothing, where the C library is not glibc (macOS, Windows, musl)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_top_pad, m_mmap_max = -1, -2, -4  # <malloc.h>
    return all(mallopt(key, value) == 1 for key, value in
               ((m_mmap_max, 0), (m_trim_threshold, 2**31 - 1), (m_top_pad, 1 << 30)))


def train(cfg: Dict[str, Any], out: os.PathLike, resume: Optional[os.PathLike] = None,
          progress: bool = True) -> Dict[str, Any]:
    """Train as ``cfg`` says, writing to ``out``; ``resume``: a checkpoint to continue from (its
    config is used; ``cfg`` may change only ``optim.epochs``, ``optim.milestones`` and ``run``).
    Returns the last validation metrics (empty without validation)."""
    out = Path(out)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if resume is not None:
        ckpt = read_checkpoint(resume)
        saved = with_defaults(ckpt["config"])
        for key in ("epochs", "milestones"):  # a resumed run may be lengthened or rescheduled
            saved["optim"][key] = cfg["optim"][key]
        saved["run"] = cfg["run"]
        cfg = saved
    weights = [("loss", k) for k in cfg["loss"]] + [("distill", k) for k in ("root", "disp", "line")]
    for section, k in weights:  # before anything is built or written
        if not float(cfg[section][k]) >= 0:
            raise ValueError(f"{section}.{k} = {cfg[section][k]!r}: expected a weight of 0 or more")
    run = cfg["run"]
    if not isinstance(run["keep_memory"], bool):
        raise ValueError(f"run.keep_memory = {run['keep_memory']!r}: expected true or false")
    want = run["device"]
    cuda = torch.cuda.is_available() and want in ("auto", "cuda")
    if want == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("run.device = 'cuda' but no CUDA device is available")
    device = torch.device(f"cuda:{local}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    if not cuda and run["keep_memory"]:
        keep_freed_memory()
    if int(run["threads"]) > 0:
        torch.set_num_threads(int(run["threads"]))
    seed = int(run["seed"])
    torch.manual_seed(seed)
    np.random.seed(seed)
    main = rank == 0
    if main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.toml").write_text(dump_config(cfg))

    model = build_model(cfg).to(device)
    lr, enc_scale = float(cfg["optim"]["lr"]), float(cfg["optim"]["encoder_lr_scale"])
    # encoder_lr_scale: for the encoder of any network, and everything encoder_init loads into a `mobile` one
    mobile = model.cfg.arch == "mobile"
    pretrained = tuple(prefix for prefix, _, _ in pretrained_parts(model)) if mobile else ("encoder.",)
    enc = [p for n, p in model.named_parameters() if n.startswith(pretrained)]
    rest = [p for n, p in model.named_parameters() if not n.startswith(pretrained)]
    groups = [{"params": rest}] + ([{"params": enc, "lr": lr * enc_scale}] if enc_scale != 1.0 else [])
    if enc_scale == 1.0:
        groups[0]["params"] = list(model.parameters())
    opt = torch.optim.Adam(groups, lr=lr, weight_decay=float(cfg["optim"]["weight_decay"]))
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, list(cfg["optim"]["milestones"]), float(cfg["optim"]["gamma"]))
    amp = bool(run["amp"]) and cuda
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    epoch, pos, step, best = 0, 0, 0, -1.0
    train_set = _dataset(cfg, "train", seed, model.cfg.stride, model.cfg.spec)  # before init: it may read samples
    if resume is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        # A new schedule applies from here: set the rate the new milestones give at this epoch.
        sched.milestones = Counter(int(m) for m in cfg["optim"]["milestones"])
        drops = sum(1 for m in cfg["optim"]["milestones"] if int(m) <= sched.last_epoch)
        for group, base in zip(opt.param_groups, sched.base_lrs):
            group["lr"] = base * float(cfg["optim"]["gamma"]) ** drops
        scaler.load_state_dict(ckpt["scaler"])
        epoch, pos, step, best = ckpt["epoch"], ckpt["batch"], ckpt["step"], ckpt.get("best", -1.0)
        torch.set_rng_state(ckpt["torch_rng"])
        frozen = list(ckpt.get("frozen_bn", []))
    elif cfg["model"]["init"]:
        frozen = init_weights(model, cfg["model"]["init"], lambda count=32: _first_images(train_set, count))
    else:
        frozen = []
    if resume is None and cfg["model"]["encoder_init"]:
        from .models import load_mobile_encoder

        if model.cfg.arch != "mobile":
            raise ValueError(f"model.encoder_init needs a 'mobile' network, not {cfg['model']['name']!r}")
        load_mobile_encoder(model, cfg["model"]["encoder_init"])
        if cfg["model"]["freeze_encoder_bn"]:
            frozen += [n for n, m in model.named_modules()
                       if n.startswith(pretrained) and isinstance(m, torch.nn.BatchNorm2d)]
    freeze_batchnorms(model, frozen)  # folded ones from an ONNX init: their statistics are not real
    if cfg["model"]["fake_quant"]:
        fake_quantize(model, list(cfg["model"]["fake_quant"]))
        if resume is not None:  # the ranges, as they were: an exact resume
            for name, r in ckpt.get("quant_ranges", {}).items():
                model.get_submodule(name).quant_range.copy_(torch.tensor(r))
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local] if cuda else None)

    val_set = _dataset(cfg, "val", seed, model.cfg.stride, model.cfg.spec) if cfg["data"]["val"] and main else None
    bs = int(cfg["optim"]["batch_size"])
    sampler = EpochSampler(len(train_set), seed=seed, rank=rank, world=world)
    batches = len(train_set) // world // bs
    if batches == 0:
        raise ValueError(f"{len(train_set)} training images cannot fill one batch of {bs} on each of {world} process(es)")
    w, dist = cfg["loss"], cfg["distill"]
    teacher: Optional[Union[MlsdTiny, OnnxTeacher]] = None
    if dist["teacher"]:
        if model.cfg.arch != "mobile":
            raise ValueError(f"distill.teacher needs a 'mobile' network (the teacher's input and maps), "
                             f"not {cfg['model']['name']!r}")
        if str(dist["teacher"]).endswith(".onnx"):
            teacher = OnnxTeacher(dist["teacher"], str(dist["spec"]), threads=int(cfg["run"]["threads"]),
                                  root_output=str(dist["root_output"]))
            teacher.maps(torch.zeros(1, 3, 32, 32), float(dist["scale"]))  # its scale and outputs, checked now
        else:
            teacher = MlsdTiny.load(dist["teacher"]).to(device)
        if float(dist["line"]) > 0 and not getattr(teacher, "line_name", None):
            raise ValueError(f"distill.line = {dist['line']}: the teacher {dist['teacher']} has no line map "
                             f"(a TP-LSD .onnx file has one); set distill.line = 0")
    log = _Log(out, main)
    log.write(step, "start", {"world_size": world, "device": str(device),
                              "parameters": sum(p.numel() for p in model.parameters())})
    metrics: Dict[str, Any] = {}

    def state(e, b):
        return {"config": cfg, "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "scaler": scaler.state_dict(), "epoch": e, "batch": b, "step": step, "best": best,
                "torch_rng": torch.get_rng_state(), "frozen_bn": frozen, "quant_ranges": quant_ranges(model)}

    epochs = int(cfg["optim"]["epochs"])
    from tqdm.auto import tqdm

    try:
        while epoch < epochs:
            train_set.set_epoch(epoch)
            sampler.set_epoch(epoch, pos * bs)
            loader = torch.utils.data.DataLoader(train_set, batch_size=bs, sampler=sampler, collate_fn=collate, drop_last=True,
                                                 num_workers=int(run["workers"]), persistent_workers=False)
            bar = tqdm(loader, total=batches - pos, desc=f"epoch {epoch + 1}/{epochs}", disable=not (progress and main),
                       dynamic_ncols=True)
            t0, seen = time.time(), 0
            for batch in bar:
                x = batch["image"].to(device, non_blocking=True)
                tg = {k: batch[k].to(device, non_blocking=True) for k in ("root", "disp", "disp_mask", "line")}
                with torch.autocast(device.type, dtype=torch.float16, enabled=amp):
                    o = net(x)
                o = {k: v.float() for k, v in o.items()}
                parts = tplsd_loss(o, tg, w["root"], w["disp"], w["line"], w["direction"])
                if teacher is not None:
                    d = distill_batch(teacher, x, o, batch.get("distill"), dist)
                    parts = {**parts, **d, "total": parts["total"] + d["distill"]}
                losses = {k: float(v.detach()) for k, v in parts.items()}
                if not math.isfinite(losses["total"]):
                    raise FloatingPointError(f"loss is {losses['total']} at step {step}; lower optim.lr?")
                opt.zero_grad(set_to_none=True)
                scaler.scale(parts["total"]).backward()
                if float(cfg["optim"]["grad_clip"]) > 0:
                    scaler.unscale_(opt)
                    torch.nn.utils.clip_grad_norm_(model.parameters(), float(cfg["optim"]["grad_clip"]))
                scaler.step(opt)
                scaler.update()
                step, pos, seen = step + 1, pos + 1, seen + len(x) * world
                speed = seen / max(time.time() - t0, 1e-9)
                if main:
                    bar.set_postfix(loss=f"{losses['total']:.3f}", img_s=f"{speed:.1f}")
                if step % int(run["log_every"]) == 0:
                    log.write(step, "train", {**losses, "lr": opt.param_groups[0]["lr"],
                                              "images_per_s": speed, "epoch": epoch})
                if main and step % int(run["checkpoint_every"]) == 0:
                    _save(out / "last.pt", state(epoch, pos))
                if int(run["max_steps"]) and step >= int(run["max_steps"]):  # a time-boxed job: stop, resumable
                    if main:
                        _save(out / "last.pt", state(epoch, pos))
                    return metrics
            bar.close()
            epoch, pos = epoch + 1, 0
            sched.step()
            if val_set is not None and (epoch % int(run["val_every"]) == 0 or epoch == epochs):
                metrics = validate(model, val_set, device, cfg, bs, progress and main)
                log.write(step, "val", {**metrics, "epoch": epoch})
                if main:
                    print(f"epoch {epoch}: " + ", ".join(f"{k} {v:.3f}" for k, v in metrics.items()), file=sys.stderr)
                if metrics["sAP10"] > best:
                    best = metrics["sAP10"]
                    _save(out / "best.pt", state(epoch, 0))
            if main:
                _save(out / "last.pt", state(epoch, 0))
    finally:
        log.close()
        _finish(world)
    return metrics


def _finish(world: int) -> None:
    if world > 1 and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


def read_checkpoint(path: os.PathLike) -> Dict[str, Any]:
    """A checkpoint written by :func:`train`, as a dict (``model``, ``config``, ...), on the CPU;
    ``ValueError`` naming the file when it is not one."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise
    except Exception as e:  # torch.load raises unpickling, zip and runtime errors for foreign files
        raise ValueError(f"{path}: not a readable tplsd checkpoint ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise ValueError(f"{path}: not a tplsd checkpoint (no 'model' and 'config')")
    return ckpt


def load_checkpoint(path: os.PathLike):
    """The model of a checkpoint written by :func:`train`, in eval mode, and its config (with the
    defaults of settings added since the checkpoint was written)."""
    ckpt = read_checkpoint(path)
    cfg = with_defaults(ckpt["config"])
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    return model.eval(), cfg
