# Small images, a small BEV and a small backbone: runs on a CPU and on the synthetic world.
preset: tiny
bev:
  x_bound: [-32.0, 32.0, 1.0]
  y_bound: [-32.0, 32.0, 1.0]
  z_bound: [-10.0, 10.0, 20.0]
image:
  final_dim: [64, 128]
  resize_scale: 0.0    # fit the original width (400x225 -> 128x72), then
  top_crop: -1         # crop the top rows that do not fit (8 here)
lift:
  d_bound: [2.0, 34.0, 2.0]   # D = 16
time:
  receptive_field: 3
  n_future: 4
model:
  encoder:
    name: mobilenet_v3_small   # its training step a quarter of efficientnet_b0's here (docs/learning.md)
    out_channels: 16
    past_grad: false     # the encoder learns from the present frame: its backward costs a third
  temporal:
    start_out_channels: 16
  distribution:
    latent_dim: 16
  prediction:
    copy_init: true          # the future starts as the present (Static); training learns the motion
  decoder:
    trunk_channels: 32
    widths: [32, 64, 128]   # half of ResNet-18's: the decoder was 64 % of the step's work
  bev_channels: 16
  channels_last: true       # oneDNN's fast layout on the CPU (depthwise convolutions above all)
planning:
  horizon: 6
  n_samples: 300
  gru_hidden: 64
data:
  num_workers: 0
  persistent_workers: false
  pin_memory: false
optim:
  lr: 1.0e-3
  batch_size: 2
  epochs: 1
  precision: "32"
logging:
  log_every: 5
  ckpt_every: 50
