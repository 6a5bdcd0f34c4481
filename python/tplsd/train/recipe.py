"""A model's whole training in one file: teacher labels, training stages, export.

``tplsd train --recipe default --shared ../shared`` runs ``recipes/default.toml`` into ``--out``
(default ``runs/<recipe>``); run the same command again to resume, wherever it stopped. Steps:

1. ``[label]``: the teacher labels the photos (``tplsd label``), once, into ``OUT/labels.json``;
   a fraction of them, chosen by file name, is held out as ``OUT/labels-val.json`` (the validation
   split that picks the best checkpoint and the decoding threshold), the rest is
   ``OUT/labels-train.json``.
2. ``[[stage]]``: each stage is a ``tplsd train`` config (the tables of :data:`trainer.DEFAULTS`)
   trained into ``OUT/<name>``, resumed from ``OUT/<name>/last.pt`` when it exists; a stage whose
   checkpoint has reached its ``optim.epochs`` is done (raise them to train it on; a resume may
   change ``optim.epochs`` and ``optim.milestones``). A stage with ``init = "previous"`` (or
   ``init = "NAME"``, an earlier stage) starts from that stage's last weights and inherits its
   config: it states what differs. A stage with ``blend = {NAME = WEIGHT, ...}`` trains nothing:
   its weights are the weighted sum of those earlier stages' last weights (the weights sum to 1;
   :func:`blend_stages`), for example the mean of two runs from the same start. A stage with
   ``teacher = "NAME"`` (an earlier stage) is taught map for map by that stage's weights: they are
   exported to ``OUT/<NAME>/teacher.onnx`` (again whenever its ``last.pt`` is newer) and become the
   stage's ``[distill]`` teacher (:class:`~tplsd.train.models.OnnxTeacher`, at the export's input
   size), for example a faster network taught by the slower one it started from.
3. ``[export]``: the last stage's ``last.pt`` exported to ``OUT/model.onnx`` (or ``--export
   PATH``) with the decoding settings of ``[export.decode]`` and, with ``calibrate = true``, the
   threshold at the best sF10 on the validation split. With ``[export.quantize]`` (``modules``, the
   network's module names; ``source``, a labels file, and ``images``, its folder; ``count``) the
   float export is kept as ``OUT/model-float.onnx`` and the output has those modules' convolutions
   in 8 bits, calibrated on ``count`` of those images (``calibration``: ``"percentile"``, the
   default, or ``"minmax"``; :func:`tplsd.train.quantize.quantize_onnx`).

Strings may name ``{shared}`` (``--shared``), ``{out}``, ``{photos}`` (``label.images``),
``{labels_train}`` and ``{labels_val}``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

from . import read_toml
from .quantize import CALIBRATIONS

RECIPE_DIR = Path(__file__).parent / "recipes"


def load_recipe(name_or_path: str, **places: str) -> Dict[str, Any]:
    """A recipe (bundled name or TOML path) with its ``{place}`` strings filled from ``places``."""
    path, recipe = read_toml(name_or_path, RECIPE_DIR, "recipe")
    unknown = sorted(set(recipe) - {"label", "stage", "export"})
    if unknown or not recipe.get("stage"):
        raise ValueError(f"{path}: a recipe has [label], [[stage]] (at least one) and [export]"
                         + (f"; unknown table {unknown[0]!r}" if unknown else ""))
    quant = recipe.get("export", {}).get("quantize")  # checked now, not after the training
    if quant is not None:
        if unknown := sorted(set(quant) - {"modules", "source", "images", "count", "calibration"}):
            raise ValueError(f"{path}: [export.quantize]: unknown setting {unknown[0]!r}; known: modules, source, "
                             "images, count, calibration")
        if quant.get("calibration", CALIBRATIONS[0]) not in CALIBRATIONS:
            raise ValueError(f"{path}: [export.quantize] calibration {quant['calibration']!r}: one of "
                             + ", ".join(CALIBRATIONS))
        if missing := sorted({"modules", "source", "images"} - set(quant)):
            raise ValueError(f"{path}: [export.quantize] needs {missing[0]!r}")
    if "images" in recipe.get("label", {}):
        places.setdefault("photos", str(recipe["label"]["images"]).format(**places))
    return _fill(recipe, places, str(path))


def _fill(node, places: Dict[str, str], where: str):
    if isinstance(node, dict):
        return {k: _fill(v, places, where) for k, v in node.items()}
    if isinstance(node, list):
        return [_fill(v, places, where) for v in node]
    if isinstance(node, str):
        try:
            return node.format(**places)
        except KeyError as e:
            raise ValueError(f"{where}: unknown place {e.args[0]!r} in {node!r}; known: {', '.join(places)}") from None
    return node


def split_by_name(records: List[Dict[str, Any]], val_fraction: float):
    """(train, val): a record is held out when the hash of its file name falls below
    ``val_fraction``, so the split depends on the files alone, not on their order or number."""
    def held(r):
        h = int.from_bytes(hashlib.sha1(r["filename"].encode()).digest()[:8], "big") / 2.0 ** 64
        return h < val_fraction

    return [r for r in records if not held(r)], [r for r in records if held(r)]


def run_label(recipe: Dict[str, Any], out: Path, progress: bool = True) -> None:
    """Step 1: labels.json, labels-train.json and labels-val.json in ``out``, unless already there."""
    lab = recipe["label"]
    train_path, val_path = out / "labels-train.json", out / "labels-val.json"
    if train_path.exists() and val_path.exists():
        return
    from ..cli import _expand
    from ..detector import Detector, label_images

    all_path = out / "labels.json"
    if all_path.exists():  # labelled before (or by `tplsd label` with the same settings): split only
        records = json.loads(all_path.read_text())
    else:
        images = _expand([lab["images"]], recursive=True)
        if not images:
            raise ValueError(f"label.images = {lab['images']!r}: no images found")
        det = Detector(lab["model"], lab.get("spec"), threads=int(lab.get("threads", 0)),
                       threshold=float(lab["threshold"]), min_length=float(lab["min_length"]))
        records, failed = label_images(det, images, lab["images"], progress=progress)
        if failed:
            print(f"tplsd train --recipe: {len(failed)} unreadable images skipped: "
                  + ", ".join(map(str, failed[:10])), file=sys.stderr)
    train, val = split_by_name(records, float(lab["val_fraction"]))
    for path, recs in ((all_path, records), (train_path, train), (val_path, val)):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(recs))
        os.replace(tmp, path)
    print(f"labelled {len(records)} images: {len(train)} for training, {len(val)} for validation", file=sys.stderr)


def stage_config(recipe: Dict[str, Any], k: int, out: Path) -> Dict[str, Any]:
    """The full training config of stage ``k``: the defaults and its ``config``; for a stage with
    ``init = "previous"`` (or an earlier stage's name), that stage's full config and its ``config``
    on top, so that it states only what differs (a ``data.mix`` list is replaced whole). Such a
    stage starts from that stage's weights, so what ``model.encoder_init`` loaded is not loaded
    again. A blend stage has its first part's config."""
    from .trainer import DEFAULTS, _merge

    st = recipe["stage"][k]
    unknown = sorted(set(st) - {"name", "init", "config", "blend", "teacher"})
    if unknown or "name" not in st:
        raise ValueError(f"recipe stage {st.get('name', k + 1)!r}: a stage has a name, an optional init, "
                         f"teacher and config, or a blend" + (f"; unknown key {unknown[0]!r}" if unknown else ""))
    if "blend" in st:
        parts = _blend_parts(recipe, k)
        return stage_config(recipe, parts[0][0], out)  # the model (and export settings) of its first part
    if "init" in st:
        j = _earlier(recipe, k, st["init"], "init")
        cfg = stage_config(recipe, j, out)
        cfg["model"].update(init=str(out / recipe["stage"][j]["name"] / "last.pt"), encoder_init="",
                            freeze_encoder_bn=False)  # the checkpoint lists the batch norms kept frozen
    else:
        cfg = copy.deepcopy(DEFAULTS)
    _merge(cfg, st.get("config", {}), f"recipe stage {st['name']!r}")
    if "teacher" in st:
        if "teacher" in st.get("config", {}).get("distill", {}):
            raise ValueError(f"recipe stage {st['name']!r}: teacher = {st['teacher']!r} and distill.teacher both "
                             "name its teacher; keep one")
        cfg["distill"].update(teacher=str(teacher_path(recipe, k, out)), spec="", root_output="", scale=1.0)
    return cfg


def teacher_path(recipe: Dict[str, Any], k: int, out: Path) -> Path:
    """Where stage ``k``'s ``teacher`` (an earlier stage) is exported: ``OUT/<NAME>/teacher.onnx``."""
    j = _earlier(recipe, k, recipe["stage"][k]["teacher"], "teacher")
    return out / recipe["stage"][j]["name"] / "teacher.onnx"


def export_teacher(recipe: Dict[str, Any], k: int, out: Path) -> Path:
    """Stage ``k``'s teacher: its stage's ``last.pt`` exported to :func:`teacher_path` with its own
    decoding, unless that file is already newer than the checkpoint. Returns the path."""
    from .export import export_onnx
    from .trainer import load_checkpoint

    path = teacher_path(recipe, k, out)
    last = path.parent / "last.pt"
    if not last.exists():
        raise ValueError(f"recipe stage {recipe['stage'][k]['name']!r}: its teacher's weights {last} are missing")
    if not path.exists() or path.stat().st_mtime < last.stat().st_mtime:
        model, _ = load_checkpoint(last)
        tmp = path.with_suffix(".tmp.onnx")
        export_onnx(model, tmp)
        os.replace(tmp, path)  # never a half-written teacher
    return path


def _earlier(recipe: Dict[str, Any], k: int, name: Any, key: str) -> int:
    """The index of the stage before stage ``k`` that ``name`` ("previous" or a stage name) means."""
    stages = recipe["stage"]
    if name == "previous":
        if k == 0:
            raise ValueError("the first recipe stage has no previous stage to start from")
        return k - 1
    names = [s.get("name") for s in stages[:k]]
    if name not in names:
        raise ValueError(f"recipe stage {stages[k]['name']!r}: {key} = {name!r}; expected \"previous\" or the "
                         f"name of an earlier stage ({', '.join(map(repr, names)) or 'none'}); set model.init "
                         "in its config to start from a file")
    return names.index(name)


def _blend_parts(recipe: Dict[str, Any], k: int):
    """[(stage index, weight)] of blend stage ``k``, checked: earlier stages, weights summing to 1."""
    st = recipe["stage"][k]
    blend = st["blend"]
    if set(st) - {"name", "blend"}:
        raise ValueError(f"recipe stage {st['name']!r}: a blend stage has a name and a blend only")
    if not isinstance(blend, dict) or len(blend) < 2:
        raise ValueError(f"recipe stage {st['name']!r}: blend = {blend!r}; expected {{STAGE = WEIGHT, ...}} "
                         "naming two or more earlier stages")
    parts = []
    for name, w in blend.items():
        if isinstance(w, bool) or not isinstance(w, (int, float)):
            raise ValueError(f"recipe stage {st['name']!r}: blend.{name} = {w!r}; expected a number")
        parts.append((_earlier(recipe, k, name, "blend"), float(w)))
    if abs(sum(w for _, w in parts) - 1.0) > 1e-6:
        raise ValueError(f"recipe stage {st['name']!r}: the blend weights sum to {sum(w for _, w in parts):g}, not 1")
    return parts


def blend_stages(recipe: Dict[str, Any], k: int, out: Path) -> Path:
    """Blend stage ``k``: ``OUT/<name>/last.pt`` holding ``sum(weight * weights of stage)`` over its
    parts' ``last.pt``, a finished checkpoint with the first part's config. Blending runs from the
    same start (a model soup) keeps much of each run's gain; the parts must share their network and
    their frozen batch norms. Returns the path (rewritten only when a part's checkpoint changed)."""
    import torch

    from .trainer import _save, read_checkpoint

    st = recipe["stage"][k]
    parts = _blend_parts(recipe, k)
    paths = [out / recipe["stage"][j]["name"] / "last.pt" for j, _ in parts]
    ckpts = [read_checkpoint(p) for p in paths]
    made_from = {str(p): [w, c.get("step", 0)] for p, (_, w), c in zip(paths, parts, ckpts)}
    last = out / st["name"] / "last.pt"
    if last.exists() and read_checkpoint(last).get("blend") == made_from:
        return last
    first = ckpts[0]
    for p, c in zip(paths[1:], ckpts[1:]):
        if c["model"].keys() != first["model"].keys() or any(
                c["model"][n].shape != v.shape for n, v in first["model"].items()):
            raise ValueError(f"recipe stage {st['name']!r}: {p} and {paths[0]} are not the same network")
        if sorted(c.get("frozen_bn", [])) != sorted(first.get("frozen_bn", [])):
            raise ValueError(f"recipe stage {st['name']!r}: {p} and {paths[0]} froze different batch norms")
    model = {}
    for n, v in first["model"].items():
        if v.is_floating_point():  # in float64, so that a blend with a weight 1 gives its part back exactly
            total = v.new_zeros(v.shape, dtype=torch.float64)
            for (_, w), c in zip(parts, ckpts):
                total += w * c["model"][n].double()
            model[n] = total.to(v.dtype)
        else:  # batch-norm step counters
            model[n] = v
    last.parent.mkdir(parents=True, exist_ok=True)
    _save(last, {"config": first["config"], "model": model, "epoch": first["epoch"], "batch": 0,
                 "step": first.get("step", 0), "frozen_bn": first.get("frozen_bn", []), "blend": made_from})
    return last


def run(name_or_path: str, shared: str, out: Optional[str] = None, export: Optional[str] = None,
        overrides=(), progress: bool = True) -> Optional[Path]:
    """Run (or resume) a recipe; returns the exported ONNX file, or None when a stage stopped early
    (``run.max_steps``): the same call resumes it."""
    from .trainer import _merge, load_config, train

    out_dir = Path(out or f"runs/{Path(name_or_path).stem}")
    out_dir.mkdir(parents=True, exist_ok=True)
    places = {"shared": shared, "out": str(out_dir), "labels_train": str(out_dir / "labels-train.json"),
              "labels_val": str(out_dir / "labels-val.json")}
    recipe = load_recipe(name_or_path, **places)
    if "label" in recipe:
        run_label(recipe, out_dir, progress)
    extra = load_config(None, overrides)  # --set: applies to every stage (run.*, say)
    for k, st in enumerate(recipe["stage"]):
        if "blend" in st:
            blend_stages(recipe, k, out_dir)
            (out_dir / st["name"] / "done").write_text("")
            continue
        cfg = stage_config(recipe, k, out_dir)
        for item in overrides:
            section, _, key = item.partition("=")[0].partition(".")
            _merge(cfg, {section: {key: extra[section][key]}}, f"--set {item}")
        stage_dir = out_dir / st["name"]
        last = stage_dir / "last.pt"
        if last.exists() and _finished(last, cfg):  # raise the stage's optim.epochs to train it on
            continue
        print(f"recipe stage {k + 1}/{len(recipe['stage'])}: {st['name']}", file=sys.stderr)
        if "teacher" in st:
            export_teacher(recipe, k, out_dir)
        train(cfg, stage_dir, last if last.exists() else None, progress=progress)
        if not _finished(last, cfg):
            print(f"stage {st['name']!r} stopped early (run.max_steps); run the same command to resume",
                  file=sys.stderr)
            return None
        (stage_dir / "done").write_text("")
    return run_export(recipe, out_dir, export)


def _finished(last: Path, cfg: Dict[str, Any]) -> bool:
    from .trainer import read_checkpoint

    ckpt = read_checkpoint(last)
    return ckpt["epoch"] >= int(cfg["optim"]["epochs"]) and ckpt["batch"] == 0


def run_export(recipe: Dict[str, Any], out_dir: Path, export: Optional[str] = None) -> Path:
    """Step 3: the last stage's weights as an ONNX model with the recipe's decoding."""
    from .export import export_onnx
    from .quantize import quantize_onnx
    from ..codec import _over
    from .trainer import calibrate_threshold, load_checkpoint

    ex = recipe.get("export", {})
    model, cfg = load_checkpoint(out_dir / recipe["stage"][-1]["name"] / "last.pt")
    decode = dict(ex.get("decode", {}))
    cfg["decode"] = _over(cfg["decode"], {k: v for k, v in decode.items() if k in cfg["decode"]})
    if ex.get("calibrate"):
        decode["threshold"] = calibrate_threshold(model, cfg)
        print(f"calibrated threshold {decode['threshold']:.4f} (best sF10 on the validation split)", file=sys.stderr)
    if ex.get("input_size"):
        model.cfg.input_size = int(ex["input_size"])
    path = Path(export or ex.get("output") or out_dir / "model.onnx")
    quant = ex.get("quantize")
    float_path = out_dir / "model-float.onnx" if quant else path
    spec = export_onnx(model, float_path, family=ex.get("family"), decode=decode)
    record: Dict[str, Any] = {"output": str(path), "spec": spec}
    if quant:
        images = calibration_images(quant)
        calibration = quant.get("calibration", CALIBRATIONS[0])
        nodes = quantize_onnx(float_path, path, list(quant["modules"]), images, calibration=calibration,
                              progress=True)
        record["quantized"] = {"float": str(float_path), "nodes": nodes, "calibration": [str(p) for p in images],
                               "method": calibration}
        print(f"quantized {len(nodes)} convolutions of {', '.join(quant['modules'])} to 8 bits "
              f"(calibrated on {len(images)} images)", file=sys.stderr)
    (out_dir / "export.json").write_text(json.dumps(record, indent=1))
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    return path


def calibration_images(quant: Dict[str, Any]) -> List[Path]:
    """``[export.quantize]``'s calibration images: ``count`` of the photos its labels file
    (``source``, under ``images``) names, evenly spaced in file-name order (the same every run)."""
    from .quantize import evenly_spaced

    names = sorted(r["filename"] for r in json.loads(Path(quant["source"]).read_text()))
    try:
        return [Path(quant["images"]) / n for n in evenly_spaced(names, int(quant.get("count", 32)))]
    except ValueError as e:
        raise ValueError(f"[export.quantize] count: {e} in {quant['source']}") from None
