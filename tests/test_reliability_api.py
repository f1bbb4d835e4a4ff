"""Public arguments checked at the boundary, one way (tisim.core.options' helpers), naming the argument:
the grid, the solvers, the runtime, the closed loop, the plant stepper, scenarios nested too deeply,
environment variables, and values too long to echo whole.  Several instances per kind."""

import numpy as np
import pytest
from click.testing import CliRunner

import tisim
from tisim.cli import main
from tisim.core.grid import Grid, max_stable_dt, max_upwind_dt
from tisim.errors import TisimError, one_line
from tisim.loop.scenario import ScenarioError, resolve

LAM = np.zeros(21)


def _grid():
    return Grid(21, dt=1e-4)


#: (call, fragment of the one-line message): each used to end in a TypeError, OverflowError, a pybind or
#: Taichi compilation error, a NaN returned, or a numpy broadcasting message naming nothing
REFUSED = [
    (lambda: _grid().steps_for(float("inf")), "duration must be finite, got inf"),
    (lambda: _grid().steps_for(float("nan")), "duration must be finite, got nan"),
    (lambda: _grid().steps_for("1"), "duration must be a number, got '1'"),
    (lambda: _grid().steps_for(-1e-4), "duration must be > 0"),
    (lambda: max_stable_dt(21, float("nan")), "lambda_min must be finite, got nan"),
    (lambda: max_stable_dt(2.5), "nx must be an integer, got 2.5"),
    (lambda: max_upwind_dt(21, float("inf")), "lambda_min must be finite"),
    (lambda: Grid("21", 1e-4), "nx must be an integer, got '21'"),
    (lambda: Grid(2, 1e-4), "nx must be >= 3"),
    (lambda: Grid(21, float("nan")), "dt must be finite, got nan"),
    (lambda: Grid(21, 0.0), "dt must be > 0"),
    (lambda: Grid(21, 1e-4, pde="heat"), "pde must be one of"),
    (lambda: tisim.solve_kernel(LAM, triangle="yes"), "triangle must be True or False, got 'yes'"),
    (lambda: tisim.solve_kernel(LAM, triangle=1), "triangle must be True or False, got 1"),
    (lambda: tisim.init("cpu", debug="yes"), "debug must be True or False, got 'yes'"),
    (lambda: tisim.init(1), "arch must be one of"),
    (lambda: tisim.init("cpu", precision=64), "precision must be one of"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, gain="5"), "gain must be a number, got '5'"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, gain=0.0), "gain must be > 0"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, lambda_bar="10"), "lambda_bar must be a number, got '10'"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, lambda_bar=float("inf")), "lambda_bar must be finite"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, update_every=1.5), "update_every must be an integer, got 1.5"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, log_every=0), "log_every must be >= 1, got 0"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, field_plants=5), "field_plants must be <= 1"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, divergence_bound=float("nan")), "divergence_bound must be finite"),
    (lambda: tisim.ClosedLoop(_grid(), LAM, plant=3), "unknown plant class"),
    (lambda: tisim.ClosedLoop(_grid(), LAM).run(1.5), "steps must be an integer, got 1.5"),
    (lambda: tisim.ClosedLoop(_grid(), LAM).run(-1), "steps must be >= 0"),
    (lambda: tisim.PlantStepper(_grid(), LAM).initial_state(np.zeros(5)), r"u0 must be a number, shape \(21,\)"),
    (lambda: tisim.PlantStepper(_grid(), LAM).initial_state(np.zeros((2, 3, 21))), "u0 must be a number"),
    (lambda: tisim.PlantStepper(_grid(), LAM).initial_state(1.0, batch=0), "batch must be >= 1"),
]


@pytest.mark.parametrize("call, message", REFUSED)
def test_public_arguments_are_refused_naming_the_argument(call, message):
    with pytest.raises(TisimError, match=message) as refused:
        call()
    assert "\n" not in one_line(refused.value)


def test_numpy_scalars_are_numbers_where_a_float_or_an_integer_is_expected():
    loop = tisim.ClosedLoop(_grid(), LAM, gain=np.float32(50), lambda_bar=np.float64(30), update_every=np.int64(2),
                            log_every=np.int32(5))
    assert (loop.gain, loop.lambda_bar, loop.log_every) == (50.0, 30.0, 5)
    assert Grid(np.int64(21), np.float32(1e-4)).nx == 21 and _grid().steps_for(np.float64(1e-3)) == 10
    assert loop.run(np.int64(10)).final_u.shape == (1, 21)


@pytest.mark.parametrize("depth", [9, 50, 3000])
def test_a_scenario_nested_too_deeply_is_refused(tmp_path, depth):
    nested = "{a = " * depth + "1" + "}" * depth
    path = tmp_path / "deep.toml"
    path.write_text(f"[plant]\nlambda = {nested}\n")
    result = CliRunner().invoke(main, ["simulate", str(path), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1 and "nests tables or arrays" in result.output and "internal error" not in result.output
    section = {"a": 1}
    for _ in range(depth):
        section = {"a": section}
    with pytest.raises(ScenarioError, match="nests tables or arrays more than 8 levels"):
        resolve({"plant": {"lambda": section}})


def test_a_deep_but_legal_recipe_still_resolves():
    from tisim.data.generate import resolve_recipe

    assert resolve_recipe("transport-broad")["plant"]["pde"] == "transport"


@pytest.mark.parametrize("variable, value, message", [
    ("TISIM_ARCH", "bogus", "environment variable TISIM_ARCH must be one of"),
    ("TISIM_PRECISION", "f16", "environment variable TISIM_PRECISION must be one of"),
    ("TISIM_ENCODE_THREADS", "abc", "environment variable TISIM_ENCODE_THREADS must be an integer, got 'abc'"),
    ("TISIM_ENCODE_THREADS", "-3", "environment variable TISIM_ENCODE_THREADS must be >= 0"),
])
def test_environment_variables_are_checked_naming_the_variable(monkeypatch, variable, value, message):
    from tisim.core import backend
    from tisim.data.chunks import _threads

    monkeypatch.setenv(variable, value)
    monkeypatch.setattr(backend, "_runtime", None)  # as in a fresh process: the variables are read at the start
    with pytest.raises(TisimError, match=message):
        backend.ensure_initialized() if variable != "TISIM_ENCODE_THREADS" else _threads()


@pytest.mark.parametrize("length", [10_000, 5_000_000])
def test_a_value_too_long_to_echo_is_cut_and_its_length_said(tmp_path, length):
    model = "x" * length
    result = CliRunner().invoke(main, ["simulate", "seed", "--set", "kernel.source='neural'", "--set",
                                       f"kernel.model='{model}'", "--out", str(tmp_path / "o")])
    line = result.output.strip().splitlines()[-1]
    assert result.exit_code == 1 and line.startswith("Error: model directory xxx")
    assert f"({length:,} characters)" in line and len(line) < 400


@pytest.mark.parametrize("keyword, value, message", [
    ("test_fraction", 1.0, "test_fraction must be <= 0.99"), ("test_fraction", -0.1, "test_fraction must be >= 0"),
    ("test_fraction", float("nan"), "test_fraction must be finite"), ("epochs", 0, "epochs must be >= 1"),
    ("epochs", 2.5, "epochs must be an integer"),
    ("plan_overrides", {"batch_size": 0}, "batch_size must be >= 1"),
    ("plan_overrides", {"learning_rate": float("inf")}, "learning_rate must be finite"),
    ("plan_overrides", {"learning_rate": 0.0}, "learning_rate must be > 0"),
    ("plan_overrides", {"weight_decay": -1e-4}, "weight_decay must be >= 0"),
    ("plan_overrides", {"samples_per_epoch": 0.5}, "samples_per_epoch must be an integer"),
    ("plan_overrides", {"threads": True}, "threads must be an integer"),
])
def test_training_arguments_are_refused_before_torch_sees_them(tmp_path, keyword, value, message):
    from tisim.neural.training import train

    with pytest.raises(TisimError, match=message):
        train(tmp_path / "missing", "tiny", tmp_path / "m", **{keyword: value})


@pytest.mark.parametrize("nx", [5, 11, 12])
def test_the_papers_convolutional_branch_refuses_a_grid_too_small_for_it(nx):
    from tisim.neural.deeponet import DeepONet
    from tisim.neural.registry import ARCHITECTURES

    with pytest.raises(TisimError, match=f"needs nx >= 13 grid points, got nx = {nx}"):
        DeepONet(nx, ARCHITECTURES["paper"])
    assert DeepONet(13, ARCHITECTURES["paper"]) is not None


ENV_SCENARIO = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.005}}


@pytest.mark.parametrize("actions", [[["1.5"], ["2"]], np.array([[1 + 2j], [0]]), [[True], [False]], [[None], [1]],
                                     "ab", np.array([["x"], ["y"]], dtype=object)])
def test_env_actions_that_are_not_real_numbers_are_refused_not_cast(actions):
    from tisim.env import ReactionDiffusionVectorEnv

    env = ReactionDiffusionVectorEnv(2, scenario=ENV_SCENARIO, frame_skip=10)
    env.reset(seed=1)
    with pytest.raises(TisimError, match=r"actions must be real numbers \(float or int\)"):
        env.step(actions)
    observations, *_ = env.step(np.array([[1], [2]], dtype=np.int32))  # integers are numbers
    assert observations.shape == (2, 21)


@pytest.mark.parametrize("mask", [[np.nan, 1], [2, 0], [-1, 1], ["a", "b"], [0.5, 1.0]])
def test_a_reset_mask_of_other_than_booleans_is_refused(mask):
    from tisim.env import ReactionDiffusionVectorEnv

    env = ReactionDiffusionVectorEnv(2, scenario=ENV_SCENARIO, frame_skip=10)
    env.reset(seed=1)
    with pytest.raises(TisimError, match=r"options\['reset_mask'\] must be booleans"):
        env.reset(options={"reset_mask": mask})
    for good in ([1, 0], [True, False], np.array([0, 1], dtype=np.uint8)):
        env.reset(options={"reset_mask": good})


@pytest.mark.parametrize("action", ["1.0", np.array([1j]), np.array([True])])
def test_the_one_plant_env_refuses_actions_that_are_not_real_numbers(action):
    from tisim.env import ReactionDiffusionEnv

    env = ReactionDiffusionEnv(scenario=ENV_SCENARIO, frame_skip=10)
    env.reset(seed=0)
    with pytest.raises(TisimError, match=r"action must be a real number"):
        env.step(action)
