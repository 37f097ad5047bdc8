"""Tensor names of the official ST-P3 network (OpenDriveLab/ST-P3 ``stp3/models/stp3.py``) in ours.

:func:`reference_table` is the table: reference name (Lightning's ``model.`` prefix stripped) -> our parameter
or buffer name, for a config whose network options are the reference's (``--config paper-reference``) and a
stage. It is written per block below (each builder names the reference module it reads) and includes the
planner's tensors from :func:`stp3.compat.planning_map.planning_reference_map`. Tensors the reference derives from
its config (``frustum``, ``bev_resolution``, ``bev_start_position``, ``bev_dimension``, the cost modules' grid
constants) are not ours to load: they are checked against the config instead (:func:`reference_constants`).

:func:`reference_to_ours` and :func:`ours_to_reference` convert state dicts both ways and raise
:class:`MappingError` (one line) for a reference tensor without a counterpart, a tensor of ours left unset, a
shape that differs, or a constant made for another grid.
"""

from __future__ import annotations

import copy
import math

import torch

from stp3.config import Config
from stp3.errors import UserError

_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
_LN = ("weight", "bias")

# EfficientNet-B0's repeats per stage (stages 1..5, the ones the encoder keeps) and each variant's depth
# multiplier: repeats = ceil(r * multiplier) (efficientnet_pytorch and torchvision agree)
_B0_REPEATS = (1, 2, 2, 3, 3)
_DEPTH_MULT = {
    "efficientnet_b0": 1.0,
    "efficientnet_b1": 1.1,
    "efficientnet_b2": 1.2,
    "efficientnet_b3": 1.4,
    "efficientnet_b4": 1.8,
    "efficientnet_b5": 2.2,
    "efficientnet_b6": 2.6,
    "efficientnet_b7": 3.1,
}
_REFERENCE_HEADS = {
    "segmentation": "segmentation_head",
    "pedestrian": "pedestrian_head",
    "hdmap": "hdmap_head",
    "instance_center": "instance_center_head",
    "instance_offset": "instance_offset_head",
    "instance_flow": "instance_future_head",
    "costvolume": "costvolume_head",
}
STAGES = ("perception", "prediction", "planning")


class MappingError(UserError):
    """A state dict that does not map onto the other network."""


Table = dict  # reference name -> our name


def _pairs(ref: str, ours: str, names) -> Table:
    return {f"{ref}.{n}": f"{ours}.{n}" for n in names}


def _conv(ref: str, ours: str, bias: bool = False) -> Table:
    return _pairs(ref, ours, ("weight", "bias") if bias else ("weight",))


def _conv_bn(ref_conv: str, ref_bn: str, ours: str) -> Table:
    """A conv + BN pair -> our Sequential(conv, bn, ...) at ``ours``.0 / ``ours``.1."""
    return {**_conv(ref_conv, f"{ours}.0"), **_pairs(ref_bn, f"{ours}.1", _BN)}


# ------------------------------------------------------------------------------------------ per-block tables


def _efficientnet(cfg: Config) -> Table:
    """encoder.backbone (efficientnet_pytorch, blocks up to stride 16) -> encoder.stem / encoder.deep
    (torchvision features[0..3] / features[4..5], original indices)."""
    name = cfg.model.encoder.name
    t = {
        **_conv("encoder.backbone._conv_stem", "encoder.stem.0.0"),
        **_pairs("encoder.backbone._bn0", "encoder.stem.0.1", _BN),
    }
    i = 0
    for stage, r in enumerate(_B0_REPEATS, start=1):
        # a slice of a Sequential keeps the original indices: encoder.deep.4, encoder.deep.5
        ours_stage = f"encoder.{'stem' if stage <= 3 else 'deep'}.{stage}"
        for j in range(math.ceil(r * _DEPTH_MULT[name])):
            ref, ours = f"encoder.backbone._blocks.{i}", f"{ours_stage}.{j}.block"
            k = 0
            if stage > 1:  # stage 1 has expansion ratio 1: no expand conv
                t.update(_conv_bn(f"{ref}._expand_conv", f"{ref}._bn0", f"{ours}.0"))
                k = 1
            t.update(_conv_bn(f"{ref}._depthwise_conv", f"{ref}._bn1", f"{ours}.{k}"))
            t.update(_conv(f"{ref}._se_reduce", f"{ours}.{k + 1}.fc1", bias=True))
            t.update(_conv(f"{ref}._se_expand", f"{ours}.{k + 1}.fc2", bias=True))
            t.update(_conv_bn(f"{ref}._project_conv", f"{ref}._bn2", f"{ours}.{k + 2}"))
            i += 1
    return t


def _aspp_head(ref: str, ours: str) -> Table:
    """layers/convolutions.py DeepLabHead (ASPP .0, 3x3 conv .1, BN .2, 1x1 conv .4) -> layers.ASPPHead."""
    t = {}
    for b in range(4):
        t.update(_conv_bn(f"{ref}.0.convs.{b}.0", f"{ref}.0.convs.{b}.1", f"{ours}.branches.{b}"))
    t.update(_conv_bn(f"{ref}.0.convs.4.1", f"{ref}.0.convs.4.2", f"{ours}.pool"))
    t.update(_conv_bn(f"{ref}.0.project.0", f"{ref}.0.project.1", f"{ours}.project"))
    t.update(_conv_bn(f"{ref}.1", f"{ref}.2", f"{ours}.conv"))
    t.update(_conv(f"{ref}.4", f"{ours}.out", bias=True))
    return t


def _upsample_concat(ref: str, ours: str) -> Table:
    """UpsamplingConcat (conv.0, BN .1, conv .3, BN .4) -> layers.UpsampleConcat (same indices)."""
    return {
        **_conv_bn(f"{ref}.conv.0", f"{ref}.conv.1", f"{ours}.conv"),
        **_conv(f"{ref}.conv.3", f"{ours}.conv.3"),
        **_pairs(f"{ref}.conv.4", f"{ours}.conv.4", _BN),
    }


def _encoder(cfg: Config) -> Table:
    t = _efficientnet(cfg)
    for ref, ours in (("feature", "feature"), ("depth", "depth")):
        t.update(_aspp_head(f"encoder.{ref}_layer_1", f"encoder.{ours}_head"))
        t.update(_upsample_concat(f"encoder.{ref}_layer_2", f"encoder.{ours}_up"))
    return t


def _conv1(ref: str, ours: str) -> Table:
    """conv_1x1x1_norm_activated (conv, norm) -> Sequential(conv, bn, relu)."""
    return {**_conv(f"{ref}.conv", f"{ours}.0"), **_pairs(f"{ref}.norm", f"{ours}.1", _BN)}


def _temporal(cfg: Config) -> Table:
    """temporal_model (models/temporal_model.py: model.<i> TemporalBlocks, final_conv) -> temporal."""
    t = {}
    cin = cfg.model.encoder.out_channels + cfg.model.temporal.extra_in_channels
    for i in range(cfg.time.receptive_field - 1):
        ref, ours = f"temporal_model.model.{i}", f"temporal.blocks.{i}"
        for p in (0, 1):
            t.update(_conv1(f"{ref}.convolution_paths.{p}.0", f"{ours}.paths.{p}.0"))
            t.update(_conv(f"{ref}.convolution_paths.{p}.1.conv", f"{ours}.paths.{p}.1.conv"))
            t.update(_pairs(f"{ref}.convolution_paths.{p}.1.norm", f"{ours}.paths.{p}.1.bn", _BN))
        t.update(_conv1(f"{ref}.convolution_paths.2", f"{ours}.paths.2"))
        if cfg.model.temporal.pyramid_pooling:
            t.update(_conv1(f"{ref}.pyramid_pooling.features.0.conv_bn_relu", f"{ours}.pool_conv"))
        t.update(_conv1(f"{ref}.aggregation.0", f"{ours}.aggregate"))
        if i == 0 and cin != cfg.model.bev_channels:
            t.update(_conv_bn(f"{ref}.projection.0", f"{ref}.projection.1", f"{ours}.project"))
    t.update(_aspp_head("temporal_model.final_conv", "temporal.final_head"))
    return t


def _bottleneck(ref: str, ours: str, skip: bool) -> Table:
    """layers/convolutions.py Bottleneck (layers.*, projection.*) -> layers.Bottleneck."""
    t = {
        **_conv_bn(f"{ref}.layers.conv_down_project", f"{ref}.layers.abn_down_project.0", f"{ours}.down"),
        **_conv_bn(f"{ref}.layers.conv", f"{ref}.layers.abn.0", f"{ours}.mid"),
        **_conv_bn(f"{ref}.layers.conv_up_project", f"{ref}.layers.abn_up_project.0", f"{ours}.up"),
    }
    if skip:
        t.update(
            _conv_bn(f"{ref}.projection.conv_skip_proj", f"{ref}.projection.bn_skip_proj", f"{ours}.skip")
        )
    return t


def _distribution(cfg: Config) -> Table:
    """present_distribution (models/distributions.py) -> distribution."""
    if cfg.model.distribution.kind == "gaussian":
        t = {}
        for i in range(4):
            t.update(
                _bottleneck(f"present_distribution.encoder.model.{i}", f"distribution.encoder.{i}", True)
            )
        t.update(_conv("present_distribution.decoder.1", "distribution.head", bias=True))
        return t
    skip = cfg.model.distribution.latent_dim != cfg.model.bev_channels
    return _bottleneck("present_distribution.encoder.0", "distribution.encoder.0", skip)


def _gru(ref: str, suffix: str, ours: str) -> Table:
    """conv_update<s>, conv_reset<s>, conv_state_tilde<s> -> LinearConvGRU update / reset / candidate."""
    return {
        **_conv(f"{ref}.conv_update{suffix}", f"{ours}.update", True),
        **_conv(f"{ref}.conv_reset{suffix}", f"{ours}.reset", True),
        **_conv(f"{ref}.conv_state_tilde{suffix}", f"{ours}.candidate", True),
    }


def _convnext(ref: str, ours: str) -> Table:
    """ConvNeXt Block -> layers.ConvNeXtBlock (same names)."""
    return {
        **_conv(f"{ref}.dwconv", f"{ours}.dwconv", True),
        **_pairs(f"{ref}.norm", f"{ours}.norm", _LN),
        **_conv(f"{ref}.pwconv1", f"{ours}.pwconv1", True),
        **_conv(f"{ref}.pwconv2", f"{ours}.pwconv2", True),
        f"{ref}.gamma": f"{ours}.gamma",
    }


def _prediction(cfg: Config) -> Table:
    """future_prediction (models/future_prediction.py, layers/temporal.py Dual_GRU, SpatialGRU) -> predictor,
    prediction_tail."""
    d = "future_prediction.dual_grus"
    t = {
        **_gru(d, "_1", "predictor.gru_a"),
        **_gru(d, "_2", "predictor.gru_b"),
        **_conv(f"{d}.conv_decoder_2", "predictor.decode_b", True),
    }
    for k in (0, 3, 6):  # Bottleblock: convs 0, 3, 6 each followed by a channel LayerNorm
        t.update(_conv(f"{d}.trusting_gate.0.layers.{k}", f"predictor.gate.0.body.{k}"))
        t.update(_pairs(f"{d}.trusting_gate.0.layers.{k + 1}", f"predictor.gate.0.body.{k + 1}", _LN))
    t.update(_conv(f"{d}.trusting_gate.0.projection.0", "predictor.gate.0.skip.0"))
    t.update(_conv(f"{d}.trusting_gate.1", "predictor.gate.1"))
    n, layers = cfg.model.prediction.spatial_gru_blocks, cfg.model.prediction.res_layers
    for k in range(layers):
        t.update(_convnext(f"future_prediction.res_blocks1.{k}", f"prediction_tail.future_blocks.{k}"))
    for i in range(n):
        ref, ours = f"future_prediction.spatial_grus.{i}", f"prediction_tail.spatial_grus.{i}"
        t.update(_gru(ref, "", f"{ours}.cell"))
        t.update(_conv(f"{ref}.conv_decoder", f"{ours}.decode"))
        if i < n - 1:
            for k in range(layers):
                t.update(
                    _convnext(
                        f"future_prediction.res_blocks.{i}.{k}", f"prediction_tail.spatial_blocks.{i}.{k}"
                    )
                )
        else:
            t.update(_aspp_head(f"future_prediction.res_blocks.{i}", f"prediction_tail.spatial_blocks.{i}"))
    return t


def _basic_block(ref: str, ours: str, downsample: bool) -> Table:
    t = {
        **_conv(f"{ref}.conv1", f"{ours}.conv1"),
        **_pairs(f"{ref}.bn1", f"{ours}.bn1", _BN),
        **_conv(f"{ref}.conv2", f"{ours}.conv2"),
        **_pairs(f"{ref}.bn2", f"{ours}.bn2", _BN),
    }
    if downsample:
        t.update(_conv_bn(f"{ref}.downsample.0", f"{ref}.downsample.1", f"{ours}.downsample"))
    return t


def _decoder(cfg: Config) -> Table:
    """decoder (models/decoder.py) -> decoder."""
    t = {**_conv("decoder.first_conv", "decoder.stem.0"), **_pairs("decoder.bn1", "decoder.stem.1", _BN)}
    for layer in (1, 2, 3):
        for b in (0, 1):
            t.update(
                _basic_block(f"decoder.layer{layer}.{b}", f"decoder.layer{layer}.{b}", layer > 1 and b == 0)
            )
    for k in (3, 2, 1):
        t.update(
            _conv_bn(
                f"decoder.up{k}_skip.upsample_layer.1",
                f"decoder.up{k}_skip.upsample_layer.2",
                f"decoder.up{k}.conv",
            )
        )
    for ours, ref in _REFERENCE_HEADS.items():
        if ours in cfg.model.decoder.heads:
            t.update(_conv_bn(f"decoder.{ref}.0", f"decoder.{ref}.1", f"decoder.heads.{ours}"))
            t.update(_conv(f"decoder.{ref}.3", f"decoder.heads.{ours}.3", True))
    return t


def _planning(cfg: Config) -> tuple[Table, dict]:
    try:
        from stp3.compat.planning_map import planning_reference_constants, planning_reference_map
    except ImportError as e:  # written by the planner's side; without it no planning checkpoint maps
        raise MappingError(
            f"planning tensors cannot be mapped: stp3.compat.planning_map is unavailable ({e})"
        ) from None
    return planning_reference_map(cfg), planning_reference_constants(cfg)


# ------------------------------------------------------------------------------------------------ the table


def reference_constants(cfg: Config, stage: str) -> dict[str, torch.Tensor]:
    """Reference tensors derived from its config -> the value they hold for ``cfg`` (checked, never loaded)."""
    from stp3.models.lift import make_frustum

    bounds = (cfg.bev.x_bound, cfg.bev.y_bound, cfg.bev.z_bound)
    ref_cfg = copy.deepcopy(cfg)
    ref_cfg.lift.frustum = "reference"
    out = {
        "bev_resolution": torch.tensor([b[2] for b in bounds]),
        "bev_start_position": torch.tensor([b[0] + b[2] / 2.0 for b in bounds]),
        "bev_dimension": torch.tensor([int((b[1] - b[0]) / b[2]) for b in bounds]),
        # (D, H_e, W_e, 3) there, (H_e, W_e, D, 3) here
        "frustum": make_frustum(ref_cfg).permute(2, 0, 1, 3).contiguous(),
    }
    if stage == "planning":
        out.update(_planning(cfg)[1])
    return out


def reference_table(cfg: Config, stage: str) -> Table:
    """Reference tensor name -> our name, for every learned tensor (parameters and BN statistics) of the
    reference network of ``stage`` built with the reference's options (see module docstring)."""
    if stage not in STAGES:
        raise MappingError(f"unknown stage '{stage}': use one of {', '.join(STAGES)}")
    m = cfg.model
    wrong = [
        k
        for k, v, want in (
            ("model.encoder.head", m.encoder.head, "reference"),
            ("model.temporal.block", m.temporal.block, "reference"),
            ("model.temporal.final_head", m.temporal.final_head, True),
            ("model.distribution.encoder", m.distribution.encoder, "reference"),
            ("model.prediction.dual_gru", m.prediction.dual_gru, "reference"),
            ("model.decoder.upsample_kernel", m.decoder.upsample_kernel, 1),
            ("model.decoder.input_skip", m.decoder.input_skip, "identity"),
        )
        if v != want
    ]
    if wrong or m.prediction.spatial_gru_blocks < 1:
        key = wrong[0] if wrong else "model.prediction.spatial_gru_blocks"
        raise MappingError(
            f"config key '{key}': the reference network's tensors only fit the reference's "
            "options (use --config paper-reference)"
        )
    t = {**_encoder(cfg), **_temporal(cfg), **_decoder(cfg)}
    if stage != "perception":
        t.update(_distribution(cfg))
        t.update(_prediction(cfg))
    if stage == "planning":
        t.update(_planning(cfg)[0])
    return t


def _our_state_shapes(cfg: Config, stage: str) -> dict[str, tuple]:
    """Our learned tensors (parameters and BatchNorm statistics) for ``stage`` -> shapes, built without
    weights. In stage perception the (frozen, unused) distribution and predictor are left out."""
    from torch import nn

    from stp3.models import STP3

    cfg = copy.deepcopy(cfg)
    cfg.model.encoder.pretrained, cfg.model.encoder.weights = False, ""
    try:
        with torch.device("meta"):
            model = STP3(cfg, stage)
    except Exception:  # a module that computes in its constructor: build it for real (small, no weights read)
        model = STP3(cfg, stage)
    bn = {
        f"{n}.{b}"
        for n, mod in model.named_modules()
        if isinstance(mod, nn.modules.batchnorm._BatchNorm)
        for b in ("running_mean", "running_var", "num_batches_tracked")
    }
    shapes = {n: tuple(p.shape) for n, p in model.named_parameters()}
    shapes.update({n: tuple(b.shape) for n, b in model.named_buffers() if n in bn})
    if stage == "perception":
        unused = ("distribution.", "predictor.", "prediction_tail.")
        shapes = {n: s for n, s in shapes.items() if not n.startswith(unused)}
    return shapes


def _first(names, n=3) -> str:
    names = sorted(names)
    return ", ".join(names[:n]) + (f" (+{len(names) - n} more)" if len(names) > n else "")


def infer_stage(ref_state: dict) -> str:
    """The reference stage of a state dict: planning with planner tensors, prediction with future prediction."""
    if any(k.startswith("planning.") for k in ref_state):
        return "planning"
    return "prediction" if any(k.startswith("future_prediction.") for k in ref_state) else "perception"


def _check_constants(ref_state: dict, consts: dict) -> None:
    for name, want in consts.items():
        if name not in ref_state:
            continue  # derived: a checkpoint without it is fine
        got = ref_state[name]
        if tuple(got.shape) != tuple(want.shape) or not torch.allclose(
            got.double(), want.double(), atol=1e-5
        ):
            raise MappingError(
                f"reference tensor '{name}' {tuple(got.shape)} does not match the config "
                f"(expected {tuple(want.shape)} {want.flatten()[:6].tolist()}): a checkpoint made "
                "for another grid, image size or depth range"
            )


def reference_to_ours(
    ref_state: dict[str, torch.Tensor], cfg: Config, stage: str | None = None
) -> dict[str, torch.Tensor]:
    """Reference state dict (``model.`` prefix stripped) -> our state dict for ``cfg`` (reference options).

    ``stage`` defaults to :func:`infer_stage`. Every reference tensor must be mapped or be a checked config
    constant; every learned tensor of ours for that stage must be set, with the same shape (perception: the
    unused distribution / predictor are not part of the result). Otherwise MappingError.
    """
    stage = stage or infer_stage(ref_state)
    table = reference_table(cfg, stage)
    consts = reference_constants(cfg, stage)
    unknown = [k for k in ref_state if k not in table and k not in consts]
    if unknown:
        raise MappingError(
            f"{len(unknown)} reference tensor(s) have no counterpart in this network ({stage}): "
            f"{_first(unknown)}"
        )
    absent = [k for k in table if k not in ref_state]
    if absent:
        raise MappingError(
            f"the reference state lacks {len(absent)} tensor(s) this network ({stage}) needs: "
            f"{_first(absent)}"
        )
    _check_constants(ref_state, consts)
    shapes = _our_state_shapes(cfg, stage)
    out = {table[k]: v for k, v in ref_state.items() if k in table}
    _check_ours(out, shapes, stage)
    return out


def _check_ours(state: dict, shapes: dict, stage: str) -> None:
    unset = [k for k in shapes if k not in state]
    if unset:
        raise MappingError(
            f"{len(unset)} tensor(s) of this network ({stage}) left unset by the mapping: {_first(unset)}"
        )
    extra = [k for k in state if k not in shapes]
    if extra:
        raise MappingError(
            f"{len(extra)} mapped name(s) are not tensors of this network ({stage}): {_first(extra)}"
        )
    bad = [k for k, v in state.items() if tuple(v.shape) != shapes[k]]
    if bad:
        k = bad[0]
        raise MappingError(
            f"tensor '{k}' has shape {tuple(state[k].shape)} in the reference state, this network "
            f"({stage}) needs {shapes[k]} ({len(bad)} such)"
        )


def ours_to_reference(
    our_state: dict[str, torch.Tensor], cfg: Config, stage: str | None = None
) -> dict[str, torch.Tensor]:
    """Our state dict (reference options) -> the reference's state dict (without ``model.`` prefixes),
    including its config constants. ``stage`` defaults to planning when there are planner tensors, else
    prediction. Every learned tensor of ours for the stage must be present; tensors of ours without a reference
    counterpart (the unused distribution / predictor in stage perception) are dropped. Otherwise MappingError."""
    stage = stage or ("planning" if any(k.startswith("planner.") for k in our_state) else "prediction")
    table = reference_table(cfg, stage)
    shapes = _our_state_shapes(cfg, stage)
    learned = {k: v for k, v in our_state.items() if k in shapes}
    _check_ours(learned, shapes, stage)
    inverse = {o: r for r, o in table.items()}
    unmapped = [k for k in shapes if k not in inverse]
    if unmapped:
        raise MappingError(
            f"{len(unmapped)} tensor(s) of this network have no reference counterpart: {_first(unmapped)}"
        )
    out = {r: our_state[o] for o, r in inverse.items()}
    out.update({k: v.clone() for k, v in reference_constants(cfg, stage).items()})
    return out
