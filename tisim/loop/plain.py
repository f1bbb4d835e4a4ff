"""The loop's work on the state arrays themselves, plant by plant, outside the lanes: the
environment's outputs at the end of a launch (see :func:`tisim.loop.step.advance_group`), the same
for every plant class.
"""

import taichi as ti

__all__ = ["env_outputs", "env_settings", "reward_value", "direct_effort", "diverged", "REWARD_FORMS"]


@ti.func
def diverged(peak, size, bound):
    """The one stop test (in the lanes and on the direct path, for every plant class): a state that is
    not finite (its sum |u| is NaN, which fails ==, or past 1e300) or whose max |u| is beyond ``bound``."""
    return not (size == size and size < 1e300) or peak > bound

#: What :func:`env_outputs` writes into ``env.reward`` (``env.env_params[3]``; absent: 0): the
#: quadratic reward, or the Euclidean norm sqrt(sum_j u_j^2) (the host finishes a reward from it).
REWARD_FORMS = ("quadratic", "norm")


@ti.func
def _clipped(value, bound):
    """value within +-bound, NaN as the bound (a stopped plant's figures)."""
    return ti.select(value != value, bound, ti.min(ti.max(value, -bound), bound))


@ti.func
def env_settings(env: ti.template()):
    """The outputs' settings from ``env.env_params`` (control_cost, dt_control, bound[, form[, full]]):
    (cost, dt_control, bound, form, full), form and full 0 where absent."""
    form, full = 0, 0
    if env.env_params.shape[0] > 3:
        form = ti.cast(env.env_params[3], ti.i32)
    if env.env_params.shape[0] > 4:
        full = ti.cast(env.env_params[4], ti.i32)
    return env.env_params[0], env.env_params[1], env.env_params[2], form, full


@ti.func
def reward_value(energy, boundary, dx, cost, dt_control, form):
    """What ``env.reward`` holds (:data:`REWARD_FORMS`) from sum_j u_j^2 and U = u_{N-1}, per plant or per
    lane: -(energy dx + cost U^2) dt_control, or (form 1) sqrt(energy)."""
    value = -(energy * dx + cost * boundary * boundary) * dt_control
    if form == 1:
        value = ti.sqrt(energy)
    return value


@ti.func
def env_outputs(b, n, dx, state: ti.template(), env: ti.template()):
    """The environment's outputs of plant b at the end of a launch: the observation (float32, u at
    the nodes ``env.sensors``, into the flat ``env.obs``), the reward (:func:`reward_value`, the settings
    :func:`env_settings`) and the stopped flag; a stopped plant's u is clipped to +-bound
    first (NaN counts as the bound), so its terminal figures stay finite.  ``full`` = 1: the sensors
    are every node in order, observed in the same pass as the sum (four partial sums: no chain of
    dependent additions)."""
    cost, dt_control, bound, form, full = env_settings(env)
    stopped = state.stopped[b] != 0
    row = b * env.sensors.shape[0]  # obs is flat: (B, S) row by row
    e0, e1, e2, e3 = 0.0, 0.0, 0.0, 0.0
    quads = n // 4
    for q in range(quads):
        j = 4 * q
        v0, v1, v2, v3 = state.u[b, j], state.u[b, j + 1], state.u[b, j + 2], state.u[b, j + 3]
        if stopped:
            v0, v1, v2, v3 = _clipped(v0, bound), _clipped(v1, bound), _clipped(v2, bound), _clipped(v3, bound)
        e0 += v0 * v0
        e1 += v1 * v1
        e2 += v2 * v2
        e3 += v3 * v3
        if full != 0:
            env.obs[row + j] = ti.cast(v0, ti.f32)
            env.obs[row + j + 1] = ti.cast(v1, ti.f32)
            env.obs[row + j + 2] = ti.cast(v2, ti.f32)
            env.obs[row + j + 3] = ti.cast(v3, ti.f32)
    for j in range(4 * quads, n):
        value = state.u[b, j]
        if stopped:
            value = _clipped(value, bound)
        e0 += value * value
        if full != 0:
            env.obs[row + j] = ti.cast(value, ti.f32)
    energy = (e0 + e1) + (e2 + e3)
    boundary = state.u[b, n - 1]
    if stopped:
        boundary = _clipped(boundary, bound)
    env.reward[b] = reward_value(energy, boundary, dx, cost, dt_control, form)
    if full == 0:
        for s in range(env.sensors.shape[0]):
            value = state.u[b, env.sensors[s]]
            if stopped:
                value = _clipped(value, bound)
            env.obs[row + s] = ti.cast(value, ti.f32)
    env.done[b] = ti.cast(1 if stopped else 0, ti.u8)


@ti.func
def direct_effort(b, params, state: ti.template()):
    """sum |U| over the steps [n0, n1) of plant b stepped on its own state (U = its boundary input
    there), 0 for a plant stopped before them (read before the steps)."""
    effort = 0.0
    if state.stopped[b] == 0 and params.inputs != 0:
        effort = (params.n1 - params.n0) * ti.abs(state.inputs[b])
    return effort
