"""The closed loop's one step, written once for every plant class, on groups of plants in vector lanes.

One step n -> n+1 of a group (:func:`advance_lanes`), whatever the plant class:

1. the kernel pass: k_hat of the estimate^n, with the transforms the update law needs (w_hat, the
   adjoint), as the kernel source's in-step behaviour says (:mod:`tisim.loop.passes`: sweep it,
   sweep and store it, read it, perturb it, or none);
2. a log entry where one is due (the class's measures, :data:`SCALARS`);
3. the class's update law with projection (``plant.update_law``), where the source adapts;
4. the class's plant step and control law (``plant.advance``): the interior of u^{n+1} and U at
   x = 1 (plus each plant's boundary input ``residual`` when the ``inputs`` flag is set);
5. each plant's stop test (a non-finite or too large state), lane by lane.

What differs between classes comes in as the template object ``plant`` (a class's step parts,
:class:`tisim.loop.plants.PlantClass`), what differs between kernel sources as ``source`` (its
in-step behaviour, :mod:`tisim.loop.passes`); Taichi inlines both at compile time, so the
indirection costs nothing at run time.  The reaction-diffusion class's step is documented in
:mod:`tisim.loop.reaction_diffusion`, the transport class's in :mod:`tisim.loop.transport`.

Layout (:mod:`tisim.loop.layout`): a thread owns a group of plants side by side in ``ti.Vector``
lanes; Taichi's vector operations are elementwise (fast_math off), so a plant gives the same bits
alone or in any group, at any lane count.  Plants that are not there (padding) and plants that stop
ride along as zero lanes.

The arrays come in as named tuples (:class:`StateArrays`, :class:`LogArrays`, :class:`StoredArrays`,
:class:`EnvArrays`), the scalars as one named struct (:data:`PARAMETER_FIELDS`, :func:`read_params`).
"""

from typing import NamedTuple

import taichi as ti

from .lane_outputs import lane_outputs
from .layout import GroupLayout, cell, group_at, node, plant_of
from .plain import direct_effort, diverged, env_outputs

__all__ = ["SCALARS", "PARAMETER_FIELDS", "FLOAT_FIELDS", "INT_FIELDS", "StateArrays", "LogArrays", "StoredArrays",
           "EnvArrays", "ChunkArrays", "Parts", "GroupLayout", "advance_group", "step_params", "DIRECT_STEPS_BELOW"]

#: Logged scalar series, in column order; the log functions write each by its index here.
SCALARS = ("U", "u_l2", "u_max", "lambda_err_l2", "w_hat_l2", "lyapunov")
_NS = len(SCALARS)
_COL = {name: SCALARS.index(name) for name in SCALARS}

#: The step's scalars, by name: the real ones, then the integer ones (the host's
#: :class:`tisim.loop.state.StepParameters` packs them in this order, :func:`read_params` reads them).
#: ``estimate_bound``: the projection bound; ``adapt`` / ``control``: the update law and the control
#: law run; ``logging = 0``: nothing is logged (persistent stepping); ``inputs = 1``: inputs[b] is added to U;
#: ``groups``: the lane groups of the batch, set by the host at each launch
#: (:func:`tisim.loop.group.group_count`, the one place it is computed); ``resident = 1``: the lanes hold
#: the running plants' state from the last launch of the same run (only those flagged in ``reload`` are
#: loaded); ``keep = 1``: the state stays in the lanes after the chunk, not stored back (the environment's
#: outputs come from the lanes).  Both are set by the host for a resident run
#: (:class:`tisim.loop.group.ChunkKernel`, ``owner``), 0 for every other launch.
FLOAT_FIELDS = ("dt", "gain", "estimate_bound", "divergence_bound")
INT_FIELDS = ("n0", "n1", "log_every", "update_every", "final", "adapt", "control", "field_plants", "logging",
              "inputs", "groups", "resident", "keep")
PARAMETER_FIELDS = FLOAT_FIELDS + INT_FIELDS

#: Without a kernel, chunks shorter than this run on the state itself, not in the lanes (measured at
#: B = 4096, N = 101: one step in the lanes costs about 3x the plant-by-plant step in copies; from
#: about 8 steps on, the vector FTCS step wins).  Not for a resident run (``resident``, ``keep``): its
#: state is in the lanes already, so every chunk runs there.
DIRECT_STEPS_BELOW = 8


class StateArrays(NamedTuple):
    """The run's state (B, N) and per-plant status: u, the true coefficient, the estimate, the stop
    flag and step (B,) int32, the boundary input (B,), and ``reload`` (B,) int32: 1 where the host
    wrote a plant's state arrays (a reset) since the lanes took it (read with ``resident``; cleared by
    the load)."""

    u: object
    coefficient: object
    estimate: object
    stopped: object
    stopped_at: object
    inputs: object
    reload: object


class LogArrays(NamedTuple):
    """The flat logs: the :data:`SCALARS` per entry and plant, u and the estimate per entry and field plant."""

    scalars: object
    u: object
    estimate: object


class StoredArrays(NamedTuple):
    """A storing source's arrays: its kernels (B, cells); a perturbed source's phi (B, cells) and
    (eps, relative) per plant (B, 2) (None otherwise)."""

    kernels: object
    phi: object = None
    perturb: object = None


class ChunkArrays(NamedTuple):
    """Every array of a launch: :class:`StateArrays`, :class:`LogArrays`, :class:`StoredArrays` (None
    for a source that stores nothing) and :class:`EnvArrays` (None outside the environment)."""

    state: object
    logs: object
    stored: object = None
    env: object = None


class Parts:
    """The compile-time parts of a chunk kernel, one template object: the lane layout, the plant class's
    step parts and the kernel source's in-step behaviour."""

    def __init__(self, layout: GroupLayout, plant, source) -> None:
        self.layout, self.plant, self.source = layout, plant, source


class EnvArrays(NamedTuple):
    """The environment's outputs: obs (B, S) float32, flat (B * S,) (an address per plant, not per value),
    reward (B,), done (B,) uint8, the sensor nodes (S,) int32, (control_cost, dt_control, bound[, form])
    and effort (B,): sum |U| over the launch's steps (meaningful for the plants that ran to its end)."""

    obs: object
    reward: object
    done: object
    sensors: object
    env_params: object
    effort: object


_PARAMS: dict = {}


def step_params():
    """The struct type of the step's scalars, its real fields in the backend's precision (made when a
    kernel compiles: ``float`` in a struct type is fixed when the type is made, not when it is used)."""
    real = ti.lang.impl.get_runtime().default_fp
    if real not in _PARAMS:
        _PARAMS[real] = ti.types.struct(**{name: real for name in FLOAT_FIELDS}, **{name: ti.i32 for name in INT_FIELDS})
    return _PARAMS[real]


@ti.func
def read_params(kind: ti.template(), floats: ti.template(), ints: ti.template()):
    """The step's scalars from the host's two arrays, as one struct (of type ``kind``, :func:`step_params`)
    with named fields."""
    return kind(dt=floats[0], gain=floats[1], estimate_bound=floats[2], divergence_bound=floats[3], n0=ints[0],
                n1=ints[1], log_every=ints[2], update_every=ints[3], final=ints[4], adapt=ints[5], control=ints[6],
                field_plants=ints[7], logging=ints[8], inputs=ints[9], groups=ints[10], resident=ints[11],
                keep=ints[12])


@ti.func
def log_state(parts: ti.template(), at, entry, n, dx, params, arrays: ti.template(), batch):
    """Log entry ``entry`` of the group's running plants: the :data:`SCALARS` columns (the class's
    measures, ``plant.measures``), and their fields for the field plants."""
    layout, plant, state, logs = ti.static((parts.layout, parts.plant, arrays.state, arrays.logs))
    L = ti.static(layout.field)
    u2, umax, e2, w2, lyapunov = plant.measures(layout, at, n, dx, params.gain, ti.static(parts.source.kernel))
    boundary = L[node(layout, at, n - 1), plant.U]
    fields = 0
    for k in ti.static(range(layout.lanes)):
        b = plant_of(layout, at, k)
        if b < batch:
            if state.stopped[b] == 0:
                s = (entry * batch + b) * _NS
                logs.scalars[s + _COL["U"]] = boundary[k]
                logs.scalars[s + _COL["u_l2"]] = ti.sqrt(u2[k])
                logs.scalars[s + _COL["u_max"]] = umax[k]
                logs.scalars[s + _COL["lambda_err_l2"]] = ti.sqrt(e2[k])
                logs.scalars[s + _COL["w_hat_l2"]] = ti.sqrt(w2[k])
                logs.scalars[s + _COL["lyapunov"]] = lyapunov[k]
                if b < params.field_plants:
                    fields += 1
    if fields > 0:
        for j in range(n):
            u, estimate = L[node(layout, at, j), plant.U], L[node(layout, at, j), plant.ESTIMATE]
            for k in ti.static(range(layout.lanes)):
                b = plant_of(layout, at, k)
                if b < params.field_plants:
                    if state.stopped[b] == 0:
                        o = (entry * params.field_plants + b) * n
                        logs.u[o + j] = u[k]
                        logs.estimate[o + j] = estimate[k]


@ti.func
def load_group(parts: ti.template(), at, n, dx, params, arrays: ti.template(), batch, logging):
    """The group's running plants into the lanes (absent and stopped ones as zeros), with the class's
    per-node set-up (``plant.load_node``) and (storing sources) their stored kernels (and a perturbed
    loop's phi); returns how many run.  Without a kernel only u and the coefficient are loaded (and the
    estimate for the logs): a launch of a few steps is bound by these copies; a source whose passes need
    only the gains (``gains_alone``), in a launch without logs or update law, loads only the stored
    kernel's last row.  ``params.resident`` (a run that neither adapts nor rewrites its kernel): the
    lanes hold the state (and stored kernels) already, and only the plants flagged in ``reload`` are
    loaded (a stopped plant's lanes were zeroed when it stopped)."""
    layout, plant, source, state, stored = ti.static((parts.layout, parts.plant, parts.source, arrays.state,
                                                     arrays.stored))
    L = ti.static(layout.field)
    resident = params.resident != 0
    alive, fresh = 0, 0
    taken = ti.Vector([0] * layout.lanes)  # 1: lane k is loaded from the arrays
    for k in ti.static(range(layout.lanes)):
        b = plant_of(layout, at, k)
        if b < batch:
            if state.stopped[b] == 0:
                alive += 1
                if not resident or state.reload[b] != 0:
                    taken[k] = 1
            if state.reload[b] != 0:
                fresh += 1
    estimated = ti.static(source.kernel) or logging
    if not resident or fresh > 0:
        for j in range(n):
            vu, vcoefficient, vestimate = layout.vec(0.0), layout.vec(0.0), layout.vec(0.0)
            if resident:
                vu, vcoefficient = L[node(layout, at, j), plant.U], L[node(layout, at, j), plant.TRUE]
                if estimated:
                    vestimate = L[node(layout, at, j), plant.ESTIMATE]
            for k in ti.static(range(layout.lanes)):
                if taken[k] != 0:
                    b = plant_of(layout, at, k)
                    vu[k] = state.u[b, j]
                    vcoefficient[k] = state.coefficient[b, j]
                    if estimated:
                        vestimate[k] = state.estimate[b, j]
            L[node(layout, at, j), plant.U] = vu
            L[node(layout, at, j), plant.TRUE] = vcoefficient
            if estimated:
                L[node(layout, at, j), plant.ESTIMATE] = vestimate
            if ti.static(source.kernel):  # no kernel pass: nothing to set up
                plant.load_node(layout, at, j, dx, vestimate)
    if fresh > 0:
        for k in ti.static(range(layout.lanes)):
            b = plant_of(layout, at, k)
            if b < batch:
                state.reload[b] = 0
    if ti.static(source.stores > 0):
        cells = plant.cells(n)
        first = 0  # the first stored row loaded
        if ti.static(source.gains_alone):
            if not logging and params.adapt == 0:  # every pass of the launch reads the last row alone
                first = plant.stored_rows(n) - 1
        if not resident or fresh > 0:
            for i in range(first, plant.stored_rows(n)):
                for j in range(plant.row_cells(i, n)):
                    c = plant.cell_index(i, j, n)
                    vk, vphi = layout.vec(0.0), layout.vec(0.0)
                    if resident:
                        vk = layout.kernels[cell(layout, at, cells, c), 0]
                        if ti.static(source.stores == 2):
                            vphi = layout.kernels[cell(layout, at, cells, c), 1]
                    for k in ti.static(range(layout.lanes)):
                        if taken[k] != 0:
                            b = plant_of(layout, at, k)
                            vk[k] = stored.kernels[b, c]
                            if ti.static(source.stores == 2):
                                vphi[k] = stored.phi[b, c]
                    layout.kernels[cell(layout, at, cells, c), 0] = vk
                    if ti.static(source.stores == 2):
                        layout.kernels[cell(layout, at, cells, c), 1] = vphi
    return alive


@ti.func
def store_plant(parts: ti.template(), at, k, b, n, arrays: ti.template(), clear):
    """Plant b (lane k) back to the state arrays and (where the step rewrites the stored kernel) the
    stored kernels; ``clear``: its lanes become the class's zero plant (it stopped)."""
    layout, plant, source, state, stored = ti.static((parts.layout, parts.plant, parts.source, arrays.state,
                                                     arrays.stored))
    L = ti.static(layout.field)
    for j in range(n):
        state.u[b, j] = L[node(layout, at, j), plant.U][k]
        if ti.static(source.kernel):  # a loop without a kernel does not adapt
            state.estimate[b, j] = L[node(layout, at, j), plant.ESTIMATE][k]
        if clear:
            plant.clear_node(layout, at, j, k)
    if ti.static(source.rewrites):
        cells = plant.cells(n)
        for i in range(plant.stored_rows(n)):
            for j in range(plant.row_cells(i, n)):
                c = plant.cell_index(i, j, n)
                stored.kernels[b, c] = layout.kernels[cell(layout, at, cells, c), 0][k]
                if clear:
                    layout.kernels[cell(layout, at, cells, c), 0][k] = 0.0


@ti.func
def stop_test(parts: ti.template(), at, n, step, size, peak, params, arrays: ti.template(), batch):
    """Stop the group's running plants whose state is not finite or beyond the divergence bound (their
    state and kernel copied out at once, their lanes zeroed); returns (how many stopped, a mask of them)."""
    layout, state = ti.static((parts.layout, arrays.state))
    stopped_now = 0
    mask = layout.vec(0.0)
    for k in range(layout.lanes):
        b = plant_of(layout, at, k)
        if b < batch:
            if state.stopped[b] == 0:
                if diverged(peak[k], size[k], params.divergence_bound):
                    state.stopped[b] = 1
                    state.stopped_at[b] = step + 1
                    store_plant(parts, at, k, b, n, arrays, True)
                    mask[k] = 1.0
                    stopped_now += 1
    return stopped_now, mask


@ti.func
def lane_inputs(parts: ti.template(), at, params, arrays: ti.template(), batch):
    """Per lane: the boundary input (0 where no plant runs, or without the ``inputs`` flag)."""
    layout, state = ti.static((parts.layout, arrays.state))
    residual = layout.vec(0.0)
    for k in ti.static(range(layout.lanes)):
        b = plant_of(layout, at, k)
        if b < batch:
            if state.stopped[b] == 0:
                if params.inputs != 0:
                    residual[k] = state.inputs[b]
    return residual


@ti.func
def advance_lanes(parts: ti.template(), at, n, params, arrays: ti.template(), batch):
    """The group at ``at`` through the steps [n0, n1) of the chunk (and the final evaluation) in the lanes."""
    layout, plant, source = ti.static((parts.layout, parts.plant, parts.source))
    dx = 1.0 / (n - 1)
    logging = params.logging != 0
    alive = load_group(parts, at, n, dx, params, arrays, batch, logging)
    residual = lane_inputs(parts, at, params, arrays, batch)
    last_step = params.n1 + (1 if params.final != 0 else 0)
    effort = layout.vec(0.0)  # the environment's sum |U| over the chunk
    for step in range(params.n0, last_step):
        if alive > 0:
            due = logging and step % params.log_every == 0
            advancing = step < params.n1
            gains, w_end, w_norm = 0, layout.vec(0.0), layout.vec(0.0)
            if ti.static(source.kernel):
                transforms = due or (params.adapt != 0 and advancing)
                gains, w_end, w_norm = source.kernel_pass(parts, at, n, dx, step, params, arrays, transforms)
            if due:
                log_state(parts, at, step // params.log_every, n, dx, params, arrays, batch)
            if advancing:
                size = layout.vec(0.0)
                if ti.static(source.kernel):  # no kernel pass: nothing to update or clear
                    if params.adapt != 0:
                        size = plant.update_law(layout, at, n, dx, params, gains, w_end, w_norm)
                    else:
                        plant.clear_adjoint(layout, at, n)
                peak, u_size = plant.advance(layout, at, n, dx, params, gains, residual)
                if ti.static(layout.outputs):
                    effort += ti.abs(layout.field[node(layout, at, n - 1), plant.U])
                size += u_size
                stopped_now, mask = stop_test(parts, at, n, step, size, peak, params, arrays, batch)
                residual = ti.select(mask != 0.0, 0.0, residual)
                alive -= stopped_now
    for k in range(layout.lanes):
        b = plant_of(layout, at, k)
        if b < batch:
            if ti.static(layout.outputs):
                arrays.env.effort[b] = effort[k]
            if arrays.state.stopped[b] == 0 and params.keep == 0:
                store_plant(parts, at, k, b, n, arrays, False)
    if ti.static(layout.outputs):
        if params.keep != 0:  # the state stays in the lanes: the running plants' outputs from there
            lane_outputs(parts, at, n, dx, arrays, batch)


@ti.func
def advance_group(parts: ti.template(), g, groups, params, arrays: ti.template(), batch):
    """Group g through a chunk: in the lanes (:func:`advance_lanes`), or, without a kernel and without
    logs for fewer than :data:`DIRECT_STEPS_BELOW` steps, plant by plant on the state itself (the
    class's ``plant.advance_direct``: the same bits).  With ``layout.outputs`` (the environment,
    ``arrays.env``), each plant's observation, reward and stopped flag are then written
    (:func:`tisim.loop.plain.env_outputs`), and its sum |U| over the chunk (``env.effort``)."""
    layout, plant, state = ti.static((parts.layout, parts.plant, arrays.state))
    n = state.u.shape[1]
    direct = False
    if ti.static(not parts.source.kernel):  # a short chunk costs more in copies to the lanes and back than in steps
        direct = params.logging == 0 and params.n1 - params.n0 < DIRECT_STEPS_BELOW and params.resident == 0 \
            and params.keep == 0
    if direct:
        for k in range(layout.lanes):
            b = g * layout.lanes + k
            if b < batch:
                if ti.static(layout.outputs):
                    arrays.env.effort[b] = direct_effort(b, params, state)
                plant.advance_direct(b, n, params, state)
    else:
        advance_lanes(parts, group_at(g, n, groups), n, params, arrays, batch)
    if ti.static(layout.outputs):  # the environment's observation, reward and flag, from the stored state
        for k in range(layout.lanes):
            b = g * layout.lanes + k
            if b < batch:
                if params.keep == 0 or state.stopped[b] != 0:  # (kept in the lanes: lane_outputs wrote them)
                    env_outputs(b, n, 1.0 / (n - 1), state, arrays.env)
