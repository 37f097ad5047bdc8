"""ST-P3's planning loss: max-margin of the expert against the sampled trajectories, plus smooth L1 refinement."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from stp3.errors import UserError


def planning_loss(outputs: dict, gt_trajectory: torch.Tensor, gt_mask: torch.Tensor | None = None) -> dict:
    """Planning loss terms, each a scalar (mean over the batch).

    outputs: the Planner's dict: trajectories (B, K, T, 3), refined_trajectory (B, T, 3), and the costs, either
    per step (cost_steps (B, K, T) and expert_cost_steps (B, T): preferred, both then summed over the valid steps
    only) or per trajectory (costs (B, K), expert_cost (B,)); optional valid (B, K) excludes filler samples.
    gt_trajectory: (B, T, 3) expert (x, y, yaw); gt_mask: (B, T) bool valid steps (default all).

    planning_margin = max over samples tau of relu(f(tau_h) - f(tau) + d(tau_h, tau)), d the L1 distance of the
    (x, y) positions summed over valid steps; planning_l1 = smooth L1 of refined vs expert (x, y), summed over x
    and y, averaged over valid steps (0 for an element with none).
    """
    traj = outputs["trajectories"]
    B, K, T, _ = traj.shape
    if gt_trajectory.shape != (B, T, 3):
        raise UserError(f"planning_loss: gt_trajectory has shape {tuple(gt_trajectory.shape)}, expected {(B, T, 3)}")
    mask = torch.ones(B, T, dtype=torch.bool, device=traj.device) if gt_mask is None else gt_mask
    m = mask.to(traj.dtype)
    gt = gt_trajectory.to(traj.dtype)
    if "expert_cost_steps" not in outputs and "expert_cost" not in outputs:
        raise UserError("planning_loss: the planner outputs have no expert cost; call the Planner with "
                        "gt_trajectory (it only scores the expert, selection and refinement never see it)")
    if "cost_steps" in outputs and "expert_cost_steps" in outputs:
        sample_cost = (outputs["cost_steps"] * m[:, None]).sum(-1)
        expert_cost = (outputs["expert_cost_steps"] * m).sum(-1)
    else:
        sample_cost, expert_cost = outputs["costs"], outputs["expert_cost"]
    dist = ((traj[..., :2] - gt[:, None, :, :2]).abs().sum(-1) * m[:, None]).sum(-1)  # (B, K)
    margin = F.relu(expert_cost[:, None] - sample_cost + dist)
    if "valid" in outputs:
        margin = margin * outputs["valid"].to(margin.dtype)
    refined = outputs["refined_trajectory"][..., :2]
    l1 = F.smooth_l1_loss(refined, gt[..., :2], reduction="none").sum(-1)  # (B, T)
    l1 = (l1 * m).sum(-1) / m.sum(-1).clamp(min=1.0)
    return {"planning_margin": margin.amax(-1).mean(), "planning_l1": l1.mean()}
