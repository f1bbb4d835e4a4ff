"""The empirical stability margin of the adaptive loop against kernel errors (``tisim experiment margin``).

Theorem 2 (docs/math.md, section 7) guarantees regulation when the kernel error is below eps*
in sup-norm; for lambda_bar = 50 that bound is vacuous (it underflows float64).  This
experiment measures the margin instead: the adaptive loop runs with a perturbed kernel

    k_hat = k_fd + eps ||k_fd||_inf phi

(the perturbation applied inside the Taichi loop at every step, on the current FD kernel) for
fixed shapes phi, and for each plant a bisection on eps finds eps_crit, the largest eps that still
regulates (final ||u|| below 1% of the initial by T = 1).  Every plant, shape and eps of a round
runs in one batch (several where it would exceed ``BATCH_BYTES``).  Shapes:

- ``uniform``: phi = k_fd / ||k_fd||_inf (a uniform relative error, k_hat = (1 + eps) k_fd);
- ``smooth``: phi(x, y) = x cos(pi y / 2) (sup 1 at (1, 0));
- ``model``: the trained model's own error direction, (k_model - k_fd) / ||k_model - k_fd||_inf at the
  point of the plant's FD trajectory where the model's error is largest, held fixed.

Per family the report gives the eps_crit distribution (p10 / p50 / p90), the model's measured
sup-norm eps (max over the plant's FD trajectory of ||k_model - k_fd||_inf / ||k_fd||_inf), the
safety factor eps_crit / model eps (the smallest over the plants, and the median), and Theorem
2's eps* (absolute, and relative to ||k_fd||_inf).

Either plant class (``pde``): reaction-diffusion runs the seed's loop to T = 1 on Chebyshev
(g ~ U(8.5, 9.5)) and random smooth lambda; transport runs its benchmark loop (the class's scenario
defaults) to its T on Chebyshev beta (gamma ~ U(2.7, 3.2)) and random smooth beta, its smooth shape
phi(x) = sin(pi x / 2).  Theorem 2's eps* is the reaction-diffusion paper's; tisim has no a-priori
bound for the transport class, and its report says so.  Without a model (``model_dir=None``) the
uniform and smooth shapes run alone.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import theory
from ..core.files import check_writable
from ..core.outputs import OutputFolder
from ..errors import InputError
from ..loop.closed_loop import Perturbation
from ..loop.plants import DEFAULT_PLANT, plant_class
from ..loop.scenario import resolve, steps_of
from ..loop.simulate import SimulationResult, build_loop, l2_norm, simulate
from ..loop.sources import stored_memory_per_plant
from ._report import fmt, quantiles

__all__ = ["run_margin", "SHAPES", "margin_scenario"]

SHAPES = ("uniform", "smooth", "model")
#: the two unseen families, half the plants each
FAMILIES = ("chebyshev", "random_smooth")
#: The first round's eps values (relative to ||k_fd||_inf); the bisection then halves the bracket geometrically.
GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
#: The most memory one batch of a round's runs may take (their stored kernels and shapes); a larger round runs
#: in several batches.
BATCH_BYTES = 256 * 2**20


def margin_scenario(family: str, plants: int, *, nx: int = 101, dt: float | None = None,
                    pde: str = DEFAULT_PLANT) -> dict:
    """Unseen plants of ``family`` on the class's margin loop: reaction-diffusion, the seed's loop (seed
    scheme and sums, gain 50, lambda_hat(0) = 25, u0 = 20, dt = 4e-5) to T = 1; transport, the
    benchmark loop of the class's scenario defaults (dt = 5e-4)."""
    if pde == "transport":
        beta = ({"family": "chebyshev", "amplitude": 5.0, "offset": 0.0} if family == "chebyshev"
                else {"family": "random_smooth", "modes": 6, "bound": 5.0, "mean": 0.0})
        plant = {"pde": pde, "lambda": beta, "plants": plants, "seed": 41 if family == "chebyshev" else 42}
        if family == "chebyshev":
            plant["g_range"] = [2.7, 3.2]
        grid = {"nx": nx, "dt": 5e-4 if dt is None else dt}
        return {"grid": grid, "plant": plant, "kernel": {"source": "fd"}, "output": {"log_every": 2000,
                                                                                    "field_plants": plants}}
    lam = ({"family": "chebyshev", "amplitude": 25.0, "offset": 25.0} if family == "chebyshev"
           else {"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 25.0})
    plant = {"lambda": lam, "plants": plants, "seed": 31 if family == "chebyshev" else 32}
    if family == "chebyshev":
        plant["g_range"] = [8.5, 9.5]
    return {"grid": {"nx": nx, "dt": 4e-5 if dt is None else dt, "t_end": 1.0}, "plant": plant,
            "kernel": {"source": "fd", "scheme": "seed", "quadrature": "seed"},
            "output": {"log_every": 500, "field_plants": plants}}


def _smooth_shape(nx: int, pde: str = DEFAULT_PLANT) -> np.ndarray:
    x = np.linspace(0.0, 1.0, nx)
    if pde == "transport":
        return np.sin(0.5 * np.pi * x)
    return np.tril(x[:, None] * np.cos(0.5 * np.pi * x[None, :]))


def _model_errors(model, config: dict):
    """The FD loop's lambda_hat path per plant; the model's relative sup-norm error along it and the
    direction (k_model - k_fd) / sup at its worst point."""
    run = simulate(config)
    plants, nx = config["plant"]["plants"], config["grid"]["nx"]
    pde = plant_class(config["plant"]["pde"])
    mask = pde.cell_mask(nx)
    eps = np.zeros(plants)
    directions = np.zeros((plants, *pde.kernel_shape(nx)))
    for b in range(plants):
        path = run.logs.lambda_hat[:, b]
        path = path[np.isfinite(path).all(axis=1)]
        k_fd = pde.solve(path, config["kernel"]["scheme"])
        diff = (model(path) - k_fd) * mask
        axes = tuple(range(1, diff.ndim))
        sup = np.abs(diff).max(axis=axes)
        relative = sup / np.abs(k_fd).max(axis=axes)
        worst = int(np.argmax(relative))
        eps[b] = relative[worst]
        directions[b] = diff[worst] / max(sup[worst], 1e-300)
    return run, eps, directions


def _regulated(config: dict, shapes: np.ndarray, eps: np.ndarray, fields: np.ndarray, plant_index: np.ndarray):
    """One batch: plant ``plant_index[r]`` with shape ``shapes[r]`` and ``eps[r]``; whether each regulates."""
    loop, _, _ = build_loop(config, indices=plant_index, log_every=steps_of(config), field_plants=0)
    loop.perturbation = Perturbation(eps=eps, relative=shapes == SHAPES.index("uniform"), fields=fields)
    logs = loop.run(steps_of(config))
    u_l2 = logs.series("u_l2")
    stopped = logs.diverged | logs.kernel_failed
    return (~stopped) & (u_l2[-1] < 1e-2 * u_l2[0])


def _bisect(config: dict, fields_of: dict[str, np.ndarray], rounds: int, log, shapes=SHAPES) -> dict[str, np.ndarray]:
    """eps_crit per plant for each shape: the grid round (every row at every grid eps), then ``rounds``
    geometric bisections of the rows whose bracket is open; each round's runs in as few batches as
    :data:`BATCH_BYTES` allows (a plant's run does not depend on its batch-mates: the same bits)."""
    plants = config["plant"]["plants"]
    rows = [(SHAPES.index(s), b) for s in shapes for b in range(plants)]
    shape_of, plant_of = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    fields = np.stack([fields_of[SHAPES[s]][b] for s, b in rows])
    per_batch = max(1, BATCH_BYTES // stored_memory_per_plant(fields[0].size, 2, fields.itemsize))

    def batch(eps, which):
        """Whether row ``which[i]`` regulates with ``eps[i]``."""
        ok = np.empty(len(which), dtype=bool)
        for start in range(0, len(which), per_batch):
            part = slice(start, start + per_batch)
            rows_here = which[part]
            ok[part] = _regulated(config, shape_of[rows_here], eps[part], fields[rows_here], plant_of[rows_here])
        return ok

    grid, n = np.array(GRID), len(rows)
    ok = batch(np.tile(grid, n), np.repeat(np.arange(n), len(grid))).reshape(n, len(grid))  # (rows, grid)
    log(f"margin: grid round done ({n * len(grid)} runs)")
    first_bad = np.where((~ok).any(axis=1), np.argmax(~ok, axis=1), len(grid))
    lo = np.where(first_bad > 0, grid[np.maximum(first_bad - 1, 0)], 0.0)
    hi = np.where(first_bad < len(grid), grid[np.minimum(first_bad, len(grid) - 1)], np.inf)
    for r in range(rounds):
        open_ = np.flatnonzero((lo > 0) & np.isfinite(hi))
        if open_.size:
            mid = np.sqrt(lo[open_] * hi[open_])
            good = batch(mid, open_)
            lo[open_] = np.where(good, mid, lo[open_])
            hi[open_] = np.where(good, hi[open_], mid)
        log(f"margin: bisection {r + 1}/{rounds} done")
    crit = {}
    for name in shapes:
        s = SHAPES.index(name)
        crit[name] = lo[shape_of == s]  # the largest eps seen to regulate (0: not even the smallest)
        crit[name + "_censored"] = ~np.isfinite(hi[shape_of == s])  # regulated at every eps tried
    return crit


def run_margin(model_dir: str | Path | None, out_dir: str | Path = "runs/margin", *, plants: int = 64,
               rounds: int = 2, nx: int = 101, dt: float | None = None, shapes=SHAPES,
               recordings_dir: str | Path | None = None, pde: str = DEFAULT_PLANT, log=print) -> dict:
    """Measure eps_crit per plant and shape for two unseen families of the plant class ``pde``; write
    ``report.md`` / ``report.json``.  ``model_dir=None``: the uniform and smooth shapes only (no model).

    Costs (len(GRID) + rounds) x len(shapes) x plants closed-loop runs (reaction-diffusion to T = 1:
    about 6 minutes for 64 plants on 2 cores), all of a round in one batch.
    """
    pde = plant_class(pde).name
    if model_dir is None:
        shapes = tuple(s for s in shapes if s != "model")
    unknown = set(shapes) - set(SHAPES)
    if unknown or not shapes or (model_dir is not None and "model" not in shapes):
        raise InputError(f"shapes must be among {SHAPES} and include 'model' with a model, got {list(shapes)}")
    if plants < 2:
        raise InputError(f"--plants must be at least 2 (one per family), got {plants}")
    from ..viz.recording import record_simulation

    out = check_writable(out_dir, "--out")
    folder = OutputFolder(out)
    recordings = OutputFolder(recordings_dir if recordings_dir is not None else out, "--recordings")
    folder.claim(["report.json", "report.md"])
    if model_dir is not None:
        recordings.claim(f"margin-{family}-worst.rrd" for family in FAMILIES)
    model = None
    if model_dir is not None:
        from ..neural.operator import load_operator

        model = load_operator(model_dir, nx=nx, pde=pde).kernel_function()
    started = time.perf_counter()
    first = resolve(margin_scenario("chebyshev", 1, nx=nx, dt=dt, pde=pde))
    report: dict = {"pde": pde, "plants": plants, "nx": nx, "dt": first["grid"]["dt"],
                    "t_end": first["grid"]["t_end"], "model": None if model_dir is None else str(model_dir),
                    "grid": list(GRID), "rounds": rounds, "families": {}}
    for family in FAMILIES:
        count = plants - plants // 2 if family == "chebyshev" else plants // 2
        config = resolve(margin_scenario(family, count, nx=nx, dt=dt, pde=pde))
        shape = plant_class(pde).kernel_shape(nx)
        if model is not None:
            log(f"margin: {family}, {count} plants: the model's error along each FD trajectory")
            fd_run, model_eps, directions = _model_errors(model, config)
        else:
            fd_run, model_eps, directions = simulate(config), None, None
        fields = {"uniform": np.zeros((count, *shape)), "smooth": np.repeat(_smooth_shape(nx, pde)[None], count, 0),
                  "model": directions}
        crit = _bisect(config, fields, rounds, log, shapes)
        report["families"][family] = entry = _family_entry(config, crit, model_eps, fd_run)
        if model is None:
            continue
        worst = int(np.argmin(crit["model"] / np.maximum(model_eps, 1e-300)))
        entry["worst_plant"] = worst
        _record_worst(config, worst, float(crit["model"][worst]), directions[worst],
                      recordings.folder / f"margin-{family}-worst.rrd", record_simulation)
        recordings.adopt([recordings.folder / f"margin-{family}-worst.rrd"])
    report["wall_s"] = time.perf_counter() - started
    folder.write_text("report.json", json.dumps(report, indent=2, allow_nan=False))
    folder.write_text("report.md", _markdown(report))
    return report


def _family_entry(config: dict, crit: dict, model_eps: np.ndarray | None, fd_run) -> dict:
    """A family's figures; Theorem 2's eps* for reaction-diffusion, none for transport (tisim has no
    a-priori bound for that class)."""
    pde = plant_class(config["plant"]["pde"])
    last = fd_run.logs.lambda_hat[-1]
    sups = [np.abs(pde.solve(last[b], config["kernel"]["scheme"])).max()
            for b in range(config["plant"]["plants"]) if np.isfinite(last[b]).all()]
    k_scale = float(np.median(sups)) if sups else None  # None: every plant's fd loop diverged
    estimates = np.abs(fd_run.logs.lambda_hat)
    shapes = {name: {"eps_crit": quantiles(crit[name]), "censored_fraction": float(crit[name + "_censored"].mean())}
              for name in SHAPES if name in crit}
    entry = {"plants": int(config["plant"]["plants"]), "eps_crit": shapes["model" if "model" in shapes else "uniform"]["eps_crit"],
             "shapes": shapes,
             "max_lambda_hat": float(np.nanmax(estimates)) if np.isfinite(estimates).any() else None,
             "kernel_sup_median": k_scale, "eps_star": None, "eps_star_log10": None, "eps_star_underflow": None,
             "eps_star_relative": None, "lambda_bar": None, "model_sup_eps": None, "safety_factor": None,
             "safety_factor_p50": None}
    if pde.name == "reaction_diffusion":
        lambda_bar = 50.0  # the families' bound |lambda| <= 50 (the seed's loop has no projection)
        star = theory.eps_star(lambda_bar)
        entry.update(eps_star=star.value, eps_star_log10=star.log10, eps_star_underflow=star.underflow,
                     eps_star_relative=star.value / k_scale if k_scale else None, lambda_bar=lambda_bar)
    if model_eps is not None:
        ratio = crit["model"] / np.maximum(model_eps, 1e-300)
        entry.update(model_sup_eps={"p50": float(np.median(model_eps)), "max": float(model_eps.max())},
                     safety_factor=float(ratio.min()), safety_factor_p50=float(np.median(ratio)))
    return entry


def _record_worst(config: dict, plant: int, eps: float, direction: np.ndarray, path: Path, record) -> None:
    """The plant with the smallest safety factor, at its eps_crit in the model direction, recorded."""
    loop, lam, _ = build_loop(config, indices=np.array([plant]), field_plants=1)
    loop.perturbation = Perturbation(eps=np.array([eps]), relative=np.array([False]), fields=direction[None])
    logs = loop.run(steps_of(config))
    summary = {"plants": 1, "config": config, "final_u_l2": l2_norm(logs.final_u).tolist(), "eps": eps}
    record(SimulationResult(config=config, logs=logs, lam=lam, x=loop.grid.x, summary=summary, loop=loop), path)


def _bound_cell(entry: dict) -> str:
    if entry["eps_star_log10"] is None:
        return "none (no a-priori bound for this class)"
    return f"10^{entry['eps_star_log10']:.4g}" + (" (underflows)" if entry["eps_star_underflow"] else "")


def _markdown(report: dict) -> str:
    transport = report.get("pde") == "transport"
    bound = "Theorem 2 eps* (lambda_bar = 50)" if not transport else "a-priori bound"
    lines = [f"# tisim margin ({report.get('pde', 'reaction_diffusion')})", "",
             f"{report['plants']} unseen plants, N = {report['nx']}, dt = {report['dt']}, T = {report['t_end']:g};"
             " regulated: final ||u|| below 1% of the initial. eps is relative to ||k_fd||_inf; eps_crit the largest"
             f" that regulates (grid {report['grid']}, then {report['rounds']} geometric bisections).", "",
             "| family | shape | eps_crit p10 / p50 / p90 | regulated at every eps | model sup eps p50 / max |"
             f" safety factor min / p50 | {bound} |",
             "|---|---|---|---|---|---|---|"]
    for family, entry in report["families"].items():
        for name, shape in entry["shapes"].items():
            q = shape["eps_crit"] or {}
            model = entry["model_sup_eps"]
            lines.append(f"| {family} | {name} | {fmt(q.get('0.1'), '.3g')} / {fmt(q.get('0.5'), '.3g')} /"
                         f" {fmt(q.get('0.9'), '.3g')} | {shape['censored_fraction']:.0%} | "
                         + (f"{model['p50']:.3g} / {model['max']:.3g} | " if model else "- | ")
                         + (f"{entry['safety_factor']:.3g} / {entry['safety_factor_p50']:.3g} | "
                            if name == "model" else "- | ") + _bound_cell(entry) + " |")
    if transport:
        lines += ["", "Theorem 2's eps* is the reaction-diffusion paper's; tisim has no a-priori kernel-error bound"
                  " for the transport class, so none is given."]
    worst = " the worst plant of each family (smallest safety factor) is recorded at its eps_crit in" \
        " margin-FAMILY-worst.rrd" if report["model"] else " no model: the uniform and smooth shapes only"
    lines += ["", f"wall {report['wall_s']:.0f} s;{worst}", ""]
    return "\n".join(lines)
