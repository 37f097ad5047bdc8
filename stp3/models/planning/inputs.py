"""What the planner's costs read, per ``cfg.planning``: ground-truth maps in training, binary occupancy, detached
front features. Called by STP3.plan on the inputs of STP3.planner_inputs (shapes in stp3.models.planning)."""

from __future__ import annotations

import torch

from stp3.errors import UserError


def ground_truth_cost_maps(batch: dict, cfg, dtype=torch.float32) -> dict[str, torch.Tensor]:
    """Label occupancy and map for the costs, as the reference trains its planner.

    batch: segmentation, pedestrian (B, S, X, Y) {0, 1}, hdmap (B, L, X, Y) {0, 1} (stp3/data/dataset.py).
    Returns occupancy (B, T, X, Y) = vehicle or pedestrian at frames R..R+T-1 (pedestrians when
    ``semantic.use_pedestrian``), drivable, lane_divider (B, X, Y) (zeros for a layer not in data.hdmap_layers).
    """
    R, T = cfg.time.receptive_field, cfg.planning.horizon
    for key in ("segmentation", "hdmap") + (("pedestrian",) if cfg.semantic.use_pedestrian else ()):
        if key not in batch:
            raise UserError(f"batch has no '{key}', needed by planning.train_costs_from=gt")
    seg = batch["segmentation"]
    if seg.shape[1] < R + T:
        raise UserError(
            f"batch 'segmentation' has {seg.shape[1]} frames, planning.train_costs_from=gt needs "
            f"{R + T} (R + planning.horizon)"
        )
    occ = seg[:, R : R + T] > 0
    if cfg.semantic.use_pedestrian:
        occ = occ | (batch["pedestrian"][:, R : R + T] > 0)
    hd = batch["hdmap"]
    layers = cfg.data.hdmap_layers

    def layer(name):
        if name not in layers:
            return hd.new_zeros(hd.shape[0], *hd.shape[2:]).to(dtype)
        return (hd[:, layers.index(name)] > 0).to(dtype)

    return {
        "occupancy": occ.to(dtype),
        "drivable": layer("drivable_area"),
        "lane_divider": layer("lane_divider"),
    }


def adjust_planner_inputs(inp: dict, out: dict, batch: dict, cfg, training: bool) -> dict:
    """Apply ``planning.occupancy_input``, ``planning.train_costs_from`` and ``planning.detach_front_feature``.

    inp: STP3.planner_inputs' dict (occupancy (B, T, X, Y), drivable, lane_divider (B, X, Y), cost_volume,
    front_feature); out: the network outputs (segmentation, pedestrian logits (B, S', 2, X, Y)); batch: the
    dataset batch. Returns a new dict with the same keys and shapes.
    """
    pc = cfg.planning
    inp = dict(inp)
    if training and pc.train_costs_from == "gt":
        inp.update(ground_truth_cost_maps(batch, cfg, inp["occupancy"].dtype))
    elif pc.occupancy_input == "binary":
        # the reference's evaluation: argmax of each head (ties -> background), vehicles or pedestrians
        R, T = cfg.time.receptive_field, pc.horizon
        occ = out["segmentation"][:, R : R + T].argmax(2) > 0
        if cfg.semantic.use_pedestrian:
            occ = occ | (out["pedestrian"][:, R : R + T].argmax(2) > 0)
        inp["occupancy"] = occ.to(inp["occupancy"].dtype)
    if pc.detach_front_feature:
        inp["front_feature"] = inp["front_feature"].detach()
    return inp
