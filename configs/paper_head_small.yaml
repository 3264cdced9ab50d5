# Head-size ablation "Small": H=256, L=4 (paper, ablation table).
# Everything else (including any train: section) as in paper.yaml.
base: paper.yaml
model:
  head: {hidden_dim: 256, num_layers: 4}
