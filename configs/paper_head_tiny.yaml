# Head-size ablation "Tiny": H=256, L=2 (paper, ablation table).
# Everything else (including any train: section) as in paper.yaml.
base: paper.yaml
model:
  head: {hidden_dim: 256, num_layers: 2}
