# The Path-wise baseline at the small model's size (32 fixed waypoints per query).
# Everything else (including any train: section) as in small.yaml.
base: small.yaml
model:
  head: {kind: pathwise, hidden_dim: 256, num_layers: 4, pathwise_waypoints: 32}
