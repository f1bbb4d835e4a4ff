"""Env-steps per second of tisim's vector environment, beside a one-plant numpy FTCS environment.

    python bench/env.py [--quick] [--out bench/results/env.json]

N = 101, f64, the ``seed`` scenario's plant (dt = 1e-5), B = 1, 64 and 1024 plants, frame_skip
1 and 100, controller ``none`` (open loop, U = action) and ``adaptive_fd`` (the adaptive
backstepping loop, kernel swept every plant step).  An env-step is one plant advanced one
control period (frame_skip plant steps) with its observation, reward and flags.  The baseline
is what PDEControlGym offers: one numpy plant per ``gymnasium.Env``, the same FTCS dynamics,
reward and checks, no controller, timed in the same run.  Best of three timings (these machines
are shared and noisy); zero actions, the episodes long enough that no reset falls in a timing
at frame_skip 1.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np

import tisim
from tisim.env import ReactionDiffusionVectorEnv, draw_lambda, episode_stream
from tisim.experiments.timing import machine, print_table, write_json
from tisim.loop.scenario import resolve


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


def _best_rate(step, count: int, batch: int, repeats: int = 3) -> float:
    """Env-steps per second: ``count`` calls of ``step`` of ``batch`` plants each, best of ``repeats``."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(count):
            step()
        best = min(best, time.perf_counter() - start)
    return batch * count / best


def _calls(batch: int, frame_skip: int, controller: str, quick: bool) -> int:
    """Calls per timing: about 0.2-0.5 s of work each (measured per-plant-step costs)."""
    per_call = batch * frame_skip * (1e-6 if controller == "none" else 6e-6) / 2 + 60e-6
    return int(max(2, min(2000, (0.1 if quick else 0.3) / per_call)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="bench/results/env.json")
    args = parser.parse_args()
    runtime = tisim.init(arch="cpu", precision="f64")
    config = resolve("seed")
    lam = draw_lambda(config, episode_stream(0, 0, 0))
    rows, records, numpy_rates = [], [], {}
    for frame_skip in (1, 100):
        env = NumpyFTCSEnv(lam, dt=config["grid"]["dt"], frame_skip=frame_skip, u0=20.0,
                           episode_steps=50000 // frame_skip)
        env.reset(seed=0)
        action = np.zeros(1, dtype=np.float32)
        rate = _best_rate(lambda env=env, action=action: env.step(action), 2000 if frame_skip == 1 else 100, 1)
        numpy_rates[frame_skip] = rate
        records.append({"env": "numpy_ftcs", "controller": "none", "batch": 1, "frame_skip": frame_skip,
                        "env_steps_per_s": rate})
        rows.append(["numpy FTCS (1 plant)", "none", 1, frame_skip, rate, rate * frame_skip, 1.0])
    for controller in ("none", "adaptive_fd"):
        for frame_skip in (1, 100):
            for batch in (1, 64, 1024):
                env = ReactionDiffusionVectorEnv(batch, scenario="seed", frame_skip=frame_skip, controller=controller)
                env.reset(seed=0)
                actions = np.zeros((batch, 1), dtype=np.float32)
                env.step(actions)  # compile, warm up
                rate = _best_rate(lambda env=env, actions=actions: env.step(actions),
                                  _calls(batch, frame_skip, controller, args.quick), batch)
                ratio = rate / numpy_rates[frame_skip]
                records.append({"env": "tisim", "controller": controller, "batch": batch, "frame_skip": frame_skip,
                                "env_steps_per_s": rate, "plant_steps_per_s": rate * frame_skip,
                                "x_numpy_env": ratio})
                rows.append(["tisim VectorEnv", controller, batch, frame_skip, rate, rate * frame_skip,
                             ratio if controller == "none" else None])
                env.close()
    print(f"Env-steps/s, N = 101, f64, Taichi {runtime.arch} (x numpy: against the numpy env at the same frame_skip)")
    print_table(["env", "controller", "B", "frame_skip", "env-steps/s", "plant-steps/s", "x numpy env"], rows)
    target = next(r for r in records if r["env"] == "tisim" and r["controller"] == "none" and r["batch"] == 1024
                  and r["frame_skip"] == 1)
    print(f"target (none, frame_skip 1, B = 1024): {target['env_steps_per_s']:.3g} env-steps/s (>= 1e6 wanted), "
          f"{target['x_numpy_env']:.0f}x the numpy env (>= 100x wanted)")
    path = write_json(args.out, {"benchmark": "env", "machine": machine(), "arch": runtime.arch, "results": records})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
