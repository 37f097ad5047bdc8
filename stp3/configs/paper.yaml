# The paper's nuScenes settings (Hu et al., ECCV 2022, appendix). The schema defaults already are these;
# they are repeated here so that the preset reads as the paper's table.
preset: paper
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
time:
  receptive_field: 3
  n_future: 4
model:
  encoder:
    name: efficientnet_b4
    pretrained: true        # ImageNet start as the paper; offline: model.encoder.weights=PATH (or pretrained=false)
    out_channels: 64
    downsample: 8           # 28x60 features
  temporal:
    accumulation_alpha: 0.5
  distribution:
    kind: gaussian
    latent_dim: 32
  bev_channels: 64
  bn_momentum: 0.05         # ST-P3 MODEL.BN_MOMENTUM
semantic:
  hdmap:                    # ST-P3 stp3/config.py SEMANTIC_SEG.HDMAP (WEIGHTS, USE_TOP_K, TOP_K_RATIO)
    lane_divider: {weights: [1.0, 5.0], top_k_ratio: 0.25}
    drivable_area: {weights: [1.0, 1.0], top_k_ratio: 1.0}
planning:
  horizon: 6
  n_samples: 1800
  gru_hidden: 256
  cost_style: cells            # the reference's cell-count cost and weights (planning.cell_cost)
  train_costs_from: predicted  # the costs read the network's outputs in training as in evaluation
  loss_weights: [1.0, 10.0]    # smooth L1 on (x longitudinal, y lateral)
optim:
  # the reference's recipe (ST-P3 configs/nuscenes/*.yml): perception LR 1e-3, prediction and planning 2e-4
  # (planning divides the pretrained parts' LR by LRDIVIDER = 10), batch 3 / 2 / 2 per GPU x 4 GPUs, 16-bit,
  # 20 epochs, BN momentum 0.05
  lr: 2.0e-4
  lr_factor: {perception: 5.0, prediction: 1.0, planning: 0.1, ego-mlp: 1.0}
  batch_size: 2
  epochs: 20
  precision: "16"           # CUDA only; the CPU runs float32
