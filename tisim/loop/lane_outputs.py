"""The environment's outputs from the lanes, where a resident run's state stays between launches
(:func:`lane_outputs`, called by :func:`tisim.loop.step.advance_lanes` with ``keep``): the arithmetic
of :func:`tisim.loop.plain.env_outputs`, which writes them from the state arrays, lane by lane.
"""

import taichi as ti

from .layout import node, plant_of
from .plain import env_settings, reward_value

__all__ = ["lane_outputs"]


@ti.func
def lane_outputs(parts: ti.template(), at, n, dx, arrays: ti.template(), batch):
    """The environment's outputs of the group's plants from the lanes, where the state stays (``keep``):
    the arithmetic of :func:`tisim.loop.plain.env_outputs` (the four partial sums in their order, the
    reward's form, the observed nodes), lane by lane, so the same bits.  Written for every plant of the
    group; a stopped plant's are written again from its stored (clipped) state by ``env_outputs``."""
    if plant_of(parts.layout, at, parts.layout.lanes - 1) < batch:
        _lane_outputs(parts, at, n, dx, arrays, batch, False)
    else:  # the last group, partly empty
        _lane_outputs(parts, at, n, dx, arrays, batch, True)


@ti.func
def _lane_outputs(parts: ti.template(), at, n, dx, arrays: ti.template(), batch, partial: ti.template()):
    layout, plant, env = ti.static((parts.layout, parts.plant, arrays.env))
    L = ti.static(layout.field)
    cost, dt_control, _, form, full = env_settings(env)
    width = env.sensors.shape[0]
    rows = ti.Vector([plant_of(layout, at, k) * width for k in ti.static(range(layout.lanes))])  # obs is flat
    e0, e1, e2, e3 = layout.vec(0.0), layout.vec(0.0), layout.vec(0.0), layout.vec(0.0)
    quads = n // 4
    for q in range(quads):
        j = 4 * q
        v0, v1 = L[node(layout, at, j), plant.U], L[node(layout, at, j + 1), plant.U]
        v2, v3 = L[node(layout, at, j + 2), plant.U], L[node(layout, at, j + 3), plant.U]
        e0 += v0 * v0
        e1 += v1 * v1
        e2 += v2 * v2
        e3 += v3 * v3
        if full != 0:
            _observe(layout, env, at, rows, batch, partial, j, v0)
            _observe(layout, env, at, rows, batch, partial, j + 1, v1)
            _observe(layout, env, at, rows, batch, partial, j + 2, v2)
            _observe(layout, env, at, rows, batch, partial, j + 3, v3)
    for j in range(4 * quads, n):
        value = L[node(layout, at, j), plant.U]
        e0 += value * value
        if full != 0:
            _observe(layout, env, at, rows, batch, partial, j, value)
    energy = (e0 + e1) + (e2 + e3)
    boundary = L[node(layout, at, n - 1), plant.U]
    reward = reward_value(energy, boundary, dx, cost, dt_control, form)
    for k in ti.static(range(layout.lanes)):
        b = plant_of(layout, at, k)
        if not ti.static(partial) or b < batch:
            env.reward[b] = reward[k]
            env.done[b] = ti.cast(0, ti.u8)
    if full == 0:
        for s in range(env.sensors.shape[0]):
            _observe(layout, env, at, rows, batch, partial, s, L[node(layout, at, env.sensors[s]), plant.U])


@ti.func
def _observe(layout: ti.template(), env: ti.template(), at, rows, batch, partial: ti.template(), column, value):
    """The lanes' values ``value`` into column ``column`` of their plants' observations (``rows``: where
    each plant's starts in the flat array; ``partial``: the group is partly empty)."""
    for k in ti.static(range(layout.lanes)):
        if not ti.static(partial) or plant_of(layout, at, k) < batch:
            env.obs[rows[k] + column] = ti.cast(value[k], ti.f32)
