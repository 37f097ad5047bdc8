"""Planning baselines that see only the ego status, because open-loop L2 is known to reward ego status.

- :class:`EgoMLP`: (speed, curvature, command one-hot) -> future trajectory (T, 3), trained with L1
  (``stp3 train --stage ego-mlp``).
The constant-velocity / constant-motion baselines need no training and live in stp3.metrics.planning.

Trajectories are in the docs/design.md convention: (x, y, yaw) of the future rear-axle poses in the present
ego frame at dt, 2 dt, ..., T dt.
"""

from __future__ import annotations

import torch
from torch import nn

# Fixed input scales so that the MLP sees O(1) numbers (speeds are ~0-15 m/s, curvatures ~0-0.25 1/m).
SPEED_SCALE = 10.0
CURVATURE_SCALE = 10.0


def ego_features(speed: torch.Tensor, curvature: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
    """Input vector of the ego-status MLP.

    speed (B,) m/s, curvature (B,) 1/m, command (B,) int64 in {0, 1, 2} -> (B, 5) float32 =
    [speed / 10, curvature * 10, one-hot(command)].
    """
    one_hot = torch.nn.functional.one_hot(command.long().clamp(0, 2), 3).to(torch.float32)
    return torch.cat(
        [(speed.float() / SPEED_SCALE)[:, None], (curvature.float() * CURVATURE_SCALE)[:, None], one_hot],
        dim=1,
    )


class EgoMLP(nn.Module):
    """Ego-status-only planner: an MLP from :func:`ego_features` to (T, 3) waypoints.

    forward(batch) reads batch['speed'] (B,), batch['curvature'] (B,), batch['command'] (B,) and returns
    {'refined_trajectory': (B, T, 3), 'selected_trajectory': (B, T, 3)} (the same tensor: there is no sampler),
    so that evaluation treats it like the network's planner output.
    """

    def __init__(self, cfg, hidden: int = 128):
        super().__init__()
        self.horizon = cfg.planning.horizon
        self.net = nn.Sequential(
            nn.Linear(5, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, self.horizon * 3),
        )

    def forward(self, batch: dict) -> dict:
        x = ego_features(batch["speed"], batch["curvature"], batch["command"])
        traj = self.net(x).view(-1, self.horizon, 3)
        return {"refined_trajectory": traj, "selected_trajectory": traj}


class EgoMLPLoss(nn.Module):
    """Masked L1 between the predicted and ground-truth trajectory.

    forward(outputs, batch): outputs['refined_trajectory'] (B, T, 3), batch['gt_trajectory'] (B, T, 3),
    batch['gt_trajectory_mask'] (B, T) bool -> {'l1': scalar, 'total': scalar}. The mean runs over valid
    (sample, step) pairs and the 3 coordinates; no valid point gives a zero loss that still has a graph.
    """

    def forward(self, outputs: dict, batch: dict) -> dict:
        pred = outputs["refined_trajectory"]
        gt = batch["gt_trajectory"].to(pred.dtype)
        mask = batch["gt_trajectory_mask"].to(pred.dtype)[..., None].expand_as(pred)
        l1 = ((pred - gt).abs() * mask).sum() / mask.sum().clamp(min=1.0)
        return {"l1": l1, "total": l1}
