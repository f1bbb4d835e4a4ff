"""Backstepping baselines and PPO in the same environment, on the same held-out seeds.

    python examples/rl_baselines.py [--model MODEL_DIR] [--ppo-steps 50000] [--episodes 16]
                                       [--out examples/results/rl_baselines]

The task: the seed's plant family (N = 101, lambda = 25 + 25 cos(g arccos x), g ~ U(8.5, 9.5),
u0 = 20, T = 0.5), one action every frame_skip = 100 plant steps (dt_control = 1e-3), reward
``-(||u||^2 + 0.1 U^2) dt_control``.  Rows: open loop (``none``, zero action), exact backstepping
(kernel of the true lambda), adaptive backstepping with the FD kernel (``adaptive_fd``) and with a
neural kernel (``adaptive_neural``: ``--model``, else a ``light`` DeepONet trained here for 10 epochs
on the ``seed`` recipe, a few minutes; its kernel refreshed once a control period, every 100 plant
steps, where the FD loop sweeps every step), PPO on the open loop (U = the policy's action) and PPO as a residual on
adaptive_fd (bounds +-200 and +-5), each trained for ``--ppo-steps`` env steps on the training streams (seed 0) and
evaluated deterministically.  Every row is evaluated on the same ``--episodes`` episodes (seed
1000: slot b's episode 0, lambda from ``default_rng([1000, b])``).  Regulated: not terminated and
final ||u|| <= 5% of ||u0||.  Writes ``table.md``, ``results.json`` and ``episodes.rrd`` (a Rerun
recording of three episodes per row: ||u||, U and the reward over time, u over (t, x)).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

import tisim
import tisim.env
from tisim.env import ReactionDiffusionVectorEnv, Sb3VecEnv
from tisim.experiments.timing import print_table

SCENARIO = {"plant": {"g_range": [8.5, 9.5]}}
COMMON = {"scenario": SCENARIO, "frame_skip": 100, "control_cost": 0.1}
EVAL_SEED, TRAIN_SEED, RECORDED = 1000, 0, 3


def quick_model(workdir: Path) -> Path:
    """A ``light`` DeepONet trained on the ``seed`` recipe (10 plants, 5000 pairs) for 10 epochs."""
    from tisim.data.generate import generate
    from tisim.neural.training import train

    data, model = workdir / "seed.zarr", workdir / "light"
    start = time.perf_counter()
    generate("seed", out=data)
    metrics = train(data, "light", model, epochs=10)
    print(f"trained a light operator in {time.perf_counter() - start:.0f} s: test rel. L2 {metrics['test']['mean']:.3g}")
    return model


def evaluate(name: str, key: str, env: ReactionDiffusionVectorEnv, policy) -> dict:
    """One episode per slot under EVAL_SEED; returns the row and the recorded slots' series."""
    obs, _ = env.reset(seed=EVAL_SEED)
    norm0 = np.sqrt(np.sum(env.state.u ** 2, axis=1) * env.dx)
    total = np.zeros(env.num_envs)
    done = np.zeros(env.num_envs, dtype=bool)
    terminated_any = np.zeros(env.num_envs, dtype=bool)
    series = {"u_l2": [], "U": [], "reward": [], "u": []}
    start = time.perf_counter()
    for _ in range(env.episode_steps):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        total += np.where(done, 0.0, reward)
        terminated_any |= terminated & ~done
        done |= terminated | truncated
        u = env.state.u[:RECORDED]
        series["u_l2"].append(np.sqrt(np.sum(u ** 2, axis=1) * env.dx))
        series["U"].append(u[:, -1].copy())
        series["reward"].append(reward[:RECORDED].copy())
        series["u"].append(u.astype(np.float32))
    wall = time.perf_counter() - start
    final = np.sqrt(np.sum(env.state.u ** 2, axis=1) * env.dx)
    regulated = ~terminated_any & (final <= 0.05 * norm0)
    row = {"controller": name, "key": key, "episodes": env.num_envs, "mean_return": float(total.mean()),
           "std_return": float(total.std()), "fraction_regulated": float(regulated.mean()),
           "fraction_diverged": float(terminated_any.mean()),
           "median_final_u_l2": float(np.median(np.where(terminated_any, np.inf, final))), "eval_wall_s": wall}
    return {"row": row, "series": {k: np.stack(v, axis=1) for k, v in series.items()}, "dt": env.dt_control}


def ppo_policy(controller: str, steps: int, action_bound: float):
    """PPO (SB3) trained ``steps`` env steps on 16 training plants; actions scaled from [-1, 1] to the bound.

    Training plants stop at max |u| > 1e3 (not 1e8): the terminal reward (clipped at the bound) then
    costs about as much as a whole good episode, so ending an episode early is no escape from the
    running cost; observations normalised (VecNormalize), rewards not (clipping them would hide it).
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    training = {**COMMON, "scenario": {**SCENARIO, "output": {"divergence_bound": 1e3}}}
    train_env = ReactionDiffusionVectorEnv(16, controller=controller, action_bounds=(-action_bound, action_bound),
                                           **training)
    venv = VecNormalize(Sb3VecEnv(train_env), norm_obs=True, norm_reward=False, clip_obs=10.0)
    venv.seed(TRAIN_SEED)
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=256, n_epochs=5, learning_rate=3e-4, seed=TRAIN_SEED,
                device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(steps)
    print(f"PPO on {controller}: {steps} env steps in {time.perf_counter() - start:.1f} s")
    venv.training = False

    def act(obs):
        action, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
        return np.clip(action, -1.0, 1.0) * action_bound

    return act


def record(path: Path, results: list[dict]) -> None:
    """Three episodes of every row: ||u||, U, reward over sim_time; u over (t, x) as a static tensor."""
    rec = rr.RecordingStream("tisim_rl_baselines")
    for result in results:
        name, series, dt = result["row"]["key"], result["series"], result["dt"]
        steps = series["u_l2"].shape[1]
        times = (np.arange(steps) + 1) * dt
        for slot in range(series["u_l2"].shape[0]):
            base = f"{name}/episode_{slot}"
            for key in ("u_l2", "U", "reward"):
                rec.send_columns(f"{base}/{key}", indexes=[rr.TimeColumn("sim_time", duration=times)],
                                 columns=rr.Scalars.columns(scalars=series[key][slot]))
            rec.log(f"{base}/u_spacetime", rr.Tensor(series["u"][slot], dim_names=["t", "x"]), static=True)
    rec.save(path)
    rec.flush()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a neural operator directory (default: train a tiny one here)")
    parser.add_argument("--ppo-steps", type=int, default=50000)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--out", default="examples/results/rl_baselines")
    args = parser.parse_args()
    tisim.init(arch="auto", precision="f64")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    zero = lambda obs: np.zeros((len(obs), 1))  # noqa: E731
    results = []
    for name, controller in (("open loop", "none"), ("exact backstepping", "exact"),
                             ("adaptive backstepping (fd)", "adaptive_fd")):
        env = ReactionDiffusionVectorEnv(args.episodes, controller=controller, **COMMON)
        results.append(evaluate(name, controller, env, zero))
    with tempfile.TemporaryDirectory() as workdir:
        model = Path(args.model) if args.model else quick_model(Path(workdir))
        neural = {**COMMON, "scenario": {**SCENARIO, "kernel": {"update_every": 100}}}
        env = ReactionDiffusionVectorEnv(args.episodes, controller="adaptive_neural", model=str(model), **neural)
        label = "adaptive backstepping (neural, kernel every 100 steps)"
        results.append(evaluate(label, "adaptive_neural", env, zero))
    for name, controller, bound in (("PPO, open loop", "none", 200.0),
                                    ("PPO residual on adaptive fd", "adaptive_fd", 5.0)):
        policy = ppo_policy(controller, args.ppo_steps, bound)
        env = ReactionDiffusionVectorEnv(args.episodes, controller=controller, action_bounds=(-bound, bound), **COMMON)
        results.append(evaluate(f"{name} ({args.ppo_steps} steps)", f"ppo_{controller}", env, policy))
    rows = [r["row"] for r in results]
    headers = ["controller", "mean return", "fraction regulated", "fraction diverged", "median final ||u||"]
    table = [[r["controller"], r["mean_return"], r["fraction_regulated"], r["fraction_diverged"],
              r["median_final_u_l2"]] for r in rows]
    print_table(headers, table)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row) + " |" for row in table]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps({"rows": rows, "eval_seed": EVAL_SEED, "train_seed": TRAIN_SEED,
                                                  "ppo_steps": args.ppo_steps, "common": COMMON}, indent=2))
    record(out / "episodes.rrd", results)
    print(f"wrote {out}/table.md, results.json, episodes.rrd")


if __name__ == "__main__":
    main()
