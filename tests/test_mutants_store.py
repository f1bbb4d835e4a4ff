"""Tests that kill survivors of `make mutate` (bench/mutation/REPORT.md) in the dataset store.

Each checks what the store's documentation promises, never a value copied from the code."""

import pytest

from tisim.data.store import DatasetError, KernelStore


def test_a_file_and_a_missing_path_are_refused_each_with_its_own_reason(tmp_path):
    """A store is a zarr directory: a regular file in its place is named a file; a path that does not
    exist is not a store (nothing there), never 'a file'."""
    file = tmp_path / "kernels.zarr"
    file.write_bytes(b"not a store")
    with pytest.raises(DatasetError, match="is a file, not a tisim dataset store"):
        KernelStore(file)
    missing = tmp_path / "absent.zarr"
    with pytest.raises(DatasetError, match="is not a tisim dataset store") as error:
        KernelStore(missing)
    assert "is a file" not in str(error.value)
    assert not missing.exists()  # reading creates nothing
