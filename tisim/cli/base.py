"""What every command shares: the option types (paths by what they are, numbers by the schema), the
progress bar, the backend's one entry point, Ray's executor, and the ``main`` group that turns every
error into one ``Error:`` line."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys

import click

from ..core.options import COMMAND
from ..core.paths import require
from ..errors import InputError, Terminated, interrupted, one_line, sigterm_as_interrupt

__all__ = ["main", "Checked", "PathParam", "SchemaParam", "RenamedChoice", "overrides_of", "Progress", "ARCH", "RAY",
           "PRECISION", "Group", "start_backend", "executor_for"]


class Checked(click.ParamType):
    """A click type whose value ``check(value, option_name)`` converts or refuses (a one-line InputError)."""

    def __init__(self, name: str, check) -> None:
        self.name, self.check = name, check

    def convert(self, value, param, ctx):
        option = param.opts[0] if param is not None and getattr(param, "opts", None) else self.name
        try:
            return self.check(value, option)
        except InputError as error:  # click names the option itself
            self.fail(str(error).removeprefix(f"{option} "), param, ctx)


def PathParam(expects: str) -> Checked:  # noqa: N802 (a click type)
    """A path option judged by what the path is (:func:`tisim.core.paths.require`)."""
    return Checked("path", lambda value, option: require(value, expects, option))


def SchemaParam(key: str, **changes) -> Checked:  # noqa: N802 (a click type)
    """A numeric option by the schema (:data:`tisim.core.options.COMMAND`; ``changes`` e.g. ``low=2``)."""
    option = dataclasses.replace(COMMAND[key], **changes)
    return Checked("integer" if option.kind == "int" else "number", option.parse)


def overrides_of(assignments: tuple[str, ...]) -> dict:
    from ..loop.scenario import parse_assignment  # the loop's modules (Taichi) only for a command that runs one

    merged: dict = {}
    for section, key, value in map(parse_assignment, assignments):
        merged.setdefault(section, {})[key] = value
    return merged


class Progress:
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


ARCH = click.option("--arch", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
                     envvar="TISIM_ARCH", help="Taichi backend, and torch's device (auto: CUDA where a GPU is present,"
                     " else the CPU; env TISIM_ARCH).")
RAY = click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None, metavar="[ADDRESS]",
                    help="Run the plants as Ray tasks: --ray alone starts a local Ray for the run; --ray auto, HOST:PORT"
                    " or ray://HOST:PORT joins a running cluster (needs tisim[distributed]; --arch cuda asks for a"
                    " quarter GPU a task).")
PRECISION = click.option("--precision", type=click.Choice(["f64", "f32"]), default="f64", show_default=True,
                          envvar="TISIM_PRECISION")


class Group(click.Group):
    """Turns every exception a command raises into one ``Error:`` line (unless --debug); SIGTERM as Ctrl-C."""

    group_class = type  # subgroups (experiment) are _Groups too: their commands are named "experiment sweep"

    def invoke(self, ctx: click.Context):
        try:
            with sigterm_as_interrupt() if ctx.parent is None else contextlib.nullcontext():
                return super().invoke(ctx)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except (KeyboardInterrupt, Exception) as error:
            if debug_on(ctx):
                raise
            command = " ".join(name for name in (ctx.parent and ctx.info_name, ctx.invoked_subcommand) if name)
            if isinstance(error, KeyboardInterrupt):
                click.echo(f"Error: {interrupted(command, isinstance(error, Terminated))}", err=True)
                ctx.exit(143 if isinstance(error, Terminated) else 130)
            click.echo(f"Error: {one_line(error, command)}", err=True)
            ctx.exit(1)


def debug_on(ctx: click.Context) -> bool:
    return bool((ctx.obj or {}).get("debug")) or os.environ.get("TISIM_DEBUG", "") not in ("", "0")


def start_backend(arch: str, precision: str = "f64") -> None:
    """The one entry point that picks the backend: Taichi's arch, and with it torch's device."""
    import tisim
    tisim.init(arch=arch, precision=precision)


@contextlib.contextmanager
def executor_for(address: str | None, arch: str, precision: str = "f64"):
    """None without --ray; else a Ray executor, connected (or a local Ray started) for the block."""
    if address is None:
        yield None
        return
    from ..distributed.ray_backend import RayExecutor, connect
    with connect(address):
        executor = RayExecutor(arch=arch, precision=precision)
        click.echo(f"ray: {executor.workers} worker(s) at {address}", err=True)
        yield executor


class RenamedChoice(click.Choice):  # the old name (tisim.neural.registry.RENAMED) refused with the new one
    def convert(self, value, param, ctx):
        if value == "seed":
            self.fail("'seed' is now called 'paper'", param, ctx)
        return super().convert(value, param, ctx)



@click.group(cls=Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="tisim")
@click.option("--debug", is_flag=True, help="Show Python tracebacks (for bug reports); env TISIM_DEBUG=1.")
@click.pass_context
def main(ctx: click.Context, debug: bool) -> None:
    """tisim: adaptive boundary control of PDEs (reaction-diffusion, transport) with neural-operator gain kernels."""
    ctx.obj = {"debug": debug}
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)  # zarr's pending reads after an error: no noise


