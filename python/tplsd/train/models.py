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
transposed conv), and ``tiny``, a compact network of our own for CPUs (narrow ResNet18-style
encoder, ``lite`` heads). Ablation switches: ``lsb``, ``fam``, ``mcm`` (the paper's Table 2 rows);
PFM's alpha is a decoding setting.

Outputs: ``{"root": (B, 1, H, W) in (0, 1), "disp": (B, 4, H, W) in output-map pixels,
"line": (B, 1, H, W) in (0, 1)}``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, List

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
    """3x3 modulated deformable conv (DCNv2): offsets and a sigmoid mask from a plain 3x3 conv."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.offset = nn.Conv2d(cin, 27, 3, 1, 1)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)
        self.conv = DeformConv2d(cin, cout, 3, 1, 1, bias=False)

    def forward(self, x):
        o = self.offset(x)
        return self.conv(x, o[:, :18], torch.sigmoid(o[:, 18:]))


def _prob(x):
    return torch.sigmoid(x).clamp(1e-4, 1 - 1e-4)


@dataclass
class ModelConfig:
    """Architecture settings; the variant presets are in :data:`VARIANTS`."""

    widths: List[int]
    blocks: List[int]
    stem: int = 64
    decoder: List[int] = None  # output widths of the decoder blocks, deepest first
    full_res: bool = True  # four decoder blocks (heads at input resolution) or three (half)
    head: int = 64
    lsb: bool = True  # line segmentation branch
    fam: bool = True  # feature attention: line (and root) maps fed back
    mcm: bool = True  # deformable + dilated convs in the root head (else plain 3x3 convs)
    input_size: int = 320


VARIANTS: Dict[str, ModelConfig] = {
    "res34": ModelConfig(widths=[64, 128, 256, 512], blocks=[3, 4, 6, 3], decoder=[256, 128, 64, 64]),
    "lite": ModelConfig(widths=[64, 128, 256, 512], blocks=[3, 4, 6, 3], decoder=[256, 128, 64], full_res=False),
    "tiny": ModelConfig(widths=[24, 48, 96, 192], blocks=[1, 1, 2, 1], stem=16, decoder=[96, 48, 32], full_res=False,
                        head=32),
}


class TPLSD(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg.widths, cfg.blocks, cfg.stem)
        ch = self.encoder.channels  # [stem, w1, w2, w3, w4]
        n = len(cfg.decoder)
        blocks, deep = [], ch[4]
        for i in range(n):
            skip = ch[3 - i]
            blocks.append(DecoderBlock(deep, skip, cfg.decoder[i]))
            deep = cfg.decoder[i]
        self.decoder = nn.ModuleList(blocks)
        c, h = deep, cfg.head
        if cfg.lsb:
            self.line_head = nn.Sequential(conv_bn_relu(c, h), nn.Conv2d(h, 1, 3, 1, 1))
        extra = 1 if (cfg.lsb and cfg.fam) else 0
        self.fam1 = nn.Conv2d(1, 1, 1) if extra else None
        first = nn.Sequential(Deformable(c + extra, h), nn.BatchNorm2d(h), nn.ReLU(inplace=True)) if cfg.mcm \
            else conv_bn_relu(c + extra, h)
        dil = 2 if cfg.mcm else 1
        self.root_head = nn.Sequential(first, conv_bn_relu(h, h, dilation=dil), conv_bn_relu(h, h, dilation=dil),
                                       nn.Conv2d(h, 1, 3, 1, 1))
        self.fam2 = nn.Conv2d(2 if cfg.lsb else 1, 1, 1) if cfg.fam else None
        cd = c + (1 if cfg.fam else 0)
        self.disp_head = nn.Sequential(nn.Sequential(Deformable(cd, h), nn.BatchNorm2d(h), nn.ReLU(inplace=True)),
                                       conv_bn_relu(h, h), conv_bn_relu(h, h), nn.Conv2d(h, 4, 1))
        self.up_disp = None if cfg.full_res else nn.ConvTranspose2d(4, 4, 2, 2)

    def forward(self, x) -> Dict[str, torch.Tensor]:
        f = self.encoder(x)
        y = f[4]
        for i, block in enumerate(self.decoder):
            y = block(y, f[3 - i])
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
            size = x.shape[-2:]
            root = F.interpolate(root, size=size, mode="bilinear", align_corners=True)
            line = F.interpolate(line, size=size, mode="bilinear", align_corners=True) if line is not None else None
            disp = self.up_disp(disp)
        if line is None:
            line = torch.ones_like(root)
        return {"root": root, "disp": disp, "line": line}


def create_model(name: str = "tiny", **overrides) -> TPLSD:
    """A TP-LSD network: ``res34``, ``lite`` or ``tiny``; keywords override :class:`ModelConfig`
    fields (``lsb=False``, ``fam=False``, ``mcm=False`` for the ablations)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown model {name!r}; choose from {sorted(VARIANTS)}")
    cfg = ModelConfig(**{**asdict(VARIANTS[name]), **overrides})
    return TPLSD(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
