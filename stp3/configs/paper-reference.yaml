# The official ST-P3 (OpenDriveLab/ST-P3, configs/nuscenes/*.yml) as our modules compute it: every setting
# below reproduces the reference, bugs included, so that its weights (stp3 import-checkpoint --official) give its
# outputs. docs/reference.md lists each difference to `paper`.
preset: paper-reference
bev:
  x_bound: [-50.0, 50.0, 0.5]
  y_bound: [-50.0, 50.0, 0.5]
  z_bound: [-10.0, 10.0, 20.0]
image:
  final_dim: [224, 480]   # from 900x1600
  resize_scale: 0.3
  top_crop: 46
lift:
  d_bound: [2.0, 50.0, 1.0]   # D = 48
  frustum: reference          # pixels at linspace(0, W-1, W_e), depths at the bin starts
  cell_index: truncate        # reference bug: .long() truncation, points up to a cell below the bounds in cell 0
time:
  receptive_field: 3
  n_future: 4
model:
  encoder:
    name: efficientnet_b4
    pretrained: true          # the reference starts from ImageNet
    out_channels: 64
    downsample: 8             # 28x60 features
    head: reference           # separate ASPP + upsample-concat heads for features and depth
    padding: tf_same          # efficientnet_pytorch's static TF "SAME" padding (computed for 380x380)
    bn_eps: 1.0e-3            # efficientnet_pytorch's BatchNorm eps
  temporal:
    accumulation_alpha: 0.5   # LIFT.DISCOUNT
    accumulation: recursive   # x~_t = b_t + alpha x~_{t-1}
    egomotion_euler: xyz      # its mat2pose_vec
    start_out_channels: 64
    block: reference
    final_head: true
  distribution:
    kind: gaussian
    latent_dim: 32
    encoder: reference
  prediction:
    dual_gru: reference
    spatial_gru_blocks: 2     # MODEL.FUTURE_PRED.N_GRU_BLOCKS
    res_layers: 1             # MODEL.FUTURE_PRED.N_RES_LAYERS
  decoder:
    trunk_channels: 64
    upsample_kernel: 1
    input_skip: identity
    zero_init_residual: true
  bev_channels: 64
  bn_momentum: 0.05           # MODEL.BN_MOMENTUM of its nuScenes configs
planning:
  horizon: 6
  n_samples: 1800              # SAMPLE_NUM
  sampler: reference           # stp3/utils/sampler.py
  refiner: reference           # bottlenecks -> GRU hidden state, absolute points
  gru_hidden: 256              # GRU_STATE_SIZE = 8 x 4 x 8 flattened bottleneck features
  target_point: zero           # its nuScenes loader's target_point
  cost_style: cells            # stp3/cost.py
  train_costs_from: gt         # label occupancy (vehicle or pedestrian) and label map while training
  occupancy_input: binary      # argmax occupancy in evaluation
  detach_front_feature: true   # cam_front.detach()
  loss_formulation: reference
  loss_weights: [1.0, 10.0]    # smooth L1 x [10 lateral, 1 longitudinal]
  cell_cost:
    safety: 1.0                # COST_FUNCTION of Planning.yml
    safety_lambda: 1.0
    headway: 1.0
    headway_distance: 10.0
    headway_time: 0.0
    lane: 10.0
    lane_distance: 1.0
    drivable: 5.0
    learned: 100.0
    learned_clip: 1000.0
    comfort: 0.1
    progress: 0.5
    term_cap: 100.0
    box_offset: 0.5            # ahead of its (LiDAR-frame) trajectory points
    lambda_cells_as_metres: true
    reference_box_lookup: true
    reference_point_lookup: true
    reference_target: true
