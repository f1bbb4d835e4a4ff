"""The loop's work on the state arrays themselves, plant by plant, outside the lanes: the
environment's outputs at the end of a launch, and the open loop's short chunks (see
:func:`tisim.loop.step.advance_group`).
"""

import taichi as ti

from ..core.plant import ftcs_interior

__all__ = ["env_outputs", "advance_open_plant"]


@ti.func
def env_outputs(b, n, dx, u: ti.template(), status: ti.template(), obs: ti.template(), reward: ti.template(),
                done: ti.template(), sensors: ti.template(), env_params: ti.template()):
    """The environment's outputs of plant b at the end of a launch: the observation (float32, u at
    the nodes ``sensors``), the reward -(||u||^2 + control_cost U^2) dt_control (``env_params`` =
    control_cost, dt_control, bound) and the stopped flag; a stopped plant's u is clipped to
    +-bound first (NaN counts as the bound), so its terminal figures stay finite."""
    cost, dt_control, bound = env_params[0], env_params[1], env_params[2]
    stopped = status[2 * b] != 0
    energy = 0.0
    for j in range(n):
        value = u[b, j]
        if stopped:
            value = ti.select(value != value, bound, ti.min(ti.max(value, -bound), bound))
        energy += value * value
    boundary = u[b, n - 1]
    if stopped:
        boundary = ti.select(boundary != boundary, bound, ti.min(ti.max(boundary, -bound), bound))
    reward[b] = -(energy * dx + cost * boundary * boundary) * dt_control
    for s in range(sensors.shape[0]):
        value = u[b, sensors[s]]
        if stopped:
            value = ti.select(value != value, bound, ti.min(ti.max(value, -bound), bound))
        obs[b, s] = ti.cast(value, ti.f32)
    done[b] = ti.cast(1 if stopped else 0, ti.u8)


@ti.func
def advance_open_plant(b, n, dt, ratio, bound, n0, n1, u: ti.template(), lam: ti.template(), status: ti.template(),
                       inputs: ti.template(), with_inputs):
    """Plant b without a kernel and without logs (the environment's ``controller="none"``) through the
    steps [n0, n1) on its own state: the FTCS step (:func:`tisim.core.plant.ftcs_interior`, the
    arithmetic of :func:`control_law`'s), u_0 = 0, U = the boundary input, and the stop test.
    A few steps per launch are bound by memory: no copy into the lanes and back."""
    residual = 0.0
    if with_inputs:
        residual = inputs[b]
    for step in range(n0, n1):
        if status[2 * b] == 0:
            ftcs_interior(u, lam, b, n, ratio, dt)
            u[b, 0] = 0.0
            u[b, n - 1] = residual
            peak, size = 0.0, 0.0
            for j in range(n):
                peak = ti.max(peak, ti.abs(u[b, j]))
                size += ti.abs(u[b, j])
            if not (size == size and size < 1e300) or peak > bound:  # NaN fails ==
                status[2 * b] = 1
                status[2 * b + 1] = step + 1
