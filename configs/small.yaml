# A FoldPath sized to train on 2 CPU cores: 2048 points, C=128, N=32 (the procedural expert
# gives at most 30 paths per part), L=4, H=256 (the paper's "small" head ablation), a 3-level
# PointNet++ whose features propagate back up one level to 256 tokens, as in the paper's z.
model:
  num_points: 2048
  num_queries: 32
  width: 128
  train_waypoints: 32
  test_waypoints: 384
  encoder:
    set_abstraction:
      - {num_centroids: 512, radius: 0.2, num_neighbours: 16, channels: [32, 64]}
      - {num_centroids: 256, radius: 0.3, num_neighbours: 16, channels: [64, 128]}
      - {num_centroids: 64, radius: 0.6, num_neighbours: 16, channels: [128, 256]}
    propagation:
      - [256, 128]
    norm: layer
  decoder:
    num_layers: 4
    num_heads: 4
    ffn_dim: 256
    dropout: 0.0
  head:
    kind: implicit
    hidden_dim: 256
    num_layers: 4
    activation: finer
    conditioning: modulation
    omega0: 30.0
# Training (foldpath_ros.train.config.TrainConfig; `foldpath train` options and --set override it).
# One model over all four categories on the streaming data (a fresh part every sample):
# Adam 3e-4 -> 1e-8 cosine over max_steps, uniform random s, T following the longest GT path
# (3 cm spacing) between 32 and 64, the paper's binary focal confidence target.
# Every sample is seen in its canonical yaw (foldpath_ros.data.canonical), so no rotation
# augmentation, and no mirroring: a mirrored raster runs right to left, which the expert never
# does, so the mirrored and plain targets of one geometry disagree and the network learns their
# average, a wiggle through the face's middle (issue 12: held-out position error 0.242 without
# mirroring vs 0.306 with it at step 384, cuboids, canonical pose, same run).
train:
  batch_size: 16
  epochs: 200
  max_steps: 12000
  lr: 3.0e-4
  lr_min: 1.0e-8
  grad_clip: 1.0
  s_sampling: uniform
  waypoint_spacing_m: 0.03
  t_min: 32
  t_max: 64
  match_waypoints: 16
  confidence_target: binary
  augment: {rotate_z: false, mirror_probability: 0.0, scale_range: [0.95, 1.05]}
  canonical_pose: true
  centre: surface
  categories: [cuboids, windows, shelves, containers]
  stream_epoch_size: 2048
  heldout_size: 64
  log_every: 10
  checkpoint_every: 250
  checkpoint_minutes: 10.0
  workers: 1
  seed: 0
