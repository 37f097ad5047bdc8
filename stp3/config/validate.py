"""Checks of a merged config that its types cannot express: ranges of every number, choices, and the
constraints between keys. Each failure is a :class:`~stp3.errors.ConfigError` naming its key."""

from __future__ import annotations

import dataclasses
import math

from stp3.config.schema import (
    CAMERAS,
    DECODER_HEADS,
    ENCODER_TRUNKS,
    LABEL_CONVENTIONS,
    LR_SCHEDULES,
    PRECISIONS,
    Config,
    CostWeights,
)
from stp3.errors import ConfigError
from stp3.stage_names import STAGE_NAMES

# Range of every numeric key: (key, test, what it needs). Checked first by validate, so that no later check divides
# by zero or unpacks a list of the wrong length; each failure names its key.
MAX_BEV_CELLS = 2048  # per BEV axis: 2048^2 cells already take ~100 MB per label raster and sample


def _pos(v):
    return v > 0


def _nonneg(v):
    return v >= 0


def _unit(v):
    return 0 < v <= 1


def _n(n, test):
    return lambda v: len(v) == n and all(test(x) for x in v)


def _bound(v):
    return len(v) == 3 and v[1] > v[0] and v[2] > 0


RANGES = [
    ("bev.x_bound", _bound, "[min, max, resolution] with max > min and resolution > 0"),
    ("bev.y_bound", _bound, "[min, max, resolution] with max > min and resolution > 0"),
    ("bev.z_bound", _bound, "[min, max, resolution] with max > min and resolution > 0"),
    ("image.final_dim", _n(2, _pos), "two sizes [H, W] > 0"),
    ("image.resize_scale", _nonneg, ">= 0 (0 = fit the width)"),
    ("image.top_crop", lambda v: v >= -1, ">= -1 (-1 = whatever remains)"),
    ("image.mean", _n(3, lambda x: True), "three values (RGB)"),
    ("image.std", _n(3, _pos), "three values (RGB) > 0"),
    ("image.jpeg_quality", lambda v: 1 <= v <= 100, "in [1, 100]"),
    (
        "lift.d_bound",
        lambda v: len(v) == 3 and v[1] > v[0] > 0 and v[2] > 0,
        "[min, max, step] with max > min > 0 and step > 0",
    ),
    ("time.receptive_field", lambda v: v >= 1, ">= 1"),
    ("time.n_future", _nonneg, ">= 0"),
    ("time.dt", _pos, "> 0 (seconds)"),
    ("model.encoder.out_channels", _pos, "> 0"),
    ("model.encoder.downsample", _pos, "> 0"),
    ("model.temporal.accumulation_alpha", lambda v: 0 <= v <= 1, "in [0, 1]"),
    ("model.temporal.start_out_channels", _pos, "> 0"),
    ("model.temporal.extra_in_channels", _nonneg, ">= 0"),
    ("model.distribution.latent_dim", _pos, "> 0"),
    ("model.decoder.trunk_channels", _pos, "> 0"),
    ("model.decoder.widths", _n(3, _pos), "three widths > 0 (stem + layer1, layer2, layer3)"),
    ("model.bev_channels", _pos, "> 0"),
    ("ego.length", _pos, "> 0 (m)"),
    ("ego.width", _pos, "> 0 (m)"),
    ("semantic.vehicle_weights", _n(2, _nonneg), "two class weights >= 0"),
    ("semantic.pedestrian_weights", _n(2, _nonneg), "two class weights >= 0"),
    ("semantic.hdmap_weights", _n(2, _nonneg), "two class weights >= 0"),
    ("semantic.top_k_ratio", _unit, "in (0, 1]"),
    ("semantic.future_discount", _unit, "in (0, 1]"),
    ("instance.center_sigma", _pos, "> 0 (cells)"),
    ("instance.ignore_index", _nonneg, ">= 0"),
    ("planning.horizon", lambda v: v >= 1, ">= 1"),
    ("planning.n_samples", lambda v: v >= 3, ">= 3 (one per command)"),
    ("planning.max_acceleration", _pos, "> 0"),
    ("planning.max_curvature", _pos, "> 0"),
    ("planning.max_lateral_acceleration", _pos, "> 0"),
    ("planning.gru_hidden", _pos, "> 0"),
    ("planning.command_threshold", _nonneg, ">= 0"),
    *[
        (f"planning.cost.{f.name}", _nonneg, ">= 0")
        for f in dataclasses.fields(CostWeights)
        if f.name not in ("lane_sigma", "learned_clip")
    ],
    ("planning.cost.lane_sigma", _pos, "> 0 (m)"),
    ("planning.cost.learned_clip", _pos, "> 0"),
    ("depth.sweeps", lambda v: v >= 1, ">= 1"),
    ("depth.ignore_index", lambda v: 0 <= v <= 255, "in [0, 255] (stored as uint8)"),
    ("depth.loss_weight", _nonneg, ">= 0"),
    ("data.min_visibility", lambda v: 1 <= v <= 4, "a nuScenes visibility level 1..4"),
    ("data.num_workers", _nonneg, ">= 0"),
    ("optim.lr", _pos, "> 0"),
    ("optim.weight_decay", _nonneg, ">= 0"),
    ("optim.grad_clip", _pos, "> 0 (inf = no clipping)"),
    ("optim.batch_size", lambda v: v >= 1, ">= 1"),
    ("optim.epochs", _nonneg, ">= 0"),
    ("optim.max_steps", _nonneg, ">= 0 (0 = run optim.epochs)"),
    ("optim.lr_floor", lambda v: 0 <= v <= 1, "in [0, 1] (a fraction of the stage's rate)"),
    ("optim.warmup_steps", _nonneg, ">= 0"),
    ("logging.log_every", lambda v: v >= 1, ">= 1"),
    ("logging.val_every", _nonneg, ">= 0 (0 = once per epoch)"),
    ("logging.ckpt_every", _nonneg, ">= 0 (0 = only at the end)"),
    ("logging.nan_patience", lambda v: v >= 1, ">= 1"),
]
# keys where +inf means something (no limit); every other float must be finite
_INF_OK = {"optim.grad_clip"}


def _get(cfg, key: str):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _check_finite(obj, prefix: str = "") -> None:
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            _check_finite(getattr(obj, f.name), f"{prefix}.{f.name}" if prefix else f.name)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _check_finite(v, prefix)
    elif isinstance(obj, float) and not math.isfinite(obj) and not (prefix in _INF_OK and obj == math.inf):
        raise ConfigError(f"config key '{prefix}': must be a finite number, got {obj}")


def _check_ranges(cfg: Config) -> None:
    _check_finite(cfg)
    for key, test, need in RANGES:
        v = _get(cfg, key)
        if not test(v):
            raise ConfigError(f"config key '{key}': must be {need}, got {v}")
    d = cfg.model.distribution
    if d.min_log_sigma >= d.max_log_sigma:
        raise ConfigError(
            f"config key 'model.distribution.min_log_sigma': must be < model.distribution.max_log_sigma "
            f"({d.max_log_sigma}), got {d.min_log_sigma}"
        )


def validate(cfg: Config) -> None:
    """Cross-field checks that the type system cannot express."""
    _check_ranges(cfg)
    for name in ("x_bound", "y_bound", "z_bound"):
        lo, hi, res = getattr(cfg.bev, name)
        if not (hi > lo and res > 0):
            raise ConfigError(
                f"config key 'bev.{name}': need max > min and resolution > 0, got {[lo, hi, res]}"
            )
        n = (hi - lo) / res
        if abs(n - round(n)) > 1e-6:
            raise ConfigError(
                f"config key 'bev.{name}': (max - min) / resolution must be an integer, got {n}"
            )
        if name != "z_bound" and round(n) > MAX_BEV_CELLS:
            raise ConfigError(
                f"config key 'bev.{name}': {round(n)} cells, at most {MAX_BEV_CELLS} per axis "
                "(raise the resolution value or shrink the range)"
            )
    lo, hi, step = cfg.lift.d_bound
    if not (hi > lo > 0 and step > 0):
        raise ConfigError(f"config key 'lift.d_bound': need max > min > 0 and step > 0, got {[lo, hi, step]}")
    h, w = cfg.image.final_dim
    ds = cfg.model.encoder.downsample
    if h % ds or w % ds:
        raise ConfigError(
            f"config key 'image.final_dim': {[h, w]} must be divisible by model.encoder.downsample={ds}"
        )
    unknown = [c for c in cfg.image.cameras if c not in CAMERAS]
    if unknown:
        raise ConfigError(f"config key 'image.cameras': unknown camera(s) {unknown}; known: {list(CAMERAS)}")
    X, Y = cfg.bev_size
    if X % 8 or Y % 8:
        raise ConfigError(f"config key 'bev': grid {X}x{Y} must be divisible by 8 (decoder strides)")
    if cfg.model.distribution.kind not in ("gaussian", "bernoulli"):
        raise ConfigError(
            f"config key 'model.distribution.kind': must be gaussian or bernoulli, got "
            f"'{cfg.model.distribution.kind}'"
        )
    enc = cfg.model.encoder
    if enc.name not in ENCODER_TRUNKS:
        raise ConfigError(
            f"config key 'model.encoder.name': expected efficientnet_b0..b7, mobilenet_v3_large or "
            f"mobilenet_v3_small, got '{enc.name}'"
        )
    if enc.padding == "tf_same" and not enc.name.startswith("efficientnet_b"):
        raise ConfigError(
            f"config key 'model.encoder.padding': tf_same is efficientnet_pytorch's padding, for "
            f"efficientnet_b0..b7 only, not {enc.name}"
        )
    _validate_model(cfg)
    if cfg.time.receptive_field < 1 or cfg.time.n_future < 0:
        raise ConfigError("config key 'time': receptive_field >= 1 and n_future >= 0 required")
    if cfg.planning.n_samples < 3:
        raise ConfigError("config key 'planning.n_samples': need at least 3 (one per command)")
    if cfg.data.label_convention not in LABEL_CONVENTIONS:
        raise ConfigError(
            f"config key 'data.label_convention': must be one of {', '.join(LABEL_CONVENTIONS)}, got "
            f"'{cfg.data.label_convention}'"
        )
    for layer, h in cfg.semantic.hdmap.items():
        if len(h.weights) != 2 or min(h.weights) < 0:
            raise ConfigError(
                f"config key 'semantic.hdmap.{layer}.weights': need 2 non-negative class weights, "
                f"got {list(h.weights)}"
            )
        if not 0.0 < h.top_k_ratio <= 1.0:
            raise ConfigError(
                f"config key 'semantic.hdmap.{layer}.top_k_ratio': must be in (0, 1], got {h.top_k_ratio}"
            )
    if cfg.planning.front_camera not in cfg.image.cameras:
        raise ConfigError(
            f"config key 'planning.front_camera': '{cfg.planning.front_camera}' is not in image.cameras"
        )
    _validate_training_recipe(cfg)
    _validate_planning(cfg)


def _validate_training_recipe(cfg: Config) -> None:
    """optim.precision, optim.lr_factor, optim.skip_losses, optim.freeze and model.bn_momentum."""
    if cfg.optim.precision not in PRECISIONS:
        raise ConfigError(
            f"config key 'optim.precision': must be one of {', '.join(PRECISIONS)}, got "
            f"'{cfg.optim.precision}'"
        )
    for key in ("lr_factor", "skip_losses", "freeze"):
        unknown = sorted(set(getattr(cfg.optim, key)) - set(STAGE_NAMES))
        if unknown:
            raise ConfigError(
                f"config key 'optim.{key}': unknown stage(s) {unknown}; stages: {list(STAGE_NAMES)}"
            )
    bad = {k: v for k, v in cfg.optim.lr_factor.items() if not v > 0}
    if bad:
        raise ConfigError(f"config key 'optim.lr_factor': factors must be > 0, got {bad}")
    if cfg.optim.schedule not in LR_SCHEDULES:
        raise ConfigError(
            f"config key 'optim.schedule': must be one of {', '.join(LR_SCHEDULES)}, got "
            f"'{cfg.optim.schedule}'"
        )
    if not 0.0 <= cfg.model.bn_momentum <= 1.0:
        raise ConfigError(f"config key 'model.bn_momentum': must be in [0, 1], got {cfg.model.bn_momentum}")


def _validate_planning(cfg: Config) -> None:
    """Choices and sizes of the planning section (stp3/models/planning)."""
    pc = cfg.planning
    choices = {
        "sampler": ("toolkit", "reference"),
        "refiner": ("toolkit", "reference"),
        "target_point": ("selected_end", "zero"),
        "cost_style": ("cells", "area"),
        "train_costs_from": ("gt", "predicted"),
        "occupancy_input": ("probability", "binary"),
        "loss_formulation": ("toolkit", "reference"),
    }
    for key, allowed in choices.items():
        if getattr(pc, key) not in allowed:
            raise ConfigError(
                f"config key 'planning.{key}': must be one of {' | '.join(allowed)}, got '{getattr(pc, key)}'"
            )
    if len(pc.loss_weights) != 2:
        raise ConfigError(
            f"config key 'planning.loss_weights': need 2 weights (x longitudinal, y lateral), got "
            f"{pc.loss_weights}"
        )
    cc = pc.cell_cost
    for key in ("comfort_deadbands", "comfort_clip"):
        if len(getattr(cc, key)) != 3:
            raise ConfigError(
                f"config key 'planning.cell_cost.{key}': need 3 values (lateral acc, longitudinal "
                f"acc, jerk), got {getattr(cc, key)}"
            )
    if pc.sampler == "reference":
        m = pc.n_samples
        # the reference splits M into int(0.4 M) left, int(0.2 M) straight, int(0.4 M) right and needs M % 3 == 0
        if m % 3 or 2 * int(m * 0.4) + int(m * 0.2) != m:
            raise ConfigError(
                f"config key 'planning.n_samples': the reference sampler needs a multiple of 3 that "
                f"splits exactly into 40/20/40 % (e.g. 300, 600, 1800), got {m}"
            )
    if pc.refiner == "reference":
        c = cfg.model.encoder.out_channels
        h, w = cfg.feature_size
        for _ in range(3):  # three stride-2 bottlenecks
            h, w = (h + 1) // 2, (w + 1) // 2
        need = (c // 8) * h * w
        if c < 8 or pc.gru_hidden != need:
            raise ConfigError(
                f"config key 'planning.gru_hidden': the reference refiner flattens "
                f"{c // 8} x {h} x {w} bottleneck features into the hidden state, so it must be "
                f"{need} (model.encoder.out_channels={c}, features {cfg.feature_size}), got "
                f"{pc.gru_hidden}"
            )


def _validate_model(cfg: Config) -> None:
    """The network's option values and the constraints between them."""
    m = cfg.model
    choices = {
        "lift.frustum": (cfg.lift.frustum, ("centre", "reference")),
        "lift.cell_index": (cfg.lift.cell_index, ("floor", "truncate")),
        "lift.geometry_dtype": (cfg.lift.geometry_dtype, ("float32", "float64")),
        "model.encoder.head": (m.encoder.head, ("shared", "reference")),
        "model.encoder.padding": (m.encoder.padding, ("symmetric", "tf_same")),
        "model.temporal.accumulation": (m.temporal.accumulation, ("paper", "recursive")),
        "model.temporal.egomotion_euler": (m.temporal.egomotion_euler, ("zyx", "xyz")),
        "model.temporal.block": (m.temporal.block, ("ours", "reference")),
        "model.distribution.encoder": (m.distribution.encoder, ("ours", "reference")),
        "model.prediction.dual_gru": (m.prediction.dual_gru, ("ours", "reference")),
        "model.decoder.input_skip": (m.decoder.input_skip, ("conv", "identity")),
    }
    for key, (value, allowed) in choices.items():
        if value not in allowed:
            raise ConfigError(f"config key '{key}': must be one of {', '.join(allowed)}, got '{value}'")
    if m.encoder.weights and not m.encoder.pretrained:
        raise ConfigError(
            "config key 'model.encoder.weights': set, but model.encoder.pretrained is false "
            "(set pretrained=true to load it)"
        )
    if m.encoder.head == "reference":
        h, w = cfg.image.final_dim
        if h % (2 * m.encoder.downsample) or w % (2 * m.encoder.downsample):
            raise ConfigError(
                f"config key 'image.final_dim': {[h, w]} must be divisible by "
                f"{2 * m.encoder.downsample} for model.encoder.head=reference (stride-16 features "
                "are upsampled x2 onto the stride-8 ones)"
            )
    if not m.encoder.bn_eps > 0:
        raise ConfigError(f"config key 'model.encoder.bn_eps': must be > 0, got {m.encoder.bn_eps}")
    if m.temporal.block == "reference":
        if cfg.time.receptive_field < 2:
            raise ConfigError(
                "config key 'model.temporal.block': reference blocks need time.receptive_field >= 2 "
                "(one block per past frame)"
            )
        if m.temporal.start_out_channels != m.bev_channels:
            raise ConfigError(
                f"config key 'model.temporal.start_out_channels': must equal model.bev_channels "
                f"({m.bev_channels}) with model.temporal.block=reference, got "
                f"{m.temporal.start_out_channels}"
            )
    if m.prediction.copy_init and m.prediction.dual_gru != "ours":
        raise ConfigError(
            "config key 'model.prediction.copy_init': only for model.prediction.dual_gru=ours (the reference's "
            "dual GRU keeps its own initialisation)"
        )
    if m.prediction.spatial_gru_blocks < 0 or m.prediction.res_layers < 0:
        raise ConfigError("config key 'model.prediction': spatial_gru_blocks and res_layers must be >= 0")
    if m.decoder.upsample_kernel not in (1, 3):
        raise ConfigError(
            f"config key 'model.decoder.upsample_kernel': must be 1 or 3, got {m.decoder.upsample_kernel}"
        )
    if m.decoder.input_skip == "identity" and m.decoder.trunk_channels != m.bev_channels:
        raise ConfigError(
            f"config key 'model.decoder.trunk_channels': must equal model.bev_channels "
            f"({m.bev_channels}) with model.decoder.input_skip=identity, got {m.decoder.trunk_channels}"
        )
    unknown = [h for h in m.decoder.heads if h not in DECODER_HEADS]
    if unknown or len(set(m.decoder.heads)) != len(m.decoder.heads):
        raise ConfigError(
            f"config key 'model.decoder.heads': unknown or repeated heads {m.decoder.heads}; "
            f"known: {DECODER_HEADS}"
        )
