"""Building blocks shared by the network's reference-compatible options (``--config paper-reference``).

Each block computes what the named block of OpenDriveLab/ST-P3 computes (``stp3/layers/convolutions.py``,
``stp3/layers/temporal.py``), written here; stp3/compat/mapping.py names the reference tensor of every parameter.

- :class:`ASPPHead`: atrous spatial pyramid pooling (1x1 + three dilated 3x3 branches + image pooling, 1x1
  projection), then 3x3 conv-BN-ReLU and a 1x1 conv (the reference's ``DeepLabHead``);
- :class:`UpsampleConcat`: x2 bilinear upsampling, concatenated after the skip, two 3x3 conv-BN-ReLU;
- :class:`Bottleneck`: 1x1 down-projection, 3x3 (stride 2 when downsampling), 1x1 up-projection, each BN-ReLU,
  plus a (max-pooled) 1x1 conv-BN skip;
- :class:`LNBottleneck`: 7x7 / 1x1 / 3x3 convolutions, each followed by a channel LayerNorm and GELU, plus a
  1x1 conv-GELU skip (the reference's ``Bottleblock``);
- :class:`ConvNeXtBlock`: depthwise 7x7, LayerNorm, MLP x4 with GELU, layer scale, residual;
- :class:`LinearConvGRU`: a convolutional GRU with a linear candidate and ``(1 - reset)`` on the state.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(cin: int, cout: int, k: int = 1, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv2d (no bias, 'same' symmetric padding) + BN + ReLU: (B, cin, H, W) -> (B, cout, H/stride, W/stride)."""
    pad = dilation * (k - 1) // 2
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ASPPHead(nn.Module):
    """forward(x (B, cin, H, W)) -> (B, cout, H, W). ``hidden`` channels per branch; rates of the dilated
    branches 12, 24, 36. The projection's dropout (p 0.5) is active in training only, as in the reference."""

    def __init__(self, cin: int, cout: int, hidden: int, rates: tuple[int, ...] = (12, 24, 36)):
        super().__init__()
        self.branches = nn.ModuleList(
            [conv_bn_relu(cin, hidden)] + [conv_bn_relu(cin, hidden, 3, dilation=r) for r in rates]
        )
        self.pool = conv_bn_relu(cin, hidden)  # on the global average
        self.project = conv_bn_relu((len(rates) + 2) * hidden, hidden)
        self.dropout = nn.Dropout(0.5)
        self.conv = conv_bn_relu(hidden, hidden, 3)
        self.out = nn.Conv2d(hidden, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, cin, H, W) -> (B, cout, H, W)."""
        outs = [b(x) for b in self.branches]
        # the pooled branch is constant over the map (bilinear upsampling of a 1x1 map is a broadcast)
        outs.append(self.pool(F.adaptive_avg_pool2d(x, 1)).expand(-1, -1, *x.shape[-2:]))
        return self.out(self.conv(self.dropout(self.project(torch.cat(outs, 1)))))


class UpsampleConcat(nn.Module):
    """forward(x (B, c1, h, w), skip (B, c2, 2h, 2w)) -> (B, cout, 2h, 2w); channels concatenated as [skip, x]."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([skip, x], 1))


class Bottleneck(nn.Module):
    """forward(x (B, cin, H, W)) -> (B, cout, ceil(H/s), ceil(W/s)), s = 2 when ``downsample``.

    Bottleneck channels cin // 2. The skip is the identity when cin == cout and not downsampling, else a 1x1
    conv-BN (after a 2x2 max pool of the input zero-padded to even size when downsampling).
    """

    def __init__(self, cin: int, cout: int | None = None, downsample: bool = False):
        super().__init__()
        cout = cout or cin
        mid = cin // 2
        self.downsample = downsample
        self.down = conv_bn_relu(cin, mid)
        self.mid = conv_bn_relu(mid, mid, 3, stride=2 if downsample else 1)
        self.up = conv_bn_relu(mid, cout)
        self.skip = None
        if cout != cin or downsample:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.up(self.mid(self.down(x)))
        if self.skip is None:
            return y + x
        if self.downsample:
            x = F.max_pool2d(F.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2)), 2)
        return y + self.skip(x)


class LayerNorm2d(nn.Module):
    """LayerNorm over the channels of (B, C, H, W) (eps 1e-6), with a per-channel affine."""

    def __init__(self, channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C, H, W) -> (B, C, H, W)."""
        return F.layer_norm(
            x.permute(0, 2, 3, 1), self.weight.shape, self.weight, self.bias, self.eps
        ).permute(0, 3, 1, 2)


class LNBottleneck(nn.Module):
    """forward(x (B, cin, H, W)) -> (B, cout, H, W): conv7x7 (cin -> cin/2), conv1x1, conv3x3 (-> cout), each
    LayerNorm2d + GELU, no biases; skip: identity when cin == cout, else 1x1 conv + GELU."""

    def __init__(self, cin: int, cout: int | None = None):
        super().__init__()
        cout = cout or cin
        mid = cin // 2
        self.body = nn.Sequential(
            nn.Conv2d(cin, mid, 7, padding=3, bias=False),
            LayerNorm2d(mid),
            nn.GELU(),
            nn.Conv2d(mid, mid, 1, bias=False),
            LayerNorm2d(mid),
            nn.GELU(),
            nn.Conv2d(mid, cout, 3, padding=1, bias=False),
            LayerNorm2d(cout),
            nn.GELU(),
        )
        self.skip = None if cout == cin else nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.GELU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x) + (x if self.skip is None else self.skip(x))


class ConvNeXtBlock(nn.Module):
    """forward(x (B, C, H, W)) -> (B, C, H, W): x + gamma * MLP(LN(dwconv7x7(x))); gamma starts at 1e-6."""

    def __init__(self, dim: int, layer_scale: float = 1e-6):
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, 7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.pwconv1 = nn.Linear(dim, 4 * dim)
        self.pwconv2 = nn.Linear(4 * dim, dim)
        self.gamma = nn.Parameter(torch.full((dim,), layer_scale))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.dwconv(x).permute(0, 2, 3, 1)  # channels last for the LayerNorm and the MLP
        y = self.pwconv2(F.gelu(self.pwconv1(self.norm(y))))
        return x + (self.gamma * y).permute(0, 3, 1, 2)


class LinearConvGRU(nn.Module):
    """Convolutional GRU (3x3 convs with bias) with a linear candidate:
    u = sigmoid(W_u [x, h]), r = sigmoid(W_r [x, h]), h~ = W_c [x, (1 - r) h], h' = (1 - u) h + u h~.

    forward(x (B, cin, H, W), h (B, C, H, W)) -> h' (B, C, H, W).
    """

    def __init__(self, cin: int, channels: int):
        super().__init__()
        self.update = nn.Conv2d(cin + channels, channels, 3, padding=1)
        self.reset = nn.Conv2d(cin + channels, channels, 3, padding=1)
        self.candidate = nn.Conv2d(cin + channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        xh = torch.cat([x, h], 1)
        u = torch.sigmoid(self.update(xh))
        r = torch.sigmoid(self.reset(xh))
        cand = self.candidate(torch.cat([x, (1.0 - r) * h], 1))
        return (1.0 - u) * h + u * cand
