"""ST-P3's planner: trajectory sampler, cost function, min-cost selection, GRU refinement, planning loss.

Public interface (others code against it)::

    from stp3.models.planning import Planner, planning_loss, sample_trajectories, TrajectoryCost

``Planner(cfg)`` (nn.Module). ``forward(occupancy, drivable, lane_divider, cost_volume, speed, curvature, command,
front_feature, gt_trajectory=None, gt_mask=None, candidates=None, target_point=None) -> dict``. Inputs, all in
the present ego frame (docs/design.md:
x forward, y left, BEV axis -2 = x, axis -1 = y, cell i = floor((x - x_min) / res)), T = cfg.planning.horizon,
(X, Y) = cfg.bev_size:

==============  ==================  ==========================================================================
occupancy       (B, T, X, Y)        occupancy probability in [0, 1] (vehicles or pedestrians), future frames
                                    1..T (frame t scores step t)
drivable        (B, X, Y)           drivable-area probability in [0, 1]
lane_divider    (B, X, Y)           lane-divider probability in [0, 1]
cost_volume     (B, T, X, Y)        learned cost (raw head output; clipped by the cost formulation)
speed           (B,)                m/s; curvature (B,) 1/m, left positive
command         (B,) long           LEFT 0 / FORWARD 1 / RIGHT 2 (stp3.geometry)
front_feature   (B, C, H_e, W_e)    encoder features of the front camera, C = cfg.model.encoder.out_channels
candidates      (B, N, T, 3)        optional given set (N = n_samples) instead of sampling; its thirds are the
                                    LEFT / FORWARD / RIGHT groups (the reference's grouping)
target_point    (B, 2)              optional target (m): the cells style's progress term and the GRU's input
gt_trajectory   (B, T, 3)           expert (x, y, yaw), optional; gt_mask (B, T) bool valid steps
==============  ==================  ==========================================================================

Outputs (K = cfg.planning.n_samples // 3, the trajectories of the command's group):

===================  ============  ===================================================================
trajectories         (B, K, T, 3)  sampled (x, y, yaw) rear-axle poses at dt..T dt
valid                (B, K) bool   False for stop trajectories filling an otherwise empty group
costs                (B, K)        total cost f = sum of the terms over the T steps
cost_terms           {term: (B,K)} each weighted term of stp3.models.planning.cost.TERMS, summed over steps
cost_steps           (B, K, T)     total cost per step (the planning loss masks it with gt_mask)
selected_trajectory  (B, T, 3)     min-cost trajectory of the command's group
selected_index       (B,) long     its index in ``trajectories``
refined_trajectory   (B, T, 3)     the GRU's refinement of the selected trajectory
expert_cost          (B,)          with gt_trajectory: f of the expert over its valid steps
expert_cost_steps    (B, T)        with gt_trajectory: the expert's total cost per step
===================  ============  ===================================================================

Also cost_trajectory (B, K) (per-trajectory terms: comfort, progress of the cells style; 0 for area),
cost_step_terms {term: (B, K, T)}, and with gt_trajectory expert_cost_trajectory (B,), expert_step_terms. The
expert is scored held at its last valid pose after its scene ends (hold_last_valid).

``planning_loss(outputs, gt_trajectory, gt_mask, weights, formulation) -> {'planning_margin', 'planning_l1'}``
(scalars, mean over the batch): toolkit: max over samples of relu(f(expert) - f(tau) + L1(expert, tau)) over
valid steps, and the (x, y)-weighted smooth L1 between the refined trajectory and the expert; reference: the
reference's formulation (loss.py).

``sample_trajectories(speed, curvature, cfg, generator=None, params=None) -> (trajectories (B, 3, K, T, 3),
valid (B, 3, K))``: the trajectory set of every command group (see sampler.py).

``build_cost(cfg)``: ``CellCost`` (``planning.cost_style: cells``, the reference's cell counts, cells.py; the
default) or ``TrajectoryCost`` (``area``, cost.py); both ``(trajectories (B, K, T, 3), occupancy, drivable,
lane_divider, cost_volume, speed, target=None) -> {term: (B, K, T) for .step_terms, (B, K) for
.trajectory_terms}``. ``sample_reference_trajectories`` / ``ReferenceRefiner``: the reference's sampler and
refiner (``planning.sampler`` / ``planning.refiner: reference``); stp3.models.planning.inputs: what the costs
read in training (``planning.train_costs_from``).

Decisions: the sampled set is a deterministic function of (speed, curvature) for a given cfg.planning.seed (the
random draws are fixed at construction, for the reference sampler too); costs use fixed weights, not learned
weights (the learned part is the cost volume); the GRU's target point is the selected trajectory's last point in
training and evaluation alike (``planning.target_point: selected_end``);
the refined yaw is the selected yaw rotated by the GRU's change of each step's direction. The expert is only
scored (expert_cost), never used for selection or refinement, so gt_trajectory may be passed in evaluation too.
"""

from stp3.models.planning.cells import CELL_TERMS, CellCost
from stp3.models.planning.cost import TERMS, TrajectoryCost, build_cost, trajectory_kinematics
from stp3.models.planning.loss import planning_loss
from stp3.models.planning.planner import Planner
from stp3.models.planning.refine import ReferenceRefiner, TrajectoryRefiner, build_refiner
from stp3.models.planning.sampler import (
    command_groups,
    draw_reference_draws,
    draw_sampler_params,
    sample_reference_trajectories,
    sample_trajectories,
)

__all__ = [
    "Planner",
    "planning_loss",
    "sample_trajectories",
    "TrajectoryCost",
    "TrajectoryRefiner",
    "TERMS",
    "trajectory_kinematics",
    "command_groups",
    "draw_sampler_params",
    "CellCost",
    "CELL_TERMS",
    "build_cost",
    "ReferenceRefiner",
    "build_refiner",
    "draw_reference_draws",
    "sample_reference_trajectories",
]
