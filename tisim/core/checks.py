"""Input checks shared by the public functions: clear errors, never silent NaNs."""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

_SUFFIX = "sampled on x_j = j/(N-1), j = 0..N-1"


def as_real_array(value, name: str, dtype) -> np.ndarray:
    """``value`` as a C-contiguous array of ``dtype``; refuses non-real or non-finite data."""
    if type(value) is np.ndarray and value.dtype == dtype and value.flags.c_contiguous:
        # fast path (the common case): a sum is NaN/inf iff an entry is (or it overflows)
        if math.isfinite(value.sum()):
            return value
    array = np.asarray(value)
    if array.dtype == object or not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"{name} must be a real (float or integer) array, got dtype {array.dtype}")
    if np.issubdtype(array.dtype, np.bool_):
        raise InputError(f"{name} must be a real (float or integer) array, got dtype bool")
    array = np.asarray(array, dtype=dtype, order="C")  # (ascontiguousarray would make 0-d arrays 1-d)
    if not np.isfinite(array).all():
        bad = np.argwhere(~np.isfinite(array))[0]
        raise InputError(f"{name} must be finite; found {array[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    if not np.isfinite(array.sum()):
        raise InputError(f"{name} is too large: its entries overflow when summed (max |value| {np.abs(array).max():.3g})")
    return array


def as_profile_batch(value, name: str, dtype, nx: int | None = None) -> tuple[np.ndarray, bool]:
    """A function on the grid, shape (N,) or (B, N), as (B, N) plus whether it was batched."""
    array = as_real_array(value, name, dtype)
    if array.ndim == 1:
        batched = False
        array = array[None, :]
    elif array.ndim == 2:
        batched = True
    else:
        raise InputError(f"{name} must have shape (N,) or (B, N) ({_SUFFIX}), got shape {array.shape}")
    if array.shape[0] < 1:
        raise InputError(f"{name} has an empty batch axis: shape {array.shape}")
    n = array.shape[1]
    if n < 3:
        raise InputError(f"{name} needs N >= 3 grid points ({_SUFFIX}), got N = {n}")
    if nx is not None and n != nx:
        raise InputError(f"{name} has N = {n} grid points, expected N = {nx}")
    return array, batched


def as_kernel_batch(value, name: str, dtype, nx: int | None = None) -> tuple[np.ndarray, bool]:
    """A kernel, shape (N, N) or (B, N, N), as (B, N, N) plus whether it was batched."""
    array = as_real_array(value, name, dtype)
    if array.ndim == 2:
        batched, array = False, array[None]
    elif array.ndim == 3:
        batched = True
    else:
        raise InputError(f"{name} must have shape (N, N) or (B, N, N), got shape {array.shape}")
    if array.shape[1] != array.shape[2] or array.shape[1] < 3:
        raise InputError(f"{name} must be square with N >= 3 on its last two axes, got shape {array.shape}")
    if nx is not None and array.shape[1] != nx:
        raise InputError(f"{name} has N = {array.shape[1]} grid points, expected N = {nx}")
    return array, batched


def choose(value: str, options: dict, what: str):
    """Look ``value`` up in ``options`` or raise a ValueError that lists them."""
    try:
        return options[value]
    except (KeyError, TypeError):
        raise InputError(f"unknown {what} {value!r}; expected one of {sorted(options)}") from None
