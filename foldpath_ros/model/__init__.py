"""The FoldPath network: PointNet++ encoder, transformer decoder, implicit path head (torch)."""
