# The small model with ReLU (Linear, ReLU, LayerNorm) blocks.
# Everything else (including any train: section) as in small.yaml.
base: small.yaml
model:
  head: {activation: relu}
