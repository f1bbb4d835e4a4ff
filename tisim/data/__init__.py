"""Datasets of (lambda_hat, kernel) pairs: the zarr store, its torch Dataset, and generation."""
