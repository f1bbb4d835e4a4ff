"""Numerics: the Taichi backend, the grid, lambda families, the kernel sweep, the plant and the transforms.

Nothing here orchestrates a run or touches a file; everything above builds on it.
"""
