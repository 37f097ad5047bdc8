"""The configuration schema: one dataclass per section, defaults from the paper's appendix (nuScenes settings).

Presets (``stp3/configs/<name>.yaml``) only override these defaults; :mod:`stp3.config.load` merges presets, files and
overrides onto this schema, :mod:`stp3.config.validate` checks the values, :mod:`stp3.config.serialize` writes them.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Dict, List, Optional

from stp3.stage_names import STAGE_NAMES

# the nuScenes cameras, in the order of every per-camera axis (the one camera list of the toolkit)
CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")

PRECISIONS = ("32", "16", "bf16")  # optim.precision
LR_SCHEDULES = ("constant", "cosine")  # optim.schedule
# model.encoder.name: torchvision trunks the encoder can cut at stride 8 and 16 (stp3/models/encoder.py)
ENCODER_TRUNKS = (*(f"efficientnet_b{i}" for i in range(8)), "mobilenet_v3_large", "mobilenet_v3_small")
LABEL_CONVENTIONS = ("centre", "reference")  # data.label_convention
DECODER_HEADS = [
    "segmentation",
    "pedestrian",
    "hdmap",
    "instance_center",
    "instance_offset",
    "instance_flow",
    "costvolume",
]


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
    name: str = "efficientnet_b4"  # torchvision efficientnet_b0..b7, mobilenet_v3_large / _small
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
    # train the encoder on the past frames too (true: the paper's and the reference's way); false: the past frames'
    # image features are computed without gradient (as BEVFormer computes its history BEV), so the encoder learns
    # from the present frame and its backward costs a third; everything after the lift still learns from all frames
    past_grad: bool = True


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
    # "ours" only: start the future as a copy of the present (update gates biased shut, the gate biased to the
    # uncertainty pathway, whose state starts at the present), so that an untrained predictor is the Static
    # baseline and training has only the motion to learn; false = PyTorch's default initialisation
    copy_init: bool = False
    # after the dual GRU: residual blocks on the future, then this many spatial GRUs over all frames, each
    # followed by residual blocks (the last by an ASPP head); the reference has 2, ours 0
    spatial_gru_blocks: int = 0
    res_layers: int = 1  # ConvNeXt blocks per residual stage of that tail


@dataclass
class DecoderConfig:
    trunk_channels: int = 64
    # channels of the trunk's stem + layer1, layer2 and layer3 (ResNet-18's by default; narrower for a CPU)
    widths: List[int] = field(default_factory=lambda: [64, 128, 256])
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
    # run the image encoder and the BEV decoder on channels-last (NHWC) activations: oneDNN's faster layout for
    # convolutions on the CPU (the depthwise ones above all); the same function, outputs returned contiguous
    channels_last: bool = False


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
    # or gt (label occupancy of vehicles or pedestrians and the label map, as the reference trains; docs/reference.md
    # compares the two); evaluation always reads predictions, so training on them keeps train and test alike
    train_costs_from: str = "predicted"
    # predicted occupancy fed to the costs: probability (1 - (1 - p_veh)(1 - p_ped)) or binary (argmax of each
    # head, or-ed: the reference's evaluation)
    occupancy_input: str = "probability"
    # The prior-knowledge costs read the perceived occupancy and map as fixed inputs: letting the margin loss
    # reach them teaches the network to hallucinate occupancy off the expert's path, which ruins perception
    # (docs/learning.md); the learned cost volume and the front features stay trainable.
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


def _per_stage(default, **values) -> dict:
    """A per-stage setting's default: ``{stage: default}`` for every stage, in schedule order, with ``values``
    (stage names with "-" written as "_") replacing the defaults of some stages."""
    given = {k.replace("_", "-"): v for k, v in values.items()}
    return {s: copy.deepcopy(given.get(s, default)) for s in STAGE_NAMES}


@dataclass
class OptimConfig:
    lr: float = 2e-4
    weight_decay: float = 1e-7
    grad_clip: float = 5.0
    batch_size: int = 1
    epochs: int = 20
    max_steps: int = 0  # 0 = run `epochs`
    # learning-rate schedule over the run: "constant" (the reference's) or "cosine" (from the stage's rate down to
    # lr_floor times it at the end of the run: its steps, or its --time-budget when one is set, so that a short
    # run ends on small steps instead of a noisy iterate; stp3/training.py lr_multiplier)
    schedule: str = "constant"
    lr_floor: float = 0.0
    warmup_steps: int = 0  # linear warm-up from 0 over the first steps (any schedule)
    # "32" | "16" (fp16 autocast + gradient scaling, CUDA only: fp32 on the CPU) | "bf16" (bf16 autocast, CUDA
    # or CPU; fast on a CPU with AMX / AVX512-BF16, refused elsewhere: stp3/precision.py)
    precision: str = "16"
    seed: int = 0
    # per stage: the stage's learning rate is optim.lr * lr_factor[stage]; the planning stage fine-tunes a trained
    # network, at a tenth of the rate so that the new planning losses do not undo the perception learnt before
    # (docs/learning.md)
    lr_factor: Dict[str, float] = field(default_factory=lambda: _per_stage(1.0, planning=0.1))
    # per stage: weighted loss terms (stp3.losses.STP3Loss names) left out of the stage's total, so that their
    # heads get no gradient; the reference trains no instance heads in its planning stage
    skip_losses: Dict[str, List[str]] = field(
        default_factory=lambda: _per_stage(
            [], planning=["instance_center", "instance_offset", "instance_flow"]
        )
    )
    # per stage: modules (names as in model.named_modules(), e.g. "encoder", "decoder.layer1") that the stage does
    # not train: their parameters get no gradient and their BatchNorms keep their running statistics; empty = train
    # everything, as the reference does
    freeze: Dict[str, List[str]] = field(default_factory=lambda: _per_stage([]))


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
