"""The commands that run one thing: ``simulate`` (a scenario), ``kernel`` (one gain kernel), ``view``
(a recording)."""

from __future__ import annotations

import json

import click

from ..core.paths import require
from .base import (
    ARCH,
    PRECISION,
    PathParam,
    Progress,
    SchemaParam,
    main,
    overrides_of,
    start_backend,
)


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
              help="Override a scenario value (TOML syntax), e.g. --set kernel.source=frozen. Repeatable.")
@click.option("--out", "out_dir", type=PathParam("output folder"), required=True,
              help="Folder for summary.json and trajectory.npz.")
@click.option("--record", "record_path", type=PathParam("output file"), default=None,
              help="Also write a Rerun recording (.rrd) of the run.")
@click.option("--record-plants", default="0", show_default=True,
              help="Comma-separated plant indices to record (among the logged field plants).")
@ARCH
@PRECISION
def simulate(scenario, plants, assignments, out_dir, record_path, record_plants, arch, precision):
    """Run SCENARIO (a TOML file or a built-in name: seed, seed-T1, transport, transport-gym) and save its logs."""
    import tisim
    from tisim.loop.scenario import resolve
    from tisim.loop.simulate import check_memory, claim_outputs
    config = resolve(scenario, plants=plants, overrides=overrides_of(assignments))  # every check before any work
    check_memory(config)
    claim_outputs(out_dir, record_path)
    indices = None
    if record_path:
        field = config["output"]["field_plants"]
        indices = _record_plants(record_plants, min(config["plant"]["plants"], 64 if field is None else field))
    start_backend(arch, precision)
    with Progress("step", "simulate") as progress:
        result = tisim.simulate(config, progress=progress)
    if record_path:  # first: a recording that cannot be written leaves no results behind, as its error says
        from ..viz.recording import record_simulation

        record_simulation(result, record_path, plants=indices)
    out = result.save(out_dir)
    summary = result.summary
    click.echo(f"{summary['plants']} plant(s), {summary['steps']} steps in {summary['wall_s']:.3f} s (+ {summary['compile_s']:.3f} s compiling) "
               f"({summary['plant_steps_per_s']:.3g} plant-steps/s); diverged: {sum(summary['diverged'])}"
               + (f"; kernel failed: {sum(summary['kernel_failed'])}" if any(summary["kernel_failed"]) else ""))
    finals = [v for v in summary["final_u_l2"] if v is not None]
    if finals:
        click.echo(f"final ||u||: median {sorted(finals)[len(finals) // 2]:.4g}, max {max(finals):.4g}")
    click.echo(f"wrote {out / 'summary.json'} and {out / 'trajectory.npz'}")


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
@ARCH
@PRECISION
def kernel(lambda_spec, nx, scheme, arch, precision):
    """Solve and print the gain kernel for LAMBDA_SPEC ('seed' = the Chebyshev g = 9 plant, or a number c)."""
    import numpy as np

    import tisim
    start_backend(arch, precision)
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

    from ..viz.viewer import check_recording, viewer_command, web_url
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


