# Conditioning ablation: FoldingNet-style concatenation of a reduced
# codeword to every head layer instead of modulation (paper, ablation table).
# Everything else (including any train: section) as in paper.yaml.
base: paper.yaml
model:
  head: {conditioning: concat}
