"""ST-P3's planning loss: max-margin of the expert against the sampled trajectories, plus smooth L1 refinement."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from stp3.errors import UserError


def planning_loss(
    outputs: dict,
    gt_trajectory: torch.Tensor,
    gt_mask: torch.Tensor | None = None,
    weights=(1.0, 1.0),
    formulation: str = "toolkit",
) -> dict:
    """Planning loss terms, each a scalar (mean over the batch elements with at least one valid step; 0 without).

    outputs: the Planner's dict: trajectories (B, K, T, 3), refined_trajectory (B, T, 3), and the costs, either
    per step (cost_steps (B, K, T) and expert_cost_steps (B, T): preferred, both then summed over the valid steps
    only, plus cost_trajectory (B, K) / expert_cost_trajectory (B,) when present) or per trajectory (costs (B, K),
    expert_cost (B,)); optional valid (B, K) excludes filler samples.
    gt_trajectory: (B, T, 3) expert (x, y, yaw); gt_mask: (B, T) bool valid steps (default all);
    weights: smooth-L1 weights of (x, y) (``planning.loss_weights``); formulation: ``planning.loss_formulation``.

    toolkit: planning_margin = max over samples tau of relu(f(tau_h) - f(tau) + d(tau_h, tau)), d the L1
    distance of the (x, y) positions summed over valid steps; planning_l1 = sum over x, y of weight x smooth L1
    of refined vs expert, averaged over valid steps (0 for an element with none).

    reference (OpenDriveLab/ST-P3 stp3/models/planning_model.py, with our step mask): planning_margin = 0.5 x max
    over tau of relu(sum_t relu(f_o(tau_h, t) - f_o(tau, t)) + f_c(tau_h) - f_c(tau) + mean_t |tau_h - tau|^2)
    (f_o per-step terms, f_c per-trajectory terms); planning_l1 = mean over valid steps and over x, y of
    weight x smooth L1.
    """
    traj = outputs["trajectories"]
    B, K, T, _ = traj.shape
    if gt_trajectory.shape != (B, T, 3):
        raise UserError(
            f"planning_loss: gt_trajectory has shape {tuple(gt_trajectory.shape)}, expected {(B, T, 3)}"
        )
    if formulation not in ("toolkit", "reference"):
        raise UserError(f"planning_loss: formulation must be toolkit or reference, got '{formulation}'")
    mask = torch.ones(B, T, dtype=torch.bool, device=traj.device) if gt_mask is None else gt_mask
    m = mask.to(traj.dtype)
    has = mask.any(-1)  # an element without a valid step (its future is not the expert's) contributes nothing
    gt = gt_trajectory.to(traj.dtype)
    if "expert_cost_steps" not in outputs and "expert_cost" not in outputs:
        raise UserError(
            "planning_loss: the planner outputs have no expert cost; call the Planner with "
            "gt_trajectory (it only scores the expert, selection and refinement never see it)"
        )
    per_step = "cost_steps" in outputs and "expert_cost_steps" in outputs
    whole = outputs.get("cost_trajectory", torch.zeros_like(traj[..., 0, 0]))
    expert_whole = outputs.get("expert_cost_trajectory", torch.zeros_like(gt[:, 0, 0]))
    w = torch.tensor([float(weights[0]), float(weights[1])], dtype=traj.dtype, device=traj.device)
    refined = outputs["refined_trajectory"][..., :2]
    l1 = F.smooth_l1_loss(refined, gt[..., :2], reduction="none") * w  # (B, T, 2)
    n_valid = m.sum(-1).clamp(min=1.0)
    if formulation == "reference":
        if not per_step:
            raise UserError(
                "planning_loss: the reference formulation needs per-step costs (cost_steps, "
                "expert_cost_steps) from the Planner"
            )
        gap = F.relu(outputs["expert_cost_steps"][:, None] - outputs["cost_steps"]) * m[:, None]
        sq = ((traj[..., :2] - gt[:, None, :, :2]) ** 2).sum(-1) * m[:, None]  # (B, K, T)
        margin = F.relu(gap.sum(-1) + expert_whole[:, None] - whole + sq.sum(-1) / n_valid[:, None])
        if "valid" in outputs:
            margin = margin * outputs["valid"].to(margin.dtype)
        l1 = (l1 * m[..., None]).sum((-1, -2)) / (2 * n_valid)
        return {"planning_margin": 0.5 * _mean_over(margin.amax(-1), has), "planning_l1": _mean_over(l1, has)}
    if per_step:
        sample_cost = (outputs["cost_steps"] * m[:, None]).sum(-1) + whole
        expert_cost = (outputs["expert_cost_steps"] * m).sum(-1) + expert_whole
    else:
        sample_cost, expert_cost = outputs["costs"], outputs["expert_cost"]
    dist = ((traj[..., :2] - gt[:, None, :, :2]).abs().sum(-1) * m[:, None]).sum(-1)  # (B, K)
    margin = F.relu(expert_cost[:, None] - sample_cost + dist)
    if "valid" in outputs:
        margin = margin * outputs["valid"].to(margin.dtype)
    l1 = (l1.sum(-1) * m).sum(-1) / n_valid
    return {"planning_margin": _mean_over(margin.amax(-1), has), "planning_l1": _mean_over(l1, has)}


def _mean_over(x: torch.Tensor, has: torch.Tensor) -> torch.Tensor:
    """The mean of x (B,) over the elements where has (B,) is True; 0 when there is none (the plain mean when
    all are, bit for bit)."""
    part = (x * has.to(x.dtype)).sum() / has.sum().clamp(min=1).to(x.dtype)
    return torch.where(has.all(), x.mean(), part)
