"""Real-photo training: teacher labels (tplsd label), data mixtures, crops, and a recipe that
labels, trains in stages, resumes and exports in one command."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import tplsd
from conftest import require
from tplsd.cli import main

torch = require("torch")
onnx = require("onnx")

from tplsd.train.data import Augment, LineDataset, MixDataset, SynthDataset, hash_subset, make_sample  # noqa: E402
from tplsd.train.recipe import (blend_stages, calibration_images, load_recipe, split_by_name,  # noqa: E402
                                stage_config)


@pytest.fixture()
def photos(wireframe, tmp_path):
    """Six real photos in two folders (labelled by a teacher; their own labels are never read)."""
    d = tmp_path / "photos"
    paths = sorted((wireframe / "images").glob("*.png"))[:6]
    for i, p in enumerate(paths):
        (d / ("a" if i % 2 else "b")).mkdir(parents=True, exist_ok=True)
        shutil.copy(p, d / ("a" if i % 2 else "b") / p.name)
    return d


def test_label_is_deterministic_and_skips_unreadable_files_by_name(photos, mlsd_dir, tmp_path, capsys):
    (photos / "a" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    teacher = str(mlsd_dir / "mlsd_tiny_320_maps.onnx")
    args = [str(photos), "--model", teacher, "--spec", "mlsd", "--threshold", "0.2", "--min-length", "5"]
    assert main(["label", *args, "--out", str(tmp_path / "one.json")]) == 1  # one file unreadable
    err = capsys.readouterr().err
    assert "broken.png" in err and "skipped" in err and "label" in err  # named, and the progress bar ran
    assert main(["label", *args, "--out", str(tmp_path / "two.json")]) == 1
    one, two = (json.loads((tmp_path / f).read_text()) for f in ("one.json", "two.json"))
    assert one == two and len(one) == 6  # the six readable photos, subfolders included
    assert all(r["filename"].startswith(("a/", "b/")) for r in one)
    assert all(len(r["lines"]) > 5 and r["width"] > 0 for r in one)
    # the labels are ground truth that the trainer and the evaluator read
    ds = LineDataset(tmp_path / "one.json", photos, input_size=64, map_stride=2, spec="mobile")
    assert ds[0]["root"].shape == (32, 32)
    # each line keeps the teacher's score: the labels also read as predictions, and train soft root peaks
    assert all(len(r["scores"]) == len(r["lines"]) and all(0.2 <= v <= 1 for v in r["scores"]) for r in one)
    det = tplsd.Detector(teacher, "mlsd", threshold=0.2, min_length=5)
    first = det.detect(photos / one[0]["filename"])
    np.testing.assert_allclose(one[0]["scores"], first.scores, atol=5e-5)
    assert main(["eval", "--gt", str(tmp_path / "one.json"), "--pred", str(tmp_path / "one.json")]) == 0
    soft = LineDataset(tmp_path / "one.json", photos, input_size=64, map_stride=2, spec="mobile",
                       targets={"score_full": 1.0})
    assert soft[0]["root"].max() < ds[0]["root"].max() == 1.0
    assert main(["label", str(photos), "--model", teacher, "--out", str(tmp_path / "none" / "x.json")]) == 2


def test_split_by_name_depends_on_the_files_alone():
    recs = [{"filename": f"f{i}.jpg"} for i in range(400)]
    train, val = split_by_name(recs, 0.1)
    assert 20 < len(val) < 60 and len(train) + len(val) == 400
    again = split_by_name(list(reversed(recs[:200])), 0.1)[1]
    assert {r["filename"] for r in again} == {r["filename"] for r in val if int(r["filename"][1:-4]) < 200}


def test_crops_keep_the_inference_scale_and_clip_the_lines():
    img = np.zeros((100, 100, 3), np.uint8)
    lines = np.array([[10, 50, 90, 50]], np.float32)
    full = make_sample(img, lines, 64, 32, spec="mobile")
    crop = make_sample(img, lines, 64, 32, spec="mobile", crop=32, rng=np.random.default_rng(3))
    assert crop["image"].shape == (3, 32, 32) and crop["root"].shape == (16, 16)
    assert full["lines"][0].tolist() == pytest.approx([6.4, 32, 57.6, 32])
    for l in crop["lines"]:  # the same line, cut to the window: same slope, inside [0, 32]
        assert 0 <= min(l) and max(l) <= 32 and l[1] == pytest.approx(l[3])


def test_mixture_draws_by_weight_and_repeats_after_a_resume(tmp_path):
    a = SynthDataset(4, 48, seed=1, map_stride=2, spec="mobile", augment=Augment(photometric=0.3, crop=32))
    b = SynthDataset(4, 48, seed=9, map_stride=2, spec="mobile")
    mix = MixDataset([a, b], [3, 1], 200, seed=5)
    picks = [mix.pick(i)[0] for i in range(200)]
    assert 0.6 < picks.count(0) / 200 < 0.9
    mix.set_epoch(2)
    x = mix[7]
    again = MixDataset([a, b], [3, 1], 200, seed=5)
    again.set_epoch(2)
    np.testing.assert_array_equal(again[7]["image"], x["image"])
    with pytest.raises(ValueError, match="weights"):
        MixDataset([a], [-1], 5)
    # each sample says whether the distillation teacher teaches its source
    taught = MixDataset([a, b], [3, 1], 40, seed=5, distill=[True, False])
    assert all(taught[i]["distill"] == (1.0 if taught.pick(i)[0] == 0 else 0.0) for i in range(40))
    assert {float(mix[i]["distill"]) for i in range(10)} == {1.0}  # by default every source
    with pytest.raises(ValueError, match="distill flag"):
        MixDataset([a, b], [1, 1], 5, distill=[True])
    from tplsd.train.trainer import _dataset, load_config

    cfg = load_config(None, ["data.mix=[{ source = \"synth\", distill = \"no\" }]"])
    with pytest.raises(ValueError, match=r"data.mix\[0\].distill = 'no'"):
        _dataset(cfg, "train", 0, 2, "mobile")
    cfg = load_config(None, ["data.mix=[{ source = \"synth\", subset = 3 }]"])
    with pytest.raises(ValueError, match=r"data.mix\[0\].subset = 3: .*annotations source"):
        _dataset(cfg, "train", 0, 2, "mobile")


def test_a_subset_is_chosen_by_file_name_alone(tmp_path):
    recs = [{"filename": f"d/{i}.png", "width": 8, "height": 8, "lines": []} for i in range(50)]
    ten = hash_subset(recs, 10)
    assert len(ten) == 10 and hash_subset(list(reversed(recs)), 10) == ten  # not the records' order
    assert hash_subset(recs, 20)[:10] == ten and ten != recs[:10]  # a larger subset keeps the smaller
    (tmp_path / "d").mkdir()
    for r in recs:
        (tmp_path / r["filename"]).write_bytes(b"")  # found, never read here
    (tmp_path / "gt.json").write_text(json.dumps(recs))
    ds = LineDataset(tmp_path / "gt.json", tmp_path, input_size=32, subset=10)
    assert [r["filename"] for r in ds.records] == [r["filename"] for r in ten]
    assert [p.name for p in ds.paths] == [Path(r["filename"]).name for r in ten]
    with pytest.raises(ValueError, match="subset = 51, but it has 50 images"):
        LineDataset(tmp_path / "gt.json", tmp_path, input_size=32, subset=51)
    # data.mix passes it on
    from tplsd.train.trainer import _dataset, load_config

    cfg = load_config(None, ["model.input_size=32", f'data.mix=[{{ source = "{(tmp_path / "gt.json").as_posix()}", '
                             f'images = "{tmp_path.as_posix()}", subset = 10 }}, {{ source = "synth" }}]'])
    mix = _dataset(cfg, "train", 0, 2, "mobile")
    assert mix.sources[0].records == ds.records and len(mix.sources) == 2


def test_a_stage_is_checked_before_it_trains():
    def cfg(*stages):
        return stage_config({"stage": list(stages)}, len(stages) - 1, Path("o"))

    with pytest.raises(ValueError, match="unknown key 'inti'"):
        cfg({"name": "a", "inti": "previous"})
    with pytest.raises(ValueError, match="init = 'runs/x.pt'; expected \"previous\" or the name of an earlier stage"):
        cfg({"name": "a"}, {"name": "b", "init": "runs/x.pt"})  # a file is model.init's
    with pytest.raises(ValueError, match="init = 'c'"):  # a stage after it
        stage_config({"stage": [{"name": "a"}, {"name": "b", "init": "c"}, {"name": "c"}]}, 1, Path("o"))
    with pytest.raises(ValueError, match="no previous stage"):
        cfg({"name": "a", "init": "previous"})
    with pytest.raises(ValueError, match="unknown setting 'optim.epoch'"):
        cfg({"name": "a"}, {"name": "b", "init": "previous", "config": {"optim": {"epoch": 3}}})
    second = cfg({"name": "a", "config": {"optim": {"lr": 0.5}, "model": {"encoder_init": "m.pth"}}},
                 {"name": "b", "init": "previous", "config": {"optim": {"epochs": 3}}})
    assert second["optim"]["lr"] == 0.5 and second["optim"]["epochs"] == 3
    assert second["model"]["init"] == str(Path("o") / "a" / "last.pt") and second["model"]["encoder_init"] == ""
    # a stage may start from any earlier one by name, and inherits that one's config
    a = {"name": "a", "config": {"optim": {"lr": 0.5}}}
    b = {"name": "b", "init": "previous", "config": {"optim": {"lr": 0.1, "epochs": 3}}}
    third = cfg(a, b, {"name": "c", "init": "a"})
    assert third["model"]["init"] == str(Path("o") / "a" / "last.pt") and third["optim"]["lr"] == 0.5
    assert third["optim"]["epochs"] == cfg(a)["optim"]["epochs"]
    # a blend stage: the first part's config; its parts are earlier stages whose weights sum to 1
    assert cfg(a, b, {"name": "m", "blend": {"b": 0.5, "a": 0.5}}) == cfg(a, b)
    for blend, msg in (({"a": 0.5, "b": 0.6}, "sum to 1.1, not 1"), ({"a": 1.0}, "two or more"),
                       ({"a": 0.5, "z": 0.5}, "blend = 'z'"), ({"a": 0.5, "b": "half"}, "blend.b = 'half'")):
        with pytest.raises(ValueError, match=msg):
            cfg(a, b, {"name": "m", "blend": blend})
    with pytest.raises(ValueError, match="a name and a blend only"):
        cfg(a, b, {"name": "m", "blend": {"a": 0.5, "b": 0.5}, "config": {"optim": {"lr": 1.0}}})
    # a stage taught by an earlier one: that stage's export, read with the spec in its metadata, at its input size
    taught = cfg(a, b, {"name": "t", "init": "previous", "teacher": "a", "config": {"distill": {"root": 5.0}}})
    assert {k: taught["distill"][k] for k in ("teacher", "spec", "scale", "root")} == \
        {"teacher": str(Path("o") / "a" / "teacher.onnx"), "spec": "", "scale": 1.0, "root": 5.0}
    with pytest.raises(ValueError, match="teacher = 'z'; expected"):
        cfg(a, {"name": "t", "teacher": "z"})
    with pytest.raises(ValueError, match="distill.teacher both name its teacher"):
        cfg(a, {"name": "t", "teacher": "a", "config": {"distill": {"teacher": "m.pth"}}})


def test_a_blend_stage_is_the_weighted_sum_of_its_parts(tmp_path):
    def ckpt(name, scale, step, frozen=("bn",), extra=None):
        model = {"w": torch.full((2, 3), scale), "bn.running_mean": torch.ones(3), "n": torch.tensor(step)}
        model.update(extra or {})
        (tmp_path / name).mkdir(exist_ok=True)
        torch.save({"config": {"model": {"name": name}}, "model": model, "epoch": 2, "batch": 0, "step": step,
                    "frozen_bn": list(frozen)}, tmp_path / name / "last.pt")

    recipe = {"stage": [{"name": "a"}, {"name": "b"}, {"name": "m", "blend": {"a": 0.25, "b": 0.75}}]}
    ckpt("a", 1.0, 5)
    ckpt("b", 3.0, 7)
    out = torch.load(blend_stages(recipe, 2, tmp_path), weights_only=False)
    assert torch.equal(out["model"]["w"], torch.full((2, 3), 2.5))
    assert torch.equal(out["model"]["bn.running_mean"], torch.ones(3))  # the frozen statistics, unchanged
    assert out["model"]["n"] == 5 and out["config"] == {"model": {"name": "a"}}  # the first part's
    assert out["frozen_bn"] == ["bn"] and out["epoch"] == 2 and out["batch"] == 0
    # made again only when a part changed
    stamp = (tmp_path / "m" / "last.pt").stat().st_mtime_ns
    blend_stages(recipe, 2, tmp_path)
    assert (tmp_path / "m" / "last.pt").stat().st_mtime_ns == stamp
    ckpt("b", 5.0, 9)
    out = torch.load(blend_stages(recipe, 2, tmp_path), weights_only=False)
    assert torch.equal(out["model"]["w"], torch.full((2, 3), 4.0))
    # a weight of 1 and a weight of 0 give a part back exactly
    one = {"stage": recipe["stage"][:2] + [{"name": "m1", "blend": {"a": 1.0, "b": 0.0}}]}
    assert torch.equal(torch.load(blend_stages(one, 2, tmp_path), weights_only=False)["model"]["w"],
                       torch.full((2, 3), 1.0))
    ckpt("b", 3.0, 7, frozen=())
    with pytest.raises(ValueError, match="froze different batch norms"):
        blend_stages(recipe, 2, tmp_path)
    ckpt("b", 3.0, 7, extra={"head": torch.zeros(1)})
    with pytest.raises(ValueError, match="not the same network"):
        blend_stages(recipe, 2, tmp_path)


def _toy_recipe(tmp_path, photos, shared):
    text = f"""
[label]
model = "{{shared}}/models/mlsd/mlsd_tiny_320_maps.onnx"
spec = "mlsd"
images = "{photos}"
threshold = 0.2
min_length = 5
val_fraction = 0.34

[[stage]]
name = "first"
[stage.config.model]
name = "mobile-mlsd"
input_size = 64
encoder_init = "{{shared}}/models/mlsd/mlsd_tiny_512_fp32.pth"
freeze_encoder_bn = true
[stage.config.data]
val = "{{labels_val}}"
val_images = "{{photos}}"
mix_length = 8
mix = [{{ source = "{{labels_train}}", images = "{{photos}}", weight = 0.75 }}, {{ source = "synth", weight = 0.25 }}]
[stage.config.augment]
crop = 48
photometric = 0.3
[stage.config.optim]
epochs = 2
milestones = [1]
batch_size = 4
encoder_lr_scale = 0.3
[stage.config.run]
workers = 0
val_every = 1
checkpoint_every = 1

[[stage]]
name = "second"
init = "previous"
[stage.config.distill]
teacher = "{{shared}}/models/mlsd/mlsd_tiny_512_fp32.pth"
scale = 1.5
[stage.config.data]
val = ""
mix = [{{ source = "{{labels_train}}", images = "{{photos}}" }}, {{ source = "synth", distill = false }}]
[stage.config.optim]
epochs = 1
batch_size = 2
[stage.config.run]
log_every = 1

[[stage]]
name = "mean"
blend = {{ first = 0.5, second = 0.5 }}

[[stage]]
name = "taught"
init = "previous"
teacher = "mean"
[stage.config.data]
val = ""
[stage.config.optim]
epochs = 1
[stage.config.run]
log_every = 1

[export]
family = "toy"
[export.decode.refine]
merge_px = 1.5
[export.quantize]
modules = ["decoder", "root_head.1"]
source = "{{labels_train}}"
images = "{{photos}}"
count = 3
"""
    path = tmp_path / "toy.toml"
    path.write_text(text)
    return path


def test_a_recipe_labels_trains_resumes_and_exports(photos, shared, tmp_path, capsys):
    import tplsd

    recipe = _toy_recipe(tmp_path, photos, shared)
    out = tmp_path / "run"
    base = ["train", "--recipe", str(recipe), "--shared", str(shared), "--out", str(out)]
    # a time-boxed first call stops resumably inside stage one ...
    assert main(base + ["--set", "run.max_steps=1"]) == 0
    assert "stopped early" in capsys.readouterr().err
    assert (out / "labels-train.json").exists() and not (out / "first" / "done").exists()
    # ... and the same command finishes it, the second stage and the export
    assert main(base) == 0
    assert (out / "first" / "done").exists() and (out / "second" / "done").exists()
    # the exported model is the blend of the two stages: the mean of their weights
    first, second, mean = (torch.load(out / s / "last.pt", map_location="cpu", weights_only=False)["model"]
                           for s in ("first", "second", "mean"))
    floats = [k for k, v in mean.items() if v.is_floating_point()]
    assert any(not torch.equal(first[k], second[k]) for k in floats)
    for k in floats:
        torch.testing.assert_close(mean[k], (first[k] + second[k]) / 2, rtol=0, atol=1e-6)
    record = json.loads((out / "export.json").read_text())
    assert record["output"] == str(out / "model.onnx")
    # [export.quantize]: the float export kept beside it, the two modules' convolutions in 8 bits, calibrated on three
    # of the training split's photos, the same three on every run
    assert record["quantized"]["float"] == str(out / "model-float.onnx") and (out / "model-float.onnx").is_file()
    assert len(record["quantized"]["calibration"]) == 3 and record["quantized"]["nodes"]
    assert record["quantized"]["method"] == "percentile"  # the default calibration
    assert record["quantized"]["calibration"] == [str(p) for p in calibration_images(
        {"source": str(out / "labels-train.json"), "images": str(photos), "count": 3})]
    ops = {f: [n.op_type for n in onnx.load(str(out / f)).graph.node] for f in ("model.onnx", "model-float.onnx")}
    assert "QuantizeLinear" in ops["model.onnx"] and "QuantizeLinear" not in ops["model-float.onnx"]
    assert tplsd.Detector(out / "model.onnx").spec == tplsd.Detector(out / "model-float.onnx").spec
    # a mistyped or missing [export.quantize] setting is found when the recipe loads, before any training
    for bad, new, message in (("count = 3", 'module = "decoder"', "unknown setting 'module'"),
                              ('modules = ["decoder", "root_head.1"]', "", "needs 'modules'"),
                              ("count = 3", 'calibration = "kl"', "calibration 'kl': one of percentile, minmax")):
        text = recipe.read_text().replace(bad, new)
        (tmp_path / "bad.toml").write_text(text)
        with pytest.raises(ValueError, match=message):
            load_recipe(str(tmp_path / "bad.toml"), shared=str(shared), out=str(out), labels_train="t", labels_val="v")
    ckpt = torch.load(out / "first" / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 4 and ckpt["epoch"] == 2  # 8 samples / 4 per batch x 2 epochs, the first step kept
    # encoder_init loaded M-LSD's decoder too, and froze its batch norms with the encoder's
    frozen = ckpt["frozen_bn"]
    assert any(n.startswith("decoder.block13.") for n in frozen) and any(n.startswith("encoder.") for n in frozen)
    assert not any(n.startswith(("root_head", "disp_head", "line_head")) for n in frozen)
    from tplsd.train.models import create_model

    loaded = [n for n, _ in create_model("mobile-mlsd").named_parameters() if n.startswith(("encoder.", "decoder."))]
    slow = ckpt["optimizer"]["param_groups"][1]  # at encoder_lr_scale: what encoder_init loaded
    assert len(slow["params"]) == len(loaded) and slow["lr"] == pytest.approx(0.3 * ckpt["optimizer"]["param_groups"][0]["lr"])
    # the second stage inherited the first's config and changed what it states
    second = stage_config(load_recipe(str(recipe), shared=str(shared), out=str(out), labels_train="t", labels_val="v"),
                          1, out)
    assert second["model"]["name"] == "mobile-mlsd" and second["model"]["input_size"] == 64
    assert second["augment"]["crop"] == 48 and second["optim"]["encoder_lr_scale"] == 0.3  # inherited
    assert second["optim"]["epochs"] == 1 and second["run"]["checkpoint_every"] == 1 and second["run"]["log_every"] == 1
    assert second["model"]["init"] == str(out / "first" / "last.pt") and not second["model"]["encoder_init"]
    assert [m.get("distill", True) for m in second["data"]["mix"]] == [True, False] and not second["data"]["val"]
    # the second stage learnt from M-LSD tiny's maps beside the labels: both terms are in its loss
    logged = [json.loads(line) for line in (out / "second" / "log.jsonl").read_text().splitlines()]
    steps = [r for r in logged if r["kind"] == "train"]
    # (a batch of synthetic scenes alone, which the teacher does not teach, adds 0)
    assert steps and all(r["distill_root"] >= 0 and r["distill_disp"] >= 0 for r in steps)
    assert any(r["distill_root"] > 0 for r in steps)
    assert all(r["total"] == pytest.approx(50 * r["root"] + r["disp"] + 20 * r["line"] + r["distill"], rel=1e-4)
               for r in steps)
    # the last stage learnt from the blend's maps: its export, made before the stage trained, is the blend's network
    from tplsd.train.models import OnnxTeacher, _canonical
    from tplsd.train.trainer import load_checkpoint

    teacher_file = out / "mean" / "teacher.onnx"
    assert teacher_file.stat().st_mtime >= (out / "mean" / "last.pt").stat().st_mtime
    logged = [json.loads(line) for line in (out / "taught" / "log.jsonl").read_text().splitlines()]
    assert any(r["kind"] == "train" and r["distill_root"] > 0 for r in logged)
    blend, _ = load_checkpoint(out / "mean" / "last.pt")
    x = torch.randint(0, 256, (2, 3, 64, 64)).float() / 127.5 - 1.0  # 8-bit images, as the teacher reads them
    with torch.no_grad():
        want = blend.eval()(x)
    got = OnnxTeacher(teacher_file, "").maps(x)
    torch.testing.assert_close(got["root"], want["root"], rtol=0, atol=1e-4)
    torch.testing.assert_close(got["disp"], _canonical(want["disp"]), rtol=0, atol=1e-3)
    torch.testing.assert_close(got["line"], want["line"], rtol=0, atol=1e-4)  # for distill.line
    det = tplsd.Detector(out / "model.onnx")
    assert det.spec["family"] == "toy" and det.spec["decode"]["refine"]["merge_px"] == 1.5 and det.input_size == (64, 64)
    assert det.spec["normalize"] == {"mean_std": {"mean": [0.5] * 3, "std": [0.5] * 3}}
    n_train = len(json.loads((out / "labels-train.json").read_text()))
    n_val = len(json.loads((out / "labels-val.json").read_text()))
    assert n_train + n_val == 6 and n_val >= 1
    # the bundled recipe parses and names only known settings
    r = load_recipe("default", shared=str(shared), out="o", labels_train="t.json", labels_val="v.json")
    # each stage is a full config (the toy recipe above covers a stage started from the previous one)
    cfgs = [stage_config(r, k, Path("o")) for k in range(len(r["stage"]))]
    pth = str(Path(shared) / "models" / "mlsd" / "mlsd_tiny_512_fp32.pth")
    assert [c["model"]["name"] for c in cfgs] == ["mobile-mlsd"] * 13
    assert cfgs[0]["model"]["encoder_init"] == pth and not cfgs[0]["distill"]["teacher"]
    # the second starts from the first (not from M-LSD's weights again), is taught by M-LSD tiny and
    # keeps the first's data and augmentation
    assert cfgs[1]["model"]["init"] == str(Path("o") / "photos" / "last.pt") and not cfgs[1]["model"]["encoder_init"]
    assert cfgs[1]["distill"]["teacher"] == pth and cfgs[1]["data"] == cfgs[0]["data"]
    assert cfgs[1]["augment"] == cfgs[0]["augment"]
    # the third, from the second, keeps the teacher off the synthetic scenes
    assert cfgs[2]["model"]["init"] == str(Path("o") / "distill" / "last.pt") and cfgs[2]["distill"]["teacher"] == pth
    assert [(m["source"], m.get("distill", True)) for m in cfgs[2]["data"]["mix"]] == [("t.json", True), ("synth", False)]
    # the fourth projects the deformable convs' inputs to 16 channels at a 352 input, with the third's teacher and data
    assert cfgs[3]["model"]["init"] == str(Path("o") / "distill-photos" / "last.pt")
    assert (cfgs[3]["model"]["options"], cfgs[3]["model"]["input_size"]) == ({"deform_in": 16}, 352)
    assert cfgs[3]["distill"] == cfgs[2]["distill"] and cfgs[3]["data"] == cfgs[2]["data"]
    # the fifth trains the fourth's network on, at a third of its rate
    assert cfgs[4]["model"]["init"] == str(Path("o") / "reduce" / "last.pt")
    assert {k: v for k, v in cfgs[4].items() if k not in ("model", "optim", "run")} == \
        {k: v for k, v in cfgs[3].items() if k not in ("model", "optim", "run")}
    assert {k: v for k, v in cfgs[4]["model"].items() if k != "init"} == \
        {k: v for k, v in cfgs[3]["model"].items() if k != "init"}
    assert (cfgs[4]["optim"]["lr"], cfgs[4]["optim"]["epochs"]) == (1e-4, 3)
    # the sixth and seventh both start from the fifth, on the same 1,200 photos: one at the inference framing (no zoom,
    # whole inputs), one with the angle loss; the eighth is their mean
    framing, direction = cfgs[5], cfgs[6]
    for c in (framing, direction):
        assert c["model"]["init"] == str(Path("o") / "polish" / "last.pt")
        assert c["data"]["mix"][0] == {**cfgs[4]["data"]["mix"][0], "subset": 1200}
        assert c["data"]["mix"][1:] == cfgs[4]["data"]["mix"][1:] and c["distill"] == cfgs[4]["distill"]
        assert (c["optim"]["lr"], c["optim"]["epochs"], c["optim"]["milestones"]) == (1e-4, 2, [1])
    assert framing["augment"] == {**cfgs[4]["augment"], "scale": [1.0, 1.0], "crop": 0}
    assert framing["loss"] == cfgs[4]["loss"] and direction["loss"] == {**cfgs[4]["loss"], "direction": 4.0}
    assert direction["augment"] == cfgs[4]["augment"]
    assert r["stage"][7]["blend"] == {"framing": 0.5, "direction": 0.5} and cfgs[7] == framing
    # the ninth starts from that mean with both changes (framing's config and the angle loss) on all the training photos
    last = cfgs[8]
    assert last["model"]["init"] == str(Path("o") / "blend" / "last.pt")
    assert last["data"]["mix"] == cfgs[4]["data"]["mix"] and last["augment"] == framing["augment"]
    assert last["loss"] == direction["loss"] and last["distill"] == framing["distill"]
    assert (last["optim"]["lr"], last["optim"]["epochs"], last["optim"]["milestones"]) == (1e-4, 2, [1])
    # the tenth repeats the ninth from its weights, with the teacher's scores setting the root peaks
    soft = cfgs[9]
    assert soft["model"]["init"] == str(Path("o") / "all-photos" / "last.pt") and soft["targets"]["score_full"] == 0.5847
    assert {k: v for k, v in soft.items() if k not in ("model", "targets", "run")} == \
        {k: v for k, v in last.items() if k not in ("model", "targets", "run")}
    assert {k: v for k, v in soft["targets"].items() if k != "score_full"} == \
        {k: v for k, v in last["targets"].items() if k != "score_full"} and last["targets"]["score_full"] == 0.0
    # the eleventh and twelfth go on from the tenth with the displacement loss at 8, 2 epochs each; the last is their mean
    disp, more = cfgs[10], cfgs[11]
    assert disp["model"]["init"] == str(Path("o") / "soft-roots" / "last.pt") and disp["loss"] == {**soft["loss"], "disp": 8.0}
    assert more["model"]["init"] == str(Path("o") / "displacement" / "last.pt")
    for c in (disp, more):
        assert {k: v for k, v in c.items() if k not in ("model", "loss", "run")} == \
            {k: v for k, v in soft.items() if k not in ("model", "loss", "run")}
    assert more["loss"] == disp["loss"] and (more["optim"]["epochs"], more["optim"]["milestones"]) == (2, [1])
    assert r["stage"][12] == {"name": "displacement-blend", "blend": {"displacement": 0.5, "displacement-more": 0.5}}
    assert cfgs[12] == disp
    assert r["export"]["input_size"] == 352
    assert r["export"]["decode"]["refine"] == {"align_px": 1.5, "edge_px": 0.4, "edge_extend_px": 1.5}
    trained = [c for k, c in enumerate(cfgs) if "blend" not in r["stage"][k]]
    assert len({c["run"]["seed"] for c in trained}) == len(trained) == 11  # each trained stage draws its own samples
    assert main(["train", "--recipe", "default", "--config", "tiny"]) == 2


def test_label_scores_are_read_checked_and_follow_their_lines_through_augmentation(tmp_path):
    from tplsd.io import load_ground_truth

    lines = [[10, 10, 30, 10], [5, 50, 5, 90], [60, 60, 95, 95]]
    rec = {"filename": "a.png", "width": 100, "height": 100, "lines": lines, "scores": [0.3, 0.9, 0.5]}
    (tmp_path / "gt.json").write_text(json.dumps([rec]))
    np.testing.assert_array_equal(load_ground_truth(tmp_path / "gt.json")[0]["scores"], np.float32([0.3, 0.9, 0.5]))
    for bad, msg in (([0.3, 0.9], "2 scores for 3 lines"), ([0.3, 0.9, 2.0], r"in \[0, 1\]"), (["x", 1, 1], "numbers"),
                     ([0.3, 0.9, 3.4e38], r"in \[0, 1\]"), ([[0.3, 0.9, 0.5]], "flat list")):
        (tmp_path / "bad.json").write_text(json.dumps([{**rec, "scores": bad}]))
        with pytest.raises(tplsd.FormatError, match=f"entry 0 \\(a.png\\): .*{msg}"):
            load_ground_truth(tmp_path / "bad.json")
    # A 2x zoom keeps some lines and drops others: the index says which, in order.
    rng_lines = np.random.default_rng(0).uniform(0, 100, (40, 4))
    img = np.zeros((100, 100, 3), np.uint8)
    aug = Augment(hflip=0, vflip=0, rotate=0, scale=(2, 2))
    _, kept, idx = aug(img, rng_lines, np.random.default_rng(5), return_index=True)
    _, plain = aug(img, rng_lines, np.random.default_rng(5))
    np.testing.assert_array_equal(kept, plain)
    assert 0 < len(idx) < len(rng_lines) and np.all(np.diff(idx) > 0)
    d_in, d_out = rng_lines[idx, 2:] - rng_lines[idx, :2], kept[:, 2:] - kept[:, :2]
    cross = (d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]) / np.hypot(*d_in.T) / np.hypot(*d_out.T)
    np.testing.assert_allclose(cross, 0, atol=1e-4)  # each kept line is its input line, moved and clipped
