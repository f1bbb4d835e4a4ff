"""The adaptive closed loop: the seed's figures, an independent numpy loop, baselines, batching, refusals."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

import tisim
from tisim.cli import main
from tisim.loop.closed_loop import ClosedLoop, Perturbation
from tisim.loop.scenario import ScenarioError, resolve
from tisim.loop.simulate import l2_norm
from tisim.testing import reference


@pytest.fixture(scope="module")
def seed_run():
    return tisim.simulate("seed")


def test_seed_scenario_reproduces_spec_figures(seed_run):
    logs, summary = seed_run.logs, seed_run.summary
    at = {round(t, 6): i for i, t in enumerate(logs.time)}
    assert logs.series("lambda_err_l2")[at[0.0], 0] == pytest.approx(17.76, abs=0.01)
    transient = at[0.01]
    assert logs.series("u_l2")[transient, 0] == pytest.approx(49.31, rel=0.01)
    assert logs.series("u_max")[transient, 0] == pytest.approx(148.6, rel=0.01)
    assert logs.series("lambda_err_l2")[transient, 0] == pytest.approx(17.71, rel=0.01)
    # the digits the README prints: ||u||(0.5) = 7.763e-4, max |u| = 1.235e-3, ||lambda - lambda_hat|| = 28.13
    assert summary["final_u_l2"][0] == pytest.approx(7.763e-4, abs=5e-8)
    assert summary["final_u_max"][0] == pytest.approx(1.235e-3, abs=5e-7)
    assert summary["final_lambda_err_l2"][0] == pytest.approx(28.13, abs=5e-3)
    assert logs.series("u_l2")[-1, 0] == pytest.approx(summary["final_u_l2"][0], rel=1e-12)
    assert np.nanmax(logs.lambda_hat) == pytest.approx(92, abs=1.5)  # the overshoot docs/math.md describes
    assert summary["diverged"] == [False]


@pytest.mark.parametrize(("scheme", "quadrature", "lambda_bar", "update_every"),
                         [("seed", "seed", None, 1), ("second_order", "trapezoid", None, 1),
                          ("second_order", "trapezoid", 30.0, 1), ("seed", "trapezoid", None, 3)])
def test_matches_independent_numpy_loop(scheme, quadrature, lambda_bar, update_every):
    nx, steps, dt = 21, 300, 1e-4
    g = np.array([8.6, 9.0, 9.4])
    lam = tisim.families.chebyshev(nx, g)
    u0 = 20.0 * np.sin(np.linspace(0, 1, nx) * 2.0) + 5.0
    loop = ClosedLoop(tisim.Grid(nx, dt=dt), lam, lambda_hat0=25.0, u0=u0, gain=50.0, lambda_bar=lambda_bar,
                      scheme=scheme, quadrature=quadrature, update_every=update_every, log_every=50)
    logs = loop.run(steps, chunk_steps=70)  # chunks that do not divide the run
    for b in range(3):
        u_ref, a_ref = reference.closed_loop_numpy(lam[b], np.full(nx, 25.0), u0, gain=50.0, dt=dt, steps=steps,
                                                   scheme=scheme, quadrature=quadrature, lambda_bar=lambda_bar,
                                                   update_every=update_every)
        np.testing.assert_allclose(logs.final_u[b], u_ref, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(logs.final_lambda_hat[b], a_ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("nx", [3, 4, 5, 22, 23])
def test_matches_numpy_loop_for_every_row_rotation(nx):
    """The fd row pass keeps three rolling rows in lane components i % 3: every N mod 3, and N = 3."""
    steps, dt = 120, 1e-4
    lam = tisim.families.chebyshev(nx, np.array([8.7, 9.3]))
    u0 = 20.0 * np.sin(np.linspace(0, 1, nx) * 2.0) + 5.0
    for scheme, quadrature in (("seed", "seed"), ("second_order", "trapezoid")):
        logs = ClosedLoop(tisim.Grid(nx, dt=dt), lam, lambda_hat0=25.0, u0=u0, gain=50.0, scheme=scheme,
                          quadrature=quadrature, log_every=40).run(steps)
        for b in range(2):
            u_ref, a_ref = reference.closed_loop_numpy(lam[b], np.full(nx, 25.0), u0, gain=50.0, dt=dt, steps=steps,
                                                       scheme=scheme, quadrature=quadrature)
            np.testing.assert_allclose(logs.final_u[b], u_ref, rtol=1e-9, atol=1e-11)
            np.testing.assert_allclose(logs.final_lambda_hat[b], a_ref, rtol=1e-9, atol=1e-9)


def test_open_loop_grows_and_exact_kernel_gives_target_decay():
    open_run = tisim.simulate("seed", kernel={"source": "open"}, grid={"t_end": 0.1})
    u_l2 = open_run.logs.series("u_l2")[:, 0]
    assert u_l2[-1] > 3 * u_l2[0]
    assert np.all(np.diff(u_l2[len(u_l2) // 2 :]) > 0)  # unstable: growing once the transient is over
    exact = tisim.simulate("seed", kernel={"source": "exact", "scheme": "second_order", "quadrature": "trapezoid"},
                           grid={"t_end": 0.3}, output={"log_every": 500})
    w = exact.logs.series("w_hat_l2")[:, 0]
    t = exact.logs.time
    later = t >= 0.02
    bound = w[later][0] * np.exp(-np.pi**2 * (t[later] - t[later][0]))
    assert np.all(w[later] <= bound * 1.02), (w[later] / bound).max()


def test_trapezoid_control_law_solves_for_the_boundary_value():
    nx = 31
    lam = tisim.families.chebyshev(nx, 9.0)
    loop = ClosedLoop(tisim.Grid(nx, dt=2e-4), lam, source="exact", scheme="second_order", quadrature="trapezoid")
    logs = loop.run(37)
    u = logs.final_u[0]
    k_row = tisim.solve_kernel(lam, "second_order")[-1]
    f = k_row * u
    trapezoid = (f.sum() - 0.5 * (f[0] + f[-1])) / (nx - 1)
    assert u[-1] == pytest.approx(trapezoid, rel=1e-12)


def test_projection_keeps_the_bound():
    run = tisim.simulate("seed", adaptation={"lambda_bar": 40.0}, grid={"t_end": 0.2}, output={"log_every": 20})
    assert np.nanmax(np.abs(run.logs.lambda_hat)) <= 40.0
    assert np.nanmax(np.abs(run.logs.lambda_hat)) == pytest.approx(40.0)  # it is reached (no projection: 92)


def test_batch_equals_each_plant_alone():
    g = [8.5, 9.1, 9.5]
    same = {"lambda": {"family": "array", "values": list(tisim.families.chebyshev(101, 9.0))}}
    batch = tisim.simulate("seed", plants=3, plant=same, grid={"t_end": 0.02})
    single = tisim.simulate("seed", plants=1, plant=same, grid={"t_end": 0.02})
    for b in range(3):  # three copies of one plant in a batch: each is bit for bit the plant alone
        np.testing.assert_array_equal(batch.logs.final_u[b], single.logs.final_u[0])
        np.testing.assert_array_equal(batch.logs.scalars[:, b], single.logs.scalars[:, 0])
    lam = tisim.families.chebyshev(101, np.array(g))
    loop = ClosedLoop(tisim.Grid(101, dt=1e-5), lam, scheme="seed", quadrature="seed")
    together = loop.run(2000)
    for b in range(3):
        alone = ClosedLoop(tisim.Grid(101, dt=1e-5), lam[b], scheme="seed", quadrature="seed").run(2000)
        np.testing.assert_array_equal(together.final_u[b], alone.final_u[0])
        np.testing.assert_array_equal(together.scalars[:, b], alone.scalars[:, 0])


def test_diverging_plant_is_stopped_without_disturbing_the_others():
    nx = 101
    good = tisim.families.chebyshev(nx, 9.0)
    lam = np.stack([good, np.full(nx, 3000.0), good])
    loop = ClosedLoop(tisim.Grid(nx, dt=1e-5), lam, source="open", divergence_bound=1e6)
    logs = loop.run(3000)
    assert logs.diverged.tolist() == [False, True, False]
    assert 0 < logs.diverged_time[1] < 0.03
    alone = ClosedLoop(tisim.Grid(nx, dt=1e-5), good, source="open", divergence_bound=1e6).run(3000)
    np.testing.assert_array_equal(logs.final_u[0], alone.final_u[0])
    assert np.isnan(logs.series("u_l2")[-1, 1]) and np.isfinite(logs.series("u_l2")[-1, 0])


def test_neural_plug_in_point_equals_fd():
    nx = 41
    lam = tisim.families.chebyshev(nx, np.array([8.8, 9.2]))
    calls = []

    def kernel_function(lambda_hat):
        calls.append(lambda_hat.shape)
        return tisim.solve_kernel(lambda_hat)

    neural = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="neural", kernel_function=kernel_function,
                        update_every=5).run(200)
    fd = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="fd", update_every=5).run(200)
    assert len(calls) == 41 and calls[0] == (2, nx)  # steps 0, 5, ..., 195, and 200 for the final log entry
    # a supplied kernel equal to the sweep's is read by the sweep's own row pass: the fd loop's bits
    for name in ("final_u", "final_lambda_hat", "scalars", "u", "lambda_hat"):
        np.testing.assert_array_equal(getattr(neural, name), getattr(fd, name), err_msg=name)
    every_step = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="neural", kernel_function=tisim.solve_kernel).run(200)
    swept = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam).run(200)  # swept on the fly, nothing stored
    np.testing.assert_array_equal(every_step.final_u, swept.final_u)
    np.testing.assert_array_equal(every_step.scalars, swept.scalars)

    def broken(lambda_hat):
        return np.zeros((2, nx, nx - 1))

    with pytest.raises(ValueError, match="kernel_function returned shape"):
        ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="neural", kernel_function=broken).run(3)


def test_reference_kernels_measure_the_source_error():
    """The kernel error is computed for every source (none is assumed to be its own reference): a
    uniform 1% error reads 1%; a shifted estimate's error is what an independent numpy sweep and
    norm give from the logged lambda_hat; frozen's grows from 0 as lambda_hat moves away."""
    lam = tisim.families.chebyshev(41, 9.0)
    scaled = ClosedLoop(tisim.Grid(41, dt=1e-4), lam, source="neural", log_every=10,
                        kernel_function=lambda a: 1.01 * tisim.solve_kernel(a)).run(50, reference_kernels=True)
    np.testing.assert_allclose(scaled.kernel_error, 0.01, rtol=1e-9)
    shifted = ClosedLoop(tisim.Grid(41, dt=1e-4), lam, source="neural", log_every=10, scheme="seed",
                         kernel_function=lambda a: tisim.solve_kernel(a + 2.0, "seed")).run(50, reference_kernels=True)
    for entry, lambda_hat in enumerate(shifted.lambda_hat[:, 0]):
        k, k_ref = reference.kernel_numpy(lambda_hat + 2.0, "seed"), reference.kernel_numpy(lambda_hat, "seed")
        mask = np.tril(np.ones((41, 41), dtype=bool))
        expected = np.sqrt(((k - k_ref)[mask] ** 2).sum() / (k_ref[mask] ** 2).sum())
        assert shifted.kernel_error[entry, 0] == pytest.approx(expected, rel=1e-9)
    fd = tisim.simulate("seed", grid={"t_end": 0.01}, kernel={"reference": True})
    assert fd.summary["kernel_rel_l2_max"] == 0.0  # computed: the sweep against itself
    frozen = tisim.simulate("seed", grid={"t_end": 0.01}, kernel={"source": "frozen", "reference": True})
    assert frozen.logs.kernel_error[0, 0] == 0.0 and frozen.summary["kernel_rel_l2_max"] == 0.0  # never adapts
    exact = tisim.simulate("seed", grid={"t_end": 0.01}, kernel={"source": "exact", "reference": True})
    assert exact.summary["kernel_rel_l2_max"] == 0.0  # lambda_hat = lambda: the FD kernel of the estimate


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"grid": {"nx": 101, "dx": 0.1}}, "grid.dx"),
        ({"kernel": {"source": "spectral"}}, "kernel.source"),
        ({"grid": {"dt": 1e-4}}, "largest stable dt is 5e-05"),
        ({"adaptation": {"gain": -1.0}}, "adaptation.gain"),
        ({"grid": {"nx": 2}}, "grid.nx"),
        ({"kernel": {"scheme": "upwind"}}, "kernel.scheme"),
        ({"plant": {"lambda": {"family": "chebyshev", "h": 2}}}, "plant.lambda.h"),
        ({"stuff": {"a": 1}}, "stuff"),
        ({"grid": {"t_end": 0.123456789}}, "whole number"),
        ({"kernel": {"source": "neural"}}, "kernel.model"),
    ],
)
def test_bad_scenarios_are_refused_naming_the_key(overrides, message):
    with pytest.raises(ScenarioError, match=message.replace(".", r"\.")):
        resolve("seed", overrides=overrides)


def test_toml_file_and_cli(tmp_path):
    scenario = tmp_path / "many.toml"
    scenario.write_text(
        '[grid]\nt_end = 0.005\n[plant]\nlambda = { family = "chebyshev", amplitude = 25.0, offset = 25.0 }\n'
        'plants = 5\ng_range = [8.5, 9.5]\nseed = 7\n[output]\nlog_every = 50\n'
    )
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["simulate", str(scenario), "--out", str(out), "--set", "kernel.source=frozen"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    for key in ("plants", "steps", "wall_s", "plant_steps_per_s", "final_u_l2", "final_u_max",
                "final_lambda_err_l2", "diverged", "config"):
        assert key in summary
    assert summary["plants"] == 5 and summary["steps"] == 500 and summary["config"]["kernel"]["source"] == "frozen"
    g = summary["parameters"]["g"]
    assert np.allclose(g, [tisim.families.uniform(np.random.default_rng([7, b]), 8.5, 9.5, 1)[0] for b in range(5)])
    data = np.load(out / "trajectory.npz")
    assert data["u"].shape == (11, 5, 101) and data["time"][-1] == pytest.approx(0.005)
    np.testing.assert_allclose(data["u_l2"][-1], l2_norm(data["u"][-1]))
    bad = CliRunner().invoke(main, ["simulate", "seed", "--out", str(out), "--set", "grid.bogus=1"])
    assert bad.exit_code != 0 and "grid.bogus" in bad.output


def test_loop_refusals():
    grid = tisim.Grid(11, dt=1e-3)
    lam = np.zeros(11)
    with pytest.raises(ValueError, match="gain"):
        ClosedLoop(grid, lam, gain=0.0)
    with pytest.raises(ValueError, match="unknown kernel source"):
        ClosedLoop(grid, lam, source="magic")
    with pytest.raises(ValueError, match="lambda_bar"):
        ClosedLoop(grid, lam, lambda_bar=10.0, lambda_hat0=25.0)
    with pytest.raises(ValueError, match="finite"):
        ClosedLoop(grid, np.full(11, np.nan))
    with pytest.raises(ValueError, match="kernel_function"):
        ClosedLoop(grid, lam, source="neural")


def test_example_scenarios_resolve():
    from pathlib import Path

    import tomllib

    examples = sorted((Path(__file__).resolve().parent.parent / "examples").glob("*.toml"))
    assert examples
    for path in examples:
        written = tomllib.loads(path.read_text())
        config = resolve(path)
        for section, values in written.items():  # every value the file sets is the one the run uses
            for key, value in values.items():
                resolved = config[section][key]
                if isinstance(value, dict):
                    assert {k: resolved[k] for k in value} == pytest.approx(value), f"{path.name}: {section}.{key}"
                else:
                    assert resolved == pytest.approx(value), f"{path.name}: {section}.{key}"
        short = tisim.simulate(path, plants=2, grid={"t_end": 10 * config["grid"]["dt"]}, output={"log_every": 5})
        assert short.summary["steps"] == 10 and all(v is not None for v in short.summary["final_u_l2"])


def test_neural_source_survives_a_diverging_plant():
    nx = 21
    lam = np.stack([tisim.families.chebyshev(nx, 9.0), np.full(nx, 3000.0)])
    loop = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="neural", divergence_bound=1e6,
                      kernel_function=lambda a: tisim.solve_kernel(a))
    logs = loop.run(400)
    assert logs.diverged.tolist() == [False, True]
    alone = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam[0], source="neural",
                       kernel_function=lambda a: tisim.solve_kernel(a)).run(400)
    np.testing.assert_array_equal(logs.final_u[0], alone.final_u[0])


def test_f32_loop_close_to_f64(reinit):
    """Both loop paths (fd on lane vectors, stored kernels for frozen) in single precision."""
    runs = {}
    for precision in ("f64", "f32"):
        reinit(arch="cpu", precision=precision)
        for source in ("fd", "frozen"):
            run = tisim.simulate("seed", kernel={"source": source}, grid={"t_end": 0.02})
            runs[precision, source] = run.logs
    for source in ("fd", "frozen"):
        single, double = runs["f32", source], runs["f64", source]
        assert single.final_u.dtype == np.float32
        scale = np.abs(double.final_u).max()
        assert np.abs(single.final_u - double.final_u).max() < 1e-4 * scale, source
        np.testing.assert_allclose(single.final_lambda_hat, double.final_lambda_hat, rtol=1e-4)


@pytest.mark.parametrize("name", ["frozen", "exact"])
def test_stored_kernel_sources_match_the_numpy_loop(name):
    """frozen: the kernel of lambda_hat(0) throughout, no adaptation; exact: the kernel of the true
    lambda.  The numpy loop with that fixed kernel (``kernel_of``) and gain 0 is the same loop."""
    nx, steps, dt = 21, 400, 1e-4
    lam = tisim.families.chebyshev(nx, np.array([8.6, 9.4]))
    u0 = 20.0 * np.sin(np.linspace(0, 1, nx) * 2.0) + 5.0
    for scheme, quadrature in (("seed", "seed"), ("second_order", "trapezoid")):
        logs = ClosedLoop(tisim.Grid(nx, dt=dt), lam, lambda_hat0=25.0, u0=u0, gain=50.0, source=name,
                          scheme=scheme, quadrature=quadrature, log_every=100).run(steps)
        for b in range(2):
            source = np.full(nx, 25.0) if name == "frozen" else lam[b]
            fixed = reference.kernel_numpy(source, scheme)
            u_ref, a_ref = reference.closed_loop_numpy(lam[b], source, u0, gain=0.0, dt=dt, steps=steps, scheme=scheme,
                                                       quadrature=quadrature, kernel_of=lambda _a, k=fixed: k)
            np.testing.assert_allclose(logs.final_u[b], u_ref, rtol=1e-9, atol=1e-11)
            np.testing.assert_array_equal(logs.final_lambda_hat[b], a_ref)  # never adapted


def test_a_callable_kernel_failing_for_one_plant_stops_that_plant_alone():
    nx = 21
    lam = tisim.families.chebyshev(nx, np.array([8.7, 9.0, 9.3]))

    def kernels(lambda_hat):
        k = tisim.solve_kernel(lambda_hat)
        k[1] = np.nan  # plant 1's kernel is not finite
        return k

    grid = tisim.Grid(nx, dt=1e-4)
    with pytest.warns(RuntimeWarning, match=r"plant\(s\) \[1\]"):
        failing = ClosedLoop(grid, lam, source="neural", kernel_function=kernels, update_every=5).run(200)
    healthy = ClosedLoop(grid, lam, source="neural", kernel_function=tisim.solve_kernel, update_every=5).run(200)
    assert failing.kernel_failed.tolist() == [False, True, False]
    assert failing.diverged.tolist() == [False, False, False]
    assert failing.kernel_failed_time[1] == 0.0
    for b in (0, 2):  # the others run on, bit for bit as without the failing plant
        np.testing.assert_array_equal(failing.final_u[b], healthy.final_u[b])
    np.testing.assert_array_equal(failing.final_u[1], ClosedLoop(grid, lam[1]).u0[0])  # stopped where it started


def _perturbed(nx=21, eps=0.0, relative=True, fields=None, steps=300, **options):
    lam = tisim.families.chebyshev(nx, np.array([8.7, 9.3]))
    grid = tisim.Grid(nx, dt=1e-4)
    perturbation = Perturbation(eps=np.full(2, eps), relative=np.full(2, relative), fields=fields)
    return ClosedLoop(grid, lam, perturbation=perturbation, log_every=50, **options).run(steps), lam, grid


@pytest.mark.parametrize(("scheme", "quadrature"), [("seed", "seed"), ("second_order", "trapezoid")])
def test_perturbed_loop_with_eps_zero_is_the_fd_loop_bitwise(scheme, quadrature):
    logs, lam, grid = _perturbed(eps=0.0, scheme=scheme, quadrature=quadrature)
    stored = ClosedLoop(grid, lam, store_kernels=True, log_every=50, scheme=scheme, quadrature=quadrature).run(300)
    np.testing.assert_array_equal(logs.final_u, stored.final_u)
    np.testing.assert_array_equal(logs.scalars, stored.scalars)
    swept = ClosedLoop(grid, lam, log_every=50, scheme=scheme, quadrature=quadrature).run(300)  # nothing stored
    for name in ("final_u", "final_lambda_hat", "scalars", "u", "lambda_hat"):
        np.testing.assert_array_equal(logs.__dict__[name], swept.__dict__[name], err_msg=name)


def test_a_loop_runs_twice_from_its_initial_state():
    """run() starts from u0 and lambda_hat0 each time (it does not write into the loop's arrays)."""
    lam = tisim.families.chebyshev(21, np.array([8.7, 9.3]))
    for name in ("fd", "exact"):
        loop = ClosedLoop(tisim.Grid(21, dt=1e-4), lam, source=name)
        before = loop.lambda_hat0.copy()
        first, second = loop.run(60), loop.run(60)
        np.testing.assert_array_equal(first.final_u, second.final_u)
        np.testing.assert_array_equal(loop.lambda_hat0, before)


def test_perturbation_is_the_kernel_it_says():
    """k_hat = (1 + eps) k_fd, and k_fd + eps ||k_fd||_inf phi, against the same kernels from a Python callable."""
    nx, eps = 21, 0.3
    x = np.linspace(0, 1, nx)
    phi = np.tril(np.outer(x, np.cos(0.5 * np.pi * x)))
    fields = np.repeat(phi[None], 2, axis=0)
    for relative in (True, False):
        logs, lam, grid = _perturbed(eps=eps, relative=relative, fields=None if relative else fields)

        def kernels(lambda_hat, relative=relative):
            k = tisim.solve_kernel(lambda_hat)
            if relative:
                return k + eps * k
            sup = np.abs(k).max(axis=(1, 2), keepdims=True)
            return k + eps * sup * phi

        ref = ClosedLoop(grid, lam, source="neural", kernel_function=kernels, log_every=50).run(300)
        np.testing.assert_allclose(logs.final_u, ref.final_u, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(logs.final_lambda_hat, ref.final_lambda_hat, rtol=1e-10)


def test_a_perturbed_kernel_solved_every_few_steps_is_read_perturbed_in_between():
    """update_every = 3: the perturbed kernel is solved and perturbed at every third step (the perturbed
    entries written back, the untouched column k(x, 0) and the upper triangle of phi included) and read
    as it was in between: a Python callable asked every third step gives the same loop."""
    nx, eps = 22, 0.25
    phi = np.random.default_rng(7).normal(size=(2, nx, nx))  # nonzero in column 0 and above the diagonal
    logs, lam, grid = _perturbed(nx=nx, eps=eps, relative=False, fields=phi, steps=200, update_every=3)

    def kernels(lambda_hat):
        k = tisim.solve_kernel(lambda_hat)
        sup = np.abs(k).max(axis=(1, 2), keepdims=True)
        return k + eps * sup * np.tril(phi)

    ref = ClosedLoop(grid, lam, source="neural", kernel_function=kernels, update_every=3, log_every=50).run(200)
    np.testing.assert_allclose(logs.final_u, ref.final_u, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(logs.final_lambda_hat, ref.final_lambda_hat, rtol=1e-10)
    every_step = _perturbed(nx=nx, eps=eps, relative=False, fields=phi, steps=200)[0]
    assert not np.allclose(every_step.final_lambda_hat, logs.final_lambda_hat, rtol=1e-6)


def test_a_large_uniform_kernel_error_destabilises():
    grid = tisim.Grid(31, dt=1e-4)
    lam = tisim.families.chebyshev(31, np.array([9.0, 9.0]))
    perturbation = Perturbation(eps=np.array([0.0, -1.0, 100.0]), relative=np.ones(3, bool))
    lam = np.repeat(lam[:1], 3, axis=0)
    logs = ClosedLoop(grid, lam, perturbation=perturbation, scheme="seed", quadrature="seed", log_every=1000).run(10000)
    u_l2 = logs.series("u_l2")
    assert u_l2[-1, 0] < 1e-2 * u_l2[0, 0]  # the exact FD kernel regulates in t = 1
    for b in (1, 2):  # no kernel at all (the open loop), or a hundred and one times it, does not
        assert logs.diverged[b] or u_l2[-1, b] > u_l2[0, b]
    with pytest.raises(ValueError, match="fields"):
        ClosedLoop(grid, lam, perturbation=Perturbation(eps=np.zeros(3), relative=np.zeros(3, bool)))
    with pytest.raises(ValueError, match="fd source"):
        ClosedLoop(grid, lam, source="exact", perturbation=perturbation)


def test_out_of_range_flag_fires_outside_the_training_range_only():
    """A plant whose lambda_hat leaves the model's training range is flagged (and when); one inside is not."""
    nx = 21
    lam = tisim.families.chebyshev(nx, np.array([9.0, 9.0]))
    grid = tisim.Grid(nx, dt=1e-4)
    free = ClosedLoop(grid, lam, log_every=1, field_plants=2).run(400)  # the fd path of lambda_hat, every step
    path = free.lambda_hat[:, 0]
    low, high = path.min(axis=0) - 1e-9, path.max(axis=0) + 1e-9  # plant 0's whole path is inside
    inside = ClosedLoop(grid, lam, source="neural", kernel_function=tisim.solve_kernel, log_every=10,
                        lambda_hat_range=(low, high)).run(400)
    assert inside.out_of_range.tolist() == [False, False]
    narrow_high = high.copy()
    narrow_high[5] = path[200, 5] - 1e-9  # the path crosses it by step 200
    crossing = int(np.argmax(path[:, 5] > narrow_high[5]))
    flagged = ClosedLoop(grid, lam, source="neural", kernel_function=tisim.solve_kernel, log_every=10,
                         lambda_hat_range=(low, narrow_high)).run(400)
    assert flagged.out_of_range.tolist() == [True, True]
    assert flagged.out_of_range_time[0] == pytest.approx(crossing * grid.dt)  # refreshed every step
    np.testing.assert_array_equal(flagged.final_u, inside.final_u)  # a flag, not a change


def test_out_of_range_is_in_the_recording(tmp_path):
    import rerun as rr

    from tisim.loop.simulate import SimulationResult
    from tisim.viz.recording import record_simulation

    nx = 21
    lam = tisim.families.chebyshev(nx, np.array([9.0]))
    grid = tisim.Grid(nx, dt=1e-4)
    loop = ClosedLoop(grid, lam, source="neural", kernel_function=tisim.solve_kernel, log_every=10,
                      lambda_hat_range=(np.full(nx, 0.0), np.full(nx, 25.5)))
    logs = loop.run(200)
    assert logs.out_of_range[0]
    config = resolve({"grid": {"nx": nx, "dt": 1e-4, "t_end": 0.02}})
    result = SimulationResult(config=config, logs=logs, lam=lam, x=grid.x, summary={}, loop=loop)
    record_simulation(result, tmp_path / "r.rrd")
    reader = rr.chunk.RrdReader(str(tmp_path / "r.rrd"))
    texts = [str(c.to_record_batch()) for c in reader.stream().filter(content="/scenario").to_chunks()]
    assert any(f"training range at t = {logs.out_of_range_time[0]:.4g}" in text for text in texts)
