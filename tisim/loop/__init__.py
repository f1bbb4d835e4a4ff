"""The adaptive closed loop: its Taichi kernels, the ``ClosedLoop`` class, scenarios and ``simulate``."""
