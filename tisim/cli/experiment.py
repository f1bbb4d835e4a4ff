"""``tisim experiment``: the end-to-end experiments (seed, transport, sweep, margin)."""

from __future__ import annotations

from pathlib import Path

import click

from .base import (
    ARCH,
    RAY,
    PathParam,
    RenamedChoice,
    SchemaParam,
    executor_for,
    main,
    start_backend,
)


@main.group()
def experiment() -> None:
    """End-to-end experiments: the paper's seed experiment, the transport benchmark, a plant sweep, the stability margin."""


@experiment.command("seed")
@click.option("--quick", is_flag=True, help="A minutes-long version (tiny data and network) for CI.")
@click.option("--out", "out_dir", type=PathParam("output folder"), default="runs/seed", show_default=True,
              help="Folder for report.md, report.json, the dataset and the model.")
@click.option("--recordings", "recordings_dir", type=PathParam("output folder"), default=None,
              help="Folder for the .rrd recordings (default recordings/, or OUT when --out is given).")
@click.option("--config", "config_name", type=RenamedChoice(["accurate", "light", "paper"]), default="accurate",
              show_default=True, help="Training plan: a fixed number of epochs, so the same weights on every run.")
@click.option("--max-train-minutes", type=SchemaParam("--max-train-minutes"), default=None,
              help="Stop training after the epoch that passes this (the report says so); run again to continue it.")
@ARCH
def experiment_seed(quick, out_dir, recordings_dir, config_name, max_train_minutes, arch):
    """Reproduce the paper's experiment end to end and write a report beside the paper's figures."""
    from ..experiments.seed import run_seed_experiment
    if recordings_dir is None:  # recordings/, or OUT where --out is given
        recordings_dir = out_dir if click.get_current_context().get_parameter_source("out_dir").name != "DEFAULT" else "recordings"
    start_backend(arch)
    report = run_seed_experiment(out_dir, quick=quick, config=config_name, recordings_dir=recordings_dir,
                                 max_train_minutes=max_train_minutes, log=lambda m: click.echo(m, err=True))
    click.echo((Path(out_dir) / "report.md").read_text())
    click.echo(f"total {report['timings']['total_s']:.1f} s; report in {out_dir}/report.md, report.json")


@experiment.command("transport")
@click.option("--quick", is_flag=True, help="Seconds to a minute (tiny data, 2 epochs): for tests.")
@click.option("--out", "out_dir", type=PathParam("output folder"), default="runs/transport", show_default=True,
              help="Folder for report.md, report.json, the dataset, the models and the .rrd recordings.")
@ARCH
def experiment_transport(quick, out_dir, arch):
    """The adaptive transport benchmark end to end: open, FD and neural loops, its data, a DeepONet and an FNO."""
    from ..experiments.transport import run_transport_experiment
    start_backend(arch)
    report = run_transport_experiment(out_dir, quick=quick, log=lambda m: click.echo(m, err=True))
    click.echo((Path(out_dir) / "report.md").read_text())
    click.echo(f"total {report['timings']['total_s']:.1f} s; report in {out_dir}/report.md, report.json")


@experiment.command("sweep")
@click.option("--model", "model_dir", type=PathParam("input folder"), required=True,
              help="A model trained for N = 101 (tisim experiment seed writes runs/seed/models/accurate).")
@click.option("--plants", type=SchemaParam("--plants"), default=1000, show_default=True)
@click.option("--t-end", type=SchemaParam("--t-end"), default=1.0, show_default=True)
@click.option("--neural-update-every", type=SchemaParam("--neural-update-every"), default=10, show_default=True,
              help="Steps between the neural kernel's refreshes (one batched forward pass).")
@click.option("--out", "out_dir", type=PathParam("output folder"), default="runs/sweep", show_default=True)
@ARCH
@RAY
def experiment_sweep(model_dir, plants, t_end, neural_update_every, out_dir, arch, ray_address):
    """Many unseen plants with the fd, neural and frozen kernels: regulated fraction, ||u|| and kernel error.

    With --ray each run's plants are sharded across Ray tasks (MODEL must be readable at the same path on every
    node); the table, per-plant files and recordings are those of the local sweep."""
    from ..experiments.sweep import run_sweep
    with executor_for(ray_address, arch) as executor:
        start_backend(arch)
        run_sweep(model_dir, out_dir, plants=plants, t_end=t_end, neural_update_every=neural_update_every,
                  log=lambda m: click.echo(m, err=True), executor=executor)
    click.echo((Path(out_dir) / "report.md").read_text())


@experiment.command("margin")
@click.option("--model", "model_dir", type=PathParam("input folder"), default=None,
              help="A model for N = 101 and this class [default: runs/seed/models/accurate for"
                   " reaction_diffusion; none for transport: the uniform and smooth shapes alone].")
@click.option("--pde", type=click.Choice(["reaction_diffusion", "transport"]), default="reaction_diffusion", show_default=True)
@click.option("--plants", type=SchemaParam("--plants", low=2), default=64, show_default=True,
              help="Unseen plants, half Chebyshev (g ~ U(8.5, 9.5); transport U(2.7, 3.2)), half random smooth.")
@click.option("--rounds", type=SchemaParam("--rounds"), default=2, show_default=True, help="Bisections after the eps grid.")
@click.option("--out", "out_dir", type=PathParam("output folder"), default="runs/margin", show_default=True)
@ARCH
def experiment_margin(model_dir, pde, plants, rounds, out_dir, arch):
    """The measured stability margin: eps_crit per plant for perturbed kernels, beside the model's error and eps*."""
    from ..experiments.margin import run_margin
    model_dir = "runs/seed/models/accurate" if model_dir is None and pde == "reaction_diffusion" else model_dir  # seed's
    start_backend(arch)
    run_margin(model_dir, out_dir, plants=plants, rounds=rounds, pde=pde, log=lambda m: click.echo(m, err=True))
    click.echo((Path(out_dir) / "report.md").read_text())


