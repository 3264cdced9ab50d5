"""Evaluation metrics: AP_DTW, PCD, paint coverage (numpy)."""
