"""Training: Hungarian matching, set criterion, the training loop (torch, scipy)."""
