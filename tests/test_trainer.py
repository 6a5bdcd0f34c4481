"""Training data, augmentation, configs, the training loop (checkpoints, exact resume, two gloo
processes) and ``tplsd export``."""

import copy
import json
import os
import platform
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image, ImageDraw

import tplsd
from conftest import require
from tplsd.cli import main

torch = require("torch")
require("torchvision")
require("onnx")

from tplsd.train.data import Augment, EpochSampler, LineDataset, SynthDataset, clip_lines, make_sample  # noqa: E402
from tplsd.train.trainer import DEFAULTS, list_configs, load_checkpoint, load_config, train  # noqa: E402


def picture(w=120, h=90):
    img = Image.new("RGB", (w, h), (20, 20, 20))
    lines = np.array([[10, 15, 100, 30], [30, 70, 60, 10], [5, 80, 110, 80]], float)
    d = ImageDraw.Draw(img)
    for x1, y1, x2, y2 in lines:  # ImageDraw puts pixel centres at integers; tplsd at + 0.5 (tplsd.lines)
        d.line([(x1 - 0.5, y1 - 0.5), (x2 - 0.5, y2 - 0.5)], fill=(255, 255, 255), width=3)
    return np.asarray(img), lines


def brightness_along(image, lines):
    vals = []
    for x1, y1, x2, y2 in lines:
        t = np.linspace(0.05, 0.95, 40)
        xs = np.clip(np.floor(x1 + (x2 - x1) * t).astype(int), 0, image.shape[1] - 1)  # the pixel holding the point
        ys = np.clip(np.floor(y1 + (y2 - y1) * t).astype(int), 0, image.shape[0] - 1)
        vals.append(image[ys, xs].mean())
    return np.array(vals)


@pytest.mark.parametrize("aug", [
    Augment(hflip=1, vflip=0), Augment(hflip=0, vflip=1), Augment(hflip=0, vflip=0, rotate=30),
    Augment(hflip=0, vflip=0, scale=(1.5, 1.5)), Augment(hflip=0.5, vflip=0.5, rotate=20, scale=(1, 1.4)),
])
def test_augmented_lines_stay_on_the_augmented_image(aug):
    image, lines = picture()
    for seed in range(4):
        im, l = aug(image, lines, np.random.default_rng(seed))
        assert im.shape == image.shape and len(l) >= 1
        assert brightness_along(im, l).min() > 150, (seed, l)
        assert np.all(l[:, [0, 2]] >= 0) and np.all(l[:, [0, 2]] <= image.shape[1])  # the image spans [0, W]


def test_square_rot90_moves_lines_with_the_image():
    img = np.zeros((64, 64, 3), np.uint8)
    img[10:13, 5:50] = 255
    lines = np.array([[5, 11, 49, 11]], float)
    for seed in range(6):
        im, l = Augment(hflip=0, vflip=0, rot90=True)(img, lines, np.random.default_rng(seed))
        assert brightness_along(im, l).min() > 200


def test_flipped_image_has_flipped_targets():
    img = Image.new("RGB", (64, 64), (20, 20, 20))
    lines = np.array([[10.2, 15.3, 50.1, 30.7], [30.3, 60.1, 45.2, 10.4]])  # midpoints off the .5 ties
    for x1, y1, x2, y2 in lines:
        ImageDraw.Draw(img).line([(x1, y1), (x2, y2)], fill=(255, 255, 255), width=2)
    image = np.asarray(img)
    a = make_sample(image, lines, 64)
    im, l = Augment(hflip=1, vflip=0)(image, lines, np.random.default_rng(0))
    np.testing.assert_allclose(l, np.c_[64 - lines[:, 0], lines[:, 1], 64 - lines[:, 2], lines[:, 3]])  # x' = W - x
    b = make_sample(im, l, 64)
    np.testing.assert_allclose(b["image"], a["image"][:, :, ::-1], atol=2e-2)  # lighting blur is not flip-exact
    # The targets decode to the mirrored segments (map pixel c stands for the point c, so the
    # root pixels themselves need not mirror exactly).
    da = tplsd.decode(a["root"], a["disp"], a["line"], threshold=0.5)[0]
    db = tplsd.decode(b["root"], b["disp"], b["line"], threshold=0.5)[0]
    mirrored = np.c_[64 - da[:, 2], da[:, 3], 64 - da[:, 0], da[:, 1]]
    assert len(da) == len(db) == 2
    for m in mirrored:
        assert np.abs(db - m).max(1).min() < 1e-4, (m, db)


def test_clip_lines_drops_short_and_outside():
    lines = np.array([[-10, 5, 50, 5], [200, 200, 300, 300], [3, 3, 5, 3], [10, -20, 10, 200]])
    l = clip_lines(lines, 64, 48, 4)
    np.testing.assert_allclose(l, [[0, 5, 50, 5], [10, 0, 10, 48]])  # the image spans [0, 64] x [0, 48]
    kept, idx = clip_lines(lines, 64, 48, 4, return_index=True)
    assert l.dtype == kept.dtype == np.float64  # one dtype with or without the indices
    np.testing.assert_array_equal(kept, l)
    assert idx.tolist() == [0, 3]


def test_clip_lines_never_keeps_a_segment_wholly_outside():
    # The segment the Rust decoder's fuzzing found (`Segment::clipped`): left of the box all along,
    # with a far start that rounds a crossing parameter to 1. In float64, with the strict t1 > t0,
    # it is dropped; so are random segments with both ends beyond one side, at every magnitude.
    assert clip_lines(np.array([[-421157000000.0, 1.6485294, -3.7019608, 0.0]]), 0.4627451, 0.69411767).shape == (0, 4)
    rng = np.random.default_rng(7)
    n, w, h = 20000, 5.0, 3.0
    mag = 10.0 ** rng.integers(-3, 13, (n, 4))
    lines = rng.uniform(-1, 1, (n, 4)) * mag + np.array([w, h, w, h]) / 2
    out, idx = clip_lines(lines, w, h, return_index=True)
    x, y = lines[:, [0, 2]], lines[:, [1, 3]]
    outside = (x < 0).all(1) | (x > w).all(1) | (y < 0).all(1) | (y > h).all(1)
    assert outside.sum() > n // 4 and not outside[idx].any()
    assert (out[:, [0, 2]] >= 0).all() and (out[:, [0, 2]] <= w).all()
    assert (out[:, [1, 3]] >= 0).all() and (out[:, [1, 3]] <= h).all()
    inside = ((x >= 0) & (x <= w)).all(1) & ((y >= 0) & (y <= h)).all(1)
    assert inside.sum() > 50
    np.testing.assert_array_equal(clip_lines(lines[inside], w, h), lines[inside])  # kept as they are


def test_make_sample_passes_the_target_settings():
    image, lines = picture(120, 90)
    plain, along = make_sample(image, lines, 60), make_sample(image, lines, 60, None, {"along_radius": 1.0})
    np.testing.assert_array_equal(plain["root"], along["root"])
    assert (along["disp_mask"] > 0).sum() > (plain["disp_mask"] > 0).sum()
    d = SynthDataset(2, 48, seed=3, targets={"along_radius": 1.0, "along_weight": 0.5})
    assert 0.5 in np.unique(d[0]["disp_mask"])


def test_make_sample_scales_lines_and_encodes():
    image, lines = picture(120, 90)
    s = make_sample(image, lines, 60)
    assert s["image"].shape == (3, 60, 60) and s["root"].shape == (60, 60) and s["disp"].shape == (4, 60, 60)
    np.testing.assert_allclose(s["lines"][0], [10 * 0.5, 15 * 60 / 90, 100 * 0.5, 30 * 60 / 90], atol=1e-4)  # x * s
    dec = tplsd.decode(s["root"], s["disp"], s["line"], threshold=0.5)[0]
    assert len(dec) == 3
    q = make_sample(image, lines, 64, 16)  # a stride-4 model's maps
    assert q["root"].shape == (16, 16)


def test_synth_dataset_is_deterministic_and_new_each_epoch():
    d = SynthDataset(4, 48, seed=3, augment=Augment())
    a, b = d[1], d[1]
    np.testing.assert_array_equal(a["image"], b["image"])
    d.set_epoch(1)
    assert not np.array_equal(d[1]["image"], a["image"])
    fixed = SynthDataset(4, 48, seed=3, fixed=True)
    first = fixed[0]["image"]
    fixed.set_epoch(5)
    np.testing.assert_array_equal(fixed[0]["image"], first)


def test_synthetic_ground_truth_convention_follows_the_setting():
    """data.synth_split_t_junctions picks the generator's first ground truth (segments split at
    T-junctions); by default lines stay whole through them, as Wireframe's labels do."""
    from tplsd.synth import render
    from tplsd.train.trainer import _dataset

    for split in (False, True):
        cfg = load_config("tiny", ["data.synth_length=2", "data.val_length=2", "model.input_size=64",
                                   f"data.synth_split_t_junctions={str(split).lower()}"])
        for which in ("train", "val"):
            ds = _dataset(cfg, which, 7, 2)
            assert ds.split_t_junctions is split, which
            _, lines, _ = ds.raw(0)
            np.testing.assert_array_equal(lines, render(ds.scene_seed(0), 64, split_t_junctions=split).lines)


def test_line_dataset_reads_synth_output_and_rescales(tmp_path):
    assert main(["synth", "--out", str(tmp_path), "--count", "2", "--size", "80"]) == 0
    ds = LineDataset(tmp_path / "train.json", input_size=40)
    assert len(ds) == 2
    s = ds[0]
    raw = json.loads((tmp_path / "train.json").read_text())[0]
    np.testing.assert_allclose(s["lines"][:2], np.array(raw["lines"][:2]) * 0.5, atol=1e-3)  # x * s (tplsd.lines)
    os.remove(tmp_path / "images" / raw["filename"])
    with pytest.raises(tplsd.TplsdIOError, match="not found"):
        LineDataset(tmp_path / "train.json")


def test_epoch_sampler_splits_and_resumes():
    s = EpochSampler(10, seed=1)
    s.set_epoch(2)
    full = list(s)
    assert sorted(full) == list(range(10))
    s.set_epoch(2, start=4)
    assert list(s) == full[4:]
    parts = []
    for r in range(3):
        q = EpochSampler(10, seed=1, rank=r, world=3)
        q.set_epoch(2)
        parts.append(list(q))
    assert all(len(p) == 3 for p in parts) and len(set(sum(parts, []))) == 9


def test_train_help_names_every_bundled_config(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")  # no wrapping, which could split a name at its hyphen
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    assert f"bundled config ({', '.join(list_configs())})" in text


def test_bundled_configs_load_and_build():
    names = ("lite", "res34", "hg", "tiny")
    assert set(names) <= set(list_configs())
    from tplsd.train.trainer import build_model
    for name in names:
        cfg = load_config(name)
        assert cfg["model"]["name"] == name
        m = build_model(load_config(name, ["model.input_size=64"]))
        assert m.cfg.input_size == 64
    cfg = load_config("hg")
    assert cfg["model"]["input_size"] == 512 and cfg["optim"]["milestones"] == [150, 250, 350]
    cfg = load_config("lite", ["optim.epochs=3", "model.options.mcm=false", "data.train=/x/train.json"])
    assert cfg["optim"]["epochs"] == 3 and cfg["model"]["options"] == {"mcm": False} and cfg["data"]["train"] == "/x/train.json"
    with pytest.raises(ValueError, match="unknown setting 'optim.epoch'"):
        load_config(None, ["optim.epoch=3"])
    with pytest.raises(ValueError, match="SECTION.KEY=VALUE"):
        load_config(None, ["epochs"])
    with pytest.raises(FileNotFoundError, match="neither a file nor a bundled config"):
        load_config("nope")
    assert set(DEFAULTS) == {"model", "data", "augment", "optim", "loss", "distill", "run", "targets", "decode"}
    assert DEFAULTS["distill"]["teacher"] == ""  # distillation is off unless a teacher is given
    assert DEFAULTS["targets"] == {"sigma": 1.0, "window": 5, "along_radius": 0.0, "along_weight": 1.0, "score_full": 0.0}
    assert load_config("tiny", ["targets.along_radius=1.0"])["targets"]["along_radius"] == 1.0


SMALL = ["model.input_size=48", "data.synth_length=8", "data.val_length=4", "optim.batch_size=4", "run.workers=0",
         "run.val_every=1", "run.log_every=1", "run.checkpoint_every=1", "optim.milestones=[1]"]


def small(epochs, *extra):
    return load_config("tiny", SMALL + [f"optim.epochs={epochs}", *extra])


def test_training_resumes_exactly(tmp_path):
    """Two epochs straight, and one epoch then a resume, give the same weights."""
    torch.manual_seed(0)
    m1 = train(small(2), tmp_path / "a", progress=False)
    train(small(1), tmp_path / "b", progress=False)
    m2 = train(small(2), tmp_path / "b", resume=tmp_path / "b" / "last.pt", progress=False)
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    assert a["step"] == b["step"] == 4 and a["epoch"] == b["epoch"] == 2
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert m1 == m2 and set(m1) == {"sAP5", "sAP10", "sAP15", "LAP", "FH", "APH"}
    log = [json.loads(l) for l in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    kinds = [e["kind"] for e in log]
    assert kinds.count("train") == 4 and kinds.count("val") == 2
    assert all(np.isfinite(e["total"]) for e in log if e["kind"] == "train")
    assert (tmp_path / "a" / "best.pt").exists() and list((tmp_path / "a" / "tb").iterdir())
    assert load_config(str(tmp_path / "a" / "config.toml"))["optim"]["epochs"] == 2


def test_the_direction_term_is_in_the_logged_loss(tmp_path):
    train(small(1, "loss.direction=2.5"), tmp_path / "a", progress=False)
    steps = [json.loads(l) for l in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    steps = [e for e in steps if e["kind"] == "train"]
    assert steps and all(e["direction"] > 0 for e in steps)
    assert all(e["total"] == pytest.approx(50 * e["root"] + e["disp"] + 20 * e["line"] + 2.5 * e["direction"], rel=1e-4)
               for e in steps)
    with pytest.raises(ValueError, match="loss.direction = -1: expected a weight of 0 or more"):
        train(small(1, "loss.direction=-1"), tmp_path / "b", progress=False)
    assert not (tmp_path / "b").exists()  # refused before anything was written
    with pytest.raises(ValueError, match="distill.line = -0.5: expected a weight of 0 or more"):
        train(small(1, "distill.line=-0.5"), tmp_path / "c", progress=False)
    assert not (tmp_path / "c").exists()


def test_cpu_training_keeps_freed_memory_unless_told_not_to(tmp_path, monkeypatch):
    import tplsd.train.trainer as T

    calls = []
    monkeypatch.setattr(T, "keep_freed_memory", lambda: calls.append(1) or True)
    train(small(1, "run.device='cpu'"), tmp_path / "a", progress=False)
    assert calls == [1]
    train(small(1, "run.device='cpu'", "run.keep_memory=false"), tmp_path / "b", progress=False)
    assert calls == [1]
    with pytest.raises(ValueError, match="run.keep_memory = 'no': expected true or false"):
        train(small(1, "run.keep_memory='no'"), tmp_path / "c", progress=False)
    assert not (tmp_path / "c").exists()  # refused before anything was written


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="keep_freed_memory sets glibc's malloc; no glibc here")
def test_keep_freed_memory_keeps_a_large_freed_block_for_reuse():
    """Without it, glibc returns a freed 256 MiB block to the system at once (to be faulted in again
    by the next one); with it the block stays in the process. Each side in a process of its own: the
    setting lasts for a process."""
    code = """if True:
        import resource, sys, numpy as np
        from tplsd.train.trainer import keep_freed_memory
        rss = lambda: int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize()
        if sys.argv[1] == "on":
            assert keep_freed_memory()
        a = np.ones(256 << 20, np.uint8)
        before = rss()
        del a
        print(before - rss())"""
    dropped = {side: int(subprocess.run([sys.executable, "-c", code, side], check=True, capture_output=True,
                                        text=True).stdout.split()[-1]) for side in ("off", "on")}
    assert dropped["off"] > 200 << 20 and dropped["on"] < 16 << 20, dropped


def test_an_onnx_teacher_teaches_in_training(tmp_path, mlsd_dir):
    """[distill] with an ONNX teacher (M-LSD tiny 512's _maps file, its dense root map by
    root_output): both distillation terms are in the logged loss; a teacher scale other than 1, and
    distill.line with a teacher that has no line map, are refused before training."""
    teacher = [f"distill.teacher='{mlsd_dir / 'mlsd_tiny_512_maps.onnx'}'", "distill.root_output='Transpose__305:0'"]
    net = ["model.name='mobile-mlsd'", "model.input_size=64"]
    cfg = load_config("tiny", SMALL + [*net, "optim.epochs=1", *teacher])
    train(cfg, tmp_path / "a", progress=False)
    steps = [json.loads(l) for l in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    steps = [e for e in steps if e["kind"] == "train"]
    assert len(steps) == 2 and all(e["distill_root"] > 0 and e["distill_disp"] >= 0 for e in steps)
    assert all(e["total"] == pytest.approx(50 * e["root"] + e["disp"] + 20 * e["line"] + e["distill"], rel=1e-4)
               for e in steps)
    with pytest.raises(ValueError, match="an ONNX teacher reads each image at its file's input size"):
        train(load_config("tiny", SMALL + [*net, "optim.epochs=1", "distill.scale=1.6", *teacher]), tmp_path / "b",
              progress=False)
    with pytest.raises(ValueError, match="distill.line = 1.0: the teacher .*mlsd_tiny_512_maps.onnx has no line map"):
        train(load_config("tiny", SMALL + [*net, "optim.epochs=1", "distill.line=1.0", *teacher]), tmp_path / "c",
              progress=False)


def test_fake_quantized_convolutions_train_and_resume_exactly(tmp_path):
    """model.fake_quant: the modules' plain convolutions compute in 8 bits (inputs over a moving
    range, weights in 7 bits per channel) with gradients, the state dict is the float network's,
    the checkpoint keeps the ranges, and a resumed run gives the same weights as a straight one."""
    from tplsd.train.models import create_model, fake_quantize, quant_ranges

    torch.manual_seed(0)
    m = create_model("mobile-mlsd", input_size=64)
    keys = list(m.state_dict())
    x = torch.rand(2, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        ref = m.eval()(x)
    names = fake_quantize(m, ["decoder", "root_head.1"])
    assert len(names) == 9 and all(n.startswith(("decoder.", "root_head.1.")) for n in names)
    assert list(m.state_dict()) == keys and quant_ranges(m)[names[0]] == [0.0, 0.0]  # unseen until it trains
    sum(v.float().mean() for v in m.train()(x).values()).backward()
    assert m.get_submodule(names[0]).weight.grad.abs().sum() > 0
    low, high = quant_ranges(m)[names[0]]
    assert low <= 0 <= high and high > low
    with torch.no_grad():
        got = m.eval()(x)
        again = m(x)  # eval mode: the ranges stay
    assert quant_ranges(m)[names[0]] == [low, high] and all(torch.equal(got[k], again[k]) for k in got)
    assert all(0 < float((got[k] - ref[k]).abs().max()) < 0.05 for k in got)
    with pytest.raises(ValueError, match="no convolution in module.*'nope'"):
        fake_quantize(create_model("mobile-mlsd", input_size=64), ["nope"])
    net = ["model.name='mobile-mlsd'", "model.input_size=64", "model.fake_quant=['decoder']"]
    torch.manual_seed(0)
    train(small(2, *net), tmp_path / "a", progress=False)
    train(small(1, *net), tmp_path / "b", progress=False)
    train(small(2, *net), tmp_path / "b", resume=tmp_path / "b" / "last.pt", progress=False)
    a, b = (torch.load(tmp_path / d / "last.pt", map_location="cpu", weights_only=False) for d in "ab")
    assert a["quant_ranges"] and a["quant_ranges"] == b["quant_ranges"]
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    model, _ = load_checkpoint(tmp_path / "a" / "last.pt")  # a float network, as export reads it
    assert not quant_ranges(model)


def test_mid_epoch_checkpoint_resumes_at_its_batch(tmp_path):
    """run.max_steps stops mid-epoch with a checkpoint; the resumed run does the remaining batches
    and ends with the same weights as an uninterrupted run."""
    three = ["data.synth_length=12"]
    train(small(1, *three), tmp_path / "a", progress=False)
    train(small(1, *three, "run.max_steps=2"), tmp_path / "b", progress=False)
    ck = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    assert (ck["epoch"], ck["batch"], ck["step"]) == (0, 2, 2)
    train(small(1, *three), tmp_path / "b", resume=tmp_path / "b" / "last.pt", progress=False)
    logs = [json.loads(l) for l in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in logs if e["kind"] == "train"] == [1, 2, 3]
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_may_reschedule(tmp_path):
    train(small(1, "optim.milestones=[5]"), tmp_path, progress=False)
    train(small(2, "optim.milestones=[1]"), tmp_path, resume=tmp_path / "last.pt", progress=False)
    logs = [json.loads(l) for l in (tmp_path / "log.jsonl").read_text().splitlines()]
    lrs = [(e["epoch"], e["lr"]) for e in logs if e["kind"] == "train"]
    assert lrs == [(0, 1e-3), (0, 1e-3), (1, pytest.approx(1e-4)), (1, pytest.approx(1e-4))]


def test_init_fine_tunes_from_a_checkpoint(tmp_path):
    """model.init starts from a checkpoint's weights with a fresh optimiser and epoch count; at
    lr 0 the weights stay the checkpoint's (BatchNorm statistics aside), without init they do not."""
    train(small(1), tmp_path / "a", progress=False)
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    weights = [k for k in a["model"] if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    train(small(1, f"model.init='{tmp_path / 'a' / 'last.pt'}'", "optim.lr=0.0"), tmp_path / "b", progress=False)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    assert (b["epoch"], b["step"]) == (1, 2)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in weights)
    train(small(1, "optim.lr=0.0", "run.seed=1"), tmp_path / "c", progress=False)
    c = torch.load(tmp_path / "c" / "last.pt", weights_only=False)
    assert not all(torch.equal(a["model"][k], c["model"][k]) for k in weights)
    with pytest.raises(FileNotFoundError, match="model.init = '.*nope.pt': no such checkpoint"):
        train(small(1, f"model.init='{tmp_path / 'nope.pt'}'"), tmp_path / "d", progress=False)
    (tmp_path / "x.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="x.pt: not a readable tplsd checkpoint"):
        train(small(1, f"model.init='{tmp_path / 'x.pt'}'"), tmp_path / "f", progress=False)
    with pytest.raises(ValueError, match="does not fit the configured model"):
        train(small(1, "model.name='hg'", f"model.init='{tmp_path / 'a' / 'last.pt'}'"), tmp_path / "e", progress=False)


def test_init_from_an_exported_onnx_file(tmp_path):
    """model.init takes an ONNX file from tplsd export: the loaded network computes what the file
    does; the batch norms the exporter folded stay frozen while training and after a resume."""
    import onnxruntime as ort

    from tplsd.train.export import export_onnx, freeze_batchnorms, load_onnx_weights
    from tplsd.train.models import create_model

    torch.manual_seed(0)
    src = create_model("tiny", input_size=64)
    for m in src.modules():  # statistics far from the identity, so that folding matters
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0), m.weight.data.uniform_(0.5, 1.5)
    export_onnx(src, tmp_path / "m.onnx")
    model = create_model("tiny", input_size=64)
    folded = load_onnx_weights(model, tmp_path / "m.onnx")
    assert len(folded) > 20 and all(isinstance(dict(model.named_modules())[n], torch.nn.BatchNorm2d) for n in folded)
    x = torch.rand(1, 3, 64, 64)
    r = ort.InferenceSession(str(tmp_path / "m.onnx")).run(None, {"image": x.numpy()})
    with torch.no_grad():
        o = model.eval()(x)
    assert max(float(np.abs(o[k].numpy() - v).max()) for k, v in zip(("root", "disp", "line"), r)) < 1e-4
    with pytest.raises(ValueError, match="m.onnx does not fit the configured model: .*shapes differ"):
        load_onnx_weights(create_model("lite", input_size=64), tmp_path / "m.onnx")
    freeze_batchnorms(model, folded)
    for m in (model.train(), copy.deepcopy(model).train()):  # a copy keeps them frozen, itself
        modules = dict(m.named_modules())
        assert all(not modules[n].training for n in folded) and modules["encoder.stem.0.0"].training

    train(small(1, f"model.init='{tmp_path / 'm.onnx'}'", "run.max_steps=1"), tmp_path / "a", progress=False)
    ck = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    assert ck["frozen_bn"] == folded
    name = folded[0]
    assert torch.equal(ck["model"][name + ".running_var"], model.state_dict()[name + ".running_var"])  # not updated
    assert not torch.equal(ck["model"]["encoder.stem.0.0.weight"], model.state_dict()["encoder.stem.0.0.weight"])
    train(small(1, f"model.init='{tmp_path / 'm.onnx'}'"), tmp_path / "a", resume=tmp_path / "a" / "last.pt", progress=False)
    ck = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    assert ck["frozen_bn"] == folded and ck["step"] == 2
    assert torch.equal(ck["model"][name + ".running_var"], model.state_dict()[name + ".running_var"])
    # a fine-tune of that checkpoint keeps them frozen too (their statistics are still not real)
    train(small(1, f"model.init='{tmp_path / 'a' / 'last.pt'}'", "run.max_steps=1"), tmp_path / "c", progress=False)
    ck2 = torch.load(tmp_path / "c" / "last.pt", weights_only=False)
    assert ck2["frozen_bn"] == folded and ck2["step"] == 1
    assert torch.equal(ck2["model"][name + ".running_var"], model.state_dict()[name + ".running_var"])
    (tmp_path / "bad.onnx").write_bytes(b"not onnx")
    with pytest.raises(ValueError, match="model.init = '.*bad.onnx': .*bad.onnx: not a readable ONNX file"):
        train(small(1, f"model.init='{tmp_path / 'bad.onnx'}'"), tmp_path / "b", progress=False)


def test_folding_batch_norms_keeps_the_function_and_matches_the_exported_file(tmp_path):
    """fold_batchnorms leaves the network's eval-mode maps as they were and folds the batch norms
    that the exporter folds (those load_onnx_weights reads back as folded), to the same values."""
    from tplsd.train.export import export_onnx, fold_batchnorms, load_onnx_weights
    from tplsd.train.models import create_model

    torch.manual_seed(0)
    model = create_model("mobile-mlsd", input_size=64).eval()
    for m in model.modules():  # statistics far from the identity, so that folding matters
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0), m.weight.data.uniform_(0.5, 1.5)
    export_onnx(model, tmp_path / "m.onnx")
    x = torch.rand(1, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        before = model(x)
        folded = fold_batchnorms(model)
        after = model(x)
    assert all(torch.allclose(before[k], after[k], atol=1e-4, rtol=1e-4) for k in before)
    back = create_model("mobile-mlsd", input_size=64).eval()
    assert load_onnx_weights(back, tmp_path / "m.onnx") == folded
    mine, theirs = model.state_dict(), back.state_dict()
    assert all(torch.allclose(mine[k].float(), theirs[k].float(), atol=1e-5) for k in mine)


def test_quantizing_modules_keeps_the_rest_float_the_spec_and_the_maps_close(tmp_path):
    """quantize_onnx puts the convolutions of the modules named, and those alone, in 8 bits (the
    encoder stays float), keeps the spec, and the maps stay close to the float file's;
    load_onnx_weights reads the quantized file back (its weights within half a step of the float
    ones, the float modules exact); a module with no convolution or no images is an error."""
    import onnx

    from tplsd.train.export import export_onnx, load_onnx_weights
    from tplsd.train.quantize import quantize_onnx
    from tplsd.train.models import create_model

    torch.manual_seed(0)
    model = create_model("mobile-mlsd", input_size=64).eval()
    for m in model.modules():  # batch norms of their own (the exporter shares equal initializers)
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0), m.weight.data.uniform_(0.5, 1.5)
    export_onnx(model, tmp_path / "m.onnx", family="q", decode={"threshold": 0.3})
    # the export names the modules (quantize_onnx reads them) but not this machine's paths: its bytes are the model's
    raw = (tmp_path / "m.onnx").read_bytes()
    assert b"pkg.torch.onnx.name_scopes" in raw and b"pkg.torch.onnx.stack_trace" not in raw
    assert os.path.dirname(export_onnx.__code__.co_filename).encode() not in raw
    paths = []
    for i in range(3):
        img, _ = picture(90 + 10 * i, 80)
        paths.append(tmp_path / f"{i}.png")
        Image.fromarray(img).save(paths[-1])
    nodes = quantize_onnx(tmp_path / "m.onnx", tmp_path / "q.onnx", ["decoder", "root_head.1"], paths)
    graph = onnx.load(str(tmp_path / "q.onnx")).graph
    made = {o: n for n in graph.node for o in n.output}
    quantized = {n.name for n in graph.node if n.op_type == "Conv" and n.input[1] in made
                 and made[n.input[1]].op_type == "DequantizeLinear"}
    assert quantized == set(nodes) and len(nodes) == 9  # block12-15's two convs each, root_head.1's
    scopes = {n.name: {p.key: p.value for p in n.metadata_props}["pkg.torch.onnx.name_scopes"] for n in graph.node
              if n.op_type == "Conv"}
    assert all("model.decoder." in scopes[n] or "model.root_head.1" in scopes[n] for n in nodes)
    assert not any("model.encoder." in scopes[n] for n in quantized)
    det, ref = tplsd.Detector(tmp_path / "q.onnx"), tplsd.Detector(tmp_path / "m.onnx")
    assert det.spec == ref.spec and det.spec["decode"]["threshold"] == 0.3
    img, _ = picture()
    got, want = det.run(img), ref.run(img)
    for k in ("root", "disp", "line"):
        err = np.abs(got[k] - want[k]).max() / (np.abs(want[k]).max() + 1e-9)
        assert 0 < err < 0.05, (k, err)  # changed (quantized), and by little
    back, exact = create_model("mobile-mlsd", input_size=64), create_model("mobile-mlsd", input_size=64)
    assert load_onnx_weights(back, tmp_path / "q.onnx") == load_onnx_weights(exact, tmp_path / "m.onnx")
    b, e = back.state_dict(), exact.state_dict()
    w = "decoder.block13.conv1.0.weight"
    step = e[w].abs().flatten(1).amax(1) / 63  # 7-bit symmetric, per output channel
    assert not torch.equal(b[w], e[w]) and bool(((b[w] - e[w]).abs().flatten(1).amax(1) <= step / 2 + 1e-7).all())
    assert all(torch.equal(b[k], e[k]) for k in e if k.startswith("encoder."))
    # Percentile ranges (the default) cut the ends of each activation's values: never wider than its whole range.
    quantize_onnx(tmp_path / "m.onnx", tmp_path / "mm.onnx", ["decoder", "root_head.1"], paths, calibration="minmax")

    def activation_scales(path):
        g = onnx.load(str(path)).graph
        init = {t.name: onnx.numpy_helper.to_array(t) for t in g.initializer}
        return {n.input[0]: float(init[n.input[1]]) for n in g.node
                if n.op_type == "QuantizeLinear" and n.input[0] not in init}

    pct, whole = activation_scales(tmp_path / "q.onnx"), activation_scales(tmp_path / "mm.onnx")
    assert pct.keys() == whole.keys() and len(pct) >= 9
    assert all(pct[k] <= whole[k] * (1 + 1e-6) for k in pct) and any(pct[k] < whole[k] * 0.999 for k in pct)
    with pytest.raises(ValueError, match="calibration 'kl': one of percentile, minmax"):
        quantize_onnx(tmp_path / "m.onnx", tmp_path / "x.onnx", ["decoder"], paths, calibration="kl")
    with pytest.raises(ValueError, match="no convolution in module.*'nope'"):
        quantize_onnx(tmp_path / "m.onnx", tmp_path / "x.onnx", ["decoder", "nope"], paths)
    # the convolutions export.cpu_rewrites wrote (line_head.1 as a depthwise one and a sum) stay float
    line = quantize_onnx(tmp_path / "m.onnx", tmp_path / "l.onnx", ["line_head"], paths)
    assert len(line) == 1 and "model.line_head.0" in scopes[line[0]]
    with pytest.raises(ValueError, match="calibration images"):
        quantize_onnx(tmp_path / "m.onnx", tmp_path / "x.onnx", ["decoder"], [])
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="calibration image .*bad.png"):
        quantize_onnx(tmp_path / "m.onnx", tmp_path / "x.onnx", ["decoder"], [paths[0], tmp_path / "bad.png"])


def test_cli_quantize(tmp_path, capsys):
    """tplsd quantize: the modules given, calibrated on --count of the images (evenly spaced in name
    order, folders searched), the spec kept; bad input is a message and status 2, never a traceback."""
    from tplsd.train.export import export_onnx
    from tplsd.train.models import create_model
    from tplsd.train.quantize import evenly_spaced

    torch.manual_seed(0)
    export_onnx(create_model("mobile-mlsd", input_size=64).eval(), tmp_path / "m.onnx", family="q")
    (tmp_path / "imgs" / "sub").mkdir(parents=True)
    for i in range(5):
        img, _ = picture(80 + 7 * i, 70)
        Image.fromarray(img).save(tmp_path / "imgs" / ("sub" if i % 2 else "") / f"{i}.png")
    assert evenly_spaced(list("abcde"), 2) == ["a", "c"] and evenly_spaced(list("abc"), 3) == list("abc")
    out = tmp_path / "q.onnx"
    assert main(["quantize", str(tmp_path / "m.onnx"), str(out), str(tmp_path / "imgs"), "--count", "2",
                 "--modules", "decoder,root_head.1"]) == 0
    printed = capsys.readouterr()
    assert "9 convolutions of decoder, root_head.1 in 8 bits, calibrated (percentile) on 2 images" in printed.err
    assert printed.out == ""  # ONNX Runtime's own prints stay out of stdout
    assert tplsd.Detector(out).spec == tplsd.Detector(tmp_path / "m.onnx").spec
    assert main(["quantize", str(tmp_path / "m.onnx"), str(tmp_path / "mm.onnx"), str(tmp_path / "imgs"), "--count",
                 "2", "--modules", "decoder,root_head.1", "--calibration", "minmax"]) == 0
    assert "calibrated (minmax) on 2 images" in capsys.readouterr().err
    assert (tmp_path / "mm.onnx").read_bytes() != out.read_bytes()
    args = [str(tmp_path / "m.onnx"), str(tmp_path / "x.onnx")]
    assert main(["quantize", *args, str(tmp_path / "imgs"), "--modules", "decoder,nope"]) == 2
    assert "no convolution in module(s) 'nope'" in capsys.readouterr().err
    assert main(["quantize", *args, str(tmp_path / "nowhere")]) == 2
    assert "no such file or folder: " + str(tmp_path / "nowhere") in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["quantize", *args, str(tmp_path / "empty")]) == 2
    assert "no images found" in capsys.readouterr().err
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    assert main(["quantize", str(tmp_path / "junk.onnx"), str(tmp_path / "x.onnx"), str(tmp_path / "imgs")]) == 2
    assert "junk.onnx: not a readable ONNX file" in capsys.readouterr().err
    (tmp_path / "bad.png").write_bytes(b"not an image")
    assert main(["quantize", *args, str(tmp_path / "bad.png")]) == 2
    assert "calibration image " in capsys.readouterr().err
    assert main(["quantize", str(tmp_path / "missing.onnx"), str(tmp_path / "x.onnx"), str(tmp_path / "imgs")]) == 2
    assert "missing.onnx" in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()


def test_deformable_layers_factor_through_a_projection(tmp_path):
    """reduce_deformables: at full rank the network with projected deformable inputs computes what
    the full one does; at a lower rank, the factoring in the norm of the measured inputs keeps the
    two filter banks closer on those inputs than the plain one does (it is the best there); and
    model.init from a checkpoint or from its exported file gives the same start and the same
    batch norms to keep frozen."""
    from tplsd.train.export import export_onnx
    from tplsd.train.models import Deformable, create_model, deformable_moments, reduce_deformables
    from tplsd.train.trainer import init_weights

    torch.manual_seed(0)
    full = create_model("tiny", input_size=64, head=8).eval()
    for m in full.modules():  # trained-looking offsets and statistics
        if isinstance(m, Deformable):
            m.offset.weight.data.normal_(0, 0.05)
        if isinstance(m, torch.nn.BatchNorm2d):  # (distinct, so that the exporter shares no initializer)
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0), m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    x = torch.rand(4, 3, 64, 64)
    cin = full.disp_head[0][0].conv.weight.shape[1]
    exact = create_model("tiny", input_size=64, head=8, deform_in=cin).eval()
    reduce_deformables(full, exact)
    with torch.no_grad():
        a, b = full(x), exact(x)
    assert all(torch.allclose(a[k], b[k], atol=1e-4, rtol=1e-4) for k in a)

    moments = deformable_moments(full, [x[:2], x[2:]])
    assert sorted(moments) == ["disp_head.0.0", "root_head.0.0"] and moments["disp_head.0.0"].shape == (cin, cin)
    feats = {}
    hooks = [m.register_forward_pre_hook(lambda mod, args, n=n: feats.__setitem__(n, args[0]))
             for n, m in full.named_modules() if isinstance(m, Deformable)]
    with torch.no_grad():
        full(x)
    for h in hooks:
        h.remove()

    def error(reduced):  # the stacked, unit-norm filter banks' error on the measured inputs
        total = 0.0
        for n, src in full.named_modules():
            if not isinstance(src, Deformable):
                continue
            dst = dict(reduced.named_modules())[n]
            f = feats[n]
            for w_full, w_red in ((src.conv.weight, dst.conv.weight), (src.offset.weight, dst.offset.weight)):
                want = torch.nn.functional.conv2d(f, w_full, padding=1)
                got = torch.nn.functional.conv2d(dst.reduce(f), w_red, padding=1)
                total += float(((want - got) ** 2).sum() / w_full.norm() ** 2)
        return total

    plain, measured = (create_model("tiny", input_size=64, head=8, deform_in=4).eval() for _ in range(2))
    with torch.no_grad():
        reduce_deformables(full, plain)
        reduce_deformables(full, measured, moments)
        assert error(measured) < 0.9 * error(plain)
    with pytest.raises(ValueError, match="differ in deform_in alone"):
        reduce_deformables(full, create_model("tiny", input_size=64, head=4, deform_in=4))

    torch.save({"model": full.state_dict(), "config": {}}, tmp_path / "f.pt")
    export_onnx(full, tmp_path / "f.onnx")
    starts = {}
    for name in ("f.pt", "f.onnx"):
        m = create_model("tiny", input_size=64, head=8, deform_in=4)
        frozen = init_weights(m, tmp_path / name, lambda: [x[:2], x[2:]])
        with torch.no_grad():
            starts[name] = (frozen, m.eval()(x))
    assert starts["f.pt"][0] == starts["f.onnx"][0] and "root_head.1.1" in starts["f.pt"][0]
    assert all(torch.allclose(starts["f.pt"][1][k], starts["f.onnx"][1][k], atol=1e-4) for k in a)
    # train() factors with the moments of its own first training samples
    train(small(1, f"model.init='{tmp_path / 'f.pt'}'", "model.options.head=8", "model.options.deform_in=4",
                "run.max_steps=1"), tmp_path / "t", progress=False)
    ck = torch.load(tmp_path / "t" / "last.pt", weights_only=False)
    assert ck["model"]["disp_head.0.0.reduce.weight"].shape == (4, cin, 1, 1) and ck["frozen_bn"] == starts["f.pt"][0]
    # a file that already has the projection loads as it is
    torch.save({"model": measured.state_dict(), "config": {}}, tmp_path / "r.pt")
    again = create_model("tiny", input_size=64, head=8, deform_in=4)
    assert init_weights(again, tmp_path / "r.pt") == []
    assert all(torch.equal(v, measured.state_dict()[k]) for k, v in again.state_dict().items())
    # one with a projection of another width is factored again, through its projection: from the full-rank one
    # (`exact`) the same start as from the network without a projection
    outs = []
    with torch.no_grad():
        for src in (full, exact):
            narrower = create_model("tiny", input_size=64, head=8, deform_in=2).eval()
            reduce_deformables(src, narrower, moments)
            outs.append(narrower(x))
    assert all(torch.allclose(outs[0][k], outs[1][k], atol=1e-4, rtol=1e-4) for k in a)
    narrower = create_model("tiny", input_size=64, head=8, deform_in=2)
    frozen = init_weights(narrower, tmp_path / "r.pt", lambda: [x[:2], x[2:]])
    assert narrower.disp_head[0][0].reduce.weight.shape == (2, cin, 1, 1) and "root_head.1.1" in frozen
    with torch.no_grad():
        measured_moments = deformable_moments(measured, [x[:2], x[2:]])
        assert sorted(measured_moments) == sorted(moments)  # of the whole input, not of the projection
        direct = create_model("tiny", input_size=64, head=8, deform_in=2).eval()
        reduce_deformables(measured, direct, measured_moments)
        got, want = narrower.eval()(x), direct(x)
    assert all(torch.allclose(got[k], want[k], atol=1e-4, rtol=1e-4) for k in a)


def test_the_decoder_factors_through_narrower_convs(tmp_path, monkeypatch):
    """factor_decoder: at full rank the factored decoder computes what the full one does; at a
    lower rank the fitting steps bring its output closer to the full one's; model.init from a
    checkpoint or from its exported file gives the same start and the same frozen batch norms
    (renamed to the factored convs' own), and a file already factored loads as it is."""
    from tplsd.train.export import export_onnx, load_onnx_weights
    from tplsd.train.models import create_model, factor_decoder
    from tplsd.train import trainer
    from tplsd.train.trainer import init_weights

    monkeypatch.setattr(trainer, "FACTOR_STEPS", 10)  # the fit itself is checked above it
    torch.manual_seed(0)
    full = create_model("mobile-mlsd", input_size=64).eval()
    for m in full.modules():  # trained-looking, distinct statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0), m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    x = torch.rand(4, 3, 64, 64) * 2 - 1
    exact = create_model("mobile-mlsd", input_size=64, decoder_rank=[128, 64, 64, 64]).eval()
    before, after = factor_decoder(full, exact, [x[:2], x[2:]])
    assert before == after and before < 1e-8
    with torch.no_grad():
        a, b = full(x), exact(x)
    assert all(torch.allclose(a[k], b[k], atol=1e-4, rtol=1e-4) for k in a)

    narrow = create_model("mobile-mlsd", input_size=64, decoder_rank=[16, 8, 0, 8]).eval()
    before, after = factor_decoder(full, narrow, [x[:2], x[2:]], steps=200)
    assert 0 < after < 0.8 * before
    assert narrow.decoder.block13.conv1[0].weight.shape == (16, 128, 3, 3)
    assert narrow.decoder.block15.conv1[0].weight.shape == (64, 64, 3, 3)  # rank 0: left at full rank
    with pytest.raises(ValueError, match="needs a network without decoder_rank"):
        factor_decoder(full, create_model("mobile-mlsd", input_size=64, decoder_rank=[16, 8, 0, 8], head=8), [x])
    with pytest.raises(ValueError, match="four ranks"):
        create_model("mobile-mlsd", decoder_rank=[16, 8])
    with pytest.raises(ValueError, match="four ranks"):
        create_model("mobile-mlsd", decoder_rank=[16, 8, 0, 65])
    with pytest.raises(ValueError, match="only M-LSD's decoder"):
        create_model("mobile", decoder_rank=[16, 8, 8, 8])

    torch.save({"model": full.state_dict(), "config": {}}, tmp_path / "f.pt")
    export_onnx(full, tmp_path / "f.onnx")
    starts = {}
    for name in ("f.pt", "f.onnx"):
        m = create_model("mobile-mlsd", input_size=64, decoder_rank=[16, 8, 0, 8])
        frozen = init_weights(m, tmp_path / name, lambda count=32: [x[:2], x[2:]][: max(1, count // 32)])
        with torch.no_grad():
            starts[name] = (sorted(frozen), m.eval()(x))
    assert starts["f.pt"][0] == starts["f.onnx"][0]
    assert "decoder.block13.conv1.2" in starts["f.pt"][0] and "decoder.block15.conv1.1" in starts["f.pt"][0]
    assert all(torch.allclose(starts["f.pt"][1][k], starts["f.onnx"][1][k], atol=1e-4) for k in a)
    with pytest.raises(ValueError, match="needs input images"):
        init_weights(create_model("mobile-mlsd", input_size=64, decoder_rank=[16, 8, 0, 8]), tmp_path / "f.pt")
    # a factored file, checkpoint or exported, loads as it is
    torch.save({"model": narrow.state_dict(), "config": {}}, tmp_path / "n.pt")
    export_onnx(narrow, tmp_path / "n.onnx")
    for name in ("n.pt", "n.onnx"):
        again = create_model("mobile-mlsd", input_size=64, decoder_rank=[16, 8, 0, 8])
        init_weights(again, tmp_path / name)
        with torch.no_grad():
            got, want = again.eval()(x), narrow(x)
        assert all(torch.allclose(got[k], want[k], atol=1e-4) for k in want), name
    assert load_onnx_weights(create_model("mobile-mlsd", input_size=64, decoder_rank=[16, 8, 0, 8]), tmp_path / "n.onnx")


def test_the_packaged_model_loads_for_fine_tuning():
    """The default model's ONNX file rebuilds its network (MODEL_CARD.md) exactly: its maps are the detector's."""
    from tplsd.train.export import load_onnx_weights
    from tplsd.train.models import create_model

    det = tplsd.Detector(tplsd.default_model_path())
    model = create_model("mobile-mlsd", input_size=352, deform_in=16)
    load_onnx_weights(model, tplsd.default_model_path())
    img = (np.random.default_rng(1).random((240, 300, 3)) * 255).astype(np.uint8)
    with torch.no_grad():
        o = model.eval()(torch.from_numpy(det.preprocess(img)))
    r = det.run(img)
    assert max(float(np.abs(o[k].numpy() - r[k]).max() / (np.abs(r[k]).max() + 1e-9)) for k in r) < 1e-4


def test_cli_train_and_export(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--config", "tiny", "--out", str(out), "--val", "synth"]
    for s in SMALL + ["optim.epochs=1"]:
        args += ["--set", s]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["sAP10"] >= 0
    assert main(["export", str(out / "last.pt"), str(tmp_path / "m.onnx"), "--input-size", "64", "--threshold", "0.2"]) == 0
    assert not (tmp_path / "m.onnx.data").exists()  # one self-contained file, no stale weights beside it
    det = tplsd.Detector(tmp_path / "m.onnx")
    assert det.input_size == (64, 64) and det.spec["decode"]["threshold"] == 0.2 and det.spec["family"] == "tplsd-tiny"
    model, _ = load_checkpoint(out / "last.pt")
    img = (np.random.default_rng(0).random((50, 70, 3)) * 255).astype(np.uint8)
    model.cfg.input_size = 64
    with torch.no_grad():
        o = model(torch.from_numpy(det.preprocess(img)))
    r = det.run(img)
    assert max(float(np.abs(o[k].numpy() - r[k]).max()) for k in ("root", "disp", "line")) < 1e-4
    assert main(["export", str(out / "last.pt"), str(tmp_path / "c.onnx"), "--calibrate", "--dedupe", "1.5",
                 "--length-scale", "2", "--snap-px", "3", "--extend-min-line", "0.5", "--trim-min-line", "0.5",
                 "--merge-px", "2", "--align-px", "1.5", "--edge-px", "0.4", "--edge-extend-px", "1.5"]) == 0
    d = tplsd.Detector(tmp_path / "c.onnx").spec["decode"]
    assert 0 < d["threshold"] < 1 and "calibrated threshold" in capsys.readouterr().err
    assert d["dedupe"] == 1.5 and d["length_scale"] == 2.0
    # the flags given, and the rest of the group at its default
    assert d["refine"] == {"align_px": 1.5, "snap_px": 3.0, "extend_min_line": 0.5, "trim_min_line": 0.5,
                           "merge_px": 2.0, "merge_weight": pytest.approx(0.2), "edge_px": pytest.approx(0.4),
                           "edge_extend_px": 1.5}
    # A checkpoint written before the targets, decode.dedupe and decode.length_scale existed still
    # loads; so does one whose [decode] names the refinements as they were named before they were grouped.
    ck = torch.load(out / "last.pt", weights_only=False)
    del ck["config"]["targets"], ck["config"]["decode"]["dedupe"], ck["config"]["decode"]["refine"]
    del ck["config"]["decode"]["length_scale"]
    torch.save(ck, tmp_path / "old.pt")
    _, cfg = load_checkpoint(tmp_path / "old.pt")
    assert cfg["targets"] == DEFAULTS["targets"] and cfg["decode"] == DEFAULTS["decode"]
    ck["config"]["decode"].update(snap=3.0, extend=0.5, trim=0.25, merge=2.0, merge_weight=0.3)
    torch.save(ck, tmp_path / "old-names.pt")
    _, cfg = load_checkpoint(tmp_path / "old-names.pt")
    assert cfg["decode"]["refine"] == {"align_px": 0.0, "snap_px": 3.0, "extend_min_line": 0.5, "trim_min_line": 0.25,
                                       "merge_px": 2.0, "merge_weight": 0.3, "edge_px": 0.0, "edge_extend_px": 0.0}
    # errors name the problem
    assert main(["train", "--config", "nope"]) == 2
    assert "neither a file nor a bundled config" in capsys.readouterr().err
    assert main(["train", "--config", "tiny", "--resume", str(tmp_path / "missing.pt")]) == 2
    assert main(["export", str(tmp_path / "m.onnx"), str(tmp_path / "x.onnx")]) == 2
    assert "not a" in capsys.readouterr().err


def test_dynamic_export_runs_any_batch_and_size(tmp_path):
    import onnxruntime as ort

    from tplsd.train.export import export_onnx
    from tplsd.train.models import create_model

    for name, options in (("tiny", {}), ("hg", {}), ("mobile-mlsd", {"deform_in": 8})):  # the last: all of cpu_rewrites
        m = create_model(name, input_size=64, **options).eval()
        export_onnx(m, tmp_path / f"{name}.onnx", dynamic=True)
        sess = ort.InferenceSession(str(tmp_path / f"{name}.onnx"))
        for shape in [(1, 3, 64, 64), (2, 3, 96, 128)]:
            x = torch.rand(*shape)
            r = sess.run(None, {"image": x.numpy()})
            with torch.no_grad():
                o = m(x)
            assert all(np.abs(o[k].numpy() - v).max() < 1e-4 for k, v in zip(("root", "disp", "line"), r))
            assert r[0].shape[-2:] == (shape[2] // m.cfg.stride, shape[3] // m.cfg.stride)


def test_two_gloo_processes_train_on_cpu(tmp_path):
    """torchrun with two CPU processes (DistributedDataParallel, gloo): both train, rank 0 writes."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "tplsd",
           "train", "--config", "tiny", "--out", str(tmp_path), "--val", ""]
    for s in SMALL + ["optim.epochs=1", "run.threads=1"]:
        cmd += ["--set", s]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    log = [json.loads(l) for l in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert log[0]["kind"] == "start" and log[0]["world_size"] == 2
    # 8 scenes, 2 processes, 4 per batch: one step, each process on its own half
    assert [e["step"] for e in log if e["kind"] == "train"] == [1]
    ck = torch.load(tmp_path / "last.pt", weights_only=False)
    assert ck["step"] == 1
