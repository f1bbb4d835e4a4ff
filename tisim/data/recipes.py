"""The dataset recipes: :data:`RECIPES` (the built-ins of both plant classes) and
:func:`resolve_recipe` (a recipe with every default filled in and checked).

A recipe is a scenario (:mod:`tisim.loop.scenario`, its plant class ``plant.pde``) plus a
``[dataset]`` section (the keys: :mod:`tisim.data.generate`, docs/formats.md); a recipe with
``parts`` puts several plant families of one class in one store.
"""

from __future__ import annotations

import copy

from ..core.options import resolve_dataset
from ..loop.scenario import BUILTIN, ScenarioError, load_scenario, resolve, steps_of
from .batches import EARLY_DEFAULTS
from .chunks import DEFAULT_CODEC

__all__ = ["RECIPES", "DATASET_DEFAULTS", "resolve_recipe"]

DATASET_DEFAULTS = {"sample_every": 100, "samples_per_plant": None, "memory_budget_mb": 512, "batch_plants": 0,
                    "chunk_rows": 500, "kernel_dtype": "float64", "early_until": 0.0, "early_every": 10,
                    "codec": DEFAULT_CODEC}
#: Keys left out of the resolved recipe (and so of its fingerprint) at their defaults: recipes
#: keep the fingerprint they had before these keys existed.
_OPTIONAL_DEFAULTS = {**EARLY_DEFAULTS, "codec": DEFAULT_CODEC}

RECIPES = {
    "seed": {
        **copy.deepcopy(BUILTIN["seed"]),
        "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 10,
                  "g_range": [8.5, 9.5], "seed": 0},
        "dataset": {"sample_every": 100},
    },
    # plants the seed never saw: random smooth lambda with |lambda| <= 50, second-order kernels
    "smooth": {
        "plant": {"lambda": {"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 25.0}, "plants": 200,
                  "seed": 1},
        "dataset": {"sample_every": 500},
    },
}


def _part(lam: dict, plants: int, seed: int, *, adaptation: dict | None = None, base: dict | None = None,
          **plant) -> dict:
    """One part of a recipe with parts: the loop and kernels of ``base`` (default the seed's; its
    ``adaptation`` changed where given) on ``plants`` plants of the family ``lam``, with the ``plant``
    keys given (over those of ``base``)."""
    base = copy.deepcopy(BUILTIN["seed"] if base is None else base)
    part = {**base, "plant": {**base.get("plant", {}), "lambda": copy.deepcopy(lam), "plants": plants, "seed": seed,
                              **plant}}
    return {**part, "adaptation": adaptation} if adaptation else part


#: ``broad`` (issue 12): the seed's loop and kernels on plants well beyond its family, so that a model
#: trained on it meets unseen plants of every family; about 20000 pairs (a pair every 1000 steps over
#: T = 0.5, and every 50 steps through the early transient t < 0.01)
# the seed recipe with the early transient sampled too (every 10 steps through t < 0.02, where
# lambda_hat moves fastest; issue 19)
RECIPES["seed-early"] = {**copy.deepcopy(RECIPES["seed"]),
                         "dataset": {"sample_every": 100, "early_until": 0.02, "early_every": 10}}

_SEED_LAMBDA, _SEED_G = RECIPES["seed"]["plant"]["lambda"], RECIPES["seed"]["plant"]["g_range"]
#: ``seed-varied`` (issue 19; the main job's data): the seed's 10 plants and loop, and 14 more plants
#: whose loop differs (adaptation gain 35 and 70, u0 14 and 28), sampled every 200 steps and every 20
#: through t < 0.02.  A neural loop's estimate drifts off the paths the seed's loop traces (its kernel
#: error feeds back through the control); the other gains trace paths beside them, so the model has
#: seen the neighbourhood the neural loop moves in.  The update law is normalised by
#: 1 + ||w_hat||^2, so u0 changes the path only late, once u has decayed; those parts add plants
#: (other g) more than other paths.  7644 pairs: about the cost of ``seed-early``.
RECIPES["seed-varied"] = {
    "parts": [_part(_SEED_LAMBDA, 10, 0, g_range=_SEED_G),
              _part(_SEED_LAMBDA, 4, 200, g_range=_SEED_G, adaptation={"gain": 35.0}),
              _part(_SEED_LAMBDA, 4, 201, g_range=_SEED_G, adaptation={"gain": 70.0}),
              _part(_SEED_LAMBDA, 3, 202, g_range=_SEED_G, u0=14.0),
              _part(_SEED_LAMBDA, 3, 203, g_range=_SEED_G, u0=28.0)],
    "dataset": {"sample_every": 200, "early_until": 0.02, "early_every": 20},
}
RECIPES["broad"] = {
    "parts": [
        _part({"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, 80, 100, g_range=[2.0, 14.0]),
        _part({"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 25.0}, 140, 101),
        _part({"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 0.0}, 40, 102),
        _part({"family": "constant", "c": 25.0}, 40, 103, c_range=[-20.0, 50.0]),
    ],
    "dataset": {"sample_every": 1000, "early_until": 0.01, "early_every": 50},
}

# Second-order truth (issue 19): the same plants and sampling, the kernel (stored and in the loop)
# from the second-order scheme with trapezoid sums, 0.08% from the converged kernel at N = 101
# where the seed scheme is several percent off (docs/operators.md): models whose accuracy can
# be measured across grids.
_SECOND_ORDER = {"scheme": "second_order", "quadrature": "trapezoid"}
RECIPES["seed-early-second-order"] = {**copy.deepcopy(RECIPES["seed-early"]), "kernel": dict(_SECOND_ORDER)}
RECIPES["broad-second-order"] = {**copy.deepcopy(RECIPES["broad"]),
                                 "parts": [{**part, "kernel": dict(_SECOND_ORDER)} for part in RECIPES["broad"]["parts"]]}

# The transport plant class (issue 27, SPEC-transport).  ``transport``: the adaptive paper's dataset, 10
# plants beta = 5 cos(gamma arccos x) with gamma ~ U(2.7, 3.2), on dx = 0.01 (N = 101) and dt = 5e-4, the
# adaptive fd loop from beta_hat = 1 and u0 = 1 with the notebook's gain 0.5, a (beta_hat, k_hat) pair
# every 20 steps to T = 10: 1000 pairs a plant, 10000 pairs.  The kernels (in the loop and in the store)
# are the class's trapezoid rule (second order, 1.9e-4 at N = 101 where the notebook's first-order rule
# is 6.5% off); `--set kernel.scheme=first_order --set kernel.quadrature=first_order` gives the notebook's.
_TRANSPORT_LOOP = {"grid": {"nx": 101, "dt": 5e-4, "t_end": 10.0},
                   "plant": {"pde": "transport", "u0": 1.0},
                   "adaptation": {"gain": 0.5, "lambda_hat0": 1.0, "lambda_bar": 10.0},
                   "kernel": {"scheme": "trapezoid", "quadrature": "trapezoid"}}
_TRANSPORT_BETA = {"family": "chebyshev", "amplitude": 5.0, "offset": 0.0}
RECIPES["transport"] = {**_part(_TRANSPORT_BETA, 10, 0, base=_TRANSPORT_LOOP, g_range=[2.7, 3.2]),
                        "dataset": {"sample_every": 20}}
#: ``transport-broad``: the same loop on plants well beyond the paper's family, |beta| up to 10:
#: Chebyshev gammas from 1 to 8 (PDEControlGym's 7.35 inside), constants in [-10, 2], random smooth
#: beta around 0 and around -3, and the paper's family with gain 1 (other paths); a pair every 100
#: steps to T = 10 (200 a plant), 100 plants: at most 20000 pairs.  Strongly unstable plants (beta
#: mostly above 2) drive this loop's estimate to the projection bound 10 (kernels near -10 e^10 x)
#: and diverge: their rows up to the divergence are kept (about 15% of the plants here).
RECIPES["transport-broad"] = {
    "parts": [
        _part(_TRANSPORT_BETA, 30, 300, base=_TRANSPORT_LOOP, g_range=[1.0, 8.0]),
        _part({"family": "constant", "c": -3.0}, 20, 301, base=_TRANSPORT_LOOP, c_range=[-10.0, 2.0]),
        _part({"family": "random_smooth", "modes": 8, "bound": 10.0, "mean": 0.0}, 20, 302, base=_TRANSPORT_LOOP),
        _part({"family": "random_smooth", "modes": 8, "bound": 10.0, "mean": -3.0}, 20, 303, base=_TRANSPORT_LOOP),
        _part(_TRANSPORT_BETA, 10, 304, base=_TRANSPORT_LOOP, g_range=[2.7, 3.2], adaptation={"gain": 1.0}),
    ],
    "dataset": {"sample_every": 100},
}


def resolve_recipe(source, *, plants: int | None = None, overrides: dict | None = None) -> dict:
    """A recipe with every default filled in (see :func:`_resolve_single`); a recipe with ``parts``
    (several plant families in one store, e.g. ``broad``) resolves each part with the shared
    ``dataset`` section and ``overrides``; ``plants`` then scales every part's count."""
    raw = copy.deepcopy(RECIPES[source]) if isinstance(source, str) and source in RECIPES else source
    if not (isinstance(raw, dict) and "parts" in raw):
        return _resolve_single(source, plants=plants, overrides=overrides)
    parts = []
    total = sum(part["plant"]["plants"] for part in raw["parts"])
    for part in raw["parts"]:
        count = part["plant"]["plants"] if plants is None else max(1, round(plants * part["plant"]["plants"] / total))
        parts.append(_resolve_single({**part, "dataset": raw.get("dataset", {})}, plants=count, overrides=overrides))
    classes = sorted({part["plant"]["pde"] for part in parts})
    if len(classes) > 1:
        raise ScenarioError(f"a recipe's parts must share one plant class (plant.pde), got {classes}: one store holds "
                            "the kernels of one class")
    return {"parts": parts, "dataset": parts[0]["dataset"], "grid": parts[0]["grid"], "kernel": parts[0]["kernel"],
            "plant": {"plants": sum(p["plant"]["plants"] for p in parts), "seed": [p["plant"]["seed"] for p in parts],
                      "pde": classes[0]}}


def _resolve_single(source, *, plants: int | None = None, overrides: dict | None = None) -> dict:
    """A recipe with every default filled in; the scenario part checked by :func:`tisim.loop.scenario.resolve`."""
    raw = copy.deepcopy(RECIPES[source]) if isinstance(source, str) and source in RECIPES else load_scenario(source)
    overrides = copy.deepcopy(overrides or {})
    given, extra = raw.pop("dataset", {}), overrides.pop("dataset", {})
    config = resolve(raw, plants=plants, overrides=overrides)
    dataset = resolve_dataset({**given, **extra}, DATASET_DEFAULTS, given=set(given) | set(extra),  # tisim.core.options
                              steps=steps_of(config), t_end=config["grid"]["t_end"], error=ScenarioError)
    if config["kernel"]["source"] != "fd":
        raise ScenarioError("datasets are generated with kernel.source = 'fd'")
    for key, default in _OPTIONAL_DEFAULTS.items():
        if dataset[key] == default:
            del dataset[key]
    config["dataset"] = dataset
    return config
