"""The ``tisim`` command line.  Every command is a thin layer over the Python API.

A user's mistake or an environment fault (a bad key or path, a damaged or unwritable file, a full disk, too little
memory, Ctrl-C or SIGTERM, exit 143) ends in one line, ``Error: ...`` (tisim.errors), and a non-zero exit;
``--debug`` (or ``TISIM_DEBUG=1``) shows the traceback instead, for bug reports."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

import click

from .core.options import COMMAND
from .core.paths import require
from .errors import InputError, Terminated, interrupted, one_line, sigterm_as_interrupt
from .loop.scenario import parse_assignment


class _Checked(click.ParamType):
    """A click type whose value ``check(value, option_name)`` converts or refuses (a one-line InputError)."""

    def __init__(self, name: str, check) -> None:
        self.name, self.check = name, check

    def convert(self, value, param, ctx):
        option = param.opts[0] if param is not None and getattr(param, "opts", None) else self.name
        try:
            return self.check(value, option)
        except InputError as error:  # click names the option itself
            self.fail(str(error).removeprefix(f"{option} "), param, ctx)


def PathParam(expects: str) -> _Checked:  # noqa: N802 (a click type)
    """A path option judged by what the path is (:func:`tisim.core.paths.require`)."""
    return _Checked("path", lambda value, option: require(value, expects, option))


def SchemaParam(key: str, **changes) -> _Checked:  # noqa: N802 (a click type)
    """A numeric option by the schema (:data:`tisim.core.options.COMMAND`; ``changes`` e.g. ``low=2``)."""
    option = dataclasses.replace(COMMAND[key], **changes)
    return _Checked("integer" if option.kind == "int" else "number", option.parse)


def _overrides(assignments: tuple[str, ...]) -> dict:
    merged: dict = {}
    for section, key, value in map(parse_assignment, assignments):
        merged.setdefault(section, {})[key] = value
    return merged


class _Progress:
    """A tqdm bar on a terminal, nothing in scripts and CI (tqdm's disable=None); made on the first
    report (when the total is known); ``with`` closes it."""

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


_arch = click.option("--arch", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
                     envvar="TISIM_ARCH", help="Taichi backend, and torch's device (auto: CUDA where a GPU is present,"
                     " else the CPU; env TISIM_ARCH).")
_ray = click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None, metavar="[ADDRESS]",
                    help="Run the plants as Ray tasks: --ray alone starts a local Ray for the run; --ray auto, HOST:PORT"
                    " or ray://HOST:PORT joins a running cluster (needs tisim[distributed]; --arch cuda asks for a"
                    " quarter GPU a task).")
_precision = click.option("--precision", type=click.Choice(["f64", "f32"]), default="f64", show_default=True,
                          envvar="TISIM_PRECISION")


class _Group(click.Group):
    """Turns every exception a command raises into one ``Error:`` line (unless --debug); SIGTERM as Ctrl-C."""

    group_class = type  # subgroups (experiment) are _Groups too: their commands are named "experiment sweep"

    def invoke(self, ctx: click.Context):
        try:
            with sigterm_as_interrupt() if ctx.parent is None else contextlib.nullcontext():
                return super().invoke(ctx)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except (KeyboardInterrupt, Exception) as error:
            if _debug(ctx):
                raise
            command = " ".join(name for name in (ctx.parent and ctx.info_name, ctx.invoked_subcommand) if name)
            if isinstance(error, KeyboardInterrupt):
                click.echo(f"Error: {interrupted(command, isinstance(error, Terminated))}", err=True)
                ctx.exit(143 if isinstance(error, Terminated) else 130)
            click.echo(f"Error: {one_line(error, command)}", err=True)
            ctx.exit(1)


def _debug(ctx: click.Context) -> bool:
    return bool((ctx.obj or {}).get("debug")) or os.environ.get("TISIM_DEBUG", "") not in ("", "0")


def _start(arch: str, precision: str = "f64") -> None:
    """The one entry point that picks the backend: Taichi's arch, and with it torch's device."""
    import tisim
    tisim.init(arch=arch, precision=precision)


@contextlib.contextmanager
def _executor(address: str | None, arch: str, precision: str = "f64"):
    """None without --ray; else a Ray executor, connected (or a local Ray started) for the block."""
    if address is None:
        yield None
        return
    from .distributed.ray_backend import RayExecutor, connect
    with connect(address):
        executor = RayExecutor(arch=arch, precision=precision)
        click.echo(f"ray: {executor.workers} worker(s) at {address}", err=True)
        yield executor


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="tisim")
@click.option("--debug", is_flag=True, help="Show Python tracebacks (for bug reports); env TISIM_DEBUG=1.")
@click.pass_context
def main(ctx: click.Context, debug: bool) -> None:
    """tisim: adaptive boundary control of reaction-diffusion PDEs with neural-operator gain kernels."""
    ctx.obj = {"debug": debug}
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)  # zarr's pending reads after an error: no noise


def _record_plants(text: str, field_plants: int) -> list[int]:
    try:
        indices = [int(i) for i in text.split(",") if i.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated plant indices, got {text!r}",
                                 param_hint="--record-plants") from None
    wrong = [i for i in indices if not 0 <= i < field_plants]
    if wrong or not indices:
        raise click.BadParameter(f"{wrong or text!r}: the recorded plants must be among the {field_plants} logged field"
                                 " plants (raise output.field_plants to log more)", param_hint="--record-plants")
    return indices


@main.command()
@click.argument("scenario")
@click.option("--plants", type=SchemaParam("--plants"), default=None, help="Number of plants (overrides plant.plants).")
@click.option("--set", "assignments", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a scenario value (TOML syntax), e.g. --set kernel.backend=frozen. Repeatable.")
@click.option("--out", "out_dir", type=PathParam("output folder"), required=True,
              help="Folder for summary.json and trajectory.npz.")
@click.option("--record", "record_path", type=PathParam("output file"), default=None,
              help="Also write a Rerun recording (.rrd) of the run.")
@click.option("--record-plants", default="0", show_default=True,
              help="Comma-separated plant indices to record (among the logged field plants).")
@_arch
@_precision
def simulate(scenario, plants, assignments, out_dir, record_path, record_plants, arch, precision):
    """Run SCENARIO (a TOML file or a built-in name: seed, seed-T1, transport, transport-gym) and save its logs."""
    import tisim
    from tisim.loop.scenario import resolve
    from tisim.loop.simulate import check_memory, claim_outputs
    config = resolve(scenario, plants=plants, overrides=_overrides(assignments))  # every check before any work
    check_memory(config)
    claim_outputs(out_dir, record_path)
    indices = None
    if record_path:
        field = config["output"]["field_plants"]
        indices = _record_plants(record_plants, min(config["plant"]["plants"], 64 if field is None else field))
    _start(arch, precision)
    with _Progress("step", "simulate") as progress:
        result = tisim.simulate(config, progress=progress)
    if record_path:  # first: a recording that cannot be written leaves no results behind, as its error says
        from .viz.recording import record_simulation

        record_simulation(result, record_path, plants=indices)
    out = result.save(out_dir)
    summary = result.summary
    click.echo(f"{summary['plants']} plant(s), {summary['steps']} steps in {summary['wall_s']:.3f} s "
               f"({summary['plant_steps_per_s']:.3g} plant-steps/s); diverged: {sum(summary['diverged'])}"
               + (f"; kernel failed: {sum(summary['kernel_failed'])}" if any(summary["kernel_failed"]) else ""))
    finals = [v for v in summary["final_u_l2"] if v is not None]
    if finals:
        click.echo(f"final ||u||: median {sorted(finals)[len(finals) // 2]:.4g}, max {max(finals):.4g}")
    click.echo(f"wrote {out / 'summary.json'} and {out / 'trajectory.npz'}")


@main.command()
@click.argument("recipe")
@click.option("--out", "out_path", type=PathParam("output store"), required=True,
              help="The zarr store (a folder) to create or resume.")
@click.option("--plants", type=SchemaParam("--plants"), default=None, help="Number of plants (overrides plant.plants).")
@click.option("--set", "assignments", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a recipe value, e.g. --set dataset.sample_every=50. Repeatable.")
@_arch
@_precision
@_ray
def generate(recipe, out_path, plants, assignments, arch, precision, ray_address):
    """Generate (lambda_hat, kernel) pairs for RECIPE (a TOML file or built-in: seed, smooth) into OUT.

    Interrupted runs resume where they stopped when the same command is run again.  With --ray the
    batches run as Ray tasks; this process holds the store's lock and commits them in order (the
    store is the same, byte for byte), so OUT is a path on this machine (or a shared file system)."""
    from .data.generate import check_dataset_size, resolve_recipe
    from .data.generate import generate as run_generate
    config = resolve_recipe(recipe, plants=plants, overrides=_overrides(assignments))
    plan = check_dataset_size(config, Path(out_path))
    click.echo(f"planned: {plan['pairs']:,} pairs in {plan['batches']} batch(es), about"
               f" {plan['bytes_on_disk'] / 2**20:,.1f} MiB on disk", err=True)
    samples = config["dataset"]["samples_per_plant"]
    with _executor(ray_address, arch, precision) as executor, _Progress("pair", "generate") as bar:
        _start(arch, precision)
        # committed pairs (a diverged plant's missing rows counted as done), with rate and ETA
        report = run_generate(recipe, out_path, plants=plants, overrides=_overrides(assignments), executor=executor,
                              progress=lambda done, total, rows: bar(done * samples, plan["pairs"], stored=rows))
    click.echo(f"{report.rows} pairs in {report.path} ({report.batches} batches, {report.new_batches} new) in"
               f" {report.wall_s:.2f} s, {report.pairs_per_s:.0f} pairs/s, {report.bytes_on_disk / 2**20:.1f} MiB on disk")


class _RenamedChoice(click.Choice):  # the old name (tisim.neural.registry.RENAMED) refused with the new one
    def convert(self, value, param, ctx):
        if value == "seed":
            self.fail("'seed' is now called 'paper'", param, ctx)
        return super().convert(value, param, ctx)


@main.command()
@click.option("--data", "data_path", type=PathParam("input folder"), required=True,
              help="A dataset store written by tisim generate.")
@click.option("--config", "config_name",
              type=_RenamedChoice(["accurate", "light", "paper", "tiny", "fno", "fno-tiny"]), default="accurate",
              show_default=True, help="Architecture and training plan (a fixed number of epochs).")
@click.option("--out", "out_dir", type=PathParam("output folder"), required=True, help="Model directory.")
@click.option("--epochs", type=SchemaParam("--epochs"), default=None, help="Override the plan's number of epochs.")
@click.option("--max-minutes", type=SchemaParam("--max-minutes"), default=None,
              help="Stop (resumably) after this many minutes.")
@click.option("--seed", type=SchemaParam("--seed"), default=0, show_default=True)
@_arch
def train(data_path, config_name, out_dir, epochs, max_minutes, seed, arch):
    """Train a neural operator (DeepONet or FNO) on DATA; resumes from OUT/train_state.pt if present."""
    from .neural.training import train as run_train
    _start(arch)
    with _Progress("epoch", "train") as bar:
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


@main.group()
def experiment() -> None:
    """End-to-end experiments: the paper's seed experiment, the transport benchmark, a plant sweep, the stability margin."""


@experiment.command("seed")
@click.option("--quick", is_flag=True, help="A minutes-long version (tiny data and network) for CI.")
@click.option("--out", "out_dir", type=PathParam("output folder"), default="runs/seed", show_default=True,
              help="Folder for report.md, report.json, the dataset and the model.")
@click.option("--recordings", "recordings_dir", type=PathParam("output folder"), default=None,
              help="Folder for the .rrd recordings (default recordings/, or OUT when --out is given).")
@click.option("--config", "config_name", type=_RenamedChoice(["accurate", "light", "paper"]), default="accurate",
              show_default=True, help="Training plan: a fixed number of epochs, so the same weights on every run.")
@click.option("--max-train-minutes", type=SchemaParam("--max-train-minutes"), default=None,
              help="Stop training after the epoch that passes this (the report says so); run again to continue it.")
@_arch
def experiment_seed(quick, out_dir, recordings_dir, config_name, max_train_minutes, arch):
    """Reproduce the paper's experiment end to end and write a report beside the paper's figures."""
    from .experiments.seed import run_seed_experiment
    if recordings_dir is None:  # recordings/, or OUT where --out is given
        recordings_dir = out_dir if click.get_current_context().get_parameter_source("out_dir").name != "DEFAULT" else "recordings"
    _start(arch)
    report = run_seed_experiment(out_dir, quick=quick, config=config_name, recordings_dir=recordings_dir,
                                 max_train_minutes=max_train_minutes, log=lambda m: click.echo(m, err=True))
    click.echo((Path(out_dir) / "report.md").read_text())
    click.echo(f"total {report['timings']['total_s']:.1f} s; report in {out_dir}/report.md, report.json")


@experiment.command("transport")
@click.option("--quick", is_flag=True, help="Seconds to a minute (tiny data, 2 epochs): for tests.")
@click.option("--out", "out_dir", type=PathParam("output folder"), default="runs/transport", show_default=True,
              help="Folder for report.md, report.json, the dataset, the models and the .rrd recordings.")
@_arch
def experiment_transport(quick, out_dir, arch):
    """The adaptive transport benchmark end to end: open, FD and neural loops, its data, a DeepONet and an FNO."""
    from .experiments.transport import run_transport_experiment
    _start(arch)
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
@_arch
@_ray
def experiment_sweep(model_dir, plants, t_end, neural_update_every, out_dir, arch, ray_address):
    """Many unseen plants with the fd, neural and frozen kernels: regulated fraction, ||u|| and kernel error.

    With --ray each run's plants are sharded across Ray tasks (MODEL must be readable at the same path on every
    node); the table, per-plant files and recordings are those of the local sweep."""
    from .experiments.sweep import run_sweep
    with _executor(ray_address, arch) as executor:
        _start(arch)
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
@_arch
def experiment_margin(model_dir, pde, plants, rounds, out_dir, arch):
    """The measured stability margin: eps_crit per plant for perturbed kernels, beside the model's error and eps*."""
    from .experiments.margin import run_margin
    model_dir = "runs/seed/models/accurate" if model_dir is None and pde == "reaction_diffusion" else model_dir  # seed's
    _start(arch)
    run_margin(model_dir, out_dir, plants=plants, rounds=rounds, pde=pde, log=lambda m: click.echo(m, err=True))
    click.echo((Path(out_dir) / "report.md").read_text())


def _lambda_of(spec: str, nx: int):
    import tisim
    if spec == "seed":
        return tisim.families.chebyshev(nx, 9.0)
    try:
        value = float(spec)
    except ValueError:
        raise click.BadParameter(f"expected 'seed' or a number c (constant lambda = c), got {spec!r}",
                                 param_hint="LAMBDA_SPEC") from None
    return tisim.families.constant(nx, value)


@main.command()
@click.argument("lambda_spec", default="seed")
@click.option("--nx", type=SchemaParam("--nx"), default=101, show_default=True)
@click.option("--scheme", type=click.Choice(["second_order", "seed"]), default="second_order", show_default=True)
@_arch
@_precision
def kernel(lambda_spec, nx, scheme, arch, precision):
    """Solve and print the gain kernel for LAMBDA_SPEC ('seed' = the Chebyshev g = 9 plant, or a number c)."""
    import numpy as np

    import tisim
    _start(arch, precision)
    k = tisim.solve_kernel(_lambda_of(lambda_spec, nx), scheme=scheme)
    row = k[-1]
    click.echo(json.dumps({"nx": nx, "scheme": scheme, "k_1_1": float(k[-1, -1]), "max_abs_k": float(np.abs(k).max()),
                           "argmax_y_on_x1": float(np.argmax(np.abs(row)) / (nx - 1)),
                           "k_1_y_every_10": [round(float(v), 4) for v in row[:: max(1, (nx - 1) // 10)]]},
                          indent=2, allow_nan=False))


@main.command()
@click.argument("recording", type=click.Path())
@click.option("--web", is_flag=True, help="Serve the web viewer on 127.0.0.1 and print its URL (instead of the native viewer).")
@click.option("--web-port", type=SchemaParam("--port"), default=9090, show_default=True,
              help="HTTP port of the web viewer (with --web).")
@click.option("--grpc-port", type=SchemaParam("--port"), default=9876, show_default=True,
              help="Port the recording is served from (with --web).")
def view(recording, web, web_port, grpc_port):
    """Open RECORDING (a .rrd file) in the Rerun viewer; Ctrl-C stops a --web server."""
    import subprocess

    from .viz.viewer import check_recording, viewer_command, web_url
    try:
        path = check_recording(require(recording, "input file", "RECORDING"))
    except ValueError as error:
        raise click.ClickException(str(error)) from None
    if web:
        click.echo(f"serving {path}: open {web_url(web_port, grpc_port)}  (Ctrl-C to stop)")
    try:
        code = subprocess.call(viewer_command(path, web=web, web_port=web_port, grpc_port=grpc_port))
    except KeyboardInterrupt:
        code = 0
    except OSError as error:
        raise click.ClickException(f"cannot start the Rerun viewer: {error}") from None
    if code:
        raise click.ClickException(f"the Rerun viewer exited with status {code}")


if __name__ == "__main__":  # pragma: no cover
    main()
