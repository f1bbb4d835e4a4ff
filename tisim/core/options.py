"""The one option schema: every option's type, range, the bounds of what it feeds, and when it applies.

An :class:`Option` checks one value (a Python or numpy scalar, from TOML, the command line or
the Python API) and returns it in its canonical type, or raises one
:class:`~tisim.errors.InputError` naming the option.  The same table serves every surface:

- TOML scenarios, ``--set`` and ``resolve(dict)`` (:func:`tisim.loop.scenario.resolve`, which the
  env's constructor also calls): :data:`SCENARIO` and :data:`DATASET`;
- the command line's numeric options (:data:`COMMAND`, as click types in :mod:`tisim.cli`);
- quantities derived from several options (:func:`check_steps`: ``grid.t_end / grid.dt`` steps).

Rules, each a kind of hole closed:

- integers are integers: ``1.5`` is refused (a whole float ``3.0`` is taken as 3), bools are not
  numbers, numpy scalars (``np.int64``, ``np.float32``) are numbers;
- every number is finite (``nan``, ``inf`` refused), and every integer that reaches a compiled
  kernel is bounded by what the kernel takes (a 32-bit argument: :data:`INT32_MAX`);
- an option that has no effect under the other settings is refused when the user set it
  (``plant.g_range`` on a constant family, ``kernel.model`` with ``kernel.source = 'fd'``), and
  its checks do not run against its default when it is switched off (``dataset.early_every``
  without ``dataset.early_until``).
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = ["INT32_MAX", "INT64_MAX", "Option", "SCENARIO", "DATASET", "COMMAND", "as_integer", "as_real",
           "as_flag", "environment_choice", "environment_integer", "check_steps", "resolve_dataset", "is_number"]

#: the largest count a compiled (Taichi) kernel's 32-bit integer argument holds
INT32_MAX = 2**31 - 1
#: the largest seed (seeds are kept as int64)
INT64_MAX = 2**63 - 1


def is_number(value) -> bool:
    """A real scalar: Python int/float or a numpy integer/floating scalar (numpy registers them), never a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _shown(value) -> str:
    return repr(value.item()) if isinstance(value, np.generic) else repr(value)


def as_integer(value, key: str, low: int | None = None, high: int | None = None, feeds: str = "") -> int:
    """``value`` as an int in [low, high]; refuses fractions, bools, non-numbers and non-finite values."""
    if not is_number(value):
        raise InputError(f"{key} must be an integer, got {_shown(value)}")
    if isinstance(value, numbers.Integral):
        number = int(value)
    else:
        as_float = float(value)
        if not math.isfinite(as_float):
            raise InputError(f"{key} must be a finite integer, got {_shown(value)}")
        if not as_float.is_integer():
            raise InputError(f"{key} must be an integer, got {_shown(value)}")
        number = int(as_float)
    if low is not None and number < low:
        raise InputError(f"{key} must be >= {low}, got {number}")
    if high is not None and number > high:
        why = f" ({feeds})" if feeds else ""
        raise InputError(f"{key} must be <= {high}{why}, got {number}")
    return number


def as_real(value, key: str, low: float | None = None, high: float | None = None, *, low_open: bool = False,
            feeds: str = "") -> float:
    """``value`` as a finite float in its range (``low_open``: ``> low`` rather than ``>= low``)."""
    if not is_number(value):
        raise InputError(f"{key} must be a number, got {_shown(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise InputError(f"{key} must be finite, got {_shown(value)}")
    if low is not None and (number <= low if low_open else number < low):
        raise InputError(f"{key} must be {'>' if low_open else '>='} {low:g}, got {number!r}")
    if high is not None and number > high:
        why = f" ({feeds})" if feeds else ""
        raise InputError(f"{key} must be <= {high:g}{why}, got {number!r}")
    return number


def as_flag(value, key: str) -> bool:
    """``value`` as a bool: True or False (numpy's bool too), nothing else ("yes", 1, None are refused)."""
    if not isinstance(value, (bool, np.bool_)):
        raise InputError(f"{key} must be True or False, got {_shown(value)}")
    return bool(value)


def environment_choice(name: str, default: str, choices) -> str:
    """The environment variable ``name`` (``default`` when unset or empty), one of ``choices``; refused
    naming the variable."""
    value = os.environ.get(name, "") or default
    if value not in choices:
        raise InputError(f"environment variable {name} must be one of {list(choices)}, got {value!r}: set it to one"
                         f" of them, or unset it")
    return value


def environment_integer(name: str, default: int, low: int = 0, high: int | None = None) -> int:
    """The environment variable ``name`` as an integer in [low, high] (``default`` when unset or empty)."""
    text = os.environ.get(name, "").strip()
    if not text:
        return default
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"environment variable {name} must be an integer, got {text[:40]!r}: set it to a whole"
                         " number, or unset it") from None
    return as_integer(value, f"environment variable {name}", low, high)


@dataclass(frozen=True)
class Option:
    """One option: its ``kind`` ("int", "float", "bool", "choice", "range", "text"), range and applicability.

    ``feeds`` says what the upper bound protects; ``applies(config)`` whether the option has any
    effect under the (resolved) other settings, ``when`` the same in words.
    """

    key: str
    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    none_ok: bool = False
    choices: tuple = ()
    feeds: str = ""
    help: str = ""
    applies: Callable[[dict], bool] | None = None
    when: str = ""

    def check(self, value, name: str | None = None) -> Any:
        key = name or self.key
        if value is None and self.none_ok:
            return None
        if self.kind == "int":
            return as_integer(value, key, None if self.low is None else int(self.low),
                              None if self.high is None else int(self.high), self.feeds)
        if self.kind == "float":
            return as_real(value, key, self.low, self.high, low_open=self.low_open, feeds=self.feeds)
        if self.kind == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise InputError(f"{key} must be true or false, got {_shown(value)}")
            return bool(value)
        if self.kind == "choice":
            if not isinstance(value, str) or value not in self.choices:
                raise InputError(f"{key} must be one of {sorted(self.choices)}, got {_shown(value)}")
            return value
        if self.kind == "range":
            if not (isinstance(value, (list, tuple)) and len(value) == 2):
                raise InputError(f"{key} must be a list [low, high], got {_shown(value)}")
            low, high = (as_real(v, key, self.low, self.high, feeds=self.feeds) for v in value)
            if low > high:
                raise InputError(f"{key} must have low <= high, got {list(value)!r}")
            return [low, high]
        if self.kind == "text":
            if not isinstance(value, str) or not value:
                raise InputError(f"{key} must be a non-empty string, got {_shown(value)}")
            return value
        raise ValueError(f"unknown option kind {self.kind!r}")

    def parse(self, value, name: str | None = None) -> Any:
        """``value`` (text from the command line, or a value) parsed as the option's kind, then checked."""
        if isinstance(value, str) and self.kind in ("int", "float"):
            try:
                value = int(value.strip()) if self.kind == "int" else float(value.strip())
            except ValueError:
                kind = "an integer" if self.kind == "int" else "a number"
                raise InputError(f"{name or self.key} must be {kind}, got {value!r}") from None
        return self.check(value, name)

    def refuse_unused(self, config: dict) -> None:
        """Refuse a value the user set for an option that has no effect under ``config``."""
        if self.applies is not None and not self.applies(config):
            raise InputError(f"{self.key} has no effect unless {self.when}; remove it (or set {self.when})")


def _family(name: str) -> Callable[[dict], bool]:
    return lambda config: config["plant"]["lambda"].get("family") == name


_KERNEL_I32 = "a 32-bit integer argument of the compiled kernel"
_RANDOM_SMOOTH_MODES = 1024

#: The scenario's options (sections grid, plant, adaptation, kernel, output); the family keys of
#: plant.lambda are ``plant.lambda.<name>``.  Profiles (u0, lambda_hat0, lambda values) are numbers
#: or lists of nx numbers, each checked as the "float" option of the same key.
SCENARIO: dict[str, Option] = {o.key: o for o in [
    Option("grid.nx", "int", 3, 20001, feeds="N x N kernels indexed by 32-bit integers in the compiled kernels"),
    Option("grid.dt", "float", 0.0, low_open=True),
    Option("grid.t_end", "float", 0.0, low_open=True),
    Option("plant.plants", "int", 1, INT32_MAX, feeds=_KERNEL_I32),
    Option("plant.pde", "choice"),
    Option("plant.seed", "int", 0, INT64_MAX, feeds="seeds are kept as 64-bit integers"),
    Option("plant.g_range", "range", none_ok=True, applies=_family("chebyshev"),
           when="plant.lambda.family = 'chebyshev'"),
    Option("plant.c_range", "range", none_ok=True, applies=_family("constant"),
           when="plant.lambda.family = 'constant'"),
    Option("plant.u0", "float"),
    # g (c) beside g_range (c_range) is the family's placeholder, drawn over per plant: built-in recipes
    # (broad) set both, and their stores' fingerprints include it, so it is not refused
    Option("plant.lambda.g", "float"),
    Option("plant.lambda.c", "float"),
    Option("plant.lambda.amplitude", "float"),
    Option("plant.lambda.offset", "float"),
    Option("plant.lambda.modes", "int", 1, _RANDOM_SMOOTH_MODES,
           feeds="the (modes, N) Chebyshev basis of the random series"),
    Option("plant.lambda.bound", "float", 0.0, low_open=True),
    Option("plant.lambda.mean", "float"),
    Option("plant.lambda.decay", "float"),
    Option("plant.lambda.values", "float"),
    Option("adaptation.gain", "float", 0.0, low_open=True),
    Option("adaptation.lambda_hat0", "float"),
    Option("adaptation.lambda_bar", "float", 0.0, low_open=True, none_ok=True),
    Option("kernel.source", "choice"),
    Option("kernel.scheme", "choice"),
    Option("kernel.quadrature", "choice"),
    Option("kernel.update_every", "int", 1, INT32_MAX, feeds=_KERNEL_I32,
           applies=lambda c: c["kernel"]["source"] in ("fd", "neural"), when="kernel.source is 'fd' or 'neural'"),
    Option("kernel.model", "text", none_ok=True, applies=lambda c: c["kernel"]["source"] == "neural",
           when="kernel.source = 'neural'"),
    Option("kernel.reference", "bool"),
    Option("output.log_every", "int", 1, INT32_MAX, feeds=_KERNEL_I32),
    Option("output.field_plants", "int", 0, INT32_MAX, none_ok=True, feeds=_KERNEL_I32),
    Option("output.divergence_bound", "float", 0.0, low_open=True),
]}

#: The dataset section of a recipe (:mod:`tisim.data.generate`).
DATASET: dict[str, Option] = {o.key: o for o in [
    Option("dataset.sample_every", "int", 1, INT32_MAX, feeds=_KERNEL_I32),
    Option("dataset.samples_per_plant", "int", 1, INT32_MAX, none_ok=True),
    Option("dataset.memory_budget_mb", "int", 1, 2**40, feeds="a budget in MiB (2^40 MiB is an exbibyte)"),
    Option("dataset.batch_plants", "int", 0, INT32_MAX, feeds=_KERNEL_I32),
    Option("dataset.chunk_rows", "int", 1, INT32_MAX),
    Option("dataset.kernel_dtype", "choice", choices=("float64", "float32")),
    # the store's codecs (tisim.data.chunks.CODECS; core imports no data: tests/test_generate.py checks they agree)
    Option("dataset.codec", "choice", choices=("lz4", "zstd1", "zstd3", "zstd5")),
    Option("dataset.early_until", "float", 0.0),
    Option("dataset.early_every", "int", 1, INT32_MAX, feeds=_KERNEL_I32,
           applies=lambda c: c["dataset"]["early_until"] > 0, when="dataset.early_until > 0"),
]}

#: The command line's numeric options (each command's own; --plants and --nx feed the scenario's).
COMMAND: dict[str, Option] = {o.key: o for o in [
    Option("--plants", "int", 1, INT32_MAX, feeds=_KERNEL_I32),
    Option("--epochs", "int", 1, INT32_MAX),
    Option("--max-minutes", "float", 0.0, 1e7, low_open=True, feeds="about 19 years"),
    Option("--max-train-minutes", "float", 0.0, 1e7, low_open=True, feeds="about 19 years"),
    Option("--seed", "int", 0, INT64_MAX, feeds="seeds are kept as 64-bit integers"),
    Option("--t-end", "float", 0.0, low_open=True),
    Option("--neural-update-every", "int", 1, INT32_MAX, feeds=_KERNEL_I32),
    Option("--rounds", "int", 0, 8),
    Option("--nx", "int", 3, 20001, feeds="N x N kernels indexed by 32-bit integers in the compiled kernels"),
    Option("--port", "int", 1, 65535),  # 0 would ask the OS for any port, and the printed URL would be wrong
]}


def resolve_dataset(values: dict, defaults: dict, *, given: set[str], t_end: float, steps: int,
                    error: type[Exception] = InputError) -> dict:
    """A recipe's ``[dataset]`` section checked by :data:`DATASET` (``values`` over ``defaults``).

    ``given``: the keys the user set (a key at its default counts as unset), ``steps`` the run's
    step count: ``samples_per_plant`` fits in it, ``early_until`` in ``[0, t_end]``, and
    ``early_every`` (checked only when ``early_until > 0``) in ``[1, sample_every]``.
    """
    try:
        unknown = sorted(set(values) - {key.split(".", 1)[1] for key in DATASET})
        if unknown:
            raise InputError(f"unknown key dataset.{unknown[0]}; expected one of {sorted(defaults)}")
        dataset = {**defaults, **values}
        for name in dataset:
            option = DATASET[f"dataset.{name}"]
            dataset[name] = option.check(dataset[name])
        available = steps // dataset["sample_every"]
        if dataset["samples_per_plant"] is None:
            dataset["samples_per_plant"] = max(available, 1)
        as_integer(dataset["samples_per_plant"], "dataset.samples_per_plant", 1, available + 1,
                   "the samples a run of grid.t_end / grid.dt steps holds at dataset.sample_every")
        as_real(dataset["early_until"], "dataset.early_until", 0.0, t_end, feeds=f"grid.t_end = {t_end}")
        config = {"dataset": dataset}
        for name in sorted(given):
            if name in dataset and dataset[name] != defaults.get(name):
                DATASET[f"dataset.{name}"].refuse_unused(config)
        if dataset["early_until"] > 0:
            as_integer(dataset["early_every"], "dataset.early_every", 1, dataset["sample_every"],
                       "dataset.sample_every: the early samples are the denser ones")
    except InputError as failure:
        raise error(str(failure)) from None
    return dataset


def check_steps(t_end: float, dt: float, what: str = "grid.t_end / grid.dt") -> None:
    """Bound the step count that ``t_end`` and ``dt`` make (a 32-bit step counter; no infinity)."""
    with np.errstate(over="ignore"):
        steps = t_end / dt
    if not math.isfinite(steps) or steps > INT32_MAX:
        shown = "infinitely many" if not math.isfinite(steps) else f"{steps:.3g}"
        raise InputError(f"{what} = {shown} steps; at most {INT32_MAX} steps fit ({_KERNEL_I32}): raise grid.dt"
                         " or lower grid.t_end")
