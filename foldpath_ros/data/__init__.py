"""Data: PaintNet on-disk format, procedural parts, expert paths, normalisation, sampling."""
