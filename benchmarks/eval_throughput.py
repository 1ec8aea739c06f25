"""Evaluation throughput on Hopper against the physics underneath it, side by side in one run.

    python benchmarks/eval_throughput.py                       # 20 and 100 workers, median of 3
    python benchmarks/eval_throughput.py --workers 20 --episodes 60 --rounds 5

The policy is the embedded Hopper dataset's medium behaviour policy (tanh of its mean: a
deterministic policy with episodes of very different lengths). Each round measures, interleaved:

- raw physics: `mujoco.mj_step` with the environment's frame skip, in this process (one core);
- `env.step`: gymnasium's Hopper-v5 as `gym.make` wraps it, stepped with the policy's actions;
- the vector evaluation: every worker stepped on gymnasium's SyncVectorEnv until the slowest
  finishes its quota (the evaluation before workers that owe no episode were left alone);
- `evaluate`: the shared block of every method file, with the sync and the async backend.

For the evaluations it prints useful steps/s (steps of the counted episodes per second) and total
steps/s. It ends with the share of a default-protocol run's wall time spent evaluating (400
evaluations of 10 episodes and 1,000 final episodes at the measured episode length, against 1M
updates at --updates_per_s).
"""

import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_eval_envs import Counting, vector_evaluate  # noqa: E402  (the vector evaluation)

from unifloral_kit.data import DatasetInfo  # noqa: E402
from unifloral_kit.datasets.build import load_weights  # noqa: E402
from unifloral_kit.methods import load_method  # noqa: E402


@dataclass
class Options:
    workers: tuple[int, ...] = (20, 100)  # evaluation workers
    episodes: int = 100  # episodes per evaluation
    rounds: int = 3  # interleaved rounds; the figures are medians
    physics_steps: int = 20_000  # steps of the raw-physics and env.step loops
    updates_per_s: float = 250.0  # training rate for the protocol share (TD3-BC on 2 cores: ~250)


def hopper_policy():
    sac, meta, params = load_weights(REPO / "unifloral_kit/datasets/weights/hopper-v5")
    act = jax.jit(lambda p, obs, key: jnp.tanh(sac.actor.apply(p, obs)[0]))
    policy = {"actor": params["medium"], "obs_mean": np.zeros(11), "obs_std": np.ones(11)}
    return act, policy


def hopper_info(backend: str) -> DatasetInfo:
    env = gym.make("Hopper-v5")
    low, high = env.action_space.low, env.action_space.high
    return DatasetInfo("hopper-v5", env.spec, low, high, None, None, np.zeros(1), backend)


def raw_physics(steps: int) -> float:
    env = gym.make("Hopper-v5").unwrapped
    env.reset(seed=0)
    model, data, skip = env.model, env.data, env.frame_skip
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3))
    start = time.perf_counter()
    for action in actions:
        data.ctrl[:] = action
        mujoco.mj_step(model, data, nstep=skip)
    return steps / (time.perf_counter() - start)


def wrapped_step(act, policy, steps: int) -> float:
    """gym.make's Hopper stepped with the policy's actions (the policy outside the timing)."""
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=0)
    actions = []
    for _ in range(steps):  # the actions of a real trajectory, computed first
        action = np.asarray(act(policy["actor"], obs[None].astype(np.float32), None))[0]
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main(opts: Options) -> None:
    act, policy = hopper_policy()
    bc = load_method("bc")
    rows = {}

    def add(name, value):
        rows.setdefault(name, []).append(value)

    for _ in range(opts.rounds):
        add("raw physics (mj_step x frame skip)", (raw_physics(opts.physics_steps), None))
        add("env.step (gym.make's wrappers)", (wrapped_step(act, policy, opts.physics_steps), None))
        for n in opts.workers:
            start = time.perf_counter()
            returns, useful, total = vector_evaluate(
                act, policy, hopper_info("sync"), opts.episodes, n, 0
            )
            seconds = time.perf_counter() - start
            add(f"vector evaluation, {n} workers", (useful / seconds, total / seconds))
            for backend in ("sync", "async"):
                info = Counting(hopper_info(backend))
                start = time.perf_counter()
                ours = bc.evaluate(act, policy, info, opts.episodes, n, 0)
                seconds = time.perf_counter() - start
                steps = info.made[0].steps
                assert steps == useful and np.array_equal(ours, returns)  # same episodes
                add(f"evaluate ({backend}), {n} workers", (steps / seconds, steps / seconds))
    raw = statistics.median(r[0] for r in rows["raw physics (mj_step x frame skip)"])
    print(
        f"\nHopper-v5, {opts.episodes} episodes of mean length {useful / opts.episodes:.0f} "
        f"(return {returns.mean():.0f}); medians of {opts.rounds} rounds\n"
    )
    print("| what | useful steps/s | total steps/s | useful / raw physics |")
    print("|---|---|---|---|")
    for name, values in rows.items():
        use = statistics.median(v[0] for v in values)
        total = "" if values[0][1] is None else f"{statistics.median(v[1] for v in values):,.0f}"
        print(f"| {name} | {use:,.0f} | {total} | {use / raw:.0%} |")
    length = useful / opts.episodes
    eval_steps = (400 * 10 + 1000) * length
    best = statistics.median(v[0] for v in rows[f"evaluate (sync), {opts.workers[0]} workers"])

    old = statistics.median(v[0] for v in rows[f"vector evaluation, {opts.workers[0]} workers"])
    train_s = 1_000_000 / opts.updates_per_s
    for name, rate in (("vector evaluation", old), ("evaluate", best)):
        share = eval_steps / rate / (eval_steps / rate + train_s)
        print(
            f"default protocol, {name}: {eval_steps:,.0f} steps at {rate:,.0f}/s = "
            f"{eval_steps / rate / 60:.0f} min against {train_s / 60:.0f} min of training: "
            f"{share:.0%} of the run"
        )


if __name__ == "__main__":
    main(tyro.cli(Options))
