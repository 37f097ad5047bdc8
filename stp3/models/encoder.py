"""Image encoder: a torchvision EfficientNet trunk giving C feature channels and D depth logits at stride 8.

The stride-16 features (end of stage 5 of ``features``) are upsampled to stride 8 and fused with the stride-8
features (end of stage 3) by two 3x3 convolutions; a 1x1 convolution then gives C + D channels, split into the
image features and the depth logits (Lift-Splat style, one head for both).
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from stp3.config import Config
from stp3.errors import UserError

# indices into torchvision's EfficientNet ``features``: outputs at stride 8 and stride 16
_STRIDE8_STAGE = 3
_STRIDE16_STAGE = 5


def _conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def pretrained_weights_path(name: str) -> str:
    """Where torchvision looks for the ImageNet weights of ``name``: $TORCH_HOME/hub/checkpoints/<file>."""
    weights = torchvision.models.get_model_weights(name).DEFAULT
    return os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(weights.url))


def build_efficientnet(name: str, pretrained: bool) -> nn.Module:
    """torchvision ``efficientnet_bX`` (ImageNet weights when ``pretrained``; the file must already be cached,
    since downloads are not assumed to work: a UserError says where to put it)."""
    if not pretrained:
        return torchvision.models.get_model(name, weights=None)
    path = pretrained_weights_path(name)
    if not os.path.isfile(path):
        url = torchvision.models.get_model_weights(name).DEFAULT.url
        raise UserError(f"ImageNet weights for {name} not found: download {url} to {path} "
                        f"(or set TORCH_HOME), or set model.encoder.pretrained=false")
    return torchvision.models.get_model(name, weights="DEFAULT")


class Encoder(nn.Module):
    """EfficientNet trunk -> (features, depth logits) at stride 8.

    forward(image: (B*, 3, H, W)) -> (features (B*, C, H/8, W/8), depth_logits (B*, D, H/8, W/8)),
    C = ``model.encoder.out_channels``, D = ``cfg.depth_bins``.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        ecfg = cfg.model.encoder
        if ecfg.downsample != 8:
            raise UserError(f"config key 'model.encoder.downsample': only 8 is supported, got {ecfg.downsample}")
        net = build_efficientnet(ecfg.name, ecfg.pretrained)
        # keep the stages up to stride 16; the deeper (stride 32) ones are unused
        self.stem = net.features[: _STRIDE8_STAGE + 1]
        self.deep = net.features[_STRIDE8_STAGE + 1: _STRIDE16_STAGE + 1]
        c8 = _last_out_channels(self.stem)
        c16 = _last_out_channels(self.deep)
        self.out_channels = ecfg.out_channels
        self.depth_bins = cfg.depth_bins
        mid = max(ecfg.out_channels, 128)
        self.fuse = nn.Sequential(_conv_bn_relu(c8 + c16, mid), _conv_bn_relu(mid, mid))
        self.head = nn.Conv2d(mid, ecfg.out_channels + cfg.depth_bins, 1)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """image: (B*, 3, H, W) -> features (B*, C, H/8, W/8), depth logits (B*, D, H/8, W/8)."""
        x8 = self.stem(image)
        x16 = self.deep(x8)
        up = F.interpolate(x16, size=x8.shape[-2:], mode="bilinear", align_corners=False)
        out = self.head(self.fuse(torch.cat([x8, up], 1)))
        return out[:, : self.out_channels], out[:, self.out_channels:]


def _last_out_channels(seq: nn.Module) -> int:
    convs = [m for m in seq.modules() if isinstance(m, nn.Conv2d)]
    return convs[-1].out_channels
