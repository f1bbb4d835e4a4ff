"""The commands that make the data and the models: ``generate`` (a dataset store), ``train`` (a neural
operator)."""

from __future__ import annotations

from pathlib import Path

import click

from ..neural.plans import PLANS
from .base import (
    ARCH,
    PRECISION,
    RAY,
    PathParam,
    Progress,
    RenamedChoice,
    SchemaParam,
    executor_for,
    main,
    overrides_of,
    start_backend,
)


@main.command()
@click.argument("recipe")
@click.option("--out", "out_path", type=PathParam("output store"), required=True,
              help="The zarr store (a folder) to create or resume.")
@click.option("--plants", type=SchemaParam("--plants"), default=None, help="Number of plants (overrides plant.plants).")
@click.option("--set", "assignments", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a recipe value, e.g. --set dataset.sample_every=50. Repeatable.")
@ARCH
@PRECISION
@RAY
def generate(recipe, out_path, plants, assignments, arch, precision, ray_address):
    """Generate (lambda_hat, kernel) pairs for RECIPE (a TOML file or a built-in: seed, seed-varied, broad, ...,
    transport, transport-broad; docs/formats.md lists them) into OUT.

    Interrupted runs resume where they stopped when the same command is run again.  With --ray the
    batches run as Ray tasks; this process holds the store's lock and commits them in order (the
    store is the same, byte for byte), so OUT is a path on this machine (or a shared file system)."""
    from ..data.generate import check_dataset_size, resolve_recipe
    from ..data.generate import generate as run_generate
    config = resolve_recipe(recipe, plants=plants, overrides=overrides_of(assignments))
    plan = check_dataset_size(config, Path(out_path))
    click.echo(f"planned: {plan['pairs']:,} pairs in {plan['batches']} batch(es), about"
               f" {plan['bytes_on_disk'] / 2**20:,.1f} MiB on disk", err=True)
    samples = config["dataset"]["samples_per_plant"]
    with executor_for(ray_address, arch, precision) as executor, Progress("pair", "generate") as bar:
        start_backend(arch, precision)
        # committed pairs (a diverged plant's missing rows counted as done), with rate and ETA
        report = run_generate(recipe, out_path, plants=plants, overrides=overrides_of(assignments), executor=executor,
                              progress=lambda done, total, rows: bar(done * samples, plan["pairs"], stored=rows))
    click.echo(f"{report.rows} pairs in {report.path} ({report.batches} batches, {report.new_batches} new) in"
               f" {report.wall_s:.2f} s, {report.pairs_per_s:.0f} pairs/s, {report.bytes_on_disk / 2**20:.1f} MiB on disk")


@main.command()
@click.option("--data", "data_path", type=PathParam("input folder"), required=True,
              help="A dataset store written by tisim generate.")
@click.option("--config", "config_name",
              type=RenamedChoice(sorted(PLANS)), default="accurate", show_default=True,
              help="Architecture and training plan (a fixed number of epochs); transport* for transport stores.")
@click.option("--out", "out_dir", type=PathParam("output folder"), required=True, help="Model directory.")
@click.option("--epochs", type=SchemaParam("--epochs"), default=None, help="Override the plan's number of epochs.")
@click.option("--max-minutes", type=SchemaParam("--max-minutes"), default=None,
              help="Stop (resumably) after this many minutes.")
@click.option("--seed", type=SchemaParam("--seed"), default=0, show_default=True)
@ARCH
def train(data_path, config_name, out_dir, epochs, max_minutes, seed, arch):
    """Train a neural operator (DeepONet or FNO) on DATA; resumes from OUT/train_state.pt if present."""
    from ..neural.training import train as run_train
    start_backend(arch)
    with Progress("epoch", "train") as bar:
        metrics = run_train(data_path, config_name, out_dir, epochs=epochs, seed=seed, max_minutes=max_minutes,
                            progress=lambda epoch, total, loss, test: bar(epoch, total, loss=f"{loss:.3g}",
                                                                           test_rel_l2=f"{test:.3%}"))
    test = metrics["test"] or {}

    def pct(key):
        return "-" if test.get(key) is None else f"{test[key]:.3%}"

    click.echo(f"{metrics['epochs_done']} epochs in {metrics['train_seconds']:.1f} s; test rel. L2 mean {pct('mean')},"
               f" median {pct('median')}, p90 {pct('p90')}, max {pct('max')}; model in {out_dir}")
    if metrics["cut_short"]:
        click.echo(f"--max-minutes stopped training after {metrics['epochs_done']} of {metrics['epochs_planned']} "
                   "epochs: run the same command again to finish it", err=True)


