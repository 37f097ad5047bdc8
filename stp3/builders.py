"""The model and the loss a training stage trains (the last column of :mod:`stp3.stages`' table), with the
stage's recipe settings applied: BatchNorm momentum, frozen modules, left-out loss terms."""

from __future__ import annotations

from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

from stp3.config import Config
from stp3.errors import ConfigError
from stp3.losses import STP3Loss
from stp3.models.baselines import EgoMLP, EgoMLPLoss
from stp3.models.stp3 import STP3
from stp3.stages import get_stage


def _new_model(cfg: Config, stage: str) -> nn.Module:
    """The ST-P3 network for the network's stages, the ego-status MLP for the baseline."""
    return STP3(cfg, stage) if get_stage(stage).network else EgoMLP(cfg)


def _new_loss(cfg: Config, stage: str) -> nn.Module:
    return STP3Loss(cfg, stage) if get_stage(stage).network else EgoMLPLoss()


def set_bn_momentum(model: nn.Module, momentum: float) -> int:
    """Set the momentum of every BatchNorm (1d, 2d, 3d, sync) of ``model``; returns how many there are."""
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
    model = _new_model(cfg, stage)
    set_bn_momentum(model, cfg.model.bn_momentum)
    freeze_modules(model, list(cfg.optim.freeze.get(stage, [])))
    return model


def build_loss(cfg: Config, stage: str) -> nn.Module:
    """The training objective of a stage (an nn.Module; its learnable weights are optimised too).

    The weighted terms named in ``optim.skip_losses[stage]`` are still computed (and logged) but left out of the
    total, so that the heads only they supervise get no gradient; a name that is not a term of the stage's loss
    is a ConfigError."""
    loss = _new_loss(cfg, stage)
    skip = list(cfg.optim.skip_losses.get(stage, []))
    if skip:
        terms = list(getattr(loss, "weighted_terms", []))
        unknown = [t for t in skip if t not in terms]
        if unknown:
            raise ConfigError(
                f"config key 'optim.skip_losses.{stage}': {unknown} are not weighted terms of the "
                f"{stage} loss (terms: {terms})"
            )
        loss.weighted_terms = [t for t in terms if t not in skip]  # STP3Loss sums its total over these
    return loss
