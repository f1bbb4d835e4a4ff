"""Fixed costs (issue 28): what a command, a first call and a neural loop step cost before their useful work.

    python bench/startup.py [--quick] [--repeats 5] [--before DIR] [--out bench/results/startup.json]

Separate processes (``python -m tisim.cli``, each timed from start to exit; the median of ``--repeats``;
the CPU time is the child's user + system): ``tisim --help``, ``tisim kernel seed`` and ``tisim
simulate seed`` (into a temporary folder), cold (a fresh, empty Taichi offline cache,
``TI_OFFLINE_CACHE_FILE_PATH``) and warm (the second run on that cache); then four ``tisim simulate
seed`` started together (the 2-core machine shared, as a shell loop or the test suite shares it).
``--help`` and ``kernel`` are also checked for what they import (torch, rerun, gymnasium must not be).

One process (a worker, warm cache): ``import tisim``, ``tisim.init``, the first and second
``tisim.simulate("seed")`` (its ``wall_s`` and, where summary.json has it, ``compile_s``) and the
first and second ``tisim.solve_kernel`` (N = 101, one plant).  Taichi's own share is separated out:
its Python front end (the AST turned into IR: ``Kernel.materialize``), its back end
(``Program.get_total_compilation_time``: IR to LLVM, or the offline cache's load) and the rest of a
first call over the second (LLVM's machine code at a kernel's first launch); a second worker with
Taichi's kernel profiler on (``TI_KERNEL_PROFILER=1``) gives the kernel's own time in a steady call.

The neural loop: the seed scenario's loop (N = 101, B = 1, the kernel every step) with an untrained
DeepONet (``accurate``: the main job's size) against the FD loop, per step, each the second run in its
process (no compiling in it), the best of three; and the DeepONet's call on another grid (N = 201 from a model of 101:
:meth:`packed_on_grid`, the operators table's resolution transfer).

``--before DIR`` runs every figure for another checkout too (``git archive <rev> | tar -x -C DIR``),
interleaved with this tree's, on the same machine state.  The table prints each row of issue 28 that
concerns start-up beside the issue's figure ("today"), with the load (``/proc/loadavg``) before and
after; only ratios taken in one run compare on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HEAVY = ("torch", "rerun", "gymnasium")  # modules a command that does not use them must not import
ISSUE = {  # issue 28's figures ("today"), and its targets
    "simulate_warm_s": ("1.56-1.86 s", "<= 1.0 s"),
    "wall_over_repeat": ("3.3-3.9x (wall_s 0.97-1.07 s / 0.28 s)", "<= 1.5x"),
    "four_together_s": ("3.7 s each (1.7 s CPU each)", "CPU before first work halved"),
    "kernel_warm_s": ("0.90-0.99 s", "<= 0.6 s"),
    "import_init_s": ("0.45 s (import taichi + ti.init)", "-"),
    "solve_kernel_us": ("29-41 us", "<= 10 us"),
    "neural_vs_fd": ("99-110 s / 1.2-1.8 s (about 1 ms a step)", "<= 10x"),
}


def _cpu() -> str:
    """The CPU's model name (/proc/cpuinfo), else the platform's machine name."""
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform
    return platform.machine()


def _load() -> str:
    with open("/proc/loadavg") as handle:
        return ", ".join(handle.read().split()[:3])


def _environment(tree: str, cache: str | None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(Path(tree).resolve()), "TISIM_ARCH": "cpu"}
    if cache is not None:
        env["TI_OFFLINE_CACHE_FILE_PATH"] = cache
    return env


def _process(tree: str, arguments: list[str], cache: str | None, *, probe: bool = False) -> dict:
    """One ``python -m tisim.cli ARGUMENTS`` from start to exit: seconds, CPU seconds (and with ``probe``
    the heavy modules it imported)."""
    command = [sys.executable, "-m", "tisim.cli", *arguments]
    if probe:  # the same command, run through runpy, then its sys.modules listed
        code = ("import runpy, sys, json\nsys.argv = ['tisim', *json.loads(sys.argv[1])]\ntry:\n"
                " runpy.run_module('tisim.cli', run_name='__main__')\nexcept SystemExit:\n pass\n"
                f"print('\\nHEAVY', json.dumps([m for m in {list(HEAVY)!r} if m in sys.modules]))\n"
                "print('TISIM', sys.modules['tisim'].__file__)")
        command = [sys.executable, "-c", code, json.dumps(arguments)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    # cwd: not a checkout (``python -m`` puts the working directory first on sys.path, before PYTHONPATH)
    done = subprocess.run(command, env=_environment(tree, cache), capture_output=True, text=True,
                          cwd=tempfile.gettempdir())
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode:
        raise SystemExit(f"{' '.join(arguments)} in {tree} failed: {done.stderr.strip().splitlines()[-3:]}")
    result = {"s": seconds, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}
    if probe:
        heavy, where = done.stdout.rsplit("HEAVY", 1)[1].split("TISIM")
        result["heavy"] = json.loads(heavy)
        if not where.strip().startswith(str(Path(tree).resolve())):
            raise SystemExit(f"the process for {tree} imported tisim from {where.strip()}")
    return result


def _commands(out: str) -> dict:
    return {"help": ["--help"], "kernel": ["kernel", "seed"], "simulate": ["simulate", "seed", "--out", out]}


def _processes(trees: dict, repeats: int, scratch: Path) -> dict:
    """name -> tree -> {cold_s, warm_s, cold_cpu_s, warm_cpu_s} (medians), interleaved over the trees."""
    samples: dict = {}
    for repeat in range(repeats):
        for label, tree in trees.items():
            for name, arguments in _commands(str(scratch / f"out-{label}-{repeat}")).items():
                cache = tempfile.mkdtemp(prefix="ticache-", dir=scratch)  # cold: an empty offline cache
                for state in ("cold", "warm"):
                    if name == "simulate":
                        arguments = [*arguments[:-1], str(scratch / f"out-{label}-{repeat}-{state}")]
                    run = _process(tree, arguments, cache)
                    entry = samples.setdefault(name, {}).setdefault(label, {})
                    entry.setdefault(f"{state}_s", []).append(run["s"])
                    entry.setdefault(f"{state}_cpu_s", []).append(run["cpu_s"])
    return {name: {label: {key: statistics.median(values) for key, values in entry.items()}
                   for label, entry in by_tree.items()} for name, by_tree in samples.items()}


def _together(tree: str, count: int, scratch: Path, label: str) -> dict:
    """``count`` warm ``tisim simulate seed`` started at once: the median wall and CPU seconds of each."""
    env = _environment(tree, None)
    started, children = time.perf_counter(), []
    for index in range(count):
        command = [sys.executable, "-m", "tisim.cli", "simulate", "seed", "--out", str(scratch / f"together-{label}-{index}")]
        children.append(subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         cwd=tempfile.gettempdir()))
    walls, cpus = [], []
    pending = {child.pid for child in children}
    while pending:
        pid, status, usage = os.wait4(-1, 0)
        if pid in pending:
            pending.discard(pid)
            walls.append(time.perf_counter() - started)
            cpus.append(usage.ru_utime + usage.ru_stime)
            if status:
                raise SystemExit(f"a simulate started together failed in {tree} (status {status})")
    for child in children:
        child.returncode = 0  # reaped above
    return {"each_s": statistics.median(walls), "each_cpu_s": statistics.median(cpus)}


# ---------------------------------------------------------------- in one process (the worker)


def _worker(profiled: bool) -> dict:
    timings = {}
    start = time.perf_counter()
    import numpy as np

    import tisim
    timings["import_s"] = time.perf_counter() - start
    from taichi.lang import impl, kernel_impl

    front = {"s": 0.0}
    materialize = kernel_impl.Kernel.materialize

    def timed(self, *args, **kwargs):  # Taichi's Python front end: the AST to IR, once per kernel and signature
        begin = time.perf_counter()
        try:
            return materialize(self, *args, **kwargs)
        finally:
            front["s"] += time.perf_counter() - begin

    kernel_impl.Kernel.materialize = timed
    start = time.perf_counter()
    tisim.init(arch="cpu")
    timings["init_s"] = time.perf_counter() - start
    program = impl.get_runtime().prog

    def shares(call):
        front["s"], back = 0.0, program.get_total_compilation_time()
        begin = time.perf_counter()
        value = call()
        return value, time.perf_counter() - begin, front["s"], program.get_total_compilation_time() - back

    lam = tisim.families.chebyshev(101, 9.0)
    _, first, front_s, back_s = shares(lambda: tisim.solve_kernel(lam))
    begin = time.perf_counter()
    tisim.solve_kernel(lam)
    second = time.perf_counter() - begin
    steady = min(_call_time(lambda: tisim.solve_kernel(lam)) for _ in range(5))
    timings["solve_kernel"] = {"first_s": first, "second_s": second, "steady_s": steady, "front_end_s": front_s,
                               "back_end_s": back_s, "first_launch_rest_s": first - second - front_s - back_s}
    if profiled:
        import taichi as ti
        ti.profiler.clear_kernel_profiler_info()
        calls = 200
        for _ in range(calls):
            tisim.solve_kernel(lam)
        ti.sync()
        timings["solve_kernel"]["kernel_only_s"] = ti.profiler.get_kernel_profiler_total_time() / calls
        return timings
    runs = []
    for _ in range(2):
        result, total, front_s, back_s = shares(lambda: tisim.simulate("seed"))
        runs.append({"total_s": total, "wall_s": result.summary["wall_s"],
                     "compile_s": result.summary.get("compile_s"), "front_end_s": front_s, "back_end_s": back_s})
    timings["simulate"] = runs
    timings["neural"] = _neural(tisim, np)
    return timings


def _call_time(call, repeats: int = 2000) -> float:
    begin = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - begin) / repeats


def _neural(tisim, np) -> dict:
    """Per-step seconds of the seed loop (N = 101, B = 1, the kernel every step) with a DeepONet and with FD;
    and the DeepONet's call on another grid."""
    import torch

    from tisim.neural.operator import NeuralKernels
    from tisim.neural.registry import ARCHITECTURES, build_model
    torch.manual_seed(0)
    model = build_model(101, ARCHITECTURES["accurate"]).double().eval()
    function = NeuralKernels(model, torch.device("cpu"))
    steps = 1000
    figures = {}
    key = "source" if hasattr(tisim, "SOURCE_NAMES") else "backend"  # the kernel source's key (issue 29's rename)
    for name, options in (("fd", {}), ("neural", {"kernel": {key: "neural"}, "kernel_function": function})):
        tisim.simulate("seed", grid={"t_end": steps * 1e-5}, **options)  # compiles
        runs = [tisim.simulate("seed", grid={"t_end": steps * 1e-5}, **options).summary for _ in range(3)]
        figures[f"{name}_step_s"] = min(run["wall_s"] / run["steps"] for run in runs)  # the best of three
    fine = torch.as_tensor(tisim.families.chebyshev(201, np.linspace(8.5, 9.5, 8)))
    with torch.inference_mode():
        model.packed_on_grid(fine)
        figures["other_grid_call_s"] = min(_call_time(lambda: model.packed_on_grid(fine), 50) for _ in range(3))
    return figures


def _in_process(tree: str, profiled: bool) -> dict:
    env = _environment(tree, None)
    if profiled:
        env["TI_KERNEL_PROFILER"] = "1"
    done = subprocess.run([sys.executable, __file__, "--worker", "profiled" if profiled else "plain"], env=env,
                          capture_output=True, text=True, cwd=tempfile.gettempdir())
    if done.returncode:
        raise SystemExit(f"the worker in {tree} failed: {done.stderr.strip().splitlines()[-3:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- the report


def _fmt(value, unit="s") -> str:
    if value is None:
        return "-"
    if unit == "us":
        return f"{value * 1e6:.1f} us"
    if unit == "x":
        return f"{value:.2f}x"
    return f"{value:.3f} s"


def _rows(results: dict, labels: list[str]) -> list[list[str]]:
    def each(function, unit="s"):
        return [_fmt(function(label), unit) for label in labels]

    proc, inproc, together = results["processes"], results["in_process"], results["together"]
    rows = [
        ["`tisim --help`, warm", "-", "-", *each(lambda t: proc["help"][t]["warm_s"])],
        ["`tisim --help`, CPU", "-", "-", *each(lambda t: proc["help"][t]["warm_cpu_s"])],
        ["`tisim kernel seed`, cold", "-", "-", *each(lambda t: proc["kernel"][t]["cold_s"])],
        ["`tisim kernel seed`, warm", *ISSUE["kernel_warm_s"], *each(lambda t: proc["kernel"][t]["warm_s"])],
        ["`tisim simulate seed`, cold", "-", "-", *each(lambda t: proc["simulate"][t]["cold_s"])],
        ["`tisim simulate seed`, warm", *ISSUE["simulate_warm_s"], *each(lambda t: proc["simulate"][t]["warm_s"])],
        ["`tisim simulate seed`, warm, CPU", "-", "-", *each(lambda t: proc["simulate"][t]["warm_cpu_s"])],
        ["four `simulate seed` at once, each", *ISSUE["four_together_s"],
         *each(lambda t: together[t]["each_s"])],
        ["four at once, CPU each", "1.7 s", "-", *each(lambda t: together[t]["each_cpu_s"])],
        ["import tisim + tisim.init (lazy: without the loop's modules)", *ISSUE["import_init_s"],
         *each(lambda t: inproc[t]["import_s"] + inproc[t]["init_s"])],
        ["import + init + the first simulate, one process", "-", "-",
         *each(lambda t: inproc[t]["import_s"] + inproc[t]["init_s"] + inproc[t]["simulate"][0]["total_s"])],
        ["first simulate, the whole call", "-", "-", *each(lambda t: inproc[t]["simulate"][0]["total_s"])],
        ["first simulate: wall_s", "0.97-1.07 s", "-", *each(lambda t: inproc[t]["simulate"][0]["wall_s"])],
        ["first simulate: compile_s", "-", "-", *each(lambda t: inproc[t]["simulate"][0]["compile_s"])],
        ["first simulate: Taichi front end", "-", "-", *each(lambda t: inproc[t]["simulate"][0]["front_end_s"])],
        ["first simulate: Taichi back end", "-", "-", *each(lambda t: inproc[t]["simulate"][0]["back_end_s"])],
        ["second simulate: wall_s (the repeat)", "0.28 s", "-", *each(lambda t: inproc[t]["simulate"][1]["wall_s"])],
        ["first wall_s / the repeat's", *ISSUE["wall_over_repeat"],
         *each(lambda t: inproc[t]["simulate"][0]["wall_s"] / inproc[t]["simulate"][1]["wall_s"], "x")],
        ["first solve_kernel (N = 101)", "-", "-", *each(lambda t: inproc[t]["solve_kernel"]["first_s"])],
        ["  its Taichi front end", "-", "-", *each(lambda t: inproc[t]["solve_kernel"]["front_end_s"])],
        ["  its Taichi back end", "-", "-", *each(lambda t: inproc[t]["solve_kernel"]["back_end_s"])],
        ["  its first launch over the second", "-", "-",
         *each(lambda t: inproc[t]["solve_kernel"]["first_launch_rest_s"])],
        ["second solve_kernel", "-", "-", *each(lambda t: inproc[t]["solve_kernel"]["second_s"], "us")],
        ["solve_kernel, steady, one plant", *ISSUE["solve_kernel_us"],
         *each(lambda t: inproc[t]["solve_kernel"]["steady_s"], "us")],
        ["  of which the kernel (Taichi's profiler)", "-", "-",
         *each(lambda t: results["profiled"][t]["solve_kernel"]["kernel_only_s"], "us")],
        ["neural loop step (DeepONet accurate, B = 1)", "about 1 ms", "-",
         *each(lambda t: inproc[t]["neural"]["neural_step_s"], "us")],
        ["FD loop step (B = 1)", "-", "-", *each(lambda t: inproc[t]["neural"]["fd_step_s"], "us")],
        ["neural step / FD step", *ISSUE["neural_vs_fd"],
         *each(lambda t: inproc[t]["neural"]["neural_step_s"] / inproc[t]["neural"]["fd_step_s"], "x")],
        ["DeepONet on another grid (201 from 101, B = 8), a call", "-", "-",
         *each(lambda t: inproc[t]["neural"]["other_grid_call_s"], "us")],
    ]
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three repeats")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--before", help="a checkout to compare with, interleaved in the same run")
    parser.add_argument("--out", default="bench/results/startup.json")
    parser.add_argument("--worker", choices=["plain", "profiled"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.worker == "profiled")))
        return
    here = str(Path(__file__).resolve().parents[1])
    trees = {"after": here} if not args.before else {"before": args.before, "after": here}
    repeats = 3 if args.quick else args.repeats
    load_before = _load()
    with tempfile.TemporaryDirectory(prefix="tisim-startup-") as scratch:
        scratch = Path(scratch)
        for tree in trees.values():  # warm each tree's own cache for the warm-cache figures below
            _process(tree, _commands(str(scratch / "warm-up"))["simulate"], None)
            _process(tree, _commands(str(scratch / "warm-up"))["kernel"], None)
        imports = {label: {name: _process(tree, arguments, None, probe=True)["heavy"]
                           for name, arguments in (("help", ["--help"]), ("kernel", ["kernel", "seed"]),
                                                   ("simulate", ["simulate", "seed", "--out",
                                                                 str(scratch / f"probe-{label}")]))}
                   for label, tree in trees.items()}
        processes = _processes(trees, repeats, scratch)
        together = {label: _together(tree, 4, scratch, label) for label, tree in trees.items()}
        in_process = {label: _in_process(tree, False) for label, tree in trees.items()}
        profiled = {label: _in_process(tree, True) for label, tree in trees.items()}
    results = {"processes": processes, "together": together, "in_process": in_process, "profiled": profiled,
               "imports": imports}
    labels = list(trees)
    from tisim.experiments.timing import machine, write_json
    load_after = _load()
    print(f"Start-up (issue 28): {os.cpu_count()} CPUs, {_cpu()}; load average"
          f" {load_before} before, {load_after} after; process figures the median of {repeats}; "
          f"before: {args.before or 'not run'}")
    headers = ["what", "today (issue's figure)", "target", *labels]
    table = [headers, *_rows(results, labels)]
    widths = [max(len(row[i]) for row in table) for i in range(len(headers))]
    for index, row in enumerate(table):
        print("| " + " | ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)) + " |")
        if index == 0:
            print("|" + "|".join("-" * (width + 2) for width in widths) + "|")
    for label in labels:
        print(f"{label}: heavy modules imported (torch, rerun, gymnasium): " +
              "; ".join(f"{name} {sorted(found) or 'none'}" for name, found in imports[label].items()))
    path = write_json(args.out, {"benchmark": "startup", "machine": {**machine(), "cpu": _cpu()},
                                 "load_before": load_before,
                                 "load_after": load_after, "repeats": repeats, "trees": trees, **results})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
