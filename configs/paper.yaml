# FoldPath as published (Rabino, Tiboni, Tommasi 2025): C=384, N=40, L=4, H=512, 5120 points,
# T=64 in training and 384 at test, Finer activations, modulation conditioning.
# Radii are in normalised units (metres / dataset scale factor: a part spans about [-1, 1]).
# The encoder is a 4-level PointNet++; feature propagation runs back up two levels only, so the
# visual features z have 256 tokens (the paper drops the last FP layers).
model:
  num_points: 5120
  num_queries: 40
  width: 384
  train_waypoints: 64
  test_waypoints: 384
  encoder:
    set_abstraction:
      - {num_centroids: 1024, radius: 0.1, num_neighbours: 32, channels: [64, 64, 128]}
      - {num_centroids: 256, radius: 0.2, num_neighbours: 32, channels: [128, 128, 256]}
      - {num_centroids: 64, radius: 0.4, num_neighbours: 32, channels: [256, 256, 512]}
      - {num_centroids: 16, radius: 0.8, num_neighbours: 16, channels: [512, 512, 1024]}
    propagation:
      - [512, 512]
      - [384, 384]
    norm: layer
  decoder:
    num_layers: 4
    num_heads: 4
    ffn_dim: 1024
    dropout: 0.0
  head:
    kind: implicit
    hidden_dim: 512
    num_layers: 4
    activation: finer
    conditioning: modulation
    omega0: 30.0
