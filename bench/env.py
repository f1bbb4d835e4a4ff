"""Env-steps per second of tisim's vector environment, beside a one-plant numpy FTCS environment.

    python bench/env.py [--quick] [--out bench/results/env.json] [--baseline OTHER.json]

The rows of issue 18's table, f64, the ``seed`` scenario's plant (dt = 1e-5): controller
``none`` (open loop, U = action) at frame_skip 1 (B = 4096) and 100 (B = 1024, N = 101 and
201), and ``adaptive_fd`` (the adaptive loop, kernel swept every plant step) at frame_skip 100
(B = 1024) against the closed loop's own plant-step rate over the same plants
(``ClosedLoop.run``, timed in the same run) divided by frame_skip.  An env-step is one plant
advanced one control period (frame_skip plant steps) with its observation, reward and flags.
The fixed baseline is what PDEControlGym offers: one numpy plant per ``gymnasium.Env``, the same
FTCS dynamics, reward and checks, no controller, timed in the same run at the same N and
frame_skip.  Best of three timings (these machines are shared and noisy); zero actions,
episodes long enough that no reset falls in a timing at frame_skip 1.

The script uses only the public API, so it runs on an older checkout too (``PYTHONPATH=<it>``);
``--baseline`` prints that run's figures beside this one's (both against their own numpy env).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium
import numpy as np

import tisim
from tisim.env import ReactionDiffusionVectorEnv, draw_lambda, episode_stream
from tisim.experiments.timing import machine, print_table, write_json
from tisim.loop.closed_loop import ClosedLoop
from tisim.loop.scenario import resolve

#: (controller, N, B, frame_skip, target env-steps/s; None: the loop's rate / frame_skip within 10%)
ROWS = [("none", 101, 4096, 1, 1e7), ("none", 101, 1024, 100, 2e5), ("none", 201, 1024, 100, 1e5),
        ("adaptive_fd", 101, 1024, 100, None)]


class NumpyFTCSEnv(gymnasium.Env):
    """One plant ``u_t = u_xx + lambda u``, FTCS in numpy, U = action held ``frame_skip`` steps (open loop)."""

    def __init__(self, lam: np.ndarray, *, dt: float, frame_skip: int, u0: float, control_cost: float = 0.1,
                 bound: float = 1e8, episode_steps: int = 500, action_bound: float = 50.0) -> None:
        nx = lam.shape[0]
        self.lam, self.dt, self.frame_skip, self.u0 = lam, dt, frame_skip, u0
        self.dx = 1.0 / (nx - 1)
        self.ratio, self.cost, self.bound, self.episode_steps = dt / self.dx**2, control_cost, bound, episode_steps
        self.action_space = gymnasium.spaces.Box(-action_bound, action_bound, (1,), np.float32)
        self.observation_space = gymnasium.spaces.Box(-bound, bound, (nx,), np.float32)
        self.u = np.full(nx, u0)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.u, self.elapsed = np.full(self.lam.shape[0], self.u0), 0
        return self.u.astype(np.float32), {}

    def step(self, action):
        action = float(np.clip(np.asarray(action, dtype=np.float64).reshape(()), self.action_space.low[0],
                               self.action_space.high[0]))
        u, lam = self.u, self.lam[1:-1] * self.dt
        for _ in range(self.frame_skip):
            u[1:-1] = u[1:-1] + self.ratio * (u[:-2] - 2.0 * u[1:-1] + u[2:]) + lam * u[1:-1]
            u[0], u[-1] = 0.0, action
        reward = -(self.dx * float(u @ u) + self.cost * action * action) * self.dt * self.frame_skip
        terminated = not (np.isfinite(u).all() and np.abs(u).max() <= self.bound)
        self.elapsed += 1
        return u.astype(np.float32), reward, terminated, self.elapsed >= self.episode_steps, {}


def _best_time(call, count: int, repeats: int = 3) -> float:
    """Seconds for ``count`` calls of ``call``, best of ``repeats``."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(count):
            call()
        best = min(best, time.perf_counter() - start)
    return best


def _numpy_rate(nx: int, frame_skip: int, quick: bool) -> float:
    config = resolve("seed", overrides={"grid": {"nx": nx}})
    env = NumpyFTCSEnv(draw_lambda(config, episode_stream(0, 0, 0)), dt=config["grid"]["dt"], frame_skip=frame_skip,
                       u0=20.0, episode_steps=10**9)
    env.reset(seed=0)
    action = np.zeros(1, dtype=np.float32)
    count = (500 if quick else 2000) if frame_skip == 1 else (20 if quick else 60)
    return count / _best_time(lambda: env.step(action), count)


def _env_rate(controller: str, nx: int, batch: int, frame_skip: int, quick: bool) -> float:
    overrides = {"grid": {"nx": nx, "t_end": 1.0 if frame_skip == 1 else 0.5}}
    env = ReactionDiffusionVectorEnv(batch, scenario="seed", frame_skip=frame_skip, controller=controller,
                                     overrides=overrides)
    env.reset(seed=0)
    actions = np.zeros((batch, 1), dtype=np.float32)
    env.step(actions)  # compile, warm up
    per_call = time.perf_counter()
    env.step(actions)
    per_call = time.perf_counter() - per_call
    count = int(max(3, min(2000 if frame_skip == 1 else 200, (0.15 if quick else 0.5) / max(per_call, 1e-6))))
    rate = batch * count / _best_time(lambda: env.step(actions), count)
    env.close()
    return rate


def _loop_rate(nx: int, batch: int, quick: bool) -> float:
    """Plant-steps/s of ``ClosedLoop.run`` (fd every step, the seed's scheme and sums) over the env's plants."""
    config = resolve("seed", overrides={"grid": {"nx": nx}}, plants=batch)
    lam = np.stack([draw_lambda(config, episode_stream(0, b, 0)) for b in range(batch)])
    loop = ClosedLoop(tisim.Grid(nx, dt=config["grid"]["dt"]), lam, scheme="seed", quadrature="seed",
                      log_every=10**6, field_plants=0)
    loop.run(20)
    steps = 50 if quick else 200
    return batch * steps / _best_time(lambda: loop.run(steps), 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="bench/results/env.json")
    parser.add_argument("--baseline", default=None, help="a JSON this script wrote for another checkout")
    args = parser.parse_args()
    runtime = tisim.init(arch="cpu", precision="f64")
    baseline = {}
    if args.baseline:
        for record in json.loads(open(args.baseline).read())["results"]:
            baseline[(record["controller"], record["nx"], record["batch"], record["frame_skip"])] = record
    records, rows = [], []
    for controller, nx, batch, frame_skip, target in ROWS:
        numpy_rate = _numpy_rate(nx, frame_skip, args.quick)
        rate = _env_rate(controller, nx, batch, frame_skip, args.quick)
        record = {"controller": controller, "nx": nx, "batch": batch, "frame_skip": frame_skip,
                  "env_steps_per_s": rate, "plant_steps_per_s": rate * frame_skip, "numpy_env_steps_per_s": numpy_rate,
                  "x_numpy_env": rate / numpy_rate, "target_env_steps_per_s": target}
        if target is None:
            loop = _loop_rate(nx, batch, args.quick)
            record["loop_plant_steps_per_s"] = loop
            record["target_env_steps_per_s"] = 0.9 * loop / frame_skip
            record["of_loop_rate"] = rate * frame_skip / loop
        records.append(record)
        before = baseline.get((controller, nx, batch, frame_skip))
        rows.append([controller, nx, batch, frame_skip, f"{rate:.3g}", f"{rate / numpy_rate:.0f}x",
                     "-" if before is None else f"{before['env_steps_per_s']:.3g}",
                     "-" if before is None else f"{before['x_numpy_env']:.0f}x",
                     f"{record['target_env_steps_per_s']:.3g}" + ("" if target else " (loop / fs x 0.9)"),
                     "yes" if rate >= record["target_env_steps_per_s"] else "no"])
    load = os.getloadavg()
    print(f"Env-steps/s, f64, Taichi {runtime.arch}; x numpy: against the one-plant numpy env at the same N and"
          f" frame_skip, same run; load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")
    print_table(["controller", "N", "B", "frame_skip", "env-steps/s", "x numpy env", "baseline env-steps/s",
                 "baseline x numpy", "target", "met"], rows)
    path = write_json(args.out, {"benchmark": "env", "machine": machine(), "arch": runtime.arch,
                                 "load_average": load, "results": records})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
