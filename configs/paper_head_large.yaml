# Head-size ablation "Large": H=512, L=6 (paper, ablation table).
# Everything else (including any train: section) as in paper.yaml.
base: paper.yaml
model:
  head: {hidden_dim: 512, num_layers: 6}
