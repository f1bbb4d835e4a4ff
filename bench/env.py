"""Env-steps per second of tisim's vector environments, beside one-plant numpy environments (and PDEControlGym).

    python bench/env.py [--quick] [--out bench/results/env.json] [--baseline OTHER.json]
    PYTHONPATH=<a PDEControlGym checkout> python bench/env.py     # also times its TransportPDE1D

The rows of issue 18's table, f64, the ``seed`` scenario's plant (dt = 1e-5): controller
``none`` (open loop, U = action) at frame_skip 1 (B = 4096) and 100 (B = 1024, N = 101 and
201), ``exact`` (backstepping with the true lambda's kernel, for reference) at both, and
``adaptive_fd`` (the adaptive loop, kernel swept every plant step) at frame_skip 100 (B = 1024)
against the closed loop's own plant-step rate over the same plants (``ClosedLoop.run``, timed in the
same run) divided by frame_skip.  An env-step is one plant
advanced one control period (frame_skip plant steps) with its observation, reward and flags.
The fixed baseline is what PDEControlGym offers: one numpy plant per ``gymnasium.Env``, the same
FTCS dynamics, reward and checks, no controller, timed in the same run at the same N and
frame_skip.  Best of three timings (these machines are shared and noisy); zero actions,
episodes long enough that no reset falls in a timing at frame_skip 1.

The transport rows (``tisim/Transport-v0``, PDEControlGym's TransportPDE1D preset: N = 101, dt =
1e-4, TunedReward1D): controller ``none`` at its settings (frame_skip 1000, B = 1024; target 500x
PDEControlGym's own env, timed in the same process when ``pde_control_gym`` is importable), ``exact``
there (the backstepping baseline, for reference) and ``none`` at frame_skip 1 (B = 4096, target 3e6),
each beside :class:`NumpyTransportEnv` (one numpy plant, the same upwind step and reward) and
PDEControlGym's ``TransportPDE1D`` at the same frame_skip (its ``control_sample_rate``).

The script uses only the public API, so it runs on an older checkout too (``PYTHONPATH=<it>``; the
transport rows are left out where it has no ``TransportVectorEnv``); ``--baseline`` prints that
run's figures beside this one's (both against their own numpy env).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
import types

import gymnasium
import numpy as np

import tisim
from tisim.env import ReactionDiffusionVectorEnv, draw_lambda, episode_stream
from tisim.experiments.timing import machine, print_table, write_json
from tisim.loop.closed_loop import ClosedLoop
from tisim.loop.scenario import resolve

try:
    from tisim.env import TransportVectorEnv
except ImportError:  # an older checkout: no transport env
    TransportVectorEnv = None

#: (controller, N, B, frame_skip, target env-steps/s; None: the loop's rate / frame_skip within 10%; "-": none)
ROWS = [("none", 101, 4096, 1, 1e7), ("none", 101, 1024, 100, 2e5), ("none", 201, 1024, 100, 1e5),
        ("adaptive_fd", 101, 1024, 100, None), ("exact", 101, 4096, 1, "-"), ("exact", 101, 1024, 100, "-")]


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


class NumpyTransportEnv(gymnasium.Env):
    """One plant ``u_t = u_x + beta u(0, t)``, explicit Euler and upwind in numpy, U = action held
    ``frame_skip`` steps (open loop), PDEControlGym's TunedReward1D (tisim.env.rewards) and ||u|| >= bound ends."""

    def __init__(self, beta: np.ndarray, *, dt: float, frame_skip: int, u0: float, steps: int, bound: float = 1e10,
                 lag: int = 100, action_bound: float = 20.0) -> None:
        nx = beta.shape[0]
        self.beta, self.dt, self.frame_skip, self.u0, self.steps, self.bound, self.lag = \
            beta[:-1] * dt, dt, frame_skip, u0, steps, bound, lag
        self.ratio = dt * (nx - 1)
        self.action_space = gymnasium.spaces.Box(-action_bound, action_bound, (1,), np.float32)
        self.observation_space = gymnasium.spaces.Box(-bound, bound, (nx,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.u, self.n = np.full(self.beta.shape[0] + 1, self.u0), 0
        self.effort, self.lagged = abs(self.u0), {self.lag: float(np.linalg.norm(self.u))}
        return self.u.astype(np.float32), {}

    def step(self, action):
        action = float(np.clip(np.asarray(action, dtype=np.float64).reshape(()), self.action_space.low[0],
                               self.action_space.high[0]))
        u, beta, ratio = self.u, self.beta, self.ratio
        for _ in range(self.frame_skip):
            u[:-1] = u[:-1] + ratio * (u[1:] - u[:-1]) + beta * u[0]
            u[-1] = action
            self.n += 1
            if (self.n + self.lag) % self.frame_skip == 0:  # a norm the reward of a later step needs
                self.lagged[self.n + self.lag] = float(np.linalg.norm(u))
        self.effort += self.frame_skip * abs(action)
        norm = float(np.linalg.norm(u))
        terminated, truncated = not norm < self.bound, self.n >= self.steps
        if terminated:
            reward = -1e3 * (self.steps - self.n)
        elif truncated and norm < 20.0:
            reward = 3e2 - self.effort / 1000.0 - norm
        else:
            reward = self.lagged.pop(self.n, 0.0) - norm
        return u.astype(np.float32), reward, terminated, truncated and not terminated, {}


def load_pde_control_gym():
    """PDEControlGym's (TransportPDE1D, TunedReward1D) from a checkout on PYTHONPATH, or (None, why not).

    Its package ``__init__`` (gymnasium registrations) has a syntax error at some commits; then the
    modules are loaded under a bare package object instead (the environments do not need it)."""
    spec = importlib.util.find_spec("pde_control_gym")
    if spec is None:
        return None, "pde_control_gym is not importable (put a PDEControlGym checkout on PYTHONPATH)"
    try:
        from pde_control_gym.src import TransportPDE1D, TunedReward1D
        return (TransportPDE1D, TunedReward1D), None
    except SyntaxError:
        package = types.ModuleType("pde_control_gym")
        package.__path__ = list(spec.submodule_search_locations)
        sys.modules["pde_control_gym"] = package
    except Exception as error:  # noqa: BLE001 (a missing dependency of theirs: say which)
        return None, f"pde_control_gym at {spec.submodule_search_locations[0]} does not import ({error!r})"
    try:
        from pde_control_gym.src import TransportPDE1D, TunedReward1D
    except Exception as error:  # noqa: BLE001
        return None, f"pde_control_gym at {spec.submodule_search_locations[0]} does not import ({error!r})"
    return (TransportPDE1D, TunedReward1D), None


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
    return _vector_rate(env, batch, frame_skip, quick)


def _vector_rate(env, batch: int, frame_skip: int, quick: bool) -> float:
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


#: (controller, B, frame_skip, target env-steps/s; "gym": 500x PDEControlGym's TransportPDE1D, same run)
TRANSPORT_ROWS = [("none", 1024, 1000, "gym"), ("exact", 1024, 1000, None), ("none", 4096, 1, 3e6)]


def _count(frame_skip: int, quick: bool) -> int:
    return (500 if quick else 2000) if frame_skip == 1 else (5 if quick else 20)


def _transport_numpy_rate(frame_skip: int, quick: bool) -> float:
    from tisim.env.transport import GYM_SCENARIO

    config = resolve(GYM_SCENARIO)
    env = NumpyTransportEnv(draw_lambda(config, episode_stream(0, 0, 0)), dt=config["grid"]["dt"], frame_skip=frame_skip,
                            u0=5.0, steps=50000)
    env.reset(seed=0)
    action = np.zeros(1, dtype=np.float32)

    def call():
        if any(env.step(action)[2:4]):
            env.reset()

    return _count(frame_skip, quick) / _best_time(call, _count(frame_skip, quick))


def _gym_rate(classes, frame_skip: int, quick: bool) -> float:
    """Env-steps/s of PDEControlGym's TransportPDE1D as its examples/transportPDE set it up (zero actions)."""
    transport, tuned = classes
    rng = np.random.default_rng(0)
    beta = (5 * np.cos(7.35 * np.arccos(np.linspace(0, 1, 100)))).astype(np.float32)
    env = transport(T=5.0, dt=1e-4, X=1.0, dx=1e-2, reward_class=tuned(50000, -1e3, 3e2), normalize=False,
                    sensing_loc="full", control_type="Dirchilet", sensing_type=None, sensing_noise_func=lambda s: s,
                    limit_pde_state_size=True, max_state_value=1e10, max_control_value=20,
                    reset_init_condition_func=lambda nx: np.ones(nx) * rng.uniform(1, 10),
                    reset_recirculation_func=lambda nx: beta, control_sample_rate=frame_skip * 1e-4)
    env.reset(seed=0)

    def call():
        if any(env.step(0.0)[2:4]):
            env.reset()

    return _count(frame_skip, quick) / _best_time(call, _count(frame_skip, quick))


def _transport_table(quick: bool) -> list[dict]:
    """The transport rows: tisim/Transport-v0 beside the numpy env and (when importable) PDEControlGym."""
    classes, why = load_pde_control_gym()
    if classes is None:
        print(f"PDEControlGym: skipped, {why}")
    gym_rates = {fs: _gym_rate(classes, fs, quick) for fs in {row[2] for row in TRANSPORT_ROWS}} if classes else {}
    records, rows = [], []
    for controller, batch, frame_skip, target in TRANSPORT_ROWS:
        numpy_rate = _transport_numpy_rate(frame_skip, quick)
        rate = _vector_rate(TransportVectorEnv(batch, frame_skip=frame_skip, controller=controller), batch, frame_skip,
                            quick)
        gym = gym_rates.get(frame_skip)
        if target == "gym":
            target = None if gym is None else 500.0 * gym
        records.append({"controller": controller, "nx": 101, "batch": batch, "frame_skip": frame_skip,
                        "env_steps_per_s": rate, "numpy_env_steps_per_s": numpy_rate, "x_numpy_env": rate / numpy_rate,
                        "pde_control_gym_env_steps_per_s": gym, "x_pde_control_gym": None if gym is None else rate / gym,
                        "target_env_steps_per_s": target})
        rows.append([controller, batch, frame_skip, f"{rate:.3g}", f"{numpy_rate:.3g}", f"{rate / numpy_rate:.0f}x",
                     "-" if gym is None else f"{gym:.3g}", "-" if gym is None else f"{rate / gym:.0f}x",
                     "-" if target is None else f"{target:.3g}",
                     "-" if target is None else "yes" if rate >= target else "no"])
    print("tisim/Transport-v0 (TransportPDE1D preset, N = 101, dt = 1e-4, TunedReward1D), env-steps/s, same run:")
    print_table(["controller", "B", "frame_skip", "env-steps/s", "numpy env", "x numpy", "PDEControlGym",
                 "x PDEControlGym", "target", "met"], rows)
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", choices=("all", "reaction_diffusion", "transport"), default="all")
    parser.add_argument("--precision", choices=("f64", "f32"), default="f64",
                        help="tisim's precision (PDEControlGym's state is float32; the numpy envs are float64)")
    parser.add_argument("--out", default="bench/results/env.json")
    parser.add_argument("--baseline", default=None, help="a JSON this script wrote for another checkout")
    args = parser.parse_args()
    runtime = tisim.init(arch="cpu", precision=args.precision)
    baseline = {}
    if args.baseline:
        for record in json.loads(open(args.baseline).read())["results"]:
            baseline[(record["controller"], record["nx"], record["batch"], record["frame_skip"])] = record
    records, rows = [], []
    for controller, nx, batch, frame_skip, target in ROWS if args.only != "transport" else ():
        numpy_rate = _numpy_rate(nx, frame_skip, args.quick)
        rate = _env_rate(controller, nx, batch, frame_skip, args.quick)
        record = {"controller": controller, "nx": nx, "batch": batch, "frame_skip": frame_skip,
                  "env_steps_per_s": rate, "plant_steps_per_s": rate * frame_skip, "numpy_env_steps_per_s": numpy_rate,
                  "x_numpy_env": rate / numpy_rate, "target_env_steps_per_s": None if target == "-" else target}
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
                     "-" if target == "-" else f"{record['target_env_steps_per_s']:.3g}" + (
                         "" if target else " (loop / fs x 0.9)"),
                     "-" if target == "-" else "yes" if rate >= record["target_env_steps_per_s"] else "no"])
    load = os.getloadavg()
    print(f"Env-steps/s, {runtime.precision}, Taichi {runtime.arch}; x numpy: against the one-plant numpy env at the same N and"
          f" frame_skip, same run; load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")
    if rows:
        print_table(["controller", "N", "B", "frame_skip", "env-steps/s", "x numpy env", "baseline env-steps/s",
                     "baseline x numpy", "target", "met"], rows)
    transport = []
    if args.only != "reaction_diffusion":
        if TransportVectorEnv is None:
            print("transport rows: skipped, this checkout has no tisim.env.TransportVectorEnv")
        else:
            transport = _transport_table(args.quick)
    path = write_json(args.out, {"benchmark": "env", "machine": machine(), "arch": runtime.arch,
                                 "precision": runtime.precision,
                                 "load_average": os.getloadavg(), "results": records, "transport_results": transport})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
