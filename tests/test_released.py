"""The released code's forms, each one flag away: the rollout buffer, the world model's training
(activation, raw units, no early stopping, one minibatch order) and MOReL's statistic. Each test
fails if the released form is computed differently (`pytest -k released` finds them, beside the
CQL and COMBO estimators' in test_terms.py)."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import load_method
from helpers import unifloral_config_args
from flax.training.train_state import TrainState
from test_model_based import SMALL_MODEL, linear_system, model_state

from unifloral_kit.data import Transitions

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
    module = load_method(name)
    if name == "unifloral":
        args = module.Args(
            dataset=pendulum_random,
            dynamics=str(pendulum_model[1]),
            model_based=True,
            normalize_obs=False,
            rollout_batch_size=100,
            rollout_buffer="released",
        )
        data = jax.device_put(module.load_dataset(pendulum_random)[0])
        state = module.create_state(args, 4, 1, jax.random.PRNGKey(0))
    else:  # MOReL's real ratio 0.01 would leave no real row in the tests' batch of 64
        settings = dict(rollout_buffer="released", real_ratio=0.05)
        args, data, state = model_state(module, pendulum_model, pendulum_random, **settings)
    state, _ = jax.jit(lambda s, k: module.rollout(args, s, data, k))(state, jax.random.PRNGKey(3))
    obs = np.asarray(state.buffer.data.obs)
    assert not obs[:-1].any() and obs[-1].any()
    rows = args.rollout_batch_size * args.rollout_length
    np.testing.assert_array_equal(state.buffer.sizes, rows)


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
    model = dyn.WorldModel(params, *(jnp.asarray(norm[k]) for k in norm), *stats, member, "")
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


def test_released_threshold_statistic_compares_every_elite_on_every_row(
    pendulum_model, pendulum_random
):
    """MOReL --threshold_stat released: the released file's statistic, the largest distance between
    elite i's predicted (delta obs, reward) on one dataset row and elite j's on another (i = j and
    the reward included), stored in the checkpoint; it is at least the same-input maximum."""
    morel = load_method("morel")
    _, data, state = model_state(morel, pendulum_model, pendulum_random, real_ratio=0.05)
    means = np.asarray(state.model.predict(data.obs, data.action)[0], np.float64).reshape(-1, 5)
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
