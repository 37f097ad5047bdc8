"""The dual pathway predictor's copy initialisation: an untrained predictor continues the present state."""

import pytest
import torch

from stp3.config import ConfigError, load_config
from stp3.models.prediction import build_predictor


def _relative_change(copy_init: bool) -> torch.Tensor:
    """Per future step, |future - present| / |present| of an untrained predictor on a random history."""
    cfg = load_config("tiny", [f"model.prediction.copy_init={str(copy_init).lower()}"])
    torch.manual_seed(0)
    net = build_predictor(cfg)
    c, latent = cfg.model.bev_channels, cfg.model.distribution.latent_dim
    history = torch.randn(2, 3, c, 16, 16)
    future = net(history, torch.randn(2, latent, 16, 16), 4)  # (2, 4, C, 16, 16)
    present = history[:, -1:]
    return ((future - present).flatten(2).norm(dim=2) / present.flatten(2).norm(dim=2)).amax(0)


def test_copy_init_starts_the_future_at_the_present():
    # each step: sigmoid(-4 +- noise) = 2-5 % of the candidate (|cand - h| ~ |h|) and a 2-5 % share of pathway b
    # (|h_b - present| ~ 1.4 |h|): about 5 % per step, so within 10 % after one and 25 % after four
    change = _relative_change(True)
    assert change[0] < 0.10 and (change < 0.25).all()
    # PyTorch's default initialisation halves the state at the first step already (update gates near 0.5)
    assert (_relative_change(False) > 0.4).all()


def test_copy_init_is_refused_for_the_reference_dual_gru():
    with pytest.raises(ConfigError, match="model.prediction.copy_init"):
        load_config("tiny", ["model.prediction.copy_init=true", "model.prediction.dual_gru=reference"])
