"""BEV decoder (appendix "Decoders for BEV Representations").

A shared trunk: ResNet-18's stem and first three stages (strides 2, 2, 4, 8; widths 64, 64, 128, 256; no max
pool), then three x2 upsamplings, each added to the skip of the same resolution, back to full resolution with
``model.decoder.trunk_channels`` channels; then heads of two convolutions (3x3-BN-ReLU, 1x1) each. Every frame is
decoded (past, present and future, batched as B x S'); the HD-map head runs on the present frame only.

Reference-compatible options (OpenDriveLab/ST-P3 models/decoder.py): ``model.decoder.upsample_kernel=1`` (1x1
convs in the upsampling path), ``model.decoder.input_skip=identity`` (the full-resolution skip is the input
itself), ``model.decoder.zero_init_residual`` (ResNet blocks start as identities); ``model.decoder.heads``
selects the heads built (the reference builds some only when enabled).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torchvision.models.resnet import BasicBlock

from stp3.config import Config

RESNET18_WIDTHS = (64, 128, 256)  # widths of ResNet-18's stem + layer1, layer2, layer3


class _UpAdd(nn.Module):
    """x2 bilinear upsampling, k x k conv-BN to the skip's channels, plus the skip."""

    def __init__(self, cin: int, cout: int, k: int = 3):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x, skip):
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(x) + skip


def _basic_stage(cin: int, cout: int, stride: int, zero_init_residual: bool) -> nn.Sequential:
    """Two ResNet basic blocks (the first strided, with a 1x1 conv-BN shortcut when the shape changes),
    initialised as torchvision initialises ResNet: He-normal convs (fan-out), BatchNorm 1 / 0, and the blocks'
    last BatchNorm at 0 with ``zero_init_residual``."""
    down = None
    if stride != 1 or cin != cout:
        down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
    stage = nn.Sequential(BasicBlock(cin, cout, stride, down), BasicBlock(cout, cout))
    for m in stage.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    if zero_init_residual:
        for block in stage:
            nn.init.zeros_(block.bn2.weight)
    return stage


def _head(c: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c, c, 3, padding=1, bias=False),
        nn.BatchNorm2d(c),
        nn.ReLU(inplace=True),
        nn.Conv2d(c, cout, 1),
    )


class Decoder(nn.Module):
    """forward(x (B, S', C, X, Y), present_index) -> dict:
    'segmentation', 'pedestrian' (B, S', 2, X, Y) logits; 'hdmap' (B, 2L, X, Y) logits of the present frame
    (2 per layer of ``data.hdmap_layers``); 'instance_center' (B, S', 1, X, Y) in [0, 1]; 'instance_offset',
    'instance_flow' (B, S', 2, X, Y); 'costvolume' (B, S', X, Y). C = ``model.bev_channels``. Only the heads of
    ``model.decoder.heads`` are built and returned.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        dcfg = cfg.model.decoder
        cin = cfg.model.bev_channels
        c = dcfg.trunk_channels
        k = dcfg.upsample_kernel
        w1, w2, w3 = dcfg.widths
        res = torchvision.models.resnet18(weights=None, zero_init_residual=dcfg.zero_init_residual)
        if (w1, w2, w3) != RESNET18_WIDTHS:  # ResNet-18's own (and its random stream) unless narrowed
            res.bn1 = nn.BatchNorm2d(w1)
            res.layer1 = _basic_stage(w1, w1, 1, dcfg.zero_init_residual)
            res.layer2 = _basic_stage(w1, w2, 2, dcfg.zero_init_residual)
            res.layer3 = _basic_stage(w2, w3, 2, dcfg.zero_init_residual)
        self.stem = nn.Sequential(nn.Conv2d(cin, w1, 7, 2, 3, bias=False), res.bn1, res.relu)
        self.layer1, self.layer2, self.layer3 = res.layer1, res.layer2, res.layer3
        self.up3 = _UpAdd(w3, w2, k)
        self.up2 = _UpAdd(w2, w1, k)
        self.up1 = _UpAdd(w1, c, k)
        self.skip0 = nn.Conv2d(cin, c, 1) if dcfg.input_skip == "conv" else nn.Identity()
        n_out = {
            "segmentation": 2,
            "pedestrian": 2,
            "hdmap": 2 * len(cfg.data.hdmap_layers),
            "instance_center": 1,
            "instance_offset": 2,
            "instance_flow": 2,
            "costvolume": 1,
        }
        self.channels_last = cfg.model.channels_last
        self.heads = nn.ModuleDict({name: _head(c, n_out[name]) for name in dcfg.heads})
        if self.channels_last:  # the kernels as well: oneDNN's fast path needs both in NHWC
            self.to(memory_format=torch.channels_last)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """x (B*, C, X, Y) -> (B*, trunk_channels, X, Y)."""
        s1 = self.layer1(self.stem(x))  # /2, 64
        s2 = self.layer2(s1)  # /4, 128
        s3 = self.layer3(s2)  # /8, 256
        return self.up1(self.up2(self.up3(s3, s2), s1), self.skip0(x))

    def forward(self, x: torch.Tensor, present_index: int) -> dict[str, torch.Tensor]:
        B, S = x.shape[:2]
        x = x.flatten(0, 1)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        feat = self.trunk(x)
        feat_s = feat.view(B, S, *feat.shape[1:])
        out = {}
        for name, head in self.heads.items():
            if name == "hdmap":
                out[name] = head(feat_s[:, present_index]).contiguous()
                continue
            y = head(feat).contiguous()  # NCHW again (a no-op unless channels-last)
            y = y.view(B, S, *y.shape[1:])
            if name == "instance_center":
                y = torch.sigmoid(y)
            elif name == "costvolume":
                y = y[:, :, 0]
            out[name] = y
        return out
