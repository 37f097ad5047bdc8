"""Image encoder: a torchvision EfficientNet (or MobileNetV3) trunk giving C feature channels and D depth logits
at stride 8.

The trunk is torchvision's ``efficientnet_bX`` cut after stage 5 (stride 16); the stride-8 features are the end
of stage 3. ``mobilenet_v3_large`` / ``_small`` (ours, for a CPU: no SiLU, fewer expanded channels at high
resolution; the trunk's training step a half / a quarter of efficientnet_b0's on 64 x 128 images) are cut the
same way, at their own stride-8 and stride-16 ends (``TRUNK_TAPS``). Two heads (``model.encoder.head``):

- ``shared`` (ours): the stride-16 features are upsampled to stride 8 and fused with the stride-8 ones by two
  3x3 convolutions; a 1x1 convolution gives C + D channels, split into features and depth logits;
- ``reference`` (OpenDriveLab/ST-P3 ``models/encoder.py``): a features head and a depth head, each an ASPP head
  on the stride-16 features (hidden 64, output channels unchanged) followed by an upsample-and-concat block
  with the stride-8 features (two 3x3 conv-BN-ReLU; so the depth logits are non-negative there too).

``model.encoder.padding=tf_same`` gives the trunk efficientnet_pytorch's padding (the reference's trunk):
TensorFlow "SAME" padding computed once for the network's native resolution (380 x 380 for B4), whatever the
input size. It differs from torchvision's symmetric padding only on the stride-2 3x3 convolutions (pad 0 before,
1 after); ``model.encoder.bn_eps`` sets the trunk's BatchNorm eps (efficientnet_pytorch 1e-3).

ImageNet weights (``model.encoder.pretrained``): from ``model.encoder.weights`` when set (torchvision's state
dict, or efficientnet_pytorch's, whose names are translated), else through torchvision's weights API (cached in
$TORCH_HOME/hub/checkpoints, downloaded once).
"""

from __future__ import annotations

import math
import os
import re

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from stp3.config import Config
from stp3.errors import UserError
from stp3.models.layers import ASPPHead, UpsampleConcat

# indices into torchvision's ``features`` of each trunk: the last blocks at stride 8 and at stride 16
TRUNK_TAPS = {
    **{f"efficientnet_b{i}": (3, 5) for i in range(8)},
    "mobilenet_v3_large": (6, 12),
    "mobilenet_v3_small": (3, 8),
}
# the resolution each EfficientNet was designed for; efficientnet_pytorch computes its static "SAME" padding
# for it (efficientnet_pytorch/utils.py, efficientnet_params)
NATIVE_RESOLUTION = {
    "efficientnet_b0": 224,
    "efficientnet_b1": 240,
    "efficientnet_b2": 260,
    "efficientnet_b3": 300,
    "efficientnet_b4": 380,
    "efficientnet_b5": 456,
    "efficientnet_b6": 528,
    "efficientnet_b7": 600,
}


def _conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


def pretrained_weights_path(name: str) -> str:
    """Where torchvision keeps the ImageNet weights of ``name``: $TORCH_HOME/hub/checkpoints/<file>."""
    weights = torchvision.models.get_model_weights(name).DEFAULT
    return os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(weights.url))


def _torchvision_block_names(net: nn.Module) -> list[str]:
    """The MBConv blocks of ``net.features`` in order: 'features.<stage>.<j>' (efficientnet_pytorch's _blocks.i)."""
    return [f"features.{s}.{j}" for s in range(1, len(net.features) - 1) for j in range(len(net.features[s]))]


def efficientnet_pytorch_to_torchvision(state: dict, net: nn.Module) -> dict:
    """Translate an efficientnet_pytorch (lukemelas) state dict into torchvision's names for ``net``.

    state: name -> tensor with '_conv_stem', '_bn0', '_blocks.<i>.(_expand_conv|_bn0|_depthwise_conv|_bn1|
    _se_reduce|_se_expand|_project_conv|_bn2)', '_conv_head', '_bn1', '_fc'; returns torchvision's names. A name
    it does not know is a UserError.
    """
    blocks = _torchvision_block_names(net)
    head = f"features.{len(net.features) - 1}"
    fixed = {
        "_conv_stem": "features.0.0",
        "_bn0": "features.0.1",
        "_conv_head": f"{head}.0",
        "_bn1": f"{head}.1",
        "_fc": "classifier.1",
    }
    out = {}
    for name, value in state.items():
        m = re.fullmatch(r"_blocks\.(\d+)\.(\w+)\.(\w+)", name)
        if m:
            i, part, tensor = int(m.group(1)), m.group(2), m.group(3)
            if i >= len(blocks):
                raise UserError(
                    f"efficientnet_pytorch weights: block {i} does not exist in torchvision's "
                    f"{len(blocks)}-block trunk (another EfficientNet size?)"
                )
            # expansion 1 blocks have no expand conv: torchvision's sequence starts at the depthwise conv
            base = 0 if f"_blocks.{i}._expand_conv.weight" in state else -1
            parts = {
                "_expand_conv": (0, 0),
                "_bn0": (0, 1),
                "_depthwise_conv": (1, 0),
                "_bn1": (1, 1),
                "_se_reduce": (2, "fc1"),
                "_se_expand": (2, "fc2"),
                "_project_conv": (3, 0),
                "_bn2": (3, 1),
            }
            if part not in parts:
                raise UserError(f"efficientnet_pytorch weights: unknown tensor '{name}'")
            k, sub = parts[part]
            out[f"{blocks[i]}.block.{k + base}.{sub}.{tensor}"] = value
            continue
        stem, _, tensor = name.partition(".")
        if stem not in fixed:
            raise UserError(f"efficientnet_pytorch weights: unknown tensor '{name}'")
        out[f"{fixed[stem]}.{tensor}"] = value
    return out


def _load_weights_file(path: str, net: nn.Module, name: str) -> None:
    """Load a local ImageNet state dict (torchvision's or efficientnet_pytorch's names) into ``net``."""
    if not os.path.isfile(path):
        raise UserError(f"model.encoder.weights: no file {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a pickle with code, a truncated file, not a torch file at all
        raise UserError(
            f"model.encoder.weights: {path} is not a readable state dict ({type(e).__name__}: "
            f"{str(e).splitlines()[0] if str(e) else ''})"
        ) from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise UserError(f"model.encoder.weights: {path} does not hold a state dict (name -> tensor)")
    if any(k.startswith("_blocks.") for k in state):
        state = efficientnet_pytorch_to_torchvision(state, net)
    missing, unexpected = net.load_state_dict(state, strict=False)
    # only the stages the encoder keeps (up to stride 16) must be there; anything else means another architecture
    kept = tuple(f"features.{s}." for s in range(TRUNK_TAPS[name][1] + 1))
    missing = [k for k in missing if k.startswith(kept)]
    unexpected = [k for k in unexpected if not k.startswith("classifier")]
    if missing or unexpected:
        what = missing[:3] if missing else unexpected[:3]
        raise UserError(
            f"model.encoder.weights: {path} does not fit torchvision's {name} "
            f"({'missing' if missing else 'unexpected'} tensors, e.g. {what})"
        )


def build_efficientnet(name: str, pretrained: bool, weights: str = "") -> nn.Module:
    """torchvision ``name`` (a ``TRUNK_TAPS`` trunk); with ``pretrained`` its ImageNet weights, from the file ``weights`` when
    given, else through torchvision's weights API (a download the first time; a failure is one UserError line
    naming both ways)."""
    net = torchvision.models.get_model(name, weights=None)
    if not pretrained:
        return net
    if weights:
        _load_weights_file(weights, net, name)
        return net
    api = torchvision.models.get_model_weights(name).DEFAULT
    try:
        state = api.get_state_dict(progress=False, check_hash=True)
    except Exception as e:  # no network, a proxy, a corrupt cache: the user has two ways out
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(
            f"ImageNet weights for {name} unavailable ({reason}): let torchvision download {api.url} "
            f"to {pretrained_weights_path(name)} (internet, or copy the file there), or set "
            f"model.encoder.weights=PATH to a local copy (or model.encoder.pretrained=false)"
        ) from None
    net.load_state_dict(state)
    return net


class _StaticPadConv2d(nn.Conv2d):
    """Conv2d with a fixed (left, right, top, bottom) zero padding applied before an unpadded convolution:
    (B, Cin, H, W) -> (B, Cout, (H + top + bottom - k) // s + 1, (W + left + right - k) // s + 1) for dilation 1."""

    def __init__(self, conv: nn.Conv2d, pad: tuple[int, int, int, int]):
        super().__init__(
            conv.in_channels,
            conv.out_channels,
            conv.kernel_size,
            conv.stride,
            0,
            conv.dilation,
            conv.groups,
            conv.bias is not None,
        )
        self.static_pad = pad
        with torch.no_grad():
            self.weight.copy_(conv.weight)
            if conv.bias is not None:
                self.bias.copy_(conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, self.static_pad))


def _same_pad(size: int, k: int, s: int, d: int) -> tuple[int, int]:
    """TensorFlow 'SAME' padding (before, after) of one axis of length ``size``."""
    total = max((math.ceil(size / s) - 1) * s + (k - 1) * d + 1 - size, 0)
    return total // 2, total - total // 2


def apply_tf_same_padding(features: nn.Module, native: int) -> None:
    """Replace, in place, every conv of ``features`` whose TF-'SAME' padding for a ``native`` x ``native`` input
    differs from its symmetric padding by a statically padded conv (same parameters, same names)."""
    size = [native, native]
    for parent in list(features.modules()):
        for child_name, conv in list(parent.named_children()):
            if not isinstance(conv, nn.Conv2d) or conv.kernel_size == (1, 1):
                continue  # 1x1 convs: no padding, stride 1 (the SE convs see a 1x1 map)
            (kh, kw), (sh, sw), (dh, dw) = conv.kernel_size, conv.stride, conv.dilation
            top, bottom = _same_pad(size[0], kh, sh, dh)
            left, right = _same_pad(size[1], kw, sw, dw)
            size = [math.ceil(size[0] / sh), math.ceil(size[1] / sw)]
            ph, pw = conv.padding
            if (top, bottom, left, right) != (ph, ph, pw, pw):
                setattr(parent, child_name, _StaticPadConv2d(conv, (left, right, top, bottom)))


class Encoder(nn.Module):
    """EfficientNet / MobileNetV3 trunk -> (features, depth logits) at stride 8.

    forward(image: (B*, 3, H, W)) -> (features (B*, C, H/8, W/8), depth_logits (B*, D, H/8, W/8)),
    C = ``model.encoder.out_channels``, D = ``cfg.depth_bins``.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        ecfg = cfg.model.encoder
        if ecfg.downsample != 8:
            raise UserError(
                f"config key 'model.encoder.downsample': only 8 is supported, got {ecfg.downsample}"
            )
        net = build_efficientnet(ecfg.name, ecfg.pretrained, ecfg.weights)
        if ecfg.padding == "tf_same":
            apply_tf_same_padding(net.features, NATIVE_RESOLUTION[ecfg.name])
        for m in net.features.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eps = ecfg.bn_eps
        # keep the stages up to stride 16; the deeper (stride 32) ones are unused
        s8, s16 = TRUNK_TAPS[ecfg.name]
        self.stem = net.features[: s8 + 1]
        self.deep = net.features[s8 + 1 : s16 + 1]
        c8 = _last_out_channels(self.stem)
        c16 = _last_out_channels(self.deep)
        self.out_channels = ecfg.out_channels
        self.depth_bins = cfg.depth_bins
        self.head_kind = ecfg.head
        self.channels_last = cfg.model.channels_last
        if ecfg.head == "reference":
            self.feature_head = ASPPHead(c16, c16, 64)
            self.feature_up = UpsampleConcat(c16 + c8, ecfg.out_channels)
            self.depth_head = ASPPHead(c16, c16, 64)
            self.depth_up = UpsampleConcat(c16 + c8, cfg.depth_bins)
        else:
            mid = max(ecfg.out_channels, 128)
            self.fuse = nn.Sequential(_conv_bn_relu(c8 + c16, mid), _conv_bn_relu(mid, mid))
            self.head = nn.Conv2d(mid, ecfg.out_channels + cfg.depth_bins, 1)
        if (
            self.channels_last
        ):  # kernels too: oneDNN's fast path needs both in NHWC (10x on depthwise backward)
            self.to(memory_format=torch.channels_last)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """image: (B*, 3, H, W) -> features (B*, C, H/8, W/8), depth logits (B*, D, H/8, W/8)."""
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        x8 = self.stem(image)
        x16 = self.deep(x8)
        if self.head_kind == "reference":
            feat, depth = self.feature_up(self.feature_head(x16), x8), self.depth_up(self.depth_head(x16), x8)
        else:
            up = F.interpolate(x16, size=x8.shape[-2:], mode="bilinear", align_corners=False)
            out = self.head(self.fuse(torch.cat([x8, up], 1)))
            feat, depth = out[:, : self.out_channels], out[:, self.out_channels :]
        if self.channels_last:  # the lift indexes them as NCHW
            feat, depth = feat.contiguous(), depth.contiguous()
        return feat, depth


def _last_out_channels(seq: nn.Module) -> int:
    convs = [m for m in seq.modules() if isinstance(m, nn.Conv2d)]
    return convs[-1].out_channels
