# The paper's Path-wise baseline: each query regresses 64 fixed waypoints directly
# (same encoder, decoder and confidence head), interpolated at s.
# Everything else (including any train: section) as in paper.yaml.
base: paper.yaml
model:
  head: {kind: pathwise, hidden_dim: 512, num_layers: 4, pathwise_waypoints: 64}
