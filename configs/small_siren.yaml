# The small model with Siren activations.
# Everything else (including any train: section) as in small.yaml.
base: small.yaml
model:
  head: {activation: siren}
