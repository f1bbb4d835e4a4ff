"""The one option schema (tisim.core.options) on every surface: TOML/--set/dict scenarios, recipes, the CLI,
numpy scalars, the env.  Tables of cases per kind of hole."""

import numpy as np
import pytest
from click.testing import CliRunner

from tisim.cli import main
from tisim.core.options import COMMAND, DATASET, INT32_MAX, SCENARIO
from tisim.data.generate import resolve_recipe
from tisim.errors import InputError
from tisim.loop.scenario import ScenarioError, resolve

SHORT = {"grid": {"t_end": 0.001}}


def _with(overrides: dict) -> dict:
    merged = {section: dict(values) for section, values in SHORT.items()}
    for section, values in overrides.items():
        merged.setdefault(section, {}).update(values)
    return merged


#: (overrides, fragment of the message): values that used to pass and then fail deep inside, or be ignored
REFUSED = [
    # derived quantities: the step count t_end / dt (was "cannot convert float infinity to integer")
    ({"grid": {"dt": 5e-324}}, "grid.t_end / grid.dt = infinitely many steps"),
    ({"grid": {"t_end": 1e308}}, "grid.t_end / grid.dt = infinitely many steps"),
    ({"grid": {"t_end": 1e5}}, r"grid.t_end / grid.dt = 1e\+10 steps; at most 2147483647"),
    # integers past what the compiled kernels take (was "internal error (OverflowError ...)")
    ({"kernel": {"update_every": 2**40}}, "kernel.update_every must be <= 2147483647"),
    ({"output": {"log_every": 2**31}}, "output.log_every must be <= 2147483647"),
    ({"output": {"field_plants": 2**33}}, "output.field_plants must be <= 2147483647"),
    ({"plant": {"plants": 2**31}}, "plant.plants must be <= 2147483647"),
    ({"plant": {"seed": 2**64}}, "plant.seed must be <= 9223372036854775807"),
    ({"grid": {"nx": 10**6}}, "grid.nx must be <= 20001"),
    # types: fractions, bools, non-finite, non-numbers
    ({"plant": {"seed": 1.5}}, "plant.seed must be an integer, got 1.5"),
    ({"plant": {"plants": 2.5}}, "plant.plants must be an integer"),
    ({"plant": {"plants": True}}, "plant.plants must be an integer, got True"),
    ({"grid": {"nx": float("inf")}}, "grid.nx must be a finite integer"),
    ({"adaptation": {"gain": float("nan")}}, "adaptation.gain must be finite"),
    ({"adaptation": {"gain": "50"}}, "adaptation.gain must be a number"),
    ({"kernel": {"reference": 1}}, "kernel.reference must be true or false"),
    ({"plant": {"u0": [1.0, float("nan")] + [0.0] * 99}}, "plant.u0 must be finite"),
    # keys that would be silently ignored under the other settings
    ({"plant": {"lambda": {"family": "constant", "c": 5.0}, "g_range": [1.0, 2.0]}},
     "plant.g_range has no effect unless plant.lambda.family = 'chebyshev'"),
    ({"plant": {"c_range": [1.0, 2.0]}}, "plant.c_range has no effect unless plant.lambda.family = 'constant'"),
    ({"kernel": {"source": "fd", "model": "models/seed"}},
     "kernel.model has no effect unless kernel.source = 'neural'"),
    ({"kernel": {"source": "frozen", "update_every": 5}}, "kernel.update_every has no effect"),
]


@pytest.mark.parametrize("overrides, message", REFUSED)
def test_values_the_schema_refuses_with_the_key(overrides, message):
    with pytest.raises(ScenarioError, match=message):
        resolve("seed", overrides=_with(overrides))


#: (overrides, key, expected value): numpy scalars and arrays are numbers; whole floats are integers
ACCEPTED = [
    ({"plant": {"plants": np.int64(3)}}, ("plant", "plants"), 3),
    ({"plant": {"plants": np.uint8(2)}}, ("plant", "plants"), 2),
    ({"plant": {"seed": np.int32(7)}}, ("plant", "seed"), 7),
    ({"plant": {"plants": 4.0}}, ("plant", "plants"), 4),
    ({"adaptation": {"gain": np.float32(25.0)}}, ("adaptation", "gain"), 25.0),
    ({"grid": {"dt": np.float64(1e-5)}}, ("grid", "dt"), 1e-5),
    ({"adaptation": {"lambda_hat0": np.full(101, 20.0)}}, ("adaptation", "lambda_hat0"), [20.0] * 101),
    ({"plant": {"u0": np.float16(2.0)}}, ("plant", "u0"), 2.0),
    ({"kernel": {"update_every": INT32_MAX}}, ("kernel", "update_every"), INT32_MAX),
    ({"kernel": {"source": "frozen", "update_every": 1}}, ("kernel", "update_every"), 1),  # the default: unset
]


@pytest.mark.parametrize("overrides, where, expected", ACCEPTED)
def test_numpy_scalars_and_whole_numbers_are_accepted(overrides, where, expected):
    config = resolve("seed", overrides=_with(overrides))
    value = config[where[0]][where[1]]
    assert value == expected and type(value) is type(expected)


def test_a_resolved_scenario_resolves_again_unchanged():
    config = resolve("seed", overrides=_with({"plant": {"g_range": [8.5, 9.5], "plants": 3}}))
    assert resolve(config) == config


def test_the_largest_accepted_integers_run_without_overflow():
    """The bounds are what the kernels take: INT32_MAX for update_every and log_every runs."""
    import tisim

    result = tisim.simulate("seed", grid={"t_end": 0.0005}, kernel={"update_every": INT32_MAX},
                            output={"log_every": INT32_MAX})
    assert result.summary["steps"] == 50 and result.summary["final_u_l2"][0] is not None


#: recipes: (dataset overrides, None when accepted or a fragment of the message)
DATASET_CASES = [
    ({"sample_every": 5}, None),  # early_every (default 10) is off: not checked against sample_every
    ({"sample_every": 1}, None),
    ({"sample_every": 5, "early_until": 0.0005, "early_every": 2}, None),
    ({"sample_every": 50.0}, None),
    ({"early_every": 3}, "dataset.early_every has no effect unless dataset.early_until > 0"),
    ({"sample_every": 5, "early_until": 0.0005, "early_every": 10}, "dataset.early_every must be <= 5"),
    ({"early_until": 1.0}, "dataset.early_until must be <= 0.001"),
    ({"sample_every": 2**40}, "dataset.sample_every must be <= 2147483647"),
    ({"samples_per_plant": 1.5}, "dataset.samples_per_plant must be an integer"),
    ({"samples_per_plant": 10**6}, "dataset.samples_per_plant must be <= "),
    ({"memory_budget_mb": float("nan")}, "dataset.memory_budget_mb must be a finite integer"),
    ({"batch_plants": -1}, "dataset.batch_plants must be >= 0"),
    ({"kernel_dtype": "float16"}, "dataset.kernel_dtype must be one of"),
    ({"bogus": 1}, "unknown key dataset.bogus"),
]


@pytest.mark.parametrize("dataset, message", DATASET_CASES)
def test_recipe_dataset_options(dataset, message):
    overrides = {"grid": {"t_end": 0.001}, "dataset": dataset}
    if message is None:
        config = resolve_recipe("seed", overrides=overrides)
        assert config["dataset"]["sample_every"] == int(dataset.get("sample_every", 100))
    else:
        with pytest.raises(ScenarioError, match=message):
            resolve_recipe("seed", overrides=overrides)


def test_the_early_option_is_not_checked_against_the_default_in_a_toml_recipe(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[grid]\nt_end = 0.001\n[dataset]\nsample_every = 4\n")
    assert resolve_recipe(str(recipe))["dataset"]["sample_every"] == 4


#: the command line's numeric options: (args, option named in the one error line)
CLI = [
    (["train", "--data", "{tmp}", "--out", "{tmp}/m", "--max-minutes", "nan"], "--max-minutes"),
    (["train", "--data", "{tmp}", "--out", "{tmp}/m", "--max-minutes", "inf"], "--max-minutes"),
    (["train", "--data", "{tmp}", "--out", "{tmp}/m", "--max-minutes", "0"], "--max-minutes"),
    (["train", "--data", "{tmp}", "--out", "{tmp}/m", "--seed", "1.5"], "--seed"),
    (["train", "--data", "{tmp}", "--out", "{tmp}/m", "--seed", "-1"], "--seed"),
    (["train", "--data", "{tmp}", "--out", "{tmp}/m", "--seed", str(2**64)], "--seed"),
    (["train", "--data", "{tmp}", "--out", "{tmp}/m", "--epochs", str(2**40)], "--epochs"),
    (["simulate", "seed", "--out", "{tmp}/o", "--plants", str(2**31)], "--plants"),
    (["simulate", "seed", "--out", "{tmp}/o", "--plants", "2.0e3"], "--plants"),
    (["kernel", "--nx", "1e9"], "--nx"),
    (["experiment", "sweep", "--model", "{tmp}", "--t-end", "nan"], "--t-end"),
    (["experiment", "sweep", "--model", "{tmp}", "--neural-update-every", str(2**32)], "--neural-update-every"),
    (["experiment", "margin", "--model", "{tmp}", "--plants", "1"], "--plants"),
    (["experiment", "margin", "--model", "{tmp}", "--rounds", "9"], "--rounds"),
    (["experiment", "seed", "--max-train-minutes", "nan"], "--max-train-minutes"),
    (["view", "{tmp}/x.rrd", "--web-port", "70000"], "--web-port"),
    (["simulate", "seed", "--out", "{tmp}/o", "--set", "grid.dt=1e-300"], "grid.t_end / grid.dt"),
    (["simulate", "seed", "--out", "{tmp}/o", "--set", "kernel.update_every=4294967296"], "kernel.update_every"),
    (["simulate", "seed", "--out", "{tmp}/o", "--set", "plant.seed=1.5"], "plant.seed"),
    (["generate", "seed", "--out", "{tmp}/d.zarr", "--set", "dataset.early_every=5"], "dataset.early_every"),
]


@pytest.mark.parametrize("args, option", CLI)
def test_command_line_options_go_through_the_schema(tmp_path, args, option):
    (tmp_path / "x.rrd").write_bytes(b"")
    result = CliRunner().invoke(main, [a.format(tmp=tmp_path) for a in args])
    lines = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
    assert result.exit_code not in (0, None) and len(lines) == 1 and option in lines[0], result.stderr
    assert "internal error" not in lines[0] and "Traceback" not in result.stderr


def test_every_option_has_a_type_and_every_integer_a_bound():
    for table in (SCENARIO, DATASET, COMMAND):
        for option in table.values():
            assert option.kind in ("int", "float", "bool", "choice", "range", "text"), option
            if option.kind == "int":
                assert option.low is not None and option.high is not None and option.high <= 2**63 - 1, option


def test_the_env_builds_its_scenario_through_the_schema():
    from tisim.env import ReactionDiffusionVectorEnv

    with pytest.raises(InputError, match="kernel.update_every must be <= 2147483647"):
        ReactionDiffusionVectorEnv(2, scenario="seed", overrides={"kernel": {"update_every": 2**40}})
    with pytest.raises(InputError, match="plant.g_range has no effect"):
        ReactionDiffusionVectorEnv(2, scenario={"plant": {"lambda": {"family": "constant"}, "g_range": [1.0, 2.0]}})


ENV_SHORT = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.005}}


def test_a_kernel_function_is_never_silently_ignored():
    import tisim
    from tisim.env import ReactionDiffusionVectorEnv

    def kernels(lambda_hat):
        return np.zeros(lambda_hat.shape + lambda_hat.shape[-1:])

    with pytest.raises(InputError, match="kernel_function has no effect unless kernel.source = 'neural'"):
        tisim.simulate("seed", grid={"t_end": 0.001}, kernel_function=kernels)
    with pytest.raises(InputError, match="kernel_function has no effect"):
        ReactionDiffusionVectorEnv(2, scenario=ENV_SHORT, frame_skip=10, controller="adaptive_fd",
                                   kernel_function=kernels)
    # the function is the neural source's kernel: no kernel.model needed, and one beside it is refused
    run = tisim.simulate("seed", grid={"t_end": 0.001}, kernel={"source": "neural"},
                         kernel_function=lambda lambda_hat: tisim.solve_kernel(lambda_hat, "seed"))
    np.testing.assert_array_equal(run.logs.final_u, tisim.simulate("seed", grid={"t_end": 0.001}).logs.final_u)
    for model in ("unused", "models/seed"):
        with pytest.raises(InputError, match=f"kernel.model \\('{model}'\\) has no effect beside kernel_function"):
            tisim.simulate("seed", grid={"t_end": 0.001}, kernel={"source": "neural", "model": model},
                           kernel_function=kernels)
    with pytest.raises(InputError, match="kernel_function returned dtype complex128"):
        tisim.simulate("seed", grid={"t_end": 0.001}, kernel={"source": "neural"},
                       kernel_function=lambda lambda_hat: tisim.solve_kernel(lambda_hat).astype(complex))


@pytest.mark.parametrize("seed, message", [(1.5, "seed must be an integer, got 1.5"), ([1, 2.5], "got 2.5"),
                                           (-1, "seed must be >= 0"), (True, "got True"), (2**64, "<= ")])
def test_env_seeds_are_integers(seed, message):
    from tisim.env import ReactionDiffusionVectorEnv

    env = ReactionDiffusionVectorEnv(2, scenario=ENV_SHORT, frame_skip=10)
    with pytest.raises(InputError, match=message):
        env.reset(seed=seed)
    for good in (3, np.int64(3), [np.int32(1), 2], 4.0):
        env.reset(seed=good)


@pytest.mark.parametrize("keyword, value, message", [("max_minutes", float("nan"), "max_minutes must be finite"),
                                                     ("max_minutes", -1.0, "max_minutes must be > 0"),
                                                     ("seed", 1.5, "seed must be an integer, got 1.5"),
                                                     ("seed", np.float64(2.0), None)])
def test_the_training_api_takes_its_options_through_the_schema(tmp_path, keyword, value, message):
    from tisim.neural.training import train

    if message is None:  # accepted: the next check (the data folder) speaks
        with pytest.raises(InputError, match="does not exist"):
            train(tmp_path / "missing", "tiny", tmp_path / "m", **{keyword: value})
        return
    with pytest.raises(InputError, match=message):
        train(tmp_path / "missing", "tiny", tmp_path / "m", **{keyword: value})
