"""Viewing: Rerun recordings (the only subpackage that imports rerun)."""
