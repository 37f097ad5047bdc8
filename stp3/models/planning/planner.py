"""The planner: sample the command's trajectories, score them, select the cheapest, refine it with a GRU."""

from __future__ import annotations

import torch
from torch import nn

from stp3.errors import UserError
from stp3.models.planning.cost import build_cost
from stp3.models.planning.refine import build_refiner
from stp3.models.planning.sampler import (
    draw_reference_draws,
    draw_sampler_params,
    sample_reference_trajectories,
    sample_trajectories,
)


def _check(name: str, x: torch.Tensor, shape: tuple) -> None:
    if tuple(x.shape) != tuple(shape):
        raise UserError(f"Planner input '{name}' has shape {tuple(x.shape)}, expected {tuple(shape)}")


def hold_last_valid(traj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T, 3) poses, (B, T) bool -> poses with every invalid step replaced by the last valid pose before it
    (the origin when none): the expert stands still after its scene ends instead of jumping to (0, 0)."""
    B, T, _ = traj.shape
    idx = torch.arange(T, device=traj.device).expand(B, T)
    last = torch.where(mask, idx, torch.full_like(idx, -1)).cummax(1).values  # (B, T) last valid index or -1
    held = torch.gather(traj, 1, last.clamp(min=0)[..., None].expand(B, T, 3))
    return torch.where((last >= 0)[..., None], held, torch.zeros_like(traj))


class Planner(nn.Module):
    """ST-P3's planner; see stp3.models.planning for the forward contract (inputs, outputs, shapes)."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.cost = build_cost(cfg)
        self.refiner = build_refiner(cfg)
        # the pool's random draws are fixed once from the seed: equal inputs always give equal trajectory sets
        gen = torch.Generator().manual_seed(cfg.planning.seed)
        if cfg.planning.sampler == "reference":
            self.reference_draws = draw_reference_draws(cfg.planning.n_samples, gen)
        else:
            self.sampler_params = draw_sampler_params(cfg.planning.n_samples, gen)

    def _candidates(self, speed, curvature, command, candidates, device, dtype):
        """The command's group: trajectories (B, K, T, 3), valid (B, K)."""
        B = speed.shape[0]
        K = self.cfg.planning.n_samples // 3
        rows = torch.arange(B, device=device)
        cmd = command.to(device).long()
        if candidates is not None:
            # given sets are grouped as the reference groups its set: thirds, leftmost first
            T = self.cfg.planning.horizon
            _check("candidates", candidates, (B, 3 * K, T, 3))
            traj = candidates.to(device, dtype).view(B, 3, K, T, 3)[rows, cmd]
            return traj, torch.ones(B, K, dtype=torch.bool, device=device)
        with torch.no_grad():  # the sampled set is a fixed function of the ego state: no gradient to it
            if self.cfg.planning.sampler == "reference":
                all_traj, all_valid = sample_reference_trajectories(
                    speed.detach().cpu(), curvature.detach().cpu(), self.cfg, self.reference_draws
                )
            else:
                all_traj, all_valid = sample_trajectories(
                    speed.detach(), curvature.detach(), self.cfg, params=self.sampler_params
                )
        all_traj, all_valid = all_traj.to(device), all_valid.to(device)
        return all_traj[rows, cmd].to(dtype), all_valid[rows, cmd]

    def _score(self, traj, occupancy, drivable, lane_divider, cost_volume, speed, target):
        """-> per-term dict, per-step total (B, K, T), per-trajectory total (B, K)."""
        terms = self.cost(traj, occupancy, drivable, lane_divider, cost_volume, speed, target)
        steps = None
        for k in self.cost.step_terms:  # summed in the reference's order
            steps = terms[k] if steps is None else steps + terms[k]
        whole = torch.zeros_like(steps[..., 0])
        for k in self.cost.trajectory_terms:
            whole = whole + terms[k]
        return terms, steps, whole

    def forward(
        self,
        occupancy: torch.Tensor,
        drivable: torch.Tensor,
        lane_divider: torch.Tensor,
        cost_volume: torch.Tensor,
        speed: torch.Tensor,
        curvature: torch.Tensor,
        command: torch.Tensor,
        front_feature: torch.Tensor,
        gt_trajectory: torch.Tensor | None = None,
        gt_mask: torch.Tensor | None = None,
        candidates: torch.Tensor | None = None,
        target_point: torch.Tensor | None = None,
    ) -> dict:
        """occupancy, cost_volume: (B, T, X, Y); drivable, lane_divider: (B, X, Y); speed, curvature: (B,);
        command: (B,) long; front_feature: (B, C, H_e, W_e); gt_trajectory: (B, T, 3); gt_mask: (B, T) bool;
        candidates: (B, N, T, 3) a given trajectory set (N = n_samples, thirds = LEFT / FORWARD / RIGHT) instead
        of sampling; target_point: (B, 2) m (progress cost and the GRU's target input).

        Returns trajectories (B, K, T, 3), valid (B, K), costs (B, K), cost_terms {term: (B, K)},
        cost_steps (B, K, T), cost_trajectory (B, K), selected_trajectory (B, T, 3), selected_index (B,),
        refined_trajectory (B, T, 3); with gt_trajectory also expert_cost (B,) (valid steps only),
        expert_cost_steps (B, T) and expert_cost_trajectory (B,).
        """
        B = occupancy.shape[0]
        T = self.cfg.planning.horizon
        X, Y = self.cfg.bev_size
        _check("occupancy", occupancy, (B, T, X, Y))
        _check("cost_volume", cost_volume, (B, T, X, Y))
        _check("drivable", drivable, (B, X, Y))
        _check("lane_divider", lane_divider, (B, X, Y))
        for name, x in (("speed", speed), ("curvature", curvature), ("command", command)):
            _check(name, x, (B,))
        if target_point is not None:
            _check("target_point", target_point, (B, 2))
        if front_feature.ndim != 4 or front_feature.shape[:2] != (B, self.cfg.model.encoder.out_channels):
            raise UserError(
                f"Planner input 'front_feature' has shape {tuple(front_feature.shape)}, expected "
                f"(B={B}, C={self.cfg.model.encoder.out_channels}, H_e, W_e)"
            )
        if ((command < 0) | (command > 2)).any():
            raise UserError("Planner input 'command' must be LEFT 0, FORWARD 1 or RIGHT 2")

        traj, valid = self._candidates(
            speed, curvature, command, candidates, occupancy.device, occupancy.dtype
        )
        maps = (occupancy, drivable, lane_divider, cost_volume, speed)
        terms, steps, whole = self._score(traj, *maps, target_point)
        per_traj = set(self.cost.trajectory_terms)
        costs = whole + steps.sum(-1)
        index = costs.detach().argmin(-1)
        selected = traj[torch.arange(B, device=traj.device), index]
        if target_point is not None:
            target = target_point
        elif self.cfg.planning.target_point == "zero":
            target = torch.zeros_like(selected[:, -1, :2])
        else:
            target = selected[:, -1, :2]
        out = {
            "trajectories": traj,
            "valid": valid,
            "costs": costs,
            "cost_terms": {k: v if k in per_traj else v.sum(-1) for k, v in terms.items()},
            "cost_steps": steps,
            "cost_trajectory": whole,
            "cost_step_terms": {k: terms[k] for k in self.cost.step_terms},
            "selected_trajectory": selected,
            "selected_index": index,
            "refined_trajectory": self.refiner(front_feature, selected, target),
        }
        if gt_trajectory is not None:
            _check("gt_trajectory", gt_trajectory, (B, T, 3))
            mask = torch.ones(B, T, dtype=torch.bool, device=occupancy.device) if gt_mask is None else gt_mask
            _check("gt_mask", mask, (B, T))
            expert = hold_last_valid(gt_trajectory.to(occupancy.dtype), mask.to(occupancy.device))
            exp_terms, exp_steps, exp_whole = self._score(expert[:, None], *maps, target_point)
            out["expert_cost_steps"] = exp_steps[:, 0]
            out["expert_cost_trajectory"] = exp_whole[:, 0]
            out["expert_step_terms"] = {k: exp_terms[k][:, 0] for k in self.cost.step_terms}
            out["expert_cost"] = (exp_steps[:, 0] * mask.to(exp_steps.dtype)).sum(-1) + exp_whole[:, 0]
        return out
