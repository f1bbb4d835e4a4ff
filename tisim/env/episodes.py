"""Which plant each episode of each environment slot gets: one seeded stream per (slot, episode).

Episode ``e`` of slot ``b`` under seed ``s`` draws its true coefficient (lambda, or beta for
transport) and then, where the env draws it (``u0_range``), its initial level c (u(x, 0) = c,
uniform in the range) from
``numpy.random.default_rng([s, b])`` when ``e = 0`` (the same stream as plant ``b`` of
``tisim.simulate``, :func:`tisim.loop.simulate.build_plants`, so a first episode *is* that
plant) and from ``default_rng([s, b, e])`` for ``e >= 1``.  Nothing depends on the batch size or
on the other slots: a seed gives slot ``b`` the same episodes in any batch with more than ``b``
slots.
"""

from __future__ import annotations

import numpy as np

from ..loop.simulate import draw_plant

__all__ = ["episode_stream", "draw_lambda", "episode_lambdas", "episode_draws"]


def episode_stream(seed: int, slot: int, episode: int) -> np.random.Generator:
    """The generator of episode ``episode`` of slot ``slot`` under ``seed`` (the scheme above)."""
    entropy = [int(seed), int(slot)] + ([int(episode)] if episode else [])
    return np.random.default_rng(entropy)


def draw_lambda(config: dict, rng: np.random.Generator) -> np.ndarray:
    """One plant's true coefficient (N,) drawn from ``rng``: :func:`tisim.loop.simulate.draw_plant`
    (the one plant-drawing function, so a first episode *is* simulate's plant)."""
    return draw_plant(config, rng)[0]


def episode_lambdas(config: dict, seeds: np.ndarray, slots: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """True lambda (len(slots), N) of episode ``episodes[i]`` of slot ``slots[i]`` under ``seeds[i]``."""
    return np.stack([draw_lambda(config, episode_stream(s, b, e)) for s, b, e in zip(seeds, slots, episodes,
                                                                                     strict=True)])


def episode_draws(config: dict, seeds, slots, episodes, u0_range=None) -> tuple[np.ndarray, np.ndarray | None]:
    """True coefficients (len(slots), N) of episode ``episodes[i]`` of slot ``slots[i]`` under ``seeds[i]``
    and, with ``u0_range`` = (low, high), each episode's initial level c ~ U(low, high), drawn from the
    same stream after the coefficient (so the coefficients are :func:`episode_lambdas`' either way)."""
    lams, levels = [], []
    for s, b, e in zip(seeds, slots, episodes, strict=True):
        rng = episode_stream(s, b, e)
        lams.append(draw_lambda(config, rng))
        if u0_range is not None:
            levels.append(rng.uniform(u0_range[0], u0_range[1]))
    return np.stack(lams), (np.asarray(levels, dtype=np.float64) if u0_range is not None else None)
