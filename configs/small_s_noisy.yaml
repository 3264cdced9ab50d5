# Sampling ablation: noisy s in training instead of uniform random (paper, ablation table).
# Everything else as in small.yaml.
base: small.yaml
train:
  s_sampling: noisy
