"""Windows of R past+present and F future samples of one scene, read from the HDF5 cache.

Batch keys and shapes (the one place they are documented; every module refers here). B = batch,
R = ``time.receptive_field`` (past + present; present = R-1), F = future frames of the window
(``cfg.future_frames(planning)``), S = R + F, N = number of cameras (``image.cameras`` order),
(H, W) = ``image.final_dim``, (H_e, W_e) = ``cfg.feature_size``, (X, Y) = ``cfg.bev_size``,
L = len(``data.hdmap_layers``), T = ``planning.horizon``. All BEV tensors are in the ego frame of the
present sample (index R-1), axis -2 = x (forward), axis -1 = y (left).

=====================  ==========================  =======  ===============================================
key                    shape                       dtype    meaning
=====================  ==========================  =======  ===============================================
image                  (B, R, N, 3, H, W)          float32  normalized (ImageNet mean/std), resized + cropped
intrinsics             (B, R, N, 3, 3)             float32  after resize and crop
extrinsics             (B, R, N, 4, 4)             float32  camera -> that frame's flat ego frame
future_egomotion       (B, S, 4, 4)                float32  frame t -> frame t+1; identity after scene end
segmentation           (B, S, X, Y)                int64    vehicle mask {0, 1}
pedestrian             (B, S, X, Y)                int64    pedestrian mask {0, 1}
instance               (B, S, X, Y)                int64    vehicle instance ids, 0 = background, stable in
                                                            the window
centerness             (B, S, 1, X, Y)             float32  Gaussian around each instance centre, in [0, 1]
offset                 (B, S, 2, X, Y)             float32  (dx, dy) cells to the instance centre;
                                                            instance.ignore_index where undefined
flow                   (B, S, 2, X, Y)             float32  (dx, dy) cells from the centre at t to the same
                                                            instance's centre at t+1; ignore where undefined
hdmap                  (B, L, X, Y)                int64    present frame map layers {0, 1}
gt_trajectory          (B, T, 3)                   float32  future (x, y, yaw), present ego frame
gt_trajectory_mask     (B, T)                      bool     valid future points (scene may end)
command                (B,)                        int64    LEFT 0, FORWARD 1, RIGHT 2
speed                  (B,)                        float32  m/s at the present sample
curvature              (B,)                        float32  1/m at the present sample (left positive)
depth                  (B, R, N, H_e, W_e)         int64    depth bin index; depth.ignore_index = no depth
sample_token           list[str] of B                       present sample
scene                  list[str] of B                       scene name
=====================  ==========================  =======  ===============================================
"""
