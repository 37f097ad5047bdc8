"""The present distribution of the future's latent code (paper Sec. 3.2 and appendix "Future Prediction").

- Gaussian (diagonal, ``model.distribution.latent_dim`` = 32 in the paper): residual blocks, global average
  pooling, a 1x1 convolution to the mean and the log-sigma (clamped to [min_log_sigma, max_log_sigma]).
  Training samples mu + sigma * eps; evaluation uses the mean.
- Bernoulli: residual blocks, a 1x1 convolution, LogSigmoid: the log-probability of every latent channel in every
  cell. Training draws a {0, 1} sample with a straight-through gradient; evaluation uses the probability (the
  mean).

``model.distribution.encoder=reference`` uses the reference's encoders (OpenDriveLab/ST-P3
models/distributions.py): gaussian: four strided bottleneck blocks to C/2 channels before the pooling; bernoulli:
one bottleneck block to the latent channels (then LogSigmoid).

Both ``forward(x)`` return (sample (B, latent, X, Y), params dict); the params dict goes into the network's
output: gaussian -> 'present_mu', 'present_log_sigma' (B, latent); bernoulli -> 'present_log_prob'
(B, latent, X, Y).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stp3.config import Config
from stp3.models.layers import Bottleneck


class ResBlock(nn.Module):
    """3x3 conv-BN-ReLU x2 with identity (or 1x1 projection) skip, optional stride. (B, Cin, X, Y) -> (B, Cout, X/s, Y/s)."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cout),
        )
        self.skip = (
            nn.Identity()
            if cin == cout and stride == 1
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        )

    def forward(self, x):
        return F.relu(self.body(x) + self.skip(x))


class GaussianDistribution(nn.Module):
    """Diagonal Gaussian. forward(x (B, C, X, Y)) -> (sample (B, L, X, Y) broadcast over the grid,
    {'present_mu': (B, L), 'present_log_sigma': (B, L)})."""

    def __init__(self, cfg: Config):
        super().__init__()
        dcfg = cfg.model.distribution
        c = cfg.model.bev_channels
        self.latent_dim = dcfg.latent_dim
        self.min_log_sigma, self.max_log_sigma = dcfg.min_log_sigma, dcfg.max_log_sigma
        if dcfg.encoder == "reference":
            h = c // 2
            self.encoder = nn.Sequential(
                Bottleneck(c, h, downsample=True), *[Bottleneck(h, h, downsample=True) for _ in range(3)]
            )
        else:
            # strided blocks shrink the grid before the global pooling (cheap at 200x200)
            h = c
            self.encoder = nn.Sequential(ResBlock(c, c, 2), ResBlock(c, c, 2))
        self.head = nn.Conv2d(h, 2 * dcfg.latent_dim, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """x (B, C, X, Y) present BEV state -> sample (B, L, X, Y), params."""
        h = self.head(F.adaptive_avg_pool2d(self.encoder(x), 1)).flatten(1)  # (B, 2L)
        mu, log_sigma = h[:, : self.latent_dim], h[:, self.latent_dim :]
        log_sigma = torch.clamp(log_sigma, self.min_log_sigma, self.max_log_sigma)
        if self.training:
            z = mu + torch.exp(log_sigma) * torch.randn_like(mu)
        else:
            z = mu
        sample = z[:, :, None, None].expand(-1, -1, x.shape[-2], x.shape[-1])
        return sample, {"present_mu": mu, "present_log_sigma": log_sigma}


class BernoulliDistribution(nn.Module):
    """Per-cell Bernoulli. forward(x (B, C, X, Y)) -> (sample (B, L, X, Y), {'present_log_prob': (B, L, X, Y)})."""

    def __init__(self, cfg: Config):
        super().__init__()
        dcfg = cfg.model.distribution
        c = cfg.model.bev_channels
        if dcfg.encoder == "reference":  # the block ends in L channels: no separate head
            self.encoder = nn.Sequential(Bottleneck(c, dcfg.latent_dim))
            self.head = nn.Identity()
        else:
            self.encoder = nn.Sequential(ResBlock(c, c), ResBlock(c, c))
            self.head = nn.Conv2d(c, dcfg.latent_dim, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """x (B, C, X, Y) -> sample (B, L, X, Y), params."""
        log_prob = F.logsigmoid(self.head(self.encoder(x)))
        p = log_prob.exp()
        if self.training:
            draw = torch.bernoulli(p.detach())
            sample = draw + p - p.detach()  # straight-through: the value of the draw, the gradient of p
        else:
            sample = p
        return sample, {"present_log_prob": log_prob}


def build_distribution(cfg: Config) -> nn.Module:
    """The configured present distribution (``model.distribution.kind``)."""
    return (
        GaussianDistribution(cfg) if cfg.model.distribution.kind == "gaussian" else BernoulliDistribution(cfg)
    )
