"""The transport plant class (placeholder while it is written)."""

from .plant_class import PlantClass

__all__ = ["Transport"]


class Transport(PlantClass):
    name = "transport"
    coefficient = "beta"
