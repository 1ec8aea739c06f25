"""The evaluation environments behind `info.make_envs(n)`: n copies of the dataset's environment,
stepped only where a worker still owes episodes.

Each copy is what `gym.make(env_spec)` builds, without the two wrappers that only check their
caller (the environment checker and order enforcement); its time limit stays, so resets,
terminations and truncations are the environment's own (tests/test_eval_envs.py steps both with
the same actions). An environment whose episode ends is reset at once, without a seed, as
gymnasium's same-step autoreset does, so a worker's episodes are those of a vector environment
seeded the same way. The copies are split into one group per core, stepped in parallel: by
threads of this process ("sync": MuJoCo releases the GIL while it steps), or by one subprocess per
group ("async", the runner's `--eval_backend`). The subprocesses outlive an evaluation and serve
the next one of the same environment and size (every evaluation resets every copy with its own
seeds), so that frequent short evaluations do not pay for starting them. The copies are
independent, so the grouping never changes a number.
"""

import atexit
import dataclasses
import multiprocessing
import os
import pickle
from concurrent.futures import ThreadPoolExecutor

import gymnasium as gym
import numpy as np


def make_env(env_spec):
    """The dataset's environment, its time limit kept, without the checker wrappers."""
    return gym.make(dataclasses.replace(env_spec, disable_env_checker=True, order_enforce=False))


def flat(obs) -> np.ndarray:
    """One observation as a float32 vector; dicts: keys in sorted order at every level (as
    data.flatten_obs)."""
    if isinstance(obs, dict):
        return np.concatenate([flat(obs[k]) for k in sorted(obs)])
    return np.asarray(obs, np.float32).reshape(-1)


class Group:
    """Environments stepped one after another in this process."""

    def __init__(self, env_spec, n: int):
        self.envs = [make_env(env_spec) for _ in range(n)]

    def reset(self, seeds):
        return [flat(env.reset(seed=int(s))[0]) for env, s in zip(self.envs, seeds)]

    def step(self, indices, actions):
        """(obs, reward, terminated, truncated) of each environment in `indices`; one that ends is
        reset, its next episode's first observation in place of the last one."""
        out = []
        for i, action in zip(indices, actions):
            obs, reward, terminated, truncated, _ = self.envs[i].step(action)
            if terminated or truncated:
                obs, _ = self.envs[i].reset()
            out.append((flat(obs), float(reward), bool(terminated), bool(truncated)))
        return out

    def close(self):
        for env in self.envs:
            env.close()


def serve(conn, env_spec, n: int):
    """A subprocess's loop: a Group of n environments, driven over the pipe."""
    group = Group(env_spec, n)
    while True:
        command, *payload = conn.recv()
        if command == "close":
            group.close()
            conn.close()
            return
        conn.send(getattr(group, command)(*payload))


IDLE: dict = {}  # (pickled env spec, size) -> subprocess groups free for the next evaluation
POOL: list = []  # the threads that step in-process groups, one per core, made on first use


def threads() -> ThreadPoolExecutor:
    if not POOL:
        POOL.append(ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="eval-envs"))
    return POOL[0]


class Remote:
    """A Group in a subprocess (started from a fork server, so it inherits no JAX threads)."""

    @classmethod
    def take(cls, env_spec, n: int):
        """An idle subprocess group of this environment and size, or a new one."""
        key = (pickle.dumps(env_spec), n)
        idle = IDLE.get(key, [])
        group = idle.pop() if idle else cls(env_spec, n)
        group.key = key
        return group

    def __init__(self, env_spec, n: int):
        context = multiprocessing.get_context("forkserver")
        self.conn, child = context.Pipe()
        self.process = context.Process(target=serve, args=(child, env_spec, n), daemon=True)
        self.process.start()
        child.close()

    def send(self, command, *payload):
        self.conn.send((command, *payload))

    def recv(self):
        return self.conn.recv()

    def close(self):
        """Back to the idle groups (the process keeps running)."""
        IDLE.setdefault(self.key, []).append(self)

    def stop(self):
        self.conn.send(("close",))
        self.process.join(timeout=10)


@atexit.register
def stop_idle():
    for groups in IDLE.values():
        for group in groups:
            group.stop()
    IDLE.clear()


class EvalEnvs:
    """n environments: flat float32 observations, actions in [-1, 1] (non-finite ones become 0,
    then clipped and rescaled to the action space's bounds). `step(action, active)` steps only the
    workers in `active`; the others keep their last observation and report reward 0."""

    def __init__(self, env_spec, n: int, low, high, backend: str = "sync"):
        self.low, self.high = low, high
        bounds = np.linspace(0, n, min(n, os.cpu_count() or 1) + 1).astype(int)
        self.slices = [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        if backend == "async":
            self.groups = [Remote.take(env_spec, len(s)) for s in self.slices]
        else:
            self.groups = [Group(env_spec, len(s)) for s in self.slices]
        self.obs = None
        self.steps = 0  # environment steps taken, every worker's

    def call(self, command, per_group):
        """Runs `command` on every group with its arguments, the groups in parallel."""
        if isinstance(self.groups[0], Group):
            calls = [getattr(g, command) for g in self.groups]
            if len(calls) == 1:
                return [calls[0](*per_group[0])]
            return list(threads().map(lambda call, args: call(*args), calls, per_group))
        for group, payload in zip(self.groups, per_group):
            group.send(command, *payload)
        return [group.recv() for group in self.groups]

    def reset(self, seed):
        seeds = np.asarray(seed)
        found = self.call("reset", [(seeds[s.start : s.stop],) for s in self.slices])
        self.obs = np.stack([o for group in found for o in group])
        return self.obs.copy(), {}

    def step(self, action, active=None):
        n = len(self.obs)
        active = np.arange(n) if active is None else np.asarray(active)
        action = np.clip(np.nan_to_num(np.asarray(action)), -1, 1)
        env_action = self.low + (action + 1) * (self.high - self.low) / 2
        payload = []
        for s in self.slices:
            mine = active[(active >= s.start) & (active < s.stop)]
            payload.append((mine - s.start, env_action[mine]))
        self.steps += len(active)
        reward, terminated, truncated = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
        for (local, _), s, results in zip(payload, self.slices, self.call("step", payload)):
            for i, (obs, r, term, trunc) in zip(local + s.start, results):
                self.obs[i], reward[i], terminated[i], truncated[i] = obs, r, term, trunc
        return self.obs.copy(), reward, terminated, truncated, {}

    def close(self):
        for group in self.groups:
            group.close()


class Episodes:
    """Exactly `num_episodes` episodes on min(num_workers, num_episodes) environments: worker i
    resets with seed + i and runs a fixed quota of episodes (the first num_episodes % n workers
    one more), so that short episodes are not over-represented, and only the workers that still
    owe episodes are stepped. `t` counts the steps taken, `obs` holds every worker's newest
    observation."""

    def __init__(self, make_envs, num_episodes: int, num_workers: int, seed: int):
        n = min(num_workers, num_episodes)
        self.quota = num_episodes // n + (np.arange(n) < num_episodes % n)
        self.envs = make_envs(n)
        self.obs, _ = self.envs.reset(seed=[seed + i for i in range(n)])
        self.returns = [[] for _ in range(n)]
        self.running = np.zeros(n)
        self.owed = np.arange(n)
        self.t = 0

    @property
    def done(self) -> bool:
        return not len(self.owed)

    def step(self, action):
        """Steps the workers that owe episodes with their rows of `action` (a row per worker);
        returns every worker's (observation, reward, whether its episode ended)."""
        obs, reward, terminated, truncated, _ = self.envs.step(action, self.owed)
        ended = terminated | truncated
        self.running += reward
        for i in np.flatnonzero(ended):
            self.returns[i].append(self.running[i])
            self.running[i] = 0.0
        self.owed = np.flatnonzero([len(r) < q for r, q in zip(self.returns, self.quota)])
        self.obs = obs
        self.t += 1
        return obs, reward, ended

    def close(self) -> np.ndarray:
        """The returns, worker after worker, each worker's in the order its episodes ended."""
        self.envs.close()
        return np.concatenate([np.asarray(r, np.float64) for r in self.returns])
