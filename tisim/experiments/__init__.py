"""End-to-end experiments: the seed experiment, the plant sweep, and the kernel timing table."""
