"""The loop's work on the state arrays themselves, plant by plant, outside the lanes: the
environment's outputs at the end of a launch (see :func:`tisim.loop.step.advance_group`), the same
for every plant class.
"""

import taichi as ti

__all__ = ["env_outputs"]


@ti.func
def env_outputs(b, n, dx, state: ti.template(), env: ti.template()):
    """The environment's outputs of plant b at the end of a launch: the observation (float32, u at
    the nodes ``env.sensors``), the reward -(||u||^2 + control_cost U^2) dt_control (``env.env_params`` =
    control_cost, dt_control, bound) and the stopped flag; a stopped plant's u is clipped to
    +-bound first (NaN counts as the bound), so its terminal figures stay finite."""
    cost, dt_control, bound = env.env_params[0], env.env_params[1], env.env_params[2]
    stopped = state.stopped[b] != 0
    energy = 0.0
    for j in range(n):
        value = state.u[b, j]
        if stopped:
            value = ti.select(value != value, bound, ti.min(ti.max(value, -bound), bound))
        energy += value * value
    boundary = state.u[b, n - 1]
    if stopped:
        boundary = ti.select(boundary != boundary, bound, ti.min(ti.max(boundary, -bound), bound))
    env.reward[b] = -(energy * dx + cost * boundary * boundary) * dt_control
    for s in range(env.sensors.shape[0]):
        value = state.u[b, env.sensors[s]]
        if stopped:
            value = ti.select(value != value, bound, ti.min(ti.max(value, -bound), bound))
        env.obs[b, s] = ti.cast(value, ti.f32)
    env.done[b] = ti.cast(1 if stopped else 0, ti.u8)
