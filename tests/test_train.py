"""The training package: networks, losses, export, and a short learning run on CPU."""

import numpy as np
import pytest
from PIL import Image, ImageDraw

import tplsd
import tplsd.metrics as M
from conftest import require
from tplsd import _core

torch = require("torch")
require("torchvision")
require("onnx")

from tplsd.train.export import export_onnx  # noqa: E402
from tplsd.train.losses import direction_loss, displacement_loss, tplsd_loss, weighted_bce  # noqa: E402
from tplsd.train.models import VARIANTS, count_parameters, create_model  # noqa: E402


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_variant_gives_maps_at_its_stride(name):
    m = create_model(name, input_size=64).eval()
    with torch.no_grad():
        o = m(torch.rand(2, 3, 64, 64))
    s = 64 // m.cfg.stride
    assert m.cfg.stride == {"hourglass": 4, "mobile": 2}.get(m.cfg.arch, 1)
    assert {k: tuple(v.shape) for k, v in o.items()} == {"root": (2, 1, s, s), "disp": (2, 4, s, s), "line": (2, 1, s, s)}
    assert 0 < float(o["root"].min()) and float(o["root"].max()) < 1


def test_fast_deformable_conv_equals_torchvision():
    """Training uses a grid_sample formulation; eval and export use torchvision's op."""
    from torchvision.ops import deform_conv2d

    from tplsd.train.models import deform_conv3x3

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 5, 13, 17, generator=g, requires_grad=True)
    off = (torch.randn(2, 18, 13, 17, generator=g) * 3).requires_grad_()  # reaches outside the image too
    mask = torch.rand(2, 9, 13, 17, generator=g).requires_grad_()
    w = torch.randn(4, 5, 3, 3, generator=g, requires_grad=True)
    ref = deform_conv2d(x, off, w, padding=1, mask=mask)
    ours = deform_conv3x3(x, off, mask, w)
    assert float((ref - ours).abs().max().detach()) < 1e-4 * float(ref.abs().max().detach())
    gr = torch.autograd.grad(ref.square().sum(), [x, off, mask, w])
    go = torch.autograd.grad(ours.square().sum(), [x, off, mask, w])
    for name, a, b in zip(["input", "offset", "mask", "weight"], gr, go):
        err = (a - b).abs() / a.abs().max()
        # bilinear sampling has no derivative at integer positions; elsewhere they agree
        assert float((err > 1e-4).float().mean()) < 1e-3, name
        assert float(err.median()) < 1e-6, name
    m = create_model("tiny", input_size=32)
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        train_out = m.train()(x)  # batch-norm statistics differ between modes; compare the heads' deform path
        d = m.disp_head[0][0]
        feat = torch.rand(1, d.conv.in_channels, 16, 16)
        assert torch.allclose(d.train()(feat), d.eval()(feat), atol=1e-5)
    assert train_out["disp"].shape == (1, 4, 32, 32)


@pytest.mark.parametrize("ablation", [dict(lsb=False), dict(fam=False), dict(mcm=False), dict(lsb=False, fam=False, mcm=False)])
def test_ablations_build_and_run(ablation):
    full, m = create_model("tiny", input_size=64), create_model("tiny", input_size=64, **ablation)
    with torch.no_grad():
        o = m.eval()(torch.rand(1, 3, 64, 64))
    assert o["disp"].shape == (1, 4, 64, 64)
    assert count_parameters(m) < count_parameters(full)
    if not ablation.get("lsb", True):
        assert torch.all(o["line"] == 1)  # no line branch: PFM passes the root map through


def test_losses():
    t = tplsd.encode(np.array([[10, 10, 40, 20]], np.float32), (64, 64), (64, 64))
    tg = {k: torch.from_numpy(t[k])[None] for k in ("root", "disp", "disp_mask", "line")}
    perfect = {"root": tg["root"][:, None].clamp(1e-4, 1 - 1e-4), "disp": tg["disp"].clone(),
               "line": tg["line"][:, None].clamp(1e-4, 1 - 1e-4)}
    assert float(displacement_loss(perfect["disp"], tg["disp"], tg["disp_mask"])) == 0.0
    # Outside the 5x5 windows displacements are free.
    off = perfect["disp"].clone()
    off[..., 0, 0] += 100
    assert float(displacement_loss(off, tg["disp"], tg["disp_mask"])) == 0.0
    worse = dict(perfect, root=torch.full_like(perfect["root"], 0.5))
    assert float(tplsd_loss(worse, tg)["total"]) > float(tplsd_loss(perfect, tg)["total"])
    parts = tplsd_loss(worse, tg, w_root=1, w_disp=0, w_line=0)
    assert float(parts["total"]) == pytest.approx(float(parts["root"]))
    # The positive weight keeps sparse positives from being ignored.
    pred = torch.full((1, 1, 32, 32), 0.01)
    target = torch.zeros(1, 1, 32, 32)
    target[0, 0, 5, 5] = 1
    assert float(weighted_bce(pred, target)) > 3 * float(torch.nn.functional.binary_cross_entropy(pred, target))


def test_direction_loss_is_the_sine_of_each_segments_turn():
    t = tplsd.encode(np.array([[10, 10, 40, 10]], np.float32), (64, 64), (64, 64))
    disp, mask = torch.from_numpy(t["disp"])[None], torch.from_numpy(t["disp_mask"])[None]
    assert float(mask.sum()) > 0
    assert float(direction_loss(disp, disp, mask)) == pytest.approx(0.0, abs=1e-6)
    # Neither the predicted length nor the order of the ends counts: only the direction.
    swapped = torch.cat([disp[:, 2:4], disp[:, 0:2]], 1)
    assert float(direction_loss(swapped * 0.5, disp, mask)) == pytest.approx(0.0, abs=1e-6)
    # Turning every predicted segment by 10 degrees about its start costs sin(10 degrees).
    a = np.deg2rad(10.0)
    v = disp[:, 2:4] - disp[:, 0:2]
    rot = torch.stack([v[:, 0] * np.cos(a) - v[:, 1] * np.sin(a), v[:, 0] * np.sin(a) + v[:, 1] * np.cos(a)], 1)
    turned = torch.cat([disp[:, 0:2], disp[:, 0:2] + rot], 1)
    assert float(direction_loss(turned, disp, mask)) == pytest.approx(np.sin(a), rel=1e-4)
    # Off the mask nothing counts; in the total it enters with its weight only when asked for.
    assert float(direction_loss(turned, disp, torch.zeros_like(mask))) == 0.0
    tg = {k: torch.from_numpy(t[k])[None] for k in ("root", "disp", "disp_mask", "line")}
    out = {"root": tg["root"][:, None].clamp(1e-4, 1 - 1e-4), "disp": turned,
           "line": tg["line"][:, None].clamp(1e-4, 1 - 1e-4)}
    plain, directed = tplsd_loss(out, tg), tplsd_loss(out, tg, w_direction=3.0)
    assert "direction" not in plain
    assert float(directed["total"] - plain["total"]) == pytest.approx(3.0 * np.sin(a), rel=1e-4)


@pytest.mark.parametrize("name,options", [("tiny", {}), ("lite", {}), ("res34", {}), ("hg", {}), ("mobile", {}),
                                          ("mobile-mlsd", {}), ("mobile-mlsd", {"deform_in": 8})])
def test_exported_model_runs_from_rust_like_pytorch(name, options, tmp_path):
    torch.manual_seed(0)
    m = create_model(name, input_size=128, **options).eval()
    spec = export_onnx(m, tmp_path / "m.onnx", family=f"tplsd-{name}")
    det = tplsd.Detector(tmp_path / "m.onnx")  # everything from the metadata
    assert det.spec == spec and det.input_size == (128, 128)
    img = (np.random.default_rng(0).random((100, 150, 3)) * 255).astype(np.uint8)
    x = det.preprocess(img)
    with torch.no_grad():
        o = m(torch.from_numpy(x))
    r = det.run(img)
    for k in ("root", "disp", "line"):
        assert np.abs(o[k].numpy() - r[k]).max() < 1e-4, k


def test_export_rewrites_what_onnx_runtime_runs_slowly(tmp_path):
    """export_onnx's cpu_rewrites on the packaged network's shape (mobile-mlsd with projections): the
    heads' 3x3 convolutions to one channel become depthwise ones and a sum, the projections of a
    concatenation one convolution per part, the batch norms after the DeformConvs fold into them;
    the file keeps every exported weight under its name, so it loads back for fine-tuning and
    computes what the network does, and nothing is left to rewrite."""
    import onnx

    from tplsd.train.export import cpu_rewrites, load_onnx_weights

    torch.manual_seed(0)
    m = create_model("mobile-mlsd", input_size=64, deform_in=8).eval()
    for mod in m.modules():  # trained-looking statistics, so that a wrong fold would show
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5), mod.running_var.uniform_(0.5, 2.0), mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    export_onnx(m, tmp_path / "m.onnx")
    g = onnx.load(tmp_path / "m.onnx").graph
    ops = {n.output[0]: n.op_type for n in g.node}
    names = [n.name for n in g.node]
    assert sum(x.endswith("/depthwise") for x in names) == 2  # line_head.1, root_head.3
    assert sum(x.endswith("/split") for x in names) == 2  # the two projections of features and line map
    deform = [n for n in g.node if n.op_type == "DeformConv"]
    assert len(deform) == 2 and all(n.input[3].endswith("/folded_bias") for n in deform)
    assert not any(n.op_type == "BatchNormalization" and ops.get(n.input[0]) == "DeformConv" for n in g.node)
    assert cpu_rewrites(onnx.load(tmp_path / "m.onnx")) == 0
    weights = {t.name for t in g.initializer}
    assert {f"model.{k}" for k in ("line_head.1.weight", "root_head.3.weight", "root_head.0.0.reduce.weight",
                                   "disp_head.0.1.running_var")} <= weights
    again = create_model("mobile-mlsd", input_size=64, deform_in=8).eval()
    load_onnx_weights(again, tmp_path / "m.onnx")
    det = tplsd.Detector(tmp_path / "m.onnx")
    img = (np.random.default_rng(2).random((70, 90, 3)) * 255).astype(np.uint8)
    x = torch.from_numpy(det.preprocess(img))
    with torch.no_grad():
        want, back = m(x), again(x)
    r = det.run(img)
    for k in ("root", "disp", "line"):
        assert np.abs(want[k].numpy() - r[k]).max() < 1e-4 and torch.allclose(want[k], back[k], atol=1e-5), k


S = 96


def scenes(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = Image.fromarray(rng.normal(128, 12, (S, S, 3)).clip(0, 255).astype(np.uint8))
        draw, lines = ImageDraw.Draw(img), []
        while len(lines) < 5:
            x1, y1, x2, y2 = rng.uniform(8, S - 8, 4)
            if np.hypot(x2 - x1, y2 - y1) < 15:
                continue
            dark = rng.random() < 0.5
            color = tuple(int(v) for v in rng.integers(0, 80, 3) if dark) or tuple(int(v) for v in rng.integers(180, 255, 3))
            draw.line([(x1, y1), (x2, y2)], fill=color, width=2)
            lines.append([x1, y1, x2, y2])
        out.append((np.asarray(img), np.array(lines, np.float32)))
    return out


def sap10(model, x, data):
    model.eval()
    with torch.no_grad():
        o = model(x)
    preds = [{"filename": str(i), "lines": l, "scores": s} for i in range(len(data))
             for l, s in [tplsd.decode(o["root"][i, 0].numpy(), o["disp"][i].numpy(), o["line"][i, 0].numpy(), threshold=0.05)]]
    gts = [{"filename": str(i), "width": S, "height": S, "lines": l} for i, (_, l) in enumerate(data)]
    model.train()
    return M.sap(preds, gts)["sAP10"]


def test_tiny_learns_a_few_scenes_and_exports(tmp_path):
    """Overfits 4 generated scenes on CPU (~3 minutes): loss falls, sAP10 rises far above the
    untrained model's, and the exported model decodes to the same segments from Rust. The
    learning rate drops tenfold late, as in the paper's schedule: without it sAP10 oscillates."""
    torch.manual_seed(0)
    data = scenes(4)
    x = torch.from_numpy(np.concatenate([_core.preprocess(im, "tplsd", (S, S)) for im, _ in data]))
    tg = [tplsd.encode(l, (S, S), (S, S)) for _, l in data]
    targets = {k: torch.from_numpy(np.stack([t[k] for t in tg])) for k in ("root", "disp", "disp_mask", "line")}
    m = create_model("tiny", input_size=S)
    before = sap10(m, x, data)
    opt = torch.optim.Adam(m.parameters(), 5e-3)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [120], 0.1)
    losses = []
    for _ in range(200):
        loss = tplsd_loss(m(x), targets)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    after = sap10(m, x, data)
    assert losses[-1] < 0.2 * losses[0], (losses[0], losses[-1])
    assert after > before + 50, (before, after)

    m.eval()
    export_onnx(m, tmp_path / "tiny.onnx")
    det = tplsd.Detector(tmp_path / "tiny.onnx")
    img = data[0][0]
    with torch.no_grad():
        o = m(torch.from_numpy(det.preprocess(img)))
    ours = tplsd.decode(o["root"][0, 0].numpy(), o["disp"][0].numpy(), o["line"][0, 0].numpy())
    r = det(img)
    assert len(r) == len(ours[0]) >= 3
    np.testing.assert_allclose(r.lines, ours[0], atol=1e-3)
    np.testing.assert_allclose(r.scores, ours[1], atol=1e-5)


def test_mobile_encoder_loads_mlsd_tiny_and_exports_with_deformconv(mlsd_dir, tmp_path):
    """The `mobile` network takes M-LSD tiny's MobileNetV2 weights (REFERENCE 2b): every encoder
    tensor from the .pth, the 4-channel first conv fed RGB normalised as x / 127.5 - 1 plus the
    constant channel; it exports with DeformConv and the `mobile` preprocessing in its spec."""
    import onnx

    from tplsd.train.models import MobileEncoder, load_mobile_encoder

    m = create_model("mobile", input_size=128).eval()
    state = torch.load(mlsd_dir / "mlsd_tiny_512_fp32.pth", map_location="cpu", weights_only=True)
    assert load_mobile_encoder(m, mlsd_dir / "mlsd_tiny_512_fp32.pth") == len(m.encoder.features.state_dict())
    w = state["backbone.features.0.0.weight"]
    assert torch.equal(m.encoder.features[0][0].weight, w) and w.shape[1] == 4
    # the appended channel is M-LSD's channel of ones after its normalisation
    x = torch.rand(1, 3, 32, 32) * 2 - 1
    feats = m.encoder(x)
    assert [f.shape[1] for f in feats] == [16, 24, 32, 64] and MobileEncoder.ONES == pytest.approx(1 / 127.5 - 1)
    spec = export_onnx(m, tmp_path / "m.onnx")
    assert spec["family"] == "mobile" and spec["resize"] == "area" and spec["color"] == "rgb"
    assert spec["normalize"] == {"mean_std": {"mean": [0.5] * 3, "std": [0.5] * 3}}
    ops = {n.op_type for n in onnx.load(str(tmp_path / "m.onnx")).graph.node}
    assert "DeformConv" in ops
    with pytest.raises(ValueError, match="not M-LSD tiny"):
        bad = tmp_path / "bad.pth"
        torch.save({"backbone.features.0.0.weight": torch.zeros(1)}, bad)
        load_mobile_encoder(m, bad)


def _room(size):
    from pathlib import Path

    img = np.asarray(Image.open(Path(__file__).parents[1] / "examples" / "room.png").convert("RGB"))
    return img, torch.from_numpy(tplsd._core.preprocess(img, "mobile", (size, size)))


def _against_mlsd512(img, root, disp, mlsd512):
    """sAP10 of the segments decoded from M-LSD-style maps against the released M-LSD tiny 512's."""
    h, w = img.shape[:2]
    lines, scores = tplsd.decode(root, disp, spec="mlsd", threshold=0.1, min_length=10)
    lines = lines * np.array([w, h, w, h], np.float32) / root.shape[-1]
    ref = mlsd512.detect(img, threshold=0.1, min_length=10)
    assert len(ref) > 30
    return M.evaluate([{"filename": "room", "lines": lines, "scores": scores}],
                      [{"filename": "room", "lines": ref.lines, "width": w, "height": h}], metrics=["sap"])["sAP10"]


@pytest.mark.parametrize("same_pad", [True, False])
def test_mlsd_tiny_in_pytorch_is_the_released_mlsd_tiny(mlsd_dir, mlsd512, same_pad, tmp_path):
    """MlsdTiny (all 252 tensors of the .pth) is M-LSD tiny in PyTorch: on the example room its
    segments are the released ONNX M-LSD tiny 512's (as ground truth: sAP10 above 70) with
    TensorFlow's stride-2 padding, and mostly missed with PyTorch's (below 20; measured 86.1 and
    4.5). `mobile-mlsd` loads the same encoder and decoder (236 tensors), so its features are
    MlsdTiny's."""
    from tplsd.train.models import MlsdTiny, MobileEncoder, load_mobile_encoder

    pth = mlsd_dir / "mlsd_tiny_512_fp32.pth"
    tiny = MlsdTiny.load(pth)
    if not same_pad:  # the same weights in PyTorch's symmetric padding
        plain = MobileEncoder(same_pad=False)
        plain.load_state_dict(tiny.backbone.state_dict())
        tiny.backbone = plain.eval()
    img, x = _room(512)
    with torch.no_grad():
        maps = tiny(x)
    sap10 = _against_mlsd512(img, maps["root"][0, 0].numpy(), maps["disp"][0].numpy(), mlsd512)
    assert sap10 > 70 if same_pad else sap10 < 20
    m = create_model("mobile-mlsd", input_size=512, same_pad=same_pad).eval()
    assert load_mobile_encoder(m, pth) == len(m.encoder.features.state_dict()) + len(m.decoder.state_dict()) == 236
    with torch.no_grad():
        assert torch.allclose(m.decoder(m.encoder(x)), tiny.decoder(tiny.backbone(x)), atol=1e-5)
    headless = {k: v for k, v in torch.load(pth, map_location="cpu", weights_only=True).items() if "block16" not in k}
    torch.save(headless, tmp_path / "headless.pth")
    with pytest.raises(ValueError, match="headless.pth: not M-LSD tiny's weights"):
        MlsdTiny.load(tmp_path / "headless.pth")


def test_mlsd_tiny_teaches_at_a_scale_in_the_students_map_pixels(mlsd_dir, mlsd512):
    """MlsdTiny.maps reads a 256 x 256 input at 2x (what M-LSD tiny 512 sees) and returns maps at
    128 x 128 with displacements in those map pixels, endpoints in canonical order: the room's
    segments decoded from them are close to the released M-LSD tiny 512's (sAP10 above 50,
    measured 58.6), closer than from its plain reading at 256 (45.9)."""
    from tplsd.train.models import MlsdTiny

    tiny = MlsdTiny.load(mlsd_dir / "mlsd_tiny_512_fp32.pth")
    img, x = _room(256)
    with torch.no_grad():
        up, plain = tiny.maps(x, 2.0), tiny.maps(x)
    assert up["root"].shape == (1, 1, 128, 128) and up["disp"].shape == (1, 4, 128, 128)
    for maps in (up, plain):
        d = maps["disp"][0]
        assert bool(((d[0] < d[2]) | ((d[0] == d[2]) & (d[1] <= d[3]))).all())  # start left-most, or upper
    at2 = _against_mlsd512(img, up["root"][0, 0].numpy(), up["disp"][0].numpy(), mlsd512)
    at1 = _against_mlsd512(img, plain["root"][0, 0].numpy(), plain["disp"][0].numpy(), mlsd512)
    assert at2 > 50 and at2 > at1 + 10, (at2, at1)  # measured 58.6 and 45.9


def test_an_onnx_teacher_gives_its_dense_maps_in_the_students_map_pixels(mlsd_dir, mlsd512, tmp_path):
    """OnnxTeacher runs a tri-point ONNX file through tplsd.Detector (its own input size) and returns
    maps as MlsdTiny.maps does: 128 x 128 for a 256 x 256 batch, displacements in those map pixels,
    endpoints in canonical order. With root_output it reads the dense root map before M-LSD's NMS;
    the room's segments decoded from it are close to the released M-LSD tiny 512's (sAP10 above
    50). Its scale is fixed by the file; a tensor not in the graph, or one that is not a single map, is
    refused, and an unreadable file is named."""
    from tplsd.train.models import MlsdTiny, OnnxTeacher

    img, x = _room(256)
    teacher = OnnxTeacher(mlsd_dir / "mlsd_tiny_512_maps.onnx", "mlsd", threads=2, root_output="Transpose__305:0")
    maps = teacher.maps(torch.cat([x, x.flip(-1)]))
    assert maps["root"].shape == (2, 1, 128, 128) and maps["disp"].shape == (2, 4, 128, 128)
    d = maps["disp"]
    assert bool(((d[:, 0] < d[:, 2]) | ((d[:, 0] == d[:, 2]) & (d[:, 1] <= d[:, 3]))).all())
    root = maps["root"][0, 0].numpy()
    assert (root > 0).mean() > 0.99  # dense, not NMS'd
    assert _against_mlsd512(img, root, d[0].numpy(), mlsd512) > 50
    nms = OnnxTeacher(mlsd_dir / "mlsd_tiny_512_maps.onnx", "mlsd", threads=2).maps(x)["root"]
    assert float((nms > 0).float().mean()) < 0.2  # the file's own `scores`: zero off the peaks (then resampled)
    with torch.no_grad():
        torch_maps = MlsdTiny.load(mlsd_dir / "mlsd_tiny_512_fp32.pth").maps(x, 2.0)  # the same model, resized in torch
    assert np.corrcoef(root.ravel(), torch_maps["root"][0, 0].numpy().ravel())[0, 1] > 0.6  # measured 0.79
    with pytest.raises(ValueError, match="distill.scale = 1.6"):
        teacher.maps(x, 1.6)
    with pytest.raises(ValueError, match="no tensor 'nope'"):
        OnnxTeacher(mlsd_dir / "mlsd_tiny_512_maps.onnx", "mlsd", root_output="nope")
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.onnx: not a readable ONNX file"):
        OnnxTeacher(tmp_path / "junk.onnx", "mlsd", root_output="Transpose__305:0")
    features = OnnxTeacher(mlsd_dir / "mlsd_tiny_512_maps.onnx", "mlsd", threads=2, root_output="Resize__203:0")
    with pytest.raises(ValueError, match="expected one root map and four displacement maps"):
        features.maps(x)  # the head's whole output (many channels), not one root map


def test_an_onnx_teacher_with_a_line_map_gives_it_at_the_students_size():
    """A TP-LSD file (the packaged model) as OnnxTeacher: its line map comes with the root and
    displacement maps, resampled as they are (for distill.line); one of another size is refused."""
    from tplsd.train.models import OnnxTeacher

    teacher = OnnxTeacher(tplsd.default_model_path(), "", threads=2)
    x = torch.rand(1, 3, 64, 64) * 2 - 1
    maps = teacher.maps(x)
    assert maps["line"].shape == maps["root"].shape == (1, 1, 32, 32)
    assert 0 <= float(maps["line"].min()) and float(maps["line"].max()) <= 1  # probabilities, as the student's

    class Odd:  # a file whose line output is not the root map's size
        def run(self, im):
            return {"root": np.zeros((1, 1, 8, 8), np.float32), "disp": np.zeros((1, 4, 8, 8), np.float32),
                    "line": np.zeros((1, 1, 4, 4), np.float32)}

    teacher.det, teacher.root_name, teacher.disp_name, teacher.line_name = Odd(), "root", "disp", "line"
    with pytest.raises(ValueError, match=r"teacher output 'line' \(1, 1, 4, 4\): expected one line map of the root"):
        teacher.maps(x)


def test_distill_loss_compares_displacements_only_where_the_teacher_sees_a_root():
    from tplsd.train.losses import distill_loss, weighted_bce

    torch.manual_seed(0)
    root = torch.zeros(2, 1, 16, 16)
    root[:, :, 8, 8] = 0.9
    teacher = {"root": root, "disp": torch.randn(2, 4, 16, 16)}
    student = {"root": torch.rand(2, 1, 16, 16).clamp(0.01, 0.99), "disp": teacher["disp"].clone()}
    parts = distill_loss(student, teacher, min_score=0.1, w_root=50.0, w_disp=2.0)
    assert float(parts["distill_disp"]) == 0.0
    assert float(parts["distill_root"]) == pytest.approx(float(weighted_bce(student["root"], root)))
    far = dict(student, disp=student["disp"].clone())
    far["disp"][:, :, :5] += 10.0  # rows 0-4: more than a pixel from the teacher's root at (8, 8)
    assert float(distill_loss(far, teacher)["distill_disp"]) == 0.0
    near = dict(student, disp=student["disp"].clone())
    near["disp"][:, :, 7:10, 7:10] += 1.0  # the 3x3 around it
    p = distill_loss(near, teacher, w_root=50.0, w_disp=2.0)
    assert float(p["distill_disp"]) == pytest.approx(0.5)  # smooth L1 of 1.0, over the 3x3 windows
    assert float(p["distill"]) == pytest.approx(50 * float(p["distill_root"]) + 2 * 0.5)
    # the line map, from a teacher that has one, when weighted; a teacher without one is refused
    assert "distill_line" not in p
    line_t = (torch.rand(2, 1, 16, 16) > 0.8).float() * 0.9
    near["line"] = torch.rand(2, 1, 16, 16).clamp(0.01, 0.99)
    q = distill_loss(near, {**teacher, "line": line_t}, w_root=50.0, w_disp=2.0, w_line=20.0)
    assert float(q["distill_line"]) == pytest.approx(float(torch.nn.functional.binary_cross_entropy(near["line"], line_t)))
    # plain BCE: the teacher's own map is the minimum (the weighted BCE of the labels would pull it up)
    grad = torch.full_like(line_t, 0.3).requires_grad_()
    distill_loss({**near, "line": grad}, {**teacher, "line": torch.full_like(line_t, 0.3)}, w_line=1.0)["distill"].backward()
    assert float(grad.grad.abs().max()) < 1e-6
    assert float(q["distill"]) == pytest.approx(float(p["distill"]) + 20 * float(q["distill_line"]))
    with pytest.raises(ValueError, match="distill.line > 0 needs a teacher with a line map"):
        distill_loss(near, teacher, w_line=1.0)


def test_the_teacher_reads_only_the_images_it_teaches():
    """data.mix's `distill = false` (synthetic scenes, whose labels are exact): the teacher never
    sees those images, they add nothing, and the others count as they would alone."""
    from tplsd.train.losses import distill_loss
    from tplsd.train.trainer import distill_batch

    torch.manual_seed(1)
    maps = {"root": torch.rand(3, 1, 16, 16), "disp": torch.randn(3, 4, 16, 16)}

    class Teacher:  # MlsdTiny's interface: maps(images, scale); this one knows each image by its value
        def __init__(self):
            self.seen = []

        def maps(self, x, scale):
            assert scale == 1.6
            idx = [int(v) for v in x[:, 0, 0, 0]]
            self.seen.append(idx)
            return {k: v[idx] for k, v in maps.items()}

    x = torch.arange(3.0)[:, None, None, None].expand(3, 3, 8, 8)
    student = {"root": torch.rand(3, 1, 16, 16).clamp(0.01, 0.99), "disp": torch.randn(3, 4, 16, 16),
               "line": torch.rand(3, 1, 16, 16)}
    dist = {"scale": 1.6, "min_score": 0.1, "root": 50.0, "disp": 1.0}
    teacher = Teacher()
    p = distill_batch(teacher, x, student, torch.tensor([1.0, 0.0, 1.0]), dist)
    assert teacher.seen == [[0, 2]]
    keep = [0, 2]
    alone = distill_loss({k: v[keep] for k, v in student.items()}, {k: v[keep] for k, v in maps.items()})
    for k in ("distill_root", "distill_disp", "distill"):
        assert float(p[k]) == pytest.approx(float(alone[k]), rel=1e-6), k
    everyone = distill_batch(teacher, x, student, None, dist)
    assert teacher.seen[-1] == [0, 1, 2]
    assert float(everyone["distill"]) == pytest.approx(float(distill_loss(student, maps)["distill"]), rel=1e-6)
    assert float(everyone["distill"]) != pytest.approx(float(p["distill"]))
    none = distill_batch(teacher, x, student, torch.zeros(3), dist)
    assert len(teacher.seen) == 2 and float(none["distill"]) == 0.0
    root = student["root"].clone().requires_grad_()
    distill_batch(teacher, x, {**student, "root": root}, torch.zeros(3), dist)["distill"].backward()
    assert root.grad is not None and not root.grad.any()  # in the graph, with no pull: the step's total backpropagates
    # with distill.line, the taught images' line maps too
    maps["line"] = torch.rand(3, 1, 16, 16)
    lined = distill_batch(teacher, x, student, torch.tensor([1.0, 0.0, 1.0]), {**dist, "line": 20.0})
    alone = distill_loss({k: v[keep] for k, v in student.items()}, {k: v[keep] for k, v in maps.items()}, w_line=20.0)
    for k in ("distill_line", "distill"):
        assert float(lined[k]) == pytest.approx(float(alone[k]), rel=1e-6), k
    assert float(distill_batch(teacher, x, student, torch.zeros(3), {**dist, "line": 20.0})["distill_line"]) == 0.0


def test_onnx_weights_load_back_where_folded_convs_have_biases(tmp_path):
    """M-LSD's decoder convs have biases and batch norms; the exporter folds both into the conv,
    and load_onnx_weights gives the conv the folded bias and the batch norm nothing to add."""
    from tplsd.train.export import load_onnx_weights

    torch.manual_seed(0)
    m = create_model("mobile-mlsd", input_size=64).eval()
    for bn in m.modules():  # statistics of its own, so that no two tensors are alike
        if isinstance(bn, torch.nn.BatchNorm2d):
            for t in (bn.weight.data, bn.running_var):
                t.uniform_(0.5, 1.5)
            for t in (bn.bias.data, bn.running_mean):
                t.uniform_(-0.1, 0.1)
    export_onnx(m, tmp_path / "m.onnx")
    back = create_model("mobile-mlsd", input_size=64).eval()
    folded = load_onnx_weights(back, tmp_path / "m.onnx")
    assert "decoder.block13.conv1.1" in folded and torch.equal(back.decoder.block13.conv1[1].bias, torch.zeros(128))
    x = torch.rand(1, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        a, b = m(x), back(x)
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-4
