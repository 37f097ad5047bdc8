"""The training stages, in schedule order: the one place that says what each stage is.

ST-P3 trains in three stages (perception -> prediction -> planning, each initialised from the previous one's
checkpoint), and the toolkit adds the ego-status baseline ``ego-mlp`` (:mod:`stp3.models.baselines`). The
trainer, the network, the CLI's ``--stage`` choice and the demo all read this registry; docs/design.md shows the
schedule.

=============  ============  ===============  ======  ===============  ===================================
stage          F_m (future)  planning window  images  initialised from  model / loss
=============  ============  ===============  ======  ===============  ===================================
perception     0             no               yes     -                STP3 / STP3Loss
prediction     time.n_future no               yes     perception       STP3 / STP3Loss
planning       max(F, T)     yes              yes     prediction       STP3 (with the planner) / STP3Loss
ego-mlp        0             yes              no      -                EgoMLP / EgoMLPLoss
=============  ============  ===============  ======  ===============  ===================================

F_m: future frames the network predicts (``Config.future_frames``); planning window: the dataset windows reach
``max(F, planning.horizon)`` frames ahead so that the ground-truth trajectory is complete. The registry imports
neither torch nor the models: :mod:`stp3.builders` makes a stage's model and loss (the last column).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from stp3.config import Config
from stp3.errors import UserError
from stp3.stage_names import STAGE_NAMES


@dataclass(frozen=True)
class Stage:
    """One training stage (see the module docstring's table)."""

    name: str
    help: str
    future: Callable[[Config], int]  # F_m, future frames the network predicts
    planning_window: bool  # dataset windows include the planning horizon
    reads_images: bool  # False: the dataset reads no image (the model sees the ego status only)
    network: bool  # the ST-P3 network (BEV outputs); False for a baseline
    init_from: Optional[str]  # stage whose checkpoint usually initialises this one (--init)


STAGES: dict[str, Stage] = {
    s.name: s
    for s in (
        Stage(
            "perception",
            "BEV segmentation, map and depth of the present (no future)",
            lambda cfg: 0,
            planning_window=False,
            reads_images=True,
            network=True,
            init_from=None,
        ),
        Stage(
            "prediction",
            "adds the future: dual-pathway prediction of time.n_future frames",
            lambda cfg: cfg.time.n_future,
            planning_window=False,
            reads_images=True,
            network=True,
            init_from="perception",
        ),
        Stage(
            "planning",
            "adds the planner: sampled trajectories, costs, GRU refinement",
            lambda cfg: cfg.future_frames(True),
            planning_window=True,
            reads_images=True,
            network=True,
            init_from="prediction",
        ),
        Stage(
            "ego-mlp",
            "the ego-status-only baseline (speed, curvature, command -> trajectory)",
            lambda cfg: 0,
            planning_window=True,
            reads_images=False,
            network=False,
            init_from=None,
        ),
    )
}
if tuple(STAGES) != STAGE_NAMES:  # the config keys its per-stage settings by stp3.stage_names
    raise RuntimeError(f"stage registry {tuple(STAGES)} != stp3.stage_names.STAGE_NAMES {STAGE_NAMES}")
NETWORK_STAGES: tuple[str, ...] = tuple(n for n, s in STAGES.items() if s.network)


def get_stage(name: str) -> Stage:
    """The registry entry of ``name``; UserError naming the stages otherwise."""
    if name not in STAGES:
        raise UserError(f"unknown stage '{name}' (stages: {', '.join(STAGE_NAMES)})")
    return STAGES[name]


def future_frames_of_stage(cfg: Config, stage: str) -> int:
    """F_m, the future frames the network predicts in ``stage`` (a stage of the ST-P3 network)."""
    if stage not in NETWORK_STAGES:
        raise UserError(f"unknown stage '{stage}': use one of {', '.join(NETWORK_STAGES)}")
    return STAGES[stage].future(cfg)


def lr_factor(cfg: Config, stage: str) -> float:
    """The stage's learning rate is ``optim.lr`` times this (``optim.lr_factor[stage]``, 1 when absent)."""
    return float(cfg.optim.lr_factor.get(get_stage(stage).name, 1.0))
