"""Plant classes: the axis of the closed loop along which the PDE changes.

A plant class brings its own parts; everything else (the group layout, the kernel sources, the run
state, logging, stop / diverged / kernel_failed isolation, the env outputs, the store, the operator
loader and trainer, recordings, Ray, the CLI) is written once.  A class is a :class:`PlantClass`:

* host parts (Python): its name, the name of its coefficient, its kernel's shape per plant, its
  kernel rules and quadratures, its solver (batched, in Taichi), its dt bound, its kernel error
  metric;
* step parts (:meth:`PlantClass.step`): a ``ti.data_oriented`` object whose ``ti.func`` methods the
  one step (:mod:`tisim.loop.step`) calls: ``kernel_pass``, ``update_law``, ``clear_adjoint``,
  ``advance`` (the interior and boundary step and the control law), ``measures`` (the logged
  norms and the Lyapunov functional), ``load_node`` / ``clear_node`` (its per-node set-up and
  its zero plant), ``advance_direct`` (the open loop on the state itself), the stored cells'
  iteration (``cells``, ``stored_rows``, ``row_cells``, ``cell_index``), and the lane component
  indices ``U``, ``ESTIMATE`` and ``TRUE``.

The classes (:data:`PLANTS`): ``reaction_diffusion`` (:mod:`tisim.loop.reaction_diffusion`, the
default) and ``transport`` (:mod:`tisim.loop.transport`).  Adding a class is its own module(s) and
one line in :data:`PLANTS` (docs/architecture.md lists the files).
"""

from __future__ import annotations

from ..errors import InputError
from .plant_class import PlantClass
from .reaction_diffusion import ReactionDiffusion
from .transport import Transport

__all__ = ["PlantClass", "PLANTS", "PLANT_NAMES", "DEFAULT_PLANT", "plant_class"]

#: The plant classes by name: one line per class.
PLANTS: dict[str, PlantClass] = {
    "reaction_diffusion": ReactionDiffusion(),
    "transport": Transport(),
}
PLANT_NAMES = tuple(PLANTS)
DEFAULT_PLANT = "reaction_diffusion"


def plant_class(name: str | PlantClass = DEFAULT_PLANT) -> PlantClass:
    """The plant class ``name`` (one of :data:`PLANT_NAMES`), or a one-line error naming the choices."""
    if isinstance(name, PlantClass):
        return name
    if not isinstance(name, str) or name not in PLANTS:
        raise InputError(f"unknown plant class (plant.pde) {name!r}; expected one of {list(PLANT_NAMES)}")
    return PLANTS[name]
