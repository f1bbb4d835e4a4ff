"""``TransportVectorEnv``: the transport plant class's preset of :class:`tisim.env.PDEVectorEnv`,
PDEControlGym's ``TransportPDE1D`` (``tisim/Transport-v0``).

    u_t = u_x + beta(x) u(0, t),   x in [0, 1],   u(1, t) = U(t)

The preset (:data:`GYM_SCENARIO` and :attr:`TransportVectorEnv.PRESET`), as PDEControlGym's
examples/transportPDE set it up: T = 5, dt = 1e-4, dx = 1e-2 (N = 101), one control every 0.1
time units (``frame_skip`` 1000: 50 env steps an episode), Dirichlet control at x = 1, the full
state observed, u(x, 0) = c with c uniform in [1, 10] drawn per episode from the slot's own stream
(:mod:`tisim.env.episodes`), beta = 5 cos(7.35 arccos x), actions clipped to +-20, the plant
stepped by explicit Euler and first-order upwind (docs/math.md, section 8), states above ||u|| =
1e10 ended (``output.divergence_bound`` = 1e10: their ``max_state_value``), and their reward
TunedReward1D (:class:`tisim.env.rewards.TunedReward1D`, truncate_penalty -1e3, terminate_reward
300; its formula and how it maps onto terminated / truncated are in :mod:`tisim.env.rewards`).

The backstepping baseline is ``controller=``: ``"exact"`` (the kernel of the true beta, first-order
rule and quadrature, as the public codes), ``"adaptive_fd"`` or ``"adaptive_neural"`` (the scenario's
adaptation: gain, beta_hat0, projection bound), the action added to the controller's U at every
plant step (a residual policy); ``"none"`` (the default) is PDEControlGym's open boundary, U = action.

Differences from PDEControlGym kept on purpose: N = 101 nodes on [0, 1] (theirs has
``int(round(X / dx))`` = 100 nodes with dx = 0.01 in the stencil and beta on ``linspace(0, 1,
100)``), the run's precision (theirs stores float32), and the divergence test also inside the
step (a plant whose max |u| passes the bound stops there).
"""

from __future__ import annotations

import copy

from ..loop.scenario import BUILTIN
from .vector import PDEVectorEnv

__all__ = ["TransportVectorEnv", "GYM_SCENARIO"]

#: The built-in ``transport-gym`` scenario with PDEControlGym's max_state_value as the divergence bound.
GYM_SCENARIO = {**copy.deepcopy(BUILTIN["transport-gym"]), "output": {"divergence_bound": 1e10}}


class TransportVectorEnv(PDEVectorEnv):
    """Transport plants (``tisim/Transport-v0``), PDEControlGym's TransportPDE1D preset (the module doc).

    Good values: ``TransportVectorEnv(1024)`` (the gym's settings), ``TransportVectorEnv(1024,
    controller="exact")`` (the backstepping baseline under a residual action).
    """

    PLANT = "transport"
    PRESET = {"scenario": GYM_SCENARIO, "frame_skip": 1000, "action_bounds": (-20.0, 20.0), "reward": "tuned",
              "u0_range": (1.0, 10.0)}
