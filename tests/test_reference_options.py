"""The network under --config paper-reference at a small size (no reference code needed): shapes per stage,
training signal to every new block, the option plumbing, and the tensor-name mapping's own consistency and errors
(its agreement with the official network's names is tests/test_reference_parity.py)."""

import pytest
import torch
from test_model import expected_shapes, make_batch
from torch import nn

from stp3.compat.mapping import MappingError, ours_to_reference, reference_table, reference_to_ours
from stp3.config import ConfigError, load_config
from stp3.errors import UserError
from stp3.losses import STP3Loss
from stp3.models import STP3

SMALL = [
    "image.final_dim=[32,64]",
    "bev.x_bound=[-32,32,2]",
    "bev.y_bound=[-24,24,2]",
    "lift.d_bound=[2,34,4]",
    "model.encoder.name=efficientnet_b0",
    "model.encoder.pretrained=false",
    "model.encoder.out_channels=16",
    "model.bev_channels=16",
    "model.temporal.start_out_channels=16",
    "model.decoder.trunk_channels=16",
    "model.distribution.latent_dim=8",
    "planning.gru_hidden=2",
    "planning.n_samples=30",
]


def small(extra=()):
    return load_config("paper-reference", SMALL + list(extra))


@pytest.mark.parametrize("stage", ["perception", "prediction"])
def test_shapes_and_gradients_reach_every_trainable_parameter(stage):
    # zero-initialised residuals pass no gradient to their branch's first layers at step 0 (by design): off here
    cfg = small(["model.decoder.zero_init_residual=false"])
    torch.manual_seed(0)
    model = STP3(cfg, stage).train()
    batch = make_batch(cfg, stage, B=2)
    out = model(batch)
    for k, shape in expected_shapes(cfg, stage, 2).items():
        assert tuple(out[k].shape) == shape, k
    terms = STP3Loss(cfg, stage)(out, batch)
    terms["total"].backward()
    missing = [
        n
        for n, p in model.named_parameters()
        if p.requires_grad
        and (p.grad is None or not p.grad.abs().sum() > 0)
        and not n.startswith("decoder.heads.costvolume")
    ]  # trained by the planning loss only
    assert missing == []
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    if stage == "perception":  # the distribution, the dual GRU and its tail wait for the prediction stage
        assert {n.split(".")[0] for n in frozen} == {"distribution", "predictor", "prediction_tail"}
    else:
        assert frozen == []


def test_bn_momentum_and_zero_init_residual():
    model = STP3(small(), "prediction")
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    assert bns and all(m.momentum == 0.05 for m in bns)
    assert all(float(b.bn2.weight.detach().abs().sum()) == 0 for b in model.decoder.layer1)
    assert all(m.eps == 1e-3 for m in model.encoder.stem.modules() if isinstance(m, nn.BatchNorm2d))


def test_decoder_heads_option():
    cfg = small(["model.decoder.heads=[segmentation,pedestrian,hdmap]"])
    model = STP3(cfg, "perception").eval()
    with torch.no_grad():
        out = model(make_batch(cfg, "perception", B=1))
    assert {"segmentation", "pedestrian", "hdmap"} <= set(out)
    assert not {"instance_center", "instance_offset", "instance_flow", "costvolume"} & set(out)
    with pytest.raises(UserError, match="needs the heads"):
        STP3(cfg, "planning")
    with pytest.raises(ConfigError, match="model.decoder.heads"):
        small(["model.decoder.heads=[segmentation,lanes]"])


@pytest.mark.parametrize(
    "override,key",
    [
        (
            "model.decoder.trunk_channels=32",
            "model.decoder.trunk_channels",
        ),  # identity skip needs the BEV width
        ("model.temporal.start_out_channels=32", "model.temporal.start_out_channels"),
        (
            "image.final_dim=[40,64]",
            "image.final_dim",
        ),  # stride 16 must be exact for the upsample-concat head
        ("lift.cell_index=round", "lift.cell_index"),
        ("model.encoder.padding=same", "model.encoder.padding"),
    ],
)
def test_inconsistent_reference_options_are_config_errors(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        small([override])


@pytest.mark.parametrize("stage", ["perception", "prediction", "planning"])
def test_mapping_round_trip(stage):
    # ours -> reference -> ours is the identity and touches every learned tensor; the reference side carries
    # its config constants
    cfg = small()
    torch.manual_seed(1)
    state = STP3(cfg, stage).state_dict()
    ref = ours_to_reference(state, cfg, stage)
    assert {"frustum", "bev_resolution", "bev_start_position", "bev_dimension"} <= set(ref)
    assert tuple(ref["frustum"].shape) == (cfg.depth_bins, *cfg.feature_size, 3)
    back = reference_to_ours(ref, cfg, stage)
    assert len(back) == len(reference_table(cfg, stage))
    for k, v in back.items():
        assert torch.equal(v, state[k]), k
    if stage == "perception":
        assert not any(k.startswith(("distribution.", "predictor.", "prediction_tail.")) for k in back)
    else:
        assert set(back) == {k for k in state if not k.endswith(".frustum")}


def test_mapping_errors_are_one_line():
    cfg = small()
    ref = ours_to_reference(STP3(cfg, "prediction").state_dict(), cfg, "prediction")

    def fails(state, match, c=cfg):
        with pytest.raises(MappingError, match=match) as e:
            reference_to_ours(state, c, "prediction")
        assert "\n" not in str(e.value)

    fails({**ref, "decoder.extra_head.0.weight": torch.zeros(1)}, "no counterpart.*decoder.extra_head")
    fails(
        {k: v for k, v in ref.items() if k != "decoder.layer1.0.conv1.weight"},
        "lacks 1 tensor.*layer1.0.conv1",
    )
    bad = dict(ref)
    bad["decoder.segmentation_head.3.weight"] = torch.zeros(3, 16, 1, 1)
    fails(bad, "shape")
    other = small(["image.final_dim=[64,64]"])  # another image size: its frustum does not fit
    with pytest.raises(MappingError, match="frustum"):
        reference_to_ours(
            {
                **ref,
                "frustum": ours_to_reference(STP3(other, "prediction").state_dict(), other, "prediction")[
                    "frustum"
                ],
            },
            cfg,
            "prediction",
        )
    with pytest.raises(MappingError, match="paper-reference"):
        reference_to_ours(ref, load_config("tiny"), "prediction")
