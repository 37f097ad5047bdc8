"""Typed configuration: dataclass schema + OmegaConf presets, files and dotted overrides.

Usage::

    cfg = load_config("tiny", ["model.encoder.name=efficientnet_b0", "lift.d_bound=[2,50,1]"])
    save_config(cfg, "run/config.yaml")
    assert load_config("run/config.yaml") == cfg

Presets live in ``stp3/configs/<name>.yaml`` and only override the schema defaults below, which follow the
paper's appendix (nuScenes settings). Unknown keys and wrong types raise :class:`ConfigError` naming the key.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Dict, List, Optional

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

# the nuScenes cameras, in the order of every per-camera axis (the one camera list of the toolkit)
CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


PRECISIONS = ("32", "16", "bf16")  # optim.precision
LABEL_CONVENTIONS = ("centre", "reference")  # data.label_convention
OPEN_MAPPINGS = ("semantic.hdmap.",)  # mappings whose new entries an override may add (one per map layer)


class ConfigError(ValueError):
    """A configuration problem; its message names the offending key or file."""


@dataclass
class BEVConfig:
    # [min, max, resolution] in metres, ego frame (x forward, y left, z up)
    x_bound: List[float] = field(default_factory=lambda: [-50.0, 50.0, 0.5])
    y_bound: List[float] = field(default_factory=lambda: [-50.0, 50.0, 0.5])
    z_bound: List[float] = field(default_factory=lambda: [-10.0, 10.0, 20.0])


@dataclass
class ImageConfig:
    cameras: List[str] = field(default_factory=lambda: list(CAMERAS))
    final_dim: List[int] = field(default_factory=lambda: [224, 480])  # (H, W) fed to the network
    # resize factor applied to the original image; 0 = fit the original width to final_dim's width
    resize_scale: float = 0.3
    # rows cropped from the top after resizing; -1 = whatever remains above final_dim's height
    top_crop: int = 46
    mean: List[float] = field(default_factory=lambda: [0.485, 0.456, 0.406])
    std: List[float] = field(default_factory=lambda: [0.229, 0.224, 0.225])
    jpeg_quality: int = 95  # for --cache-images


@dataclass
class LiftConfig:
    d_bound: List[float] = field(default_factory=lambda: [2.0, 50.0, 1.0])  # [min, max, step] metres -> D bins


@dataclass
class TimeConfig:
    receptive_field: int = 3  # R: past + present frames
    n_future: int = 4  # F: future frames predicted (the planning stage uses max(F, planning.horizon))
    dt: float = 0.5  # seconds between keyframes


@dataclass
class EncoderConfig:
    name: str = "efficientnet_b4"  # any torchvision efficientnet_b0..b7
    pretrained: bool = False  # ImageNet weights through torchvision's weights API
    out_channels: int = 64  # C
    downsample: int = 8  # feature stride


@dataclass
class TemporalConfig:
    accumulation_alpha: float = 0.5  # EAA discount
    start_out_channels: int = 64
    extra_in_channels: int = 6  # 6-DoF egomotion appended as channels
    pyramid_pooling: bool = True


@dataclass
class DistributionConfig:
    kind: str = "gaussian"  # gaussian | bernoulli
    latent_dim: int = 32
    min_log_sigma: float = -5.0
    max_log_sigma: float = 5.0


@dataclass
class DecoderConfig:
    trunk_channels: int = 64


@dataclass
class ModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    distribution: DistributionConfig = field(default_factory=DistributionConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    bev_channels: int = 64  # channels of the BEV state after the temporal model
    # momentum of every BatchNorm of the model a stage trains (PyTorch's default 0.1; the reference uses 0.05)
    bn_momentum: float = 0.1


@dataclass
class EgoConfig:
    # nuScenes' Renault Zoe
    length: float = 4.084
    width: float = 1.85
    rear_axle_to_center: float = 1.44  # footprint centre ahead of the rear axle (ego frame origin)


@dataclass
class HDMapLayerLoss:
    weights: List[float] = field(default_factory=lambda: [1.0, 1.0])  # cross-entropy class weights [off, on]
    top_k_ratio: float = 1.0  # share of the hardest pixels averaged; 1.0 = every pixel (plain weighted mean)


def _reference_hdmap_losses() -> Dict[str, HDMapLayerLoss]:
    # ST-P3 stp3/config.py SEMANTIC_SEG.HDMAP: WEIGHTS [[1, 5], [1, 1]], USE_TOP_K [True, False], TOP_K_RATIO 0.25
    return {"lane_divider": HDMapLayerLoss([1.0, 5.0], 0.25), "drivable_area": HDMapLayerLoss([1.0, 1.0], 1.0)}


@dataclass
class SemanticConfig:
    vehicle_weights: List[float] = field(default_factory=lambda: [1.0, 2.0])
    pedestrian_weights: List[float] = field(default_factory=lambda: [1.0, 10.0])
    # per map layer (a name of data.hdmap_layers): class weights and top-k share of its loss (the reference's)
    hdmap: Dict[str, HDMapLayerLoss] = field(default_factory=_reference_hdmap_losses)
    # class weights of the map layers that `hdmap` does not list (those use top_k_ratio below)
    hdmap_weights: List[float] = field(default_factory=lambda: [1.0, 1.0])
    top_k_ratio: float = 0.25  # vehicle and pedestrian losses (and unlisted map layers)
    future_discount: float = 0.95
    use_pedestrian: bool = True


@dataclass
class InstanceConfig:
    center_sigma: float = 3.0  # Gaussian centerness sigma, in BEV cells
    ignore_index: int = 255


@dataclass
class CostWeights:
    safety: float = 1.0
    safety_lambda: float = 1.0  # inflation (m) of the footprint for the speed-weighted safety term
    headway: float = 1.0
    headway_time: float = 1.5  # L = max(headway_min, v * headway_time)
    headway_min: float = 5.0
    lane: float = 1.0
    lane_sigma: float = 1.0  # m, scale of exp(-d / sigma) around lane dividers
    drivable: float = 1.0
    learned: float = 1.0
    learned_clip: float = 5.0
    lateral_acc: float = 0.1
    longitudinal_acc: float = 0.1
    jerk: float = 0.1
    progress: float = 0.5


@dataclass
class PlanningConfig:
    enabled: bool = True
    horizon: int = 6  # future keyframes planned (3 s)
    n_samples: int = 1800  # trajectories sampled, split over LEFT / FORWARD / RIGHT
    max_acceleration: float = 3.0
    max_curvature: float = 0.25
    max_lateral_acceleration: float = 4.0  # m/s^2: bounds sampled curvature at speed (kappa <= a / v^2)
    gru_hidden: int = 256
    front_camera: str = "CAM_FRONT"
    # The prior-knowledge costs read the perceived occupancy and map as fixed inputs: letting the margin loss
    # reach them teaches the network to hallucinate occupancy off the expert's path (it wrecked vehicle IoU in
    # a few dozen steps on the synthetic world); the learned cost volume and the front features stay trainable.
    detach_perception: bool = True
    command_threshold: float = 2.0  # m of lateral offset that makes LEFT / RIGHT
    cost: CostWeights = field(default_factory=CostWeights)
    seed: int = 0


@dataclass
class DepthConfig:
    enabled: bool = True  # auxiliary depth loss against pseudo-depth
    sweeps: int = 1  # LiDAR sweeps aggregated in preprocessing
    use_released_dense: bool = False  # use depths/<CAM>/npy/<image>.npy when present
    ignore_index: int = 255
    loss_weight: float = 1.0


@dataclass
class DataConfig:
    hdmap_layers: List[str] = field(default_factory=lambda: ["lane_divider", "drivable_area"])
    # FIERY / ST-P3's rule: in past and present frames drop every box of visibility < min_visibility (level 1),
    # in future frames keep only instances kept in some past or present frame (targets.visibility_keep)
    filter_invisible_vehicles: bool = True
    min_visibility: int = 2
    # which BEV cell a box or map polygon covers: "centre" (ours) = the cells whose centres lie inside it;
    # "reference" = ST-P3's rasterization (corners rounded to the grid points x_min + i res, cv2.fillPoly; map
    # layers straight from get_map_mask at the grid resolution), to score models trained on its labels.
    # Part of the cache: a cache made with one convention is refused by a config asking the other.
    label_convention: str = "centre"
    num_workers: int = 2
    pin_memory: bool = True
    persistent_workers: bool = True
    cache_images: bool = False


@dataclass
class OptimConfig:
    lr: float = 2e-4
    weight_decay: float = 1e-7
    grad_clip: float = 5.0
    batch_size: int = 1
    epochs: int = 20
    max_steps: int = 0  # 0 = run `epochs`
    # "32" | "16" (fp16 autocast + gradient scaling) | "bf16" (bf16 autocast): mixed precision on CUDA only, the
    # CPU always trains in fp32
    precision: str = "16"
    seed: int = 0
    # per stage: the stage's learning rate is optim.lr * lr_factor[stage]; the planning
    # stage fine-tunes a trained network, at a tenth of the rate so that the new planning losses do not undo the
    # perception learnt before (at the full rate the demo's vehicle IoU fell from 25 % to 13 %)
    lr_factor: Dict[str, float] = field(default_factory=lambda: {"perception": 1.0, "prediction": 1.0,
                                                                   "planning": 0.1, "ego-mlp": 1.0})
    # per stage: weighted loss terms (stp3.losses.STP3Loss names) left out of the stage's total, so that their
    # heads get no gradient; the reference trains no instance heads in its planning stage
    skip_losses: Dict[str, List[str]] = field(default_factory=lambda: {
        "perception": [], "prediction": [], "planning": ["instance_center", "instance_offset", "instance_flow"],
        "ego-mlp": []})


@dataclass
class LoggingConfig:
    log_every: int = 10
    val_every: int = 0  # 0 = once per epoch
    ckpt_every: int = 500
    nan_patience: int = 5


@dataclass
class Config:
    preset: str = "paper"
    bev: BEVConfig = field(default_factory=BEVConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    lift: LiftConfig = field(default_factory=LiftConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    ego: EgoConfig = field(default_factory=EgoConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    instance: InstanceConfig = field(default_factory=InstanceConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)

    # Derived sizes, so that no module recomputes them differently.
    @property
    def depth_bins(self) -> int:
        """D, the number of depth bins of ``lift.d_bound``."""
        lo, hi, step = self.lift.d_bound
        return int(round((hi - lo) / step))

    @property
    def bev_size(self) -> tuple[int, int]:
        """(X, Y) cells of the BEV grid."""
        return tuple(int(round((b[1] - b[0]) / b[2])) for b in (self.bev.x_bound, self.bev.y_bound))

    @property
    def feature_size(self) -> tuple[int, int]:
        """(H_e, W_e) of the encoder's feature map."""
        h, w = self.image.final_dim
        return h // self.model.encoder.downsample, w // self.model.encoder.downsample

    @property
    def n_cameras(self) -> int:
        return len(self.image.cameras)

    def future_frames(self, planning: bool) -> int:
        """Future frames in a window: F, or max(F, horizon) when the planner runs."""
        return max(self.time.n_future, self.planning.horizon) if planning else self.time.n_future


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("stp3.configs").iterdir() if p.name.endswith(".yaml"))


def _format_error(err: OmegaConfBaseException) -> str:
    key = getattr(err, "full_key", None)
    msg = str(err).splitlines()[0] if str(err) else type(err).__name__
    if key:
        return f"config key '{key}': {msg}"
    return f"config: {msg}"


# A resolver call ``${name:...}`` (``oc.env``, ``oc.decode``, ...), possibly nested. Resolvers reach outside the
# config (the environment above all): a shared YAML or a --set could copy secrets into config.yaml and checkpoints,
# so they are refused everywhere; plain references to other keys (``${bev.x_bound}``) stay allowed.
_RESOLVER = re.compile(r"\$\{\s*[A-Za-z_][\w.]*\s*:")


def _refuse_resolvers(data, where: str, prefix: str = "") -> None:
    """ConfigError naming the first key of ``data`` (plain dicts / lists / scalars) whose value calls a resolver."""
    if isinstance(data, dict):
        for k, v in data.items():
            _refuse_resolvers(v, where, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(data, (list, tuple)):
        for v in data:
            _refuse_resolvers(v, where, prefix)
    elif isinstance(data, str) and _RESOLVER.search(data):
        raise ConfigError(f"config key '{prefix or '?'}' in {where}: interpolation with a resolver (e.g. "
                          "${oc.env:VAR}) is not allowed; write the value itself")


def _looks_like_path(arg: str) -> bool:
    """A --config argument with a suffix or a folder separator is a file; anything else may name a preset."""
    return Path(arg).suffix != "" or "/" in arg or os.sep in arg


_YAML_KINDS = {yaml.SequenceNode: "a list", yaml.ScalarNode: "text"}


def _load_file(path: Path):
    """One YAML file -> DictConfig; ConfigError naming the file when it is not a YAML mapping of sections."""
    if path.is_dir():
        raise ConfigError(f"config {path} is a folder; pass a YAML file or a preset name ({', '.join(preset_names())})")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
        # compose (no construction, aliases not expanded) tells a mapping from a list or plain text cheaply
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except UnicodeDecodeError:
        raise ConfigError(f"config file {path} is not a text (YAML) file") from None
    except yaml.YAMLError as e:  # yaml errors carry positions; keep the first line
        raise ConfigError(f"config file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if root is not None and not isinstance(root, yaml.MappingNode):
        kind = _YAML_KINDS.get(type(root), "not a mapping")
        if isinstance(root, yaml.ScalarNode) and re.fullmatch(r"[-+0-9.eE_]+|\.inf|\.nan", root.value.strip()):
            kind = "a number"
        raise ConfigError(f"config file {path} is {kind}, not a YAML mapping of sections (bev:, image:, optim:, ...)")
    try:
        src = OmegaConf.load(path)
    except Exception as e:
        raise ConfigError(f"config file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    _refuse_resolvers(OmegaConf.to_container(src, resolve=False), f"config file {path}")
    return src


def _read_source(name_or_file: str):
    names = preset_names()
    # presets win over a file or folder of the same name in the working directory (a run folder named `paper`)
    if name_or_file in names and not _looks_like_path(name_or_file):
        text = resources.files("stp3.configs").joinpath(f"{name_or_file}.yaml").read_text()
        return OmegaConf.create(text)
    path = Path(name_or_file)
    if _looks_like_path(name_or_file) or path.exists():
        return _load_file(path)
    raise ConfigError(f"unknown config preset '{name_or_file}' (presets: {', '.join(names)}; or pass a YAML file)")


def load_config(name_or_file: str = "paper", overrides: Optional[List[str]] = None) -> Config:
    """Schema defaults <- preset or YAML file <- dotted ``key=value`` overrides, validated.

    Raises ConfigError naming the key for unknown keys, wrong types or inconsistent values.
    """
    schema = OmegaConf.structured(Config)
    try:
        merged = OmegaConf.merge(schema, _read_source(name_or_file))
        for item in overrides or []:
            if "=" not in item:
                raise ConfigError(f"override '{item}' is not of the form key=value")
            key, value = (x.strip() for x in item.split("=", 1))
            _refuse_resolvers(value, "--set", key)
            if OmegaConf.select(merged, key, default="__missing__") == "__missing__" and \
                    not key.startswith(OPEN_MAPPINGS):
                raise ConfigError(f"config key '{key}': unknown key")
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([item]))
        cfg = OmegaConf.to_object(merged)
    except OmegaConfBaseException as e:
        raise ConfigError(_format_error(e)) from None
    validate(cfg)
    return cfg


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
    ("lift.d_bound", lambda v: len(v) == 3 and v[1] > v[0] > 0 and v[2] > 0, "[min, max, step] with max > min > 0 "
     "and step > 0"),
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
    *[(f"planning.cost.{f.name}", _nonneg, ">= 0") for f in dataclasses.fields(CostWeights)
      if f.name not in ("lane_sigma", "learned_clip")],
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
        raise ConfigError(f"config key 'model.distribution.min_log_sigma': must be < model.distribution.max_log_sigma "
                          f"({d.max_log_sigma}), got {d.min_log_sigma}")


def validate(cfg: Config) -> None:
    """Cross-field checks that the type system cannot express."""
    _check_ranges(cfg)
    for name in ("x_bound", "y_bound", "z_bound"):
        lo, hi, res = getattr(cfg.bev, name)
        if not (hi > lo and res > 0):
            raise ConfigError(f"config key 'bev.{name}': need max > min and resolution > 0, got {[lo, hi, res]}")
        n = (hi - lo) / res
        if abs(n - round(n)) > 1e-6:
            raise ConfigError(f"config key 'bev.{name}': (max - min) / resolution must be an integer, got {n}")
        if name != "z_bound" and round(n) > MAX_BEV_CELLS:
            raise ConfigError(f"config key 'bev.{name}': {round(n)} cells, at most {MAX_BEV_CELLS} per axis "
                              "(raise the resolution value or shrink the range)")
    lo, hi, step = cfg.lift.d_bound
    if not (hi > lo > 0 and step > 0):
        raise ConfigError(f"config key 'lift.d_bound': need max > min > 0 and step > 0, got {[lo, hi, step]}")
    h, w = cfg.image.final_dim
    ds = cfg.model.encoder.downsample
    if h % ds or w % ds:
        raise ConfigError(f"config key 'image.final_dim': {[h, w]} must be divisible by model.encoder.downsample={ds}")
    unknown = [c for c in cfg.image.cameras if c not in CAMERAS]
    if unknown:
        raise ConfigError(f"config key 'image.cameras': unknown camera(s) {unknown}; known: {list(CAMERAS)}")
    X, Y = cfg.bev_size
    if X % 8 or Y % 8:
        raise ConfigError(f"config key 'bev': grid {X}x{Y} must be divisible by 8 (decoder strides)")
    if cfg.model.distribution.kind not in ("gaussian", "bernoulli"):
        raise ConfigError(f"config key 'model.distribution.kind': must be gaussian or bernoulli, got "
                          f"'{cfg.model.distribution.kind}'")
    if not cfg.model.encoder.name.startswith("efficientnet_b"):
        raise ConfigError(f"config key 'model.encoder.name': expected efficientnet_b0..b7, got "
                          f"'{cfg.model.encoder.name}'")
    if cfg.time.receptive_field < 1 or cfg.time.n_future < 0:
        raise ConfigError("config key 'time': receptive_field >= 1 and n_future >= 0 required")
    if cfg.planning.n_samples < 3:
        raise ConfigError("config key 'planning.n_samples': need at least 3 (one per command)")
    if cfg.data.label_convention not in LABEL_CONVENTIONS:
        raise ConfigError(f"config key 'data.label_convention': must be one of {', '.join(LABEL_CONVENTIONS)}, got "
                          f"'{cfg.data.label_convention}'")
    for layer, h in cfg.semantic.hdmap.items():
        if len(h.weights) != 2 or min(h.weights) < 0:
            raise ConfigError(f"config key 'semantic.hdmap.{layer}.weights': need 2 non-negative class weights, "
                              f"got {list(h.weights)}")
        if not 0.0 < h.top_k_ratio <= 1.0:
            raise ConfigError(f"config key 'semantic.hdmap.{layer}.top_k_ratio': must be in (0, 1], got "
                              f"{h.top_k_ratio}")
    if cfg.planning.front_camera not in cfg.image.cameras:
        raise ConfigError(f"config key 'planning.front_camera': '{cfg.planning.front_camera}' is not in image.cameras")
    _validate_training_recipe(cfg)


def _validate_training_recipe(cfg: Config) -> None:
    """optim.precision, optim.lr_factor, optim.skip_losses and model.bn_momentum."""
    from stp3.stages import STAGE_NAMES

    if cfg.optim.precision not in PRECISIONS:
        raise ConfigError(f"config key 'optim.precision': must be one of {', '.join(PRECISIONS)}, got "
                          f"'{cfg.optim.precision}'")
    for key in ("lr_factor", "skip_losses"):
        unknown = sorted(set(getattr(cfg.optim, key)) - set(STAGE_NAMES))
        if unknown:
            raise ConfigError(f"config key 'optim.{key}': unknown stage(s) {unknown}; stages: {list(STAGE_NAMES)}")
    bad = {k: v for k, v in cfg.optim.lr_factor.items() if not v > 0}
    if bad:
        raise ConfigError(f"config key 'optim.lr_factor': factors must be > 0, got {bad}")
    if not 0.0 <= cfg.model.bn_momentum <= 1.0:
        raise ConfigError(f"config key 'model.bn_momentum': must be in [0, 1], got {cfg.model.bn_momentum}")


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain data (dicts, lists, numbers, strings): safe inside checkpoints and JSON."""
    return dataclasses.asdict(cfg)


def config_from_dict(data: dict[str, Any]) -> Config:
    """Inverse of :func:`config_to_dict`, validated like a file."""
    _refuse_resolvers(data, "the stored config")
    try:
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.create(copy.deepcopy(data))))
    except OmegaConfBaseException as e:
        raise ConfigError(_format_error(e)) from None
    validate(cfg)
    return cfg


def config_to_yaml(cfg: Config) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def save_config(cfg: Config, path: str | Path) -> None:
    """Write the resolved config as YAML (atomically)."""
    path = Path(path)
    from stp3.files import atomic_write

    with atomic_write(path) as tmp:
        tmp.write_text(config_to_yaml(cfg))


def config_hash(cfg: Config | dict, sections: Optional[List[str]] = None) -> str:
    """Short stable hash of the config (or of some of its top-level sections)."""
    data = config_to_dict(cfg) if isinstance(cfg, Config) else cfg
    if sections is not None:
        data = {k: data[k] for k in sections}
    return hashlib.sha1(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]
