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
    out_channels: 64
    downsample: 8           # 28x60 features
  temporal:
    accumulation_alpha: 0.5
  distribution:
    kind: gaussian
    latent_dim: 32
  bev_channels: 64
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
  lr: 2.0e-4
  batch_size: 1
  epochs: 20
