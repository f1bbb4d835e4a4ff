"""The ``tisim`` command line.  Every command is a thin layer over the Python API."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from .loop.scenario import ScenarioError, parse_assignment


def _overrides(assignments: tuple[str, ...]) -> dict:
    merged: dict = {}
    for text in assignments:
        section, key, value = parse_assignment(text)
        merged.setdefault(section, {})[key] = value
    return merged


class _Progress:
    """A tqdm bar on a terminal, nothing in scripts and CI (tqdm's disable=None).

    Made on the first report (when the total is known); ``with`` closes it.
    """

    def __init__(self, unit: str, desc: str) -> None:
        self.unit, self.desc, self.bar = unit, desc, None

    def __call__(self, done: int, total: int, **postfix) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit=self.unit, desc=self.desc, disable=None, dynamic_ncols=True,
                            file=sys.stderr)
        self.bar.update(done - self.bar.n)
        if postfix:
            self.bar.set_postfix(**postfix)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


_arch = click.option("--arch", type=click.Choice(["auto", "cpu", "cuda"]), default="cpu", show_default=True,
                     help="Taichi backend (auto: CUDA where a GPU is present).")
_precision = click.option("--precision", type=click.Choice(["f64", "f32"]), default="f64", show_default=True)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="tisim")
def main() -> None:
    """tisim: adaptive boundary control of reaction-diffusion PDEs with neural-operator gain kernels."""


@main.command()
@click.argument("scenario")
@click.option("--plants", type=int, default=None, help="Number of plants (overrides plant.plants).")
@click.option("--set", "assignments", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a scenario value (TOML syntax), e.g. --set kernel.backend=frozen. Repeatable.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder for summary.json and trajectory.npz.")
@click.option("--record", "record_path", type=click.Path(dir_okay=False), default=None,
              help="Also write a Rerun recording (.rrd) of the run.")
@click.option("--record-plants", default="0", show_default=True,
              help="Comma-separated plant indices to record (among the logged field plants).")
@_arch
@_precision
def simulate(scenario, plants, assignments, out_dir, record_path, record_plants, arch, precision):
    """Run SCENARIO (a TOML file or a built-in name: seed, seed-T1) and save its logs."""
    import tisim

    tisim.init(arch=arch, precision=precision)
    try:
        with _Progress("step", "simulate") as progress:
            result = tisim.simulate(scenario, plants=plants, overrides=_overrides(assignments), progress=progress)
    except (ScenarioError, ValueError) as error:
        raise click.ClickException(str(error)) from None
    out = result.save(out_dir)
    if record_path:
        from .viz.recording import record_simulation

        indices = [int(i) for i in record_plants.split(",") if i.strip()]
        record_simulation(result, record_path, plants=indices)
    summary = result.summary
    diverged = sum(summary["diverged"])
    click.echo(f"{summary['plants']} plant(s), {summary['steps']} steps in {summary['wall_s']:.3f} s "
               f"({summary['plant_steps_per_s']:.3g} plant-steps/s); diverged: {diverged}")
    finals = [v for v in summary["final_u_l2"] if v is not None]
    if finals:
        click.echo(f"final ||u||: median {sorted(finals)[len(finals) // 2]:.4g}, max {max(finals):.4g}")
    click.echo(f"wrote {out / 'summary.json'} and {out / 'trajectory.npz'}")


@main.command()
@click.argument("recipe")
@click.option("--out", "out_path", type=click.Path(), required=True, help="The zarr store to create or resume.")
@click.option("--plants", type=int, default=None, help="Number of plants (overrides plant.plants).")
@click.option("--set", "assignments", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a recipe value, e.g. --set dataset.sample_every=50. Repeatable.")
@_arch
@_precision
def generate(recipe, out_path, plants, assignments, arch, precision):
    """Generate (lambda_hat, kernel) pairs for RECIPE (a TOML file or built-in: seed, smooth) into OUT.

    Interrupted runs resume where they stopped when the same command is run again.
    """
    import tisim

    from .data.generate import generate as run_generate
    from .data.store import DatasetError

    tisim.init(arch=arch, precision=precision)
    try:
        with _Progress("plant", "generate") as bar:
            report = run_generate(recipe, out_path, plants=plants, overrides=_overrides(assignments),
                                  progress=lambda done, total, rows: bar(done, total, pairs=rows))
    except (ScenarioError, DatasetError, ValueError) as error:
        raise click.ClickException(str(error)) from None
    click.echo(f"{report.rows} pairs in {report.path} ({report.batches} batches, {report.new_batches} new) in"
               f" {report.wall_s:.2f} s, {report.pairs_per_s:.0f} pairs/s, {report.bytes_on_disk / 2**20:.1f} MiB on disk")


@main.command()
@click.option("--data", "data_path", type=click.Path(exists=True, file_okay=False), required=True,
              help="A dataset store written by tisim generate.")
@click.option("--config", "config_name", type=click.Choice(["seed", "light", "tiny"]), default="light",
              show_default=True, help="Architecture and optimiser plan.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Model directory.")
@click.option("--epochs", type=int, default=None, help="Override the plan's number of epochs.")
@click.option("--max-minutes", type=float, default=None, help="Stop (resumably) after this many minutes.")
@click.option("--seed", type=int, default=0, show_default=True)
def train(data_path, config_name, out_dir, epochs, max_minutes, seed):
    """Train a DeepONet on DATA; resumes from OUT/train_state.pt if present. Torch picks CUDA where present."""
    from .neural.training import train as run_train

    try:
        with _Progress("epoch", "train") as bar:
            metrics = run_train(data_path, config_name, out_dir, epochs=epochs, seed=seed, max_minutes=max_minutes,
                                progress=lambda epoch, total, loss, test: bar(epoch, total, loss=f"{loss:.3g}",
                                                                               test_rel_l2=f"{test:.3%}"))
    except ValueError as error:
        raise click.ClickException(str(error)) from None
    test = metrics["test"] or {}
    click.echo(f"{metrics['epochs_done']} epochs in {metrics['train_seconds']:.1f} s; test rel. L2 mean "
               f"{test.get('mean', float('nan')):.3%}, median {test.get('median', float('nan')):.3%}, "
               f"max {test.get('max', float('nan')):.3%}; model in {out_dir}")


@main.group()
def experiment() -> None:
    """End-to-end experiments (the paper's seed experiment; a plant sweep)."""


@experiment.command("seed")
@click.option("--quick", is_flag=True, help="A minutes-long version (tiny data and network) for CI.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="runs/seed", show_default=True,
              help="Folder for report.md, report.json, the dataset and the model.")
@click.option("--recordings", "recordings_dir", type=click.Path(file_okay=False), default=None,
              help="Folder for the .rrd recordings (default recordings/, or OUT when --out is given).")
@click.option("--config", "config_name", type=click.Choice(["light", "seed"]), default="light", show_default=True,
              help="DeepONet configuration to train.")
@click.option("--max-train-minutes", type=float, default=8.0, show_default=True,
              help="Stop training after the epoch that passes this; run again to continue it.")
@_arch
def experiment_seed(quick, out_dir, recordings_dir, config_name, max_train_minutes, arch):
    """Reproduce the paper's experiment end to end and write a report beside the paper's figures."""
    import tisim

    from .experiments.seed import run_seed_experiment

    tisim.init(arch=arch, precision="f64")
    source = click.get_current_context().get_parameter_source("out_dir")
    if recordings_dir is None:
        recordings_dir = "recordings" if source == click.core.ParameterSource.DEFAULT else out_dir
    report = run_seed_experiment(out_dir, quick=quick, config=config_name, recordings_dir=recordings_dir,
                                 max_train_minutes=max_train_minutes, log=lambda m: click.echo(m, err=True))
    click.echo((Path(out_dir) / "report.md").read_text())
    click.echo(f"total {report['timings']['total_s']:.1f} s; report in {out_dir}/report.md, report.json")


@experiment.command("sweep")
@click.option("--model", "model_dir", type=click.Path(exists=True, file_okay=False), required=True,
              help="A model trained for N = 101 (tisim experiment seed writes runs/seed/models/light).")
@click.option("--plants", type=int, default=1000, show_default=True)
@click.option("--t-end", type=float, default=1.0, show_default=True)
@click.option("--neural-update-every", type=int, default=10, show_default=True,
              help="Steps between the neural kernel's refreshes (one batched forward pass).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="runs/sweep", show_default=True)
@_arch
def experiment_sweep(model_dir, plants, t_end, neural_update_every, out_dir, arch):
    """Many unseen plants with the fd, neural and frozen kernels: regulated fraction, ||u|| and kernel error."""
    import tisim

    from .experiments.sweep import run_sweep

    tisim.init(arch=arch, precision="f64")
    run_sweep(model_dir, out_dir, plants=plants, t_end=t_end, neural_update_every=neural_update_every,
              log=lambda m: click.echo(m, err=True))
    click.echo((Path(out_dir) / "report.md").read_text())


@main.command()
@click.argument("lambda_spec", default="seed")
@click.option("--nx", type=int, default=101, show_default=True)
@click.option("--scheme", type=click.Choice(["second_order", "seed"]), default="second_order", show_default=True)
@_arch
@_precision
def kernel(lambda_spec, nx, scheme, arch, precision):
    """Solve and print the gain kernel for LAMBDA_SPEC ('seed' = the Chebyshev g = 9 plant, or a number c)."""
    import numpy as np

    import tisim

    tisim.init(arch=arch, precision=precision)
    lam = tisim.families.chebyshev(nx, 9.0) if lambda_spec == "seed" else tisim.families.constant(nx, float(lambda_spec))
    k = tisim.solve_kernel(lam, scheme=scheme)
    row = k[-1]
    click.echo(json.dumps({"nx": nx, "scheme": scheme, "k_1_1": float(k[-1, -1]),
                           "max_abs_k": float(np.abs(k).max()),
                           "argmax_y_on_x1": float(np.argmax(np.abs(row)) / (nx - 1)),
                           "k_1_y_every_10": [round(float(v), 4) for v in row[:: max(1, (nx - 1) // 10)]]}, indent=2))


if __name__ == "__main__":  # pragma: no cover
    main()
