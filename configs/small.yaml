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
