# The small model with 48 learned queries instead of 32 (issue 12, ninth session): shelves have
# up to 29 expert strokes, and with 32 queries their mean best F fell from 0.88 at 14 strokes
# to 0.71 at 29. Fine-tuned from a 32-query model with `--init` (the trained queries are kept,
# the 16 added start as noisy copies). Everything else as in small.yaml.
base: small.yaml
model:
  num_queries: 48
