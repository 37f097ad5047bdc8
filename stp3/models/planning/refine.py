"""GRU refinement of the selected trajectory with the front camera's features (ST-P3, appendix "Refinement").

Two refiners (``planning.refiner``): TrajectoryRefiner (toolkit, below) and ReferenceRefiner (the reference's,
OpenDriveLab/ST-P3 stp3/models/planning_model.py, weight-compatible). :func:`build_refiner` picks one. Both:
forward(front_feature (B, C, H_e, W_e), selected (B, T, 3), target (B, 2)) -> refined (B, T, 3), our frame.

The hidden state is initialised from the front camera's encoder features (bottleneck convolutions, then global
average pooling and a linear map). At each step t the input is the concatenation of the current position (the
previous refined point, (0, 0) at the start), the selected trajectory's point t and the target point, and the
output is the refined point t = selected point t + a learned offset.

Decisions:
- target point = an input; the planner passes the selected trajectory's last point (``planning.target_point:
  selected_end``), in training and in evaluation alike (the expert's is unknown at test time; feeding it in
  training only would teach the GRU to rely on an input it then lacks);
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
    """front_feature (B, C, H_e, W_e), selected (B, T, 3), target (B, 2) -> refined (B, T, 3)."""

    def __init__(self, cfg):
        super().__init__()
        c = cfg.model.encoder.out_channels
        hidden = cfg.planning.gru_hidden
        mid = max(8, c // 2)
        self.bottleneck = nn.Sequential(
            nn.Conv2d(c, mid, 1, bias=False),
            nn.GroupNorm(1, mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, stride=2, padding=1, bias=False),
            nn.GroupNorm(1, mid),
            nn.ReLU(inplace=True),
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

    def forward(
        self, front_feature: torch.Tensor, selected: torch.Tensor, target: torch.Tensor | None = None
    ) -> torch.Tensor:
        """front_feature: (B, C, H_e, W_e); selected: (B, T, 3) (x, y, yaw); target: (B, 2) m (default: the
        selected last point). Returns refined (B, T, 3)."""
        B, T, _ = selected.shape
        sel = selected[..., :2].to(front_feature.dtype) / self.scale
        h = torch.tanh(self.init_hidden(self.pool(self.bottleneck(front_feature)).flatten(1)))
        target = sel[:, -1] if target is None else target.to(sel.dtype) / self.scale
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


# ------------------------------------------------------------------------------------------------------------
# The reference's refiner


class Bottleneck(nn.Module):
    """Residual bottleneck of the reference (FIERY's layers.convolutions.Bottleneck, no up-sampling, no dropout):
    1x1 conv -> BN-ReLU -> 3x3 conv (stride 2 when ``down``) -> BN-ReLU -> 1x1 conv -> BN-ReLU, plus a skip
    (max-pool 2 when ``down``, 1x1 conv + BN when the shape changes). (B, C_in, H, W) -> (B, C_out, H', W'),
    H' = ceil(H / 2) when ``down``. Submodule names follow the reference's, for checkpoint mapping."""

    def __init__(self, c_in: int, c_out: int, down: bool = False):
        super().__init__()
        mid = c_in // 2
        self.down = down
        self.conv_down = nn.Conv2d(c_in, mid, 1, bias=False)
        self.bn_down = nn.BatchNorm2d(mid)
        self.conv = nn.Conv2d(mid, mid, 3, stride=2 if down else 1, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(mid)
        self.conv_up = nn.Conv2d(mid, c_out, 1, bias=False)
        self.bn_up = nn.BatchNorm2d(c_out)
        self.skip = None
        if c_in != c_out or down:
            self.skip = nn.Sequential(
                nn.MaxPool2d(2, 2) if down else nn.Identity(),
                nn.Conv2d(c_in, c_out, 1, bias=False),
                nn.BatchNorm2d(c_out),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r = torch.relu(self.bn_down(self.conv_down(x)))
        r = torch.relu(self.bn(self.conv(r)))
        r = torch.relu(self.bn_up(self.conv_up(r)))
        if self.skip is None:
            return r + x
        if self.down:  # odd sizes are padded so that the pooled skip matches the strided path
            x = nn.functional.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2))
        return r + self.skip(x)


class ReferenceRefiner(nn.Module):
    """The reference's refinement GRU: h_0 = flattened features of four bottlenecks (three of stride 2) of the
    front camera; per step the input is (previous output, selected point t, target point) and the output an
    absolute point decoded by Linear-ReLU-Linear. The reference works in its own axes (x right, y forward): points
    are converted in and out here, so its weights are used unchanged and the result is in our frame.

    front_feature (B, C, H_e, W_e), selected (B, T, 3), target (B, 2) -> refined (B, T, 3); the yaw, which the
    reference leaves at 0, follows :func:`refined_yaw`. ``cfg.planning.gru_hidden`` must equal the flattened size
    (checked by the config)."""

    def __init__(self, cfg):
        super().__init__()
        c = cfg.model.encoder.out_channels
        hidden = cfg.planning.gru_hidden
        self.reduce = nn.Sequential(
            Bottleneck(c, c, down=True),
            Bottleneck(c, c // 2, down=True),
            Bottleneck(c // 2, c // 2, down=True),
            Bottleneck(c // 2, c // 8),
        )
        self.gru = nn.GRUCell(6, hidden)
        self.decoder = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 2))

    @staticmethod
    def to_reference_axes(xy: torch.Tensor) -> torch.Tensor:
        """(..., 2) (x forward, y left) -> (x right, y forward)."""
        return torch.stack([-xy[..., 1], xy[..., 0]], -1)

    def forward(
        self, front_feature: torch.Tensor, selected: torch.Tensor, target: torch.Tensor | None = None
    ) -> torch.Tensor:
        """See the class docstring; target defaults to (0, 0), the reference's nuScenes input."""
        h = self.reduce(front_feature).flatten(1)
        B, T, _ = selected.shape
        sel = self.to_reference_axes(selected[..., :2].to(h.dtype))
        tgt = h.new_zeros(B, 2) if target is None else self.to_reference_axes(target.to(h.dtype))
        x = h.new_zeros(B, 2)
        points = []
        for t in range(T):  # recurrent: step t's input is step t-1's output
            h = self.gru(torch.cat([x, sel[:, t], tgt], -1), h)
            x = self.decoder(h)
            points.append(x)
        ref = torch.stack(points, 1)  # (B, T, 2), reference axes
        xy = torch.stack([ref[..., 1], -ref[..., 0]], -1)
        return torch.cat([xy, refined_yaw(xy, selected.to(xy.dtype))[..., None]], -1)


def build_refiner(cfg) -> nn.Module:
    """The refiner of ``cfg.planning.refiner``."""
    return ReferenceRefiner(cfg) if cfg.planning.refiner == "reference" else TrajectoryRefiner(cfg)
