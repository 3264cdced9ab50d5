# `small` with a wider transformer: C = 256 (decoder, tokens, prototypes, confidence head) and
# decoder FFN 512; small's encoder levels and its path head (H = 256) stay. Issue 12, thirteenth
# session: on shelves batches (T = 64, N = 32, batch 16, 1 thread) a training step took 2.79 s
# with small, 3.22 s with this, 5.78 s with small's head at H = 512 and 6.39 s with `medium`:
# the head is where small's time goes, while the paper's head ablation moves shelves by 0.4 AP
# between H = 256 and 512 (83.9 / 84.3). Made from a trained small by `foldpath widen` (same
# function, twice the channels), so a round starts where small stands.
base: small.yaml
model:
  width: 256
  decoder:
    ffn_dim: 512
