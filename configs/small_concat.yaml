# The small model with FoldingNet-style concatenation conditioning.
# Everything else (including any train: section) as in small.yaml.
base: small.yaml
model:
  head: {conditioning: concat}
