# FoldPath (Siren) (paper, Table 1).
# Everything else (including any train: section) as in paper.yaml.
base: paper.yaml
model:
  head: {activation: siren}
