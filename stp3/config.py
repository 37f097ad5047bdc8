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
DECODER_HEADS = [
    "segmentation",
    "pedestrian",
    "hdmap",
    "instance_center",
    "instance_offset",
    "instance_flow",
    "costvolume",
]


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
    d_bound: List[float] = field(
        default_factory=lambda: [2.0, 50.0, 1.0]
    )  # [min, max, step] metres -> D bins
    # frustum points: "centre" = feature-pixel centres (w s + (s-1)/2) and depth-bin centres; "reference" =
    # pixels at linspace(0, W-1, W_e) and depths at the bin starts (OpenDriveLab/ST-P3 models/stp3.py)
    frustum: str = "centre"
    # BEV cell of a point: "floor" = floor((p - min) / res); "truncate" = the reference's .long(), which rounds
    # toward zero, so points up to one cell below a lower bound land in cell 0 (a reference bug, for parity only)
    cell_index: str = "floor"
    # dtype of the point geometry (cell keys); "float64" makes the cells independent of float32 rounding order
    geometry_dtype: str = "float32"


@dataclass
class TimeConfig:
    receptive_field: int = 3  # R: past + present frames
    n_future: int = 4  # F: future frames predicted (the planning stage uses max(F, planning.horizon))
    dt: float = 0.5  # seconds between keyframes


@dataclass
class EncoderConfig:
    name: str = "efficientnet_b4"  # any torchvision efficientnet_b0..b7
    # start the trunk from ImageNet: torchvision's weights API (downloads into $TORCH_HOME/hub/checkpoints once)
    pretrained: bool = False
    # a local ImageNet state dict instead of the download (machines without internet): torchvision's file, or
    # efficientnet_pytorch's (lukemelas, the reference's), whose names are translated; needs pretrained=true
    weights: str = ""
    out_channels: int = 64  # C
    downsample: int = 8  # feature stride
    # "shared": one pair of 3x3 convs on [stride 8, upsampled stride 16] gives features and depth together;
    # "reference": two heads (features, depth), each an ASPP head on stride 16 + upsample-and-concat with stride 8
    head: str = "shared"
    # trunk convolution padding: "symmetric" (torchvision) or "tf_same": TensorFlow "SAME" computed for the
    # network's native resolution (380 for B4), as efficientnet_pytorch does (asymmetric on stride-2 convs)
    padding: str = "symmetric"
    bn_eps: float = 1.0e-5  # trunk BatchNorm eps (torchvision 1e-5; efficientnet_pytorch 1e-3)


@dataclass
class TemporalConfig:
    accumulation_alpha: float = 0.5  # EAA discount
    # "paper": eq. 2 literally, x~_t = b_t + sum_i alpha^i x~_{t-i} (weights 0.5, 0.5, 1 for alpha 0.5);
    # "recursive": x~_t = b_t + alpha x~_{t-1} (the reference's; weights 0.25, 0.5, 1)
    accumulation: str = "paper"
    start_out_channels: int = 64
    extra_in_channels: int = 6  # 6-DoF egomotion appended as channels
    # rotation convention of those channels: "zyx" (ours, R = Rz Ry Rx) or "xyz" (reference mat2pose_vec,
    # R = Rx Ry Rz); the same for a pure yaw
    egomotion_euler: str = "zyx"
    pyramid_pooling: bool = True
    # "ours": two causal 3D convs (replicate time padding) + pyramid pooling, 2 blocks; "reference": R-1 blocks
    # with 1x1x1 reductions before the (2,3,3) / (1,3,3) convs, an extra 1x1x1 path, zero time padding and BN on
    # the projection (the reference's layers/temporal.py TemporalBlock)
    block: str = "ours"
    final_head: bool = False  # a per-frame ASPP head after the blocks (reference: DeepLabHead, hidden 128)


@dataclass
class DistributionConfig:
    kind: str = "gaussian"  # gaussian | bernoulli
    latent_dim: int = 32
    min_log_sigma: float = -5.0
    max_log_sigma: float = 5.0
    # "ours": 2 residual blocks (strided for gaussian); "reference": gaussian 4 strided bottleneck blocks to C/2
    # channels, bernoulli one bottleneck block to the latent channels (reference models/distributions.py)
    encoder: str = "ours"


@dataclass
class PredictionConfig:
    # "ours": ConvGRUs with tanh candidates and a 3x3-conv gate; "reference": linear candidates, (1 - reset) on
    # the state, a 3x3 decoder conv on pathway b, a bottleneck-block (LayerNorm, GELU) + 1x1 gate, warm-up
    # feeding x_1 twice (reference layers/temporal.py Dual_GRU)
    dual_gru: str = "ours"
    # after the dual GRU: residual blocks on the future, then this many spatial GRUs over all frames, each
    # followed by residual blocks (the last by an ASPP head); the reference has 2, ours 0
    spatial_gru_blocks: int = 0
    res_layers: int = 1  # ConvNeXt blocks per residual stage of that tail


@dataclass
class DecoderConfig:
    trunk_channels: int = 64
    upsample_kernel: int = 3  # conv of each upsample-and-add step (reference 1)
    # skip at full resolution: "conv" (1x1 conv to trunk_channels) or "identity" (the BEV input itself, the
    # reference's; needs trunk_channels == model.bev_channels)
    input_skip: str = "conv"
    zero_init_residual: bool = False  # ResNet-18 blocks start as identities (reference true)
    heads: List[str] = field(default_factory=lambda: list(DECODER_HEADS))  # the heads built


@dataclass
class ModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    distribution: DistributionConfig = field(default_factory=DistributionConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    bev_channels: int = 64  # channels of the BEV state after the temporal model
    # momentum of every BatchNorm of the model a stage trains (PyTorch's default 0.1; the reference uses 0.05)
    bn_momentum: float = 0.1
    # recompute the activations of encoder, temporal model, predictor, prediction tail and decoder in the backward
    # pass instead of keeping them (stp3/models/recompute.py): the same function, less training memory, one more
    # forward of those modules per step
    recompute: bool = False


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
    return {
        "lane_divider": HDMapLayerLoss([1.0, 5.0], 0.25),
        "drivable_area": HDMapLayerLoss([1.0, 1.0], 1.0),
    }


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
    """Weights of the continuous cost (``planning.cost_style: area``, stp3/models/planning/cost.py): areas in m^2
    read at sub-cell points of the rotated footprint, a soft lane distance, squared accelerations per step."""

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
class CellCostWeights:
    """Weights and rules of the cell-count cost (``planning.cost_style: cells``, stp3/models/planning/cells.py),
    the formulation of the reference code (OpenDriveLab/ST-P3 stp3/cost.py; values of its Planning.yml).

    Terms per step: counts of occupied / non-drivable BEV cells under the footprint, a point look-up of the lane
    distance and of the learned cost volume, each capped at ``term_cap``; per trajectory: comfort and progress."""

    safety: float = 1.0  # x (cells occupied under the footprint + v x cells under the inflated footprint)
    safety_lambda: float = 1.0  # m added on every side of the footprint for the speed-weighted count
    headway: float = 1.0  # x occupied drivable cells under the footprint moved L ahead
    headway_distance: float = 10.0  # m: L = max(headway_distance, v * headway_time)
    headway_time: float = 0.0  # s; 0 = the reference's fixed 10 m
    lane: float = (
        10.0  # x (lane_distance - d)^2 for d <= lane_distance, d the distance to the nearest divider cell
    )
    lane_distance: float = 1.0  # m
    drivable: float = 5.0  # x cells under the footprint whose drivable probability is below 0.5
    learned: float = 100.0  # x the cost volume at the trajectory point, clipped to [0, learned_clip]
    learned_clip: float = 1000.0
    comfort: float = 0.1  # x sum of (max over time |a| - dead-band)^2 for lateral acc, longitudinal acc, jerk
    comfort_deadbands: List[float] = field(default_factory=lambda: [3.0, 3.0, 1.0])  # m/s^2, m/s^2, m/s^3
    comfort_clip: List[float] = field(default_factory=lambda: [30.0, 30.0, 20.0])  # bound on each excess
    progress: float = 0.5  # x (|end - target|^2 when a target is given - max over time of x)
    term_cap: float = 100.0  # every term clamped to [0, cap] ([-cap, cap] for progress); 0 = no cap
    # footprint centre ahead of the trajectory point (m); null = ego.rear_axle_to_center (our poses are rear
    # axles). The reference uses 0.5 m with LiDAR-frame points (the LiDAR sits ~0.94 m ahead of the rear axle).
    box_offset: Optional[float] = None
    # --- reference bugs, reproduced only when set (paper-reference); see docs/reference.md
    # the inflation lambda converted to cells (int(lambda / res_x)) and then used as metres (2 m at 0.5 m cells)
    lambda_cells_as_metres: bool = False
    # the footprint is never rotated: the box of cells at the origin is shifted by the truncated offset of the
    # point (up to a cell behind), the headway box moves along the ego x axis, off-grid cells read the edge cell
    reference_box_lookup: bool = False
    # point look-ups (cost volume, lane) index floor((p - lower) / res - 0.5) (from the cell centre, half a cell
    # low) and read the edge cell off the grid
    reference_point_lookup: bool = False
    # the progress target is compared with the trajectory mirrored laterally, and used for the whole batch as
    # soon as the batch's target coordinates (reference axes) sum to >= 0.5
    reference_target: bool = False


@dataclass
class PlanningConfig:
    enabled: bool = True
    horizon: int = 6  # future keyframes planned (3 s)
    n_samples: int = 1800  # trajectories sampled, split over LEFT / FORWARD / RIGHT
    # toolkit: kinematic lines / circles / clothoids from the current speed and curvature, groups by the command
    # rule; reference: the reference's sampler (stp3/utils/sampler.py: random speeds and accelerations,
    # Fresnel clothoids, groups = thirds of the set sorted by final lateral offset)
    sampler: str = "toolkit"
    max_acceleration: float = 3.0
    max_curvature: float = 0.25
    max_lateral_acceleration: float = 4.0  # m/s^2: bounds sampled curvature at speed (kappa <= a / v^2)
    gru_hidden: int = 256
    # toolkit: pooled bottleneck features -> hidden state, offsets added to the selected points;
    # reference: four residual bottlenecks flattened into the hidden state, absolute points decoded by an MLP
    # (gru_hidden must then equal the flattened size)
    refiner: str = "toolkit"
    # the GRU's target-point input when the batch has none: selected_end (the selected trajectory's last point)
    # or zero (the reference: its nuScenes loader always gives (0, 0))
    target_point: str = "selected_end"
    front_camera: str = "CAM_FRONT"
    # cells: the reference's cell-count cost (planning.cell_cost); area: continuous areas (planning.cost)
    cost_style: str = "cells"
    # what the hand-crafted costs read while training: predicted (the network's own outputs, as in evaluation)
    # or gt (label occupancy of vehicles or pedestrians and the label map, as the reference trains; measured worse
    # on the synthetic world, docs/reference.md); evaluation always reads predictions
    train_costs_from: str = "predicted"
    # predicted occupancy fed to the costs: probability (1 - (1 - p_veh)(1 - p_ped)) or binary (argmax of each
    # head, or-ed: the reference's evaluation)
    occupancy_input: str = "probability"
    # The prior-knowledge costs read the perceived occupancy and map as fixed inputs: letting the margin loss
    # reach them teaches the network to hallucinate occupancy off the expert's path (it wrecked vehicle IoU in
    # a few dozen steps on the synthetic world); the learned cost volume and the front features stay trainable.
    detach_perception: bool = True
    # detach the front camera features before the refiner (the reference does: the GRU does not train the encoder)
    detach_front_feature: bool = False
    command_threshold: float = 2.0  # m of lateral offset that makes LEFT / RIGHT
    # smooth-L1 weights of the refined trajectory against the expert on (x longitudinal, y lateral); the
    # reference weighs lateral errors 10x
    loss_weights: List[float] = field(default_factory=lambda: [1.0, 10.0])
    # toolkit: relu(f(expert) - f(tau) + L1 distance) and the weighted smooth L1 summed over x, y; reference:
    # 0.5 x relu(sum_t relu(f_o(expert) - f_o(tau)) + f_c(expert) - f_c(tau) + mean_t squared L2), smooth L1
    # averaged over x, y (stp3/models/planning_model.py)
    loss_formulation: str = "toolkit"
    cost: CostWeights = field(default_factory=CostWeights)
    cell_cost: CellCostWeights = field(default_factory=CellCostWeights)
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
    # "32" | "16" (fp16 autocast + gradient scaling, CUDA only: fp32 on the CPU) | "bf16" (bf16 autocast, CUDA
    # or CPU; on a CPU with AMX / AVX512-BF16 a paper-size step is 1.7x faster than fp32 at 0.6x its memory,
    # benchmarks/model.py; tiny gains nothing)
    precision: str = "16"
    seed: int = 0
    # per stage: the stage's learning rate is optim.lr * lr_factor[stage]; the planning
    # stage fine-tunes a trained network, at a tenth of the rate so that the new planning losses do not undo the
    # perception learnt before (at the full rate the demo's vehicle IoU fell from 25 % to 13 %)
    lr_factor: Dict[str, float] = field(
        default_factory=lambda: {"perception": 1.0, "prediction": 1.0, "planning": 0.1, "ego-mlp": 1.0}
    )
    # per stage: weighted loss terms (stp3.losses.STP3Loss names) left out of the stage's total, so that their
    # heads get no gradient; the reference trains no instance heads in its planning stage
    skip_losses: Dict[str, List[str]] = field(
        default_factory=lambda: {
            "perception": [],
            "prediction": [],
            "planning": ["instance_center", "instance_offset", "instance_flow"],
            "ego-mlp": [],
        }
    )
    # per stage: modules (names as in model.named_modules(), e.g. "encoder", "decoder.layer1") that the stage does
    # not train: their parameters get no gradient and their BatchNorms keep their running statistics; empty = train
    # everything, as the reference does
    freeze: Dict[str, List[str]] = field(
        default_factory=lambda: {"perception": [], "prediction": [], "planning": [], "ego-mlp": []}
    )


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
        raise ConfigError(
            f"config key '{prefix or '?'}' in {where}: interpolation with a resolver (e.g. "
            "${oc.env:VAR}) is not allowed; write the value itself"
        )


def _looks_like_path(arg: str) -> bool:
    """A --config argument with a suffix or a folder separator is a file; anything else may name a preset."""
    return Path(arg).suffix != "" or "/" in arg or os.sep in arg


_YAML_KINDS = {yaml.SequenceNode: "a list", yaml.ScalarNode: "text"}


def _load_file(path: Path):
    """One YAML file -> DictConfig; ConfigError naming the file when it is not a YAML mapping of sections."""
    if path.is_dir():
        raise ConfigError(
            f"config {path} is a folder; pass a YAML file or a preset name ({', '.join(preset_names())})"
        )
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
        if isinstance(root, yaml.ScalarNode) and re.fullmatch(
            r"[-+0-9.eE_]+|\.inf|\.nan", root.value.strip()
        ):
            kind = "a number"
        raise ConfigError(
            f"config file {path} is {kind}, not a YAML mapping of sections (bev:, image:, optim:, ...)"
        )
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
    raise ConfigError(
        f"unknown config preset '{name_or_file}' (presets: {', '.join(names)}; or pass a YAML file)"
    )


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
            if OmegaConf.select(merged, key, default="__missing__") == "__missing__" and not key.startswith(
                OPEN_MAPPINGS
            ):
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
    if not cfg.model.encoder.name.startswith("efficientnet_b"):
        raise ConfigError(
            f"config key 'model.encoder.name': expected efficientnet_b0..b7, got '{cfg.model.encoder.name}'"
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
    from stp3.stages import STAGE_NAMES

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


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain data (dicts, lists, numbers, strings): safe inside checkpoints and JSON."""
    return dataclasses.asdict(cfg)


def _legacy_planning(data: dict[str, Any]) -> dict[str, Any]:
    """Configs saved before ``planning.cost_style`` existed (checkpoints, run folders) keep the planner they were
    trained with: the area cost, predicted costs in training, an unweighted smooth L1."""
    pc = data.get("planning")
    if isinstance(pc, dict) and "cost" in pc and "cost_style" not in pc:
        data = copy.deepcopy(data)
        data["planning"].update(cost_style="area", train_costs_from="predicted", loss_weights=[1.0, 1.0])
    return data


def config_from_dict(data: dict[str, Any]) -> Config:
    """Inverse of :func:`config_to_dict`, validated like a file."""
    _refuse_resolvers(data, "the stored config")
    data = _legacy_planning(data)
    try:
        cfg = OmegaConf.to_object(
            OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.create(copy.deepcopy(data)))
        )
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
