"""TP-LSD networks in PyTorch (needs ``torch`` and ``torchvision``).

The published architecture (TP-LSD-Res34 at 320, ECCV 2020), from the authors' description:

- encoder: ResNet34 whose 7x7/2 stem is replaced by three 3x3 stride-1 conv-BN-ReLU (full-resolution
  skip), then max-pool and the four ResNet stages (1/2 ... 1/16);
- decoder: four blocks, each upsampling the deeper input (bilinear, align_corners), projecting both
  inputs to half the output width with 1x1 conv-BN-ReLU, concatenating and refining with a residual
  block; a 64-channel shared feature at the input resolution;
- heads: line segmentation (LSB); FAM #1 (tanh-gated line map fed back); the root-point head with
  MCM (3x3 deformable conv, two dilated 3x3 convs); FAM #2 (line and root maps fed back); the
  displacement head (deformable conv, two 3x3 convs, 1x1 to 4 channels).

Variants (:func:`create_model`): ``res34`` (heads at full resolution), ``lite`` (three decoder
blocks, heads at half resolution, root and line maps upsampled, displacements by a stride-2
transposed conv), ``hg`` (two-stack hourglass with 128 features and depth 4 at 512 input; heads
and outputs at 1/4 resolution; one supervised output, no intermediate supervision), ``tiny``,
a compact network of our own for CPUs (narrow ResNet18-style encoder, ``lite`` heads),
``mobile`` (M-LSD tiny's real-image-trained MobileNetV2 encoder, a U-Net decoder, TP-LSD's heads)
and ``mobile-mlsd`` (the same encoder with TensorFlow's padding, as it was trained, and M-LSD
tiny's own decoder, both loaded from its weights; only TP-LSD's heads start from scratch).
Ablation switches: ``lsb``, ``fam``, ``mcm`` (the paper's Table 2 rows);
PFM's alpha is a decoding setting. ``deform_in`` puts a 1x1 projection before each deformable
convolution (:class:`Deformable`; :func:`reduce_deformables` starts one from a trained network), and
``decoder_rank`` computes the 3x3 convs of M-LSD's decoder at a lower rank (:func:`factor_decoder`
starts them from a trained network).

Outputs: ``{"root": (B, 1, h, w) in (0, 1), "disp": (B, 4, h, w) in output-map pixels,
"line": (B, 1, h, w) in (0, 1)}`` with ``(h, w)`` the input size divided by ``cfg.stride``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Dict, List, Optional, Tuple, cast

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.resnet import BasicBlock
from torchvision.ops import DeformConv2d


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (k // 2)
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def stage(cin: int, cout: int, blocks: int, stride: int) -> nn.Sequential:
    down = None
    if stride != 1 or cin != cout:
        down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
    layers = [BasicBlock(cin, cout, stride, down)] + [BasicBlock(cout, cout) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class Encoder(nn.Module):
    """Full-resolution 3x3 stem, max-pool, four residual stages. Returns the five skips."""

    def __init__(self, widths: List[int], blocks: List[int], stem: int):
        super().__init__()
        self.stem = nn.Sequential(conv_bn_relu(3, stem), conv_bn_relu(stem, stem), conv_bn_relu(stem, stem))
        self.pool = nn.MaxPool2d(3, 2, 1)
        chans = [stem] + widths
        self.stages = nn.ModuleList(
            [stage(chans[i], chans[i + 1], blocks[i], 1 if i == 0 else 2) for i in range(4)])
        self.channels = chans

    def forward(self, x):
        f = [self.stem(x)]
        y = self.pool(f[0])
        for s in self.stages:
            y = s(y)
            f.append(y)
        return f  # resolutions 1, 1/2, 1/4, 1/8, 1/16


class DecoderBlock(nn.Module):
    def __init__(self, deep: int, skip: int, out: int):
        super().__init__()
        self.deep = conv_bn_relu(deep, out // 2, 1)
        self.skip = conv_bn_relu(skip, out // 2, 1)
        self.body = nn.Sequential(nn.Conv2d(out, out, 3, 1, 1, bias=False), nn.BatchNorm2d(out), nn.ReLU(inplace=True),
                                  nn.Conv2d(out, out, 3, 1, 1, bias=False), nn.BatchNorm2d(out))

    def forward(self, deep, skip):
        deep = F.interpolate(deep, size=skip.shape[-2:], mode="bilinear", align_corners=True)
        x = torch.cat([self.deep(deep), self.skip(skip)], 1)
        return F.relu(self.body(x) + x)


class Deformable(nn.Module):
    """3x3 modulated deformable conv (DCNv2): offsets and a sigmoid mask from a plain 3x3 conv.

    ``reduce`` > 0: both read a 1x1 projection of the input to ``reduce`` channels. ONNX
    Runtime's CPU ``DeformConv`` costs by its input channels, not its output ones (MODEL_CARD.md).
    The projection has no bias, so that it commutes with the bilinear sampling and its zero
    padding: a full-rank one loses nothing (:func:`reduce_deformables`)."""

    def __init__(self, cin: int, cout: int, reduce: int = 0):
        super().__init__()
        self.reduce = nn.Conv2d(cin, reduce, 1, bias=False) if reduce else None
        c = reduce or cin
        self.offset = nn.Conv2d(c, 27, 3, 1, 1)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(cast(torch.Tensor, self.offset.bias))
        self.conv = DeformConv2d(c, cout, 3, 1, 1, bias=False)

    def forward(self, x):
        if self.reduce is not None:
            x = self.reduce(x)
        o = self.offset(x)
        offset, mask = o[:, :18], torch.sigmoid(o[:, 18:])
        if self.training:  # same function, ~7x faster backward on CPU than torchvision's kernel
            return deform_conv3x3(x, offset, mask, self.conv.weight)
        return self.conv(x, offset, mask)


def deform_conv3x3(x, offset, mask, weight):
    """Modulated 3x3 deformable convolution (stride 1, padding 1) built from ``grid_sample``;
    equal to ``torchvision.ops.deform_conv2d`` (offsets ``(dy, dx)`` per tap, row-major taps, zero
    outside the image) up to float rounding, except on the measure-zero set of integer sampling
    positions where bilinear interpolation has no derivative."""
    b, c, h, w = x.shape
    ys = torch.arange(h, dtype=x.dtype, device=x.device).view(1, h, 1)
    xs = torch.arange(w, dtype=x.dtype, device=x.device).view(1, 1, w)
    sy, sx = 2 / max(h - 1, 1), 2 / max(w - 1, 1)
    taps = []
    for k in range(9):
        i, j = divmod(k, 3)
        py = ys + (i - 1) + offset[:, 2 * k]
        px = xs + (j - 1) + offset[:, 2 * k + 1]
        grid = torch.stack([px * sx - 1, py * sy - 1], -1)
        taps.append(F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True) * mask[:, k:k + 1])
    cols = torch.stack(taps, 2).reshape(b, c * 9, h, w)
    return F.conv2d(cols, weight.reshape(weight.shape[0], c * 9, 1, 1))


def _prob(x):
    return torch.sigmoid(x).clamp(1e-4, 1 - 1e-4)


@dataclass
class ModelConfig:
    """Architecture settings; the variant presets are in :data:`VARIANTS`."""

    widths: List[int]
    blocks: List[int]
    stem: int = 64
    decoder: Optional[List[int]] = None  # output widths of the decoder blocks, deepest first
    full_res: bool = True  # four decoder blocks (heads at input resolution) or three (half)
    head: int = 64
    lsb: bool = True  # line segmentation branch
    fam: bool = True  # feature attention: line (and root) maps fed back
    mcm: bool = True  # deformable + dilated convs in the root head (else plain 3x3 convs)
    deform_in: int = 0  # > 0: the deformable convs read a 1x1 projection of their input to this many channels
    # mlsd_decoder only: ranks of the 3x3 convs of M-LSD's decoder (block13's two, block15's two; [] or 0: full), each
    # then a 3x3 conv to that many channels and a 1x1 conv back (factor_decoder starts them from a trained network)
    decoder_rank: List[int] = field(default_factory=list)
    input_size: int = 320
    arch: str = "unet"  # "unet" (ResNet encoder + decoder), "hourglass" or "mobile" (MobileNetV2 encoder)
    stacks: int = 2  # hourglass only
    depth: int = 4  # hourglass only
    head_stride: int = 2  # mobile only: input pixels per head pixel (2 or 4; outputs are at stride 2)
    mlsd_decoder: bool = False  # mobile only: M-LSD tiny's own decoder (blocks 12-15, loadable) instead of ours
    same_pad: bool = False  # mobile only: TensorFlow's "SAME" padding in the encoder's stride-2 convs (M-LSD's)

    @property
    def stride(self) -> int:
        """Input pixels per output-map pixel: 1 for the ResNet U-Nets, 2 for ``mobile`` (as M-LSD),
        4 for the hourglass."""
        return {"hourglass": 4, "mobile": 2}.get(self.arch, 1)

    @property
    def spec(self) -> str:
        """The preprocessing preset (:class:`tplsd.ModelSpec`) the network is trained and run with:
        ``mobile`` for the MobileNetV2 encoder (RGB, ``x / 127.5 - 1``, OpenCV area resize, as
        M-LSD), ``tplsd`` (TP-LSD's) for the others."""
        return "mobile" if self.arch == "mobile" else "tplsd"


VARIANTS: Dict[str, ModelConfig] = {
    "res34": ModelConfig(widths=[64, 128, 256, 512], blocks=[3, 4, 6, 3], decoder=[256, 128, 64, 64]),
    "lite": ModelConfig(widths=[64, 128, 256, 512], blocks=[3, 4, 6, 3], decoder=[256, 128, 64], full_res=False),
    "hg": ModelConfig(widths=[], blocks=[], stem=64, decoder=[128], full_res=True, head=128, input_size=512,
                      arch="hourglass"),
    "tiny": ModelConfig(widths=[24, 48, 96, 192], blocks=[1, 1, 2, 1], stem=16, decoder=[96, 48, 32], full_res=False,
                        head=32),
    # M-LSD tiny's real-image-trained MobileNetV2 trunk (features 0-10, stride 16), a U-Net decoder to
    # stride 4, TP-LSD's heads there, outputs upsampled to half the input size (as M-LSD's). Heads at
    # stride 2 measured 3x slower through ONNX Runtime (its DeformConv at 160 x 160; MODEL_CARD.md).
    "mobile": ModelConfig(widths=[], blocks=[], decoder=[64, 48], head=32, arch="mobile", full_res=False,
                          head_stride=4),
    # The same with M-LSD tiny's decoder (64 features at stride 4), so that encoder and decoder both
    # start from its real-image training and only TP-LSD's heads start from scratch.
    "mobile-mlsd": ModelConfig(widths=[], blocks=[], decoder=[64], head=32, arch="mobile", full_res=False,
                               head_stride=4, mlsd_decoder=True, same_pad=True),
}


class SameConv2d(nn.Conv2d):
    """A strided conv with TensorFlow's "SAME" padding on sizes divisible by its stride: of the
    ``kernel - stride`` zero rows (and columns) it needs, the extra one goes after the input (a
    3x3 stride-2 conv: one after, none before; PyTorch's padding 1 pads both sides, which shifts
    the output by half an input pixel). Same parameters as the ``nn.Conv2d`` it is made from."""

    @classmethod
    def of(cls, conv: nn.Conv2d) -> "SameConv2d":
        def pair(v) -> Tuple[int, int]:
            return int(v[0]), int(v[1])

        same = cls(conv.in_channels, conv.out_channels, pair(conv.kernel_size), pair(conv.stride), 0,
                   pair(conv.dilation), groups=conv.groups, bias=conv.bias is not None)
        same.load_state_dict(conv.state_dict())
        return same

    def forward(self, x):
        pad = []
        for k, st in zip(reversed(self.kernel_size), reversed(self.stride)):  # F.pad: last dimension first
            total = max(k - st, 0)
            pad += [total // 2, total - total // 2]
        return super().forward(F.pad(x, pad))


class MobileEncoder(nn.Module):
    """torchvision's MobileNetV2 ``features[0:11]`` with a 4-channel first convolution, as M-LSD
    tiny has it: RGB normalised as ``x / 127.5 - 1`` plus a channel of ones normalised the same way
    (a constant ``1 / 127.5 - 1``), which this module appends itself, so the network takes RGB.
    Returns the skips at strides 2, 4, 8 and 16 (16, 24, 32 and 64 channels).

    ``same_pad``: pad the four stride-2 convs as TensorFlow does (:class:`SameConv2d`). M-LSD tiny's
    weights were trained so; with PyTorch's padding its own maps miss most segments by pixels (the
    ``mobile`` variant was trained that way and keeps it, so that its weights still fit)."""

    ONES = 1.0 / 127.5 - 1.0
    TAPS = (1, 3, 6, 10)  # the last block of each resolution

    def __init__(self, same_pad: bool = False):
        super().__init__()
        from torchvision.models import mobilenet_v2

        features = mobilenet_v2(weights=None).features[:11]
        first = features[0][0]
        features[0][0] = nn.Conv2d(4, first.out_channels, 3, 2, 1, bias=False)
        if same_pad:  # the stride-2 convs: the first one and the depthwise ones of blocks 2, 4 and 7
            for block in (features[0], features[2].conv[1], features[4].conv[1], features[7].conv[1]):
                if block[0].stride != (2, 2):
                    raise AssertionError(f"expected a stride-2 conv, got {block[0]}")
                block[0] = SameConv2d.of(block[0])
        self.features = features
        self.channels = [16, 24, 32, 64]

    def forward(self, x):
        x = torch.cat([x, torch.full_like(x[:, :1], self.ONES)], 1)
        out = []
        for i, block in enumerate(self.features):
            x = block(x)
            if i in self.TAPS:
                out.append(x)
        return out


class MlsdFuse(nn.Module):
    """M-LSD's upsampling block (its ``BlockTypeA``): 1x1 conv-BN-ReLU on the deeper input
    (``conv1``) and on the skip (``conv2``), the deeper one upsampled x2, concatenated skip first."""

    def __init__(self, deep: int, skip: int, out: int):
        super().__init__()
        self.conv1 = nn.Sequential(nn.Conv2d(deep, out, 1), nn.BatchNorm2d(out), nn.ReLU(inplace=True))
        self.conv2 = nn.Sequential(nn.Conv2d(skip, out, 1), nn.BatchNorm2d(out), nn.ReLU(inplace=True))

    def forward(self, deep, skip):
        deep = F.interpolate(self.conv1(deep), size=skip.shape[-2:], mode="bilinear", align_corners=True)
        return torch.cat([self.conv2(skip), deep], 1)


class MlsdRefine(nn.Module):
    """M-LSD's refining block (its ``BlockTypeB``): a residual 3x3 conv-BN-ReLU, then 3x3 to ``out``.

    ``ranks`` (one per conv) > 0: that 3x3 conv computes so many channels, which a 1x1 conv widens
    back (about ``rank / width`` of the cost; :func:`factor_decoder` starts one from a trained
    network)."""

    def __init__(self, cin: int, out: int, ranks: Tuple[int, int] = (0, 0)):
        super().__init__()
        self.conv1 = nn.Sequential(*_conv3x3(cin, cin, ranks[0]), nn.BatchNorm2d(cin), nn.ReLU())
        self.conv2 = nn.Sequential(*_conv3x3(cin, out, ranks[1]), nn.BatchNorm2d(out), nn.ReLU())

    def forward(self, x):
        return self.conv2(self.conv1(x) + x)


def _conv3x3(cin: int, out: int, rank: int) -> List[nn.Module]:
    """A 3x3 conv, or with ``rank`` > 0 a 3x3 conv to ``rank`` channels and a 1x1 conv to ``out``."""
    if not rank:
        return [nn.Conv2d(cin, out, 3, 1, 1)]
    return [nn.Conv2d(cin, rank, 3, 1, 1), nn.Conv2d(rank, out, 1)]


class MlsdDecoder(nn.Module):
    """M-LSD tiny's decoder up to its head (``block12`` ... ``block15``, the .pth's names): from
    the encoder's strides 16 and 8 to 64 channels at stride 8, then with stride 4 to
    :attr:`channels` at stride 4."""

    channels = 64

    # the 3x3 convs ModelConfig.decoder_rank factors, in its order, and their output widths
    factored = {"block13.conv1": 128, "block13.conv2": 64, "block15.conv1": 64, "block15.conv2": 64}

    def __init__(self, ranks: Optional[List[int]] = None):
        super().__init__()
        r = list(ranks or []) or [0] * 4
        self.block12, self.block13 = MlsdFuse(64, 32, 64), MlsdRefine(128, 64, (r[0], r[1]))
        self.block14, self.block15 = MlsdFuse(64, 24, 32), MlsdRefine(64, self.channels, (r[2], r[3]))

    def forward(self, f):
        y = self.block13(self.block12(f[3], f[2]))
        return self.block15(self.block14(y, f[1]))


class MlsdTiny(nn.Module):
    """M-LSD tiny in PyTorch, from ``mlsd_tiny_512_fp32.pth`` (:meth:`load`): the encoder with
    TensorFlow's padding, M-LSD's decoder and its head (``block16``: a dilated 3x3, a 3x3 and a
    1x1 conv), upsampled x2 as M-LSD does. Takes what a ``mobile`` network takes (RGB,
    ``x / 127.5 - 1``) and returns its centre map (probabilities) as ``root`` and its four
    displacement maps as ``disp``, at half the input size in map pixels: the tri-point maps of
    :class:`TPLSD`, which is what lets it teach a ``mobile`` network map for map (``[distill]``)."""

    def __init__(self):
        super().__init__()
        self.backbone = MobileEncoder(same_pad=True)
        self.decoder = MlsdDecoder()
        self.head = nn.Module()
        self.head.conv1 = nn.Sequential(nn.Conv2d(64, 64, 3, 1, 5, dilation=5), nn.BatchNorm2d(64), nn.ReLU())
        self.head.conv2 = nn.Sequential(nn.Conv2d(64, 64, 3, 1, 1), nn.BatchNorm2d(64), nn.ReLU())
        self.head.conv3 = nn.Conv2d(64, 16, 1)

    @classmethod
    def load(cls, path) -> "MlsdTiny":
        """M-LSD tiny with every tensor of ``path``, frozen and in eval mode; ``ValueError`` if
        the file is not M-LSD tiny's."""
        def ours(key: str) -> str:  # the file's names: backbone.*, block12-15.* (decoder), block16.* (head)
            if key.startswith("block16."):
                return "head." + key[len("block16."):]
            return key if key.startswith("backbone.") else "decoder." + key

        renamed = {ours(k): v for k, v in _read_state(path).items()}
        m = cls()
        try:
            m.load_state_dict(renamed)
        except RuntimeError as e:
            raise ValueError(f"{path}: not M-LSD tiny's weights: {str(e)[:500]}") from None
        for p in m.parameters():
            p.requires_grad_(False)
        return m.eval()

    def train(self, mode: bool = True) -> "MlsdTiny":  # a teacher: its batch norms never re-estimate
        return super().train(False)

    def forward(self, x) -> Dict[str, torch.Tensor]:
        h = self.head
        y = h.conv3(h.conv2(h.conv1(self.decoder(self.backbone(x)))))[:, 7:12]
        y = F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=True)
        return {"root": torch.sigmoid(y[:, :1]), "disp": y[:, 1:5]}

    def maps(self, x, scale: float = 1.0) -> Dict[str, torch.Tensor]:
        """Its maps for the batch ``x`` as a student at stride 2 would have them: run on ``x``
        resized by ``scale`` (M-LSD tiny was trained at 512, and a 320 image is better read at
        1.6x: on the photos' validation split, sAP10 56.2 against 48.4 at 1x), resampled to half
        ``x``'s size, the displacements in its map pixels and in the canonical endpoint order
        of :func:`tplsd.encode`'s targets (start left-most; if level, the upper one)."""
        h, w = x.shape[-2:]
        if scale != 1.0:  # its encoder needs sizes divisible by 16
            size = (max(16, round(h * scale / 16) * 16), max(16, round(w * scale / 16) * 16))
            out = self(F.interpolate(x, size=size, mode="bilinear", align_corners=False))
            root = F.interpolate(out["root"], size=(h // 2, w // 2), mode="bilinear", align_corners=False)
            disp = F.interpolate(out["disp"], size=(h // 2, w // 2), mode="bilinear", align_corners=False)
            disp = disp / torch.tensor([size[1] / w, size[0] / h] * 2, device=x.device).view(1, 4, 1, 1)
        else:
            out = self(x)
            root, disp = out["root"], out["disp"]
        return {"root": root, "disp": _canonical(disp)}


def _canonical(disp: torch.Tensor) -> torch.Tensor:
    """Displacement maps ``(B, 4, H, W)`` with each pixel's endpoints in :func:`tplsd.encode`'s
    order (start left-most; if level, the upper one)."""
    start, end = disp[:, :2], disp[:, 2:]
    swap = (end[:, :1] < start[:, :1]) | ((end[:, :1] == start[:, :1]) & (end[:, 1:] < start[:, 1:]))
    return torch.where(swap, torch.cat([end, start], 1), disp)


class OnnxTeacher:
    """A tri-point ONNX model as a ``[distill]`` teacher, e.g. M-LSD large
    (``mlsd_large_512_maps.onnx``, spec ``mlsd``), the teacher of the labels. Each image of a batch,
    back in 8 bits, goes through :class:`tplsd.Detector`'s preprocessing and model, so the model
    reads it at its own input size as it does at inference. Its root and displacement maps come
    back as :meth:`MlsdTiny.maps` gives them: at the student's map size (half the batch's), the
    displacements in the student's map pixels and in canonical endpoint order; a TP-LSD file's line
    map comes back too, at that size (``line``, for ``distill.line``). Takes what a
    ``mobile`` network takes (RGB, ``x / 127.5 - 1``). ``spec`` ``""``: the spec in the file's
    metadata (a ``tplsd export`` file, such as a recipe stage's ``teacher``).

    ``root_output`` names a tensor of the graph to read as the root map instead of the spec's
    output, added to the graph's outputs: M-LSD's ``_maps`` files apply NMS to their ``scores``
    (zero off the peaks); their dense map, after its sigmoid, is ``Transpose__432:0`` in M-LSD
    large's and ``Transpose__305:0`` in M-LSD tiny's."""

    def __init__(self, path, spec: str = "mlsd", threads: int = 0, root_output: str = ""):
        from ..detector import Detector

        model = path
        if root_output:
            import onnx

            from .quantize import read_onnx

            graph = read_onnx(path)
            if not any(root_output in n.output for n in graph.graph.node):
                raise ValueError(f"{path}: no tensor {root_output!r} in the graph (distill.root_output)")
            graph.graph.output.append(onnx.helper.make_empty_tensor_value_info(root_output))
            model = graph.SerializeToString()
        self.det = Detector(model, spec or None, threads=threads)  # "": the spec in the file's metadata
        self.root_name = root_output or self.det.spec["root_output"]
        self.disp_name = self.det.spec["disp_output"]
        self.line_name = self.det.spec.get("line_output")  # TP-LSD files: a line map too (distill.line)
        self.logits = bool(self.det.spec["decode"]["logits"])

    def maps(self, x: torch.Tensor, scale: float = 1.0) -> Dict[str, torch.Tensor]:
        if scale != 1.0:
            raise ValueError(f"distill.scale = {scale}: an ONNX teacher reads each image at its file's input size "
                             f"({self.det.input_size}); scale is for a .pth teacher, leave it at 1")
        h, w = x.shape[-2:]
        images = ((x.detach().float().cpu() + 1.0) * 127.5).round().clamp(0, 255).to(torch.uint8)
        roots, disps, lines = [], [], []
        for im in images.permute(0, 2, 3, 1).numpy():
            o = self.det.run(im)
            r, d = o[self.root_name].squeeze(), o[self.disp_name].squeeze()
            if r.ndim != 2 or d.ndim != 3 or 4 not in (d.shape[0], d.shape[-1]):
                raise ValueError(f"teacher outputs {self.root_name!r} {o[self.root_name].shape} and {self.disp_name!r} "
                                 f"{o[self.disp_name].shape}: expected one root map and four displacement maps")
            if self.line_name:
                lm = o[self.line_name].squeeze()
                if lm.shape != r.shape:
                    raise ValueError(f"teacher output {self.line_name!r} {o[self.line_name].shape}: expected one line "
                                     f"map of the root map's size {r.shape}")
                lines.append(torch.from_numpy(lm))
            roots.append(torch.from_numpy(r))
            disps.append(torch.from_numpy(d if d.shape[0] == 4 else d.transpose(2, 0, 1).copy()))
        th, tw = roots[0].shape
        size = (h // 2, w // 2)

        def probabilities(ms):  # the root and line maps: as probabilities, at the student's size
            m = torch.stack(ms)[:, None]
            m = torch.sigmoid(m) if self.logits else m
            return F.interpolate(m, size=size, mode="bilinear", align_corners=False).to(x.device)

        disp = F.interpolate(torch.stack(disps), size=size, mode="bilinear", align_corners=False)
        disp = disp * torch.tensor([size[1] / tw, size[0] / th] * 2).view(1, 4, 1, 1)
        maps = {"root": probabilities(roots), "disp": _canonical(disp).to(x.device)}
        if lines:
            maps["line"] = probabilities(lines)
        return maps


def _read_state(path) -> Dict[str, torch.Tensor]:
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    return state


def pretrained_parts(model: "TPLSD") -> List[Tuple[str, str, nn.Module]]:
    """What ``model.encoder_init`` loads from M-LSD tiny's .pth into a ``mobile`` network, as
    (parameter-name prefix in the model, key prefix in the file, module): the encoder, and for a
    network with ``mlsd_decoder`` the decoder too. The trainer gives these the encoder's learning
    rate and batch-norm freezing."""
    parts = [("encoder.features.", "backbone.features.", cast(nn.Module, model.encoder.features))]
    if model.cfg.mlsd_decoder:
        parts.append(("decoder.", "", cast(nn.Module, model.decoder)))
    return parts


def load_mobile_encoder(model: "TPLSD", path) -> int:
    """Load M-LSD tiny's weights (``mlsd_tiny_512_fp32.pth``) into a ``mobile`` model: the parts
    of :func:`pretrained_parts` (the encoder, keys ``backbone.features.*`` in torchvision's
    MobileNetV2 layout, and for ``mlsd_decoder`` the decoder, ``block12`` ... ``block15``).
    Returns how many tensors were loaded. Every tensor the model needs must be in the file, with
    its shape; ``ValueError`` otherwise."""
    state = _read_state(path)
    loaded = 0
    for _, prefix, module in pretrained_parts(model):
        want = module.state_dict()
        got = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        missing = [k for k in want if k not in got]
        wrong = [k for k in want if k in got and got[k].shape != want[k].shape]
        if missing or wrong:
            raise ValueError(f"{path}: not M-LSD tiny's weights (missing {missing[:4]}, shapes differ for {wrong[:4]})")
        module.load_state_dict({k: got[k] for k in want})
        loaded += len(want)
    return loaded


class Residual(nn.Module):
    """The hourglass's bottleneck residual module (Newell et al.), pre-activation."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        mid = cout // 2
        self.body = nn.Sequential(nn.BatchNorm2d(cin), nn.ReLU(inplace=True), nn.Conv2d(cin, mid, 1),
                                  nn.BatchNorm2d(mid), nn.ReLU(inplace=True), nn.Conv2d(mid, mid, 3, 1, 1),
                                  nn.BatchNorm2d(mid), nn.ReLU(inplace=True), nn.Conv2d(mid, cout, 1))
        self.skip = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1)

    def forward(self, x):
        return self.body(x) + self.skip(x)


class Hourglass(nn.Module):
    def __init__(self, depth: int, c: int):
        super().__init__()
        self.up = Residual(c, c)
        self.down = Residual(c, c)
        self.inner = Hourglass(depth - 1, c) if depth > 1 else Residual(c, c)
        self.out = Residual(c, c)

    def forward(self, x):
        low = self.out(self.inner(self.down(F.max_pool2d(x, 2))))
        return self.up(x) + F.interpolate(low, size=x.shape[-2:], mode="nearest")


class StackedHourglass(nn.Module):
    """The TP-LSD-HG backbone: 7x7/2 stem, residuals and a max-pool to 1/4 resolution, then
    ``stacks`` hourglasses of ``depth`` with the usual re-injection between stacks."""

    def __init__(self, c: int, stacks: int, depth: int):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
                                  Residual(64, c), nn.MaxPool2d(2), Residual(c, c), Residual(c, c))
        self.hgs = nn.ModuleList([Hourglass(depth, c) for _ in range(stacks)])
        self.post = nn.ModuleList([nn.Sequential(Residual(c, c), conv_bn_relu(c, c, 1)) for _ in range(stacks)])
        self.merge = nn.ModuleList([nn.Conv2d(c, c, 1) for _ in range(stacks - 1)])

    def forward(self, x):
        x = self.stem(x)
        for i, hg in enumerate(self.hgs):
            y = self.post[i](hg(x))
            if i < len(self.merge):
                x = x + self.merge[i](y)
        return y


class TPLSD(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        if not cfg.decoder:
            raise ValueError(f"model {cfg.arch}: decoder needs at least one width, got {cfg.decoder}")
        if any(cfg.decoder_rank) and not (cfg.arch == "mobile" and cfg.mlsd_decoder):
            raise ValueError(f"decoder_rank {cfg.decoder_rank}: only M-LSD's decoder (mobile-mlsd) has it")
        if cfg.arch == "hourglass":
            self.encoder: nn.Module = StackedHourglass(cfg.decoder[0], cfg.stacks, cfg.depth)
            self.decoder: Optional[nn.Module] = None
            deep = cfg.decoder[0]
        elif cfg.arch == "mobile":
            if not cfg.mlsd_decoder and (cfg.head_stride not in (2, 4) or len(cfg.decoder) != 4 - cfg.head_stride // 2):
                raise ValueError(f"mobile: head_stride {cfg.head_stride} needs {4 - cfg.head_stride // 2} decoder widths "
                                 f"(stride 16 to {cfg.head_stride}), got {cfg.decoder}")
            mobile = MobileEncoder(cfg.same_pad)
            self.encoder, ch = mobile, mobile.channels  # strides 2, 4, 8, 16
            if cfg.mlsd_decoder:
                if cfg.head_stride != 4 or cfg.decoder != [64]:
                    raise ValueError(f"mobile with mlsd_decoder: M-LSD's decoder ends at stride 4 with 64 channels "
                                     f"(head_stride 4, decoder [64]), got {cfg.head_stride} and {cfg.decoder}")
                widths = list(MlsdDecoder.factored.values())
                if cfg.decoder_rank and (len(cfg.decoder_rank) != 4
                                         or not all(0 <= int(r) <= w for r, w in zip(cfg.decoder_rank, widths))):
                    raise ValueError(f"decoder_rank {cfg.decoder_rank}: expected four ranks, for "
                                     f"{', '.join(MlsdDecoder.factored)}, each 0 (full) to its width {widths}")
                self.decoder = MlsdDecoder(cfg.decoder_rank)
                deep = MlsdDecoder.channels
            else:
                blocks, deep = [], ch[3]
                for i, width in enumerate(cfg.decoder):
                    blocks.append(DecoderBlock(deep, ch[2 - i], width))
                    deep = width
                self.decoder = nn.ModuleList(blocks)
        elif cfg.arch == "unet":
            resnet = Encoder(cfg.widths, cfg.blocks, cfg.stem)
            self.encoder, ch = resnet, resnet.channels  # [stem, w1, w2, w3, w4]
            blocks, deep = [], ch[4]
            for i in range(len(cfg.decoder)):
                blocks.append(DecoderBlock(deep, ch[3 - i], cfg.decoder[i]))
                deep = cfg.decoder[i]
            self.decoder = nn.ModuleList(blocks)
        else:
            raise ValueError(f"unknown arch {cfg.arch!r}; choose 'unet', 'hourglass' or 'mobile'")
        c, h = deep, cfg.head
        if cfg.lsb:
            self.line_head = nn.Sequential(conv_bn_relu(c, h), nn.Conv2d(h, 1, 3, 1, 1))
        extra = 1 if (cfg.lsb and cfg.fam) else 0
        self.fam1 = nn.Conv2d(1, 1, 1) if extra else None
        first = nn.Sequential(Deformable(c + extra, h, cfg.deform_in), nn.BatchNorm2d(h), nn.ReLU(inplace=True)) if cfg.mcm \
            else conv_bn_relu(c + extra, h)
        dil = 2 if cfg.mcm else 1
        self.root_head = nn.Sequential(first, conv_bn_relu(h, h, dilation=dil), conv_bn_relu(h, h, dilation=dil),
                                       nn.Conv2d(h, 1, 3, 1, 1))
        self.fam2 = nn.Conv2d(2 if cfg.lsb else 1, 1, 1) if cfg.fam else None
        cd = c + (1 if cfg.fam else 0)
        self.disp_head = nn.Sequential(nn.Sequential(Deformable(cd, h, cfg.deform_in), nn.BatchNorm2d(h),
                                                     nn.ReLU(inplace=True)),
                                       conv_bn_relu(h, h), conv_bn_relu(h, h), nn.Conv2d(h, 4, 1))
        # Heads below the output resolution: displacements upsampled by a transposed conv (Lite's),
        # root and line maps bilinearly. The hourglass's maps stay at 1/4.
        up = cfg.head_stride // cfg.stride if cfg.arch == "mobile" else 1 if cfg.full_res else 2
        self.up_disp = None if up == 1 else nn.ConvTranspose2d(4, 4, up, up)

    def forward(self, x) -> Dict[str, torch.Tensor]:
        if self.decoder is None:
            y = self.encoder(x)
        elif self.cfg.mlsd_decoder:
            y = self.decoder(self.encoder(x))
        else:  # U-Net blocks from the deepest feature up: MobileNetV2's strides 2-16, or the ResNet's 1-16
            f = self.encoder(x)
            top = 3 if self.cfg.arch == "mobile" else 4
            y = f[top]
            for i, block in enumerate(cast(nn.ModuleList, self.decoder)):
                y = block(y, f[top - 1 - i])
        line = _prob(self.line_head(y)) if self.cfg.lsb else None
        feat = torch.cat([y, torch.tanh(self.fam1(line))], 1) if self.fam1 is not None else y
        root = _prob(self.root_head(feat))
        if self.fam2 is not None:
            gate_in = torch.cat([line, root], 1) if line is not None else root
            feat = torch.cat([y, torch.tanh(self.fam2(gate_in))], 1)
        else:
            feat = y
        disp = self.disp_head(feat)
        if self.up_disp is not None:
            size = (x.shape[-2] // self.cfg.stride, x.shape[-1] // self.cfg.stride)
            root = F.interpolate(root, size=size, mode="bilinear", align_corners=True)
            line = F.interpolate(line, size=size, mode="bilinear", align_corners=True) if line is not None else None
            disp = self.up_disp(disp)
        if line is None:
            line = torch.ones_like(root)
        return {"root": root, "disp": disp, "line": line}


def create_model(name: str = "tiny", **overrides) -> TPLSD:
    """A TP-LSD network: ``res34``, ``lite``, ``hg``, ``tiny`` or ``mobile``; keywords override
    :class:`ModelConfig` fields (``lsb=False``, ``fam=False``, ``mcm=False`` for the ablations)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown model {name!r}; choose from {sorted(VARIANTS)}")
    cfg = ModelConfig(**{**asdict(VARIANTS[name]), **overrides})
    return TPLSD(cfg)


def fake_quantize(model: nn.Module, modules: List[str]) -> List[str]:
    """Train ``model`` for the 8-bit file :func:`tplsd.train.quantize.quantize_onnx` makes of it:
    each plain ``Conv2d`` in ``modules`` (the same module names) computes from its input rounded to
    8 bits over its range (a moving average of each batch's minimum and maximum, kept fixed in
    eval mode) and its weights rounded to 7 bits per output channel, with straight-through
    gradients. State dicts are unchanged (the ranges are buffers outside them; :func:`quant_ranges`
    reads them for a checkpoint). Returns the convolutions' names; ``ValueError`` names a module
    with none."""
    import types

    from .quantize import in_module

    found: Dict[str, List[str]] = {m: [] for m in modules}
    for name, conv in model.named_modules():
        for m in modules:
            if type(conv) is nn.Conv2d and in_module(name, m):
                found[m].append(name)
                # (low, high); 0, 0: unseen. Under torchrun each process keeps its own (rank 0's are checkpointed).
                conv.register_buffer("quant_range", torch.zeros(2, device=conv.weight.device), persistent=False)
                conv.forward = types.MethodType(_fake_quant_forward, conv)  # type: ignore[method-assign]
    if missing := [m for m, names in found.items() if not names]:
        raise ValueError(f"fake_quant: no convolution in module(s) {', '.join(map(repr, missing))}")
    return [n for names in found.values() for n in names]


def quant_ranges(model: nn.Module) -> Dict[str, List[float]]:
    """The input ranges of :func:`fake_quantize`'s convolutions, by module name."""
    return {n: m.quant_range.tolist() for n, m in model.named_modules() if hasattr(m, "quant_range")}


def _fake_quant_forward(self: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    x = x.float()
    r = cast(torch.Tensor, self.quant_range)
    if self.training:
        with torch.no_grad():
            seen = torch.stack([x.min().clamp(max=0), x.max().clamp(min=0)])
            r.copy_(seen if r[1] <= r[0] else 0.99 * r + 0.01 * seen)
    scale = ((r[1] - r[0]) / 255).clamp(min=1e-8)
    zero = torch.round(-r[0] / scale).clamp(0, 255).to(torch.int32)
    x = torch.fake_quantize_per_tensor_affine(x, scale, zero, 0, 255)
    w = self.weight.float()
    step = (w.detach().abs().flatten(1).amax(1) / 63).clamp(min=1e-12)
    w = torch.fake_quantize_per_channel_affine(w, step, torch.zeros_like(step, dtype=torch.int32), 0, -63, 63)
    return self._conv_forward(x, w, self.bias)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


@torch.no_grad()
def deformable_moments(model: nn.Module, batches) -> Dict[str, torch.Tensor]:
    """The second moment ``E[x x^T]`` over pixels (channels by channels) of what each
    :class:`Deformable` of ``model`` reads, over the input ``batches`` (run in eval mode)."""
    sums: Dict[str, torch.Tensor] = {}
    counts: Dict[str, int] = {}

    def hook(name):
        def record(_module, args):
            x = args[0].transpose(0, 1).reshape(args[0].shape[1], -1).double()
            sums[name] = sums.get(name, 0) + x @ x.T
            counts[name] = counts.get(name, 0) + x.shape[1]
        return record

    _run_hooked(model, batches, [m.register_forward_pre_hook(hook(n)) for n, m in model.named_modules()
                                 if isinstance(m, Deformable)])
    return {n: (sums[n] / counts[n]).float() for n in sums}


def _run_hooked(model: nn.Module, batches, handles) -> None:
    """Run ``model`` in eval mode on each of ``batches`` for what its hooks ``handles`` record;
    then restore its mode and remove the hooks."""
    was = model.training
    try:
        model.eval()
        for x in batches:
            model(x)
    finally:
        model.train(was)
        for h in handles:
            h.remove()


@torch.no_grad()
def reduce_deformables(full: "TPLSD", reduced: "TPLSD", moments: Optional[Dict[str, torch.Tensor]] = None) -> None:
    """Start ``reduced`` (``cfg.deform_in`` = r) from ``full``, the same network whose deformable
    convs read their whole input or another projection of it: everything else is copied, and each
    deformable layer gets the rank-r projection that best keeps what its offset conv and its
    deformable conv compute on the whole input (through ``full``'s projection, if it has one). The
    two filter banks, stacked as (outputs x taps) by input channels and each scaled to unit norm,
    are factored by SVD; with ``moments`` (:func:`deformable_moments` of ``full``: of the whole
    input) in the norm those inputs give them, else in the plain Frobenius norm. At r = the input
    width, or at least ``full``'s projection width, the result is exact. ``ValueError`` if the two
    networks differ in anything else."""
    if {**asdict(full.cfg), "deform_in": 0} != {**asdict(reduced.cfg), "deform_in": 0} or not reduced.cfg.deform_in:
        raise ValueError(f"reduce_deformables: needs two networks that differ in deform_in alone, the second with it, "
                         f"got {full.cfg} / {reduced.cfg}")
    mods = dict(reduced.named_modules())
    deform = {n for n, m in full.named_modules() if isinstance(m, Deformable)}
    missing = reduced.load_state_dict({k: v for k, v in full.state_dict().items() if k.rsplit(".", 2)[0] not in deform},
                                      strict=False).missing_keys
    if any(k.rsplit(".", 2)[0] not in deform for k in missing):
        raise AssertionError(f"reduce_deformables: not copied: {[k for k in missing if k.rsplit('.', 2)[0] not in deform]}")
    for name, src in full.named_modules():
        if not isinstance(src, Deformable):
            continue
        dst = mods[name]
        assert isinstance(dst, Deformable) and dst.reduce is not None
        r, cin = dst.reduce.weight.shape[:2]
        if moments is not None and name in moments:
            lam, q = torch.linalg.eigh(moments[name].double())
            lam = lam.clamp_min(1e-8 * float(lam.max()))
            root, inv = q @ torch.diag(lam.sqrt()) @ q.T, q @ torch.diag(lam.rsqrt()) @ q.T
        else:
            root = inv = torch.eye(cin, dtype=torch.float64)
        banks = [src.conv.weight.double(), src.offset.weight.double()]
        if src.reduce is not None:  # the filters on the whole input: through the projection, which has no bias
            proj = src.reduce.weight.double().flatten(1)  # (its width, cin)
            banks = [torch.einsum("orhw,rc->ochw", w, proj) for w in banks]
        rows = [w.permute(0, 2, 3, 1).reshape(-1, cin) for w in banks]  # (out x taps) by in
        stacked = torch.cat([m / m.norm() for m in rows]) @ root
        basis = torch.linalg.svd(stacked, full_matrices=False).Vh[:r].T  # (in, r), in the whitened space
        dst.reduce.weight.copy_((basis.T @ inv).float().view(r, cin, 1, 1))
        for w, m, layer in zip(banks, rows, (dst.conv, dst.offset)):
            b = (m @ root @ basis).view(w.shape[0], 3, 3, r).permute(0, 3, 1, 2)
            layer.weight.copy_(b.float())
        cast(torch.Tensor, dst.offset.bias).copy_(cast(torch.Tensor, src.offset.bias))


@torch.no_grad()
def factor_decoder(full: "TPLSD", reduced: "TPLSD", batches, steps: int = 0) -> List[float]:
    """Start ``reduced`` (with ``cfg.decoder_rank``) from ``full``, the same network at full rank:
    everything else is copied, and each 3x3 conv of M-LSD's decoder with a rank r > 0 becomes a
    3x3 conv to r channels and a 1x1 conv back, the best rank-r fit of what it computes on the
    input ``batches`` (the principal components of its outputs over pixels: y ~ mean + U U^T
    (y - mean), U the top r). At r = the width the result is exact. Then ``steps`` Adam steps
    (lr 1e-3, a tenth of it for the last quarter; one batch each, in turn) fit the factored
    convs to the full decoder's output on the same batches, through the ReLUs and residuals that
    the components do not see. Returns the decoder output's mean squared error before and after
    the steps. ``ValueError`` if the two networks differ in anything else."""
    if {**asdict(full.cfg), "decoder_rank": []} != {**asdict(reduced.cfg), "decoder_rank": []} \
            or any(full.cfg.decoder_rank) or not any(reduced.cfg.decoder_rank):
        raise ValueError(f"factor_decoder: needs a network without decoder_rank and the same with it, got "
                         f"{full.cfg} / {reduced.cfg}")
    ranks = {f"decoder.{c}": int(r) for c, r in zip(MlsdDecoder.factored, reduced.cfg.decoder_rank) if r}
    src_mods, dst_mods = dict(full.named_modules()), dict(reduced.named_modules())

    def renamed(key: str) -> str:  # a factored conv's batch norm moves from index 1 to 2
        for c in ranks:
            if key.startswith(c + ".1."):
                return c + ".2." + key[len(c) + 3:]
        return key

    state = {renamed(k): v for k, v in full.state_dict().items() if not any(k.startswith(c + ".0.") for c in ranks)}
    missing = reduced.load_state_dict(state, strict=False).missing_keys
    if any(not any(k.startswith(c + ".") for c in ranks) for k in missing):
        raise AssertionError(f"factor_decoder: not copied: {missing}")
    sums: Dict[str, torch.Tensor] = {}
    outer: Dict[str, torch.Tensor] = {}
    counts: Dict[str, int] = {}

    def hook(name):
        def record(_module, _args, out):
            y = out.transpose(0, 1).reshape(out.shape[1], -1).double()
            sums[name] = sums.get(name, 0) + y.sum(1)
            outer[name] = outer.get(name, 0) + y @ y.T
            counts[name] = counts.get(name, 0) + y.shape[1]
        return record

    pairs: List[Tuple[List[torch.Tensor], torch.Tensor]] = []  # the decoder's inputs and output, per batch

    def keep(_module, args, out):
        pairs.append((list(args[0]), out))

    handles = [src_mods[c + ".0"].register_forward_hook(hook(c)) for c in ranks]
    _run_hooked(full, batches, handles + [src_mods["decoder"].register_forward_hook(keep)])
    for c, r in ranks.items():
        src = cast(nn.Conv2d, src_mods[c + ".0"])
        narrow, widen = cast(nn.Conv2d, dst_mods[c + ".0"]), cast(nn.Conv2d, dst_mods[c + ".1"])
        mean = sums[c] / counts[c]
        cov = outer[c] / counts[c] - torch.outer(mean, mean)
        u = torch.linalg.eigh(cov).eigenvectors[:, -r:]  # (out, r): the top r components
        narrow.weight.copy_(torch.einsum("or,oihw->rihw", u, src.weight.double()).float())
        bias = cast(torch.Tensor, src.bias).double() if src.bias is not None else torch.zeros_like(mean)
        cast(torch.Tensor, narrow.bias).copy_((u.T @ (bias - mean)).float())
        widen.weight.copy_(u.float().view(*widen.weight.shape))
        cast(torch.Tensor, widen.bias).copy_(mean.float())
    decoder = cast(nn.Module, reduced.decoder)
    params = [p for c in ranks for i in (0, 1) for p in dst_mods[f"{c}.{i}"].parameters()]

    def error() -> float:
        return sum(float(F.mse_loss(decoder(f), y)) for f, y in pairs) / len(pairs)

    was = decoder.training
    decoder.eval()  # its batch norms keep their statistics
    before = error()
    opt = torch.optim.Adam(params, lr=1e-3)
    with torch.enable_grad():
        for k in range(steps):
            if k == (3 * steps) // 4:  # the last quarter at a tenth of the rate
                opt.param_groups[0]["lr"] = 1e-4
            f, y = pairs[k % len(pairs)]
            opt.zero_grad()
            F.mse_loss(decoder(f), y).backward()
            opt.step()
    after = error()
    decoder.train(was)
    return [before, after]
