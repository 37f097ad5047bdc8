"""Dual pathway probabilistic future modelling (paper Sec. 3.2, appendix "Future Prediction").

Pathway a (uncertainty): ConvGRU with the latent sample eta as input and, as hidden state, the present state x_t,
then the previous mixture. Pathway b (history): ConvGRU whose hidden state starts at x_1 and which reads the
history x_2 .. x_{t-1} and then, at every future step, the previous mixture (x_t at the first step): so it sees
every frame once. A learned 2-channel gate (3x3 convolution over both predictions, softmax over the 2 channels)
mixes them: x^_{k} = g_a * a_k + g_b * b_k; the mixture is pathway a's next hidden state and pathway b's next
input. F future states are produced recursively.

``model.prediction.dual_gru=reference`` is the reference's Dual_GRU (OpenDriveLab/ST-P3 layers/temporal.py):
linear-candidate GRUs (:class:`stp3.models.layers.LinearConvGRU`), pathway b's warm-up starting from
h = x_1 and reading x_1 .. x_{t-1} (x_1 twice), a 3x3 decoder conv on pathway b's hidden state at each future
step (b's input is the previous mixture, its hidden state its own), and a gate of an LN bottleneck block + 1x1
conv. ``model.prediction.spatial_gru_blocks`` > 0 adds the reference's tail (models/future_prediction.py):
ConvNeXt blocks on the future states, then spatial GRUs over all frames (past, present, future; each starting
from the first frame) with a 1x1 output conv, each followed by ConvNeXt blocks, the last by an ASPP head.
"""

from __future__ import annotations

import torch
from torch import nn

from stp3.config import Config
from stp3.models.layers import ASPPHead, ConvNeXtBlock, LinearConvGRU, LNBottleneck


class ConvGRUCell(nn.Module):
    """Convolutional GRU cell (3x3 gates). forward(x (B, Cin, X, Y), h (B, C, X, Y)) -> h' (B, C, X, Y)."""

    def __init__(self, cin: int, channels: int, kernel: int = 3):
        super().__init__()
        self.gates = nn.Conv2d(cin + channels, 2 * channels, kernel, padding=kernel // 2)
        self.candidate = nn.Conv2d(cin + channels, channels, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        update, reset = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        cand = torch.tanh(self.candidate(torch.cat([x, reset * h], 1)))
        return (1 - update) * h + update * cand


# ``model.prediction.copy_init``: sigmoid(-4) = 0.018 of each update is the candidate, softmax(+-2) gives
# pathway a 0.98 of the mix: four future steps start within a few per cent of the present state
COPY_INIT_UPDATE_BIAS = -4.0
COPY_INIT_GATE_BIAS = 2.0


class DualPathwayPredictor(nn.Module):
    """Ours. forward(history (B, R, C, X, Y), latent (B, L, X, Y), n_future) -> future states (B, F, C, X, Y).

    C = ``model.bev_channels``, L = ``model.distribution.latent_dim``.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.model.bev_channels
        self.gru_a = ConvGRUCell(cfg.model.distribution.latent_dim, c)
        self.gru_b = ConvGRUCell(c, c)
        self.gate = nn.Conv2d(2 * c, 2, 3, padding=1)
        if cfg.model.prediction.copy_init:
            with torch.no_grad():
                for gru in (self.gru_a, self.gru_b):
                    gru.gates.bias[:c].fill_(COPY_INIT_UPDATE_BIAS)  # the update half of (update, reset)
                self.gate.bias.copy_(torch.tensor([COPY_INIT_GATE_BIAS, -COPY_INIT_GATE_BIAS]))

    def forward(self, history: torch.Tensor, latent: torch.Tensor, n_future: int) -> torch.Tensor:
        """history (B, R, C, X, Y) (present = R-1), latent (B, L, X, Y) -> (B, n_future, C, X, Y)."""
        R = history.shape[1]
        h_b = history[:, 0]
        for t in range(1, R - 1):  # recursion over the (few) past frames
            h_b = self.gru_b(history[:, t], h_b)
        mix = history[:, -1]
        out = []
        for _ in range(n_future):  # the future is recursive by definition
            a = self.gru_a(latent, mix)
            h_b = self.gru_b(mix, h_b)
            g = torch.softmax(self.gate(torch.cat([a, h_b], 1)), 1)
            mix = g[:, :1] * a + g[:, 1:] * h_b
            out.append(mix)
        if not out:
            return history.new_zeros(history.shape[0], 0, *history.shape[2:])
        return torch.stack(out, 1)


class ReferenceDualGRU(nn.Module):
    """The reference's dual pathway. forward(history (B, R, C, X, Y), latent (B, L, X, Y), n_future) ->
    future states (B, F, C, X, Y)."""

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.model.bev_channels
        self.gru_a = LinearConvGRU(cfg.model.distribution.latent_dim, c)
        self.gru_b = LinearConvGRU(c, c)
        self.decode_b = nn.Conv2d(c, c, 3, padding=1)
        self.gate = nn.Sequential(LNBottleneck(2 * c, c), nn.Conv2d(c, 2, 1, bias=False))

    def forward(self, history: torch.Tensor, latent: torch.Tensor, n_future: int) -> torch.Tensor:
        """history (B, R, C, X, Y) (present = R-1), latent (B, L, X, Y) -> (B, n_future, C, X, Y)."""
        R = history.shape[1]
        h_b = history[:, 0]
        for t in range(R - 1):  # warm-up over the past frames (x_1 is both the start and the first input)
            h_b = self.gru_b(history[:, t], h_b)
        a = b = history[:, -1]
        out = []
        for _ in range(n_future):  # the future is recursive by definition
            a = self.gru_a(latent, a)
            h_b = self.gru_b(b, h_b)
            b = self.decode_b(h_b)
            g = torch.softmax(self.gate(torch.cat([a, b], 1)), 1)
            a = b = g[:, :1] * b + g[:, 1:] * a
            out.append(a)
        if not out:
            return history.new_zeros(history.shape[0], 0, *history.shape[2:])
        return torch.stack(out, 1)


class SpatialGRU(nn.Module):
    """A LinearConvGRU run over a sequence from a given state, each step's output a 1x1 conv of the state.
    forward(x (B, S, C, X, Y), h (B, C, X, Y)) -> (B, S, C, X, Y)."""

    def __init__(self, c: int):
        super().__init__()
        self.cell = LinearConvGRU(c, c)
        self.decode = nn.Conv2d(c, c, 1, bias=False)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        out = []
        for t in range(x.shape[1]):  # a recurrence over the frames
            h = self.cell(x[:, t], h)
            out.append(self.decode(h))
        return torch.stack(out, 1)


def _per_frame(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a 2-D module to every frame: x (B, S, C, X, Y) -> (B, S, C', X, Y)."""
    y = module(x.flatten(0, 1))
    return y.view(*x.shape[:2], *y.shape[1:])


class PredictionTail(nn.Module):
    """The reference's refinement after the dual pathway (``model.prediction.spatial_gru_blocks`` = n > 0).

    forward(history (B, R, C, X, Y), future (B, F, C, X, Y)) -> all states (B, R + F, C, X, Y): ConvNeXt blocks
    on the future states; then n spatial GRUs over all frames, each starting from the first frame of the
    concatenation, each followed by ConvNeXt blocks (the last by an ASPP head, hidden 128).
    """

    def __init__(self, cfg: Config):
        super().__init__()
        pcfg = cfg.model.prediction
        c = cfg.model.bev_channels
        n = pcfg.spatial_gru_blocks
        self.future_blocks = nn.Sequential(*[ConvNeXtBlock(c) for _ in range(pcfg.res_layers)])
        self.spatial_grus = nn.ModuleList([SpatialGRU(c) for _ in range(n)])
        self.spatial_blocks = nn.ModuleList(
            [nn.Sequential(*[ConvNeXtBlock(c) for _ in range(pcfg.res_layers)]) for _ in range(n - 1)]
            + [ASPPHead(c, c, 128)]
        )

    def forward(self, history: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        """history (B, R, C, X, Y), future (B, F, C, X, Y) -> (B, R + F, C, X, Y)."""
        x = torch.cat([history, _per_frame(self.future_blocks, future)], 1)
        h0 = x[:, 0]
        for gru, block in zip(self.spatial_grus, self.spatial_blocks):
            x = _per_frame(block, gru(x, h0))
        return x


def build_predictor(cfg: Config) -> nn.Module:
    """The configured dual pathway (``model.prediction.dual_gru``)."""
    return (
        ReferenceDualGRU(cfg) if cfg.model.prediction.dual_gru == "reference" else DualPathwayPredictor(cfg)
    )
