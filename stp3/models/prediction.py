"""Dual pathway probabilistic future modelling (paper Sec. 3.2, appendix "Future Prediction").

Pathway a (uncertainty): ConvGRU with the latent sample eta as input and, as hidden state, the present state x_t,
then the previous mixture. Pathway b (history): ConvGRU whose hidden state starts at x_1 and which reads the
history x_2 .. x_{t-1} and then, at every future step, the previous mixture (x_t at the first step): so it sees
every frame once. A learned 2-channel gate (3x3 convolution over both predictions, softmax over the 2 channels)
mixes them: x^_{k} = g_a * a_k + g_b * b_k; the mixture is pathway a's next hidden state and pathway b's next
input. F future states are produced recursively.
"""

from __future__ import annotations

import torch
from torch import nn

from stp3.config import Config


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


class DualPathwayPredictor(nn.Module):
    """forward(history (B, R, C, X, Y), latent (B, L, X, Y), n_future) -> future states (B, F, C, X, Y).

    C = ``model.bev_channels``, L = ``model.distribution.latent_dim``.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.model.bev_channels
        self.gru_a = ConvGRUCell(cfg.model.distribution.latent_dim, c)
        self.gru_b = ConvGRUCell(c, c)
        self.gate = nn.Conv2d(2 * c, 2, 3, padding=1)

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
