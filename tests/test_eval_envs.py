"""The evaluation environments: the environment a user builds with gym.make, stepped only where a
worker still owes episodes, with the returns the vector-environment evaluation gave."""

import dataclasses
import functools
import os
import subprocess
import sys

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import load_method
from unifloral_kit.data import flatten_obs, load_dataset
from unifloral_kit.eval_envs import Episodes, EvalEnvs

bc = load_method("bc")


@pytest.mark.parametrize("backend", ["sync", "async"])
@pytest.mark.parametrize(
    "env_id, kwargs", [("Hopper-v5", {}), ("InvertedPendulum-v5", {"max_episode_steps": 30})]
)
def test_a_fixed_action_sequence_gives_gym_makes_trajectory(env_id, kwargs, backend):
    """Observations, rewards, terminations and truncations step for step, across resets: the
    autoreset (unseeded, as gymnasium's) and the time limit are the environment's own. Twice: the
    second evaluation reuses the first one's subprocess."""
    for _ in range(2):
        check_trajectory(env_id, kwargs, backend)


def check_trajectory(env_id, kwargs, backend):
    spec = gym.make(env_id, **kwargs).spec
    theirs = gym.make(env_id, **kwargs)
    low, high = theirs.action_space.low, theirs.action_space.high
    ours = EvalEnvs(spec, 1, low, high, backend)
    actions = np.random.default_rng(0).uniform(-1, 1, (400, len(low))).astype(np.float32)
    obs, _ = ours.reset(seed=[7])
    expected, _ = theirs.reset(seed=7)
    np.testing.assert_array_equal(obs[0], np.asarray(expected, np.float32))
    ends = 0
    for action in actions:
        obs, reward, terminated, truncated, _ = ours.step(action[None])
        o, r, te, tr, _ = theirs.step(low + (action + 1) * (high - low) / 2)
        if te or tr:
            o, _ = theirs.reset()
            ends += 1
        np.testing.assert_array_equal(obs[0], np.asarray(o, np.float32))
        assert (reward[0], terminated[0], truncated[0]) == (r, te, tr)
    ours.close()
    assert ends >= 3  # several episodes, through resets (and the pendulum's time limit)


def vector_evaluate(act, policy, info, num_episodes, num_workers, seed):
    """The evaluation as it ran on gymnasium's vector environment, every worker stepped until the
    last one finished: (returns, the steps of the counted episodes, the steps taken)."""
    n = min(num_workers, num_episodes)
    quota = num_episodes // n + (np.arange(n) < num_episodes % n)
    fns = [functools.partial(gym.make, info.env_spec)] * n
    envs = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs = flatten_obs(envs.reset(seed=[seed + i for i in range(n)])[0])
    rng, returns, running, t = jax.random.PRNGKey(seed), [[] for _ in range(n)], np.zeros(n), 0
    lengths, length = [], np.zeros(n, int)
    while any(len(r) < q for r, q in zip(returns, quota)):
        if t % 1024 == 0:
            keys = np.asarray(jax.random.split(jax.random.fold_in(rng, t), 1024))
        obs = (obs - policy["obs_mean"]) / policy["obs_std"]
        action = np.clip(
            np.nan_to_num(np.asarray(act(policy["actor"], obs, keys[t % 1024]))), -1, 1
        )
        low, high = info.action_low, info.action_high
        obs, reward, terminated, truncated, _ = envs.step(low + (action + 1) * (high - low) / 2)
        obs = flatten_obs(obs)
        t, running, length = t + 1, running + reward, length + 1
        for i in np.flatnonzero(terminated | truncated):
            if len(returns[i]) < quota[i]:
                returns[i].append(running[i])
                lengths.append(length[i])
            running[i], length[i] = 0.0, 0
    envs.close()
    return np.concatenate([np.asarray(r, np.float64) for r in returns]), sum(lengths), t * n


class Counting:
    """A DatasetInfo whose environments are kept, to read their step count."""

    def __init__(self, info):
        self.info, self.made = info, []

    def __getattr__(self, name):
        return getattr(self.info, name)

    def make_envs(self, n):
        self.made.append(self.info.make_envs(n))
        return self.made[-1]

    def episodes(self, num_episodes, num_workers, seed):
        return Episodes(self.make_envs, num_episodes, num_workers, seed)


def linear_policy(stochastic: bool):
    gains = jnp.asarray([[0.3], [2.0], [0.2], [0.2]])

    def act(params, obs, key):
        action = jnp.tanh(obs @ params)
        if stochastic:
            action += 0.3 * jax.random.normal(key, action.shape)
        return action

    return jax.jit(act), {"actor": gains, "obs_mean": np.zeros(4), "obs_std": np.ones(4)}


@pytest.mark.parametrize("stochastic", [False, True])
def test_returns_are_the_vector_evaluations_and_no_step_is_thrown_away(stochastic, pendulum_random):
    """Same seed, same quotas: the returns are bit for bit those of the evaluation that stepped
    every worker until the slowest finished (a stochastic policy's too: every worker's action is
    still computed from the same keys), and only the counted episodes' steps are taken."""
    _, info = load_dataset(pendulum_random)
    act, policy = linear_policy(stochastic)
    theirs, counted, taken = vector_evaluate(act, policy, info, 23, 5, 11)
    counting = Counting(info)
    ours = bc.evaluate(act, policy, counting, 23, 5, 11)
    np.testing.assert_array_equal(ours, theirs)
    assert counting.made[0].steps == counted < taken


def test_bad_evaluation_counts_are_refused_before_training(pendulum_random, tmp_path):
    for field in ("eval_episodes", "eval_workers", "eval_final_episodes"):
        args = bc.Args(
            dataset=pendulum_random, num_updates=10, eval_interval=10, results_dir=str(tmp_path)
        )
        with pytest.raises(SystemExit, match="positive") as e:
            bc.main(dataclasses.replace(args, **{field: 0}))
        assert "\n" not in str(e.value)
    assert not list(tmp_path.iterdir())  # nothing trained, nothing written


@pytest.mark.parametrize("method", ["bc", "dt"])
def test_only_the_counted_episodes_steps_are_taken(method, pendulum_random):
    """InvertedPendulum-v5 pays 1 a step but 0 on the step that topples the pole, so an episode's
    length is its return, plus 1 unless it reached the 200-step limit: the steps taken are exactly
    the counted episodes', for the shared evaluation and DT's (13 episodes on 5 workers: quotas 3,
    3, 3, 2, 2, so some workers finish early)."""
    module = load_method(method)
    args = module.Args(dataset=pendulum_random, target_return=200.0) if method == "dt" else None
    args = args or module.Args(dataset=pendulum_random, hidden_dims=(16, 16))
    _, info = load_dataset(pendulum_random)
    state = module.create_state(args, 4, 1, jax.random.PRNGKey(0))
    policy = {"actor": state.actor.params, "obs_mean": np.zeros(4), "obs_std": np.ones(4)}
    counting = Counting(info)
    returns = module.evaluate(module.make_act(args, 1), policy, counting, 13, 5, 3)
    lengths = returns + (returns < 200)
    assert len(returns) == 13 and counting.made[0].steps == lengths.sum()


def test_actions_are_clipped_to_the_unit_box_and_non_finite_ones_become_zero():
    """Pendulum-v1 (torque bounds +-2) steps a NaN torque into NaN states: here a NaN action
    steps as 0 and an action of 5 as 1 (the bound), from copies reset alike."""
    spec = gym.spec("Pendulum-v1")
    envs = EvalEnvs(spec, 4, np.array([-2.0], np.float32), np.array([2.0], np.float32))
    envs.reset(seed=[7, 7, 7, 7])
    obs, *_ = envs.step(np.array([[5.0], [1.0], [np.nan], [0.0]]))
    envs.close()
    assert np.isfinite(obs).all()
    np.testing.assert_array_equal(obs[0], obs[1])
    np.testing.assert_array_equal(obs[2], obs[3])
    assert not np.array_equal(obs[0], obs[3])


def test_an_unclosed_async_evaluation_does_not_hang_the_exit():
    """An exception in an evaluation (or Ctrl-C) leaves its environment subprocesses unclosed: they
    are daemons, so the interpreter still exits at once (non-daemon workers keep it waiting on
    them forever)."""
    script = (
        "import gymnasium as gym, numpy as np\n"
        "from unifloral_kit.eval_envs import EvalEnvs\n"
        "envs = EvalEnvs(gym.spec('InvertedPendulum-v5'), 2, -np.ones(1), np.ones(1), 'async')\n"
        "envs.reset(seed=[0, 1])\n"
        "raise RuntimeError('an evaluation that fails midway')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 1 and "an evaluation that fails midway" in out.stderr


@pytest.mark.parametrize("past", [1.5, -1.5])
def test_an_action_past_the_box_is_charged_as_the_action_at_its_edge(past):
    """MuJoCo clamps Hopper's control, but Hopper charges its control cost on the action it is
    given: a sampled action past the box (a Gaussian's tail) must step, and be rewarded, as the
    action at the edge, from copies reset alike."""
    spec = gym.spec("Hopper-v5")
    envs = EvalEnvs(spec, 2, -np.ones(3, np.float32), np.ones(3, np.float32))
    envs.reset(seed=[7, 7])
    obs, reward, *_ = envs.step(np.array([[past] * 3, [np.sign(past)] * 3]))
    envs.close()
    np.testing.assert_array_equal(obs[0], obs[1])
    assert reward[0] == reward[1]
    unclipped = gym.make("Hopper-v5")  # not vacuous: unclipped, the control cost differs
    unclipped.reset(seed=7)
    assert unclipped.step(np.full(3, past))[1] != reward[1]


def test_a_split_key_does_not_depend_on_how_many_keys_are_split():
    """Partitionable threefry (JAX's default from 0.5, the floor pyproject.toml pins): key i of a
    split of n is the same for every n > i, so a block of step keys of another size gives the
    same keys for the steps it covers."""
    key = jax.random.PRNGKey(3)
    assert jax.config.jax_threefry_partitionable
    np.testing.assert_array_equal(jax.random.split(key, 1024), jax.random.split(key, 1025)[:1024])


def test_the_loader_sets_partitionable_threefry_whatever_the_environment_says():
    """JAX_THREEFRY_PARTITIONABLE=0 turns the mode off; a method file (through the loader it
    imports) turns it back on, so its evaluation's key blocks are the same for every size."""
    code = (
        "import jax, numpy as np; from unifloral_kit.methods import load_method; "
        "off = jax.config.jax_threefry_partitionable; load_method('bc'); "
        "k = jax.random.PRNGKey(3); "
        "same = np.array_equal(jax.random.split(k, 1024), jax.random.split(k, 1025)[:1024]); "
        "print(off, jax.config.jax_threefry_partitionable, same)"
    )
    env = {**os.environ, "JAX_THREEFRY_PARTITIONABLE": "0", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["False", "True", "True"], out.stderr[-2000:]


def test_every_evaluation_step_past_the_first_1024_gets_its_own_key(pendulum_random):
    """The shared `evaluate` splits 1024 keys at a time: step t gets key t % 1024 of the split of
    fold_in(PRNGKey(seed), t - t % 1024). Six episodes of a balancing policy at the 200-step limit
    on one worker take 1200 steps, into the second split."""
    from conftest import PENDULUM_GAINS

    _, info = load_dataset(pendulum_random)
    seen = []

    def act(params, obs, key):  # the linear controller, in the policy's [-1, 1] units
        seen.append(np.asarray(key))
        return np.clip((obs @ PENDULUM_GAINS)[:, None] / 3.0, -1, 1)

    policy = {"actor": None, "obs_mean": np.zeros(4), "obs_std": np.ones(4)}
    returns = load_method("bc").evaluate(act, policy, info, 6, 1, seed=3)
    np.testing.assert_array_equal(returns, np.full(6, 200.0))
    rng = jax.random.PRNGKey(3)
    splits = [np.asarray(jax.random.split(jax.random.fold_in(rng, t), 1024)) for t in (0, 1024)]
    np.testing.assert_array_equal(np.stack(seen), np.concatenate(splits)[:1200])


def test_make_env_keeps_the_time_limit_without_the_checker_wrappers():
    """What make_env promises: the dataset's environment with its time limit, and neither the
    passive environment checker (which warns on an environment that breaks its own spaces) nor
    the order-enforcing wrapper (which refuses a step before a reset)."""
    from unifloral_kit.eval_envs import make_env

    env, wrappers = make_env(gym.spec("InvertedPendulum-v5")), []
    while isinstance(env, gym.Wrapper):
        wrappers.append(type(env).__name__)
        env = env.env
    assert wrappers == ["TimeLimit"]


def test_stopping_a_server_waits_at_most_ten_seconds_for_it_to_exit():
    """Remote.stop tells a real server to close its environments, then waits for its process at
    most 10 s, so a server whose environment never closes cannot hold an exiting program longer
    (multiprocessing then ends it as a daemon); this one exits at once, with code 0."""
    from unifloral_kit.eval_envs import Remote

    remote = Remote(gym.spec("InvertedPendulum-v5"), 1)
    join, waits = remote.process.join, []
    remote.process.join = lambda timeout=None: (waits.append(timeout), join(timeout))
    remote.stop()
    assert waits == [10] and remote.process.exitcode == 0


def test_idle_environment_servers_are_closed_at_exit():
    """An async evaluation's servers go back to the idle pool when it closes; at the interpreter's
    exit every idle server is told to close its environments and is joined, so each has exited
    (exit code 0) before multiprocessing would terminate it as a daemon."""
    code = """
import atexit
import multiprocessing  # its own exit handler, registered first, runs last
import gymnasium as gym
servers = []
atexit.register(lambda: print("exit codes", [p.exitcode for p in servers]))
from unifloral_kit import eval_envs
spec = gym.spec("InvertedPendulum-v5")
space = gym.make(spec).action_space
envs = eval_envs.EvalEnvs(spec, 2, space.low, space.high, backend="async")
envs.reset([0, 1])
envs.step([[0.0], [0.0]])
envs.close()
servers += [g.process for groups in eval_envs.IDLE.values() for g in groups]
assert servers and all(p.is_alive() for p in servers)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    (line,) = [x for x in out.stdout.splitlines() if x.startswith("exit codes")]
    codes = eval(line.removeprefix("exit codes"))
    assert codes and all(c == 0 for c in codes), line
