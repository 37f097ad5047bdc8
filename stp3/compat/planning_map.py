"""Names of the reference planner's tensors (OpenDriveLab/ST-P3 stp3/models/planning_model.py, an ``STP3`` attribute
``planning``) in our network (``STP3.planner``), for importing its checkpoints.

Only the reference refiner (``planning.refiner: reference``) has the reference's parameters. The reference's cost
modules also store grid constants (``dx``, ``bx``) and the safety term's two weights (``w``) as frozen
parameters; they are not ours (our costs read the grid from the config): :func:`planning_reference_constants`
gives their expected values, so that an importer can check them instead of mapping them.
"""

from __future__ import annotations

import torch

from stp3.config import ConfigError

REFERENCE_PREFIX = "planning."
OUR_PREFIX = "planner."

_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
_COST_MODULES = (
    "safetycost",
    "headwaycost",
    "lrdividercost",
    "comfortcost",
    "progresscost",
    "rulecost",
    "costvolume",
)


def _bottleneck(ref: str, ours: str, skip: bool) -> dict[str, str]:
    """One reference Bottleneck (layers.* / projection.*) -> our refine.Bottleneck."""
    out = {}
    for r, o in (("conv_down_project", "conv_down"), ("conv", "conv"), ("conv_up_project", "conv_up")):
        out[f"{ref}.layers.{r}.weight"] = f"{ours}.{o}.weight"
    for r, o in (("abn_down_project", "bn_down"), ("abn", "bn"), ("abn_up_project", "bn_up")):
        for k in _BN:
            out[f"{ref}.layers.{r}.0.{k}"] = f"{ours}.{o}.{k}"
    if skip:
        out[f"{ref}.projection.conv_skip_proj.weight"] = f"{ours}.skip.1.weight"
        for k in _BN:
            out[f"{ref}.projection.bn_skip_proj.{k}"] = f"{ours}.skip.2.{k}"
    return out


def planning_reference_map(cfg) -> dict[str, str]:
    """Reference tensor name (Lightning's ``model.`` prefix stripped) -> our parameter / buffer name, for every
    learned tensor of the reference planner. Raises ConfigError unless ``planning.refiner`` is reference."""
    if cfg.planning.refiner != "reference":
        raise ConfigError(
            "config key 'planning.refiner': reference checkpoints need the reference refiner "
            "(planning.refiner=reference, as in the paper-reference preset)"
        )
    ref, ours = REFERENCE_PREFIX, OUR_PREFIX + "refiner."
    out: dict[str, str] = {}
    # four bottlenecks (c, c, down), (c, c/2, down), (c/2, c/2, down), (c/2, c/8): each has a skip conv (stride
    # or channel change)
    for i in range(4):
        out.update(_bottleneck(f"{ref}reduce_channel.{i}", f"{ours}reduce.{i}", skip=True))
    for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
        out[f"{ref}GRU.{k}"] = f"{ours}gru.{k}"
    for i in (0, 2):
        for k in ("weight", "bias"):
            out[f"{ref}decoder.{i}.{k}"] = f"{ours}decoder.{i}.{k}"
    return out


def planning_reference_constants(cfg) -> dict[str, torch.Tensor]:
    """Reference tensor name -> the value it must hold for ``cfg`` (grid step dx and first cell centre bx of
    every cost module, float32 (2,); the safety term's weights w = (1, 1)). A checkpoint whose constants differ
    was made for another grid."""
    xb, yb = cfg.bev.x_bound, cfg.bev.y_bound
    dx = torch.tensor([xb[2], yb[2]], dtype=torch.float32)
    bx = torch.tensor([xb[0] + xb[2] / 2.0, yb[0] + yb[2] / 2.0], dtype=torch.float32)
    out = {}
    for m in _COST_MODULES:
        out[f"{REFERENCE_PREFIX}cost_function.{m}.dx"] = dx
        out[f"{REFERENCE_PREFIX}cost_function.{m}.bx"] = bx
    out[f"{REFERENCE_PREFIX}cost_function.safetycost.w"] = torch.tensor([1.0, 1.0])
    return out
