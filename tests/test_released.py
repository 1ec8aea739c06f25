"""The released code's forms, each one flag away: the rollout buffer, the world model's training
(activation, raw units, no early stopping, one minibatch order) and MOReL's statistic. Each test
fails if the released form is computed differently (`pytest -k released` finds them, beside the
CQL and COMBO estimators' in test_terms.py)."""

import dataclasses
import json
from types import SimpleNamespace

import gymnasium as gym

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import load_method
from helpers import unifloral_config_args
from flax.training.train_state import TrainState
from test_model_based import SMALL_MODEL, linear_system, model_state

from unifloral_kit import checkpoints
from unifloral_kit import data as kit_data
from unifloral_kit import run as runner
from unifloral_kit.data import Transitions
from unifloral_kit.records import load_record

dyn = load_method("dynamics")


def buffer_args(kind: str):
    return SimpleNamespace(
        model_retain_epochs=5, rollout_batch_size=4, rollout_length=2, rollout_buffer=kind
    )


def rollout_batch(value: float, stored):
    """A (steps 2, batch 4) rollout whose every field holds `value` (obs 3, action 2 columns)."""
    shapes = ((3,), (2,), (), (3,), (), (2,), ())
    return Transitions(*(jnp.full((2, 4, *s), value) for s in shapes)), jnp.asarray(stored)


def test_released_buffer_rewrites_only_its_last_rows_and_samples_every_row():
    """The released buffer: 5 slots x 8 rows of zeros; each write replaces only the last 8 rows
    (`concat(old[:-n], new[:n])`), so 32 of 40 rows stay the zero transition; sampling is uniform
    over all 40. With 7 of 8 rows stored, 33 rows are zeros: a batch is 33/40 zero transitions,
    and at MOPO's real ratio 0.05 of 256 rows, 244/256 x 33/40 of a batch."""
    buffer = dyn.RolloutBuffer.create(buffer_args("released"), 3, 2)
    all_stored = np.ones((2, 4), bool)
    for k, value in enumerate((1.0, 2.0, 3.0)):
        buffer = buffer.write(k, *rollout_batch(value, all_stored))
    np.testing.assert_array_equal(buffer.data.obs[:4], 0.0)  # never written
    np.testing.assert_array_equal(buffer.data.obs[4], 3.0)  # the newest batch only
    partly = all_stored.copy()
    partly[1, 3] = False  # a rollout that ended: 7 rows stored, the 8th a zero row
    buffer = buffer.write(3, *rollout_batch(4.0, partly))
    np.testing.assert_array_equal(buffer.data.obs[4, :7], 4.0)
    np.testing.assert_array_equal(buffer.data.obs[4, 7], 0.0)
    np.testing.assert_array_equal(buffer.sizes, 8)  # every row is sampled, zeros too
    batch = buffer.sample(40_000, jax.random.PRNGKey(0))
    zero_rows = np.asarray(
        jnp.stack([jnp.abs(x.reshape(len(x), -1)).sum(1) for x in batch]).sum(0) == 0
    )
    share = 33 / 40
    assert abs(zero_rows.mean() - share) < 4 * np.sqrt(share * (1 - share) / 40_000)
    fifo = dyn.RolloutBuffer.create(buffer_args("fifo"), 3, 2)
    for k, value in enumerate((1.0, 2.0, 3.0)):
        fifo = fifo.write(k, *rollout_batch(value, all_stored))
    np.testing.assert_array_equal(fifo.data.obs[:, 0, 0], [1.0, 2.0, 3.0, 0.0, 0.0])
    drawn = np.unique(np.asarray(fifo.sample(1000, jax.random.PRNGKey(1)).obs))
    np.testing.assert_array_equal(drawn, [1.0, 2.0, 3.0])  # stored rows only


@pytest.mark.parametrize("name", ["mopo", "morel", "combo", "unifloral"])
def test_released_rollout_buffer_is_one_flag_on_every_model_based_file(
    name, pendulum_model, pendulum_random
):
    """--rollout_buffer released reaches the buffer a rollout writes: after one rollout, only the
    last slot holds transitions, and every row of the buffer is sampled."""
    module, args, data, state = released_state(
        name, pendulum_model, pendulum_random, rollout_buffer="released"
    )
    state, _ = jax.jit(lambda s, k: module.rollout(args, s, data, k))(state, jax.random.PRNGKey(3))
    obs = np.asarray(state.buffer.data.obs)
    assert not obs[:-1].any() and obs[-1].any()
    rows = args.rollout_batch_size * args.rollout_length
    np.testing.assert_array_equal(state.buffer.sizes, rows)


def released_state(name, pendulum_model, pendulum_random, **settings):
    """(module, args, data, state) of a model-based file on the pendulum world model."""
    module = load_method(name)
    if name == "unifloral":
        args = module.Args(
            dataset=pendulum_random,
            dynamics=str(pendulum_model[1]),
            model_based=True,
            normalize_obs=False,
            **{"rollout_batch_size": 100, **settings},
        )
        data = jax.device_put(module.load_dataset(pendulum_random)[0])
        return module, args, data, module.create_state(args, 4, 1, jax.random.PRNGKey(0))
    # MOReL's real ratio 0.01 would leave no real row in the tests' batch of 64
    settings = dict(real_ratio=0.05, **settings)
    return module, *model_state(module, pendulum_model, pendulum_random, **settings)


@pytest.mark.parametrize("name", ["mopo", "morel", "combo", "unifloral"])
def test_released_rollout_steps_on_past_terminal_states_and_stores_every_step(
    name, pendulum_model, pendulum_random
):
    """--rollout_past_terminal True --rollout_buffer released, the released rollout: all batch x
    length steps are stored, in step order, each starting where the one before ended and one
    timestep later, past the predicted terminal states (and MOReL's halts) that end a rollout by
    default."""
    settings = dict(rollout_buffer="released", rollout_past_terminal=True, rollout_length=10)
    module, args, data, state = released_state(name, pendulum_model, pendulum_random, **settings)
    after, nonfinite = jax.jit(lambda s, k: module.rollout(args, s, data, k))(
        state, jax.random.PRNGKey(3)
    )
    shape = (args.rollout_length, args.rollout_batch_size)
    rows = jax.tree.map(
        lambda x: np.asarray(x[-1]).reshape(*shape, *x.shape[2:]), after.buffer.data
    )
    assert int(nonfinite) == 0 and rows.obs.any(-1).all()  # every row a stored step
    np.testing.assert_array_equal(rows.obs[1:], rows.next_obs[:-1])
    # a model row's timestep: its start's in the dataset, then one more each step
    np.testing.assert_array_equal(rows.timestep[1:], rows.timestep[:-1] + 1)
    assert np.isin(rows.timestep[0], np.asarray(data.timestep)).all()
    assert rows.done[:-1].any()  # steps stored after a predicted terminal state
    if name == "morel":  # halted steps too, with the halt reward
        halted = rows.reward == float(state.model.min_reward + args.term_penalty_offset)
        assert halted[:-1].any()


@pytest.mark.parametrize("name", ["mopo", "morel", "combo", "unifloral"])
def test_released_rollout_stores_non_finite_steps_and_counts_them(
    name, pendulum_model, pendulum_random
):
    """--rollout_nonfinite store (the released rollout stores whatever the model predicts), in every
    file that carries the flag: a model whose predictions overflow stores every step, each counted;
    by default they are dropped (test_model_based.py)."""
    settings = dict(rollout_nonfinite="store", rollout_past_terminal=True, rollout_length=3)
    module, args, data, state = released_state(name, pendulum_model, pendulum_random, **settings)
    # every predicted change and reward infinite (or NaN where the network's output is 0)
    broken = state._replace(model=state.model.replace(out_std=state.model.out_std * np.inf))
    after, nonfinite = jax.jit(lambda s, k: module.rollout(args, s, data, k))(
        broken, jax.random.PRNGKey(6)
    )
    rows = args.rollout_batch_size * args.rollout_length
    assert int(after.buffer.sizes[0]) == int(nonfinite) == rows
    stored = jax.tree.map(lambda x: np.asarray(x[0]), after.buffer.data)
    assert not (np.isfinite(stored.next_obs).all(-1) & np.isfinite(stored.reward)).any()


def test_released_unifloral_rollout_actions_are_the_unclipped_sample(
    pendulum_model, pendulum_random
):
    """Unifloral --rollout_clip False (the released file): the action a rollout steps the world
    model with and stores is the raw Normal(tanh mu, sigma) sample, outside [-1, 1] where it falls
    there (IQL's config: sigma 1 at first); by default, the environment's box."""
    uni = load_method("unifloral")
    data = jax.device_put(uni.load_dataset(pendulum_random)[0])
    largest = {}
    for clip in (True, False):
        args = unifloral_config_args(
            "iql",
            dataset=pendulum_random,
            dynamics=str(pendulum_model[1]),
            model_based=True,
            normalize_obs=False,
            rollout_batch_size=100,
            rollout_clip=clip,
        )
        state = uni.create_state(args, 4, 1, jax.random.PRNGKey(0))
        after, _ = jax.jit(lambda s, k: uni.rollout(args, s, data, k))(state, jax.random.PRNGKey(1))
        size = int(after.buffer.sizes[0])
        largest[clip] = np.abs(np.asarray(after.buffer.data.action[0, :size])).max()
        assert size > 0
    assert largest[True] <= 1.0 < largest[False]


def train_small(**overrides):
    args = dyn.Args(num_epochs=3, **{**SMALL_MODEL, "num_layers": 2, **overrides})
    return args, dyn.train(args, linear_system(600))


def test_released_world_model_trains_in_raw_units_and_keeps_the_last_epoch():
    """The defaults (the released file's): no normalisation (the stored statistics are 0 and 1, so
    the members read raw inputs and predict raw targets, the log-variance bounds in raw units),
    every one of num_epochs, the last epoch's weights and the elites by its holdout error."""
    args, (params, norm, errors, elites, epochs) = train_small()
    assert epochs == args.num_epochs == 3
    for k in ("in_mean", "out_mean"):
        np.testing.assert_array_equal(norm[k], 0.0)
    for k in ("in_std", "out_std"):
        np.testing.assert_array_equal(norm[k], 1.0)
    data = linear_system(600)
    x = np.concatenate([data.obs, data.action], 1)
    member = dyn.Member(4, 2, 64, "relu")
    stats = [jnp.zeros(())] * 4
    norm_arrays = (jnp.asarray(norm[k]) for k in norm)
    model = dyn.WorldModel(params, *norm_arrays, *stats, member, "", False)
    mean, std = model.predict(data.obs, data.action)
    raw_mean, raw_logvar = jax.vmap(member.apply, in_axes=(0, None))(params, x)
    np.testing.assert_allclose(mean, raw_mean, rtol=1e-6)
    np.testing.assert_allclose(std, np.exp(0.5 * raw_logvar), rtol=1e-6)
    holdout = np.random.default_rng(args.seed).permutation(600)[:120]
    y = np.concatenate([data.next_obs - data.obs, data.reward[:, None]], 1)
    error = dyn.make_holdout_error(member, x[holdout], y[holdout])(params)
    np.testing.assert_allclose(errors, error, rtol=1e-5)  # the last epoch's, not a best snapshot
    np.testing.assert_array_equal(elites, np.sort(np.argsort(errors)[: args.num_elites]))
    _, (_, standardised, *_) = train_small(standardise=True)  # MBPO's: the training split's
    train_rows = np.setdiff1d(np.arange(600), holdout)
    np.testing.assert_allclose(standardised["in_std"], x[train_rows].std(0) + 1e-6, rtol=1e-5)


def test_released_minibatch_order_is_one_for_every_member():
    """--member_order shared (released): members that start equal see the same minibatches, so
    they stay equal; with own orders they drift apart."""
    args = dyn.Args(**{**SMALL_MODEL, "num_layers": 1, "layer_size": 8, "batch_size": 16})
    data = linear_system(200)
    x = jnp.asarray(np.concatenate([data.obs, data.action], 1))
    y = jnp.asarray(np.concatenate([data.next_obs - data.obs, data.reward[:, None]], 1))
    member = dyn.Member(4, 1, 8, "relu")
    one = member.init(jax.random.PRNGKey(0), jnp.zeros((1, 5)))
    same = jax.tree.map(lambda p: jnp.stack([p] * args.num_members), one)
    for order, equal in (("shared", True), ("own", False)):
        args.member_order = order
        state = TrainState.create(apply_fn=None, params=same, tx=optax.adam(1e-2))
        state, _ = dyn.make_epoch(args, member, 200)(state, x, y, jax.random.PRNGKey(1))
        kernel = state.params["params"]["Dense_0"]["kernel"]
        assert bool(jnp.allclose(kernel, kernel[:1], atol=1e-6)) is equal, order


@pytest.mark.parametrize("seed", range(4))
def test_largest_distance_is_the_brute_force_maximum(seed):
    r = np.random.default_rng(seed)
    points = np.concatenate([r.normal(size=(300, 4)), 5 + r.normal(size=(7, 4)) * seed])
    brute = np.linalg.norm(points[:, None] - points[None], axis=-1).max()
    assert dyn.largest_distance(points, chunk=64) == pytest.approx(brute, rel=1e-9)


def test_largest_distance_finds_a_diameter_that_misses_the_row_farthest_from_the_centroid():
    """Twenty rows at the origin pull the centroid near it: (0, 3) is farthest from the centroid,
    yet the diameter is (-2.6, 0) to (2.6, 0), so the first lower bound (3.97) is not the answer."""
    points = np.array([[0.0, 0.0]] * 20 + [[0.0, 3.0], [-2.6, 0.0], [2.6, 0.0]])
    assert dyn.largest_distance(points) == pytest.approx(5.2, rel=1e-12)


def test_released_threshold_statistic_compares_every_elite_on_every_released_row(
    pendulum_model, pendulum_random
):
    """MOReL --threshold_stat released: the released file's statistic, the largest distance between
    elite i's predicted (delta obs, reward) on one row and elite j's on another (i = j and the
    reward included) over the released rows (floor(N / 500) x 500 drawn with the world model's
    seed), stored in the checkpoint; it is at least the same-input maximum, which by default
    (--disagreement_reward True, the released form) counts the reward too."""
    morel = load_method("morel")
    _, data, state = model_state(morel, pendulum_model, pendulum_random, real_ratio=0.05)
    rows = dyn.released_rows(len(data.obs), seed=0)
    assert len(rows) == len(data.obs) // 500 * 500 and state.model.disagreement_reward
    means = np.asarray(state.model.predict(data.obs[rows], data.action[rows])[0], np.float64)
    means = means.reshape(-1, 5)
    sq = (means**2).sum(1)
    brute = max(
        (sq[i : i + 2000, None] + sq[None] - 2 * means[i : i + 2000] @ means.T).max()
        for i in range(0, len(means), 2000)
    )
    brute = np.sqrt(brute)
    got = float(state.model.statistic("released"))
    assert got == pytest.approx(brute, rel=1e-4)
    assert got > float(state.model.statistic("max")) > float(state.model.statistic("mean"))


def test_released_critic_entropy_sign_is_a_negative_coefficient(hopper_random):
    """The released unified file adds alpha_H alpha log pi(a'|s') to the critic's target, where SAC
    and ours subtract it: --critic_entropy_coef -1 is the released target. The first update's
    critic loss on the SAC-N config is sum_n mean (Q_n(s, a) - (r + gamma (1 - d) (min_n Q'_n(s',
    a') + alpha log pi(a'|s'))))^2."""
    uni = load_method("unifloral")
    small = dict(batch_size=32, actor_hidden_dims=(16, 16), critic_hidden_dims=(16, 16))
    args = unifloral_config_args("sac_n", num_critics=3, critic_entropy_coef=-1.0, **small)
    data = jax.device_put(uni.load_dataset(hopper_random)[0])
    state = uni.create_state(args, 11, 3, jax.random.PRNGKey(0))
    state = state._replace(critic_target=jax.tree.map(lambda x: 1.5 * x, state.critic_target))
    rng = jax.random.PRNGKey(1)
    _, metrics = jax.jit(uni.make_train_step(args, data))(state, rng)
    k_batch, k_critic = jax.random.split(rng, 5)[:2]  # one critic step: its key is k_critic
    batch = uni.sample_batch(data, args.batch_size, k_batch)
    out = state.actor.apply_fn(state.actor.params, batch.next_obs)
    next_action, log_prob = uni.sample_action(args, out, k_critic)
    next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)
    alpha = state.alpha.apply_fn(state.alpha.params)
    target = batch.reward + args.gamma * (1 - batch.done) * (next_q + alpha * log_prob)
    q = state.critic.apply_fn(state.critic.params, batch.obs, batch.action)
    expected = ((q - target) ** 2).mean(1).sum()
    np.testing.assert_allclose(metrics["critic_loss"], expected, rtol=1e-5)


# termination_fns.py's rules written out by hand, one row at a time (True: the rollout ends).
def released_hopper(x):
    not_done = np.isfinite(x).all() * np.abs(x[1:] < 100).all() * (x[0] > 0.7) * (abs(x[1]) < 0.2)
    return not not_done


def released_walker2d(x):
    inside = np.logical_and(np.all(x > -100), np.all(x < 100))
    return not (inside * (x[0] > 0.8) * (x[0] < 2.0) * (x[1] > -1.0) * (x[1] < 1.0))


def released_halfcheetah(x):
    return not np.logical_and(np.all(x > -100), np.all(x < 100))


def released_ant(x):
    return not (np.isfinite(x).all() * (x[0] >= 0.2) * (x[0] <= 1.0))


RELEASED_BY_HAND = {  # environment, a dataset of it, the released rule its name selects
    "Hopper-v5": ("mujoco/hopper/medium-v0", released_hopper),
    "Walker2d-v5": ("mujoco/walker2d/medium-v0", released_walker2d),
    "HalfCheetah-v5": ("mujoco/halfcheetah/medium-v0", released_halfcheetah),
    "Ant-v5": ("mujoco/ant/medium-v0", released_ant),
    "InvertedPendulum-v5": ("mujoco/invertedpendulum/medium-v0", lambda x: False),
}


def edge_rows(dim: int, seed: int = 0, n: int = 4000):
    """Rows around every bound the rules test: z and the angle near their limits, other elements
    near +-100 and beyond, a few non-finite."""
    r = np.random.default_rng(seed)
    x = r.choice([-150.0, -100.0, -99.0, 0.0, 99.0, 100.0, 150.0], (n, dim)) * (
        r.random((n, dim)) < 0.1
    )
    x[:, 0] = r.choice([0.1, 0.2, 0.7, 0.75, 0.8, 1.0, 1.2, 2.0, 2.5, -150.0], n)
    x[:, 1] = r.choice([-1.5, -1.0, -0.5, -0.2, -0.1, 0.0, 0.1, 0.2, 0.9, 1.0, 1.5, 150.0], n)
    bad = r.integers(0, n, 40)
    x[bad, r.integers(0, dim, 40)] = r.choice([np.nan, np.inf, -np.inf], 40)
    return x.astype(np.float32)


@pytest.mark.parametrize("env_id", sorted(RELEASED_BY_HAND))
def test_released_termination_rule_is_termination_fns(env_id):
    """`python algorithms/dynamics.py --termination released`: the rule its dataset's name selects
    gives termination_fns.py's verdict on every row (Hopper's one-sided state check, the +-100
    checks of Walker2d and HalfCheetah, the fixed indices, InvertedPendulum never ending: its name
    holds "pendulum"), through the checkpoint's JSON; where it differs from the environment's own
    check, some row shows it."""
    dataset_id, by_hand = RELEASED_BY_HAND[env_id]
    spec = gym.spec(env_id)
    rule = json.loads(json.dumps(dyn.termination_rule(spec, dataset_id)))  # as the header holds it
    assert not checkpoints.rule_problem(rule)
    x = edge_rows(gym.make(spec).observation_space.shape[0])
    got = np.asarray(dyn.terminated(rule, x))
    np.testing.assert_array_equal(got, [by_hand(row) for row in x])
    ours = np.asarray(dyn.terminated(dyn.termination_rule(spec), x))
    assert (got != ours).any() == (env_id != "Ant-v5")  # Ant's is the environment's own check


def test_released_rule_is_chosen_by_the_first_name_the_dataset_id_contains():
    """termination_fns.py's order: "antmaze" takes Ant's rule, "halfcheetah" not the
    "halfcheetahvel" one; a name with no rule kept here, or none at all, is refused in one line."""
    spec = gym.spec("Ant-v5")
    assert dyn.termination_rule(spec, "D4RL/antmaze/umaze-v1")["released"] == "ant"
    assert dyn.termination_rule(spec, "mujoco/halfcheetah/expert-v0")["released"] == "halfcheetah"
    assert dyn.termination_rule(spec, "D4RL/door/human-v2")["name"] == "never"
    for name, why in (("mujoco/humanoid/medium-v0", "humanoid"), ("mujoco/pusher/x-v0", "None")):
        with pytest.raises(SystemExit, match=f"no rule for '{name}'.*for it: {why}"):
            dyn.termination_rule(spec, name)


def test_released_rows_are_floor_n_over_500_batches_of_500_at_most_1000():
    """The released statistic's rows: a seeded random floor(N / 500) x 500 of the dataset's, at most
    500,000, without repeats; none below 500 rows (the released statistic is then 0)."""
    for n, size in ((499, 0), (500, 500), (1234, 1000), (10**6 + 7, 500_000)):
        rows = dyn.released_rows(n, 0)
        assert len(rows) == len(set(rows.tolist())) == size and (rows < n).all()
    assert (dyn.released_rows(1234, 0) == dyn.released_rows(1234, 0)).all()
    assert (dyn.released_rows(1234, 0) != dyn.released_rows(1234, 1)).any()


def test_released_transitions_are_d4rls_qlearning_dataset(pendulum_mixed, tmp_path, capsys):
    """--transitions released (every method file and dynamics.py): D4RL's qlearning_dataset over
    the dataset's steps in order, as the released files load it, its loop written out here on the
    D4RL arrays (each episode's observations but its last, its terminals and timeouts):
    next_obs = observations[i + 1], so a terminal step's is the next episode's first state; a
    timeout step is skipped, and so is the last step; the next action is `roll(actions, -1)` over
    the rows kept (ReBRAC's a'). The dataset holds terminals followed by another episode, and
    truncations. The default, "episode", keeps every step with its own next observation and the
    episode's next action. A method file and the runner train on the rows its flag names, and a
    world-model checkpoint records which form it learned from."""
    import minari

    episodes = list(minari.load_dataset(pendulum_mixed).iterate_episodes())
    observations = np.concatenate([ep.observations[:-1] for ep in episodes]).astype(np.float32)
    rewards = np.concatenate([ep.rewards for ep in episodes])
    terminals = np.concatenate([ep.terminations for ep in episodes])
    timeouts = np.concatenate([ep.truncations for ep in episodes])
    assert terminals[:-1].any() and timeouts.any()
    kept = [i for i in range(len(rewards) - 1) if not timeouts[i]]
    data, _ = kit_data.load_dataset(pendulum_mixed)
    released, _ = kit_data.load_dataset(pendulum_mixed, "released")
    np.testing.assert_array_equal(released.obs, observations[kept])
    np.testing.assert_array_equal(released.next_obs, observations[np.add(kept, 1)])
    np.testing.assert_array_equal(released.reward, rewards[kept].astype(np.float32))
    np.testing.assert_array_equal(released.done, terminals[kept].astype(np.float32))
    np.testing.assert_array_equal(released.action, data.action[kept])
    np.testing.assert_array_equal(released.next_action, np.roll(data.action[kept], -1, axis=0))
    # every terminal step jumps to a reset state, never its episode's own final observation
    jumps = released.next_obs[released.done == 1]
    finals = data.next_obs[data.done == 1][: len(jumps)]
    assert (jumps != finals).any(1).all()
    assert len(data.obs) == len(rewards)  # the default: every step, its own next observation
    own_next = np.concatenate([e.observations[1:] for e in episodes]).astype(np.float32)
    np.testing.assert_array_equal(data.next_obs, own_next)
    bc = load_method("bc")
    small = dict(num_updates=10, eval_interval=10, eval_episodes=1, eval_workers=1)
    args = bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path), transitions="released")
    args = dataclasses.replace(args, **small, eval_final_episodes=1, hidden_dims=(8,))
    for train in (bc.main, lambda a: runner.run(bc, a, runner.Options())):
        rec = load_record(train(args))
        assert f": {len(kept)} transitions, env" in capsys.readouterr().out
        assert rec.meta["args"]["transitions"] == "released"
    small = dict(num_members=3, num_elites=2, num_layers=1, layer_size=8, num_epochs=1)
    for form, count in (("released", len(kept)), ("episode", len(rewards))):
        path = dyn.main(
            dyn.Args(dataset=pendulum_mixed, results_dir=str(tmp_path), transitions=form, **small)
        )
        assert f"{count} transitions ({form})" in capsys.readouterr().out
        header, _ = dyn.read_header(path)
        assert header["transitions"] == form and header["format"] == 2
        assert header["statistic_rows"] == min(count // 500, 1000) * 500


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "Ant-v5", "InvertedPendulum-v5"])
def test_a_termination_rule_reads_next_observations_of_any_leading_shape(env_id):
    """The rule reads the last axis (the observation's) only: (3, 40, obs_dim) next observations
    give the terminations of the 120 rows one by one, in place."""
    spec = gym.spec(env_id)
    rule = dyn.termination_rule(spec)
    obs_dim = gym.make(spec).observation_space.shape[0]
    r = np.random.default_rng(1)
    next_obs = (r.normal(size=(3, 40, obs_dim)) * [1.0, 0.3, *[1.0] * (obs_dim - 2)]).astype(
        np.float32
    )
    next_obs[..., 0] += 1.0
    done = np.asarray(dyn.terminated(rule, jnp.asarray(next_obs)))
    rows = np.asarray(dyn.terminated(rule, jnp.asarray(next_obs.reshape(-1, obs_dim))))
    assert done.shape == (3, 40)
    np.testing.assert_array_equal(done.reshape(-1), rows)
    assert rule["name"] == "never" or 0 < rows.mean() < 1  # both outcomes occur
