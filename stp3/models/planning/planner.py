"""The planner: sample the command's trajectories, score them, select the cheapest, refine it with a GRU."""

from __future__ import annotations

import torch
from torch import nn

from stp3.errors import UserError
from stp3.models.planning.cost import TERMS, TrajectoryCost
from stp3.models.planning.refine import TrajectoryRefiner
from stp3.models.planning.sampler import draw_sampler_params, sample_trajectories


def _check(name: str, x: torch.Tensor, shape: tuple) -> None:
    if tuple(x.shape) != tuple(shape):
        raise UserError(f"Planner input '{name}' has shape {tuple(x.shape)}, expected {tuple(shape)}")


class Planner(nn.Module):
    """ST-P3's planner; see stp3.models.planning for the forward contract (inputs, outputs, shapes)."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.cost = TrajectoryCost(cfg)
        self.refiner = TrajectoryRefiner(cfg)
        # the pool's random draws are fixed once from the seed: equal inputs always give equal trajectory sets
        gen = torch.Generator().manual_seed(cfg.planning.seed)
        self.sampler_params = draw_sampler_params(cfg.planning.n_samples, gen)

    def forward(self, occupancy: torch.Tensor, drivable: torch.Tensor, lane_divider: torch.Tensor,
                cost_volume: torch.Tensor, speed: torch.Tensor, curvature: torch.Tensor, command: torch.Tensor,
                front_feature: torch.Tensor, gt_trajectory: torch.Tensor | None = None,
                gt_mask: torch.Tensor | None = None) -> dict:
        """occupancy, cost_volume: (B, T, X, Y); drivable, lane_divider: (B, X, Y); speed, curvature: (B,);
        command: (B,) long; front_feature: (B, C, H_e, W_e); gt_trajectory: (B, T, 3); gt_mask: (B, T) bool.

        Returns trajectories (B, K, T, 3), valid (B, K), costs (B, K), cost_terms {term: (B, K)},
        cost_steps (B, K, T), selected_trajectory (B, T, 3), selected_index (B,), refined_trajectory (B, T, 3);
        with gt_trajectory also expert_cost (B,) (valid steps only) and expert_cost_steps (B, T).
        """
        B = occupancy.shape[0]
        T = self.cfg.planning.horizon
        X, Y = self.cost.grid.size
        _check("occupancy", occupancy, (B, T, X, Y))
        _check("cost_volume", cost_volume, (B, T, X, Y))
        _check("drivable", drivable, (B, X, Y))
        _check("lane_divider", lane_divider, (B, X, Y))
        for name, x in (("speed", speed), ("curvature", curvature), ("command", command)):
            _check(name, x, (B,))
        if front_feature.ndim != 4 or front_feature.shape[:2] != (B, self.cfg.model.encoder.out_channels):
            raise UserError(f"Planner input 'front_feature' has shape {tuple(front_feature.shape)}, expected "
                            f"(B={B}, C={self.cfg.model.encoder.out_channels}, H_e, W_e)")
        if ((command < 0) | (command > 2)).any():
            raise UserError("Planner input 'command' must be LEFT 0, FORWARD 1 or RIGHT 2")

        with torch.no_grad():  # the sampled set is a fixed function of the ego state: no gradient to it
            all_traj, all_valid = sample_trajectories(speed.detach(), curvature.detach(), self.cfg,
                                                      params=self.sampler_params)
        rows = torch.arange(B, device=all_traj.device)
        cmd = command.to(all_traj.device).long()
        traj = all_traj[rows, cmd].to(occupancy.device, occupancy.dtype)  # (B, K, T, 3)
        valid = all_valid[rows, cmd].to(occupancy.device)

        steps = self.cost(traj, occupancy, drivable, lane_divider, cost_volume, speed)
        terms = {k: steps[k].sum(-1) for k in TERMS}
        cost_steps = sum(steps[k] for k in TERMS)
        costs = cost_steps.sum(-1)
        index = costs.detach().argmin(-1)
        selected = traj[torch.arange(B, device=traj.device), index]
        out = {
            "trajectories": traj, "valid": valid, "costs": costs, "cost_terms": terms, "cost_steps": cost_steps,
            "selected_trajectory": selected, "selected_index": index,
            "refined_trajectory": self.refiner(front_feature, selected),
        }
        if gt_trajectory is not None:
            _check("gt_trajectory", gt_trajectory, (B, T, 3))
            mask = torch.ones(B, T, dtype=torch.bool, device=occupancy.device) if gt_mask is None else gt_mask
            _check("gt_mask", mask, (B, T))
            exp_steps = self.cost(gt_trajectory[:, None].to(occupancy.dtype), occupancy, drivable, lane_divider,
                                  cost_volume, speed)
            exp_steps = sum(exp_steps[k] for k in TERMS)[:, 0]  # (B, T)
            out["expert_cost_steps"] = exp_steps
            out["expert_cost"] = (exp_steps * mask.to(exp_steps.dtype)).sum(-1)
        return out
