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
``max(F, planning.horizon)`` frames ahead so that the ground-truth trajectory is complete.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Optional

from stp3.config import Config
from stp3.errors import UserError

if TYPE_CHECKING:  # torch is imported by the builders only, so that `stp3 --help` starts fast
    from torch import nn


def _stp3_model(cfg: Config, stage: str) -> nn.Module:
    from stp3.models.stp3 import STP3

    return STP3(cfg, stage)


def _stp3_loss(cfg: Config, stage: str) -> nn.Module:
    from stp3.losses import STP3Loss

    return STP3Loss(cfg, stage)


def _ego_mlp_model(cfg: Config, stage: str) -> nn.Module:
    from stp3.models.baselines import EgoMLP

    return EgoMLP(cfg)


def _ego_mlp_loss(cfg: Config, stage: str) -> nn.Module:
    from stp3.models.baselines import EgoMLPLoss

    return EgoMLPLoss()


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
    model: Callable[[Config, str], nn.Module]
    loss: Callable[[Config, str], nn.Module]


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
            model=_stp3_model,
            loss=_stp3_loss,
        ),
        Stage(
            "prediction",
            "adds the future: dual-pathway prediction of time.n_future frames",
            lambda cfg: cfg.time.n_future,
            planning_window=False,
            reads_images=True,
            network=True,
            init_from="perception",
            model=_stp3_model,
            loss=_stp3_loss,
        ),
        Stage(
            "planning",
            "adds the planner: sampled trajectories, costs, GRU refinement",
            lambda cfg: cfg.future_frames(True),
            planning_window=True,
            reads_images=True,
            network=True,
            init_from="prediction",
            model=_stp3_model,
            loss=_stp3_loss,
        ),
        Stage(
            "ego-mlp",
            "the ego-status-only baseline (speed, curvature, command -> trajectory)",
            lambda cfg: 0,
            planning_window=True,
            reads_images=False,
            network=False,
            init_from=None,
            model=_ego_mlp_model,
            loss=_ego_mlp_loss,
        ),
    )
}
STAGE_NAMES: tuple[str, ...] = tuple(STAGES)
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


# split of one time budget over all stages in stp3 demo (perception learns the BEV that everything else builds on);
# benchmarks/learning.py has its own (LEARNING_SHARES)
BUDGET_SHARES = {"perception": 0.55, "prediction": 0.25, "planning": 0.15, "ego-mlp": 0.05}


def stage_budget(shares: dict[str, float], stage: str, left_s: float) -> float:
    """Seconds that ``stage`` gets of ``left_s``, the budget still left to it and the stages after it in the order
    of ``shares``: its share over the sum of its own and the later shares, so that time an earlier stage left
    unused carries over; at least 5 s (the trainer always does one step)."""
    names = list(shares)
    later = names[names.index(stage) :]
    return max(left_s * shares[stage] / sum(shares[s] for s in later), 5.0)


def lr_factor(cfg: Config, stage: str) -> float:
    """The stage's learning rate is ``optim.lr`` times this (``optim.lr_factor[stage]``, 1 when absent)."""
    return float(cfg.optim.lr_factor.get(get_stage(stage).name, 1.0))


def set_bn_momentum(model: nn.Module, momentum: float) -> int:
    """Set the momentum of every BatchNorm (1d, 2d, 3d, sync) of ``model``; returns how many there are."""
    from torch.nn.modules.batchnorm import _BatchNorm

    bns = [m for m in model.modules() if isinstance(m, _BatchNorm)]
    for m in bns:
        m.momentum = momentum
    return len(bns)


def freeze_modules(model: nn.Module, names: list[str]) -> int:
    """Stop training the named submodules of ``model`` (names as in ``model.named_modules()``): their parameters
    stop requiring gradients (the optimiser skips them, and backward stops where nothing below needs a gradient)
    and their BatchNorms get momentum 0, so their running statistics stay as trained. Returns the number of
    parameters frozen; a name that is not a submodule is a ConfigError listing the top-level ones."""
    modules = dict(model.named_modules())
    unknown = [n for n in names if n not in modules or not n]
    if unknown:
        from stp3.config import ConfigError

        top = [n for n, _ in model.named_children()]
        raise ConfigError(
            f"config key 'optim.freeze': {unknown} are not modules of the model (top level: {top})"
        )
    frozen = 0
    for n in names:
        for p in modules[n].parameters():
            frozen += p.numel() if p.requires_grad else 0
            p.requires_grad_(False)
        set_bn_momentum(modules[n], 0.0)
    return frozen


def build_model(cfg: Config, stage: str) -> nn.Module:
    """The model a stage trains (STP3(cfg, stage), or the baseline of a baseline stage), its BatchNorms at
    ``model.bn_momentum``, the modules of ``optim.freeze[stage]`` frozen (freeze_modules)."""
    model = get_stage(stage).model(cfg, stage)
    set_bn_momentum(model, cfg.model.bn_momentum)
    freeze_modules(model, list(cfg.optim.freeze.get(stage, [])))
    return model


def build_loss(cfg: Config, stage: str) -> nn.Module:
    """The training objective of a stage (an nn.Module; its learnable weights are optimised too).

    The weighted terms named in ``optim.skip_losses[stage]`` are still computed (and logged) but left out of the
    total, so that the heads only they supervise get no gradient; a name that is not a term of the stage's loss
    is a ConfigError."""
    loss = get_stage(stage).loss(cfg, stage)
    skip = list(cfg.optim.skip_losses.get(stage, []))
    if skip:
        terms = list(getattr(loss, "weighted_terms", []))
        unknown = [t for t in skip if t not in terms]
        if unknown:
            from stp3.config import ConfigError

            raise ConfigError(
                f"config key 'optim.skip_losses.{stage}': {unknown} are not weighted terms of the "
                f"{stage} loss (terms: {terms})"
            )
        loss.weighted_terms = [t for t in terms if t not in skip]  # STP3Loss sums its total over these
    return loss
