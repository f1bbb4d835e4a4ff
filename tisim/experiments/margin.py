"""The empirical stability margin of the adaptive loop against kernel errors (``tisim experiment margin``).

Theorem 2 (docs/math.md, section 7) guarantees regulation when the kernel error is below eps*
in sup-norm; for lambda_bar = 50 that bound is vacuous (it underflows float64).  This
experiment measures the margin instead: the adaptive loop runs with a perturbed kernel

    k_hat = k_fd + eps ||k_fd||_inf phi

(the perturbation applied inside the Taichi loop at every step, on the current FD kernel) for
fixed shapes phi, and for each plant a bisection on eps finds eps_crit, the largest eps that still
regulates (final ||u|| below 1% of the initial by T = 1).  Every plant, shape and eps of a round
runs as one batch.  Shapes:

- ``uniform``: phi = k_fd / ||k_fd||_inf (a uniform relative error, k_hat = (1 + eps) k_fd);
- ``smooth``: phi(x, y) = x cos(pi y / 2) (sup 1 at (1, 0));
- ``model``: the trained model's own error direction, (k_model - k_fd) / ||k_model - k_fd||_inf at the
  point of the plant's FD trajectory where the model's error is largest, held fixed.

Per family the report gives the eps_crit distribution (p10 / p50 / p90), the model's measured
sup-norm eps (max over the plant's FD trajectory of ||k_model - k_fd||_inf / ||k_fd||_inf), the
safety factor eps_crit / model eps (the smallest over the plants, and the median), and Theorem
2's eps* (absolute, and relative to ||k_fd||_inf).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import theory
from ..core.files import atomic_write_text, check_writable
from ..core.kernel import solve_kernel
from ..errors import InputError
from ..loop.closed_loop import Perturbation
from ..loop.scenario import resolve, steps_of
from ..loop.simulate import SimulationResult, build_loop, l2_norm, simulate
from ._report import fmt, quantiles

__all__ = ["run_margin", "SHAPES", "margin_scenario"]

SHAPES = ("uniform", "smooth", "model")
#: The first round's eps values (relative to ||k_fd||_inf); the bisection then halves the bracket geometrically.
GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)


def margin_scenario(family: str, plants: int, *, nx: int = 101, dt: float = 4e-5) -> dict:
    """The seed's loop (seed scheme and sums, gain 50, lambda_hat(0) = 25, u0 = 20) to T = 1 for unseen plants."""
    lam = ({"family": "chebyshev", "amplitude": 25.0, "offset": 25.0} if family == "chebyshev"
           else {"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 25.0})
    plant = {"lambda": lam, "plants": plants, "seed": 31 if family == "chebyshev" else 32}
    if family == "chebyshev":
        plant["g_range"] = [8.5, 9.5]
    return {"grid": {"nx": nx, "dt": dt, "t_end": 1.0}, "plant": plant,
            "kernel": {"backend": "fd", "scheme": "seed", "quadrature": "seed"},
            "output": {"log_every": 500, "field_plants": plants}}


def _smooth_shape(nx: int) -> np.ndarray:
    x = np.linspace(0.0, 1.0, nx)
    return np.tril(x[:, None] * np.cos(0.5 * np.pi * x[None, :]))


def _model_errors(model, config: dict):
    """The FD loop's lambda_hat path per plant; the model's relative sup-norm error along it and the
    direction (k_model - k_fd) / sup at its worst point."""
    run = simulate(config)
    plants, nx = config["plant"]["plants"], config["grid"]["nx"]
    eps = np.zeros(plants)
    directions = np.zeros((plants, nx, nx))
    for b in range(plants):
        path = run.logs.lambda_hat[:, b]
        path = path[np.isfinite(path).all(axis=1)]
        k_fd = solve_kernel(path, config["kernel"]["scheme"])
        diff = model(path) - k_fd
        sup = np.abs(np.tril(diff)).max(axis=(1, 2))
        relative = sup / np.abs(k_fd).max(axis=(1, 2))
        worst = int(np.argmax(relative))
        eps[b] = relative[worst]
        directions[b] = np.tril(diff[worst]) / max(sup[worst], 1e-300)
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
    """eps_crit per plant for each shape: the grid round, then ``rounds`` geometric bisections, each one batch."""
    plants = config["plant"]["plants"]
    rows = [(SHAPES.index(s), b) for s in shapes for b in range(plants)]
    shape_of, plant_of = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])

    def batch(eps_per_row):
        fields = np.stack([fields_of[SHAPES[s]][b] for s, b in rows])
        return _regulated(config, shape_of, eps_per_row, fields, plant_of)

    grid = np.array(GRID)
    ok = np.stack([batch(np.full(len(rows), e)) for e in grid], axis=1)  # (rows, grid)
    log(f"margin: grid round done ({len(rows) * len(grid)} runs)")
    first_bad = np.where((~ok).any(axis=1), np.argmax(~ok, axis=1), len(grid))
    lo = np.where(first_bad > 0, grid[np.maximum(first_bad - 1, 0)], 0.0)
    hi = np.where(first_bad < len(grid), grid[np.minimum(first_bad, len(grid) - 1)], np.inf)
    for r in range(rounds):
        open_ = (lo > 0) & np.isfinite(hi)
        mid = np.where(open_, np.sqrt(np.where(open_, lo * hi, 1.0)), lo)
        good = batch(mid)
        lo, hi = np.where(open_ & good, mid, lo), np.where(open_ & ~good, mid, hi)
        log(f"margin: bisection {r + 1}/{rounds} done")
    crit = {}
    for name in shapes:
        s = SHAPES.index(name)
        crit[name] = lo[shape_of == s]  # the largest eps seen to regulate (0: not even the smallest)
        crit[name + "_censored"] = ~np.isfinite(hi[shape_of == s])  # regulated at every eps tried
    return crit


def run_margin(model_dir: str | Path, out_dir: str | Path = "runs/margin", *, plants: int = 64, rounds: int = 2,
               nx: int = 101, dt: float = 4e-5, shapes=SHAPES, recordings_dir: str | Path | None = None,
               log=print) -> dict:
    """Measure eps_crit per plant and shape for two unseen families; write ``report.md`` / ``report.json``.

    Costs (len(GRID) + rounds) x len(shapes) x plants closed-loop runs to T = 1 (about 6 minutes for
    64 plants on 2 cores), all of a round in one batch.
    """
    unknown = set(shapes) - set(SHAPES)
    if unknown or "model" not in shapes:
        raise InputError(f"shapes must include 'model' and be among {SHAPES}, got {list(shapes)}")
    if plants < 2:
        raise InputError(f"--plants must be at least 2 (one per family), got {plants}")
    from ..neural.operator import load_operator
    from ..viz.recording import record_simulation

    out = check_writable(out_dir, "--out")
    recordings = Path(recordings_dir) if recordings_dir is not None else out
    model = load_operator(model_dir, nx=nx).kernel_function()
    started = time.perf_counter()
    report: dict = {"plants": plants, "nx": nx, "dt": dt, "t_end": 1.0, "model": str(model_dir), "grid": list(GRID),
                    "rounds": rounds, "families": {}}
    for family in ("chebyshev", "random_smooth"):
        count = plants - plants // 2 if family == "chebyshev" else plants // 2
        config = resolve(margin_scenario(family, count, nx=nx, dt=dt))
        log(f"margin: {family}, {count} plants: the model's error along each FD trajectory")
        fd_run, model_eps, directions = _model_errors(model, config)
        uniform = np.zeros((count, nx, nx))
        fields = {"uniform": uniform, "smooth": np.repeat(_smooth_shape(nx)[None], count, axis=0), "model": directions}
        crit = _bisect(config, fields, rounds, log, shapes)
        report["families"][family] = _family_entry(config, crit, model_eps, fd_run)
        worst = int(np.argmin(crit["model"] / np.maximum(model_eps, 1e-300)))
        report["families"][family]["worst_plant"] = worst
        _record_worst(config, worst, float(crit["model"][worst]), directions[worst], recordings / f"margin-{family}-worst.rrd",
                      record_simulation)
    report["wall_s"] = time.perf_counter() - started
    atomic_write_text(out / "report.json", json.dumps(report, indent=2, allow_nan=False))
    atomic_write_text(out / "report.md", _markdown(report))
    return report


def _family_entry(config: dict, crit: dict, model_eps: np.ndarray, fd_run) -> dict:
    lambda_bar = 50.0  # the families' bound |lambda| <= 50 (the seed's loop has no projection)
    star = theory.eps_star(lambda_bar)
    max_lambda_hat = float(np.nanmax(np.abs(fd_run.logs.lambda_hat)))
    k_scale = float(np.median([np.abs(solve_kernel(fd_run.logs.lambda_hat[-1, b], config["kernel"]["scheme"])).max()
                               for b in range(config["plant"]["plants"]) if np.isfinite(fd_run.logs.lambda_hat[-1, b]).all()]))
    ratio = crit["model"] / np.maximum(model_eps, 1e-300)
    shapes = {name: {"eps_crit": quantiles(crit[name]), "censored_fraction": float(crit[name + "_censored"].mean())}
              for name in SHAPES if name in crit}
    return {"plants": int(config["plant"]["plants"]), "eps_crit": shapes["model"]["eps_crit"], "shapes": shapes,
            "model_sup_eps": {"p50": float(np.median(model_eps)), "max": float(model_eps.max())},
            "safety_factor": float(ratio.min()), "safety_factor_p50": float(np.median(ratio)),
            "eps_star": star.value, "eps_star_log10": star.log10, "eps_star_underflow": star.underflow,
            "eps_star_relative": star.value / k_scale if k_scale else None, "lambda_bar": lambda_bar,
            "max_lambda_hat": max_lambda_hat, "kernel_sup_median": k_scale}


def _record_worst(config: dict, plant: int, eps: float, direction: np.ndarray, path: Path, record) -> None:
    """The plant with the smallest safety factor, at its eps_crit in the model direction, recorded."""
    loop, lam, _ = build_loop(config, indices=np.array([plant]), field_plants=1)
    loop.perturbation = Perturbation(eps=np.array([eps]), relative=np.array([False]), fields=direction[None])
    logs = loop.run(steps_of(config))
    summary = {"plants": 1, "config": config, "final_u_l2": l2_norm(logs.final_u).tolist(), "eps": eps}
    record(SimulationResult(config=config, logs=logs, lam=lam, x=loop.grid.x, summary=summary, loop=loop), path)


def _markdown(report: dict) -> str:
    lines = ["# tisim margin", "",
             f"{report['plants']} unseen plants, N = {report['nx']}, dt = {report['dt']}, T = 1; regulated: final ||u||"
             " below 1% of the initial. eps is relative to ||k_fd||_inf; eps_crit the largest that regulates"
             f" (grid {report['grid']}, then {report['rounds']} geometric bisections).", "",
             "| family | shape | eps_crit p10 / p50 / p90 | regulated at every eps | model sup eps p50 / max |"
             " safety factor min / p50 | Theorem 2 eps* (lambda_bar = 50) |",
             "|---|---|---|---|---|---|---|"]
    for family, entry in report["families"].items():
        for name, shape in entry["shapes"].items():
            q = shape["eps_crit"] or {}
            model = entry["model_sup_eps"]
            lines.append(f"| {family} | {name} | {fmt(q.get('0.1'), '.3g')} / {fmt(q.get('0.5'), '.3g')} /"
                         f" {fmt(q.get('0.9'), '.3g')} | {shape['censored_fraction']:.0%} | "
                         f"{model['p50']:.3g} / {model['max']:.3g} | "
                         + (f"{entry['safety_factor']:.3g} / {entry['safety_factor_p50']:.3g} | "
                            if name == "model" else "- | ")
                         + (f"10^{entry['eps_star_log10']:.4g}" + (" (underflows)" if entry["eps_star_underflow"] else "")
                            + " |"))
    lines += ["", f"wall {report['wall_s']:.0f} s; the worst plant of each family (smallest safety factor) is recorded"
              " at its eps_crit in margin-FAMILY-worst.rrd", ""]
    return "\n".join(lines)
