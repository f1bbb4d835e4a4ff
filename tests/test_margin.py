"""The margin experiment: eps_crit found by bisection is a real boundary, the report has every figure."""

import json

import numpy as np
import pytest

from tisim.data.generate import generate
from tisim.experiments import margin
from tisim.loop.scenario import resolve
from tisim.neural.training import train

TINY = {
    "grid": {"nx": 21, "dt": 1e-4, "t_end": 0.05},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 6,
              "g_range": [8.5, 9.5], "seed": 3},
    "kernel": {"scheme": "seed", "quadrature": "seed"},
    "dataset": {"sample_every": 10, "batch_plants": 6, "chunk_rows": 64},
}


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("margin")
    generate(TINY, root / "tiny.zarr")
    train(root / "tiny.zarr", "tiny", root / "model", epochs=3, seed=0)
    return root / "model"


def test_margin_report_and_bisection_boundary(tiny_model, tmp_path):
    report = margin.run_margin(tiny_model, tmp_path / "m", plants=2, rounds=1, nx=21, dt=1e-4, log=lambda m: None)
    saved = json.loads((tmp_path / "m" / "report.json").read_text())
    assert saved["families"].keys() == {"chebyshev", "random_smooth"}
    for family, entry in saved["families"].items():
        assert set(entry["shapes"]) == set(margin.SHAPES)
        assert entry["model_sup_eps"]["max"] > 0
        assert entry["eps_star_underflow"] and entry["eps_star_log10"] < -300  # lambda_bar = 50: vacuous
        eps_crit = entry["shapes"]["uniform"]["eps_crit"]["0.5"]  # one plant: every quantile is its eps_crit
        assert eps_crit in margin.GRID or np.isclose(eps_crit, np.sqrt(np.array(margin.GRID[:-1]) * margin.GRID[1:])).any()
        assert (tmp_path / "m" / f"margin-{family}-worst.rrd").stat().st_size > 0
    assert "| chebyshev | uniform |" in (tmp_path / "m" / "report.md").read_text()
    # the boundary is real: at eps_crit the plant regulates, at the next grid value above it does not
    config = resolve(margin.margin_scenario("chebyshev", 1, nx=21, dt=1e-4))
    fields_of = {"uniform": np.zeros((21, 21)), "smooth": margin._smooth_shape(21)}
    inside = {}
    for name in fields_of:  # a shape whose eps_crit lies inside the grid (uniform: often censored at 10)
        crit = report["families"]["chebyshev"]["shapes"][name]["eps_crit"]["0.5"]
        if margin.GRID[0] <= crit < margin.GRID[-1]:
            inside[name] = crit
    assert inside, "no shape's eps_crit inside the grid: the boundary cannot be checked"
    for name, crit in inside.items():
        above = min(e for e in margin.GRID if e > crit * 1.0001)  # the next value tried above eps_crit
        shapes = np.full(2, margin.SHAPES.index(name))
        fields = np.repeat(fields_of[name][None], 2, axis=0)
        ok = margin._regulated(config, shapes, np.array([crit, above]), fields, np.zeros(2, dtype=int))
        assert ok.tolist() == [True, False], name


def test_sweep_counts_kernel_failed_plants():
    """A plant stopped because its kernel is not finite is counted as kernel_failed (sweep.json and the
    table), not as 'diverged 0%, regulated 0%'."""
    import tisim
    from tisim.experiments import sweep
    from tisim.loop.closed_loop import ClosedLoop

    nx = 21
    lam = tisim.families.chebyshev(nx, np.array([8.7, 9.0, 9.3]))

    def kernels(lambda_hat):
        k = tisim.solve_kernel(lambda_hat)
        k[1] = np.nan
        return k

    with pytest.warns(RuntimeWarning, match="kernel_failed"):
        logs = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="neural", kernel_function=kernels).run(100)
    final = [None if failed else 1e-3 for failed in logs.kernel_failed]
    figures = sweep._figures(np.arange(3), final, logs.diverged, logs.series("u_l2")[0], None, logs.kernel_failed)
    entry = sweep._sweep_entry(figures, 1.0, 100)
    assert entry["kernel_failed"] == 1 and entry["kernel_failed_fraction"] == pytest.approx(1 / 3)
    assert entry["diverged_fraction"] == 0.0 and entry["regulated_fraction"] == pytest.approx(2 / 3)


def test_margin_refuses_bad_arguments(tiny_model, tmp_path):
    with pytest.raises(ValueError, match="shapes"):
        margin.run_margin(tiny_model, tmp_path / "m", plants=2, shapes=("uniform",), nx=21)
    with pytest.raises(ValueError, match="plants"):
        margin.run_margin(tiny_model, tmp_path / "m", plants=1, nx=21)


def test_margin_runs_for_the_transport_class_without_a_model(tmp_path):
    """The transport class's margin: its benchmark loop, the uniform and smooth shapes, no a-priori bound."""
    report = margin.run_margin(None, tmp_path / "t", plants=2, rounds=1, nx=21, pde="transport", log=lambda m: None)
    assert report["pde"] == "transport" and report["model"] is None
    for entry in report["families"].values():
        assert set(entry["shapes"]) == {"uniform", "smooth"} and entry["eps_star"] is None
        crit = entry["shapes"]["uniform"]["eps_crit"]["0.5"]
        assert crit == 0.0 or crit in margin.GRID or np.isclose(crit, np.sqrt(np.array(margin.GRID[:-1]) * margin.GRID[1:])).any()
    text = (tmp_path / "t" / "report.md").read_text()
    assert "no a-priori bound" in text and "| chebyshev | smooth |" in text
    # eps = 0 is the fd loop itself: it regulates the benchmark plant (so eps_crit > 0 is measurable)
    config = resolve(margin.margin_scenario("chebyshev", 1, nx=21, pde="transport"))
    assert margin._regulated(config, np.array([0]), np.array([0.0]), np.zeros((1, 21)), np.zeros(1, dtype=int)).all()


def test_a_round_split_into_batches_gives_the_same_eps_crit(monkeypatch):
    """The grid round and the bisections run every (plant, shape, eps) of a round in one batch; split into
    batches of one to three runs (BATCH_BYTES), each plant's eps_crit is the same to the bit."""
    config = resolve(margin.margin_scenario("chebyshev", 2, nx=21, dt=1e-4))
    fields_of = {"uniform": np.zeros((2, 21, 21)), "smooth": np.repeat(margin._smooth_shape(21)[None], 2, 0)}
    shapes = ("uniform", "smooth")
    whole = margin._bisect(config, fields_of, 2, lambda m: None, shapes)
    assert any(margin.GRID[0] <= c < margin.GRID[-1] for c in whole["smooth"])  # a bracket the bisection splits
    per_plant = margin.stored_memory_per_plant(21 * 21, 2, 8)
    regulated, sizes = margin._regulated, []

    def spy(config, shapes, eps, fields, plant_index):
        sizes.append(len(eps))
        return regulated(config, shapes, eps, fields, plant_index)

    monkeypatch.setattr(margin, "_regulated", spy)
    for runs in (1, 3):
        monkeypatch.setattr(margin, "BATCH_BYTES", runs * per_plant)
        sizes.clear()
        split = margin._bisect(config, fields_of, 2, lambda m: None, shapes)
        assert max(sizes) == runs and sum(sizes) >= 4 * len(margin.GRID)  # every row at every grid eps
        for key in whole:
            np.testing.assert_array_equal(split[key], whole[key], err_msg=f"{key}, batches of {runs}")
