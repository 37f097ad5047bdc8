"""GRU refinement of the selected trajectory with the front camera's features (ST-P3, appendix "Refinement").

The hidden state is initialised from the front camera's encoder features (bottleneck convolutions, then global
average pooling and a linear map). At each step t the input is the concatenation of the current position (the
previous refined point, (0, 0) at the start), the selected trajectory's point t and the target point, and the
output is the refined point t = selected point t + a learned offset.

Decisions:
- target point = the selected trajectory's last point, in training and in evaluation alike (the expert's is
  unknown at test time; feeding it in training only would teach the GRU to rely on an input it then lacks);
- yaw of the refined trajectory = the selected yaw rotated by the change the GRU made to each step's direction
  (so that a refinement that changes nothing returns the selected poses exactly); steps shorter than 5 cm keep the
  selected yaw;
- positions enter and leave the GRU scaled by the BEV half-extent along x, so inputs are O(1).
"""

from __future__ import annotations

import torch
from torch import nn

_MIN_STEP = 0.05  # m: below this a step's direction is not defined


class TrajectoryRefiner(nn.Module):
    """front_feature (B, C, H_e, W_e), selected (B, T, 3) -> refined (B, T, 3)."""

    def __init__(self, cfg):
        super().__init__()
        c = cfg.model.encoder.out_channels
        hidden = cfg.planning.gru_hidden
        mid = max(8, c // 2)
        self.bottleneck = nn.Sequential(
            nn.Conv2d(c, mid, 1, bias=False), nn.GroupNorm(1, mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, stride=2, padding=1, bias=False), nn.GroupNorm(1, mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, hidden, 1),
        )
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.init_hidden = nn.Linear(hidden, hidden)
        self.gru = nn.GRUCell(6, hidden)
        self.head = nn.Linear(hidden, 2)
        # small output at initialisation: the refined trajectory starts close to the selected one, while
        # gradients still reach the GRU from the first step
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
        xb = cfg.bev.x_bound
        self.scale = float(max(abs(xb[0]), abs(xb[1])))

    def forward(self, front_feature: torch.Tensor, selected: torch.Tensor) -> torch.Tensor:
        """front_feature: (B, C, H_e, W_e); selected: (B, T, 3) (x, y, yaw). Returns refined (B, T, 3)."""
        B, T, _ = selected.shape
        sel = selected[..., :2].to(front_feature.dtype) / self.scale
        h = torch.tanh(self.init_hidden(self.pool(self.bottleneck(front_feature)).flatten(1)))
        target = sel[:, -1]
        current = torch.zeros_like(target)
        points = []
        for t in range(T):  # recurrent by nature: step t's input is step t-1's output
            h = self.gru(torch.cat([current, sel[:, t], target], -1), h)
            current = sel[:, t] + self.head(h)
            points.append(current)
        xy = torch.stack(points, 1) * self.scale  # (B, T, 2)
        return torch.cat([xy, refined_yaw(xy, selected.to(xy.dtype))[..., None]], -1)


def _step_angle(xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Direction (B, T) of each step from the previous point (origin first) and whether it is defined (B, T)."""
    step = xy - torch.cat([torch.zeros_like(xy[:, :1]), xy[:, :-1]], 1)
    ok = step.norm(dim=-1) >= _MIN_STEP
    # replace undefined steps before atan2: its gradient at (0, 0) is nan and would leak through torch.where
    safe = torch.where(ok[..., None], step, torch.tensor([1.0, 0.0], dtype=xy.dtype, device=xy.device))
    return torch.atan2(safe[..., 1], safe[..., 0]), ok


def refined_yaw(xy: torch.Tensor, selected: torch.Tensor) -> torch.Tensor:
    """Selected yaw rotated by the change of each step's direction. xy: (B, T, 2); selected: (B, T, 3) -> (B, T)."""
    a_new, ok_new = _step_angle(xy)
    a_old, ok_old = _step_angle(selected[..., :2])
    d = a_new - a_old
    d = torch.atan2(torch.sin(d), torch.cos(d))
    return selected[..., 2] + torch.where(ok_new & ok_old, d, torch.zeros_like(d))
