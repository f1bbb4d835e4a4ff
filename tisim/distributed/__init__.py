"""Running tisim's batches of plants on more than one machine (Ray); see :mod:`tisim.distributed.ray_backend`.

Importing this package does not import Ray: :func:`tisim.distributed.ray_backend.connect` does, when asked.
"""
