"""Scenario files: a documented TOML schema, built-in scenarios, validation with named keys.

Schema (every key optional; the defaults are the seed's values)::

    [grid]
    nx = 101            # grid points, x_j = j/(nx-1), >= 3
    dt = 1e-5           # time step, checked against the FTCS stability bound
    t_end = 0.5         # final time, a whole number of steps

    [plant]
    pde = "reaction_diffusion"  # the plant class: reaction_diffusion | transport (its defaults below)
    lambda = { family = "chebyshev", g = 9.0, amplitude = 25.0, offset = 25.0 }
                        # the plant's coefficient: lambda(x) (reaction-diffusion) or beta(x) (transport)
                        # family "chebyshev" (g, amplitude, offset), "constant" (c),
                        # "random_smooth" (modes, bound, mean, decay) or "array" (values = [...])
    u0 = 20.0           # initial state: a number or a list of nx values
    plants = 1          # number of plants run at once
    g_range = [8.5, 9.5]  # chebyshev: draw g ~ U(a, b) per plant (else every plant has g)
    c_range = [5.0, 25.0] # constant: draw c ~ U(a, b) per plant
    seed = 0            # seed of the generator for every draw

    [adaptation]
    gain = 50.0         # adaptation gain (gamma), > 0
    lambda_hat0 = 25.0  # initial estimate: a number or a list of nx values
    lambda_bar = 100.0  # projection bound; absent means no projection (the seed)

    [kernel]
    source = "fd"       # the kernel source: fd | frozen | exact | open | neural (was: backend)
    scheme = "second_order"   # reaction_diffusion: second_order | seed; transport: trapezoid | first_order
    quadrature = "trapezoid"  # reaction_diffusion: trapezoid | seed; transport: trapezoid | first_order
    update_every = 1    # steps between kernel updates (fd, neural)
    model = "models/seed"     # neural: the model directory
    reference = false   # also compute the FD kernel at log times and log the kernel error

    [output]
    log_every = 100     # steps between log entries
    field_plants = 64   # plants whose u and lambda_hat fields are logged (default min(plants, 64))
    divergence_bound = 1e8    # max |u| above which a plant is stopped and flagged

With ``pde = "transport"`` the defaults are the transport benchmark's (the class's
:attr:`~tisim.loop.plant_class.PlantClass.scenario_defaults`: nx = 101, dt = 5e-4, t_end = 30,
beta = 5 cos(3 arccos x), u0 = 1, beta_hat0 = 1, gain 2.5, lambda_bar 2.5, the trapezoid rule and
quadrature); a key the user sets wins over them.

Built-in scenarios: ``seed`` (docs/math.md, section 4: seed scheme and sums, T = 0.5), ``seed-T1``
(the same to T = 1), ``transport`` (the adaptive transport benchmark, docs/math.md, section 8) and
``transport-gym`` (PDEControlGym's TransportPDE1D plant with the exact kernel).
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from ..core.grid import Grid
from ..core.options import SCENARIO, check_steps
from ..core.paths import Kind, classify
from ..errors import InputError, deprecated
from .closed_loop import SOURCE_NAMES
from .plants import DEFAULT_PLANT, PLANT_NAMES, plant_class

__all__ = ["DEFAULTS", "BUILTIN", "load_scenario", "resolve", "parse_assignment", "steps_of", "ScenarioError"]


class ScenarioError(InputError):
    """A scenario that does not fit the schema; the message names the key."""


DEFAULTS: dict[str, dict[str, Any]] = {
    "grid": {"nx": 101, "dt": 1e-5, "t_end": 0.5},
    "plant": {
        "lambda": {"family": "chebyshev", "g": 9.0, "amplitude": 25.0, "offset": 25.0},
        "u0": 20.0,
        "plants": 1,
        "pde": DEFAULT_PLANT,
        "g_range": None,
        "c_range": None,
        "seed": 0,
    },
    "adaptation": {"gain": 50.0, "lambda_hat0": 25.0, "lambda_bar": None},
    "kernel": {"source": "fd", "scheme": "second_order", "quadrature": "trapezoid", "update_every": 1,
               "model": None, "reference": False},
    "output": {"log_every": 100, "field_plants": None, "divergence_bound": 1e8},
}

BUILTIN: dict[str, dict[str, dict[str, Any]]] = {
    "seed": {"grid": {"t_end": 0.5}, "kernel": {"scheme": "seed", "quadrature": "seed"}},
    "seed-T1": {"grid": {"t_end": 1.0}, "kernel": {"scheme": "seed", "quadrature": "seed"}},
    "transport": {"plant": {"pde": "transport"}},
    "transport-gym": {"plant": {"pde": "transport", "lambda": {"family": "chebyshev", "g": 7.35}, "u0": 5.0},
                      "grid": {"dt": 1e-4, "t_end": 5.0}, "kernel": {"source": "exact", "scheme": "first_order",
                                                                       "quadrature": "first_order"}},
}

_FAMILY_KEYS = {
    "chebyshev": {"family", "g", "amplitude", "offset"},
    "constant": {"family", "c"},
    "random_smooth": {"family", "modes", "bound", "mean", "decay"},
    "array": {"family", "values"},
}


def _check(key: str, value, **changes):
    """``value`` checked by the schema's option ``key`` (:data:`tisim.core.options.SCENARIO`)."""
    option = SCENARIO[key] if not changes else dataclasses.replace(SCENARIO[key], **changes)
    try:
        return option.check(value)
    except InputError as error:
        raise ScenarioError(str(error)) from None


def _profile(value, key, nx):
    """A number, or nx numbers (a list, tuple or 1-D numpy array), each checked as ``key``."""
    if isinstance(value, np.ndarray):
        if value.ndim > 1:
            raise ScenarioError(f"{key} must be a number or nx = {nx} numbers, got an array of shape {value.shape}")
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        if len(value) != nx:
            raise ScenarioError(f"{key} has {len(value)} values, expected nx = {nx}")
        return [_check(key, v) for v in value]
    return _check(key, value)


def _value_at(config: dict, key: str):
    value = config
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def _user_keys(update: dict) -> set[str]:
    """The keys a scenario or override sets (``section.key``, and ``plant.lambda.<name>``)."""
    keys: set[str] = set()
    for section, values in update.items():
        if isinstance(values, dict):
            for key, value in values.items():
                keys.add(f"{section}.{key}")
                if key == "lambda" and isinstance(value, dict):
                    keys |= {f"plant.lambda.{name}" for name in value}
    return keys


#: Scenario keys renamed, old -> new (section, key): the old spelling is read for one release, with a
#: FutureWarning (a key the user types: Python shows it by default).
RENAMED_KEYS = {("kernel", "backend"): ("kernel", "source")}


def _renamed(update, where: str = ""):
    """``update`` with every renamed key (:data:`RENAMED_KEYS`) under its new name, each old one warned about."""
    if not isinstance(update, dict):
        return update
    update = dict(update)
    for (section, old), (new_section, new) in RENAMED_KEYS.items():
        values = update.get(section)
        if isinstance(values, dict) and old in values:
            if new in values:
                raise ScenarioError(f"{section}.{old}{where} is the deprecated name of {new_section}.{new}; give"
                                    f" only {new_section}.{new}")
            deprecated(f"scenario key {section}.{old}{where}", f"{new_section}.{new}", stacklevel=4,
                       category=FutureWarning)
            values = dict(values)
            value = values.pop(old)
            update[section] = values
            update[new_section] = {**update.get(new_section, {}), new: value}
    return update


def _merge(base: dict, update: dict, where: str = "") -> None:
    for section, values in update.items():
        if section not in DEFAULTS:
            raise ScenarioError(f"unknown section [{section}]{where}; expected one of {sorted(DEFAULTS)}")
        if not isinstance(values, dict):
            raise ScenarioError(f"[{section}] must be a table{where}")
        for key, value in values.items():
            if key not in DEFAULTS[section]:
                raise ScenarioError(f"unknown key {section}.{key}{where}; expected one of {sorted(DEFAULTS[section])}")
            if key == "lambda" and isinstance(value, dict) and isinstance(base[section].get(key), dict):
                if value.get("family", base[section][key].get("family")) != base[section][key].get("family"):
                    base[section][key] = dict(value)
                else:
                    base[section][key] = {**base[section][key], **value}
            else:
                base[section][key] = value


def _pde_of(raw: dict, overrides: dict | None) -> str:
    """The plant class a scenario (and its overrides) names, checked: its defaults are merged first."""
    pde = DEFAULT_PLANT
    for update in (raw, overrides or {}):
        section = update.get("plant") if isinstance(update, dict) else None
        if isinstance(section, dict) and "pde" in section:
            pde = section["pde"]
    if not isinstance(pde, str) or pde not in PLANT_NAMES:
        raise ScenarioError(f"plant.pde must be one of {list(PLANT_NAMES)}, got {pde!r}")
    return pde


def load_scenario(source: str | Path | dict) -> dict:
    """The unresolved scenario: a built-in name, a TOML file path, or a dict of sections."""
    if isinstance(source, dict):
        _check_depth(source, "the scenario")
        return copy.deepcopy(source)
    name = str(source)
    if name in BUILTIN:
        return copy.deepcopy(BUILTIN[name])
    path = Path(name)
    kind = classify(path)
    if kind is Kind.MISSING:
        raise ScenarioError(f"no built-in scenario or file named {name!r}; built-ins: {sorted(BUILTIN)}")
    if kind is not Kind.FILE:
        raise ScenarioError(f"{path} is {kind.value}; give a scenario TOML file or a built-in name {sorted(BUILTIN)}")
    try:
        return _check_depth(tomllib.loads(path.read_text()), str(path))
    except RecursionError:
        raise ScenarioError(f"{path}: nests tables or arrays too deeply to read (a scenario nests at most"
                            f" {_DEPTH} levels)") from None
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{path}: not valid TOML ({error})") from None
    except (OSError, UnicodeDecodeError) as error:
        fix = "; fix its permissions (chmod)" if isinstance(error, PermissionError) else ""
        raise ScenarioError(f"{path}: cannot read it ({getattr(error, 'strerror', None) or error}){fix}") from None


#: how deep a scenario nests (section, key, a family's table, its lists): far more than any scenario needs
_DEPTH = 8


def _check_depth(value, where: str):
    """``value`` unless it nests dicts and lists deeper than :data:`_DEPTH` (walked without recursion)."""
    pending = [(value, 0)]
    while pending:
        item, depth = pending.pop()
        if isinstance(item, (dict, list, tuple)):
            if depth >= _DEPTH:
                raise ScenarioError(f"{where} nests tables or arrays more than {_DEPTH} levels deep; a scenario is"
                                    " sections of keys, each a value, a list or a table of values")
            pending.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return value


def parse_assignment(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` (value in TOML syntax; a bare word is a string) -> (section, key, value)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ScenarioError(f"--set takes section.key=value, got {text!r}")
    target, raw = text.split("=", 1)
    section, key = target.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def resolve(source: str | Path | dict, *, plants: int | None = None, overrides: dict | None = None,
            kernel_function: bool = False) -> dict:
    """The scenario with every default filled in and every value checked (:mod:`tisim.core.options`).

    ``overrides`` is a dict of sections (``{"kernel": {"source": "exact"}}``), applied
    after the scenario; ``plants`` overrides ``plant.plants``.  A key the user set that has no
    effect under the other settings (``plant.g_range`` on a constant family) is refused.
    ``kernel_function``: the caller supplies the neural kernel itself, so ``kernel.model`` is not needed.
    """
    config = copy.deepcopy(DEFAULTS)
    raw = load_scenario(source)
    if not isinstance(raw, dict):
        raise ScenarioError(f"a scenario must be a table of sections, got {type(raw).__name__}")
    raw, overrides = _renamed(raw), _renamed(overrides, " (in the overrides)")
    pde = _pde_of(raw, overrides)
    _merge(config, plant_class(pde).scenario_defaults)  # the class's own defaults, under the user's values
    _merge(config, raw)
    given = _user_keys(raw)
    if overrides:
        if not isinstance(overrides, dict):
            raise ScenarioError(f"overrides must be a dict of sections, got {type(overrides).__name__}")
        _merge(config, overrides, " (in the overrides)")
        given |= _user_keys(overrides)
    if plants is not None:
        config["plant"]["plants"] = plants
    grid, plant, adaptation, kernel, output = (config[s] for s in ("grid", "plant", "adaptation", "kernel", "output"))
    for key in ("nx", "dt", "t_end"):
        grid[key] = _check(f"grid.{key}", grid[key])
    try:  # the step count they make, bounded before anything converts it (5e-324 or 1e308: no infinity)
        check_steps(grid["t_end"], grid["dt"])
    except InputError as error:
        raise ScenarioError(str(error)) from None
    try:  # one place checks stability and whole steps: the Grid
        Grid(grid["nx"], dt=grid["dt"], pde=pde).steps_for(grid["t_end"])
    except ValueError as error:
        key = "grid.t_end" if "whole number" in str(error) else "grid.dt"
        raise ScenarioError(f"{key}: {error}") from None
    plant["pde"] = _check("plant.pde", plant["pde"], choices=PLANT_NAMES)
    pde = plant_class(plant["pde"])
    lam = plant["lambda"]
    if not isinstance(lam, dict) or lam.get("family") not in _FAMILY_KEYS:
        raise ScenarioError(f"plant.lambda.family must be one of {sorted(_FAMILY_KEYS)}, got {lam!r}")
    unknown = set(lam) - _FAMILY_KEYS[lam["family"]]
    if unknown:
        raise ScenarioError(f"unknown key plant.lambda.{sorted(unknown)[0]} for family {lam['family']!r};"
                            f" expected {sorted(_FAMILY_KEYS[lam['family']])}")
    for key in set(lam) - {"family", "values"}:
        lam[key] = _check(f"plant.lambda.{key}", lam[key])
    if lam["family"] == "array":
        lam["values"] = _profile(lam.get("values"), "plant.lambda.values", grid["nx"])
        if not isinstance(lam["values"], list):
            raise ScenarioError("plant.lambda.values must be a list of nx numbers")
    plant["u0"] = _profile(plant["u0"], "plant.u0", grid["nx"])
    for key in ("plants", "g_range", "c_range", "seed"):
        plant[key] = _check(f"plant.{key}", plant[key])
    adaptation["gain"] = _check("adaptation.gain", adaptation["gain"])
    adaptation["lambda_hat0"] = _profile(adaptation["lambda_hat0"], "adaptation.lambda_hat0", grid["nx"])
    adaptation["lambda_bar"] = _check("adaptation.lambda_bar", adaptation["lambda_bar"])
    for key, options in (("source", SOURCE_NAMES), ("scheme", pde.schemes), ("quadrature", pde.quadratures)):
        kernel[key] = _check(f"kernel.{key}", kernel[key], choices=tuple(options))
    kernel["update_every"] = _check("kernel.update_every", kernel["update_every"])
    kernel["model"] = _check("kernel.model", None if kernel["model"] is None else str(kernel["model"])
                             if isinstance(kernel["model"], Path) else kernel["model"])
    if kernel["source"] == "neural" and not kernel["model"] and not kernel_function:
        raise ScenarioError("kernel.model must name a model directory when kernel.source = 'neural' (or give"
                            " kernel_function= in Python)")
    kernel["reference"] = _check("kernel.reference", kernel["reference"])
    for key in ("log_every", "field_plants", "divergence_bound"):
        output[key] = _check(f"output.{key}", output[key])
    for key in sorted(given):  # what the user set (to other than its default) must do something
        if key in SCENARIO and _value_at(config, key) not in (None, _value_at(DEFAULTS, key)):
            try:
                SCENARIO[key].refuse_unused(config)
            except InputError as error:
                raise ScenarioError(str(error)) from None
    return config


def steps_of(config: dict) -> int:
    """The number of time steps of a resolved scenario."""
    grid = config["grid"]
    return Grid(grid["nx"], dt=grid["dt"], pde=config["plant"].get("pde", DEFAULT_PLANT)).steps_for(grid["t_end"])
